"""EWA projection of 3D Gaussians into pinhole cameras (shared by every render backend).

Semantics follow gsplat's classic 3DGS projection (``fully_fused_projection``):

* camera-space centre ``t = R_wc @ mean + t_wc`` (``R_wc, t_wc`` from ``rigid_inverse(cam2ego)``),
  OpenCV camera frame, ``depth = t_z`` (metres);
* 2D centre ``uv = K'[:2, :3] @ t / t_z`` with ``K' = augmented_intrinsics(cam2img, img_aug_mat)``
  (pixels of the rendered image; pixel centres sit at integer + 0.5);
* 2D covariance ``Sigma2D = J R_wc Sigma R_wc^T J^T + eps2d * I`` (``eps2d = 0.3`` px^2
  dilation), with the projection Jacobian ``J = K'[:2, :2] @ [[1/z, 0, -x'/z^2], [0, 1/z, -y'/z^2]]``
  evaluated at ``x'/z, y'/z`` clamped to 1.3 times the field of view. For intrinsics without
  skew or rotation this is exactly gsplat's ``lim_x_pos = (W - cx) / fx + 0.3 * tan_fovx`` etc.;
  in general the limits are the bounding box (in normalised camera coordinates) of the image
  corners, widened by 0.3 of its half extent on each side, and ``J`` uses the whole 2x2 block
  of ``K'`` (gsplat's kernels assume ``K'`` diagonal);
* ``conic = inverse(Sigma2D)`` packed as ``(a, b, c)`` = ``[[a, b], [b, c]]``, with the
  determinant clamped to >= 1e-10;
* ``radius = ceil(3.33 * sqrt(lambda_max))`` pixels with
  ``lambda_max = (a+c)/2 + sqrt(max(0.01, ((a+c)/2)^2 - det))`` of ``Sigma2D`` (gsplat's rule);
  ``radius = 0`` (culled) when the centre's depth is not inside ``(near, far)``, the
  ``radius`` box misses the image, or ``Sigma2D`` is not positive definite (a non-PSD input).

Every tensor output is differentiable (radii are integers); degenerate inputs (zero scales,
points behind the camera) give finite values and finite gradients.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ..geometry import augmented_intrinsics, covariance, rigid_inverse

__all__ = ["Projected", "project_gaussians", "fov_limits", "ALPHA_MIN", "T_MIN", "ALPHA_MAX"]

# compositing constants shared by the backends (gsplat's values)
ALPHA_MIN = 1.0 / 255.0  # alpha below this is skipped
ALPHA_MAX = 0.999  # alpha is clamped to this
T_MIN = 1e-4  # a pixel stops before its transmittance would fall to this
SIGMA_EXTENT = 3.33  # radius in standard deviations


class Projected(NamedTuple):
    """Per-camera projected Gaussians (``B`` batch, ``V`` views, ``N`` Gaussians).

    means2d ``[B, V, N, 2]`` pixels; conics ``[B, V, N, 3]`` (a, b, c) of the inverse 2D
    covariance (1/px^2); depths ``[B, V, N]`` camera z (metres); radii ``[B, V, N]`` int32 pixels
    (0 = culled); covars2d ``[B, V, N, 2, 2]`` px^2 (dilation included).
    """

    means2d: Tensor
    conics: Tensor
    depths: Tensor
    radii: Tensor
    covars2d: Tensor


def fov_limits(K: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Clamp limits of ``x/z`` and ``y/z`` for the EWA Jacobian.

    Args:
        K: ``[..., 3, 3]`` intrinsics of the rendered image (pixels).
        image_size: ``(H, W)`` pixels.
    Returns:
        ``[..., 4]`` = ``(x_lo, x_hi, y_lo, y_hi)`` in normalised camera coordinates (no grad).
    """
    H, W = image_size
    K = K.detach()
    A = K[..., :2, :2]
    k = K[..., :2, 2]
    corners = torch.tensor([[0.0, 0.0], [W, 0.0], [0.0, H], [W, H]], dtype=K.dtype,
                           device=K.device)
    rel = corners - k[..., None, :]  # [..., 4, 2]
    n = torch.linalg.solve(A[..., None, :, :], rel[..., None]).squeeze(-1)  # [..., 4, 2]
    lo = n.amin(dim=-2)
    hi = n.amax(dim=-2)
    half = 0.5 * (hi - lo)
    lo = lo - 0.3 * half
    hi = hi + 0.3 * half
    return torch.stack([lo[..., 0], hi[..., 0], lo[..., 1], hi[..., 1]], dim=-1)


def project_gaussians(means: Tensor, covars: Tensor, cam2img: Tensor, cam2ego: Tensor,
                      image_size: tuple[int, int], img_aug_mat: Tensor | None = None,
                      near: float = 0.1, far: float = 100.0, eps2d: float = 0.3) -> Projected:
    """EWA-project Gaussians into every camera of their sample.

    Args:
        means: ``[B, N, 3]`` centres in the ego frame (metres).
        covars: ``[B, N, 3, 3]`` ego-frame covariances (metres^2).
        cam2img: ``[B, V, 3|4, 3|4]`` intrinsics of the original image (last row (0, 0, 1)).
        cam2ego: ``[B, V, 4, 4]`` camera-to-ego poses.
        image_size: ``(H, W)`` of the rendered (augmented) image, pixels.
        img_aug_mat: ``[B, V, 4, 4]`` original -> rendered pixel map, or None.
        near, far: centres with camera depth outside ``(near, far)`` metres are culled.
        eps2d: dilation added to the 2D covariance (px^2).
    Returns:
        :class:`Projected`, in the dtype of ``means``.
    """
    dtype = means.dtype
    H, W = int(image_size[0]), int(image_size[1])
    K = augmented_intrinsics(cam2img.to(dtype), None if img_aug_mat is None
                             else img_aug_mat.to(dtype))  # [B, V, 3, 3]
    w2c = rigid_inverse(cam2ego.to(dtype))  # [B, V, 4, 4]
    R = w2c[..., :3, :3]
    t = w2c[..., :3, 3]
    # camera-space centres and covariances: [B, V, N, 3], [B, V, N, 3, 3]
    mc = torch.einsum("bvij,bnj->bvni", R, means) + t[..., None, :]
    cc = torch.einsum("bvij,bnjk,bvlk->bvnil", R, covars, R)
    z = mc[..., 2]
    valid = (z > near) & (z < far)
    z_safe = torch.where(valid, z, torch.ones_like(z))
    x_n = mc[..., 0] / z_safe
    y_n = mc[..., 1] / z_safe
    Kb = K[..., None, :, :]  # [B, V, 1, 3, 3]
    u = Kb[..., 0, 0] * x_n + Kb[..., 0, 1] * y_n + Kb[..., 0, 2]
    v = Kb[..., 1, 0] * x_n + Kb[..., 1, 1] * y_n + Kb[..., 1, 2]
    means2d = torch.stack([u, v], dim=-1)

    lim = fov_limits(K, (H, W))[..., None, :]  # [B, V, 1, 4]
    xc = torch.minimum(torch.maximum(x_n, lim[..., 0]), lim[..., 1])
    yc = torch.minimum(torch.maximum(y_n, lim[..., 2]), lim[..., 3])
    rz = 1.0 / z_safe
    zero = torch.zeros_like(rz)
    Jn = torch.stack([rz, zero, -xc * rz, zero, rz, -yc * rz], dim=-1).reshape(z.shape + (2, 3))
    J = Kb[..., :2, :2] @ Jn  # [B, V, N, 2, 3]
    cov2 = J @ cc @ J.transpose(-1, -2)
    cov2 = cov2 + eps2d * torch.eye(2, dtype=dtype, device=means.device)
    c00 = cov2[..., 0, 0]
    c01 = 0.5 * (cov2[..., 0, 1] + cov2[..., 1, 0])
    c11 = cov2[..., 1, 1]
    det_raw = c00 * c11 - c01 * c01
    det = det_raw.clamp_min(1e-10)
    conics = torch.stack([c11 / det, -c01 / det, c00 / det], dim=-1)

    with torch.no_grad():
        b = 0.5 * (c00 + c11)
        lam = b + torch.sqrt(torch.clamp(b * b - det, min=0.01))
        radius = torch.ceil(SIGMA_EXTENT * torch.sqrt(lam))
        inside = ((u + radius > 0) & (u - radius < W) & (v + radius > 0) & (v - radius < H))
        # a 2D covariance that is not positive definite (only from an invalid, non-PSD 3D
        # covariance) is culled, as gsplat's kernels do for det <= 0
        pd = (det_raw > 0) & (c00 > 0)
        keep = (valid & inside & pd & torch.isfinite(radius) & torch.isfinite(u)
                & torch.isfinite(v))
        radii = torch.where(keep, radius, torch.zeros_like(radius)).to(torch.int32)
    return Projected(means2d, conics, z, radii, cov2)


def gaussian_covariances(quats: Tensor | None, scales: Tensor | None,
                         covars: Tensor | None) -> Tensor:
    """``covars`` if given, else ``covariance(scales, quats)``: ``[B, N, 3, 3]`` metres^2."""
    if covars is not None:
        return covars
    return covariance(scales, quats)
