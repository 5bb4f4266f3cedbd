"""The plain reference voxelizer: one Python iteration per Gaussian, over its 3-sigma box.

:func:`loop_voxelize` is the algorithm of the GaussTR reference implementation's
``splat_into_3d`` in dense torch ops: for every Gaussian, the voxel box (the rule of
:func:`gausstr.voxelize.gaussian_boxes`), ``Sigma^-1`` by ``torch.linalg.inv``, the
Mahalanobis distances to the box's voxel centres, and the density and feature numerator added
into the grid; the features are divided by the density at the end (0 below ``eps``). No
blocks, no memory cap, no threads; it works in the inputs' dtype (float64 inputs: float64
throughout) and is differentiable by autograd (slowly).

It serves twice: the tests check :func:`gausstr.voxelize.voxelize` against it in float64, and
``gausstr bench voxelize`` times ours against it in float32 (``boxes="per_gaussian"``, all of
a Gaussian's work inside its iteration as in the authors' code, and the lighter
``boxes="batched"`` beside it).
"""

from __future__ import annotations

import torch

from ..classes import OCC3D_RANGE
from . import DENSITY_EPS, gaussian_boxes, grid_shape

__all__ = ["loop_voxelize"]


def loop_voxelize(means, covariances, opacities, features=None, vol_range=OCC3D_RANGE,
                  voxel_size=0.4, eps=DENSITY_EPS, boxes="per_gaussian"):
    """The reference implementation's algorithm: one Python iteration per Gaussian, dense torch
    ops over its 3-sigma box (same box rule as :func:`gausstr.voxelize.voxelize`).

    ``boxes="per_gaussian"`` (default) does all of a Gaussian's work inside its iteration, as
    the authors' ``splat_into_3d`` does: the box from the covariance diagonal, the test
    whether it meets the volume, clamping, the voxel index range, the inverse covariance, then
    the Mahalanobis distances, densities and the two additions. ``boxes="batched"`` is a
    lighter loop that computes every box (:func:`gausstr.voxelize.gaussian_boxes`) before it.
    Both give the same voxels (boxes in float64 either way). Shapes as in ``voxelize``;
    returns ``(density [B,X,Y,Z], features [B,X,Y,Z,C] | None)``."""
    if boxes not in ("per_gaussian", "batched"):
        raise ValueError(f"boxes must be 'per_gaussian' or 'batched', got {boxes!r}")
    B, N = means.shape[:2]
    shape = grid_shape(vol_range, voxel_size)
    X, Y, Z = shape
    dt, dev = means.dtype, means.device
    lo = torch.tensor(vol_range[:3], dtype=dt, device=dev)
    axes = [lo[a] + (torch.arange(n, dtype=dt, device=dev) + 0.5) * voxel_size
            for a, n in enumerate((X, Y, Z))]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # [X, Y, Z, 3]
    C = 0 if features is None else features.shape[-1]
    density = torch.zeros(B, X, Y, Z, dtype=dt, device=dev)
    fnum = torch.zeros(B, X, Y, Z, C, dtype=dt, device=dev)
    if boxes == "batched":
        i_lo, i_hi, valid = gaussian_boxes(means, covariances, vol_range, voxel_size)
        i_lo, i_hi, valid = i_lo.tolist(), i_hi.tolist(), valid.tolist()
    lo64 = torch.tensor(vol_range[:3], dtype=torch.float64, device=dev)
    hi64 = torch.tensor(vol_range[3:], dtype=torch.float64, device=dev)
    top = torch.tensor(shape, device=dev) - 1
    for b in range(B):
        for g in range(N):
            if boxes == "batched":
                if not valid[b][g]:
                    continue
                box = zip(i_lo[b][g], i_hi[b][g])
            else:  # this Gaussian's box, the rule of gaussian_boxes
                mu = means[b, g].double()
                sigma = torch.sqrt(torch.diagonal(covariances[b, g]).double().clamp_min(0))
                first, last = mu - 3 * sigma, mu + 3 * sigma
                if not bool(((last >= lo64) & (first < hi64)).all()):
                    continue
                first = torch.floor((first.clamp(lo64, hi64) - lo64) / voxel_size).long()
                last = torch.floor((last.clamp(lo64, hi64) - lo64) / voxel_size).long()
                box = zip(torch.minimum(first, top).tolist(), torch.minimum(last, top).tolist())
            sl = tuple(slice(a, e + 1) for a, e in box)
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
