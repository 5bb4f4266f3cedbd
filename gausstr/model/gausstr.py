"""GaussTR: VFM features -> simple FPN -> Gaussian Transformer decoder -> per-layer Gaussian
heads -> (training) splatting + self-supervised losses / (inference) voxelised open-vocabulary
occupancy.

Module / parameter names follow the authors' model (``neck``, ``decoder``, ``query_embeds``,
``gauss_heads``) so their weights map 1:1; the frozen DINOv2 lives under ``backbone.vit`` (its
own key layout is dinov2's).

Loss names returned by ``model(batch)``: ``feat_i`` (5 x cosine feature loss), ``depth_i``
(SILog + 0.2 L1) and, with ``model.seg_classes > 0``, ``seg_i`` (auxiliary cross-entropy), for
every decoder layer ``i = 0 .. num_layers - 1``; the training objective is their sum.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..config import Config
from ..data.batch import Batch
from ..errors import GausstrError
from . import lifted_loss as LL
from . import losses as L
from .backbone import DINOv2Backbone, DinoVisionTransformer, load_dinov2_weights
from .decoder import GaussTRDecoder
from .gaussians import Gaussians
from .head import GaussianHead
from .neck import SimpleFPN
from .temporal import temporal_losses

__all__ = ["GaussTR", "Prediction", "build_model", "count_parameters"]


@dataclass
class Prediction:
    """Output of :meth:`GaussTR.predict`.

    Attributes:
        semantics: ``[B, X, Y, Z]`` uint8 Occ3D labels (17 = free).
        density: ``[B, X, Y, Z]`` voxelised Gaussian density.
        gaussians: the last layer's :class:`Gaussians`.
    """

    semantics: Tensor
    density: Tensor
    gaussians: Gaussians


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class GaussTR(nn.Module):
    """The GaussTR network, built from ``cfg.model`` (see :func:`build_model`).

    Public API (``batch`` is a :class:`gausstr.data.Batch`):

    * ``model(batch, ref_points=None) -> dict[str, Tensor]``: named scalar losses (see the
      module docstring); the total is their sum.
    * ``model.gaussians(batch, ref_points=None) -> list[Gaussians]``: one per decoder layer,
      ``M = V * num_queries`` Gaussians per frame in the ego frame.
    * ``model.render(batch, gaussians, features=None) -> RenderOutput``: splat into the views.
    * ``model.predict(batch, prototypes, vocab=None) -> Prediction``.
    * ``model.activations(batch, prototypes) -> [B, X, Y, Z, K]`` per-prompt activations.

    ``ref_points``: the initial reference points ``[B, V, Q, 2]`` (normalised ``(x, y)`` in
    [0, 1]); None draws them uniformly at random at every call, as the reference does in both
    training and testing.
    """

    def __init__(self, cfg: Config):
        super().__init__()
        m = cfg.model
        self.cfg = cfg
        if m.num_levels != 4:
            raise GausstrError(f"model.num_levels={m.num_levels}: the simple FPN makes exactly 4 "
                               "levels; set model.num_levels=4")
        if m.feature_source not in ("precomputed", "dinov2"):
            raise GausstrError(f"model.feature_source={m.feature_source!r}: use 'precomputed' "
                               "(features in the batch) or 'dinov2' (frozen ViT on the images)")
        sizes = ("feature_dim", "patch_size", "embed_dim", "neck_channels", "num_layers",
                 "num_queries", "num_heads", "num_points", "ffn_dim")
        for name in sizes:
            if getattr(m, name) < 1:
                raise GausstrError(f"model.{name}={getattr(m, name)}: must be positive")
        for name in ("pca_dim", "seg_classes"):
            if getattr(m, name) < 0:
                raise GausstrError(f"model.{name}={getattr(m, name)!r}: must be 0 or more")
        if m.embed_dim % m.num_heads:
            raise GausstrError(f"model.embed_dim={m.embed_dim} is not divisible by "
                               f"model.num_heads={m.num_heads}")
        if m.self_attn_heads < 0 or (m.self_attn_heads and m.embed_dim % m.self_attn_heads):
            raise GausstrError(f"model.self_attn_heads={m.self_attn_heads}: must divide "
                               f"model.embed_dim={m.embed_dim} (0: same as model.num_heads)")
        if m.depth_render not in ("accumulated", "expected"):
            raise GausstrError(f"model.depth_render={m.depth_render!r}: use 'accumulated' (the "
                               "paper: sum of w_i z_i) or 'expected' (divided by alpha)")
        self.backbone = None
        if m.feature_source == "dinov2":
            v = m.vit
            if v.embed_dim != m.feature_dim or v.patch_size != m.patch_size:
                raise GausstrError(
                    f"model.vit (embed_dim {v.embed_dim}, patch {v.patch_size}) does not match "
                    f"model.feature_dim={m.feature_dim} / model.patch_size={m.patch_size}: set "
                    "model.vit.embed_dim / model.vit.patch_size to the features' width and patch, "
                    "or model.feature_source=precomputed to read the features from disk instead "
                    "of running the DINOv2 backbone")
            vit = DinoVisionTransformer(v.embed_dim, v.depth, v.num_heads, v.mlp_ratio,
                                        v.patch_size, v.num_registers, v.pretrained_size,
                                        v.interpolate_antialias, v.interpolate_offset)
            self.backbone = DINOv2Backbone(vit)
        self.neck = SimpleFPN(m.feature_dim, m.neck_channels)
        self.decoder = GaussTRDecoder(
            num_layers=m.num_layers, embed_dim=m.embed_dim, num_heads=m.num_heads,
            num_levels=m.num_levels, num_points=m.num_points, ffn_dim=m.ffn_dim,
            dropout=m.dropout, value_dim=m.neck_channels,
            global_self_attention=m.global_self_attention,
            self_attn_heads=m.self_attn_heads or m.num_heads)
        self.query_embeds = nn.Embedding(m.num_queries, m.embed_dim)
        seg_in = m.pca_dim if m.pca_dim > 0 else m.feature_dim
        self.gauss_heads = nn.ModuleList(
            GaussianHead(embed_dim=m.embed_dim, feature_dim=m.feature_dim,
                         seg_classes=m.seg_classes, seg_in_dim=seg_in, depth_max=m.depth_max,
                         scale_range=m.scale_range, scale_factor=m.scale_factor,
                         reapply_regression=m.reapply_regression, scale_focal=m.scale_focal,
                         feature_lift=m.feature_lift)
            for _ in range(m.num_layers))

    # ------------------------------------------------------------------ inputs

    def extract_features(self, batch: Batch) -> Tensor:
        """The VFM patch features ``[B*V, C, h, w]`` (float32): the batch's own
        (``precomputed``) or the frozen DINOv2's on ``batch.images`` (``dinov2``)."""
        m = self.cfg.model
        B, V = batch.batch_size, batch.num_views
        if self.backbone is not None:
            if batch.images is None:
                raise GausstrError("model.feature_source=dinov2 needs images in the batch "
                                   "(batch.images is None)")
            feats = self.backbone(batch.images.flatten(0, 1)).float()
        else:
            if batch.features is None:
                raise GausstrError("model.feature_source=precomputed needs batch.features "
                                   "[B, V, C, h, w] (set data.feature_dir, or use "
                                   "model.feature_source=dinov2 with images)")
            feats = batch.features.flatten(0, 1).float()
        if feats.shape[0] != B * V or feats.shape[1] != m.feature_dim:
            raise GausstrError(f"features have {feats.shape[1]} channels, model.feature_dim is "
                               f"{m.feature_dim}; make them agree")
        H, W = batch.image_size
        h, w = feats.shape[-2:]
        if (h * m.patch_size, w * m.patch_size) != (H, W):
            raise GausstrError(f"feature map {h}x{w} x patch {m.patch_size} != image size "
                               f"{H}x{W}; set model.patch_size / data.image_size consistently")
        return feats

    def _ref_points(self, batch: Batch, ref_points: Tensor | None, device) -> Tensor:
        B, V, Q = batch.batch_size, batch.num_views, self.cfg.model.num_queries
        if ref_points is None:
            return torch.rand(B * V, Q, 2, device=device)
        ref_points = ref_points.to(device=device, dtype=torch.float32)
        if ref_points.shape[-2:] != (Q, 2) or ref_points.numel() != B * V * Q * 2:
            raise GausstrError(f"ref_points must be [B, V, {Q}, 2] = [{B}, {V}, {Q}, 2], got "
                               f"{tuple(ref_points.shape)}")
        return ref_points.reshape(B * V, Q, 2)

    # ------------------------------------------------------------------ network

    def _decode(self, batch: Batch, feats: Tensor, ref_points: Tensor | None,
                last_only: bool = False, levels: list[Tensor] | None = None,
                test: bool = False, scale: float | None = None) -> list[Gaussians]:
        B, V = batch.batch_size, batch.num_views
        if batch.depth is None:
            raise GausstrError("GaussTR needs depth maps in the batch (batch.depth is None)")
        levels = self.neck(feats) if levels is None else levels
        shapes = [tuple(x.shape[-2:]) for x in levels]
        # one [B*V, h*w, C] per level: the levels are channels-last, so each NHWC view
        # flattens in place (no concatenated copy; the attention projects level by level)
        value = [x.permute(0, 2, 3, 1).flatten(1, 2) for x in levels]
        query = self.query_embeds.weight[None].expand(B * V, -1, -1)
        ref = self._ref_points(batch, ref_points, feats.device)
        hidden, refined, deltas = self.decoder(query, value, ref, shapes,
                                               [h.regress_head for h in self.gauss_heads], V)
        out = []
        image_size = batch.image_size
        m = self.cfg.model  # inference-only settings (beyond the paper; 1 = the paper)
        scale = m.test_scale if scale is None else scale
        extra = dict(depth_refine=float(m.test_depth_refine), scale_mult=float(scale),
                     depth_sample=m.test_depth_sample) if test else {}
        layers = list(zip(self.gauss_heads, hidden, refined, deltas))
        with _no_autocast(feats.device):
            for head, hd, rf, dl in layers[-1:] if last_only else layers:
                Q = hd.shape[1]
                g, _ = head(hd.float().view(B, V, Q, -1), rf.float().view(B, V, Q, 2),
                            dl.float().view(B, V, Q, 3), batch.depth, batch.cam2img,
                            batch.cam2ego, batch.img_aug_mat, image_size, feature_map=feats,
                            **extra)
                out.append(g)
        return out

    def mean_gaussians(self, batch: Batch, ref_points: Tensor | None = None,
                       scale: float | None = None) -> Gaussians:
        """The last layer's Gaussians that inference voxelises: with ``model.test_draws = N >
        1`` (and no ``ref_points`` given) those of ``N`` draws of random reference points
        together, ``[B, N*V*Q, ...]``, each opacity divided by ``N``: the voxelised density
        (linear in the opacities) is then the mean of the ``N`` draws' densities, and each
        voxel's prompt probabilities their density-weighted mean. ``N = 1``: the paper's
        single draw. ``model.test_depth_refine`` / ``model.test_scale`` (inference only, beyond
        the paper; 1 = the paper) scale the heads' depth refinement and the Gaussians' scales
        (:class:`GaussianHead`); ``scale``: another factor on the scales instead of
        ``model.test_scale`` (:meth:`query_gaussians`)."""
        draws = max(1, int(self.cfg.model.test_draws)) if ref_points is None else 1
        feats = self.extract_features(batch)
        if draws == 1:
            return self._decode(batch, feats, ref_points, last_only=True, test=True,
                                scale=scale)[-1]
        levels = self.neck(feats)  # shared by the draws
        gs = [self._decode(batch, feats, None, last_only=True, levels=levels, test=True,
                           scale=scale)[-1]
              for _ in range(draws)]
        cat = {k: torch.cat([getattr(g, k) for g in gs], 1)
               for k in ("means", "quats", "scales", "covariances", "opacities", "features")}
        cat["opacities"] = cat["opacities"] / draws
        return Gaussians(**cat)

    def query_gaussians(self, batch: Batch, ref_points: Tensor | None = None) -> Gaussians:
        """The Gaussians that the open-vocabulary queries voxelise: :meth:`mean_gaussians` with
        the scales times ``model.query_scale`` (null: ``model.test_scale``, the occupancy's own).
        With the same seed they are the occupancy's Gaussians (same draws, means, opacities and
        features), only their scales differ."""
        return self.mean_gaussians(batch, ref_points, scale=self.cfg.model.query_scale)

    def gaussians(self, batch: Batch, ref_points: Tensor | None = None,
                  last_only: bool = False) -> list[Gaussians]:
        """One :class:`Gaussians` per decoder layer (``[B, V*Q, ...]``, float32, ego frame);
        ``last_only``: only the last layer's (a one-element list; inference uses no other)."""
        return self._decode(batch, self.extract_features(batch), ref_points, last_only)

    def render(self, batch: Batch, gaussians: Gaussians, features: Tensor | None = None):
        """Splat ``gaussians`` into the batch's views at the input size.

        Args:
            features: ``[B, M, C']`` to render instead of ``gaussians.features``.
        Returns:
            ``RenderOutput(features [B, V, C', H, W], depth [B, V, H, W] (accumulated
            ``sum w_i z_i``), alpha [B, V, H, W])``.
        """
        from ..render import rasterize

        r = self.cfg.model.render
        feats = gaussians.features if features is None else features
        dev = gaussians.means.device
        with _no_autocast(dev):
            out = rasterize(gaussians.means, gaussians.quats, gaussians.scales,
                            gaussians.opacities, feats.float(), batch.cam2img, batch.cam2ego,
                            image_size=batch.image_size, img_aug_mat=batch.img_aug_mat,
                            near=r.near, far=r.far, backend=r.backend,
                            covars=gaussians.covariances, tile_size=r.tile_size,
                            chunk_tiles=r.chunk_tiles, chunk_channels=r.chunk_channels)
        return out

    # ------------------------------------------------------------------ training

    def forward(self, batch: Batch, ref_points: Tensor | None = None) -> dict[str, Tensor]:
        """Self-supervised losses (named scalars, total = their sum) for ``batch``."""
        m = self.cfg.model
        feats = self.extract_features(batch)
        gaussians = self._decode(batch, feats, ref_points)
        if m.seg_classes and batch.seg is None:
            raise GausstrError(f"model.seg_classes={m.seg_classes} needs auxiliary masks "
                               "(batch.seg; set data.seg_dir) or set model.seg_classes=0")
        losses = {}
        tc = self.cfg.train  # beyond the paper: train.lifted_loss_weight / temporal_weight
        lifted = LL.lifted_targets(self.cfg, batch) if tc.lifted_loss_weight > 0 else None
        H, W = batch.image_size
        with _no_autocast(feats.device):
            depth = batch.depth.flatten(0, 1).float()
            for i, (g, head) in enumerate(zip(gaussians, self.gauss_heads)):
                # every layer draws its own (random) PCA basis of the same targets, as the
                # authors' heads do; it feeds the layer's targets, renders and seg head
                basis = L.pca_basis(feats, m.pca_dim) if m.pca_dim > 0 else None
                # the target at the feature map's size: pixel_losses upsamples it view by view
                target = L.project_features(feats, basis, dim=1)
                proj = L.project_features(g.features, basis)
                seg_head = head.segment_head
                fn = _LayerLosses(self, batch, depth, target, seg_head)
                inputs = (g.means, g.quats, g.scales, g.covariances, g.opacities, proj,
                          *(seg_head.parameters() if seg_head is not None else ()))
                big = 4 * g.means.shape[0] * batch.num_views * H * W * (proj.shape[-1] + 2)
                if torch.is_grad_enabled() and big > L.RECOMPUTE_RENDER_BYTES:
                    # one layer's full-resolution render alive at a time (the backward
                    # renders it again, without recomputing the loss values)
                    feat, dep, *seg = L.recompute_in_backward(fn, *inputs)
                else:
                    feat, dep, *seg = fn(True, *inputs)
                losses[f"feat_{i}"] = feat
                losses[f"depth_{i}"] = dep
                if seg:
                    losses[f"seg_{i}"] = m.seg_loss_weight * seg[0]
                # --- beyond the paper (off in the paper presets): 3D loss, temporal rendering
                aux = LL.applies_to_layer(self.cfg, i)
                if lifted is not None and aux:
                    losses.update(LL.lifted_losses(self.cfg, g, lifted, proj, basis, i))
                if tc.temporal_weight > 0 and aux:
                    losses.update(temporal_losses(self, batch, g, proj, basis, i))
        return losses

    def train(self, mode: bool = True):
        super().train(mode)
        if self.backbone is not None:
            self.backbone.train(False)
        return self

    # ------------------------------------------------------------------ inference

    @torch.no_grad()
    def predict(self, batch: Batch, prototypes: Tensor, vocab=None,
                ref_points: Tensor | None = None, prompts: list[str] | None = None) -> Prediction:
        """Open-vocabulary occupancy of the last layer's Gaussians
        (:func:`gausstr.vocab.predict_occupancy` with ``cfg.vocab``).

        Args:
            prototypes: ``[K, C]`` text prototypes in the VFM space, one per prompt of
                ``vocab`` in order (or named by ``prompts``).
            vocab: a :class:`gausstr.vocab.Vocabulary` (None: from ``cfg.vocab.groups``, the
                16 default groups when empty).
            prompts: the prompt of each prototype row (rows are then picked by name).
        Returns:
            :class:`Prediction` (semantics ``[B, 200, 200, 16]`` uint8 on the Occ3D grid).
        """
        from .. import vocab as vocab_mod

        self._check_prototypes(prototypes)
        g = self.mean_gaussians(batch, ref_points)
        labels, density = vocab_mod.predict_occupancy(g, prototypes.to(g.features), vocab,
                                                      self.cfg.vocab, prompts=prompts)
        return Prediction(semantics=labels, density=density, gaussians=g)

    @torch.no_grad()
    def activations(self, batch: Batch, prototypes: Tensor, ref_points: Tensor | None = None,
                    **kwargs) -> Tensor:
        """Per-prompt activation grid ``[B, X, Y, Z, K]`` of the last layer's Gaussians
        (:func:`gausstr.vocab.prompt_activations`; ``kwargs`` e.g. ``prompts``, ``mode``)."""
        from .. import vocab as vocab_mod

        self._check_prototypes(prototypes)
        g = self.mean_gaussians(batch, ref_points)
        return vocab_mod.prompt_activations(g, prototypes.to(g.features), self.cfg.vocab,
                                            **kwargs)

    def _check_prototypes(self, prototypes: Tensor) -> None:
        C = self.cfg.model.feature_dim
        if prototypes.ndim != 2 or prototypes.shape[1] != C:
            raise GausstrError(f"text prototypes must be [K, {C}] (model.feature_dim), got "
                               f"{tuple(prototypes.shape)}; use prototypes made for this VFM")


class _LayerLosses:
    """``fn(values, means, quats, scales, covariances, opacities, features, *seg_params)``:
    render one decoder layer's Gaussians (``features``: PCA-projected) and return ``(feature
    loss, depth loss[, segmentation loss])``; ``values=False`` lets :func:`losses.pixel_losses`
    skip the values (a recomputation for the backward)."""

    def __init__(self, model: GaussTR, batch: Batch, depth: Tensor, target: Tensor, seg_head):
        self.model, self.batch, self.depth, self.target = model, batch, depth, target
        self.seg_head = seg_head

    def __call__(self, values: bool, means, quats, scales, covariances, opacities, features,
                 *seg_params):
        m = self.model.cfg.model
        with _no_autocast(means.device):
            g = Gaussians(means=means, quats=quats, scales=scales, covariances=covariances,
                          opacities=opacities, features=features)
            out = self.model.render(self.batch, g)
            rendered = out.features.flatten(0, 1)  # [B*V, q, H, W]
            feat, seg = L.pixel_losses(
                rendered, self.target, m.feat_loss_weight, seg_head=self.seg_head,
                labels=None if self.seg_head is None else self.batch.seg.flatten(0, 1),
                values=values)
            pred, alpha = out.depth.flatten(0, 1), out.alpha.flatten(0, 1)
            expected = m.depth_render == "expected"
            if expected:
                pred = L.expected_depth(pred, alpha, self.depth, m.depth_max)
            dep = L.depth_loss(pred, self.depth, m.depth_max, m.depth_loss_weight,
                               m.l1_loss_weight)
            if expected and m.alpha_loss_weight > 0:
                dep = dep + m.alpha_loss_weight * L.alpha_loss(alpha, self.depth, m.depth_max)
        return (feat, dep) if seg is None else (feat, dep, seg)


class _no_autocast:
    """Disable autocast on ``device`` for the geometry / losses (run in float32)."""

    def __init__(self, device):
        self.ctx = torch.autocast(device_type=torch.device(device).type, enabled=False)

    def __enter__(self):
        self.ctx.__enter__()

    def __exit__(self, *exc):
        return self.ctx.__exit__(*exc)


def build_model(cfg: Config, load_backbone: bool = True) -> GaussTR:
    """Build the GaussTR network described by ``cfg.model`` (random init, Deformable DETR /
    PyTorch default initialisations).

    With ``model.feature_source=dinov2`` the frozen DINOv2 weights load now, from the local
    file ``model.vit.checkpoint`` (facebookresearch/dinov2's key layout); a missing or
    mismatching file raises :class:`GausstrError`. An empty ``checkpoint`` keeps a random ViT
    (tests, benchmarks); ``load_backbone=False`` leaves it random too, for callers that load
    the ViT weights themselves (a GaussTR checkpoint that includes them).
    """
    model = GaussTR(cfg)
    ckpt = cfg.model.vit.checkpoint
    if model.backbone is not None and ckpt and load_backbone:
        load_dinov2_weights(model.backbone.vit, ckpt)
    return model
