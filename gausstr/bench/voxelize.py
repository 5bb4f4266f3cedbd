"""``gausstr bench voxelize``: our chunked voxelizer against a per-Gaussian Python loop.

Set-up: 1800 Gaussians per frame shaped like GaussTR's (centres uniform in the Occ3D volume,
per-axis standard deviations uniform in [0.1, 2] m, uniformly random rotations, opacities
uniform in [0.05, 1]), 21 prompt channels (softmax probabilities of random logits), the full
200 x 200 x 16 grid. ``--quick``: 200 Gaussians.

Reported per device: wall time of ours (best of a few runs) and of the loop reference (one
Python iteration per Gaussian over its 3-sigma box, the way the reference implementation does
it: :func:`loop_voxelize`), their ratio, the max abs difference of density and features, the
peak memory of each (CPU: growth of the process's peak RSS, so the first one measured sets it;
CUDA: ``torch.cuda.max_memory_allocated``), and the number of Gaussian-voxel pairs.
"""

from __future__ import annotations

import gc
import math
import time

import torch

from ..classes import OCC3D_RANGE
from ..geometry import covariance
from ..voxelize import gaussian_boxes, grid_shape, voxelize
from . import peak_rss_mb

__all__ = ["run", "loop_voxelize", "make_gaussians"]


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


def loop_voxelize(means, covariances, opacities, features=None, vol_range=OCC3D_RANGE,
                  voxel_size=0.4, eps=1e-6):
    """The reference implementation's algorithm: one Python iteration per Gaussian, dense torch
    ops over its 3-sigma box (same box rule as :func:`gausstr.voxelize.voxelize`).
    Shapes as in ``voxelize``; returns ``(density [B,X,Y,Z], features [B,X,Y,Z,C] | None)``."""
    B, N = means.shape[:2]
    X, Y, Z = grid_shape(vol_range, voxel_size)
    dt, dev = means.dtype, means.device
    lo = torch.tensor(vol_range[:3], dtype=dt, device=dev)
    axes = [lo[a] + (torch.arange(n, dtype=dt, device=dev) + 0.5) * voxel_size
            for a, n in enumerate((X, Y, Z))]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # [X, Y, Z, 3]
    C = 0 if features is None else features.shape[-1]
    density = torch.zeros(B, X, Y, Z, dtype=dt, device=dev)
    fnum = torch.zeros(B, X, Y, Z, C, dtype=dt, device=dev)
    i_lo, i_hi, valid = gaussian_boxes(means, covariances, vol_range, voxel_size)
    i_lo, i_hi, valid = i_lo.tolist(), i_hi.tolist(), valid.tolist()
    for b in range(B):
        for g in range(N):
            if not valid[b][g]:
                continue
            sl = tuple(slice(a, e + 1) for a, e in zip(i_lo[b][g], i_hi[b][g]))
            diff = centres[sl] - means[b, g]
            prec = torch.linalg.inv(covariances[b, g])
            maha = (diff.unsqueeze(-2) @ prec @ diff.unsqueeze(-1)).squeeze(-1).squeeze(-1)
            d = opacities[b, g] * torch.exp(-0.5 * maha)
            density[(b, *sl)] += d
            if C:
                fnum[(b, *sl)] += d.unsqueeze(-1) * features[b, g]
    if not C:
        return density, None
    ok = density >= eps
    return density, torch.where(ok[..., None], fnum / density.clamp_min(eps)[..., None], 0.0)


def _measure(fn, device, repeats):
    """(best wall time s, peak memory MiB, output)."""
    gc.collect()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        rss0 = peak_rss_mb()
    best, out = math.inf, None
    for _ in range(repeats):
        out = None
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        out = fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    if device.startswith("cuda"):
        mem = (torch.cuda.max_memory_allocated() - base) / 2**20
    else:
        mem = peak_rss_mb() - rss0
    return best, mem, out


def run(args) -> dict:
    device = getattr(args, "device", None) or "cpu"
    quick = bool(getattr(args, "quick", False))
    n = 200 if quick else 1800
    cap = 512
    means, cov, opac, probs = [t.to(device) for t in make_gaussians(n, 21)]
    i_lo, i_hi, valid = gaussian_boxes(means, cov)
    pairs = int(((i_hi - i_lo + 1).prod(-1) * valid).sum())
    result = {"gaussians": n, "channels": 21, "grid": list(grid_shape()), "pairs": pairs,
              "memory_cap_mb": cap, "threads": torch.get_num_threads()}
    rss_start = peak_rss_mb()
    # ours first (its peak RSS growth is then not hidden by the loop's)
    t_ours, mem_ours, (d1, f1) = _measure(
        lambda: voxelize(means, cov, opac, probs, memory_cap_mb=cap), device, 3)
    t_loop, mem_loop, (d0, f0) = _measure(
        lambda: loop_voxelize(means, cov, opac, probs), device, 1)
    result.update({
        "ours_s": round(t_ours, 4), "loop_s": round(t_loop, 4),
        "speedup": round(t_loop / t_ours, 2),
        "ours_peak_mb": round(mem_ours, 1), "loop_peak_mb": round(mem_loop, 1),
        "process_peak_rss_mb": round(peak_rss_mb(), 1), "rss_before_mb": round(rss_start, 1),
        "max_abs_diff_density": float((d1 - d0).abs().max()),
        "max_abs_diff_features": float((f1 - f0).abs().max()),
        "max_density": float(d0.max()),
    })
    # with gradients (forward + backward)
    m = means.clone().requires_grad_()
    c = cov.clone().requires_grad_()
    o = opac.clone().requires_grad_()
    p = probs.clone().requires_grad_()

    def fwd_bwd():
        d, f = voxelize(m, c, o, p, memory_cap_mb=cap)
        (d.sum() + f.sum()).backward()
        return None

    t_grad, mem_grad, _ = _measure(fwd_bwd, device, 1)
    result.update({"ours_fwd_bwd_s": round(t_grad, 4), "ours_fwd_bwd_peak_mb": round(mem_grad, 1)})
    return result
