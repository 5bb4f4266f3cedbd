"""Exact, chunked, differentiable voxelization of 3D Gaussians into a dense grid.

Inputs (``B`` frames of ``N`` Gaussians, ``C`` feature channels):

- ``means [B, N, 3]``: centres ``mu`` (metres, in the frame of ``vol_range``);
- ``covariances [B, N, 3, 3]``: ``Sigma``, symmetric positive definite (metres^2), used as
  ``(Sigma + Sigma^T) / 2``;
- ``opacities [B, N]``: ``o`` (unitless, usually in [0, 1]);
- ``features [B, N, C]`` or None: ``f`` (any unit; GaussTR's are prompt probabilities);
- ``vol_range = (x_min, y_min, z_min, x_max, y_max, z_max)`` (metres): the volume; per axis
  ``lo``, ``hi``;
- ``voxel_size`` ``s`` (metres): ``n = round((hi - lo) / s)`` voxels per axis
  (:func:`grid_shape`: ``(X, Y, Z) = (200, 200, 16)`` for Occ3D), voxel ``i``'s centre at
  ``x = lo + (i + 0.5) * s`` (:func:`voxel_centers`).

Every Gaussian ``g`` adds

    w_g(x) = o_g * exp(-0.5 * (x - mu_g)^T Sigma_g^-1 (x - mu_g))

to the centres ``x`` of the voxels inside its 3-sigma box, and the outputs are

    density [B, X, Y, Z]:       D(x) = sum_g w_g(x)
    features [B, X, Y, Z, C]:   F(x) = sum_g w_g(x) f_g / D(x)   (0 where D(x) < eps)

the density and the density-weighted mean of the features, in the dtype of ``means``. The box
is, per axis (``sigma = sqrt(diag Sigma)``, ``clamp`` to ``[lo, hi]`` of the volume, ``n``
voxels on the axis)::

    i_lo = floor((clamp(mu - 3 sigma) - lo) / s)
    i_hi = min(floor((clamp(mu + 3 sigma) - lo) / s), n - 1)

both inclusive (:func:`gaussian_boxes`). The upper index is clipped to ``n - 1`` because a
bound clamped to the max face ``hi`` lands on ``floor((hi - lo) / s) = n``, one past the last
voxel (this is what the reference's Python slice ``i_lo:i_hi + 1`` does implicitly). A Gaussian
whose box misses the half-open volume ``[lo, hi)`` on any axis (``mu + 3 sigma < lo`` or
``mu - 3 sigma >= hi``) contributes nothing. Each Gaussian covers its *whole* box with the full
anisotropic Gaussian (no fixed neighbourhood).

The package:

- this module: the public API (:func:`voxelize`, :func:`filter_gaussians`, the box and grid
  helpers, :func:`release_scratch`) and the per-Gaussian set-up (boxes; Cholesky factors of
  ``Sigma`` in float64);
- ``_blocks``: the block plan, its batches, the forward and backward kernels and the autograd
  function;
- ``_cpu``: the scratch workspace, the worker threads and the numpy / BLAS shims of the CPU
  path;
- ``reference``: the plain per-Gaussian loop that the tests and ``gausstr bench voxelize``
  compare against.

Implementation (details in ``_blocks``). Forward: the grid is cut into blocks of 8 y-rows x
all Z of one (b, x); each Gaussian meets ``nx * ntiles`` blocks ("pieces"); pieces are listed
in block order by one sort (~P = 1/80 of the pairs for Occ3D-sized Gaussians), each piece's 8
row terms come from float64 per-Gaussian coefficients through one small matmul, blocks are
batched by piece count, and each batch evaluates the exact exponent densely over its blocks'
voxels, ``[n, TY * Z]``; the densities are ``[1, n]`` opacities times those weights, and the
features one batched matmul of the weights, divided by the densities, with the pieces'
``[n, C]`` of opacity * feature; each block is written once. Backward: the same blocks and
batches, the weights recomputed, analytic gradients to means, covariances, opacities and
features, so they cost no stored per-pair memory. Both keep each batch's working memory under
``memory_cap_mb`` (a block with more pieces than fit is split over several batches; a huge
Gaussian simply spans many blocks). Plain torch ops, the same code on CPU and CUDA (the CUDA
path is covered by the ``cuda``-marked ``test_cuda_matches_cpu``); on CPU the exp, the small
matmuls and the block writes go through numpy on the same memory, with the BLAS held to one
thread and the batches spread over worker threads (``voxelize(workers=...)``; the backward
uses its forward's count), and the scratch buffers (~40 MB for Occ3D, at most 256 MiB) are kept
between calls instead of being page-faulted in again on every call (measurements behind these
choices: :mod:`gausstr.bench.voxelize`). Per-Gaussian set-up (box, Cholesky factor of
``Sigma``) runs in float64; the per-pair work runs in the input's dtype, with offsets taken
relative to each box's first voxel so that float32 keeps its precision far from the origin.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

from ..classes import OCC3D_RANGE
from ..errors import GausstrError
from ._blocks import _block_plan, _VoxelizeFn
from ._cpu import _one_thread, _workspace, release_scratch

__all__ = [
    "voxelize", "filter_gaussians", "grid_shape", "voxel_centers", "gaussian_boxes",
    "release_scratch", "DENSITY_EPS",
]

DENSITY_EPS = 1e-6  # voxels with a density below this get feature 0
SINGULAR_FLOOR = 1e-8  # m^2: the variance floor of a singular (flat / zero) covariance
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


def inverse_cholesky(cov: Tensor, idx: Tensor, N: int) -> Tensor:
    """``W [M, 3, 3]`` float64 lower triangular with ``Sigma^-1 = W^T W`` of symmetric
    covariances ``cov [M, 3, 3]`` (float64, metres^2; differentiable). A singular but
    positive semi-definite one (a flat or zero Gaussian) is floored at a ``SINGULAR_FLOOR``
    variance so that its density is defined; an indefinite one raises :class:`GausstrError`
    naming it (``idx [M]``: the Gaussians' flat ``b * N + n`` ids)."""
    M, dev = cov.shape[0], cov.device
    chol, info = torch.linalg.cholesky_ex(cov)
    if M and bool((info != 0).any()):
        failed = info != 0
        ev_min = torch.linalg.eigvalsh(cov[failed]).amin(-1)
        scale = cov[failed].diagonal(dim1=-2, dim2=-1).abs().amax(-1).clamp(min=1.0)
        if bool((ev_min < -1e-9 * scale).any()):
            k = int(failed.nonzero()[(ev_min < -1e-9 * scale).nonzero()[0, 0], 0])
            bad = int(idx[k])
            raise GausstrError(f"voxelize: covariance of Gaussian {bad % N} in frame {bad // N} "
                               f"is not positive definite (nor a singular semi-definite one, which would be "
                               f"floored): {cov[k].tolist()}")
        eye3 = torch.eye(3, dtype=cov.dtype, device=dev)
        cov = torch.where(failed[:, None, None], cov + SINGULAR_FLOOR * eye3, cov)
        chol, info = torch.linalg.cholesky_ex(cov)
    eye = torch.eye(3, dtype=torch.float64, device=dev).expand(M, 3, 3)
    return torch.linalg.solve_triangular(chol, eye, upper=False)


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
    for name, t in (("means", means), ("covariances", covariances), ("opacities", opacities),
                    ("features", features)):
        if t is not None and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise GausstrError(f"voxelize: {name} has {int((~torch.isfinite(t)).sum())} "
                               "non-finite values (NaN / inf); the Gaussians must be finite")


def _check_workers(workers):
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, int)
                                or workers < 1):
        raise GausstrError(f"voxelize: workers must be an int >= 1 (CPU worker threads) or None "
                           f"(torch.get_num_threads()), got {workers!r}; pass e.g. workers=1")


def voxelize(means: Tensor, covariances: Tensor, opacities: Tensor, features: Tensor | None = None,
             vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
             memory_cap_mb: float = 512, *, mask: Tensor | None = None, filter: bool = False,
             filter_opacity: float = 0.6, filter_scale: float = 1.5e-2,
             eps: float = DENSITY_EPS, workers: int | None = None
             ) -> tuple[Tensor, Tensor | None]:
    """Splat Gaussians into a dense voxel grid: density and density-weighted mean features.

    Args:
        means: ``[B, N, 3]`` centres (metres, same frame as ``vol_range``).
        covariances: ``[B, N, 3, 3]`` symmetric positive-definite (metres^2); symmetrised as
            ``(S + S^T) / 2`` before use.
        opacities: ``[B, N]`` (unitless, usually in [0, 1]).
        features: ``[B, N, C]`` or None.
        vol_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` metres.
        voxel_size: metres.
        memory_cap_mb: cap (MiB) on the per-batch working memory (the pair temporaries), on top
            of the outputs, the O(N) per-Gaussian tensors and the O(pieces) tables (~100 bytes
            per Gaussian x block of 8 x Z voxels: ~10 MB for 1800 Occ3D-sized Gaussians).
            Applies to forward and backward. On CPU, up to 256 MiB of scratch buffers (~40 MB
            for an Occ3D frame) are kept for the next call (:func:`release_scratch` frees
            them).
        mask: optional ``[B, N]`` bool; False Gaussians are left out.
        filter: also apply :func:`filter_gaussians` with ``filter_opacity`` / ``filter_scale``.
        eps: voxels with density below this get feature 0.
        workers: number of Python worker threads the CPU path spreads its block batches over,
            in the forward and in its backward (which uses the forward's count); None: torch's
            thread count (``torch.get_num_threads()``) at the call. Either way torch itself
            runs single-threaded inside the call (restored on exit). Ignored on other devices.
            Pass 1 for results reproducible bit for bit: with several workers the backward
            adds up per-worker partial gradients in an order that depends on thread
            scheduling, so the gradients can differ in the last bits from run to run (the
            forward's outputs do not depend on it).

    Returns:
        ``density [B, X, Y, Z]`` and ``features [B, X, Y, Z, C]`` (None when ``features`` is
        None), in the dtype of ``means`` (float32 or float64). Differentiable w.r.t. means,
        covariances, opacities and features (first order; the boxes are piecewise constant).
    """
    _check_inputs(means, covariances, opacities, features)
    _check_workers(workers)
    with _one_thread(means.device, workers) as ot:
        return _voxelize(means, covariances, opacities, features, vol_range, voxel_size,
                         memory_cap_mb, mask, filter, filter_opacity, filter_scale, eps,
                         ot.workers)


def _voxelize(means, covariances, opacities, features, vol_range, voxel_size, memory_cap_mb,
              mask, filter, filter_opacity, filter_scale, eps, workers):
    B, N = means.shape[:2]
    X, Y, Z = grid_shape(vol_range, voxel_size)
    dev, dt = means.device, means.dtype
    if dt not in (torch.float32, torch.float64):
        dt = torch.float32
    C = 0 if features is None else features.shape[-1]

    if mask is not None and tuple(mask.shape) != (B, N):
        raise GausstrError(f"voxelize: mask must be [B, N] = {[B, N]}, got {list(mask.shape)}")
    keep_mask = (torch.ones(B, N, dtype=torch.bool, device=dev) if mask is None
                 else mask.to(dev, torch.bool))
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
    bidx = idx // N
    W = inverse_cholesky(cov, idx, N)  # Sigma^-1 = W^T W
    lo = torch.tensor([float(v) for v in vol_range[:3]], dtype=torch.float64, device=dev)
    first_centre = lo + (i_lo.to(torch.float64) + 0.5) * float(voxel_size)
    c = first_centre - mu.to(torch.float64)
    o = opacities.reshape(-1)[idx].to(torch.float64)
    zbox = torch.stack([i_lo[:, 2], dims[:, 2]], 1).to(torch.float64)  # z0, nz (no gradient)
    params = torch.cat([W[:, 0, :1], W[:, 1, :2], W[:, 2, :3], c, o[:, None], zbox], 1).to(dt)
    if C:
        feats = features.reshape(-1, C)[idx].to(dt)
    else:
        feats = torch.zeros(M, 0, dtype=dt, device=dev)

    geo = (i_lo, dims, bidx, float(voxel_size))  # what the backward rebuilds its plan from

    with _workspace() as ws:
        blocks = (_block_plan(params.detach(), feats.detach(), i_lo, dims, bidx, B, X, Y, Z,
                              float(voxel_size), workers, ws) if M else None)
        # the features normalised block by block (the backward knows how)
        density, fout = _VoxelizeFn.apply(params, feats, geo, blocks, (B, X, Y, Z),
                                          int(memory_cap_mb * 2**20), eps, workers)
    return density, (fout if C else None)
