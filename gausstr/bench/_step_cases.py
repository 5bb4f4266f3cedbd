"""The training-step cases of ``gausstr bench model``: one step of a preset on a synthetic
frame, forward and forward + backward, with the time inside the renderer (:func:`step_case`);
the ``demo`` step with each beyond-the-paper loss (:func:`switches_case`); the ``demo`` step
beside busy processes (:func:`compete_case`)."""

from __future__ import annotations

import os
import statistics
import time

import torch

from ..config import load_config
from ..testing import synthetic_batch, with_static_neighbours
from ._processes import busy_processes, stop_processes

__all__ = ["step_case", "SWITCHES", "switches_case", "compete_case"]


class _RenderTimer:
    """Times the criterion's ``render`` calls (forward only, seconds) while installed on the
    instance."""

    def __init__(self, criterion, device: str):
        self.model, self.sync = criterion, device.startswith("cuda")
        self.seconds = 0.0

    def __enter__(self):
        inner = self.model.render

        def timed(*args, **kwargs):
            if self.sync:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            if self.sync:
                torch.cuda.synchronize()
            self.seconds += time.perf_counter() - t0
            return out

        self.model.render = timed  # an instance attribute shadows the method
        return self

    def __exit__(self, *exc):
        del self.model.render


def _step(model, criterion, batch, device: str, backward: bool) -> tuple[float, float]:
    with _RenderTimer(criterion, device) as timer:
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        losses = criterion(model(batch), batch)
        total = sum(losses.values())
        if backward:
            total.backward()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
    model.zero_grad(set_to_none=True)
    return dt, timer.seconds


def _render_alone(model, criterion, batch, device: str, reps: int) -> dict:
    """The renderer by itself on the step's Gaussians: one call per decoder layer with
    ``pca_dim``-wide features, forward and forward + backward (gradients to every input)."""
    from dataclasses import fields, replace

    with torch.no_grad():
        g = model.gaussians(batch)[-1]
    q = model.cfg.pca_dim or model.cfg.feature_dim
    g = replace(g, **{f.name: getattr(g, f.name).detach().float().requires_grad_(True)
                      for f in fields(g)})
    feats = torch.randn(*g.means.shape[:2], q, device=g.means.device, requires_grad=True)
    out = {}
    for key, bw in (("render_forward_s", False), ("render_forward_backward_s", True)):
        ts = []
        for _ in range(reps):
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            for _ in range(model.cfg.num_layers):
                r = criterion.render(batch, g, feats)
                if bw:
                    (r.features.sum() + r.depth.sum()).backward()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t0)
        out[key] = round(min(ts), 4)
    return out


def step_case(name: str, device: str, reps: int, overrides=()) -> dict:
    """One training step of the preset ``name`` (random weights) on :func:`synthetic_batch`:
    forward and forward + backward (min over ``reps`` after a warm-up, seconds), the time inside
    the renderer, the renderer alone, the peak memory."""
    from ..model import build_model, count_parameters
    from ..model.criterion import Criterion
    from . import peak_rss_mb

    cfg = load_config(name, list(overrides) + ["model.vit.checkpoint="])
    torch.manual_seed(0)
    model = build_model(cfg).to(device).train()
    criterion = Criterion(cfg)
    batch = synthetic_batch(cfg, device=device)
    from ..engine.optimiser import amp_dtype

    dtype = amp_dtype(torch.device(device), cfg.train.amp)  # as training would run
    amp = dtype is not None
    res = {"config": name, "image_size": list(batch.image_size), "views": batch.num_views,
           "gaussians_per_frame": batch.num_views * cfg.model.num_queries,
           "trainable_params": count_parameters(model), "amp": str(dtype) if amp else False}
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    with torch.autocast(device_type=torch.device(device).type, dtype=dtype, enabled=amp):
        _step(model, criterion, batch, device, True)  # warm-up
        for key, bw in (("forward", False), ("forward_backward", True)):
            ts, rs = zip(*[_step(model, criterion, batch, device, bw) for _ in range(reps)])
            res[f"{key}_s"] = round(min(ts), 4)
            res[f"{key}_render_s"] = round(min(rs), 4)
        res.update(_render_alone(model, criterion, batch, device, reps))
    if device.startswith("cuda"):
        res["peak_mem_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    else:
        res["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return res


# the demo's training step with each beyond-the-paper loss (label -> overrides of the preset)
_TEMPORAL = ["data.extensions.adjacent=[-1, 1]", "data.extensions.adjacent_maps=true",
             "train.extensions.temporal_weight=0.5"]
SWITCHES = {
    "neither (the demo network, paper losses)": ["train.extensions.lifted_loss_weight=0",
                                                 "train.extensions.temporal_weight=0"],
    "+ 3D loss (the demo preset)": ["train.extensions.temporal_weight=0"],
    "+ temporal (frames -1, +1)": ["train.extensions.lifted_loss_weight=0"] + _TEMPORAL,
    "both": list(_TEMPORAL),
}


def switches_case(device: str = "cpu", reps: int = 3) -> dict:
    """The ``demo`` preset's training step (forward + backward, min over ``reps`` after a
    warm-up) with each of :data:`SWITCHES`, on :func:`synthetic_batch` (with
    :func:`with_static_neighbours` where temporal rendering is on); also the ratio to the
    first."""
    from ..model import build_model
    from ..model.criterion import Criterion

    rows = {}
    for label, over in SWITCHES.items():
        cfg = load_config("demo", over)
        torch.manual_seed(0)
        model = build_model(cfg).to(device).train()
        criterion = Criterion(cfg)
        batch = synthetic_batch(cfg, device=device)
        if cfg.train.extensions.temporal_weight > 0:
            batch = with_static_neighbours(batch)
        _step(model, criterion, batch, device, True)  # warm-up
        ts = [_step(model, criterion, batch, device, True)[0] for _ in range(reps)]
        rows[label] = {"step_s": round(min(ts), 4), "overrides": over}
    base = next(iter(rows.values()))["step_s"]
    for r in rows.values():
        r["ratio"] = round(r["step_s"] / base, 2)
    return {"threads": torch.get_num_threads(), "steps": rows}


def compete_case(n: int, rounds: int = 3, steps: int = 3, threads: int | None = None) -> dict:
    """The demo preset's training step idle and beside ``n`` busy processes (``while True:
    pass``, started and killed here), alternating ``rounds`` times, ``steps`` steps each:
    medians and their ratio."""
    from ..model import build_model
    from ..model.criterion import Criterion

    cfg = load_config("demo")
    torch.manual_seed(0)
    model = build_model(cfg).train()
    criterion = Criterion(cfg)
    batch = synthetic_batch(cfg)
    _step(model, criterion, batch, "cpu", True)  # warm-up
    idle, busy = [], []
    for _ in range(rounds):
        idle += [_step(model, criterion, batch, "cpu", True)[0] for _ in range(steps)]
        procs = busy_processes(n)
        try:
            time.sleep(0.3)
            busy += [_step(model, criterion, batch, "cpu", True)[0] for _ in range(steps)]
        finally:
            stop_processes(procs)
    med = statistics.median
    return {"competitors": n, "threads": torch.get_num_threads(),
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "(unset: spin)"),
            "idle_s": round(med(idle), 3), "compete_s": round(med(busy), 3),
            "ratio": round(med(busy) / med(idle), 2),
            "idle_s_all": [round(t, 3) for t in idle], "compete_s_all": [round(t, 3) for t in busy]}
