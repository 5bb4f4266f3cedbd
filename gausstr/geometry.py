"""Camera geometry: pixels <-> ego-frame points, rotations and covariances.

Conventions (shared by the whole package; the frames are nuScenes', the matrix names those of
the authors' implementation):

* Ego frame: metres, x forward, y left, z up.
* Camera frame (OpenCV): x right, y down, z forward (the optical axis); ``depth`` is the
  z coordinate in metres (z-depth), not the distance along the ray.
* ``cam2img``: the 3x3 (or 4x4, top-left 3x3 used) pinhole intrinsic matrix of the *original*
  image, in pixels; pixel centres sit at integer + 0.5.
* ``cam2ego``: the 4x4 rigid camera-to-ego pose.
* ``img_aug_mat``: the 4x4 matrix mapping original pixel coordinates to augmented ones:
  ``uv_aug = A[:2, :2] @ uv + A[:2, 3]`` (resize / flip / rotation in the 2x2 block, the crop's
  translation in ``[:2, 3]``). ``None`` means the identity.
* Quaternions are ``(w, x, y, z)``.

Batching: point functions take points ``[..., N, D]`` and matrices ``[..., 4, 4]`` (or
``[..., 3, 3]``); the matrices' leading dims broadcast against the points' leading dims *other
than N*, so ``uvd [B, V, N, 3]`` goes with ``cam2img [B, V, 4, 4]``. Every function is
differentiable and works in float32 and float64; :func:`unproject` and :func:`project` compute
in float64 internally and return the input's dtype, so a float32 round trip is limited only by
float32's rounding of the outputs.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "unproject",
    "project",
    "augmented_intrinsics",
    "aug_affine",
    "rigid_inverse",
    "transform_points",
    "quat_to_rotmat",
    "rotmat_to_quat",
    "covariance",
]


def _intrinsic3(cam2img: Tensor) -> Tensor:
    """``[..., 3|4, 3|4]`` -> the 3x3 pinhole block ``[..., 3, 3]``."""
    if cam2img.shape[-2:] not in ((3, 3), (4, 4)):
        raise ValueError(f"cam2img must be [..., 3, 3] or [..., 4, 4], got {tuple(cam2img.shape)}")
    return cam2img[..., :3, :3]


def _f64(*tensors):
    return tuple(None if t is None else t.to(torch.float64) for t in tensors)


def aug_affine(img_aug_mat: Tensor | None, like: Tensor) -> tuple[Tensor, Tensor]:
    """Split ``img_aug_mat [..., 4, 4]`` into its 2x2 block ``[..., 2, 2]`` and translation
    ``[..., 2]`` (pixels). ``None`` gives the identity in ``like``'s dtype and device."""
    if img_aug_mat is None:
        eye = torch.eye(2, dtype=like.dtype, device=like.device)
        return eye, torch.zeros(2, dtype=like.dtype, device=like.device)
    if img_aug_mat.shape[-2:] != (4, 4):
        raise ValueError(f"img_aug_mat must be [..., 4, 4], got {tuple(img_aug_mat.shape)}")
    return img_aug_mat[..., :2, :2], img_aug_mat[..., :2, 3]


def rigid_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid transforms ``T [..., 4, 4]`` (rotation + translation)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = R.transpose(-1, -2)
    top = torch.cat([Rt, -Rt @ t], dim=-1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 0, 3] = 1
    return torch.cat([top, bottom], dim=-2)


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply ``T [..., 4, 4]`` to ``points [..., N, 3]`` -> ``[..., N, 3]``."""
    R = T[..., None, :3, :3]
    t = T[..., None, :3, 3]
    return (R @ points[..., None]).squeeze(-1) + t


def augmented_intrinsics(cam2img: Tensor, img_aug_mat: Tensor | None = None) -> Tensor:
    """Intrinsics of the augmented image: ``K' = M @ K`` with ``M = [[A, t], [0, 0, 1]]``.

    Args:
        cam2img: ``[..., 3|4, 3|4]`` intrinsics of the original image (pixels).
        img_aug_mat: ``[..., 4, 4]`` original -> augmented pixel map, or None.
    Returns:
        ``[..., 3, 3]`` intrinsics that map camera points straight to augmented pixels.
    """
    K = _intrinsic3(cam2img)
    if img_aug_mat is None:
        return K.clone()
    A, t = aug_affine(img_aug_mat, K)
    M = torch.zeros(torch.broadcast_shapes(A.shape[:-2], K.shape[:-2]) + (3, 3),
                    dtype=K.dtype, device=K.device)
    M[..., :2, :2] = A
    M[..., :2, 2] = t
    M[..., 2, 2] = 1
    return M @ K


def unproject(uvd: Tensor, cam2img: Tensor, cam2ego: Tensor,
              img_aug_mat: Tensor | None = None) -> Tensor:
    """Lift pixels with depth to ego-frame points.

    Args:
        uvd: ``[..., N, 3]``: ``(u, v)`` in pixels of the *augmented* image and z-depth in metres.
        cam2img: ``[..., 3|4, 3|4]`` intrinsics of the original image.
        cam2ego: ``[..., 4, 4]`` camera-to-ego pose.
        img_aug_mat: ``[..., 4, 4]`` original -> augmented pixel map, or None.
    Returns:
        ``[..., N, 3]`` points in the ego frame (metres).
    """
    if uvd.shape[-1] != 3:
        raise ValueError(f"uvd must be [..., N, 3], got {tuple(uvd.shape)}")
    dtype = uvd.dtype
    uvd, cam2img, cam2ego, img_aug_mat = _f64(uvd, cam2img, cam2ego, img_aug_mat)
    K = augmented_intrinsics(cam2img, img_aug_mat)
    Kinv = torch.linalg.inv(K)
    d = uvd[..., 2:3]
    pix = torch.cat([uvd[..., :2] * d, d], dim=-1)  # [..., N, 3]
    cam = (Kinv[..., None, :, :] @ pix[..., None]).squeeze(-1)
    return transform_points(cam2ego, cam).to(dtype)


def project(points: Tensor, cam2img: Tensor, cam2ego: Tensor,
            img_aug_mat: Tensor | None = None, eps: float = 1e-12) -> tuple[Tensor, Tensor]:
    """Project ego-frame points into the (augmented) image.

    Args:
        points: ``[..., N, 3]`` ego-frame points (metres).
        cam2img, cam2ego, img_aug_mat: as in :func:`unproject`.
        eps: guard for the division by depth (the sign of the depth is kept).
    Returns:
        ``uv [..., N, 2]`` in augmented pixels, ``depth [..., N]`` z-depth in metres (negative
        behind the camera).
    """
    if points.shape[-1] != 3:
        raise ValueError(f"points must be [..., N, 3], got {tuple(points.shape)}")
    dtype = points.dtype
    points, cam2img, cam2ego, img_aug_mat = _f64(points, cam2img, cam2ego, img_aug_mat)
    cam = transform_points(rigid_inverse(cam2ego), points)
    K = augmented_intrinsics(cam2img, img_aug_mat)
    pix = (K[..., None, :, :] @ cam[..., None]).squeeze(-1)
    z = pix[..., 2]
    safe = torch.where(z.abs() < eps, torch.where(z < 0, -eps, eps), z)
    uv = pix[..., :2] / safe[..., None]
    return uv.to(dtype), cam[..., 2].to(dtype)


def quat_to_rotmat(quats: Tensor) -> Tensor:
    """Unit quaternions ``[..., 4]`` (w, x, y, z; normalised here) -> rotations ``[..., 3, 3]``."""
    q = quats / quats.norm(dim=-1, keepdim=True).clamp_min(torch.finfo(quats.dtype).tiny)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: Tensor) -> Tensor:
    """Rotations ``[..., 3, 3]`` -> unit quaternions ``[..., 4]`` (w, x, y, z), with w >= 0.

    A slightly non-orthonormal input is first projected to the nearest rotation (polar
    decomposition by SVD) instead of failing.
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be [..., 3, 3], got {tuple(R.shape)}")
    U, _, Vh = torch.linalg.svd(R)
    det = torch.det(U @ Vh)
    D = torch.ones(R.shape[:-1], dtype=R.dtype, device=R.device)
    D[..., 2] = torch.sign(det) + (det == 0).to(R.dtype)
    R = U @ torch.diag_embed(D) @ Vh
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Shepperd: four candidate quaternions, pick the best-conditioned one per matrix.
    cands = torch.stack([
        torch.stack([1 + tr, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                     m[..., 1, 0] - m[..., 0, 1]], -1),
        torch.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                     m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0]], -1),
        torch.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0],
                     1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], m[..., 1, 2] + m[..., 2, 1]], -1),
        torch.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                     m[..., 1, 2] + m[..., 2, 1], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1),
    ], dim=-2)  # [..., 4, 4]; candidate i has component i = 4 q_i^2 / (2 |q_i|)
    diag = torch.stack([1 + tr, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                        1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]], -1)
    best = diag.argmax(-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def covariance(scales: Tensor, quats: Tensor) -> Tensor:
    """3D covariances ``Sigma = R S S^T R^T``.

    Args:
        scales: ``[..., 3]`` standard deviations along the Gaussian's own axes (metres).
        quats: ``[..., 4]`` rotations (w, x, y, z).
    Returns:
        ``[..., 3, 3]`` covariances (metres^2).
    """
    RS = quat_to_rotmat(quats) * scales[..., None, :]
    return RS @ RS.transpose(-1, -2)
