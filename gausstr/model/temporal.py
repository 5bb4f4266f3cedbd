"""Beyond the paper: temporal rendering (``train.extensions.temporal_weight > 0``).

Each frame's Gaussians (key frame's ego coordinates) are splatted into the cameras of its
``data.extensions.adjacent`` frames, whose poses relative to the key frame's ego come with the sample
(``meta["adjacent"]["cam2key"]``, :meth:`gausstr.data.dataset.OccDataset._adjacent`), and the
same feature / depth losses as in the key frame are applied against the adjacent frames' own
VFM features and depth estimates (``data.extensions.adjacent_maps: true``). The scene is assumed static
(no flow head): a moving object's Gaussians are pulled towards where it was in the key frame.
Adjacent slots marked invalid (scene ends) are skipped. Returned as ``tfeat_i`` / ``tdepth_i``,
each ``temporal_weight x`` the key-frame loss of the same kind, averaged over the frames that
have a valid neighbour.
"""

from __future__ import annotations

from dataclasses import fields, replace

import torch
from torch import Tensor

from ..data.batch import Batch
from ..errors import GausstrError
from . import losses as L
from .gaussians import Gaussians

__all__ = ["adjacent_batch", "repeat_gaussians", "temporal_losses"]


def adjacent_batch(batch: Batch, b: int) -> tuple[Batch | None, Tensor | None]:
    """The valid adjacent frames of frame ``b`` of ``batch`` as a batch of their own.

    Returns:
        ``(batch, slots)``: a :class:`Batch` of the ``T`` valid neighbours (``cam2img``,
        ``cam2ego`` = ``cam2key`` (camera -> key frame's ego), ``img_aug_mat`` ``[T, V, 4, 4]``,
        ``depth [T, V, H, W]`` metres, ``features [T, V, C, h, w]`` or None) and their ``[T]``
        slots in ``data.extensions.adjacent``; ``(None, None)`` when frame ``b`` has no valid neighbour.
    """
    meta = batch.meta[b] if batch.meta and len(batch.meta) > b else None
    adj = (meta or {}).get("adjacent")
    if adj is None or adj.get("depth") is None:
        raise GausstrError("train.extensions.temporal_weight > 0 needs the adjacent frames' "
                           "maps: set data.extensions.adjacent (e.g. [-1, 1]) and "
                           "data.extensions.adjacent_maps: true")
    ok = torch.as_tensor(adj["valid"], dtype=torch.bool)
    if not ok.any():
        return None, None
    idx = ok.nonzero().squeeze(1)
    dev = batch.cam2ego.device
    feats = adj.get("features")
    ab = Batch(cam2img=adj["cam2img"][idx].to(dev), cam2ego=adj["cam2key"][idx].to(dev),
               img_aug_mat=adj["img_aug_mat"][idx].to(dev), depth=adj["depth"][idx].to(dev),
               features=None if feats is None else feats[idx].to(dev))
    return ab, idx


def repeat_gaussians(g: Gaussians, b: int, n: int) -> Gaussians:
    """Frame ``b`` of ``g`` repeated ``n`` times: ``[n, M, ...]`` (views, not copies)."""
    return replace(g, **{f.name: getattr(g, f.name)[b:b + 1].expand(
        n, *getattr(g, f.name).shape[1:]) for f in fields(g)})


def temporal_losses(render, model_cfg, weight: float, batch: Batch, gaussians: Gaussians,
                    features: Tensor, basis: Tensor | None, layer: int) -> dict[str, Tensor]:
    """``{"tfeat_<layer>", "tdepth_<layer>"}``: one layer's Gaussians rendered into the adjacent
    frames' cameras against their features and depth.

    Args:
        render: ``render(batch, gaussians, features) -> RenderOutput``
            (:func:`gausstr.render.render_gaussians` with the model's render settings).
        model_cfg: the :class:`gausstr.config.ModelConfig` (its loss weights, ``depth_max``).
        weight: ``train.extensions.temporal_weight``.
        batch: the training batch (``meta[b]["adjacent"]`` with maps).
        gaussians: ``[B, M, ...]`` of the layer (key frame's ego, metres).
        features: ``[B, M, q]`` the features to render (projected on ``basis``).
        basis: ``[C, q]`` the layer's PCA basis for the targets (None: the raw features).
    """
    m, w = model_cfg, weight
    zero = features.sum() * 0
    feat, dep = [], []
    for b in range(batch.batch_size):
        ab, _ = adjacent_batch(batch, b)
        if ab is None:
            continue
        T = ab.batch_size
        out = render(ab, repeat_gaussians(gaussians, b, T),
                           features[b:b + 1].expand(T, *features.shape[1:]))
        if ab.features is not None:
            tgt = L.upsample_features(L.project_features(ab.features.flatten(0, 1).float(), basis,
                                                         dim=1), ab.image_size)
            feat.append(L.feature_loss(out.features.flatten(0, 1), tgt, m.feat_loss_weight))
        dep.append(L.depth_loss(out.depth.flatten(0, 1), ab.depth.flatten(0, 1).float(),
                                m.depth_max, m.depth_loss_weight, m.l1_loss_weight))
    return {f"tfeat_{layer}": w * (torch.stack(feat).mean() if feat else zero),
            f"tdepth_{layer}": w * (torch.stack(dep).mean() if dep else zero)}
