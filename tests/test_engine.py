"""Training loop, checkpointing and resume (a tiny stand-in model), then the real pipeline
(`demo` model at tiny size on a tiny synthetic dataset): train -> eval / predict / baselines."""

import json
import math
import warnings

import pytest
import torch
from torch import nn

from gausstr.checkpointing import list_checkpoints, load_train_state
from gausstr.config import load_config
from gausstr.engine import lr_factor, train
from gausstr.engine.train import EpochSampler
from gausstr.errors import GausstrError

# ---------------------------------------------------------------------------------------------
# a stand-in model with the interface of GaussTR: model(batch) -> dict of scalar losses, with a
# random draw in every forward (like the reference points) and dropout


class Toy(nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = nn.Linear(4, 3)
        self.drop = nn.Dropout(0.3)

    def forward(self, batch):
        x = batch["x"] + 0.1 * torch.rand(batch["x"].shape)  # random "reference points"
        h = self.drop(self.lin(x))
        return {"loss_a": ((h - batch["y"]) ** 2).mean(), "loss_b": 0.1 * h.abs().mean()}


class ToyData(torch.utils.data.Dataset):
    """Items with a random augmentation drawn at load time (like a random crop)."""

    def __init__(self, n=13):
        g = torch.Generator().manual_seed(0)
        self.x = torch.randn(n, 4, generator=g)
        self.y = torch.randn(n, 3, generator=g)

    def __len__(self):
        return len(self.x)

    def __getitem__(self, i):
        return {"x": self.x[i] + 0.05 * torch.randn(4), "y": self.y[i]}


def toy_collate(items):
    return {k: torch.stack([it[k] for it in items]) for k in items[0]}


def toy_cfg(*extra):
    return load_config("demo", ["train.epochs=3", "train.checkpoint_interval=2",
                                "train.log_interval=1", "train.lr_steps=[2]",
                                "train.warmup_iters=3", "train.lr=0.05", "data.batch_size=2",
                                "train.accumulate=2", "train.keep_checkpoints=0",
                                "data.num_workers=0", *extra])


def run_toy(cfg, out, resume=False):
    torch.manual_seed(123)  # must not matter: train() seeds everything itself
    model = Toy()
    train(cfg, out, resume=resume, device="cpu", model=model, dataset=ToyData(),
          collate_fn=toy_collate, progress=False, final_checkpoint=False)
    return model.state_dict()


def same(a, b, atol=1e-7):
    return all(torch.allclose(a[k], b[k], atol=atol, rtol=0) for k in a)


def test_lr_schedule():
    tc = load_config("demo", ["train.warmup_iters=10", "train.warmup_ratio=0.001",
                              "train.lr_steps=[2, 3]"]).train
    assert lr_factor(0, tc, 100) == pytest.approx(0.001)
    assert lr_factor(5, tc, 100) == pytest.approx(0.001 + 0.999 * 0.5)
    assert lr_factor(10, tc, 100) == 1.0
    assert lr_factor(199, tc, 100) == 1.0
    assert lr_factor(200, tc, 100) == pytest.approx(0.1)
    assert lr_factor(300, tc, 100) == pytest.approx(0.01)


def test_epoch_sampler_splits_the_global_batch_across_ranks():
    one = list(EpochSampler(13, 1, 0, 0, 1, 4, 1, 0, 3))
    two = [list(EpochSampler(13, 1, 0, r, 2, 2, 1, 0, 3)) for r in range(2)]
    assert [k for b in one for k in b] == [k for s in range(3) for r in range(2)
                                           for k in two[r][s]]
    idx = [i for b in one for i, _ in b]
    assert len(set(idx)) == 12 and all(0 <= i < 13 for i in idx)
    assert one != list(EpochSampler(13, 2, 0, 0, 1, 4, 1, 0, 3))  # new order each epoch
    # resuming at step 1 gives the tail of the same epoch
    assert list(EpochSampler(13, 1, 0, 0, 1, 4, 1, 1, 3)) == one[1:]


def test_training_is_seeded_and_writes_logs_and_checkpoints(tmp_path):
    cfg = toy_cfg()
    a = run_toy(cfg, tmp_path / "a")
    b = run_toy(cfg, tmp_path / "b")
    assert same(a, b, atol=0)
    steps = [s for s, _ in list_checkpoints(tmp_path / "a")]
    # 13 frames, global batch 4 -> 3 steps per epoch, 9 steps: every 2 steps + epoch ends
    assert sorted(steps) == [2, 3, 4, 6, 8, 9]
    st = load_train_state(list_checkpoints(tmp_path / "a")[0][1])
    assert st["step"] == 9 and st["epoch"] == 3 and st["steps_per_epoch"] == 3
    assert {"torch", "numpy", "python"} <= set(st["rng"])
    assert st["config"]["train"]["epochs"] == 3
    recs = [json.loads(x) for x in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == list(range(1, 10))
    assert all(math.isfinite(r["loss"]) and r["loss"] == pytest.approx(r["loss_a"] + r["loss_b"])
               for r in recs)
    # warm-up then x0.1 at epoch 2
    assert recs[0]["lr"] == pytest.approx(0.05 * 1e-3)
    assert recs[3]["lr"] == pytest.approx(0.05) and recs[6]["lr"] == pytest.approx(0.005)
    assert (tmp_path / "a" / "config.yaml").exists()
    assert not [p for p in (tmp_path / "a").rglob("*") if ".tmp" in p.name]


def test_resume_after_kill_matches_uninterrupted(tmp_path):
    cfg = toy_cfg()
    ref = run_toy(cfg, tmp_path / "ref")
    run = tmp_path / "run"
    run_toy(cfg, run)
    # simulate a kill during step 6: later checkpoints never written, a half-written log line
    for s, p in list_checkpoints(run):
        if s > 4:
            p.unlink()
    with open(run / "log.jsonl", "a") as f:
        f.write('{"step": 5, "lo')
    (run / "checkpoints" / ".step_00000006.pt.tmp999").write_bytes(b"partial")
    resumed = run_toy(cfg, run, resume=True)
    assert same(resumed, ref)
    recs = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs] == list(range(1, 10))


def test_resume_mid_epoch_and_corrupt_newest_checkpoint_is_skipped(tmp_path):
    cfg = toy_cfg()
    ref = run_toy(cfg, tmp_path / "ref")
    run = tmp_path / "run"
    run_toy(cfg, run)
    for s, p in list_checkpoints(run):
        if s > 8:
            p.unlink()
        if s == 8:  # newest one truncated (disk full, copied badly, ...)
            p.write_bytes(p.read_bytes()[:200])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        resumed = run_toy(cfg, run, resume=True)  # from step 6 (mid-epoch 2)
    assert any("corrupt" in str(x.message) for x in w)
    assert same(resumed, ref)


def test_fresh_run_into_used_dir_is_refused(tmp_path):
    cfg = toy_cfg("train.max_iters=2")
    run_toy(cfg, tmp_path)
    with pytest.raises(GausstrError, match="--resume"):
        run_toy(cfg, tmp_path)


def test_resume_with_another_model_config_is_refused(tmp_path):
    run_toy(toy_cfg("train.max_iters=2"), tmp_path)
    with pytest.raises(GausstrError, match="model.embed_dim"):
        run_toy(toy_cfg("train.max_iters=4", "model.embed_dim=32"), tmp_path, resume=True)


def test_too_little_data_for_one_batch(tmp_path):
    with pytest.raises(GausstrError, match="global batch"):
        run_toy(toy_cfg("data.batch_size=8"), tmp_path)


def test_gradient_accumulation_equals_a_bigger_batch(tmp_path):
    a = run_toy(toy_cfg("data.batch_size=2", "train.accumulate=2"), tmp_path / "a")
    b = run_toy(toy_cfg("data.batch_size=4", "train.accumulate=1"), tmp_path / "b")
    assert same(a, b, atol=1e-6)
