"""Input-only baselines: what the inputs give without any learning.

- ``free``: every voxel free (label 17). Scores 0 mIoU and 0 IoU; the floor.
- ``unproject``: every pixel of every view is lifted with its depth into the ego frame and
  votes, in the voxel it lands in, for the class of its nearest prompt (cosine similarity of the
  pixel's VFM feature, bilinearly upsampled by the patch size, with the text prototypes; the
  prompt's group gives the Occ3D label). Each voxel takes its majority label; voxels no pixel
  reaches, sky pixels and depths at or beyond ``depth_max`` stay free. Vectorised: one
  ``torch.unique`` over (voxel, label) keys per frame. The lifting itself is
  :func:`gausstr.lifting.lift_pixels`, shared with the model's 3D loss.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .classes import FREE, NUM_CLASSES, OCC3D_RANGE
from .errors import GausstrError
from .lifting import lift_pixels

__all__ = ["free_baseline", "unproject_baseline", "vocab_prototypes", "BASELINES"]

BASELINES = ("free", "unproject")


def free_baseline(batch, shape=(200, 200, 16)) -> Tensor:
    """``[B, X, Y, Z]`` uint8, all 17 (free)."""
    return torch.full((batch.batch_size, *shape), FREE, dtype=torch.uint8)


def vocab_prototypes(prototypes: Tensor, prompts: list[str] | None, cfg=None):
    """The vocabulary's prototypes and the Occ3D label of each of its prompts.

    Args:
        prototypes: ``[K', C]`` text prototypes; prompts: their ``K'`` prompts (None: already
            the vocabulary's prompts in order).
        cfg: a :class:`gausstr.config.Config` (its ``vocab.groups``; None: the default groups).
    Returns:
        ``(prototypes [K, C] in the vocabulary's prompt order, labels [K] int64)``.
    """
    from .vocab import Vocabulary

    vocab = Vocabulary.from_config(cfg.vocab) if cfg is not None else Vocabulary.default()
    sel = vocab.select(torch.as_tensor(prototypes, dtype=torch.float32), prompts)
    labels = torch.tensor(vocab.group_labels, dtype=torch.int64)[vocab.prompt_group]
    return sel, labels


@torch.no_grad()
def unproject_baseline(batch, prototypes: Tensor, labels: Tensor,
                       vol_range=OCC3D_RANGE, voxel_size: float = 0.4,
                       shape=(200, 200, 16), depth_max: float = 51.2) -> Tensor:
    """Lift every pixel's depth and nearest-prompt class into the grid.

    Args:
        batch: a :class:`gausstr.data.Batch` with ``depth [B, V, H, W]`` (metres),
            ``features [B, V, C, h, w]`` (VFM patch features), ``cam2img``, ``cam2ego``,
            ``img_aug_mat`` ``[B, V, 4, 4]``.
        prototypes: ``[K, C]`` text prototypes; labels: ``[K]`` Occ3D label of each prompt.
        vol_range: ``(x0, y0, z0, x1, y1, z1)`` metres; voxel_size: metres; shape: ``(X, Y, Z)``.
        depth_max: metres; pixels with depth ``<= 0`` or ``>= depth_max`` are skipped.
    Returns:
        ``[B, X, Y, Z]`` uint8 labels (17 = free).
    """
    if batch.depth is None or batch.features is None:
        raise GausstrError("the 'unproject' baseline needs depth maps and precomputed features "
                           "in the data (model.feature_source: precomputed)")
    depth = batch.depth.float()
    feats = batch.features.float()
    B, V, H, W = depth.shape
    C = feats.shape[2]
    protos = prototypes.to(feats.device, torch.float32)
    if protos.shape[-1] != C:
        raise GausstrError(f"text prototypes are {protos.shape[-1]}-d but the features are "
                           f"{C}-d; use the prototypes made for this feature space")
    labels = labels.to(feats.device)
    pn = F.normalize(protos, dim=-1)
    X, Y, Z = shape
    out = torch.full((B, X * Y * Z), FREE, dtype=torch.uint8, device=feats.device)
    for b in range(B):
        lab = torch.empty(V, H, W, dtype=labels.dtype, device=feats.device)
        for v in range(V):
            logits = torch.einsum("chw,kc->khw", F.normalize(feats[b, v], dim=0), pn)
            logits = F.interpolate(logits[None], size=(H, W), mode="bilinear",
                                   align_corners=False)[0]
            lab[v] = labels[logits.argmax(0)]  # [H, W]
        lp = lift_pixels(depth[b], batch.cam2img[b], batch.cam2ego[b], batch.img_aug_mat[b],
                         keep=lab != FREE, vol_range=vol_range, voxel_size=voxel_size,
                         shape=shape, depth_max=depth_max)
        keys = [lp.voxel * NUM_CLASSES + lab.reshape(-1)[lp.pixel]] if lp.voxel.numel() else []
        if not keys:
            continue
        uniq, counts = torch.unique(torch.cat(keys), return_counts=True)
        vox, lab = uniq // NUM_CLASSES, uniq % NUM_CLASSES
        # majority label per voxel (ties: the smaller label): sort by (voxel, score), take last
        score = counts * NUM_CLASSES + (NUM_CLASSES - 1 - lab)
        order = torch.argsort(vox * (int(score.max()) + 1) + score)
        vox, lab = vox[order], lab[order]
        last = torch.ones_like(vox, dtype=torch.bool)
        last[:-1] = vox[1:] != vox[:-1]
        out[b, vox[last]] = lab[last].to(torch.uint8)
    return out.view(B, X, Y, Z).cpu()
