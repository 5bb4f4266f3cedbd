"""Mixed precision through training's own code path on the CPU (``train.amp``: ``bfloat16`` /
``float16`` on any device): a step of the real network under bfloat16 autocast, and the float16
loss scaler skipping a step whose gradients overflow."""

from __future__ import annotations

import json
import math

import pytest
import torch

from gausstr.config import ConfigError, load_config
from gausstr.engine import train
from gausstr.engine.optimiser import amp_dtype
from gausstr.engine.train_state import list_checkpoints, load_train_state
from tests import test_engine as E
from tests.test_engine import Toy, ToyData, tiny_overrides, toy_cfg, toy_collate

plane_world = E.plane_world
pytestmark = pytest.mark.usefixtures("single_thread")


def test_amp_setting_picks_the_autocast_dtype():
    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    assert amp_dtype(cpu, True) is None  # true: mixed precision on CUDA only, as before
    assert amp_dtype(cpu, False) is None and amp_dtype(cuda, False) is None
    assert amp_dtype(cpu, "bfloat16") is torch.bfloat16
    assert amp_dtype(cpu, "float16") is torch.float16
    with pytest.raises(ConfigError, match=r"train\.amp='half'"):
        load_config("demo", ["train.amp=half"])


def test_a_bfloat16_step_of_the_network_on_cpu(plane_world, tmp_path):
    """The real GaussTR trains two steps under bfloat16 autocast: the neck runs in bfloat16,
    the losses stay finite and every trained parameter moves."""
    from gausstr.model import build_model

    cfg = load_config("demo", tiny_overrides(plane_world) + ["train.amp=bfloat16",
                                                             "train.max_iters=2"])
    torch.manual_seed(0)
    model = build_model(cfg)
    before = {k: v.detach().clone() for k, v in model.named_parameters() if v.requires_grad}
    dtypes = []
    model.neck.register_forward_hook(lambda m, i, o: dtypes.append(o[0].dtype))
    train(cfg, tmp_path, device="cpu", model=model, progress=False)
    assert dtypes and all(d == torch.bfloat16 for d in dtypes)
    recs = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert len(recs) == 2 and all(math.isfinite(r["loss"]) and not r.get("skipped")
                                  for r in recs)
    moved = [k for k, v in model.named_parameters()
             if v.requires_grad and not torch.equal(v.detach(), before[k])]
    assert len(moved) == len(before)  # the optimizer applied both steps to every parameter


class _InfOnCall(torch.autograd.Function):
    """Identity whose backward returns inf on the ``bad``-th backward pass."""

    calls = 0
    bad = 3  # step 2's first pass (2 frames a step, one forward pass each)

    @staticmethod
    def forward(ctx, x):
        return x.view_as(x)

    @staticmethod
    def backward(ctx, g):
        _InfOnCall.calls += 1
        return g * math.inf if _InfOnCall.calls == _InfOnCall.bad else g


class OverflowToy(Toy):
    def forward(self, batch):
        out = super().forward(batch)
        return {k: _InfOnCall.apply(v) if k == "loss_a" else v for k, v in out.items()}


def test_float16_loss_scaler_skips_the_overflowing_step_on_cpu(tmp_path):
    """Under float16 the scaler sees the injected inf: that step changes no weight, is logged as
    skipped, and the scale halves; the steps around it apply."""
    _InfOnCall.calls = 0
    cfg = toy_cfg("train.amp=float16", "train.max_iters=3", "train.checkpoint_interval=1",
                  "train.accumulate=1", "train.keep_checkpoints=0")
    torch.manual_seed(0)
    model = OverflowToy()
    # losses x 1e-3: at the scaler's first scale (2**16) the float16 gradients of the plain
    # toy losses overflow by themselves; scaled down, only the injected inf does
    train(cfg, tmp_path, device="cpu", model=model,
          criterion=lambda out, batch: {k: 1e-3 * v for k, v in out.items()},
          dataset=ToyData(), collate_fn=toy_collate, progress=False, final_checkpoint=False)
    recs = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert [bool(r.get("skipped")) for r in recs] == [False, True, False]
    states = {s: load_train_state(p) for s, p in list_checkpoints(tmp_path)}
    scale = {s: st["scaler"]["scale"] for s, st in states.items()}
    assert scale[2] == scale[1] / 2 and scale[3] == scale[2]  # halved once, at the bad step
    w1, w2 = states[1]["model"]["lin.weight"], states[2]["model"]["lin.weight"]
    assert torch.equal(w1, w2)  # the overflowing step applied nothing
    assert not torch.equal(w2, states[3]["model"]["lin.weight"])  # the next one did
