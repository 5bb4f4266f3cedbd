"""A user's mistake on the command line ends in one line ``gausstr CMD: error: ...`` (exit 2)
naming the option and the fix, before anything runs and with nothing half-written: counts
below their floor, a non-finite or non-positive temperature, negative sample positions,
benchmark options the chosen benchmark ignores, an ``--out`` that is a file where a folder is
needed (or the reverse), prototypes of the wrong width, output folders that are read-only or
full, and files that are not checkpoints (issue 29).

Table-driven: each case is ``(argv, words the error line must hold)``, run in-process through
:func:`gausstr.cli.main`. Benchmarks never run here (a stand-in module fails the case if one
starts); the data is the tiny plane small_world of test_engine and an untrained checkpoint."""

from __future__ import annotations

import errno
import io
import os
import struct
import types
import zipfile
from pathlib import Path

import pytest
import torch

import gausstr.bench
from gausstr.cli import main

pytestmark = pytest.mark.usefixtures("single_thread")




@pytest.fixture(autouse=True)
def _no_benchmark_runs(monkeypatch):
    """A benchmark that starts fails the case: the option should have been refused first."""
    def run(args):
        raise AssertionError(f"bench {args.what} ran: the options were not refused")

    fake = types.SimpleNamespace(import_module=lambda name: types.SimpleNamespace(run=run))
    monkeypatch.setattr(gausstr.bench, "importlib", fake)


def _error_line(capsys, argv) -> str:
    rc = main([str(a) for a in argv])
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if ": error: " in x]
    assert rc == 2 and len(lines) == 1, (rc, err[-2000:])
    assert "Traceback" not in err
    cmd = str(argv[0])
    assert lines[0].startswith(f"gausstr {cmd}"), lines[0]
    return lines[0]


def _fill(argv, **where):
    return [str(a).format(**where) for a in argv]


# --------------------------------------------------------------------- files the cases use

def _torch_zip_with_pickle(path: Path, pkl: bytes) -> None:
    """A torch zip archive whose data.pkl is ``pkl`` (a malformed / refused pickle)."""
    buf = io.BytesIO()
    torch.save({"a": 1}, buf)
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as out:
        for item in src.infolist():
            data = src.read(item.filename)
            out.writestr(item, pkl if item.filename.endswith("data.pkl") else data)


def _make_files(tmp: Path) -> None:
    (tmp / "afile").write_text("x")
    (tmp / "adir").mkdir()
    (tmp / "notes.pth").write_text("import torch\nmodel = ...\n")
    (tmp / "empty.pth").write_bytes(b"")
    torch.save({"state_dict": {"a": torch.zeros(100)}}, tmp / "legacy.pth",
               _use_new_zipfile_serialization=False)
    raw = (tmp / "legacy.pth").read_bytes()
    at = raw.rfind(struct.pack("<q", 100))  # the storage's element count
    (tmp / "huge.pth").write_bytes(raw[:at] + struct.pack("<q", 10**12) + raw[at + 8:])
    torch.save({"prototypes": torch.randn(21, 7), "prompts": [f"p{i}" for i in range(21)]},
               tmp / "narrow.pt")
    # a protocol-0 LIST instruction: weights-only loading refuses it (torch's reason for it
    # was an empty line)
    _torch_zip_with_pickle(tmp / "opcode.pt", b"\x80\x02(l.")
    _torch_zip_with_pickle(tmp / "bad_pickle.pth", b"\x80\x02\x8a\x01\x01\x81.")


QUERY = ["query", "-k", "{small_ckpt}", "--index", "{small_world}", "--prompt", "road", "--out", "{tmp}/q"]

CASES = [
    # (id, argv, words the error line must hold)
    ("synth seed -1", ["synth", "--out", "{tmp}/s", "--seed", "-1"], ["--seed", ">= 0"]),
    ("synth out is a file", ["synth", "--out", "{tmp}/afile"],
     ["--out", "afile", "existing file", "folder"]),
    ("demo out is a file", ["demo", "--quick", "--out", "{tmp}/afile"],
     ["--out", "afile", "existing file"]),
    ("demo out under a file", ["demo", "--quick", "--out", "{tmp}/afile/sub"],
     ["--out", "afile is a file, not a folder"]),
    ("bench model reps -1", ["bench", "model", "--reps", "-1"], ["--reps", ">= 1"]),
    ("bench model reps 0", ["bench", "model", "--reps", "0"], ["--reps", ">= 1"]),
    ("bench threads 0", ["bench", "model", "--threads", "0"], ["--threads", ">= 1"]),
    ("bench threads -3", ["bench", "model", "--threads", "-3"], ["--threads", ">= 1"]),
    ("bench compete -1", ["bench", "model", "--compete", "-1"], ["--compete", ">= 0"]),
    ("bench voxelize out is a folder", ["bench", "voxelize", "--out", "{tmp}/adir"],
     ["--out", "adir", "is a folder", "bench.json"]),
    ("bench voxelize switches", ["bench", "voxelize", "--switches"],
     ["--switches", "bench model", "bench voxelize"]),
    ("bench render preset", ["bench", "render", "--preset", "gausstr_featup"],
     ["--preset", "bench model", "bench render"]),
    ("bench ray_iou threads", ["bench", "ray_iou", "--threads", "2"],
     ["--threads", "bench model", "bench ray_iou"]),
    ("bench model train without preset", ["bench", "model", "--train"],
     ["--train", "--preset"]),
    ("bench model no-vit with featup", ["bench", "model", "--preset", "gausstr_featup",
                                        "--no-vit"], ["--no-vit", "gausstr_talk2dino"]),
    ("bench model labels without train", ["bench", "model", "--preset", "gausstr_featup",
                                          "--labels"], ["--labels", "--train"]),
    ("bench model labels without preset", ["bench", "model", "--labels"],
     ["--labels", "--preset"]),
    ("demo labels 2", ["demo", "--quick", "--out", "{tmp}/d", "--labels", "2"],
     ["--labels 2", "(0, 1]"]),
    ("demo labels word", ["demo", "--quick", "--out", "{tmp}/d", "--labels", "some"],
     ["--labels some", "all, none"]),
    ("bench model reps with compete only", ["bench", "model", "--compete", "2", "--reps", "2"],
     ["--reps", "--compete"]),
    ("bench synth on cuda", ["bench", "synth", "--device", "cuda"], ["--device", "CPU only"]),
    ("query temperature 0", QUERY + ["--sample", "0", "--temperature", "0"],
     ["--temperature", "finite number > 0"]),
    ("query temperature -1", QUERY + ["--sample", "0", "--temperature", "-1"],
     ["--temperature", "finite number > 0"]),
    ("query temperature nan", QUERY + ["--sample", "0", "--temperature", "nan"],
     ["--temperature", "finite number > 0"]),
    ("query temperature inf", QUERY + ["--sample", "0", "--temperature", "inf"],
     ["--temperature", "finite number > 0"]),
    ("query sample -1", QUERY + ["--sample", "-1"], ["--sample", "-1", "count from 0"]),
    ("viz sample -1", ["viz", "-k", "{small_ckpt}", "--index", "{small_world}", "--out", "{tmp}/v",
                       "--sample", "-1"], ["--sample", "-1", "count from 0"]),
    ("query prototypes of another width", QUERY + ["--sample", "0", "--prototypes",
                                                   "{tmp}/narrow.pt"],
     ["--prototypes", "narrow.pt", "[K, 32]", "(21, 7)"]),
    ("convert out is a folder", ["convert", "--official", "{tmp}/legacy.pth", "--out",
                                 "{tmp}/adir"], ["--out", "is a folder", "model.pt"]),
    ("convert a text file", ["convert", "--official", "{tmp}/notes.pth", "--out",
                             "{tmp}/o.pt"], ["notes.pth", "not a PyTorch checkpoint", "text"]),
    ("convert an empty file", ["convert", "--official", "{tmp}/empty.pth", "--out",
                               "{tmp}/o.pt"], ["empty.pth", "0 bytes", "not a PyTorch checkpoint"]),
    ("convert a malformed pickle", ["convert", "--official", "{tmp}/bad_pickle.pth", "--out",
                                    "{tmp}/o.pt"], ["bad_pickle.pth", "malformed"]),
    ("convert a huge legacy storage", ["convert", "--official", "{tmp}/huge.pth", "--out",
                                       "{tmp}/o.pt"], ["huge.pth", "truncated or corrupt"]),
    ("eval a refused pickle instruction", ["eval", "-k", "{tmp}/opcode.pt", "--index",
                                           "{small_world}"],
     ["opcode.pt", "weights-only loading refuses it: pickle instruction LIST"]),
]


@pytest.mark.parametrize("case,argv,words", CASES, ids=[c[0] for c in CASES])
def test_mistakes_end_in_one_line(case, argv, words, small_ckpt, small_world, tmp_path, capsys):
    _make_files(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    msg = _error_line(capsys, _fill(argv, small_ckpt=small_ckpt, small_world=small_world, tmp=tmp_path))
    for w in words:
        assert w in msg, (case, msg)
    for bad in ("%ld", "weights_only=False"):
        assert bad not in msg, (case, msg)
    assert not msg.rstrip().endswith(":"), msg  # a reason follows every colon
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


# ------------------------------------------------- read-only or full output folders (OSError)

def _failing_replace(code: int, name_the_file: bool):
    def replace(src, dst):
        raise OSError(code, os.strerror(code), *((str(src),) if name_the_file else ()))
    return replace


WRITE_CASES = [
    # (id, argv, errno, the error names the file, words)
    ("viz into a read-only folder", ["viz", "-k", "{small_ckpt}", "--index", "{small_world}", "--out",
                                     "{tmp}/v"], errno.EROFS, True,
     ["{tmp}/v", "read-only", "--out"]),
    ("query into a folder without permission", QUERY + ["--sample", "0"], errno.EACCES, True,
     ["{tmp}/q/query_road.png", "permission denied", "--out"]),
    ("query onto a full disk", QUERY + ["--sample", "0"], errno.ENOSPC, False,
     ["{tmp}/q", "space", "--out"]),
    ("demo onto a full disk", ["demo", "--quick", "--out", "{tmp}/d"], errno.ENOSPC, False,
     ["{tmp}/d", "space"]),
]


@pytest.mark.parametrize("case,argv,code,named,words", WRITE_CASES,
                         ids=[c[0] for c in WRITE_CASES])
def test_unwritable_output_folders_end_in_one_line(case, argv, code, named, words, small_ckpt, small_world,
                                                   tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(os, "replace", _failing_replace(code, named))
    msg = _error_line(capsys, _fill(argv, small_ckpt=small_ckpt, small_world=small_world, tmp=tmp_path))
    for w in _fill(words, tmp=tmp_path):
        assert w in msg, (case, msg)
    left = [p for p in tmp_path.rglob("*") if p.is_file()]
    assert not [p for p in left if p.suffix in (".png", ".pt", ".json")], left


def test_an_unwritable_out_folder_is_refused_before_anything_runs(tmp_path, capsys,
                                                                  monkeypatch):
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == tmp_path
                        else real(p, mode, **kw))
    msg = _error_line(capsys, ["viz", "--out", tmp_path / "v"])
    assert "--out" in msg and str(tmp_path) in msg and "not writable" in msg
    assert not (tmp_path / "v").exists()


def test_other_os_errors_keep_their_traceback(monkeypatch):
    """Only OSErrors about a path the user chose become one line: anything else is a bug."""
    from gausstr import cli

    assert cli.path_error_message(OSError(errno.ECONNRESET, "reset", "/x")) is None
    assert cli.path_error_message(OSError(errno.EACCES, "denied")) is None  # no path
    assert "/tmp/o" in cli.path_error_message(OSError(errno.ENOSPC, "full"),
                                              types.SimpleNamespace(out="/tmp/o"))
