"""Where gausstr writes (issue 29): sample tokens never leave the output folder, unreadable
indexes and hostile `--pred-dir` files end in one error naming the file, output folders that
cannot take the files say so, query prompts get one file each, and a re-`synth` / `prepare`
keeps the old dataset usable and clears what killed writers left.

Data: the plane world of test_engine (one train, one val frame), an untrained tiny checkpoint,
tiny synthetic datasets (18 x 32 images) and hand-made label grids of 20 x 20 x 4."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from gausstr.cli import main
from gausstr.errors import GausstrError
from tests.test_cli_failures import _error_line

pytestmark = pytest.mark.usefixtures("single_thread")


@pytest.fixture(scope="module")
def world(small_world):
    return small_world


@pytest.fixture(scope="module")
def ckpt(small_ckpt):
    return small_ckpt


def _files(root: Path, skip: Path | None = None) -> set[str]:
    """Every file under ``root`` (relative), those under ``skip`` left out."""
    return {p.relative_to(root).as_posix() for p in root.rglob("*")
            if p.is_file() and (skip is None or skip not in p.parents)}


def _shown(token: str) -> str:
    """How a message shows ``token``: as it is when printable, else escaped."""
    text = token if token.isprintable() else repr(token)[1:-1]
    return text[:30]


def _dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


# ---------------------------------------------------------------------------------------------
# 1 / 7: a token is a plain file name; the index loader refuses any other (and names it)

ABSOLUTE = f"/tmp/gausstr_abs_token_{os.getpid()}"  # where an absolute token would write
BAD_TOKENS = [
    # (case, token)
    ("parent traversal", "../../../X"),
    ("absolute path", ABSOLUTE),
    ("sub-folder", "a/b"),
    ("backslash", "a\\b"),
    ("dot-dot", ".."),
    ("dot", "."),
    ("hidden file", ".hidden"),
    ("NUL", "a\x00b"),
    ("newline", "a\nb"),
    ("escape character", "a\x1bb"),
    ("300 characters", "t" * 300),
    ("leading space", " tok"),
]


def _index_with(dst: Path, world: Path, token=None, scene=None) -> Path:
    """A copy of ``world``'s index (only index.json: the loader reads no other file) with the
    val sample's token / scene_name replaced."""
    dst.mkdir(parents=True, exist_ok=True)
    d = json.loads((world / "index.json").read_text())
    s = d["splits"]["val"][0]
    if token is not None:
        s["token"] = token
    if scene is not None:
        s["scene_name"] = scene
    (dst / "index.json").write_text(json.dumps(d))
    return dst


@pytest.mark.parametrize("case,token", BAD_TOKENS, ids=[c[0] for c in BAD_TOKENS])
def test_index_refuses_tokens_that_are_no_file_name(world, tmp_path, case, token):
    from gausstr.data import load_index

    idx = _index_with(tmp_path / "idx", world, token=token)
    with pytest.raises(GausstrError) as e:
        load_index(idx, "val")
    msg = str(e.value)
    assert "token" in msg and _shown(token) in msg and "index.json" in msg, (case, msg)
    assert "\n" not in msg and "\x00" not in msg


BAD_SCENES = [("traversal", "../../elsewhere"), ("NUL", "s\x00"), ("not a string", 7)]


@pytest.mark.parametrize("case,scene", BAD_SCENES, ids=[c[0] for c in BAD_SCENES])
def test_index_refuses_scene_names_that_are_no_folder_name(world, tmp_path, case, scene):
    """``--gt-root`` looks labels up as <gt_root>/<scene_name>/<token>/labels.npz."""
    from gausstr.data import load_index

    idx = _index_with(tmp_path / "idx", world, scene=scene)
    with pytest.raises(GausstrError, match="scene_name") as e:
        load_index(idx, "val")
    assert "\n" not in str(e.value)


PREDICT_TOKENS = [c for c in BAD_TOKENS if c[0] in ("parent traversal", "absolute path", "NUL",
                                                    "300 characters")]


@pytest.mark.parametrize("case,token", PREDICT_TOKENS, ids=[c[0] for c in PREDICT_TOKENS])
def test_predict_never_writes_outside_its_folder(ckpt, world, tmp_path, capsys, case, token):
    w = tmp_path / "w"
    shutil.copytree(world, w)
    _index_with(w, world, token=token)
    out = tmp_path / "deep" / "er" / "P"
    before = _files(tmp_path)
    msg = _error_line(capsys, ["predict", "-k", ckpt, "--index", w, "--split", "val",
                               "--out", out, "--device", "cpu"])
    assert "token" in msg and _shown(token) in msg, msg
    assert _files(tmp_path, skip=out) == before  # nothing appeared outside --out
    assert not Path(f"{ABSOLUTE}.npz").exists()
    assert not out.exists() or not list(out.rglob("*.npz"))


@pytest.mark.parametrize("case,token", BAD_TOKENS + [("empty", "")],
                         ids=[c[0] for c in BAD_TOKENS] + ["empty"])
def test_save_prediction_refuses_names_leaving_its_folder(tmp_path, case, token):
    """The second line of defence: whatever reaches save_prediction."""
    from gausstr.engine import save_prediction

    out = tmp_path / "a" / "b" / "P"
    with pytest.raises(GausstrError) as e:
        save_prediction(out, token, np.zeros((2, 2, 2), np.uint8))
    assert "token" in str(e.value) and str(out) in str(e.value)
    assert _files(tmp_path) == set()
    assert not Path(f"{ABSOLUTE}.npz").exists()


def _deep_json(depth: int) -> bytes:
    return b"[" * depth + b"]" * depth


BROKEN_INDEXES = [
    # (case, bytes of index.json, words the message must hold besides the file)
    ("nested 200000 deep", _deep_json(200_000), ["nested too deeply"]),
    ("object nested deep", b'{"splits": ' + _deep_json(200_000) + b"}", ["nested too deeply"]),
    ("latin-1, not UTF-8", '{"dataset": "caf\u00e9"}'.encode("latin-1"), ["UTF-8"]),
    ("UTF-16", '{"splits": {}}'.encode("utf-16"), ["UTF-8"]),
    ("a JSON list", b"[1, 2]", ["not a gausstr sample index"]),
    ("splits a list", b'{"format": "gausstr-index", "splits": [1]}', ["'splits'"]),
    ("a 5000-digit number", b'{"version": ' + b"9" * 5000 + b"}", ["JSON"]),
]


@pytest.mark.parametrize("case,data,words", BROKEN_INDEXES, ids=[c[0] for c in BROKEN_INDEXES])
def test_unreadable_index_is_one_error_naming_the_file(tmp_path, capsys, case, data, words):
    from gausstr.data import load_index, read_index_meta

    idx = tmp_path / "idx"
    idx.mkdir()
    (idx / "index.json").write_bytes(data)
    for read in (lambda: read_index_meta(idx), lambda: load_index(idx, "val")):
        with pytest.raises(GausstrError) as e:
            read()
        assert str(idx / "index.json") in str(e.value) and "\n" not in str(e.value)
        for word in words:
            assert word in str(e.value), (case, str(e.value))
    (tmp_path / "pred").mkdir()
    msg = _error_line(capsys, ["eval", "--pred-dir", tmp_path / "pred", "--index", idx])
    assert "index.json" in msg


# ---------------------------------------------------------------------------------------------
# 8: `eval --pred-dir`: headers checked before anything is decompressed, every error names the
# file

GRID = (20, 20, 4)


def _npz_claiming(path: Path, shape, dtype=np.uint8, data: bytes = b"\0" * 64) -> None:
    """An .npz whose 'semantics' member has a valid .npy header claiming ``shape``."""
    import io

    head = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        head, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": False,
               "shape": tuple(shape)})
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("semantics.npy", head.getvalue() + data)  # magic, version, header, data


def _pred_npy_named_npz(p):
    with open(p, "wb") as f:
        np.save(f, np.zeros(GRID, np.uint8))


def _pred_huge_header(p):
    _npz_claiming(p, (1 << 20, 1 << 20, 1 << 10))


def _pred_huge_but_matching_rank(p):
    _npz_claiming(p, (20_000, 20_000, 4))


def _pred_short_data(p):
    _npz_claiming(p, GRID)


def _pred_float(p):
    np.savez_compressed(p, semantics=np.zeros(GRID, np.float32))


def _pred_object(p):
    np.savez(p, semantics=np.array([None] * 4, dtype=object))


def _pred_out_of_range(p):
    np.savez_compressed(p, semantics=np.full(GRID, 200, np.uint8))


def _pred_negative(p):
    np.savez_compressed(p, semantics=np.full(GRID, -1, np.int16))


def _pred_wrong_grid(p):
    np.savez_compressed(p, semantics=np.zeros((10, 10, 4), np.uint8))


def _pred_no_semantics(p):
    np.savez_compressed(p, labels=np.zeros(GRID, np.uint8))


def _gt_out_of_range(g):
    np.savez_compressed(g, semantics=np.full(GRID, 99, np.uint8),
                        mask_camera=np.ones(GRID, bool))


def _gt_mask_other_grid(g):
    np.savez_compressed(g, semantics=np.zeros(GRID, np.uint8),
                        mask_camera=np.ones((5, 5, 5), bool))


def _gt_huge_header(g):
    _npz_claiming(g, (1 << 20, 1 << 20, 1 << 10))


PRED_FILES = [
    # (case, what to break, which file ("pred" | "gt"), words the message must hold)
    (".npy named .npz", _pred_npy_named_npz, "pred", [".npy"]),
    ("header claims 2^50 voxels", _pred_huge_header, "pred", ["1048576"]),
    ("header claims a large 3-D grid", _pred_huge_but_matching_rank, "pred", ["20000"]),
    ("header right, data short", _pred_short_data, "pred", ["corrupt"]),
    ("float labels", _pred_float, "pred", ["float32"]),
    ("pickled object array", _pred_object, "pred", ["object"]),
    ("labels 200", _pred_out_of_range, "pred", ["200"]),
    ("labels -1", _pred_negative, "pred", ["-1"]),
    ("another grid", _pred_wrong_grid, "pred", ["[10, 10, 4]"]),
    ("no semantics array", _pred_no_semantics, "pred", ["semantics"]),
    ("ground truth labels 99", _gt_out_of_range, "gt", ["99"]),
    ("ground truth mask of another grid", _gt_mask_other_grid, "gt", ["mask_camera"]),
    ("ground truth header claims 2^50 voxels", _gt_huge_header, "gt", ["1048576"]),
]


@pytest.mark.parametrize("case,corrupt,which,words", PRED_FILES, ids=[c[0] for c in PRED_FILES])
def test_pred_dir_files_are_checked_and_named(tmp_path, capsys, case, corrupt, which, words):
    from gausstr.engine import save_prediction

    gts, pred = tmp_path / "gts", tmp_path / "pred"
    for i in range(2):
        d = gts / "scene-0" / f"tok{i}"
        d.mkdir(parents=True)
        np.savez_compressed(d / "labels.npz", semantics=np.zeros(GRID, np.uint8),
                            mask_camera=np.ones(GRID, bool), mask_lidar=np.ones(GRID, bool))
        save_prediction(pred, f"tok{i}", np.zeros(GRID, np.uint8))
    bad = pred / "tok1.npz" if which == "pred" else gts / "scene-0" / "tok1" / "labels.npz"
    bad.unlink()
    corrupt(bad)
    msg = _error_line(capsys, ["eval", "--pred-dir", pred, "--gt-root", gts,
                               "--out", tmp_path / "m.json"])
    assert str(bad) in msg, (case, msg)
    for word in words:
        assert word in msg, (case, msg)
    assert not (tmp_path / "m.json").exists()


# ---------------------------------------------------------------------------------------------
# 9: output folders that cannot take the files: one line naming the folder, nothing half-written


def _readonly(folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    folder.chmod(0o555)
    if os.access(folder, os.W_OK):  # root: chmod does not stop it
        folder.chmod(0o755)
        pytest.skip("running as root: a read-only folder is writable")


def _failing_write(monkeypatch, code: int):
    """np.savez_compressed writes a few bytes, then fails with ``code`` (the disk is full, the
    file system turned read-only, ...)."""
    def fail(f, *a, **k):
        f.write(b"PK\x03\x04 partial")
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(np, "savez_compressed", fail)


OUT_CASES = [
    # (case, verb, how to break the folder ("file" | "under-file" | "readonly" | the errno
    # of a failing write), words)
    ("predict --out an existing file", "predict", "file", ["existing file"]),
    ("predict --out read-only", "predict", "readonly", ["not writable"]),
    ("predict --out disk full", "predict", errno.ENOSPC, ["no space left"]),
    ("predict --out permission lost", "predict", errno.EACCES, ["permission denied"]),
    ("eval --save-pred an existing file", "eval", "file", ["existing file"]),
    ("eval --save-pred read-only", "eval", "readonly", ["not writable"]),
    ("eval --save-pred under a file", "eval", "under-file", ["is a file"]),
    ("eval --save-pred disk full", "eval", errno.ENOSPC, ["no space left"]),
    ("eval --save-pred turned read-only", "eval", errno.EROFS, ["read-only"]),
]


@pytest.mark.parametrize("case,verb,how,words", OUT_CASES, ids=[c[0] for c in OUT_CASES])
def test_output_folders_that_cannot_take_the_files(ckpt, world, tmp_path, capsys, monkeypatch,
                                                   case, verb, how, words):
    out = tmp_path / "P"
    if how == "file":
        out.write_text("not a folder")
    elif how == "under-file":
        (tmp_path / "F").write_text("a file")
        out = tmp_path / "F" / "P"
    elif how == "readonly":
        _readonly(out)
    else:
        _failing_write(monkeypatch, how)
    before = _files(tmp_path)
    args = (["predict", "--out", out] if verb == "predict" else
            ["eval", "--save-pred", out, "--out", tmp_path / "m.json"])
    try:
        msg = _error_line(capsys, args + ["-k", ckpt, "--index", world, "--split", "val",
                                          "--device", "cpu"])
    finally:
        if how == "readonly":
            out.chmod(0o755)
    assert str(out) in msg, (case, msg)
    for word in words:
        assert word in msg, (case, msg)
    assert _files(tmp_path) == before  # no half-written prediction, no metric, no temporary


# ---------------------------------------------------------------------------------------------
# 3: query prompts that share a slug get their own files

DISTINCT_PROMPTS = [
    ("space / underscore", "traffic light", "traffic_light"),
    ("two non-ASCII prompts", "\u72d7", "\u732b"),
    ("accents / plain", "caf\u00e9", "cafe"),
    ("punctuation", "a-b", "a b"),
    ("double space", "traffic  light", "traffic light"),
    ("long prompts, same start", "x" * 80 + " one", "x" * 80 + " two"),
    ("empty slug", "!!!", "???"),
]


@pytest.mark.parametrize("case,a,b", DISTINCT_PROMPTS, ids=[c[0] for c in DISTINCT_PROMPTS])
def test_query_file_names_are_distinct_and_stable(case, a, b):
    from gausstr.viz.pictures import query_file_name

    na, nb = query_file_name(a), query_file_name(b)
    assert na != nb, case
    for n in (na, nb):
        assert n.startswith("query_") and n.endswith(".png") and n.isascii()
        assert "/" not in n and len(n) < 100
    assert query_file_name(a) == na and query_file_name(f" {a.upper()} ") == na


def test_plain_prompts_keep_their_names():
    from gausstr.viz.pictures import query_file_name

    assert query_file_name("traffic light") == "query_traffic_light.png"
    assert query_file_name("Car") == "query_car.png"


def test_query_batch_writes_one_file_per_prompt(ckpt, world, tmp_path):
    from gausstr.config import with_overrides
    from gausstr.engine.evaluate import load_model
    from gausstr.viz import load_sample, query_batch

    model, cfg, protos, prompts = load_model(ckpt)
    cfg = with_overrides(cfg, ("data.index", str(world)))
    batch, _ = load_sample(cfg, "val", 0)
    queries = ["traffic light", "traffic_light"]
    extra = torch.nn.functional.normalize(torch.randn(len(queries), protos.shape[1]), dim=1)
    got = query_batch(model, batch, queries, tmp_path / "q", cfg,
                      prototypes=torch.cat([torch.as_tensor(protos), extra]),
                      prompts=list(prompts) + queries)
    assert len({p.name for p in got}) == 2
    assert sorted(p.name for p in (tmp_path / "q").iterdir()) == sorted(p.name for p in got)
    assert [p.prompt for p in got] == queries  # which file is which prompt


# ---------------------------------------------------------------------------------------------
# 4: re-synth keeps the old dataset until the new one is complete; stale temporaries go

SMALL = dict(scenes=1, frames=1, seed=1, image_size=(18, 32), patch=4, val_scenes=0,
             progress=False, text_backend="fallback", log=lambda *a, **k: None)


def _listed(out: Path) -> list[Path]:
    from gausstr.data import load_index

    files = []
    for s in load_index(out, "train"):
        files.append(out / s["occ_path"])
        for c in s["cams"]:
            files += [out / c[k] for k in ("image_path", "depth_path", "feature_path",
                                           "depth_gt_path", "semantic_path")]
    return files


def test_interrupted_resynth_keeps_the_old_dataset(tmp_path, monkeypatch):
    from PIL import Image

    from gausstr.data import load_index
    from gausstr.data.synth import writer

    out = tmp_path / "ds"
    writer.generate_dataset(out, **SMALL)
    old_index = (out / "index.json").read_bytes()
    old_files = {p: p.read_bytes() for p in _listed(out)}
    calls = {"n": 0}
    real = writer.render_frame

    def dying(*a, **k):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(writer, "render_frame", dying)
    with pytest.raises(KeyboardInterrupt):  # another seed and size, killed in its frame 2
        writer.generate_dataset(out, **{**SMALL, "seed": 2, "frames": 2,
                                        "image_size": (20, 36)})
    assert (out / "index.json").read_bytes() == old_index
    assert len(load_index(out, "train")) == 1
    assert {p: p.read_bytes() for p in _listed(out)} == old_files  # the files it lists: old
    with Image.open(_listed(out)[1]) as im:
        assert im.size == (32, 18)
    assert not [p for p in out.rglob("*") if ".tmp" in p.name]  # no staging, no temporaries


def test_resynth_removes_the_old_datasets_stale_files(tmp_path):
    from gausstr.data.synth import writer

    out = tmp_path / "ds"
    writer.generate_dataset(out, **{**SMALL, "frames": 2})
    two = set(_listed(out))
    (out / "notes.txt").write_text("mine")  # not the dataset's: left alone
    writer.generate_dataset(out, **SMALL)
    one = set(_listed(out))
    assert one < two and all(p.is_file() for p in one)
    assert not [p for p in two - one if p.exists()]
    assert (out / "notes.txt").read_text() == "mine"
    assert not [d for d in (out / "gts").rglob("*") if d.is_dir() and not any(d.iterdir())]


def test_synth_rerun_removes_temporaries_of_dead_writers(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "1",
                 "--image-size", "18", "32", "--patch", "4", "--val-scenes", "0"]) == 0
    dead, live = _dead_pid(), os.getppid()
    stale = [out / "samples" / "CAM_FRONT" / f".x.png.tmp{dead}",
             out / "depth" / f".y.npy.tmp{dead}", out / f".index.json.tmp{dead}",
             out / "gts" / f".z.npz.tmp{dead}.1a2b3c4d"]
    kept = out / "features" / f".w.npy.tmp{live}"
    for p in stale + [kept]:
        p.write_bytes(b"partial")
    staging = out / f".synth.tmp{dead}"
    (staging / "samples").mkdir(parents=True)
    (staging / "samples" / "a.png").write_bytes(b"old")
    assert main(["synth", "--out", str(out), "--scenes", "1", "--frames", "1",
                 "--image-size", "18", "32", "--patch", "4", "--val-scenes", "0"]) == 0
    assert not [p for p in stale if p.exists()] and not staging.exists()
    assert kept.read_bytes() == b"partial"  # its writer still runs


def test_prepare_rerun_removes_temporaries_of_dead_writers(tmp_path):
    from gausstr.prepare import common
    from tests.test_prepare import _write_index

    idx = _write_index(tmp_path / "idx", samples=1)
    items = common.collect_images(idx)
    out = tmp_path / "out"
    out.mkdir()
    dead, live = _dead_pid(), os.getppid()
    stale = [out / f".{items[0].stem}.npy.tmp{dead}", out / f".{items[1].stem}.npy.tmp{dead}"]
    kept = [out / f".{items[2].stem}.npy.tmp{live}",  # its writer still runs
            out / f".other_shard.npy.tmp{dead}"]  # not this run's output: maybe another host's
    for p in stale + kept:
        p.write_bytes(b"partial")
    summary = common.run_images(items, out, ".npy",
                                lambda its, imgs: [np.zeros((2, 2), np.float32) for _ in its],
                                progress=False)
    assert summary.written == len(items)
    assert not [p for p in stale if p.exists()]
    assert all(p.read_bytes() == b"partial" for p in kept)


def test_query_listing_names_the_prompt_of_each_hashed_file(tmp_path, monkeypatch, capsys):
    """`gausstr query` prints one line per picture; a hashed name carries its prompt."""
    import argparse

    from gausstr.viz import cli as viz_cli
    from gausstr.viz.pictures import QueryPicture, query_file_name

    prompts = ["traffic light", "traffic_light", "Ampel über der Straße"]
    monkeypatch.setattr(viz_cli, "query", lambda queries, out, **kw: [
        QueryPicture.of(Path(out) / query_file_name(q), q) for q in queries])
    args = argparse.Namespace(prototypes=None, checkpoint="ck.pt", temperature=None,
                              prompt=prompts, out=str(tmp_path), cfg=None, sample="0",
                              index=None, split=None, device="cpu")
    assert viz_cli.cli_query(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 3 and len({ln.split()[0] for ln in lines}) == 3  # three files
    assert lines[0] == str(tmp_path / "query_traffic_light.png")  # plain: the path alone
    for line, prompt in zip(lines[1:], prompts[1:]):
        assert line.endswith(f"(prompt {prompt!r})"), line
