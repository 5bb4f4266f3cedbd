"""Bad inputs to `gausstr eval` / `predict` / `viz` / `query` end in one clear line (exit 2),
never in plausible numbers: config overrides apply (with or without --config) and are checked,
non-finite inputs name their file, a metric over no voxel or no ray is an error. Plus what a user
reads: the help texts and the metric table.

Data: the plane world of test_engine (one train and one val frame) and an untrained
demo-architecture checkpoint (random weights: these tests are about the plumbing, not the
numbers)."""

from __future__ import annotations

import argparse
import importlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from gausstr.cli import build_parser, main
from gausstr.config import load_config
from tests.test_engine import tiny_overrides, write_plane_world


@pytest.fixture(autouse=True)
def _one_thread():
    """Small tensor ops on the shared 2-core machine: one torch thread is faster."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_world")
    return write_plane_world(root, scenes=(("scene-a", 1), ("scene-v", 1)), val=("scene-v",))


def _save_ckpt(path: Path, cfg, world: Path, weights=None) -> Path:
    """An untrained checkpoint of ``cfg`` with the text prototypes of ``world``; ``weights``
    may edit the model first."""
    from gausstr.model.checkpoint import save_checkpoint
    from gausstr.model.gausstr import build_model
    from gausstr.vocab import load_prototypes

    torch.manual_seed(0)
    model = build_model(cfg)
    if weights is not None:
        weights(model)
    protos, prompts = load_prototypes(Path(world) / "prototypes.pt")
    save_checkpoint(path, model, cfg, prototypes=protos, prompts=prompts)
    return path


@pytest.fixture(scope="module")
def ckpt(world, tmp_path_factory):
    """A checkpoint whose stored data.index does not exist (a run made elsewhere): every eval
    below points it at the world with --index or --set data.index."""
    cfg = load_config("demo", tiny_overrides(world) + ["data.index=/nonexistent/index"])
    return _save_ckpt(tmp_path_factory.mktemp("cli_ckpt") / "model.pt", cfg, world)


def _run(capsys, args):
    rc = main([str(a) for a in args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _error_line(capsys, args) -> str:
    rc, _, err = _run(capsys, args)
    lines = [x for x in err.splitlines() if ": error: " in x]
    assert rc == 2 and len(lines) == 1, (rc, err[-2000:])
    assert "Traceback" not in err
    return lines[0]


def _copy(world: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "w"
    shutil.copytree(world, dst)
    return dst


# ---------------------------------------------------------------------------------------------
# config overrides: checked and applied in every verb, with or without --config

OVERRIDE_CASES = [
    # (case, extra args after `eval -k CKPT --index WORLD`, words the error must hold)
    ("unknown vocab key, no --config", ["--set", "vocab.no_such_key=1"], ["vocab.no_such_key"]),
    ("unknown section", ["--set", "nope.x=1"], ["nope.x"]),
    ("voxel size not dividing the volume", ["--set", "vocab.voxel_size=0.3"],
     ["vocab.voxel_size", "does not divide"]),
    ("voxel size <= 0", ["--set", "vocab.voxel_size=0"], ["vocab.voxel_size", "> 0"]),
    ("NaN density threshold", ["--set", "vocab.density_threshold=.nan"],
     ["vocab.density_threshold", "finite"]),
    ("inf denoise threshold", ["--set", "vocab.denoise_threshold=.inf"],
     ["vocab.denoise_threshold"]),
    ("vol_range of 3 numbers", ["--set", "vocab.vol_range=[1,2,3]"], ["vocab.vol_range", "6"]),
    ("vol_range upside down", ["--set", "vocab.vol_range=[40,-40,-1,-40,40,5.4]"],
     ["vocab.vol_range", "x_min"]),
    ("grid unlike the labels'", ["--set", "vocab.voxel_size=0.8"],
     ["100x100x8", "200x200x16", "vocab.voxel_size"]),
    ("a model key", ["--set", "model.embed_dim=64"], ["different network", "model.embed_dim"]),
    ("groups file missing", ["--set", "vocab.groups=/nonexistent/groups.yaml"],
     ["/nonexistent/groups.yaml", "not found"]),
]


@pytest.mark.parametrize("case,extra,words", OVERRIDE_CASES, ids=[c[0] for c in OVERRIDE_CASES])
def test_eval_overrides_are_checked(ckpt, world, tmp_path, capsys, case, extra, words):
    msg = _error_line(capsys, ["eval", "-k", ckpt, "--index", world, "--device", "cpu",
                               "--out", tmp_path / "m.json", *extra])
    for w in words:
        assert w in msg, (case, msg)
    assert not (tmp_path / "m.json").exists()


@pytest.mark.parametrize("verb", ["viz", "predict", "query", "eval"])
def test_unknown_keys_are_errors_in_every_verb(verb, ckpt, world, tmp_path, capsys):
    extra = {"viz": [], "eval": [], "predict": ["--out", tmp_path / "p"],
             "query": ["--sample", "0", "--prompt", "road"]}[verb]
    msg = _error_line(capsys, [verb, "-k", ckpt, "--index", world, *extra,
                               "--set", "vocab.no_such_key=1"])
    assert "vocab.no_such_key" in msg
    # no checkpoint, no --config: the overrides go to the demo preset, and are checked there
    if verb in ("viz", "eval"):
        extra = ["--baseline", "free"] if verb == "eval" else []
        msg = _error_line(capsys, [verb, *extra, "--set", "data.bogus=1"])
        assert "data.bogus" in msg


def test_vocab_overrides_apply_to_the_checkpoints_config(ckpt, world, tmp_path, capsys):
    """`--set vocab.*` without --config changes the predictions (it was ignored before), and
    `--set data.index` (which the missing-index message suggests) points the run elsewhere."""
    msg = _error_line(capsys, ["eval", "-k", ckpt, "--device", "cpu"])
    assert "/nonexistent/index" in msg and "--set data.index=PATH" in msg
    base = ["eval", "-k", ckpt, "--set", f"data.index={world}", "--device", "cpu"]
    rc, out, err = _run(capsys, base + ["--save-pred", tmp_path / "a", "--out", tmp_path / "a.json"])
    assert rc == 0, err
    assert f"of {world}" in out  # the table says which index was used
    rc, _, err = _run(capsys, base + ["--save-pred", tmp_path / "b", "--out", tmp_path / "b.json",
                                      "--set", "vocab.density_threshold=1e9"])
    assert rc == 0, err
    with np.load(tmp_path / "a" / "scene-v-0.npz") as a, \
            np.load(tmp_path / "b" / "scene-v-0.npz") as b:
        assert (a["semantics"] != 17).any()  # the untrained model occupies some voxels
        assert (b["semantics"] == 17).all()  # nothing is denser than 1e9
    assert json.loads((tmp_path / "b.json").read_text())["iou"] == 0
    # predict takes the same overrides
    rc, _, err = _run(capsys, ["predict", "-k", ckpt, "--index", world, "--out", tmp_path / "c",
                               "--device", "cpu", "--set", "vocab.density_threshold=1e9"])
    assert rc == 0, err
    with np.load(tmp_path / "c" / "scene-v-0.npz") as c:
        assert (c["semantics"] == 17).all()


def test_groups_as_a_bare_yaml_path(ckpt, world, tmp_path, capsys):
    groups = tmp_path / "groups.yaml"
    groups.write_text("- {label: driveable_surface, prompts: [road]}\n"
                      "- {label: terrain, prompts: [terrain]}\n- {label: free, prompts: [sky]}\n")
    rc, _, err = _run(capsys, ["eval", "-k", ckpt, "--index", world, "--device", "cpu",
                               "--out", tmp_path / "m.json", "--save-pred", tmp_path / "p",
                               "--set", f"vocab.groups={groups}"])
    assert rc == 0, err
    with np.load(tmp_path / "p" / "scene-v-0.npz") as z:
        assert set(np.unique(z["semantics"]).tolist()) <= {11, 14, 17}
    # the same through --config
    from gausstr.cli import _run_config

    args = build_parser().parse_args(["eval", "--config", "demo", "--set",
                                      f"vocab.groups={groups}"])
    assert _run_config(args).vocab.groups == [str(groups)]


def test_relative_index_in_a_checkpoint(world, tmp_path, capsys, monkeypatch):
    """A checkpoint whose data.index is relative to the training's directory evaluates from
    elsewhere (found next to the checkpoint, with a note saying which); `train` stores absolute
    paths."""
    proj = tmp_path / "proj"
    shutil.copytree(world, proj / "data" / "w")
    monkeypatch.chdir(proj)
    cfg = load_config("demo", tiny_overrides("data/w"))
    ck = _save_ckpt(proj / "runs" / "r" / "model.pt", cfg, proj / "data" / "w")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    rc, out, err = _run(capsys, ["eval", "-k", ck, "--device", "cpu", "--out", "m.json"])
    assert rc == 0, err
    assert "relative data.index 'data/w'" in err and str(proj / "data" / "w") in err
    assert json.loads(Path("m.json").read_text())["index"] == str(proj / "data" / "w")
    # train resolves relative paths before it stores the config
    from gausstr.cli import _run_config

    args = build_parser().parse_args(["train", "--config", "demo", "--set", "data.index=rel/ds",
                                      "--set", "vocab.prototypes=p.pt"])
    cfg = _run_config(args)
    assert cfg.data.index == str(elsewhere / "rel" / "ds")
    assert cfg.vocab.prototypes == str(elsewhere / "p.pt")


def test_non_finite_weights_are_refused(world, tmp_path, capsys):
    cfg = load_config("demo", tiny_overrides(world))

    def poison(model):
        with torch.no_grad():
            next(p for p in model.parameters() if p.dim() > 1).view(-1)[0] = float("nan")

    ck = _save_ckpt(tmp_path / "nan.pt", cfg, world, poison)
    msg = _error_line(capsys, ["eval", "-k", ck, "--index", world, "--device", "cpu"])
    assert "nan.pt" in msg and "NaN" in msg and "weight" in msg


# ---------------------------------------------------------------------------------------------
# broken inputs: named, never scored


def _poison_npy(path: Path, value: float) -> None:
    a = np.load(path)
    a.reshape(-1)[a.size // 2] = value
    np.save(path, a)


def _poison_index(path: Path, key: str, split: str = "val", cam: bool = False) -> None:
    d = json.loads(path.read_text())
    for s in d["splits"][split]:
        m = np.asarray(s["cams"][0][key] if cam else s[key], dtype=float)
        m[0, 0] = float("nan")
        if cam:
            s["cams"][0][key] = m.tolist()
        else:
            s[key] = m.tolist()
    path.write_text(json.dumps(d))


def _empty_masks(w: Path, key: str = "mask_camera") -> None:
    for f in (w / "gts").glob("scene-v/*/labels.npz"):
        with np.load(f) as z:
            d = dict(z)
        d[key][:] = False
        np.savez_compressed(f, **d)


# NaN / inf in a depth or feature map: evaluate's check of every batch names sample, camera
# and file; a dataset that checks the maps where they enter (and refuses them outside training)
# names camera and file first -- either way nothing is scored
BROKEN = [
    # (case, corrupt(world), extra args, words)
    ("NaN in a feature map",
     lambda w: _poison_npy(w / "features" / "scene-v-0__CAM_BACK.npy", np.nan), [],
     ["CAM_BACK", "features/scene-v-0__CAM_BACK.npy", "NaN"]),
    ("inf in a feature map",
     lambda w: _poison_npy(w / "features" / "scene-v-0__CAM_FRONT.npy", np.inf), [],
     ["CAM_FRONT", "features/scene-v-0__CAM_FRONT.npy", "inf"]),
    ("NaN in a depth map",
     lambda w: _poison_npy(w / "depth" / "scene-v-0__CAM_FRONT_LEFT.npy", np.nan), [],
     ["CAM_FRONT_LEFT", "depth/scene-v-0__CAM_FRONT_LEFT.npy", "NaN"]),
    ("NaN camera extrinsics", lambda w: _poison_index(w / "index.json", "cam2ego", cam=True), [],
     ["scene-v-0", "cam2ego", "index.json"]),
    ("all-False mask_camera", _empty_masks, [], ["no voxel was scored", "mask_camera",
                                                  "--mask none"]),
    ("all-False mask_lidar", lambda w: _empty_masks(w, "mask_lidar"), ["--mask", "lidar"],
     ["no voxel was scored", "mask_lidar"]),
    ("NaN lidar pose with --ray-iou",
     lambda w: _poison_index(w / "index.json", "lidar2ego"), ["--ray-iou"],
     ["RayIoU", "scene-v-0", "lidar2ego", "NaN"]),
    ("lidar outside the grid with --ray-iou",
     lambda w: _move_lidar(w / "index.json", 500.0), ["--ray-iou"],
     ["RayIoU counted no ray", "lidar2ego"]),
]


def _move_lidar(path: Path, x: float) -> None:
    d = json.loads(path.read_text())
    for s in d["splits"]["val"]:
        m = np.asarray(s["lidar2ego"], dtype=float)
        m[0, 3] = x
        s["lidar2ego"] = m.tolist()
    path.write_text(json.dumps(d))


@pytest.mark.parametrize("case,corrupt,extra,words", BROKEN, ids=[c[0] for c in BROKEN])
def test_broken_inputs_are_named_not_scored(ckpt, world, tmp_path, capsys, case, corrupt, extra,
                                            words):
    w = _copy(world, tmp_path)
    corrupt(w)
    msg = _error_line(capsys, ["eval", "-k", ckpt, "--index", w, "--device", "cpu",
                               "--out", tmp_path / "m.json", *extra])
    for word in words:
        assert word in msg, (case, msg)
    assert not (tmp_path / "m.json").exists()


def test_scoring_saved_predictions_over_no_voxel(world, tmp_path, capsys):
    from gausstr.engine import save_prediction

    w = _copy(world, tmp_path)
    _empty_masks(w)
    save_prediction(tmp_path / "pred", "scene-v-0", torch.full((200, 200, 16), 17,
                                                                dtype=torch.uint8))
    msg = _error_line(capsys, ["eval", "--pred-dir", tmp_path / "pred", "--gt-root", w / "gts"])
    assert "no voxel was scored" in msg
    _move_lidar(w / "index.json", 500.0)  # every ray origin outside the grid
    msg = _error_line(capsys, ["eval", "--pred-dir", tmp_path / "pred", "--index", w,
                               "--ray-iou", "--mask", "none"])
    assert "RayIoU counted no ray" in msg


def test_a_frame_without_visible_voxels_is_reported(world, tmp_path, capsys):
    """One empty mask among several frames: the metric stands, and a warning names the frame."""
    from gausstr.engine import save_prediction

    w = tmp_path / "w2"
    w.mkdir()
    write_plane_world(w, scenes=(("scene-a", 1), ("scene-v", 2)), val=("scene-v",))
    f = w / "gts" / "scene-v" / "scene-v-1" / "labels.npz"
    with np.load(f) as z:
        d = dict(z)
    d["mask_camera"][:] = False
    np.savez_compressed(f, **d)
    for t in ("scene-v-0", "scene-v-1"):
        save_prediction(tmp_path / "pred", t, torch.full((200, 200, 16), 17, dtype=torch.uint8))
    rc, out, err = _run(capsys, ["eval", "--pred-dir", tmp_path / "pred", "--index", w])
    assert rc == 0, err
    assert "warning: 1 of 2 frames had no voxel under mask_camera: scene-v-1" in err


# ---------------------------------------------------------------------------------------------
# what a user reads


def _subparsers(parser):
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices


def test_every_option_has_help_and_no_rst():
    from gausstr.prepare import STEPS

    parsers = dict(_subparsers(build_parser()))
    for step, (mod, _) in STEPS.items():
        m = importlib.import_module(f"gausstr.prepare.{mod}")
        parsers[f"prepare {step}"] = (m.build_parser if hasattr(m, "build_parser")
                                      else m._parser)()
    for name, p in parsers.items():
        for a in p._actions:
            assert a.help, (name, a.option_strings or a.dest)
        text = p.format_help()
        assert "``" not in text and ":func:" not in text, name


def test_bench_and_prepare_help_list_their_choices():
    from gausstr.bench import available
    from gausstr.prepare import STEPS

    def help_of(*args):
        return subprocess.run([sys.executable, "-m", "gausstr", *args, "--help"],
                              capture_output=True, text=True, check=True).stdout

    text = help_of("bench")
    for name in available():
        assert f"\n  {name} " in text, name
    text = help_of("prepare")
    for name in STEPS:
        assert f"\n  {name} " in text, name
    assert "masks" in help_of()  # the top-level one-liner of prepare names every step
