"""The nuScenes sensor rig: 6 surround cameras and a roof lidar (approximate calibration).

Frames (see ``gausstr.geometry``): ego x forward, y left, z up (metres, origin on the ground
below the rear axle); camera OpenCV (x right, y down, z forward). Camera yaw is measured in the
ego frame, counter-clockwise from +x (so CAM_FRONT_LEFT has a positive yaw).

Intrinsics are given for the nuScenes image size 1600 x 900 (values close to the real
calibration of nuScenes' scene-0061) and scaled to the written resolution with
:func:`scaled_intrinsics`.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "CAMERA_NAMES", "NUSCENES_IMAGE_SIZE", "CAMERAS", "cam2ego_matrices", "scaled_intrinsics",
    "LIDAR2EGO", "lidar_directions", "camera_rays",
]

CAMERA_NAMES = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                "CAM_BACK_RIGHT"]
NUSCENES_IMAGE_SIZE = (900, 1600)  # (H, W) pixels

# name: (x, y, z) mount in the ego frame (m), yaw (deg), fx, fy, cx, cy at 1600 x 900 (pixels).
# Horizontal fields of view: 2 * atan(800 / fx): ~64 deg for the five narrow cameras, ~89 deg
# for CAM_BACK.
CAMERAS = {
    "CAM_FRONT": ((1.70, 0.016, 1.51), 0.0, 1266.4, 1266.4, 816.3, 491.5),
    "CAM_FRONT_RIGHT": ((1.55, -0.493, 1.50), -55.0, 1260.8, 1260.8, 807.9, 495.3),
    "CAM_FRONT_LEFT": ((1.52, 0.495, 1.51), 55.0, 1272.6, 1272.6, 826.6, 479.8),
    "CAM_BACK": ((0.03, 0.0, 1.57), 180.0, 809.2, 809.2, 829.2, 481.8),
    "CAM_BACK_LEFT": ((1.04, 0.481, 1.56), 110.0, 1256.7, 1256.7, 792.1, 492.8),
    "CAM_BACK_RIGHT": ((1.04, -0.481, 1.56), -110.0, 1259.5, 1259.5, 807.3, 501.2),
}

# Roof lidar (LIDAR_TOP): 1.84 m above the ground, axes aligned with the ego frame.
LIDAR2EGO = np.array([[1.0, 0.0, 0.0, 0.943],
                      [0.0, 1.0, 0.0, 0.0],
                      [0.0, 0.0, 1.0, 1.84],
                      [0.0, 0.0, 0.0, 1.0]])

# OpenCV camera axes expressed in the ego frame for a camera looking along ego +x.
_CAM_AXES = np.array([[0.0, 0.0, 1.0],
                      [-1.0, 0.0, 0.0],
                      [0.0, -1.0, 0.0]])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def cam2ego_matrices() -> np.ndarray:
    """``[6, 4, 4]`` float64 camera-to-ego poses, in :data:`CAMERA_NAMES` order (metres)."""
    out = np.zeros((len(CAMERA_NAMES), 4, 4))
    for i, name in enumerate(CAMERA_NAMES):
        t, yaw, *_ = CAMERAS[name]
        out[i, :3, :3] = _rot_z(math.radians(yaw)) @ _CAM_AXES
        out[i, :3, 3] = t
        out[i, 3, 3] = 1.0
    return out


def scaled_intrinsics(image_size: tuple[int, int]) -> np.ndarray:
    """``[6, 3, 3]`` float64 intrinsics for images written at ``image_size = (H, W)`` pixels:
    the 1600 x 900 values scaled by ``W / 1600`` horizontally and ``H / 900`` vertically."""
    H, W = image_size
    sx, sy = W / NUSCENES_IMAGE_SIZE[1], H / NUSCENES_IMAGE_SIZE[0]
    out = np.zeros((len(CAMERA_NAMES), 3, 3))
    for i, name in enumerate(CAMERA_NAMES):
        _, _, fx, fy, cx, cy = CAMERAS[name]
        out[i] = [[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]]
    return out


def camera_rays(cam2img: np.ndarray, cam2ego: np.ndarray, image_size: tuple[int, int]):
    """Per-pixel rays through pixel centres.

    Args:
        cam2img: ``[V, 3, 3]`` intrinsics (pixels); cam2ego: ``[V, 4, 4]``.
        image_size: ``(H, W)``.
    Returns:
        ``origins [V, 3]`` (ego frame, m), ``dirs [V, H, W, 3]`` ego-frame directions scaled so
        that the camera-frame z component is 1 (so the ray parameter t *is* the z-depth).
    """
    H, W = image_size
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    pix = np.stack([u, v, np.ones_like(u)], -1)  # [H, W, 3]
    Kinv = np.linalg.inv(cam2img)  # [V, 3, 3]
    cam = np.einsum("vij,hwj->vhwi", Kinv, pix)  # z = 1
    dirs = np.einsum("vij,vhwj->vhwi", cam2ego[:, :3, :3], cam)
    return cam2ego[:, :3, 3].copy(), dirs


def lidar_directions(beams: int = 64, azimuths: int = 1080, fov_up: float = 10.0,
                     fov_down: float = -30.0) -> np.ndarray:
    """``[beams * azimuths, 3]`` unit directions of a spinning lidar in its own frame (the
    nuScenes HDL-32E spans +10 .. -30 deg; the default is a denser 64-beam version, standing in
    for Occ3D's multi-sweep aggregation)."""
    el = np.radians(np.linspace(fov_down, fov_up, beams))
    az = np.arange(azimuths) * (2 * np.pi / azimuths)
    el, az = np.meshgrid(el, az, indexing="ij")
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    return d.reshape(-1, 3)
