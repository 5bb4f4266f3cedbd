"""How training fails: non-finite gradients, collapsed runs, resume refusals, leftovers of
killed writes, NaN / inf in the input maps. Stand-in models (milliseconds per step) except where
the real dataset or CLI is the point; CLI cases stop before any training step."""

import importlib
import json
import math
import os
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch
from torch import nn

from gausstr.atomic import remove_stale_temp_files
from gausstr.config import config_to_dict, load_config
from gausstr.engine import train
from gausstr.engine.train_state import list_checkpoints, load_train_state, save_train_state
from gausstr.errors import GausstrError
from tests import test_engine as E
from tests.test_engine import Toy, ToyData, same, toy_cfg, toy_collate, toy_losses

plane_world = E.plane_world  # the tiny real dataset of test_engine
pytestmark = pytest.mark.usefixtures("single_thread")


def run(cfg, out, model=Toy, data=None, **kw):
    """Train a stand-in ``model`` (its class: built here, from a fixed seed)."""
    torch.manual_seed(123)
    model = model()
    train(cfg, out, device="cpu", model=model, criterion=toy_losses, dataset=data or ToyData(),
          collate_fn=toy_collate, progress=False, final_checkpoint=False, **kw)
    return model.state_dict()


def records(run_dir):
    return [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines()]


def finite(sd):
    return all(torch.isfinite(v).all() for v in sd.values())


# ---------------------------------------------------------------------------------------------
# 1. non-finite gradients: a finite loss whose backward is NaN (as the renderer, which drops
# NaN Gaussians in the forward pass, does) must not reach the weights


class NaNGrad(Toy):
    """Frames with NaN inputs give a finite loss (their outputs are masked) but NaN gradients."""

    def forward(self, batch):
        x = batch["x"] + 0.1 * torch.rand(batch["x"].shape)
        h = self.drop(self.lin(x))
        err = torch.where(torch.isfinite(h), (h - batch["y"]) ** 2, torch.zeros_like(h))
        return {"loss_a": err.mean(), "loss_b": 0.1 * torch.nan_to_num(h).abs().mean()}


class PoisonedData(ToyData):
    def __init__(self, bad=(), n=13):
        super().__init__(n)
        for i in bad:
            self.x[i, 0] = float("nan")


def test_a_step_with_nan_gradients_is_skipped_and_resume_stays_identical(tmp_path, capsys):
    cfg = toy_cfg()
    data = PoisonedData(bad=[5])
    ref = run(cfg, tmp_path / "ref", NaNGrad, data)
    assert finite(ref)
    recs = records(tmp_path / "ref")
    skipped = [r["step"] for r in recs if r.get("skipped")]
    assert len(skipped) == 3  # frame 5 is in one step of each of the 3 epochs
    assert all(not math.isfinite(r["grad_norm"]) for r in recs if r.get("skipped"))
    err = capsys.readouterr().err
    assert f"step {skipped[0]}: gradient norm nan is not finite; the step is skipped" in err
    assert "3 step(s) of this run were skipped" in err
    st = load_train_state(list_checkpoints(tmp_path / "ref")[0][1])
    assert st["health"]["skipped"] == 3
    # a run killed after a skipped step resumes to the same weights, bit for bit
    again = tmp_path / "run"
    run(cfg, again, NaNGrad, data)
    for s, p in list_checkpoints(again):
        if s > skipped[1]:
            p.unlink()
    assert same(run(cfg, again, NaNGrad, data, resume=True), ref, atol=0)
    assert [r["step"] for r in records(again)] == [r["step"] for r in recs]


def test_a_run_with_nan_gradients_in_every_step_stops_with_one_message(tmp_path):
    with pytest.raises(GausstrError) as e:
        run(toy_cfg(), tmp_path, NaNGrad, PoisonedData(bad=range(13)))
    msg = str(e.value)
    assert "training diverged: 5 steps in a row (1-5)" in msg and "NaN/inf" in msg
    assert "train.lr" in msg and "step_00000004.pt" in msg
    # the checkpoints hold the initial (finite) weights: nothing NaN was written
    for _, p in list_checkpoints(tmp_path):
        assert finite(load_train_state(p)["model"])


class InfLoss(Toy):
    """A loss term that is +inf with finite gradients (seen by the loss check only)."""

    def forward(self, batch):
        out = super().forward(batch)
        bad = ~torch.isfinite(batch["x"]).all()
        out["loss_b"] = out["loss_b"] + torch.where(bad, float("inf"), 0.0)
        return out


def test_an_infinite_loss_is_skipped_too(tmp_path):
    data = PoisonedData(bad=[2])
    data.x = torch.where(torch.isnan(data.x), torch.inf, data.x)
    sd = run(toy_cfg("train.max_iters=3"), tmp_path, InfLoss, data)
    assert finite(sd)
    assert any(r.get("skipped") for r in records(tmp_path))


# ---------------------------------------------------------------------------------------------
# 6. collapsed runs: reported on the console and in the log


class Dying(nn.Module):
    """ReLU regression onto negative targets: one huge step sends every pre-activation far below
    0, after which the output and every gradient are exactly 0 (the loss still varies)."""

    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 3)
        self.bias = nn.Parameter(torch.ones(3))

    def forward(self, batch):
        h = torch.relu(self.bias + 0.01 * self.lin(batch["x"]))
        return {"loss": ((h - (-1 - batch["y"].abs())) ** 2).mean()}


class ConstantLoss(Toy):
    """A loss whose value never changes while its gradient is not 0."""

    def forward(self, batch):
        w = self.lin.weight
        return {"loss": 1.0 + (w - w.detach()).sum()}


@pytest.mark.parametrize("model, lr, words", [
    (Dying, "1000.0", "the gradient norm has been exactly 0 for 10 steps"),
    (ConstantLoss, "0.05", "the loss has stayed at 1 for 10 steps"),
])
def test_a_collapsed_run_is_reported(tmp_path, capsys, model, lr, words):
    assert importlib.import_module("gausstr.engine.train").COLLAPSE_STEPS == 10
    run(toy_cfg("train.epochs=5", f"train.lr={lr}", "train.warmup_iters=0",
                "train.weight_decay=0", "train.log_interval=100"), tmp_path, model)
    err = capsys.readouterr().err
    assert "gausstr train: warning: the run looks collapsed" in err and words in err
    assert "the final model is likely useless" in err and "lower train.lr" in err
    warned = [r for r in records(tmp_path) if "warning" in r]
    assert len(warned) == 1 and words in warned[0]["warning"]  # once per streak, logged


def test_a_healthy_run_gives_no_warning(tmp_path, capsys):
    run(toy_cfg("train.epochs=5"), tmp_path)
    assert "warning" not in capsys.readouterr().err
    assert not any("warning" in r or r.get("skipped") for r in records(tmp_path))


# ---------------------------------------------------------------------------------------------
# 4. --resume with changed optimisation settings is refused; the record stays true


@pytest.mark.parametrize("override, words", [
    ("train.lr=0.1", "train.lr: 0.05 in the checkpoint, 0.1 now"),
    ("seed=7", "seed: 0 in the checkpoint, 7 now"),
    ("train.weight_decay=0.5", "train.weight_decay: 0.005 in the checkpoint, 0.5 now"),
    ("train.lr_steps=[1]", "train.lr_steps: [2] in the checkpoint, [1] now"),
    ("train.warmup_iters=9", "train.warmup_iters: 3 in the checkpoint, 9 now"),
    ("train.grad_clip=1.0", "train.grad_clip: 35.0 in the checkpoint, 1.0 now"),
])
def test_resume_with_changed_optimisation_settings_is_refused(tmp_path, override, words):
    run(toy_cfg("train.max_iters=2"), tmp_path)
    before = (tmp_path / "config.yaml").read_text()
    with pytest.raises(GausstrError) as e:
        run(toy_cfg("train.max_iters=4", override), tmp_path, resume=True)
    msg = str(e.value)
    assert words in msg and "step_00000002.pt" in msg and "another --out" in msg
    assert (tmp_path / "config.yaml").read_text() == before  # nothing rewritten
    assert [s for s, _ in list_checkpoints(tmp_path)] == [2]


def test_resume_may_change_the_run_length_and_bookkeeping(tmp_path):
    ref = run(toy_cfg(), tmp_path / "ref")  # 9 steps
    run(toy_cfg("train.max_iters=4", "train.checkpoint_interval=4", "train.log_interval=2"),
        tmp_path / "run")
    resumed = run(toy_cfg(), tmp_path / "run", resume=True)
    assert same(resumed, ref)
    assert "max_iters: 0" in (tmp_path / "run" / "config.yaml").read_text()


# ---------------------------------------------------------------------------------------------
# 5. --resume with nothing readable: refused (naming the files), unless --restart


def test_resume_with_only_unreadable_checkpoints_is_refused_or_restarted(tmp_path, capsys):
    cfg = toy_cfg("train.max_iters=4")
    ref = run(cfg, tmp_path / "ref")
    r = tmp_path / "run"
    run(cfg, r)
    for _, p in list_checkpoints(r):
        p.write_bytes(b"garbage")
    log = (r / "log.jsonl").read_bytes()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one message, no warning per file before it
        with pytest.raises(GausstrError) as e:
            run(cfg, r, resume=True)
    msg = str(e.value)
    assert "none of the 3 checkpoints" in msg
    assert "step_00000004.pt, step_00000003.pt, step_00000002.pt" in msg
    assert "--restart" in msg and "corrupt" in msg
    assert (r / "log.jsonl").read_bytes() == log  # nothing truncated or overwritten
    assert all(p.read_bytes() == b"garbage" for _, p in list_checkpoints(r))
    # explicitly: start again from step 0, the unreadable files set aside
    capsys.readouterr()
    assert same(run(cfg, r, resume=True, restart=True), ref, atol=0)
    assert "starting" in capsys.readouterr().err
    assert sorted(p.name for p in (r / "checkpoints").glob("*.unreadable")) == [
        "step_00000002.pt.unreadable", "step_00000003.pt.unreadable",
        "step_00000004.pt.unreadable"]
    assert [s for s, _ in list_checkpoints(r)] == [4, 3, 2]
    # --restart goes with --resume only
    with pytest.raises(GausstrError, match="--restart only applies with --resume"):
        run(cfg, tmp_path / "other", restart=True)


def test_resume_into_an_empty_or_new_directory_starts_afresh(tmp_path):
    cfg = toy_cfg("train.max_iters=2")
    ref = run(cfg, tmp_path / "ref")
    assert same(run(cfg, tmp_path / "new", resume=True), ref, atol=0)  # preemptible job scripts


@pytest.fixture()
def cli(capsys):
    from gausstr.cli import main

    def err_of(args):
        rc = main(args)
        err = capsys.readouterr().err
        lines = [x for x in err.splitlines() if ": error: " in x]
        assert rc == 2 and len(lines) == 1 and "Traceback" not in err, err
        return lines[0]

    return err_of


def _fake_run(run_dir, cfg, step=2, **changes):
    """A run directory with one training state (no weights needed: refused before loading)."""
    d = config_to_dict(cfg)
    for key, v in changes.items():
        d["train"][key] = v
    save_train_state(run_dir, {"model": {}, "optimizer": {}, "scheduler": {}, "step": step,
                               "epoch": 0, "step_in_epoch": step, "config": d})


def test_cli_resume_refusals_are_one_line(plane_world, tmp_path, cli):
    sets = [x for o in E.tiny_overrides(plane_world) for x in ("--set", o)]
    cfg = load_config("demo", E.tiny_overrides(plane_world))
    base = ["train", "--config", "demo", *sets, "--device", "cpu", "--resume"]
    cases = []  # (run dir, extra args, words)
    a = tmp_path / "lr"
    _fake_run(a, cfg, lr=0.5)
    cases.append((a, [], [f"train.lr: 0.5 in the checkpoint, {cfg.train.lr} now",
                          "another --out"]))
    b = tmp_path / "bad"
    (b / "checkpoints").mkdir(parents=True)
    (b / "checkpoints" / "step_00000002.pt").write_bytes(b"\0" * 10)
    cases.append((b, [], ["none of the 1 checkpoints", "step_00000002.pt", "--restart"]))
    c = tmp_path / "final"
    c.mkdir()
    (c / "model.pt").write_bytes(b"x")
    cases.append((c, [], ["holds a final model.pt but no training checkpoint", "--restart"]))
    cases.append((tmp_path / "x", ["--restart"], ["--restart only applies with --resume"]))
    for run_dir, extra, words in cases:
        args = base + ["--out", str(run_dir)] + extra
        if "--restart" in extra:
            args.remove("--resume")
        msg = cli(args)
        assert msg.startswith("gausstr train: error: ")
        assert all(w in msg for w in words), (msg, words)
    assert (c / "model.pt").read_bytes() == b"x"


# ---------------------------------------------------------------------------------------------
# 11. temporary files of killed writes are removed on start


def _dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_stale_temp_files_are_removed_live_ones_kept(tmp_path):
    dead, live = _dead_pid(), os.getppid()
    names = [f".step_00000006.pt.tmp{dead}", f"..model.tmp{dead}.pt.tmp{dead}",
             f".model.tmp{dead}.pt", f".log.jsonl.tmp{dead}", f".x.tmp{os.getpid()}",
             f".step_00000008.pt.tmp{live}", "model.pt", "notes.tmp123", ".hidden"]
    for n in names:
        (tmp_path / n).write_bytes(b"partial")
    gone = remove_stale_temp_files(tmp_path)
    assert sorted(p.name for p in gone) == sorted(names[:5])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(names[5:])


def test_a_run_cleans_up_what_killed_writes_left(tmp_path, capsys):
    cfg = toy_cfg("train.max_iters=4")
    ref = run(cfg, tmp_path / "ref")
    r = tmp_path / "run"
    run(cfg, r)
    list_checkpoints(r)[0][1].unlink()  # killed while writing step 4
    dead = _dead_pid()
    left = [r / "checkpoints" / f".step_00000004.pt.tmp{dead}", r / f".model.pt.tmp{dead}",
            r / f"..model.tmp{dead}.pt.tmp{dead}", r / f".log.jsonl.tmp{dead}",
            r / "config.yaml.tmp"]
    for p in left:
        p.write_bytes(b"partial")
    capsys.readouterr()
    assert same(run(cfg, r, resume=True), ref, atol=0)
    assert "removed 5 temporary file(s)" in capsys.readouterr().err
    assert not [p for p in r.rglob("*") if ".tmp" in p.name]
    # also where a run was killed before its first checkpoint (a fresh start)
    f = tmp_path / "fresh"
    (f / "checkpoints").mkdir(parents=True)
    (f / "checkpoints" / f".step_00000002.pt.tmp{dead}").write_bytes(b"partial")
    run(cfg, f)
    assert not [p for p in f.rglob("*") if ".tmp" in p.name]


# ---------------------------------------------------------------------------------------------
# 1. NaN / inf pixels in the input maps: masked where they enter (the dataset item), a map with
# no finite value reported; the real model's gradients stay finite


def test_non_finite_map_pixels_are_masked_and_an_all_invalid_map_reported(plane_world, tmp_path):
    from gausstr.data import collate, open_dataset
    from gausstr.model import build_model
    from gausstr.model.criterion import Criterion

    root = tmp_path / "world"
    shutil.copytree(plane_world, root)
    token = "scene-a-0"
    rng = np.random.default_rng(0)
    cams = sorted((root / "depth").glob(f"{token}__*.npy"))
    for i, f in enumerate(cams):  # depth: NaN and -inf pixels (holes); one map all NaN
        d = np.load(f).astype(np.float32)
        d[rng.random(d.shape) < 0.2] = [np.nan, -np.inf][i % 2]
        np.save(f, np.full_like(d, np.nan) if i == 0 else d)
    # (a NaN / inf *feature* is refused by name instead: tests/test_bad_inputs.py)
    cfg = load_config("demo", E.tiny_overrides(root))
    ds = open_dataset(cfg, "train", train=True)
    i = [s["token"] for s in ds.samples].index(token)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        b = collate([ds[i]])
    msgs = [str(x.message) for x in w]
    assert len(msgs) == 1, msgs
    assert any(cams[0].name in m and "depth map" in m and "no finite value" in m
               and cams[0].stem.split("__")[1] in m for m in msgs)
    assert torch.isfinite(b.depth).all() and torch.isfinite(b.features).all()
    v = [c["name"] for c in ds.samples[i]["cams"]].index(cams[0].stem.split("__")[1])
    assert (b.depth[0, v] == 0).all()  # the all-NaN map: no depth anywhere
    assert (b.depth[0] == 0).float().mean() > 0.2  # 20% of the other maps' pixels masked
    torch.manual_seed(0)
    model = build_model(cfg)
    losses = Criterion(cfg)(model(b), b)
    sum(losses.values()).backward()
    norm = torch.nn.utils.clip_grad_norm_(model.parameters(), float("inf"))
    assert all(math.isfinite(float(v.detach())) for v in losses.values())
    assert math.isfinite(float(norm)) and float(norm) > 0
