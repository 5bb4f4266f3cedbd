"""Fixtures for tests and benchmarks: a synthetic surround-view frame, no dataset needed.

- :func:`nuscenes_rig`: 6 cameras yawed like nuScenes, at a height above the ground plane;
- :func:`synthetic_batch`: a :class:`gausstr.data.Batch` of that rig looking at a flat ground
  plane (depth, smooth random VFM features, optional images and segmentation);
- :func:`with_static_neighbours`: the temporal neighbours of a batch (the same cameras moved
  along the ego x axis), for temporal rendering.

Units: metres (ego frame: x forward, y left, z up; the ground is ``z = 0``), pixels, degrees.
"""

from __future__ import annotations

import math

import torch

from .config import Config
from .data.batch import Batch
from .geometry import unproject

__all__ = ["nuscenes_rig", "synthetic_batch", "with_static_neighbours"]

# nuScenes-like yaw of the 6 cameras (degrees): FRONT, FRONT_RIGHT, FRONT_LEFT, BACK,
# BACK_LEFT, BACK_RIGHT
_YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)


def nuscenes_rig(batch_size: int = 1, num_views: int = 6, height: float = 1.5,
                 focal: float = 1260.0, size=(900, 1600),
                 pitch_deg: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Cameras at ``height`` m above the ground plane ``z = 0``, yawed like nuScenes and
    pitched down by ``pitch_deg`` degrees.

    Returns ``(cam2img, cam2ego)``, both float32 ``[batch_size, num_views, 4, 4]``: the
    intrinsics of the original image ``size`` = (H, W) px (focal length ``focal`` px, the
    principal point at the centre) and the camera-to-ego poses (camera axes x right, y down,
    z forward; the camera centres 1 m from the ego z axis, in metres). Views past 6
    repeat the yaws, turned by ``360 * (i // 6) / num_views`` degrees.
    """
    H0, W0 = size
    K = torch.eye(4)
    K[0, 0] = K[1, 1] = focal
    K[0, 2], K[1, 2] = W0 / 2, H0 / 2
    Ts = []
    for i in range(num_views):
        yaw = math.radians(_YAWS[i % 6] + 360.0 * (i // 6) / max(1, num_views))
        c, s = math.cos(yaw), math.sin(yaw)
        cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
        fwd = torch.tensor([c * cp, s * cp, -sp])
        right = torch.tensor([s, -c, 0.0])
        down = torch.tensor([-c * sp, -s * sp, -cp])
        T = torch.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = right, down, fwd
        T[:3, 3] = torch.tensor([1.0 * c, 1.0 * s, height])
        Ts.append(T)
    cam2ego = torch.stack(Ts).expand(batch_size, num_views, 4, 4).clone()
    return K.expand(batch_size, num_views, 4, 4).clone(), cam2ego


def synthetic_batch(cfg: Config, batch_size: int = 1, num_views: int = 6, image_size=None,
                    seed: int = 0, images: bool | None = None, seg: bool | None = None,
                    device: str = "cpu", pitch_deg: float = 0.0, labels: bool = False) -> Batch:
    """A frame for ``cfg.model``: the :func:`nuscenes_rig` over a flat ground plane, on
    ``device``, deterministic given ``seed``.

    With ``B = batch_size``, ``V = num_views``, ``(H, W) = image_size`` (px; default
    ``cfg.data.image_size``), ``p = model.patch_size``, ``C = model.feature_dim``:

    - ``cam2img``, ``cam2ego``, ``img_aug_mat`` ``[B, V, 4, 4]``: the rig's intrinsics (of the
      1600 x 900 original) and poses (m), and the augmentation that resizes the original to
      width ``W`` and crops its bottom ``H`` rows;
    - ``depth`` ``[B, V, H, W]`` (m): the plane's z-depth per pixel (sky: 80 m, beyond the
      51.2 m limit);
    - ``features`` ``[B, V, C, H / p, W / p]`` (None when the model runs DINOv2): a fixed random
      linear map of smooth functions of the ground position (and a sky code), so rendered
      Gaussians can actually explain them;
    - ``images`` ``[B, V, 3, H, W]`` random in [0, 1] when the model runs DINOv2 or
      ``images=True`` (else None);
    - ``seg`` ``[B, V, H, W]`` (int64; when ``model.seg_classes``, or ``seg=True``, else None):
      a label in ``1 .. max(1, seg_classes - 1)`` (at most 8 distinct) per ground cell, 0
      (ignored) for the sky;
    - ``tokens`` ``synthetic-<seed>-<b>``, empty ``meta`` dicts.

    - with ``labels``: ``occ [B, 200, 200, 16]`` uint8 Occ3D labels of the plane (z layer 2,
      ``[-0.2, 0.2)`` m: driveable surface 11; free 17 elsewhere), ``mask_camera`` the layers
      2..7 (the plane and the 2.4 m above it), ``mask_lidar`` everything.

    ``pitch_deg`` tilts the cameras down (degrees; 25: no sky).
    """
    m = cfg.model
    H, W = image_size or cfg.data.image_size
    p, C = m.patch_size, m.feature_dim
    g = torch.Generator().manual_seed(seed)
    cam2img, cam2ego = nuscenes_rig(batch_size, num_views, pitch_deg=pitch_deg)
    s = W / 1600.0
    A = torch.eye(4).expand(batch_size, num_views, 4, 4).clone()
    A[..., 0, 0] = A[..., 1, 1] = s
    A[..., 1, 3] = -(900 * s - H)  # bottom-aligned crop
    # rays through every augmented pixel centre at z-depth 1
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    uvd = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, 1, -1, 3).double()
    pts = unproject(uvd.expand(batch_size, num_views, -1, 3), cam2img.double(), cam2ego.double(),
                    A.double())  # ego points at depth 1
    org = cam2ego[..., None, :3, 3].double()
    dz = pts[..., 2] - org[..., 2]
    ground = dz < -1e-3
    depth = torch.where(ground, -org[..., 2] / dz.clamp(max=-1e-3), torch.full_like(dz, 80.0))
    xy = org[..., :2] + (pts[..., :2] - org[..., :2]) * depth[..., None]
    depth = depth.float().reshape(batch_size, num_views, H, W)
    # smooth scene "semantics": 8 sinusoids of the ground position, sky gets its own code
    freqs = torch.randn(8, 2, generator=g, dtype=torch.float64) * 0.5
    phase = torch.rand(8, generator=g, dtype=torch.float64) * 6.28
    code = torch.sin(xy @ freqs.T + phase)  # [B, V, HW, 8]
    code = torch.where(ground[..., None], code, torch.zeros_like(code))
    code = torch.cat([code, (~ground).double()[..., None] * 2.0], -1)  # [B, V, HW, 9]
    mix = torch.randn(9, C, generator=g, dtype=torch.float64)
    # the patch average of a linear map of the code is the linear map of the code's patch
    # average: pool the 9 code channels, then mix them up to C at the feature map's size (the
    # full-resolution C-wide map of FeatUp's 6 x 432 x 768 x 512 in float64 would not fit)
    code_px = code.reshape(batch_size * num_views, H, W, 9).permute(0, 3, 1, 2)
    pooled = torch.nn.functional.avg_pool2d(code_px, p).permute(0, 2, 3, 1)  # [BV, h, w, 9]
    feats = (pooled @ mix).float().permute(0, 3, 1, 2).reshape(batch_size, num_views, C,
                                                                H // p, W // p)
    want_images = images if images is not None else m.feature_source == "dinov2"
    want_seg = seg if seg is not None else m.seg_classes > 0
    imgs = torch.rand(batch_size, num_views, 3, H, W, generator=g) if want_images else None
    segs = None
    if want_seg:
        cls = (code[..., :3] > 0).long() @ torch.tensor([1, 2, 4]) + 1  # 1..8 on the ground
        cls = torch.where(ground, cls, torch.zeros_like(cls))  # sky: ignored
        segs = cls.clamp(max=max(1, m.seg_classes - 1)).reshape(batch_size, num_views, H, W)
    occ = cam = lidar = None
    if labels:
        occ = torch.full((batch_size, 200, 200, 16), 17, dtype=torch.uint8)
        occ[..., 2] = 11
        cam = torch.zeros(occ.shape, dtype=torch.bool)
        cam[..., 2:8] = True
        lidar = torch.ones(occ.shape, dtype=torch.bool)
    b = Batch(cam2img=cam2img, cam2ego=cam2ego, img_aug_mat=A, depth=depth,
              features=None if m.feature_source == "dinov2" else feats, images=imgs, seg=segs,
              occ=occ, mask_camera=cam, mask_lidar=lidar,
              tokens=[f"synthetic-{seed}-{i}" for i in range(batch_size)],
              meta=[{} for _ in range(batch_size)])
    return b.to(device)


def with_static_neighbours(batch: Batch, offsets=(-1.0, 1.0)) -> Batch:
    """``batch`` (its ``meta`` set in place, and returned) with ``meta[b]["adjacent"]`` for
    temporal rendering: one neighbour per offset, the same cameras moved by ``offset`` metres
    along the ego x axis (a static scene seen from a car driving on) with the key frame's own
    maps (the cost of the step, not its meaning).

    With ``T = len(offsets)``, ``V`` views: ``valid`` bool ``[T]`` (all True), ``tokens``
    (``<token>-adj<i>``), ``cam2key`` ``[T, V, 4, 4]`` (neighbour camera to key-frame ego, m),
    ``cam2img`` / ``img_aug_mat`` ``[T, V, 4, 4]``, ``depth`` ``[T, V, H, W]`` (m) and
    ``features`` ``[T, V, C, h, w]`` (None when the batch has none): the key frame's, expanded
    (views, not copies).
    """
    T = len(offsets)
    for b in range(batch.batch_size):
        shift = torch.eye(4).repeat(T, 1, 1)
        shift[:, 0, 3] = torch.tensor(offsets)
        cam2key = shift[:, None].to(batch.cam2ego) @ batch.cam2ego[b][None]  # [T, V, 4, 4]
        batch.meta[b]["adjacent"] = {
            "valid": torch.ones(T, dtype=torch.bool),
            "tokens": [f"{batch.tokens[b]}-adj{i}" for i in range(T)],
            "cam2key": cam2key, "cam2img": batch.cam2img[b][None].expand(T, -1, -1, -1),
            "img_aug_mat": batch.img_aug_mat[b][None].expand(T, -1, -1, -1),
            "depth": batch.depth[b][None].expand(T, -1, -1, -1),
            "features": None if batch.features is None else
            batch.features[b][None].expand(T, *batch.features.shape[1:])}
    return batch
