"""gausstr.atomic: the one temporary-file-then-rename writer."""

from __future__ import annotations

import numpy as np
import pytest

from gausstr.atomic import atomic_write, atomic_write_text, temp_path


def test_atomic_write_replaces_only_on_success(tmp_path):
    p = tmp_path / "sub" / "a.npy"
    with atomic_write(p) as f:
        np.save(f, np.arange(3))
        assert not p.exists() and temp_path(p).exists()  # the data goes to the hidden temp
    assert np.array_equal(np.load(p), np.arange(3)) and not temp_path(p).exists()
    with pytest.raises(RuntimeError), atomic_write(p) as f:
        np.save(f, np.arange(5))
        raise RuntimeError("killed half-way")
    assert np.array_equal(np.load(p), np.arange(3))  # the old file is untouched
    assert sorted(x.name for x in p.parent.iterdir()) == ["a.npy"]  # no leftover
    atomic_write_text(tmp_path / "r.md", "héllo\n")
    assert (tmp_path / "r.md").read_text(encoding="utf-8") == "héllo\n"
    assert temp_path(p, pid=7).name == ".a.npy.tmp7"
    with pytest.raises(ValueError):
        with atomic_write(p, "a"):
            pass
