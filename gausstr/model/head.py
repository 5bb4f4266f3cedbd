"""The Gaussian head of one decoder layer: queries -> 3D feature Gaussians in the ego frame.

Parameter names and shapes follow the authors' ``gauss_heads.N`` (``opacity_head``,
``feature_head``, ``scale_head``, ``regress_head``, optional ``segment_head``; each a 2-layer MLP
with hidden width 4 x input).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import GausstrError
from ..geometry import augmented_intrinsics, covariance, rotmat_to_quat, unproject
from .decoder import MLP, inverse_sigmoid
from .gaussians import Gaussians

__all__ = ["GaussianHead", "HeadOptions", "sample_depth", "sample_features"]


@dataclass(frozen=True)
class HeadOptions:
    """The Gaussian heads' test-time options (``inference.*``, beyond the paper; the defaults
    are the paper's heads): the mean's depth ``d0 * (1 + depth_refine * dd)``, every scale
    times ``scale``, the depth map sampled ``bilinear`` (the paper) or ``nearest``."""

    depth_refine: float = 1.0
    scale: float = 1.0
    depth_sample: str = "bilinear"

    def head_kwargs(self) -> dict:
        """The keyword arguments of :meth:`GaussianHead.forward`."""
        return dict(depth_refine=float(self.depth_refine), scale_mult=float(self.scale),
                    depth_sample=self.depth_sample)


def sample_depth(depth: Tensor, points: Tensor, mode: str = "bilinear") -> Tensor:
    """Sample depth maps at normalised points.

    Args:
        depth: ``[N, H, W]`` metres.
        points: ``[N, Q, 2]`` normalised ``(x, y)`` in [0, 1] (``align_corners=False``: pixel
            ``i``'s centre is at ``(i + 0.5) / W``; outside the map the depth is 0).
        mode: ``bilinear`` (the paper) or ``nearest`` (the depth of the pixel the point lies
            in).
    Returns:
        ``[N, Q]`` metres.
    """
    if mode not in ("bilinear", "nearest"):
        raise GausstrError(f"depth sampling must be 'bilinear' or 'nearest', got {mode!r}")
    grid = (points * 2 - 1)[:, :, None, :].to(depth.dtype)  # [N, Q, 1, 2]
    out = F.grid_sample(depth[:, None], grid, mode=mode, padding_mode="zeros",
                        align_corners=False)
    return out[:, 0, :, 0]


def sample_features(feature_map: Tensor, points: Tensor) -> Tensor:
    """Bilinear sample of feature maps at normalised points (the convention of
    :func:`sample_depth`: ``align_corners=False``, zeros outside the map).

    Args:
        feature_map: ``[N, C, h, w]``.
        points: ``[N, Q, 2]`` normalised ``(x, y)`` in [0, 1].
    Returns:
        ``[N, Q, C]``.
    """
    grid = (points * 2 - 1)[:, :, None, :].to(feature_map.dtype)  # [N, Q, 1, 2]
    out = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros",
                        align_corners=False)  # [N, C, Q, 1]
    return out[..., 0].transpose(1, 2)


class GaussianHead(nn.Module):
    """Turns one decoder layer's queries into Gaussians.

    Args:
        embed_dim: query width ``E``.
        feature_dim: VFM width ``C`` of the Gaussian features.
        seg_classes: classes of the auxiliary segmentation head (0: none).
        seg_in_dim: input width of that head (the PCA width of the rendered features).
        depth_max: depth maps are clamped to this before sampling (metres).
        scale_range, scale_factor: ``scale = (1 + scale_range * sigmoid(MLP)) * s *
            scale_factor / f_x`` with ``s`` the depth map sampled at the point (clamped to
            ``depth_max``), *not* the refined depth ``s * (1 + dd)`` that places the mean (the
            authors' rule).
        reapply_regression: the authors' quirk: apply ``regress_head`` once more, on the
            layer's *normed* output, to the point the decoder already refined (its ``dd`` is
            then the one used). False: the decoder's own refinement and ``dd`` are used.
        scale_focal: ``"original"``: ``f_x`` of ``cam2img`` (the authors' code: the original,
            un-augmented intrinsics, so a Gaussian's metric size does not depend on the input
            resize); ``"augmented"``: ``f_x`` of the augmented intrinsics.
        feature_lift: beyond the paper (``model.extensions.feature_lift``; False in the paper presets): a
            Gaussian's feature is the frame's VFM feature map bilinearly sampled at its final 2D
            point plus ``lift_gate * feature_head(hidden)``, a residual whose learnable scalar
            gate starts at 0 (so training starts from the lifted per-pixel features). False:
            ``feature_head(hidden)`` alone (the paper) and no ``lift_gate`` parameter.
    """

    def __init__(self, embed_dim: int = 256, feature_dim: int = 768, seg_classes: int = 0,
                 seg_in_dim: int = 128, depth_max: float = 51.2, scale_range: float = 15.0,
                 scale_factor: float = 7.5, reapply_regression: bool = True,
                 scale_focal: str = "original", feature_lift: bool = False):
        super().__init__()
        self.opacity_head = MLP(embed_dim, 4 * embed_dim, 1)
        self.feature_head = MLP(embed_dim, 4 * embed_dim, feature_dim)
        self.scale_head = MLP(embed_dim, 4 * embed_dim, 3)
        self.regress_head = MLP(embed_dim, 4 * embed_dim, 3)
        self.segment_head = MLP(seg_in_dim, 4 * seg_in_dim, seg_classes) if seg_classes else None
        self.depth_max = depth_max
        self.scale_range, self.scale_factor = scale_range, scale_factor
        self.reapply_regression = reapply_regression
        if scale_focal not in ("original", "augmented"):
            raise ValueError(f"scale_focal must be 'original' or 'augmented', got {scale_focal!r}")
        self.scale_focal = scale_focal
        self.feature_lift = feature_lift
        if feature_lift:
            self.lift_gate = nn.Parameter(torch.zeros(()))

    def forward(self, hidden: Tensor, refined: Tensor, delta: Tensor, depth: Tensor,
                cam2img: Tensor, cam2ego: Tensor, img_aug_mat: Tensor | None,
                image_size: tuple[int, int], feature_map: Tensor | None = None,
                depth_refine: float = 1.0, scale_mult: float = 1.0,
                depth_sample: str = "bilinear") -> tuple[Gaussians, Tensor]:
        """
        Args:
            hidden: ``[B, V, Q, E]`` the layer's normed output.
            refined: ``[B, V, Q, 2]`` the decoder's refined points (normalised ``(x, y)``);
                detached here whatever the caller passes, as in the authors' decoder, so no
                gradient reaches the decoder through the head's points.
            delta: ``[B, V, Q, 3]`` the decoder's regression output ``(du, dv, dd)``.
            depth: ``[B, V, H, W]`` depth maps (metres).
            cam2img, cam2ego, img_aug_mat: ``[B, V, 4, 4]`` cameras (see ``gausstr.geometry``).
            image_size: ``(H, W)`` of the (augmented) input, pixels.
            feature_map: ``[B*V, C, h, w]`` the VFM features (needed with ``feature_lift``,
                ignored without).
            depth_refine, scale_mult: beyond the paper, inference only
                (``inference.depth_refine`` / ``inference.scale``; 1 = the paper, see
                :class:`HeadOptions`): the mean's depth is ``d0 * (1 +
                depth_refine * dd)`` and the scales are multiplied by ``scale_mult``;
                ``depth_sample`` (``inference.depth_sample``): :func:`sample_depth`'s mode.
        Returns:
            ``(gaussians, points)``: :class:`Gaussians` with ``M = V * Q`` per frame (float32)
            and the final 2D points ``[B, V, Q, 2]`` in [0, 1].
        """
        B, V, Q, _ = hidden.shape
        H, W = image_size
        refined = refined.detach()
        if self.reapply_regression:
            delta = self.regress_head(hidden)
            points = (delta[..., :2] + inverse_sigmoid(refined)).sigmoid()
        else:
            points = refined
        points, delta = points.float(), delta.float()
        d0 = sample_depth(depth.clamp(max=self.depth_max).flatten(0, 1).float(),
                          points.flatten(0, 1), depth_sample).view(B, V, Q)
        d = d0 * (1 + depth_refine * delta[..., 2])  # x 1.0 is exact: the paper's d
        wh = torch.tensor([W, H], dtype=points.dtype, device=points.device)
        uvd = torch.cat([points * wh, d[..., None]], dim=-1)
        means = unproject(uvd, cam2img.float(), cam2ego.float(),
                          None if img_aug_mat is None else img_aug_mat.float())
        opacities = self.opacity_head(hidden).float().sigmoid()[..., 0]
        features = self.feature_head(hidden).float()
        if self.feature_lift:
            if feature_map is None:
                raise ValueError("feature_lift needs the feature map [B*V, C, h, w]")
            lifted = sample_features(feature_map.float(), points.flatten(0, 1)).view(B, V, Q, -1)
            features = lifted + self.lift_gate * features
        if self.scale_focal == "augmented":
            fx = augmented_intrinsics(cam2img.float(), None if img_aug_mat is None
                                      else img_aug_mat.float())[..., 0, 0]
        else:
            fx = cam2img[..., 0, 0].float()
        # the sampled depth d0, not the refined d (the authors' rule)
        unit = (d0 * self.scale_factor / fx[..., None]).clamp(min=1e-6)  # [B, V, Q]
        scales = (1 + self.scale_range * self.scale_head(hidden).float().sigmoid()) * \
            (unit[..., None] * scale_mult)
        quats = rotmat_to_quat(cam2ego[..., :3, :3].float())[:, :, None].expand(B, V, Q, 4)
        cov = covariance(scales, quats)
        g = Gaussians(means=means.reshape(B, V * Q, 3), quats=quats.reshape(B, V * Q, 4),
                      scales=scales.reshape(B, V * Q, 3), covariances=cov.reshape(B, V * Q, 3, 3),
                      opacities=opacities.reshape(B, V * Q), features=features.reshape(B, V * Q, -1))
        return g, points
