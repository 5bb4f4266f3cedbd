"""``gausstr bench gpu`` without a GPU: one line naming what is missing, exit 2, nothing run."""

from __future__ import annotations

import pytest
import torch

from gausstr.cli import main


@pytest.mark.skipif(torch.cuda.is_available(), reason="a GPU is here: the bench would run")
def test_bench_gpu_without_cuda_says_what_is_missing(capsys, tmp_path):
    out = tmp_path / "gpu.json"
    assert main(["bench", "gpu", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("gausstr bench: error: bench gpu needs a CUDA GPU")
    assert "CUDA build of torch" in err[0] and not out.exists()


def test_bench_gpu_refuses_options_of_other_benchmarks(capsys):
    assert main(["bench", "gpu", "--switches"]) == 2
    assert "--switches is an option of `bench model`" in capsys.readouterr().err
