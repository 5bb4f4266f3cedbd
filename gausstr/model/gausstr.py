"""GaussTR, the network: VFM features -> simple FPN -> Gaussian Transformer decoder ->
per-layer Gaussian heads. Its forward returns every layer's Gaussians and the VFM features
(:class:`GaussTROutput`); the losses are :class:`gausstr.model.criterion.Criterion`'s, the
test-time step (voxelised open-vocabulary occupancy) :class:`gausstr.inference.Inference`'s.
The network reads only ``cfg.model``.

Module / parameter names follow the authors' model (``neck``, ``decoder``, ``query_embeds``,
``gauss_heads``) so their weights map 1:1; the frozen DINOv2 lives under ``backbone.vit`` (its
own key layout is dinov2's).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from ..config import Config, ModelConfig, validate_section
from ..data.batch import Batch
from ..errors import GausstrError
from ..render import no_autocast as _no_autocast
from .backbone import DINOv2Backbone, DinoVisionTransformer, load_dinov2_weights
from .decoder import GaussTRDecoder
from .gaussians import Gaussians
from .head import GaussianHead, HeadOptions
from .neck import SimpleFPN

__all__ = ["GaussTR", "GaussTROutput", "build_model", "count_parameters"]


@dataclass
class GaussTROutput:
    """What :meth:`GaussTR.forward` returns: the Gaussians and what the losses need.

    Attributes:
        gaussians: one :class:`Gaussians` per decoder layer, ``[B, V*Q, ...]`` float32 in the
            ego frame (metres).
        features: ``[B*V, C, h, w]`` float32, the VFM patch features the decoder saw (the
            feature loss's targets).
        seg_heads: the auxiliary segmentation head of each layer (None without
            ``model.seg_classes``), applied by the criterion to the rendered features.
    """

    gaussians: list[Gaussians]
    features: Tensor
    seg_heads: list


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class GaussTR(nn.Module):
    """The GaussTR network, built from ``model`` (a :class:`ModelConfig`; a whole
    :class:`Config` is accepted and its ``model`` taken).

    Public API (``batch`` is a :class:`gausstr.data.Batch`):

    * ``model(batch, ref_points=None) -> GaussTROutput``: every layer's Gaussians and the VFM
      features (:class:`gausstr.model.criterion.Criterion` turns them into losses).
    * ``model.gaussians(batch, ref_points=None, last_only=False, options=None)
      -> list[Gaussians]``: one per decoder layer, ``M = V * num_queries`` Gaussians per frame
      in the ego frame; ``options``: the heads' test-time options (:class:`HeadOptions`).
    * ``model.extract_features(batch) -> [B*V, C, h, w]``: the VFM features.

    ``ref_points``: the initial reference points ``[B, V, Q, 2]`` (normalised ``(x, y)`` in
    [0, 1]); None draws them uniformly at random at every call, as the reference does in both
    training and testing.
    """

    def __init__(self, model: ModelConfig | Config):
        super().__init__()
        m = model.model if isinstance(model, Config) else model
        self.cfg = m
        validate_section(m, "model")  # each key's range, as a loaded config's
        if m.num_levels != 4:
            raise GausstrError(f"model.num_levels={m.num_levels}: the simple FPN makes exactly 4 "
                               "levels; set model.num_levels=4")
        if m.embed_dim % m.num_heads:
            raise GausstrError(f"model.embed_dim={m.embed_dim} is not divisible by "
                               f"model.num_heads={m.num_heads}")
        q = m.quirks
        if q.self_attn_heads and m.embed_dim % q.self_attn_heads:
            raise GausstrError(f"model.quirks.self_attn_heads={q.self_attn_heads}: must divide "
                               f"model.embed_dim={m.embed_dim} (0: same as model.num_heads)")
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
            global_self_attention=q.global_self_attention,
            self_attn_heads=q.self_attn_heads or m.num_heads)
        self.query_embeds = nn.Embedding(m.num_queries, m.embed_dim)
        seg_in = m.pca_dim if m.pca_dim > 0 else m.feature_dim
        self.gauss_heads = nn.ModuleList(
            GaussianHead(embed_dim=m.embed_dim, feature_dim=m.feature_dim,
                         seg_classes=m.seg_classes, seg_in_dim=seg_in, depth_max=m.depth_max,
                         scale_range=m.scale_range, scale_factor=m.scale_factor,
                         reapply_regression=q.reapply_regression, scale_focal=q.scale_focal,
                         feature_lift=m.extensions.feature_lift)
            for _ in range(m.num_layers))

    # ------------------------------------------------------------------ inputs

    def extract_features(self, batch: Batch) -> Tensor:
        """The VFM patch features ``[B*V, C, h, w]`` (float32): the batch's own
        (``precomputed``) or the frozen DINOv2's on ``batch.images`` (``dinov2``)."""
        m = self.cfg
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
        B, V, Q = batch.batch_size, batch.num_views, self.cfg.num_queries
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
                options: HeadOptions | None = None) -> list[Gaussians]:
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
        extra = options.head_kwargs() if options is not None else {}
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

    def gaussians(self, batch: Batch, ref_points: Tensor | None = None,
                  last_only: bool = False, options: HeadOptions | None = None,
                  features: Tensor | None = None, levels: list[Tensor] | None = None
                  ) -> list[Gaussians]:
        """One :class:`Gaussians` per decoder layer (``[B, V*Q, ...]``, float32, ego frame);
        ``last_only``: only the last layer's (a one-element list; inference uses no other).

        Args:
            options: the heads' test-time options (None: the paper's heads).
            features: ``[B*V, C, h, w]`` the VFM features when already extracted
                (:meth:`extract_features`); ``levels``: the neck's outputs of them (several
                draws of reference points share both).
        """
        feats = self.extract_features(batch) if features is None else features
        return self._decode(batch, feats, ref_points, last_only, levels, options)

    # ------------------------------------------------------------------ training

    def forward(self, batch: Batch, ref_points: Tensor | None = None) -> GaussTROutput:
        """Every decoder layer's Gaussians and the VFM features of ``batch`` (the losses are
        :class:`gausstr.model.criterion.Criterion`'s)."""
        feats = self.extract_features(batch)
        gaussians = self._decode(batch, feats, ref_points)
        return GaussTROutput(gaussians=gaussians, features=feats,
                             seg_heads=[h.segment_head for h in self.gauss_heads])

    def train(self, mode: bool = True):
        super().train(mode)
        if self.backbone is not None:
            self.backbone.train(False)
        return self


def build_model(cfg: Config | ModelConfig, load_backbone: bool = True) -> GaussTR:
    """Build the GaussTR network described by ``cfg.model`` (random init, Deformable DETR /
    PyTorch default initialisations; a :class:`ModelConfig` is taken as ``cfg.model``).

    With ``model.feature_source=dinov2`` the frozen DINOv2 weights load now, from the local
    file ``model.vit.checkpoint`` (facebookresearch/dinov2's key layout); a missing or
    mismatching file raises :class:`GausstrError`. An empty ``checkpoint`` keeps a random ViT
    (tests, benchmarks); ``load_backbone=False`` leaves it random too, for callers that load
    the ViT weights themselves (a GaussTR checkpoint that includes them).
    """
    model = GaussTR(cfg)
    ckpt = model.cfg.vit.checkpoint
    if model.backbone is not None and ckpt and load_backbone:
        load_dinov2_weights(model.backbone.vit, ckpt)
    return model
