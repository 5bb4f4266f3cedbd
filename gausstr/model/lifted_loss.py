"""Beyond the paper: a 3D loss through the voxelizer (``train.extensions.lifted_loss_weight > 0``).

During training each layer's Gaussians are voxelised at the target's voxels
(:func:`gausstr.voxelize.sparse.voxelize_at`: the exact voxelizer's values there, differentiable)
and aligned with the *lifted pseudo-occupancy* of the frame's own inputs
(:func:`gausstr.lifting.pseudo_occupancy`: every pixel's depth estimate lifted into the grid,
the same lifting as the ``unproject`` baseline; optionally accumulated over the
``data.extensions.adjacent`` frames with their known poses). No ground truth is used.

With ``p = 1 - exp(-density)`` the voxel's occupancy probability (density = sum of
``o * exp(-0.5 * d^T Sigma^-1 d)`` over the Gaussians), per frame::

    density term = mean over lifted voxels of (1 - p) + w_free * mean over free voxels of p
    feature term = mean over lifted voxels with density > 1e-6 of 1 - cos(f_vox, f_lift)

``f_vox``: the voxel's density-weighted mean Gaussian feature, ``f_lift``: the mean per-pixel
VFM feature of the pixels landing in it, both projected on the layer's PCA basis (as the
rendered feature loss). Free voxels are those crossed by a pixel's ray in front of its
surface; ``w_free = lifted_free_weight``. The loss is
``lifted_loss_weight * (density + lifted_feat_weight * feature)``, the mean over the batch's
frames; it is returned as ``lift_occ_i`` and ``lift_feat_i``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..errors import GausstrError
from ..lifting import PseudoOccupancy, merge_pseudo_occupancy, pseudo_occupancy
from .gaussians import Gaussians

__all__ = ["lifted_targets", "lifted_losses", "lifted_terms", "lifted_terms_at", "applies_to_layer"]


def applies_to_layer(cfg, layer: int) -> bool:
    """Whether the extensions' losses apply to decoder layer ``layer``
    (``train.extensions.aux_layers``: ``all`` or ``last``, checked by the config)."""
    return cfg.train.extensions.aux_layers == "all" or layer == cfg.model.num_layers - 1


@torch.no_grad()
def lifted_targets(cfg, batch) -> list[PseudoOccupancy]:
    """The pseudo-occupancy of every frame of ``batch`` (one per frame, on its device).

    Uses ``batch.depth [B, V, H, W]`` (metres), ``batch.features [B, V, C, h, w]`` and the
    cameras; with ``train.extensions.lifted_adjacent`` also ``meta[b]["adjacent"]`` (``depth``,
    ``features``, ``cam2key``, ``cam2img``, ``img_aug_mat``; ``data.extensions.adjacent_maps: true``).
    """
    if batch.depth is None or batch.features is None:
        raise GausstrError("train.extensions.lifted_loss_weight > 0 needs depth maps and "
                           "precomputed features in the batch (model.feature_source: "
                           "precomputed)")
    from ..voxelize import grid_shape  # (deferred: building the model needs no voxelizer)

    vc, tc = cfg.vocab, cfg.train.extensions
    kw = dict(vol_range=tuple(vc.vol_range), voxel_size=vc.voxel_size,
              shape=grid_shape(vc.vol_range, vc.voxel_size), depth_max=cfg.model.depth_max,
              stride=max(1, tc.lifted_stride), free_stride=2 * max(1, tc.lifted_stride),
              free_offsets=tuple(tc.lifted_free_offsets))
    out = []
    for b in range(batch.batch_size):
        parts = [pseudo_occupancy(batch.depth[b], batch.cam2img[b], batch.cam2ego[b],
                                  batch.img_aug_mat[b], batch.features[b].float(), **kw)]
        if tc.lifted_adjacent:
            adj = (batch.meta[b] or {}).get("adjacent") if batch.meta else None
            if adj is None or adj.get("depth") is None or adj.get("features") is None:
                raise GausstrError("train.extensions.lifted_adjacent needs the adjacent frames' "
                                   "maps: set data.extensions.adjacent (e.g. [-1, 1]) and "
                                   "data.extensions.adjacent_maps: true")
            dev = batch.depth.device
            for t in range(len(adj["valid"])):
                if not bool(adj["valid"][t]):
                    continue
                parts.append(pseudo_occupancy(
                    adj["depth"][t].to(dev), adj["cam2img"][t].to(dev), adj["cam2key"][t].to(dev),
                    adj["img_aug_mat"][t].to(dev), adj["features"][t].to(dev).float(), **kw))
        out.append(merge_pseudo_occupancy(parts))
    return out


def lifted_terms(density: Tensor, features: Tensor | None, target: PseudoOccupancy,
                 basis: Tensor | None = None, free_weight: float = 1.0) -> tuple[Tensor, Tensor]:
    """The density and feature terms of one frame (see the module docstring) from its whole
    grid.

    Args:
        density: ``[X, Y, Z]`` voxelised density of the Gaussians.
        features: ``[X, Y, Z, q]`` their voxelised features (projected), or None.
        target: the frame's :class:`PseudoOccupancy` (features ``[K, C]``).
        basis: ``[C, q]`` projection of the target features (None: used as they are).
        free_weight: weight of the free-voxel part of the density term.
    Returns:
        ``(density term, feature term)`` scalars (the feature term is 0 without features).
    """
    d = density.reshape(-1)
    f_occ = None if features is None else features.reshape(-1, features.shape[-1])[
        target.occupied]
    return lifted_terms_at(d[target.occupied], d[target.free], f_occ, target, basis,
                           free_weight)


def lifted_terms_at(d_occ: Tensor, d_free: Tensor, f_occ: Tensor | None,
                    target: PseudoOccupancy, basis: Tensor | None = None,
                    free_weight: float = 1.0) -> tuple[Tensor, Tensor]:
    """:func:`lifted_terms` from the grid's values at the target's voxels only.

    Args:
        d_occ: ``[K]`` density at ``target.occupied``; d_free: ``[F]`` at ``target.free``.
        f_occ: ``[K, q]`` the voxelised features at ``target.occupied``, or None.
        target, basis, free_weight: as :func:`lifted_terms`.
    """
    zero = d_occ.sum() * 0 + d_free.sum() * 0
    occ = torch.exp(-d_occ).mean() if d_occ.numel() else zero  # 1 - p
    free = (1 - torch.exp(-d_free)).mean() if d_free.numel() else zero
    feat = zero
    if f_occ is not None and target.features is not None and d_occ.numel():
        ft = target.features.to(f_occ.dtype)
        if basis is not None:
            ft = ft @ basis.to(f_occ.dtype)
        has = d_occ.detach() > 1e-6
        if has.any():
            cos = F.cosine_similarity(f_occ[has], ft[has], dim=-1, eps=1e-8)
            feat = (1 - cos).mean()
    return occ + free_weight * free, feat


def lifted_losses(cfg, gaussians: Gaussians, targets: list[PseudoOccupancy],
                  features: Tensor | None, basis: Tensor | None, layer: int) -> dict[str, Tensor]:
    """``{"lift_occ_<layer>", "lift_feat_<layer>"}`` of one layer's Gaussians.

    Args:
        gaussians: ``[B, M, ...]`` (ego frame, metres).
        targets: :func:`lifted_targets` of the batch (``B`` of them).
        features: ``[B, M, q]`` the Gaussians' features as compared (e.g. PCA-projected), or
            None for ``gaussians.features``.
        basis: ``[C, q]`` the same projection for the targets' ``[K, C]`` features, or None.
    """
    from ..voxelize.sparse import voxelize_at

    tc, vc = cfg.train.extensions, cfg.vocab
    feats = gaussians.features if features is None else features
    w_feat = tc.lifted_feat_weight
    grid = dict(vol_range=tuple(vc.vol_range), voxel_size=vc.voxel_size)
    if len(targets) != gaussians.means.shape[0]:
        raise GausstrError(f"lifted_losses: {len(targets)} targets for a batch of "
                           f"{gaussians.means.shape[0]} frames")
    occ, feat = [], []
    # the terms read the grid at the target's voxels only: the voxelizer's values there
    # (voxelize_at), not the whole grid
    for b, tgt in enumerate(targets):
        g = (gaussians.means[b], gaussians.covariances[b], gaussians.opacities[b])
        d_occ, f_occ = voxelize_at(*g, feats[b].float() if w_feat > 0 else None,
                                   tgt.occupied, **grid)
        d_free, _ = voxelize_at(*g, None, tgt.free, **grid)
        o, f = lifted_terms_at(d_occ, d_free, f_occ, tgt, basis, tc.lifted_free_weight)
        occ.append(o)
        feat.append(f)
    w = tc.lifted_loss_weight
    return {f"lift_occ_{layer}": w * torch.stack(occ).mean(),
            f"lift_feat_{layer}": w * w_feat * torch.stack(feat).mean()}
