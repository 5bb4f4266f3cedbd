"""Label supervision (beyond the paper, off by default): each decoder layer's voxelised class
probabilities against Occ3D labels (``train.labels``).

Per frame and layer, at the voxels under the label mask (``train.labels.mask``):

1. each Gaussian's prompt probabilities ``softmax(f . T^T)`` over the vocabulary's ``K``
   prompts (the inference's, :func:`gausstr.vocab.prompt_probabilities`), summed per Occ3D
   label of their prompt's group: ``[N, 18]`` (a group labelled 17, e.g. "sky", adds to free);
2. the voxelizer at those voxels (:func:`gausstr.voxelize.sparse.voxelize_at`, the inference's
   boxes and grid): density ``D`` and the density-weighted mean class distribution ``q``;
3. occupancy ``o = 1 - exp(-D)``, as the 3D loss's (:mod:`gausstr.model.lifted_loss`) and
   the probabilistic superposition of Gaussians in GaussianFormer-2: a free voxel's loss
   ``-log(1 - o) = D`` grows with the density spilled into it at slope 1. (A first version
   calibrated ``o`` to one half at the inference's threshold ``vocab.density_threshold``,
   ``1 - 2^(-D / 0.04)``: slope 17, and the free voxels beside every surface eroded the
   geometry -- on the labelled train frames themselves, 46.01 / 22.24 against the
   self-supervised model's 56.99 / 28.89; docs/ablations.md);
4. per voxel ``P(free) = (1 - o) + o q_17`` and ``P(c) = o q_c`` for ``c < 17`` (they sum to 1);
5. ``label_ce_i = ce_weight x`` the class-weighted mean of ``-log P(label)`` and
   ``label_lovasz_i = lovasz_weight x`` the Lovasz-softmax of ``P`` (Berman et al., CVPR 2018)
   over the classes present in the frame's scored labels.

Voxels whose label no vocabulary group gives (e.g. 0 "others" with the default groups) and the
ignore label 255 (a frame of a mixed batch without labels) are left out. The scored voxels
with no Gaussian nearby and a free label (``P(free) = 1`` exactly: cross-entropy 0, every
Lovasz error 0) are counted, not evaluated: they add to the cross-entropy's denominator and
to the free class's ground-truth count, which gives exactly the same values.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..classes import FREE
from ..errors import GausstrError

__all__ = ["LabelTargets", "label_targets", "class_distribution", "voxel_class_probabilities",
           "cross_entropy", "lovasz_softmax", "label_losses", "NUM_LABELS", "IGNORE"]

NUM_LABELS = FREE + 1  # Occ3D labels 0..17 (17: free)
IGNORE = 255  # the label of a voxel left out (a frame without labels in a mixed batch)


class LabelTargets:
    """One frame's scored voxels: ``voxels [K]`` flat ids ``(x * Y + y) * Z + z`` and their
    ``labels [K]`` int64 in ``0..17``."""

    def __init__(self, voxels: Tensor, labels: Tensor):
        self.voxels, self.labels = voxels, labels


def label_targets(cfg, batch, reachable: Tensor) -> list[LabelTargets | None]:
    """The scored voxels of each frame of ``batch`` (None for a frame without labels).

    Args:
        cfg: the run's config (``train.labels.mask``).
        batch: a :class:`gausstr.data.Batch` with ``occ [B, X, Y, Z]`` uint8 (or None) and the
            masks the setting names.
        reachable: ``[18]`` bool, the labels the vocabulary can give.
    """
    B = batch.batch_size
    if batch.occ is None:
        return [None] * B
    from ..voxelize import grid_shape

    shape = grid_shape(tuple(cfg.vocab.vol_range), cfg.vocab.voxel_size)
    if tuple(batch.occ.shape[1:]) != shape:
        raise GausstrError(f"the labels' grid {tuple(batch.occ.shape[1:])} is not the grid "
                           f"{shape} of vocab.vol_range / vocab.voxel_size; make them agree")
    mode = cfg.train.labels.mask
    from ..metrics.occupancy import MASK_FIELDS

    masks = MASK_FIELDS[mode]
    out = []
    for b in range(B):
        occ = batch.occ[b].reshape(-1).long()
        keep = occ != IGNORE
        for name in masks:
            m = getattr(batch, name)
            if m is None:
                raise GausstrError(f"train.labels.mask={mode} needs {name} in the labels; "
                                   f"set train.labels.mask=none or write the masks")
            keep = keep & m[b].reshape(-1).bool()
        keep = keep & reachable.to(occ.device)[occ.clamp(max=NUM_LABELS - 1)] & (occ < NUM_LABELS)
        ids = keep.nonzero().squeeze(1)
        out.append(LabelTargets(ids, occ[ids]) if ids.numel() else None)
    return out


def class_distribution(features: Tensor, prototypes: Tensor, prompt_labels: Tensor) -> Tensor:
    """Each Gaussian's probability of each Occ3D label: its prompt probabilities
    ``softmax(f . T^T)`` summed per prompt's label.

    Args:
        features: ``[N, C]`` Gaussian features (VFM space); prototypes: ``[K, C]``.
        prompt_labels: ``[K]`` int64, the Occ3D label (0..17) of each prompt's group.
    Returns:
        ``[N, 18]`` float32, rows summing to 1.
    """
    from ..vocab import prompt_probabilities

    probs = prompt_probabilities(features, prototypes)  # [N, K]
    onehot = torch.zeros(prompt_labels.numel(), NUM_LABELS, dtype=probs.dtype,
                         device=probs.device)
    onehot[torch.arange(prompt_labels.numel(), device=probs.device),
           prompt_labels.to(probs.device)] = 1.0
    return probs @ onehot


def voxel_class_probabilities(density: Tensor, q: Tensor) -> Tensor:
    """``P [K, 18]`` per voxel (module docstring, steps 3-4) from its density ``[K]`` and mean
    class distribution ``q [K, 18]``."""
    o = -torch.expm1(-density)  # [K] 1 - exp(-D)
    P = o[:, None] * q
    free = torch.zeros_like(P)
    free[:, FREE] = 1 - o
    return P + free


def cross_entropy(P: Tensor, labels: Tensor, weights: Tensor | None = None,
                  total=None) -> Tensor:
    """The (class-weighted) mean of ``-log P[v, labels[v]]`` over voxels: ``P [K, L]``,
    ``labels [K]`` int64, ``weights [L]`` or None (all 1). ``total``: the sum of the weights
    to divide by (default: over these voxels; more when voxels of loss 0 were left out)."""
    p = P.gather(1, labels[:, None])[:, 0].clamp_min(1e-12)
    w = None if weights is None else weights.to(P)[labels]
    if total is None:
        total = float(labels.numel()) if w is None else w.sum()
    nll = -torch.log(p) if w is None else -(w * torch.log(p))
    return nll.sum() / (torch.as_tensor(total, dtype=P.dtype).clamp_min(1e-12)
                        if labels.numel() else 1.0)


def lovasz_softmax(P: Tensor, labels: Tensor, extra_free: int = 0) -> Tensor:
    """Lovasz-softmax loss: the mean over the classes present of the Lovasz extension of the
    Jaccard loss of the errors ``|[labels == c] - P[:, c]|``.

    The extension is linear in the errors for a fixed order, so the order and the Jaccard
    increments are found without gradient (one sort of all the classes' errors) and the loss is
    their dot product with the errors: the same value and gradient as differentiating through
    the sort.

    Args:
        P: ``[K, L]`` class probabilities; labels: ``[K]`` int64 in ``0..L-1``.
        extra_free: voxels left out of ``P`` whose errors are all 0 and whose label is free
            (17): they count in the free class's ground truth (and make it present).
    """
    L = P.shape[1]
    present = torch.bincount(labels, minlength=L) > 0
    if extra_free:
        present[FREE] = True
    cls = present.nonzero().squeeze(1)
    if cls.numel() == 0:
        return P.sum() * 0
    fg = (cls[:, None] == labels[None]).to(P.dtype)  # [C', K] (a class per row)
    err = (fg - P.t().index_select(0, cls)).abs()
    with torch.no_grad():
        extra = (cls == FREE).to(P.dtype)[:, None] * float(extra_free)
        perm = _descending_order(err.detach())
        fg_sorted = fg.gather(1, perm)
        gts = fg.sum(1, keepdim=True) + extra
        inter = gts - fg_sorted.cumsum(1)
        union = gts + (1 - fg_sorted).cumsum(1)
        jac = 1 - inter / union
        jac[:, 1:] -= jac[:, :-1].clone()  # the Jaccard increment at each rank
        weight = torch.empty_like(err).scatter_(1, perm, jac)
    return (err * weight).sum(1).mean()


def _descending_order(x: Tensor) -> Tensor:
    """``[R, K]`` int64: each row's indices by decreasing value (ties in any order). On CPU
    by numpy's introsort, many times faster than torch's sort of values and indices there."""
    if x.device.type == "cpu":
        import numpy as np

        return torch.from_numpy(np.argsort(np.negative(x.numpy()), axis=1, kind="quicksort"))
    return torch.sort(x, dim=1, descending=True).indices


def label_losses(cfg, gaussians, targets: list, prototypes: Tensor, prompt_labels: Tensor,
                 layer: int, class_weights: Tensor | None = None) -> dict[str, Tensor]:
    """``{"label_ce_<layer>", "label_lovasz_<layer>"}`` of one layer's Gaussians (the mean over
    the frames that have labels; 0 when none has).

    Args:
        gaussians: ``[B, N, ...]`` (ego frame, metres; features in the VFM space).
        targets: :func:`label_targets` of the batch.
        prototypes: ``[K, C]`` the vocabulary's prompts' text prototypes, in order.
        prompt_labels: ``[K]`` the Occ3D label of each prompt.
        class_weights: ``[18]`` the cross-entropy's class weights, or None.
    """
    from ..voxelize.sparse import voxelize_at

    lc, vc = cfg.train.labels, cfg.vocab
    grid = dict(vol_range=tuple(vc.vol_range), voxel_size=vc.voxel_size)
    ce, lov = [], []
    for b, tgt in enumerate(targets):
        if tgt is None:
            continue
        g = gaussians
        q_g = class_distribution(g.features[b], prototypes, prompt_labels)
        d, q = voxelize_at(g.means[b], g.covariances[b], g.opacities[b], q_g, tgt.voxels,
                           **grid)
        # the voxels with no Gaussian (density 0: P(free) = 1 exactly) labelled free add
        # nothing to either term but the count of free voxels: left out of both
        idle = (d.detach() == 0) & (tgt.labels == FREE)
        act = (~idle).nonzero().squeeze(1)
        y = tgt.labels.index_select(0, act)
        P = voxel_class_probabilities(d.index_select(0, act), q.index_select(0, act))
        if lc.ce_weight > 0:
            # the mean over every scored voxel (the left-out ones at -log 1 = 0)
            total = (float(tgt.labels.numel()) if class_weights is None else
                     class_weights.to(P)[tgt.labels].sum())
            ce.append(cross_entropy(P, y, class_weights, total))
        if lc.lovasz_weight > 0:
            lov.append(lovasz_softmax(P, y, int(idle.sum())))
    zero = gaussians.means.sum() * 0
    return {f"label_ce_{layer}": lc.ce_weight * (torch.stack(ce).mean() if ce else zero),
            f"label_lovasz_{layer}": lc.lovasz_weight * (torch.stack(lov).mean() if lov
                                                         else zero)}
