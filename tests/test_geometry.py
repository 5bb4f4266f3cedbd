import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from gausstr.geometry import (
    augmented_intrinsics,
    covariance,
    project,
    quat_to_rotmat,
    rigid_inverse,
    rotmat_to_quat,
    unproject,
)

from .helpers import random_aug, random_cameras


def _random_uvd(shape, n, dtype, g):
    uv = torch.rand(shape + (n, 2), generator=g, dtype=dtype) * torch.tensor([800.0, 450.0],
                                                                              dtype=dtype)
    d = 2 + 58 * torch.rand(shape + (n, 1), generator=g, dtype=dtype)
    return torch.cat([uv, d], -1)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-4), (torch.float64, 1e-9)])
@pytest.mark.parametrize("with_aug", [False, True])
def test_pixel_ego_pixel_round_trip(dtype, tol, with_aug):
    g = torch.Generator().manual_seed(0)
    # float32 keeps ~7 digits: a 1e-4 px round trip holds at network-input resolution
    # (augmented, or a camera of an 896-wide image), where focal lengths are ~700 px.
    K, T = random_cameras((2, 3), dtype=torch.float64, generator=g,
                          width=1600 if with_aug else 896, height=900 if with_aug else 504)
    A = random_aug((2, 3), generator=g) if with_aug else None
    uvd = _random_uvd((2, 3), 500, torch.float64, g)
    K, T, uvd = K.to(dtype), T.to(dtype), uvd.to(dtype)
    A = A.to(dtype) if A is not None else None
    pts = unproject(uvd, K, T, A)
    assert pts.shape == (2, 3, 500, 3) and pts.dtype == dtype
    uv, depth = project(pts, K, T, A)
    assert uv.shape == (2, 3, 500, 2) and depth.shape == (2, 3, 500)
    err = (uv - uvd[..., :2]).abs().amax(-1)
    if dtype == torch.float32:
        # float32 ego points carry ~6e-8 relative rounding; where that, seen from a near camera,
        # is coarser than 1e-4 px, the tolerance is that resolution instead.
        f = augmented_intrinsics(K, A)[..., 0, 0].abs()[..., None]
        res = 2 * 2.0 ** -23 * pts.double().norm(dim=-1) * f / uvd[..., 2]
        tol = torch.clamp(res, min=tol)
        assert (err <= tol).all(), (err - tol).max()
        assert (err <= 1e-4).float().mean() > 0.99
    else:
        assert err.max().item() < tol
    assert ((depth - uvd[..., 2]).abs() / uvd[..., 2]).max().item() < 1e-6


def test_unproject_matches_explicit_formula():
    """E^-1 K^-1 (d * uv) with the augmentation inverted by hand, one point at a time."""
    g = torch.Generator().manual_seed(1)
    K, T = random_cameras((1,), generator=g)
    A = random_aug((1,), generator=g)
    uvd = _random_uvd((1,), 5, torch.float64, g)
    pts = unproject(uvd, K, T, A)[0]
    for i in range(5):
        u, v, d = uvd[0, i].tolist()
        M = A[0, :2, :2]
        uv0 = torch.linalg.solve(M, torch.tensor([u, v], dtype=torch.float64) - A[0, :2, 3])
        cam = torch.linalg.solve(K[0, :3, :3], torch.tensor([uv0[0] * d, uv0[1] * d, d],
                                                              dtype=torch.float64))
        ego = T[0, :3, :3] @ cam + T[0, :3, 3]
        assert torch.allclose(pts[i], ego, atol=1e-9)


def test_3x3_and_4x4_intrinsics_agree_and_broadcast():
    g = torch.Generator().manual_seed(2)
    K, T = random_cameras((4,), generator=g)
    uvd = _random_uvd((4,), 7, torch.float64, g)
    a = unproject(uvd, K, T)
    b = unproject(uvd, K[..., :3, :3], T)
    assert torch.allclose(a, b)
    # one camera, many point sets: matrices broadcast over the points' leading dims
    c = unproject(uvd, K[0], T[0])
    assert torch.allclose(c[0], a[0])


def test_augmented_intrinsics_project_like_the_augmentation():
    g = torch.Generator().manual_seed(3)
    K, T = random_cameras((3,), generator=g)
    A = random_aug((3,), generator=g)
    pts = torch.randn(3, 10, 3, dtype=torch.float64) * 10
    uv_aug, _ = project(pts, K, T, A)
    uv0, _ = project(pts, K, T)
    expect = (A[:, None, :2, :2] @ uv0[..., None]).squeeze(-1) + A[:, None, :2, 3]
    assert torch.allclose(uv_aug, expect, atol=1e-8)
    K2 = augmented_intrinsics(K, A)
    assert K2.shape == (3, 3, 3)
    assert torch.allclose(project(pts, K2, T)[0], uv_aug, atol=1e-8)


def test_project_is_differentiable():
    g = torch.Generator().manual_seed(4)
    K, T = random_cameras((1,), generator=g)
    pts = (torch.randn(1, 4, 3, dtype=torch.float64) + torch.tensor([0, 0, 0.0])).requires_grad_()
    T = T.clone()
    T[0, :3, :3] = torch.eye(3, dtype=torch.float64)
    T[0, :3, 3] = torch.tensor([0.0, 0.0, -20.0], dtype=torch.float64)
    torch.autograd.gradcheck(lambda p: project(p, K, T)[0], (pts,))


def test_rigid_inverse():
    _, T = random_cameras((5,))
    assert torch.allclose(rigid_inverse(T) @ T, torch.eye(4, dtype=T.dtype).expand(5, 4, 4),
                          atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_quaternion_round_trip(dtype):
    q = torch.randn(1000, 4, dtype=dtype)
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[:, :1] < 0, -q, q)
    R = quat_to_rotmat(q)
    eye = torch.eye(3, dtype=dtype).expand(1000, 3, 3)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert (R @ R.transpose(-1, -2) - eye).abs().max() < tol
    assert (torch.det(R) - 1).abs().max() < tol
    q2 = rotmat_to_quat(R)
    assert (q2 - q).abs().max() < 10 * tol


def test_rotmat_to_quat_reorthonormalises():
    q = torch.randn(50, 4, dtype=torch.float64)
    R = quat_to_rotmat(q) + 1e-4 * torch.randn(50, 3, 3, dtype=torch.float64)
    q2 = rotmat_to_quat(R)
    assert torch.isfinite(q2).all()
    assert torch.allclose(q2.norm(dim=-1), torch.ones(50, dtype=torch.float64))
    assert (quat_to_rotmat(q2) - R).abs().max() < 1e-3


def test_rotmat_to_quat_special_angles():
    """180-degree rotations (trace -1) hit Shepperd's other branches."""
    for axis in torch.eye(3, dtype=torch.float64):
        q = torch.cat([torch.zeros(1, dtype=torch.float64), axis])
        R = quat_to_rotmat(q)
        back = quat_to_rotmat(rotmat_to_quat(R))
        assert torch.allclose(back, R, atol=1e-12)


def test_covariance_spd():
    scales = 0.01 + torch.rand(200, 3, dtype=torch.float64) * 3
    q = torch.randn(200, 4, dtype=torch.float64)
    C = covariance(scales, q)
    assert torch.allclose(C, C.transpose(-1, -2))
    ev = torch.linalg.eigvalsh(C)
    assert (ev > 0).all()
    # eigenvalues are the squared scales
    assert torch.allclose(ev.sort(-1).values, (scales ** 2).sort(-1).values, atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(
    f=st.floats(100, 3000), cx=st.floats(0, 1600), cy=st.floats(0, 900),
    yaw=st.floats(-math.pi, math.pi), s=st.floats(0.2, 2.0), tx=st.floats(-500, 500),
    ty=st.floats(-500, 500), u=st.floats(0, 1600), v=st.floats(0, 900), d=st.floats(0.2, 80),
    flip=st.booleans(),
)
def test_round_trip_property(f, cx, cy, yaw, s, tx, ty, u, v, d, flip):
    K = torch.tensor([[f, 0, cx], [0, f, cy], [0, 0, 1]], dtype=torch.float64)
    c, sn = math.cos(yaw), math.sin(yaw)
    T = torch.eye(4, dtype=torch.float64)
    # camera looking along ego (c, s, 0): OpenCV axes x right, y down, z forward
    T[:3, :3] = torch.tensor([[sn, 0, c], [-c, 0, sn], [0, -1, 0]], dtype=torch.float64)
    T[:3, 3] = torch.tensor([1.0, 0.2, 1.5])
    A = torch.eye(4, dtype=torch.float64)
    A[0, 0] = -s if flip else s
    A[1, 1] = s
    A[0, 3], A[1, 3] = tx, ty
    uvd = torch.tensor([[u, v, d]], dtype=torch.float64)
    pts = unproject(uvd, K, T, A)
    uv, depth = project(pts, K, T, A)
    assert torch.allclose(uv, uvd[:, :2], atol=1e-8)
    assert math.isclose(depth.item(), d, rel_tol=1e-10)
