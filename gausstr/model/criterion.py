"""The criterion: GaussTR's self-supervised losses of one batch from the network's output.

``Criterion(cfg)(output, batch) -> dict[str, Tensor]`` (named scalars; the training objective
is their sum), for every decoder layer ``i = 0 .. num_layers - 1``:

* the paper's terms: ``feat_i`` (``model.feat_loss_weight`` x cosine feature loss of the
  rendered, PCA-projected features against the VFM's), ``depth_i`` (SILog +
  ``model.l1_loss_weight`` x L1 of the rendered depth against the depth estimate) and, with
  ``model.seg_classes > 0``, ``seg_i`` (auxiliary cross-entropy of the segmentation head on the
  rendered features);
* the extension terms (``train.extensions``, all off by default; docs/extensions.md), each
  under its own name: ``alpha_i`` (with ``depth_render: expected``), ``lift_occ_i`` /
  ``lift_feat_i`` (the 3D loss through the voxelizer, :mod:`gausstr.model.lifted_loss`) and
  ``tfeat_i`` / ``tdepth_i`` (temporal rendering, :mod:`gausstr.model.temporal`);
* the label terms (``train.labels``, off by default): ``label_ce_i`` / ``label_lovasz_i``
  (:mod:`gausstr.model.label_loss`) on the frames that carry Occ3D labels.

The criterion reads the training config; the network never does.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..config import Config
from ..data.batch import Batch
from ..errors import GausstrError
from ..render import no_autocast, render_gaussians
from . import label_loss as LB
from . import lifted_loss as LL
from . import losses as L
from .gaussians import Gaussians
from .gausstr import GaussTROutput
from .temporal import temporal_losses

__all__ = ["Criterion"]


class Criterion:
    """GaussTR's losses (module docstring) for the config ``cfg`` (a whole :class:`Config`:
    ``model`` for the paper's weights and rendering, ``train.extensions`` for the extension
    terms, ``train.labels`` for the label terms, ``vocab`` for the 3D loss's grid and the
    label terms' vocabulary).

    ``prototypes``: ``(prototypes [K', C], their prompts or None)`` for the label terms (None:
    the run's own, :func:`gausstr.vocab.resolve_prototypes`); ``class_weights``: ``[18]`` the
    label cross-entropy's class weights (None: all 1)."""

    def __init__(self, cfg: Config, prototypes: tuple | None = None,
                 class_weights: Tensor | None = None):
        self.cfg = cfg
        self.class_weights = class_weights
        self._prototypes = prototypes
        self._vocab = None  # (prototypes [K, C], prompt labels [K]) once resolved

    @property
    def supervised(self) -> bool:
        """Whether the label terms are on (``train.labels`` weights)."""
        lc = self.cfg.train.labels
        return lc.ce_weight > 0 or lc.lovasz_weight > 0

    def vocabulary(self) -> tuple[Tensor, Tensor]:
        """``(prototypes [K, C], prompt labels [K])`` of ``vocab``'s prompts (the label terms')."""
        if self._vocab is None:
            from ..vocab import Vocabulary, resolve_prototypes

            protos, prompts = (self._prototypes if self._prototypes is not None
                               else resolve_prototypes(self.cfg)[:2])
            if protos is None:
                raise GausstrError("train.labels needs text prototypes: set vocab.prototypes "
                                   "(gausstr prepare text) or put prototypes.pt in the dataset")
            vocab = Vocabulary.from_config(self.cfg.vocab)
            protos = vocab.select(torch.as_tensor(protos, dtype=torch.float32), prompts)
            lut = torch.tensor(vocab.group_labels, dtype=torch.int64)[vocab.prompt_group]
            self._vocab = (protos, lut)
        return self._vocab

    def render(self, batch: Batch, gaussians: Gaussians, features: Tensor | None = None):
        """:func:`gausstr.render.render_gaussians` with ``model.render``'s settings."""
        return render_gaussians(batch, gaussians, self.cfg.model.render, features)

    def __call__(self, output: GaussTROutput, batch: Batch) -> dict[str, Tensor]:
        """Named scalar losses of ``output`` (the network's on ``batch``)."""
        m, ext = self.cfg.model, self.cfg.train.extensions
        feats = output.features
        if m.seg_classes and batch.seg is None:
            raise GausstrError(f"model.seg_classes={m.seg_classes} needs auxiliary masks "
                               "(batch.seg; set data.seg_dir) or set model.seg_classes=0")
        losses = {}
        lifted = LL.lifted_targets(self.cfg, batch) if ext.lifted_loss_weight > 0 else None
        labelled = None
        if self.supervised:
            protos, lut = self.vocabulary()
            protos, lut = protos.to(feats.device), lut.to(feats.device)
            reachable = torch.zeros(LB.NUM_LABELS, dtype=torch.bool, device=feats.device)
            reachable[lut] = True
            reachable[LB.FREE] = True  # free needs no group: empty space gives it
            labelled = LB.label_targets(self.cfg, batch, reachable)
        H, W = batch.image_size
        with no_autocast(feats.device):
            depth = batch.depth.flatten(0, 1).float()
            for i, (g, seg_head) in enumerate(zip(output.gaussians, output.seg_heads)):
                # every layer draws its own (random) PCA basis of the same targets, as the
                # authors' heads do; it feeds the layer's targets, renders and seg head
                basis = L.pca_basis(feats, m.pca_dim) if m.pca_dim > 0 else None
                # the target at the feature map's size: pixel_losses upsamples it view by view
                target = L.project_features(feats, basis, dim=1)
                proj = L.project_features(g.features, basis)
                fn = _LayerLosses(self, batch, depth, target, seg_head)
                inputs = (g.means, g.quats, g.scales, g.covariances, g.opacities, proj,
                          *(seg_head.parameters() if seg_head is not None else ()))
                big = 4 * g.means.shape[0] * batch.num_views * H * W * (proj.shape[-1] + 2)
                if torch.is_grad_enabled() and big > L.RECOMPUTE_RENDER_BYTES:
                    # one layer's full-resolution render alive at a time (the backward
                    # renders it again, without recomputing the loss values)
                    terms = L.recompute_in_backward(fn, *inputs)
                else:
                    terms = fn(True, *inputs)
                losses[f"feat_{i}"], losses[f"depth_{i}"], *rest = terms
                if fn.has_alpha:
                    losses[f"alpha_{i}"], *rest = rest
                if rest:
                    losses[f"seg_{i}"] = m.seg_loss_weight * rest[0]
                # --- beyond the paper (off in the paper presets): 3D loss, temporal rendering
                aux = LL.applies_to_layer(self.cfg, i)
                if lifted is not None and aux:
                    losses.update(LL.lifted_losses(self.cfg, g, lifted, proj, basis, i))
                if labelled is not None:
                    losses.update(LB.label_losses(self.cfg, g, labelled, protos, lut, i,
                                                  self.class_weights))
                if ext.temporal_weight > 0 and aux:
                    losses.update(temporal_losses(self.render, m, ext.temporal_weight, batch, g,
                                                  proj, basis, i))
        return losses


class _LayerLosses:
    """``fn(values, means, quats, scales, covariances, opacities, features, *seg_params)``:
    render one decoder layer's Gaussians (``features``: PCA-projected) and return ``(feature
    loss, depth loss[, alpha loss][, segmentation loss])`` (the alpha term with
    ``train.extensions.depth_render: expected`` and a positive ``alpha_loss_weight``);
    ``values=False`` lets :func:`losses.pixel_losses` skip the values (a recomputation for the
    backward)."""

    def __init__(self, criterion: Criterion, batch: Batch, depth: Tensor, target: Tensor,
                 seg_head):
        self.criterion, self.batch, self.depth, self.target = criterion, batch, depth, target
        self.seg_head = seg_head
        ext = criterion.cfg.train.extensions
        self.expected = ext.depth_render == "expected"
        self.has_alpha = self.expected and ext.alpha_loss_weight > 0

    def __call__(self, values: bool, means, quats, scales, covariances, opacities, features,
                 *seg_params):
        m, ext = self.criterion.cfg.model, self.criterion.cfg.train.extensions
        with no_autocast(means.device):
            g = Gaussians(means=means, quats=quats, scales=scales, covariances=covariances,
                          opacities=opacities, features=features)
            out = self.criterion.render(self.batch, g)
            rendered = out.features.flatten(0, 1)  # [B*V, q, H, W]
            feat, seg = L.pixel_losses(
                rendered, self.target, m.feat_loss_weight, seg_head=self.seg_head,
                labels=None if self.seg_head is None else self.batch.seg.flatten(0, 1),
                values=values)
            pred, alpha = out.depth.flatten(0, 1), out.alpha.flatten(0, 1)
            if self.expected:
                pred = L.expected_depth(pred, alpha, self.depth, m.depth_max)
            dep = L.depth_loss(pred, self.depth, m.depth_max, m.depth_loss_weight,
                               m.l1_loss_weight)
            terms = [feat, dep]
            if self.has_alpha:
                terms.append(ext.alpha_loss_weight * L.alpha_loss(alpha, self.depth, m.depth_max))
            if seg is not None:
                terms.append(seg)
        return tuple(terms)
