"""``gausstr bench voxelize``: our chunked voxelizer against a per-Gaussian Python loop.

Set-up: 1800 Gaussians per frame shaped like GaussTR's (centres uniform in the Occ3D volume,
uniformly random rotations, opacities uniform in [0.05, 1]), 21 prompt channels (softmax
probabilities of random logits), the full 200 x 200 x 16 grid, memory cap 512 MiB. Two size
cases: "large", per-axis standard deviations uniform in [0.1, 2] m, and "small", in
[0.05, 1] m (1-sigma diameters of 0.1-2 m). ``--quick``: 200 Gaussians, the large case only.

Reported per case: wall and process CPU time of ours and of the loop reference (one Python
iteration per Gaussian over its 3-sigma box, with all of that Gaussian's work inside its
iteration, the way the reference implementation's ``splat_into_3d`` does it:
:func:`gausstr.voxelize.reference.loop_voxelize`, float32), their ratios, and the same for
a lighter loop whose boxes are computed before it (``loop_batched_boxes``); each the best
over 3 interleaved rounds
(ours: best of 3 runs per round; the loops: 1 run per round); the output
check "same output within 1e-5": ours (float32) against the loop reference run again in float64
(untimed), density error relative to the max density and the features' max abs error (the
float32 loop's own rounding exceeds 1e-5, so it cannot serve as the yardstick); the max abs
difference between the two float32 outputs and each one's error against ours in float64 (max
relative to the max density, and the features' max abs error on voxels with density > 0.04);
the peak memory
of one call of each, measured in a fresh process above its level before the call (CPU:
sampled resident set size; CUDA: ``torch.cuda.max_memory_allocated``); ours with gradients
(forward + backward); and the number of Gaussian-voxel pairs. The 1-minute load
average is recorded because on a shared machine it dominates the wall times.

The measurements behind the CPU design of :mod:`gausstr.voxelize` (numpy shims, one torch
thread with Python workers, kept scratch buffers, huge-page output grids, the row-by-row gather)
are in docs/performance.md ("Voxelizer design measurements"). The CUDA path (the same torch
code, without the numpy shims) is covered by the ``cuda``-marked ``test_cuda_matches_cpu``;
``--device cuda`` benchmarks it.
"""

from __future__ import annotations

import contextlib
import gc
import math
import os
import time

import torch

from ..classes import OCC3D_RANGE
from ..geometry import covariance
from ..voxelize import gaussian_boxes, grid_shape, voxelize
from ..voxelize.reference import loop_voxelize
from . import peak_rss_mb

__all__ = ["run", "make_gaussians"]


def make_gaussians(n: int = 1800, channels: int = 21, seed: int = 0, batch: int = 1,
                   vol_range=OCC3D_RANGE, scale_range=(0.1, 2.0), dtype=torch.float32):
    """Random GaussTR-like Gaussians: (means [B,n,3], covariances [B,n,3,3], opacities [B,n],
    probabilities [B,n,channels]); metres."""
    gen = torch.Generator().manual_seed(seed)
    lo = torch.tensor(vol_range[:3], dtype=torch.float64)
    hi = torch.tensor(vol_range[3:], dtype=torch.float64)
    means = lo + torch.rand(batch, n, 3, generator=gen, dtype=torch.float64) * (hi - lo)
    a, b = scale_range
    scales = a + torch.rand(batch, n, 3, generator=gen, dtype=torch.float64) * (b - a)
    quats = torch.randn(batch, n, 4, generator=gen, dtype=torch.float64)
    quats = quats / quats.norm(dim=-1, keepdim=True)
    cov = covariance(scales, quats)
    opac = 0.05 + 0.95 * torch.rand(batch, n, generator=gen, dtype=torch.float64)
    probs = torch.randn(batch, n, channels, generator=gen, dtype=torch.float64).mul(3).softmax(-1)
    return means.to(dtype), cov.to(dtype), opac.to(dtype), probs.to(dtype)


class _PeakRSS:
    """Peak resident memory (MiB) of this process while the block runs, above its level at the
    start: /proc/self/statm sampled every 2 ms by a thread (Linux; else ru_maxrss growth)."""

    def __enter__(self):
        import threading

        self.base = self.peak = self._rss()
        self._stop = threading.Event()
        self._t = None
        if self.base is not None:
            self._t = threading.Thread(target=self._run, daemon=True)
            self._t.start()
        else:
            self._ru = peak_rss_mb()
        return self

    @staticmethod
    def _rss():
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
        except (OSError, ValueError, IndexError):
            return None

    def _run(self):
        while not self._stop.wait(0.002):
            r = self._rss()
            if r is not None and r > self.peak:
                self.peak = r

    def __exit__(self, *exc):
        if self._t is not None:
            self._stop.set()
            self._t.join()
            r = self._rss()
            if r is not None:
                self.peak = max(self.peak, r)
            self.mb = self.peak - self.base
        else:
            self.mb = peak_rss_mb() - self._ru
        return False


def _measure(fn, device, repeats, memory=False):
    """(best wall time s, peak memory MiB above the start (None unless ``memory``), output of
    the last run, best process CPU time s). The CPU memory sampler is a Python thread that
    wakes every 2 ms and takes the GIL, so it is off for the timed runs (it slowed both
    implementations on the shared 2-core machine); memory is measured separately, in a fresh
    process (:func:`_child_peak`)."""
    gc.collect()
    cuda = device.startswith("cuda")
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    best, best_cpu, out = math.inf, math.inf, None
    with (_PeakRSS() if memory and not cuda else contextlib.nullcontext()) as rss:
        for _ in range(repeats):
            out = None
            if cuda:
                torch.cuda.synchronize()
            t0, c0 = time.perf_counter(), time.process_time()
            out = fn()
            if cuda:
                torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t0)
            best_cpu = min(best_cpu, time.process_time() - c0)
    mem = ((torch.cuda.max_memory_allocated() - base) / 2**20 if cuda
           else rss.mb if memory else None)
    return best, mem, out, best_cpu


def _child_peak(method: str, n: int, scale_range, cap: float, device: str) -> float | None:
    """Peak memory (MiB) of one call of ``method`` ("ours", "ours_grad", "loop") in a fresh
    Python process, above that process's level just before the call (CPU: sampled RSS; CUDA:
    max_memory_allocated). A fresh process keeps earlier runs' freed-but-cached memory out."""
    import json
    import subprocess
    import sys

    code = ("import json, torch; from gausstr.bench.voxelize import _child_main; "
            f"print(json.dumps(_child_main({method!r}, {n}, {tuple(scale_range)!r}, {cap}, "
            f"{device!r})))")
    try:
        out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True,
                             text=True, timeout=900, check=True,
                             env={**os.environ, "OMP_NUM_THREADS": str(torch.get_num_threads())})
        return json.loads(out.stdout.strip().splitlines()[-1])["peak_mb"]
    except (subprocess.SubprocessError, ValueError, KeyError, IndexError):
        return None


def _child_main(method, n, scale_range, cap, device):
    means, cov, opac, probs = [t.to(device) for t in make_gaussians(n, 21,
                                                                     scale_range=scale_range)]
    if method == "ours_grad":
        means, cov, opac, probs = (t.requires_grad_() for t in (means, cov, opac, probs))

    def fn():
        if method == "loop":
            return loop_voxelize(means, cov, opac, probs)
        d, f = voxelize(means, cov, opac, probs, memory_cap_mb=cap)
        if method == "ours_grad":
            (d.sum() + f.square().sum()).backward()
        return d, f

    gc.collect()
    _, mem, _, _ = _measure(fn, device, 1, memory=True)
    return {"peak_mb": round(mem, 1)}


def _case(device, n, scale_range, cap, rounds, grad):
    means, cov, opac, probs = [t.to(device) for t in make_gaussians(n, 21,
                                                                     scale_range=scale_range)]
    i_lo, i_hi, valid = gaussian_boxes(means, cov)
    pairs = int(((i_hi - i_lo + 1).prod(-1) * valid).sum())
    res = {"scales_m": list(scale_range), "pairs": pairs}
    voxelize(means, cov, opac, probs, memory_cap_mb=cap)  # warm-up
    # interleaved rounds, the best of each method over all of them: a slow spell of the
    # machine then hits both implementations instead of only the one running at the time
    t_ours = c_ours = t_loop = c_loop = t_lb = c_lb = math.inf
    for _ in range(rounds):
        d1 = f1 = d0 = f0 = None  # (the outputs of the last round are kept)
        t, _, (d1, f1), c = _measure(
            lambda: voxelize(means, cov, opac, probs, memory_cap_mb=cap), device, 3)
        t_ours, c_ours = min(t_ours, t), min(c_ours, c)
        t, _, (d0, f0), c = _measure(lambda: loop_voxelize(means, cov, opac, probs), device, 1)
        t_loop, c_loop = min(t_loop, t), min(c_loop, c)
        t, _, _, c = _measure(lambda: loop_voxelize(means, cov, opac, probs, boxes="batched"),
                              device, 1)
        t_lb, c_lb = min(t_lb, t), min(c_lb, c)
    # float64 ground truth: ours in float64 (checked against a brute force in the tests)
    d64, f64 = voxelize(means.double(), cov.double(), opac.double(), probs.double(),
                        memory_cap_mb=cap)
    # the output check: the loop reference itself in float64 (untimed; its float32 rounding
    # alone reaches ~1.7e-5 of the max density, above the 1e-5 tolerance)
    dl64, fl64 = loop_voxelize(means.double(), cov.double(), opac.double(), probs.double())
    scale = float(d64.abs().max())
    occ = d64 > 0.04

    def rel(a, b):
        return float((a.double() - b).abs().max()) / max(scale, 1e-30)

    def fdiff(a, b):
        return float((a.double() - b)[occ].abs().max()) if occ.any() else 0.0

    res.update({
        "ours_s": round(t_ours, 4), "loop_s": round(t_loop, 4),
        "speedup": round(t_loop / t_ours, 2),
        "ours_cpu_s": round(c_ours, 4), "loop_cpu_s": round(c_loop, 4),
        "speedup_cpu_time": round(c_loop / c_ours, 2),
        "loop_batched_boxes_s": round(t_lb, 4),
        "speedup_vs_loop_batched_boxes": round(t_lb / t_ours, 2),
        "loop_batched_boxes_cpu_s": round(c_lb, 4),
        "max_abs_diff_density_ours_vs_loop": float((d1 - d0).abs().max()),
        "max_abs_diff_features_ours_vs_loop": float((f1 - f0).abs().max()),
        "max_density": scale,
        "same_output_check": "ours (float32) vs loop reference in float64, max abs error / "
                             "max density (density) and max abs error (features)",
        "max_rel_err_density_ours_vs_loop64": rel(d1, dl64),
        "max_abs_err_features_ours_vs_loop64": float((f1.double() - fl64).abs().max()),
        "within_1e-5": rel(d1, dl64) <= 1e-5 and float((f1.double() - fl64).abs().max()) <= 1e-5,
        "float64_max_rel_err_density_ours": rel(d1, d64),
        "float64_max_rel_err_density_loop": rel(d0, d64),
        "float64_max_abs_err_features_occupied_ours": fdiff(f1, f64),
        "float64_max_abs_err_features_occupied_loop": fdiff(f0, f64),
    })
    del d0, f0, d1, f1, d64, f64, dl64, fl64
    if grad:
        m, c, o, p = (t.clone().requires_grad_() for t in (means, cov, opac, probs))

        def fwd_bwd():
            d, f = voxelize(m, c, o, p, memory_cap_mb=cap)
            (d.sum() + f.square().sum()).backward()

        t_grad, _, _, _ = _measure(fwd_bwd, device, 1)
        res["ours_fwd_bwd_s"] = round(t_grad, 4)
    for method in ("ours", "loop") + (("ours_grad",) if grad else ()):
        res[f"{method}_peak_mb"] = _child_peak(method, n, scale_range, cap, device)
    return res


def run(args) -> dict:
    device = getattr(args, "device", None) or "cpu"
    quick = bool(getattr(args, "quick", False))
    n = 200 if quick else 1800
    cap = 512
    cases = {"large": (0.1, 2.0)} if quick else {"large": (0.1, 2.0), "small": (0.05, 1.0)}
    result = {"gaussians": n, "channels": 21, "grid": list(grid_shape()),
              "memory_cap_mb": cap, "torch_threads": torch.get_num_threads(),
              "load_average_1min": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg")
              else None,
              "note": "large: per-axis std 0.1-2 m; small: 0.05-1 m (1-sigma diameters 0.1-2 m); "
                      "times are the best over 3 interleaved rounds of (ours 3 runs, loop 1 "
                      "run, loop with batched boxes 1 run); loop = per-Gaussian work inside "
                      "each iteration as in the authors' splat_into_3d"}
    for name, sr in cases.items():
        result[name] = _case(device, n, sr, cap, 1 if quick else 3, grad=True)
    result["load_average_1min_end"] = (round(os.getloadavg()[0], 2)
                                       if hasattr(os, "getloadavg") else None)
    return result
