"""Exact, chunked, differentiable voxelization of 3D Gaussians into a dense grid.

Every Gaussian ``g`` (centre ``mu``, covariance ``Sigma``, opacity ``o``) adds

    o * exp(-0.5 * (x - mu)^T Sigma^-1 (x - mu))

to the centres ``x = lo + (i + 0.5) * s`` of the voxels inside its 3-sigma box, and the voxel's
feature is the density-weighted mean of the Gaussians' features. The box is, per axis
(``sigma = sqrt(diag Sigma)``, ``clamp`` to ``[lo, hi]`` of the volume, ``n`` voxels on the axis)::

    i_lo = floor((clamp(mu - 3 sigma) - lo) / s),  i_hi = min(floor((clamp(mu + 3 sigma) - lo) / s), n - 1)

both inclusive. The upper index is clipped to ``n - 1`` because a bound clamped to the max face
``hi`` lands on ``floor((hi - lo) / s) = n``, one past the last voxel (this is what the reference's
Python slice ``i_lo:i_hi + 1`` does implicitly). A Gaussian whose box misses the half-open volume
``[lo, hi)`` on any axis (``mu + 3 sigma < lo`` or ``mu - 3 sigma >= hi``) contributes nothing.
Each Gaussian covers its *whole* box with the full anisotropic Gaussian (no fixed neighbourhood).

Implementation: all (Gaussian, voxel) pairs are enumerated implicitly (a Gaussian's box is a
``nx x ny x nz`` block, its pairs are numbered in C order), the pair range is cut into chunks whose
working memory stays under ``memory_cap_mb`` (:func:`plan_chunks`; a huge Gaussian simply spans
several chunks), and each chunk is evaluated vectorised and scattered into the flat grid
(``index_add_`` for the density; a CSR sparse product on CPU / ``index_add_`` on CUDA for the
features). A custom autograd function recomputes the chunks in the backward pass, so gradients
to means, covariances, opacities and features cost no stored per-pair memory either.
Per-Gaussian set-up (box, Cholesky factor of ``Sigma``) runs in float64; the per-pair work runs
in the input's dtype, with offsets taken relative to each box's first voxel so that float32
keeps its precision far from the origin.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from .classes import OCC3D_RANGE
from .errors import GausstrError

__all__ = [
    "voxelize", "filter_gaussians", "grid_shape", "voxel_centers", "gaussian_boxes",
    "plan_chunks", "pair_bytes", "DENSITY_EPS",
]

DENSITY_EPS = 1e-6  # voxels with a density below this get feature 0
_SIGMAS = 3.0  # half-width of the box in standard deviations


def grid_shape(vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4
               ) -> tuple[int, int, int]:
    """Number of voxels ``(X, Y, Z)`` of ``vol_range = (x0, y0, z0, x1, y1, z1)`` (metres) at
    ``voxel_size`` (metres); ``(200, 200, 16)`` for Occ3D."""
    if len(vol_range) != 6:
        raise GausstrError(f"vol_range must be 6 numbers (x_min, y_min, z_min, x_max, y_max, "
                           f"z_max), got {list(vol_range)}")
    if not voxel_size > 0:
        raise GausstrError(f"voxel_size must be > 0 metres, got {voxel_size}")
    shape = []
    for a in range(3):
        n = (float(vol_range[a + 3]) - float(vol_range[a])) / float(voxel_size)
        if n < 0.5:
            raise GausstrError(f"vol_range {list(vol_range)} is empty on axis {'xyz'[a]}")
        shape.append(int(round(n)))
    return tuple(shape)


def voxel_centers(vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
                  device=None, dtype=torch.float32) -> Tensor:
    """``[X, Y, Z, 3]`` voxel centres ``lo + (i + 0.5) * voxel_size`` (metres)."""
    shape = grid_shape(vol_range, voxel_size)
    axes = [float(vol_range[a]) + (torch.arange(shape[a], device=device, dtype=torch.float64)
                                   + 0.5) * float(voxel_size) for a in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).to(dtype)


def gaussian_boxes(means: Tensor, covariances: Tensor, vol_range: Sequence[float] = OCC3D_RANGE,
                   voxel_size: float = 0.4) -> tuple[Tensor, Tensor, Tensor]:
    """3-sigma voxel boxes of Gaussians (see the module docstring for the exact rule).

    Args:
        means: ``[..., 3]`` centres (metres).
        covariances: ``[..., 3, 3]`` (metres^2); only the diagonal is used.
    Returns:
        ``(i_lo [..., 3] int64, i_hi [..., 3] int64, valid [...] bool)``: inclusive voxel index
        ranges per axis, and whether the box meets the volume at all.
    """
    shape = grid_shape(vol_range, voxel_size)
    m = means.detach().double()
    sigma = covariances.detach().double().diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
    lo = torch.tensor([float(v) for v in vol_range[:3]], dtype=torch.float64, device=m.device)
    hi = torch.tensor([float(v) for v in vol_range[3:]], dtype=torch.float64, device=m.device)
    n = torch.tensor(shape, dtype=torch.int64, device=m.device)
    a = m - _SIGMAS * sigma
    b = m + _SIGMAS * sigma
    valid = ((b >= lo) & (a < hi)).all(-1)
    a = torch.maximum(torch.minimum(a, hi), lo)
    b = torch.maximum(torch.minimum(b, hi), lo)
    i_lo = torch.floor((a - lo) / float(voxel_size)).long()
    i_hi = torch.floor((b - lo) / float(voxel_size)).long()
    i_lo = torch.minimum(i_lo, n - 1)
    i_hi = torch.minimum(i_hi, n - 1)
    return i_lo, i_hi, valid


def filter_gaussians(means: Tensor, covariances: Tensor, opacities: Tensor,
                     vol_range: Sequence[float] = OCC3D_RANGE, min_opacity: float = 0.6,
                     min_scale: float = 1.5e-2) -> Tensor:
    """The Talk2DINO config's pre-filter: keep Gaussians with ``opacity > min_opacity``, centre
    inside the volume (``lo <= mu <= hi`` on every axis) and ``6 * min(diag Sigma) > min_scale``.

    Args:
        means ``[B, N, 3]`` (metres), covariances ``[B, N, 3, 3]`` (metres^2), opacities ``[B, N]``.
    Returns:
        ``[B, N]`` bool, True for the Gaussians kept.
    """
    lo = means.new_tensor([float(v) for v in vol_range[:3]])
    hi = means.new_tensor([float(v) for v in vol_range[3:]])
    m = means.detach()
    inside = ((m >= lo) & (m <= hi)).all(-1)
    diag_min = covariances.detach().diagonal(dim1=-2, dim2=-1).amin(-1)
    return (opacities.detach() > min_opacity) & inside & (6.0 * diag_min > min_scale)


# ------------------------------------------------------------------------------ chunk planning


def pair_bytes(num_channels: int, element_size: int = 4, backward: bool = False) -> int:
    """Upper bound of the working memory (bytes) one (Gaussian, voxel) pair needs in a chunk:
    int64 index temporaries, the gathered per-Gaussian parameters, the per-pair offsets and
    densities, and the ``[P, C]`` feature rows (gathered features and their products, or the
    sparse-matrix buffers). The backward pass also gathers the features' gradient rows."""
    idx = 8 * 10  # pair id, gaussian id, local id, 3 axis ids, flat id, quotients, temporaries
    params = element_size * (12 + 12)  # gathered [P, 12] params + offsets/whitened/q/exp/density
    feats = element_size * 3 * num_channels + 16  # gathered rows, products, sparse buffers
    b = idx + params + feats
    if backward:
        b += element_size * (3 * num_channels + 16)  # grad rows, dot products, per-pair grads
    return int(b)


def plan_chunks(counts: Tensor, bytes_per_pair: int, memory_cap_bytes: int
                ) -> list[tuple[int, int]]:
    """Cut the pairs of all Gaussians (``counts [M]`` voxels each, enumerated one Gaussian after
    the other) into consecutive ranges ``[start, end)`` of at most
    ``memory_cap_bytes // bytes_per_pair`` pairs; a Gaussian with more pairs than that spans
    several ranges. Returns ``[]`` when there are no pairs.

    Raises :class:`GausstrError` when the cap cannot hold a single pair.
    """
    per_chunk = int(memory_cap_bytes) // int(bytes_per_pair)
    if per_chunk < 1:
        raise GausstrError(f"memory_cap_mb={memory_cap_bytes / 2**20:g} is too small: one "
                           f"Gaussian-voxel pair needs {bytes_per_pair} bytes; raise the cap")
    total = int(counts.sum()) if counts.numel() else 0
    return [(s, min(s + per_chunk, total)) for s in range(0, total, per_chunk)]


# ------------------------------------------------------------------------------ the kernel


class _Plan:
    """Everything about the pair enumeration that does not need gradients."""

    def __init__(self, counts: Tensor, starts: Tensor, dims: Tensor, base: Tensor,
                 chunks: list, voxel_size: float, num_voxels: int, backend: str):
        self.counts = counts  # [M] int64 pairs per Gaussian
        self.starts = starts  # [M] int64 first pair of each Gaussian
        self.ends = starts + counts  # [M]
        self.dims = dims  # [M, 3] int64 box size per axis
        self.base = base  # [M] int64 flat index of the box's first voxel
        self.chunks = chunks
        self.voxel_size = voxel_size
        self.num_voxels = num_voxels  # B * X * Y * Z
        self.backend = backend  # "sparse" | "index"
        self.strides = None  # (Y * Z, Z)

    def enumerate(self, start: int, end: int):
        """Pairs ``[start, end)``: (gaussian id [P], local axis ids ix, iy, iz [P], flat [P],
        first Gaussian id, per-Gaussian pair counts of the chunk)."""
        g0 = int(torch.searchsorted(self.ends, torch.tensor(start, device=self.ends.device),
                                    right=True))
        g1 = int(torch.searchsorted(self.ends, torch.tensor(end - 1, device=self.ends.device),
                                    right=True))
        s = self.starts[g0:g1 + 1].clamp_min(start)
        e = self.ends[g0:g1 + 1].clamp_max(end)
        cnt = e - s
        ids = torch.arange(g0, g1 + 1, device=cnt.device)
        g = torch.repeat_interleave(ids, cnt, output_size=end - start)
        local = torch.arange(start, end, device=cnt.device) - self.starts[g]
        dims = self.dims[g]
        nz, ny = dims[:, 2], dims[:, 1]
        iz = local % nz
        t = local // nz
        iy = t % ny
        ix = t // ny
        syz, sz = self.strides
        flat = self.base[g] + ix * syz + iy * sz + iz
        return g, ix, iy, iz, flat, g0, cnt


def _pair_density(params: Tensor, g: Tensor, ix: Tensor, iy: Tensor, iz: Tensor, s: float):
    """Per-pair density. ``params [M, 10]`` = W (lower-triangular inverse Cholesky factor:
    w00, w10, w11, w20, w21, w22), c (offset of the box's first voxel centre from the mean,
    3), opacity. Returns (density [P], exp term [P], delta [P, 3], whitened u [P, 3], p [P, 10])."""
    p = params[g]
    dt = params.dtype
    d0 = ix.to(dt) * s + p[:, 6]
    d1 = iy.to(dt) * s + p[:, 7]
    d2 = iz.to(dt) * s + p[:, 8]
    u0 = p[:, 0] * d0
    u1 = p[:, 1] * d0 + p[:, 2] * d1
    u2 = p[:, 3] * d0 + p[:, 4] * d1 + p[:, 5] * d2
    e = torch.exp(-0.5 * (u0 * u0 + u1 * u1 + u2 * u2))
    dens = p[:, 9] * e
    return dens, e, (d0, d1, d2), (u0, u1, u2), p


def _accumulate_features(out: Tensor, plan: _Plan, dens: Tensor, flat: Tensor, g: Tensor,
                         feats: Tensor, g0: int, cnt: Tensor) -> None:
    """``out[flat] += dens * feats[g]`` (``out [V, C]``)."""
    if plan.backend == "sparse":
        crow = torch.zeros(cnt.numel() + 1, dtype=torch.int64, device=cnt.device)
        torch.cumsum(cnt, 0, out=crow[1:])
        mat = torch.sparse_csr_tensor(crow, flat, dens, size=(cnt.numel(), plan.num_voxels),
                                      check_invariants=False)
        out.add_(mat.t() @ feats[g0:g0 + cnt.numel()])
    else:
        out.index_add_(0, flat, dens[:, None] * feats[g])


def _segment_sum(vals: Tensor, g: Tensor, g0: int, cnt: Tensor, out: Tensor,
                 backend: str) -> None:
    """``out[g] += vals`` for pairs sorted by Gaussian (``vals [P, K]``, ``out [M, K]``)."""
    if backend == "sparse":
        crow = torch.zeros(cnt.numel() + 1, dtype=torch.int64, device=cnt.device)
        torch.cumsum(cnt, 0, out=crow[1:])
        ones = torch.ones(vals.shape[0], dtype=vals.dtype, device=vals.device)
        cols = torch.arange(vals.shape[0], device=vals.device)
        mat = torch.sparse_csr_tensor(crow, cols, ones, size=(cnt.numel(), vals.shape[0]),
                                      check_invariants=False)
        out[g0:g0 + cnt.numel()] += mat @ vals
    else:
        out.index_add_(0, g, vals)


class _VoxelizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, params: Tensor, feats: Tensor, plan: _Plan):
        dt, dev = params.dtype, params.device
        density = torch.zeros(plan.num_voxels, dtype=dt, device=dev)
        C = feats.shape[1]
        fnum = torch.zeros(plan.num_voxels, C, dtype=dt, device=dev)
        s = plan.voxel_size
        for start, end in plan.chunks:
            g, ix, iy, iz, flat, g0, cnt = plan.enumerate(start, end)
            dens = _pair_density(params, g, ix, iy, iz, s)[0]
            density.index_add_(0, flat, dens)
            if C:
                _accumulate_features(fnum, plan, dens, flat, g, feats, g0, cnt)
        ctx.plan = plan
        ctx.save_for_backward(params, feats)
        return density, fnum

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_density: Tensor, g_fnum: Tensor):
        params, feats = ctx.saved_tensors
        plan: _Plan = ctx.plan
        s = plan.voxel_size
        C = feats.shape[1]
        need_p, need_f = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        g_params = torch.zeros_like(params) if need_p else None
        g_feats = torch.zeros_like(feats) if need_f else None
        if g_density is None:
            g_density = torch.zeros(plan.num_voxels, dtype=params.dtype, device=params.device)
        if g_fnum is None:
            g_fnum = torch.zeros(plan.num_voxels, C, dtype=params.dtype, device=params.device)
        for start, end in plan.chunks:
            g, ix, iy, iz, flat, g0, cnt = plan.enumerate(start, end)
            dens, e, (d0, d1, d2), (u0, u1, u2), p = _pair_density(params, g, ix, iy, iz, s)
            if need_f and C:
                # d fnum[v] / d feats[g] = dens (summed over the pairs of g)
                if plan.backend == "sparse":
                    crow = torch.zeros(cnt.numel() + 1, dtype=torch.int64, device=cnt.device)
                    torch.cumsum(cnt, 0, out=crow[1:])
                    mat = torch.sparse_csr_tensor(crow, flat, dens,
                                                  size=(cnt.numel(), plan.num_voxels),
                                                  check_invariants=False)
                    g_feats[g0:g0 + cnt.numel()] += mat @ g_fnum
                else:
                    g_feats.index_add_(0, g, dens[:, None] * g_fnum[flat])
            if not need_p:
                continue
            gd = g_density[flat]
            if C:
                gd = gd + (g_fnum[flat] * feats[g]).sum(-1)
            # dens = o * exp(-0.5 |u|^2), u = W delta, delta = i * s + c
            ge = gd * dens  # d/d(-0.5|u|^2)
            gu0, gu1, gu2 = -ge * u0, -ge * u1, -ge * u2
            w = p
            gdel0 = w[:, 0] * gu0 + w[:, 1] * gu1 + w[:, 3] * gu2
            gdel1 = w[:, 2] * gu1 + w[:, 4] * gu2
            gdel2 = w[:, 5] * gu2
            vals = torch.stack([gu0 * d0, gu1 * d0, gu1 * d1, gu2 * d0, gu2 * d1, gu2 * d2,
                                gdel0, gdel1, gdel2, gd * e], 1)
            _segment_sum(vals, g, g0, cnt, g_params, plan.backend)
        return g_params, g_feats, None


# ------------------------------------------------------------------------------ public API


def _check_inputs(means, covariances, opacities, features):
    if not isinstance(means, Tensor) or means.dim() != 3 or means.shape[-1] != 3:
        raise GausstrError(f"voxelize: means must be [B, N, 3], got "
                           f"{tuple(getattr(means, 'shape', ()))}")
    B, N = means.shape[:2]
    if covariances.shape != (B, N, 3, 3):
        raise GausstrError(f"voxelize: covariances must be [B, N, 3, 3] = {[B, N, 3, 3]}, got "
                           f"{list(covariances.shape)}")
    if opacities.shape != (B, N):
        raise GausstrError(f"voxelize: opacities must be [B, N] = {[B, N]}, got "
                           f"{list(opacities.shape)}")
    if features is not None and (features.dim() != 3 or features.shape[:2] != (B, N)):
        raise GausstrError(f"voxelize: features must be [B, N, C] with B, N = {B}, {N}, got "
                           f"{list(features.shape)}")
    if not means.is_floating_point():
        raise GausstrError(f"voxelize: means must be floating point, got {means.dtype}")


def voxelize(means: Tensor, covariances: Tensor, opacities: Tensor, features: Tensor | None = None,
             vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
             memory_cap_mb: float = 512, *, mask: Tensor | None = None, filter: bool = False,
             filter_opacity: float = 0.6, filter_scale: float = 1.5e-2,
             eps: float = DENSITY_EPS, backend: str = "auto") -> tuple[Tensor, Tensor | None]:
    """Splat Gaussians into a dense voxel grid: density and density-weighted mean features.

    Args:
        means: ``[B, N, 3]`` centres (metres, same frame as ``vol_range``).
        covariances: ``[B, N, 3, 3]`` symmetric positive-definite (metres^2); symmetrised as
            ``(S + S^T) / 2`` before use.
        opacities: ``[B, N]`` (unitless, usually in [0, 1]).
        features: ``[B, N, C]`` or None.
        vol_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` metres.
        voxel_size: metres.
        memory_cap_mb: cap (MiB) on the per-chunk working memory (the pair temporaries), on top
            of the outputs and the O(N) per-Gaussian tensors. Applies to forward and backward.
        mask: optional ``[B, N]`` bool; False Gaussians are left out.
        filter: also apply :func:`filter_gaussians` with ``filter_opacity`` / ``filter_scale``.
        eps: voxels with density below this get feature 0.
        backend: "auto" (CSR sparse products on CPU, ``index_add_`` on CUDA), "sparse", "index".

    Returns:
        ``density [B, X, Y, Z]`` and ``features [B, X, Y, Z, C]`` (None when ``features`` is
        None), in the dtype of ``means`` (float32 or float64). Differentiable w.r.t. means,
        covariances, opacities and features (first order; the boxes are piecewise constant).
    """
    _check_inputs(means, covariances, opacities, features)
    if backend not in ("auto", "sparse", "index"):
        raise GausstrError(f"voxelize: backend must be auto, sparse or index, got '{backend}'")
    B, N = means.shape[:2]
    X, Y, Z = grid_shape(vol_range, voxel_size)
    V = X * Y * Z
    dev, dt = means.device, means.dtype
    if dt not in (torch.float32, torch.float64):
        dt = torch.float32
    if backend == "auto":
        backend = "sparse" if dev.type == "cpu" else "index"
    C = 0 if features is None else features.shape[-1]

    keep_mask = torch.ones(B, N, dtype=torch.bool, device=dev) if mask is None else mask.to(dev)
    if filter:
        keep_mask = keep_mask & filter_gaussians(means, covariances, opacities, vol_range,
                                                 filter_opacity, filter_scale)

    i_lo, i_hi, valid = gaussian_boxes(means, covariances, vol_range, voxel_size)
    keep = (valid & keep_mask).reshape(-1)
    idx = keep.nonzero().squeeze(1)  # kept Gaussians, in (b, n) order
    M = idx.numel()

    mu = means.reshape(-1, 3)[idx]
    cov = covariances.reshape(-1, 3, 3)[idx].to(torch.float64)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    i_lo, i_hi = i_lo.reshape(-1, 3)[idx], i_hi.reshape(-1, 3)[idx]
    dims = i_hi - i_lo + 1
    counts = dims.prod(-1)
    starts = torch.cumsum(counts, 0) - counts
    bidx = idx // N
    base = bidx * V + i_lo[:, 0] * (Y * Z) + i_lo[:, 1] * Z + i_lo[:, 2]

    chol, info = torch.linalg.cholesky_ex(cov)
    if M and bool((info != 0).any()):
        bad = int(idx[(info != 0).nonzero()[0, 0]])
        raise GausstrError(f"voxelize: covariance of Gaussian {bad % N} in frame {bad // N} is "
                           f"not positive definite: {cov[(info != 0).nonzero()[0, 0]].tolist()}")
    eye = torch.eye(3, dtype=torch.float64, device=dev).expand(M, 3, 3)
    W = torch.linalg.solve_triangular(chol, eye, upper=False)  # Sigma^-1 = W^T W
    lo = torch.tensor([float(v) for v in vol_range[:3]], dtype=torch.float64, device=dev)
    first_centre = lo + (i_lo.to(torch.float64) + 0.5) * float(voxel_size)
    c = first_centre - mu.to(torch.float64)
    o = opacities.reshape(-1)[idx].to(torch.float64)
    params = torch.cat([W[:, 0, :1], W[:, 1, :2], W[:, 2, :3], c, o[:, None]], 1).to(dt)
    if C:
        feats = features.reshape(-1, C)[idx].to(dt)
    else:
        feats = torch.zeros(M, 0, dtype=dt, device=dev)

    needs_grad = torch.is_grad_enabled() and (params.requires_grad or feats.requires_grad)
    bpp = pair_bytes(C, torch.finfo(dt).bits // 8, backward=needs_grad)
    chunks = plan_chunks(counts, bpp, int(memory_cap_mb * 2**20))
    plan = _Plan(counts, starts, dims, base, chunks, float(voxel_size), B * V, backend)
    plan.strides = (Y * Z, Z)

    density, fnum = _VoxelizeFn.apply(params, feats, plan)
    density = density.view(B, X, Y, Z)
    if not C:
        return density, None
    fnum = fnum.view(B, X, Y, Z, C)
    ok = density >= eps
    out = torch.where(ok[..., None], fnum / torch.where(ok, density, 1.0)[..., None],
                      torch.zeros((), dtype=dt, device=dev))
    return density, out
