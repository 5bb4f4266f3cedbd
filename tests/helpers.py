"""Small shared builders for the tests: random cameras and augmentations, a thread-count
context."""

from __future__ import annotations

import contextlib
import math

import torch

from gausstr.geometry import quat_to_rotmat


def random_cameras(batch_shape=(2, 3), dtype=torch.float64, generator=None, width=1600,
                   height=900):
    """Random nuScenes-like pinhole cameras (focal 1000-1300 px at 1600 x 900, scaled with
    ``width``): ``cam2img [..., 4, 4]``, ``cam2ego [..., 4, 4]`` (rig offsets ~1.5 m)."""
    g = generator
    f = (1000 + 300 * torch.rand(batch_shape, generator=g, dtype=dtype)) * (width / 1600)
    K = torch.zeros(batch_shape + (4, 4), dtype=dtype)
    K[..., 0, 0] = f
    K[..., 1, 1] = f * (0.9 + 0.2 * torch.rand(batch_shape, generator=g, dtype=dtype))
    K[..., 0, 2] = width / 2 + 20 * torch.randn(batch_shape, generator=g, dtype=dtype)
    K[..., 1, 2] = height / 2 + 20 * torch.randn(batch_shape, generator=g, dtype=dtype)
    K[..., 0, 1] = 0.5 * torch.randn(batch_shape, generator=g, dtype=dtype)
    K[..., 2, 2] = 1
    K[..., 3, 3] = 1
    q = torch.randn(batch_shape + (4,), generator=g, dtype=dtype)
    T = torch.zeros(batch_shape + (4, 4), dtype=dtype)
    T[..., :3, :3] = quat_to_rotmat(q)
    T[..., :3, 3] = torch.randn(batch_shape + (3,), generator=g, dtype=dtype)  # ~1.5 m rig
    T[..., 3, 3] = 1
    return K, T


def random_aug(batch_shape=(2, 3), dtype=torch.float64, generator=None):
    """Random resize / flip / small rotation / crop matrices ``[..., 4, 4]``."""
    g = generator
    s = 0.3 + 0.3 * torch.rand(batch_shape, generator=g, dtype=dtype)  # presets: 0.48, 0.56
    ang = (torch.rand(batch_shape, generator=g, dtype=dtype) - 0.5) * math.radians(10)
    flip = torch.where(torch.rand(batch_shape, generator=g) < 0.5, -1.0, 1.0).to(dtype)
    A = torch.zeros(batch_shape + (4, 4), dtype=dtype)
    A[..., 0, 0] = s * torch.cos(ang) * flip
    A[..., 0, 1] = -s * torch.sin(ang)
    A[..., 1, 0] = s * torch.sin(ang) * flip
    A[..., 1, 1] = s * torch.cos(ang)
    A[..., 0, 3] = -100 * torch.rand(batch_shape, generator=g, dtype=dtype) + 400 * (flip < 0)
    A[..., 1, 3] = -100 * torch.rand(batch_shape, generator=g, dtype=dtype)
    A[..., 2, 2] = 1
    A[..., 3, 3] = 1
    return A


@contextlib.contextmanager
def torch_threads(n: int):
    """torch's intra-op thread count set to ``n`` inside the block (restored after)."""
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)
