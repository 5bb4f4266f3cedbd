"""The voxelizer's outputs at chosen voxels only (:func:`voxelize_at`).

A loss that reads a few of the grid's voxels (the 3D loss reads the lifted occupied and free
voxels of a frame, a few per cent of an Occ3D grid) needs the density and features there, not
the whole grid. :func:`voxelize_at` gives exactly what :func:`gausstr.voxelize.voxelize` gives
at those voxels -- the same 3-sigma boxes (:func:`gausstr.voxelize.gaussian_boxes`), the same
``Sigma^-1 = W^T W`` (:func:`gausstr.voxelize.inverse_cholesky`, float64), the same
``eps`` -- with every Gaussian-voxel pair of the chosen voxels evaluated in plain torch ops
(autograd gives the gradients), so its cost grows with the chosen voxels' pairs, not the grid's.

Pairs are found per grid column ``(x, y)``: each Gaussian meets the columns of its box, and in
each column the chosen voxels inside its z-range are one run of the sorted voxel ids (two
binary searches), so nothing is enumerated per box voxel and nothing is grid-sized.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from ..classes import OCC3D_RANGE
from ..errors import GausstrError
from . import DENSITY_EPS, _check_inputs, gaussian_boxes, grid_shape, inverse_cholesky

__all__ = ["voxelize_at"]

_PAIR_CHUNK = 1 << 22  # Gaussian-column pairs expanded at a time (bounds the index memory)


def voxelize_at(means: Tensor, covariances: Tensor, opacities: Tensor,
                features: Tensor | None, voxels: Tensor,
                vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
                eps: float = DENSITY_EPS) -> tuple[Tensor, Tensor | None]:
    """Density and density-weighted mean features of one frame's Gaussians at ``voxels``.

    Args:
        means: ``[N, 3]`` centres (metres, the frame of ``vol_range``).
        covariances: ``[N, 3, 3]`` symmetric positive definite (metres^2; symmetrised).
        opacities: ``[N]``.
        features: ``[N, C]`` or None.
        voxels: ``[K]`` int64 flat voxel ids ``(x * Y + y) * Z + z`` of the grid
            ``grid_shape(vol_range, voxel_size)`` (any order; a repeated id gets the same
            values at each of its positions).
        vol_range, voxel_size, eps: as :func:`gausstr.voxelize.voxelize`.
    Returns:
        ``density [K]`` and ``features [K, C]`` (None without features), in the dtype of
        ``means``: ``voxelize(...)[0].reshape(-1)[voxels]`` and the same rows of its features,
        up to float rounding (the pairs are summed in another order). Differentiable w.r.t.
        means, covariances, opacities and features.
    """
    _check_inputs(means[None], covariances[None], opacities[None],
                  None if features is None else features[None])
    X, Y, Z = grid_shape(vol_range, voxel_size)
    dev = means.device
    dt = means.dtype if means.dtype in (torch.float32, torch.float64) else torch.float32
    voxels = voxels.to(dev, torch.int64).reshape(-1)
    K, N = voxels.numel(), means.shape[0]
    C = 0 if features is None else features.shape[-1]
    if K and (int(voxels.min()) < 0 or int(voxels.max()) >= X * Y * Z):
        raise GausstrError(f"voxelize_at: voxel ids must be in [0, {X * Y * Z}) for the grid "
                           f"{X}x{Y}x{Z}, got [{int(voxels.min())}, {int(voxels.max())}]")
    i_lo, i_hi, valid = gaussian_boxes(means, covariances, vol_range, voxel_size)
    idx = valid.nonzero().squeeze(1)
    pair_v, pair_g = _pairs(voxels, i_lo[idx], i_hi[idx], (X, Y, Z))
    density = means.new_zeros(K, dtype=dt)
    fout = None if features is None else means.new_zeros(K, C, dtype=dt)
    if pair_v.numel() == 0:
        return density, fout
    # the Gaussians that meet a chosen voxel: their set-up only
    used, pair_g = torch.unique(pair_g, return_inverse=True)
    g = idx[used]
    cov = _take(covariances, g).to(torch.float64)
    W = inverse_cholesky(0.5 * (cov + cov.transpose(-1, -2)), g, N).to(dt)  # [G, 3, 3]
    lo = torch.tensor([float(v) for v in vol_range[:3]], dtype=torch.float64, device=dev)
    # offsets from each Gaussian's first box voxel centre (float32 keeps its precision far
    # from the origin), then the voxel's whole-voxel steps from it
    first = (lo + (i_lo[g].to(torch.float64) + 0.5) * float(voxel_size))
    c = (first - _take(means, g).to(torch.float64)).to(dt)  # [G, 3]
    v = voxels[pair_v]
    ijk = torch.stack([v // (Y * Z), (v // Z) % Y, v % Z], 1)
    step = ((ijk - i_lo[g][pair_g]).to(dt) * float(voxel_size))  # [P, 3]
    d = _take(c, pair_g) + step  # voxel centre - mean [P, 3] (metres)
    q = (_take(W, pair_g) @ d[:, :, None])[:, :, 0]  # [P, 3]
    w = _take(_take(opacities, g).to(dt), pair_g) * torch.exp(-0.5 * (q * q).sum(-1))  # [P]
    density = density.index_add(0, pair_v, w)
    if features is None:
        return density, None
    num = fout.index_add(0, pair_v, w[:, None] * _take(_take(features, g).to(dt), pair_g))
    ok = density >= eps
    fout = torch.where(ok[:, None], num / density.clamp_min(eps)[:, None], 0.0)
    return density, fout


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """``x[idx]`` along dim 0 by ``index_select``, whose backward (``index_add_``) adds in a
    fixed order; advanced indexing's backward (``index_put_`` accumulating) adds in an order
    that depends on thread scheduling on CPU, so gradients would not repeat bit for bit."""
    return x.index_select(0, idx)


def _pairs(voxels: Tensor, i_lo: Tensor, i_hi: Tensor, shape) -> tuple[Tensor, Tensor]:
    """``(pair_v [P], pair_g [P])`` int64: every (chosen voxel, Gaussian) pair with the voxel
    inside the Gaussian's box ``i_lo..i_hi [G, 3]`` (inclusive voxel indices); ``pair_v``
    indexes ``voxels``."""
    _, Y, Z = shape
    dev = voxels.device
    e = torch.zeros(0, dtype=torch.int64, device=dev)
    if voxels.numel() == 0 or i_lo.shape[0] == 0:
        return e, e
    sv, order = torch.sort(voxels)  # by column, then z
    nx = i_hi[:, 0] - i_lo[:, 0] + 1
    ny = i_hi[:, 1] - i_lo[:, 1] + 1
    ncol = nx * ny  # [G] columns of each box
    out_v, out_g = [], []
    # Gaussians in chunks of at most _PAIR_CHUNK Gaussian-column pairs
    ends = ncol.cumsum(0)
    g0, G = 0, i_lo.shape[0]
    while g0 < G:
        base = int(ends[g0 - 1]) if g0 else 0
        g1 = max(g0 + 1, int(torch.searchsorted(ends, base + _PAIR_CHUNK, right=True)))
        g1 = min(g1, G)
        gs = torch.arange(g0, g1, device=dev)
        gc = torch.repeat_interleave(gs, ncol[g0:g1])  # the Gaussian of each column pair
        r = torch.arange(gc.numel(), device=dev) - (torch.cumsum(ncol[g0:g1], 0)
                                                      - ncol[g0:g1])[gc - g0]
        cx = i_lo[gc, 0] + r // ny[gc]
        cy = i_lo[gc, 1] + r % ny[gc]
        first = (cx * Y + cy) * Z  # the column's first voxel id
        # the chosen voxels of the column inside the box's z-range: sorted positions [a, b)
        a = torch.searchsorted(sv, first + i_lo[gc, 2])
        n = torch.searchsorted(sv, first + i_hi[gc, 2] + 1) - a
        keep = n > 0
        gc, pos0, n = gc[keep], a[keep], n[keep]
        if gc.numel():
            gp = torch.repeat_interleave(gc, n)
            k = torch.arange(gp.numel(), device=dev) - torch.repeat_interleave(
                torch.cumsum(n, 0) - n, n)
            out_v.append(order[torch.repeat_interleave(pos0, n) + k])
            out_g.append(gp)
        g0 = g1
    if not out_v:
        return e, e
    return torch.cat(out_v), torch.cat(out_g)
