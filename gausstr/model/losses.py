"""Self-supervised losses of GaussTR, as the authors train it: PCA-reduced cosine feature loss,
mmseg SILog + L1 depth loss, optional auxiliary segmentation cross-entropy. Every loss is
NaN-safe: an empty valid mask contributes 0."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["pca_basis", "project_features", "upsample_features", "feature_loss",
           "depth_target", "silog_loss", "l1_loss", "depth_loss", "seg_loss"]


def pca_basis(features: Tensor, q: int = 128, niter: int = 4) -> Tensor:
    """Principal directions of the target features of a whole batch.

    Args:
        features: ``[N, C, h, w]`` VFM patch features (every patch of every view is a sample).
        q: number of components (clipped to ``min(C, N*h*w)``).
        niter: subspace iterations of ``torch.pca_lowrank`` (which centres the data).
    Returns:
        ``[C, q]`` orthonormal columns, in ``features``' dtype (computed in float64). With
        fewer than ``q`` samples or channels the missing columns are zero (the projected width
        stays ``q``; zero channels do not change cosines).
    """
    C = features.shape[1]
    x = features.detach().transpose(0, 1).reshape(C, -1).T.double()
    k = min(q, C, x.shape[0])
    _, _, v = torch.pca_lowrank(x, q=k, niter=niter)
    if k < q:
        v = torch.cat([v, v.new_zeros(C, q - k)], dim=1)
    return v.to(features.dtype)


def project_features(x: Tensor, basis: Tensor | None, dim: int = -1) -> Tensor:
    """Project features on ``basis [C, q]`` along ``dim`` *without centring*; None: identity."""
    if basis is None:
        return x
    x = x.movedim(dim, -1)
    return (x @ basis.to(x.dtype)).movedim(-1, dim)


def upsample_features(features: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Bilinear upsampling ``[N, C, h, w] -> [N, C, H, W]`` (``align_corners=False``; with
    ``H = h * p`` this is upsampling by the patch size ``p``)."""
    return F.interpolate(features, size=tuple(image_size), mode="bilinear", align_corners=False)


def feature_loss(rendered: Tensor, target: Tensor, weight: float = 5.0, eps: float = 1e-8) -> Tensor:
    """``weight * mean over pixels of (1 - cos(rendered, target))``.

    Args:
        rendered, target: ``[N, C, H, W]`` (channels compared per pixel).
    Returns:
        scalar.
    """
    cos = F.cosine_similarity(rendered.float(), target.float(), dim=1, eps=eps)
    return weight * (1 - cos).mean()


def depth_target(depth: Tensor, depth_max: float = 51.2) -> Tensor:
    """Depths ``>= depth_max`` (sky, beyond range) become ``1e-3``: such pixels learn to
    render (almost) nothing. Same shape as ``depth`` (metres)."""
    return torch.where(depth < depth_max, depth, torch.full_like(depth, 1e-3))


def silog_loss(pred: Tensor, target: Tensor, lambd: float = 0.5, eps: float = 1e-6) -> Tensor:
    """mmseg's SILog: per image ``sqrt(mean(delta^2) - lambd * mean(delta)^2)`` with
    ``delta = log(target) - log(pred)`` over the pixels with ``target > 0`` (both clamped to
    ``eps`` before the log), averaged over images; an image without valid pixels gives 0.

    Args:
        pred, target: ``[N, H, W]`` (or ``[N, ...]``) depths in metres.
    Returns:
        scalar.
    """
    pred, target = pred.float().flatten(1), target.float().flatten(1)
    valid = target > 0
    delta = torch.log(target.clamp(min=eps)) - torch.log(pred.clamp(min=eps))
    valid = valid & ~torch.isnan(delta)
    delta = torch.where(valid, delta, torch.zeros_like(delta))
    n = valid.sum(1).clamp(min=1).to(delta.dtype)
    mean_sq = delta.pow(2).sum(1) / n
    mean = delta.sum(1) / n
    var = (mean_sq - lambd * mean.pow(2)).clamp(min=1e-12)
    per_image = torch.where(valid.any(1), var.sqrt(), torch.zeros_like(var))
    return per_image.mean()


def l1_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Mean ``|pred - target|`` over pixels with ``target != 0`` (0 when there are none)."""
    mask = target != 0
    diff = (pred.float() - target.float()).abs()
    return (diff * mask).sum() / mask.sum().clamp(min=1)


def depth_loss(pred: Tensor, depth: Tensor, depth_max: float = 51.2, silog_weight: float = 1.0,
               l1_weight: float = 0.2) -> Tensor:
    """``silog_weight * SILog + l1_weight * L1`` of rendered depth ``pred [N, H, W]`` against
    the depth maps ``depth [N, H, W]`` after :func:`depth_target`. Scalar."""
    target = depth_target(depth, depth_max)
    return silog_weight * silog_loss(pred, target) + l1_weight * l1_loss(pred, target)


def seg_loss(logits: Tensor, labels: Tensor, ignore_index: int = 0) -> Tensor:
    """Cross-entropy of ``logits [N, K, H, W]`` against ``labels [N, H, W]`` (int), ignoring
    ``ignore_index``; 0 when every pixel is ignored."""
    labels = labels.long()
    valid = labels != ignore_index
    ce = F.cross_entropy(logits.float(), torch.where(valid, labels, 0), reduction="none")
    return (ce * valid).sum() / valid.sum().clamp(min=1)
