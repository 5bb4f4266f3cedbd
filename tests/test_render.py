"""Tests of gausstr.render: the tiled torch backend against a brute-force float64 reference."""

from __future__ import annotations

import math

import pytest
import torch

from gausstr.errors import GausstrError
from gausstr.geometry import augmented_intrinsics, covariance, project, unproject
from gausstr.render import RenderOutput, project_gaussians, rasterize
from gausstr.render.dense import rasterize_dense

from .helpers import random_cameras
from .render_reference import covars_from, reference_render

F64 = torch.float64


def small_aug(B, V, H0, W0, H, W, g, dtype=F64):
    """Original (H0, W0) -> rendered (H, W): resize, small rotation, random flip, re-centring."""
    A = torch.zeros(B, V, 4, 4, dtype=dtype)
    for b in range(B):
        for v in range(V):
            s = min(H / H0, W / W0) * (0.9 + 0.2 * torch.rand((), generator=g).item())
            th = math.radians(10 * (torch.rand((), generator=g).item() - 0.5))
            fl = -1.0 if torch.rand((), generator=g).item() < 0.5 else 1.0
            M = torch.tensor([[s * math.cos(th) * fl, -s * math.sin(th)],
                              [s * math.sin(th) * fl, s * math.cos(th)]], dtype=dtype)
            c0 = torch.tensor([W0 / 2, H0 / 2], dtype=dtype)
            c1 = torch.tensor([W / 2, H / 2], dtype=dtype)
            A[b, v, :2, :2] = M
            A[b, v, :2, 3] = c1 - M @ c0
            A[b, v, 2, 2] = A[b, v, 3, 3] = 1
    return A


def make_scene(B=1, V=2, N=200, H=24, W=32, C=3, seed=0, aug=True, dtype=F64, margin=8,
               sigma_px=(0.4, 4.0), zrange=(2.0, 20.0), shift=0.0):
    """Random Gaussians placed by unprojecting random pixels (some off-screen) of random views."""
    g = torch.Generator().manual_seed(seed)
    H0, W0 = (int(H * 1.5), int(W * 1.5)) if aug else (H, W)
    K, T = random_cameras((B, V), dtype=F64, generator=g, width=W0, height=H0)
    A = small_aug(B, V, H0, W0, H, W, g) if aug else None
    view = torch.randint(0, V, (B, N), generator=g)
    u = torch.rand(B, N, generator=g, dtype=F64) * (W + 2 * margin) - margin + shift
    v = torch.rand(B, N, generator=g, dtype=F64) * (H + 2 * margin) - margin
    d = zrange[0] + (zrange[1] - zrange[0]) * torch.rand(B, N, generator=g, dtype=F64)
    uvd = torch.stack([u, v, d], -1)
    means = torch.stack([
        unproject(uvd[b][:, None], K[b, view[b]], T[b, view[b]],
                  None if A is None else A[b, view[b]])[:, 0] for b in range(B)])
    Kp = augmented_intrinsics(K, A)
    f = Kp[..., 0, 0].abs().mean()
    lo, hi = sigma_px
    sp = lo + (hi - lo) * torch.rand(B, N, 3, generator=g, dtype=F64)
    scales = sp * d[..., None] / f
    quats = torch.randn(B, N, 4, generator=g, dtype=F64)
    opac = 0.05 + 0.95 * torch.rand(B, N, generator=g, dtype=F64)
    opac[:, ::7] = 0.9999  # alpha clamp at 0.999 and early termination get exercised
    feats = torch.randn(B, N, C, generator=g, dtype=F64)
    cast = [t.to(dtype) for t in (means, quats, scales, opac, feats)]
    return dict(means=cast[0], quats=cast[1], scales=cast[2], opacities=cast[3],
                features=cast[4], cam2img=K.to(dtype), cam2ego=T.to(dtype),
                img_aug_mat=None if A is None else A.to(dtype), image_size=(H, W))


def _ref(scene, means, covars, opac, feats):
    K = augmented_intrinsics(scene["cam2img"], scene["img_aug_mat"])
    return reference_render(means, covars, opac, feats, K, scene["cam2ego"], scene["image_size"])


def _loss_weights(out, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(t.shape, generator=g, dtype=t.dtype) for t in out]


def _leaves(scene, names):
    return {k: scene[k].clone().requires_grad_() for k in names}


def _call(scene, **over):
    kw = {k: scene[k] for k in ("means", "quats", "scales", "opacities", "features", "cam2img",
                                "cam2ego", "image_size", "img_aug_mat")}
    kw.update(over)
    return rasterize(**kw)


@pytest.mark.parametrize("seed,aug,tile", [(0, True, 16), (1, False, 8)])
def test_matches_reference_outputs_and_gradients(seed, aug, tile):
    scene = make_scene(B=1, V=2, N=200, H=20, W=30, seed=seed, aug=aug)
    names = ("means", "quats", "scales", "opacities", "features")
    x = _leaves(scene, names)
    out = _call(scene, backend="torch", tile_size=tile, **x)
    assert isinstance(out, RenderOutput)
    assert out.features.shape == (1, 2, 3, 20, 30)
    assert out.depth.shape == out.alpha.shape == (1, 2, 20, 30)
    y = _leaves(scene, names)
    ref = _ref(scene, y["means"], covars_from(y["quats"], y["scales"]), y["opacities"],
               y["features"])
    # the scene is not trivial: saturated pixels (early stop) and partially covered ones
    assert ref[2].max() > 0.999 and ((ref[2] > 0.05) & (ref[2] < 0.9)).sum() > 20
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-8)
    wts = _loss_weights(ref)
    gl = torch.autograd.grad(sum((o * w).sum() for o, w in zip(out, wts)), [x[k] for k in names])
    gr = torch.autograd.grad(sum((o * w).sum() for o, w in zip(ref, wts)), [y[k] for k in names])
    for k, a, b in zip(names, gl, gr):
        assert b.abs().max() > 0, k
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8, msg=k)


def test_matches_reference_covars_path_batched():
    scene = make_scene(B=2, V=1, N=150, H=20, W=30, seed=3, C=1)
    cov = covariance(scene["scales"], scene["quats"])
    x = {"means": scene["means"].clone().requires_grad_(), "covars": cov.clone().requires_grad_(),
         "opacities": scene["opacities"].clone().requires_grad_(),
         "features": scene["features"].clone().requires_grad_()}
    out = _call(scene, backend="torch", quats=None, scales=None, **x,
                cam2img=scene["cam2img"][..., :3, :3])  # 3x3 intrinsics work too
    y = {k: v.detach().clone().requires_grad_() for k, v in x.items()}
    ref = _ref(scene, y["means"], y["covars"], y["opacities"], y["features"])
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-8)
    wts = _loss_weights(ref, 2)
    gl = torch.autograd.grad(sum((o * w).sum() for o, w in zip(out, wts)), list(x.values()))
    gr = torch.autograd.grad(sum((o * w).sum() for o, w in zip(ref, wts)), list(y.values()))
    for k, a, b in zip(x, gl, gr):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-8, msg=k)
    # the quats / scales path gives the same images
    out2 = _call(scene, backend="torch")
    for a, b in zip(out, out2):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-10)


def test_chunking_and_tile_size_do_not_change_results(monkeypatch):
    from gausstr.render import torch_backend as TB

    scene = make_scene(B=1, V=2, N=100, H=20, W=30, seed=4, C=5)
    names = ("means", "opacities", "features", "scales")
    base, grads = None, None
    for kw in ({}, {"tile_size": 4, "chunk_tiles": 5, "chunk_gaussians": 3, "chunk_channels": 2},
               {"tile_size": 64, "chunk_gaussians": 5}, {"tile_size": 7, "chunk_tiles": 1},
               {"band": 1e9}, {"band": 1.01, "tile_size": 4}):
        # band: how much shorter than a chunk's longest list its other tiles' lists may be
        monkeypatch.setattr(TB, "_BAND", kw.pop("band", 1.5))
        x = _leaves(scene, names)
        out = _call(scene, backend="torch", **kw, **x)
        wts = _loss_weights(out, 5)
        g = torch.autograd.grad(sum((o * w).sum() for o, w in zip(out, wts)),
                                [x[k] for k in names])
        if base is None:
            base, grads = out, g
            continue
        for a, b in zip(out, base):
            torch.testing.assert_close(a, b, rtol=0, atol=1e-10)
        for a, b in zip(g, grads):
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-9)


def test_dense_renderer_matches_reference():
    scene = make_scene(B=1, V=2, N=120, H=20, W=30, seed=5, C=2)
    cov = covariance(scene["scales"], scene["quats"])
    p = project_gaussians(scene["means"], cov, scene["cam2img"], scene["cam2ego"],
                          scene["image_size"], scene["img_aug_mat"])
    out = rasterize_dense(p.means2d, p.conics, scene["opacities"], p.depths, p.radii,
                          scene["features"], scene["image_size"], pixel_chunk=100)
    ref = _ref(scene, scene["means"], cov, scene["opacities"], scene["features"])
    for a, b in zip(out, ref):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-8)


def test_gradcheck_tiny_scene():
    # Gaussians much larger than the 6 x 7 image: no pixel sits near a threshold
    scene = make_scene(B=1, V=1, N=3, H=6, W=7, C=2, seed=6, aug=True, margin=0,
                       sigma_px=(3.0, 5.0), zrange=(3.0, 9.0))
    scene["opacities"] = torch.tensor([[0.3, 0.5, 0.4]], dtype=F64)
    names = ("means", "quats", "scales", "opacities", "features")

    def fn(means, quats, scales, opacities, features):
        o = rasterize(means, quats, scales, opacities, features, scene["cam2img"],
                      scene["cam2ego"], scene["image_size"], scene["img_aug_mat"],
                      backend="torch", tile_size=4)
        return o.features, o.depth, o.alpha

    inputs = tuple(scene[k].clone().requires_grad_() for k in names)
    assert fn(*inputs)[2].min() > 0.05
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)


def test_single_gaussian_position_and_extent():
    H, W = 40, 56
    g = torch.Generator().manual_seed(7)
    K, T = random_cameras((1, 1), generator=g, width=W, height=H)
    A = small_aug(1, 1, H, W, H, W, g)
    # a point that projects near the image centre, at 10 m
    uvd = torch.tensor([[[[W / 2 + 1.3, H / 2 - 2.2, 10.0]]]], dtype=F64)
    mean = unproject(uvd, K, T, A)[:, 0]  # [1, 1, 3]
    Kp = augmented_intrinsics(K, A)[0, 0]
    scales = torch.tensor([[[0.25, 0.5, 0.15]]], dtype=F64) * 10 / Kp[0, 0].abs() * 4
    quats = torch.tensor([[[0.9, 0.2, -0.3, 0.1]]], dtype=F64)
    out = rasterize(mean, quats, scales, torch.tensor([[0.8]], dtype=F64),
                    torch.ones(1, 1, 1, dtype=F64), K, T, (H, W), A, backend="torch")
    uv, depth = project(mean[:, None], K, T, A)
    uv = uv[0, 0, 0]
    # the 2D covariance predicted by the projection's Jacobian (from geometry.project itself)
    Jp = torch.autograd.functional.jacobian(
        lambda p: project(p[None, None, None], K, T, A)[0][0, 0, 0], mean[0, 0])
    Sig = Jp @ covariance(scales[0], quats[0])[0] @ Jp.T + 0.3 * torch.eye(2, dtype=F64)
    jj, ii = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64),
                            indexing="ij")
    d = torch.stack([ii + 0.5, jj + 0.5], -1) - uv
    maha = torch.einsum("hwi,ij,hwj->hw", d, torch.linalg.inv(Sig), d)
    expect = 0.8 * torch.exp(-0.5 * maha)
    expect = torch.where(expect >= 1 / 255, expect, torch.zeros_like(expect))
    alpha = out.alpha[0, 0]
    torch.testing.assert_close(alpha, expect, rtol=0, atol=1e-9)
    torch.testing.assert_close(out.features[0, 0, 0], alpha, rtol=0, atol=1e-12)
    torch.testing.assert_close(out.depth[0, 0], alpha * depth[0, 0, 0], rtol=0, atol=1e-9)
    # centroid and second moments of the footprint match the projected centre and covariance
    wgt = alpha / alpha.sum()
    c = torch.stack([(wgt * (ii + 0.5)).sum(), (wgt * (jj + 0.5)).sum()])
    assert (c - uv).abs().max() < 0.05
    e = torch.stack([ii + 0.5, jj + 0.5], -1) - c
    cov_img = torch.einsum("hw,hwi,hwj->ij", wgt, e, e)
    assert (cov_img - Sig).abs().max() < 0.15 * Sig.abs().max()  # truncated at alpha < 1/255
    # expected depth option: the Gaussian's depth wherever it is drawn
    ed = rasterize(mean, quats, scales, torch.tensor([[0.8]], dtype=F64),
                   torch.ones(1, 1, 1, dtype=F64), K, T, (H, W), A, backend="torch",
                   expected_depth=True).depth[0, 0]
    torch.testing.assert_close(ed[alpha > 0], torch.full_like(ed[alpha > 0], depth.item()))


def _assert_finite_everything(scene, **kw):
    names = ("means", "quats", "scales", "opacities", "features")
    x = _leaves(scene, names)
    out = _call(scene, backend="torch", **kw, **x)
    for t in out:
        assert torch.isfinite(t).all()
    loss = sum((t * t).sum() for t in out) + sum(x[k].sum() * 0 for k in names)
    grads = torch.autograd.grad(loss, [x[k] for k in names])
    for k, gr in zip(names, grads):
        assert torch.isfinite(gr).all(), k
    return out, grads


@pytest.mark.parametrize("dtype", [torch.float32, F64])
def test_robust_empty_offscreen_behind_degenerate(dtype):
    # N = 0
    scene = make_scene(N=0, dtype=dtype)
    out, _ = _assert_finite_everything(scene)
    assert out.features.shape == (1, 2, 3, 24, 32) and out.alpha.abs().max() == 0
    # every Gaussian behind the cameras or beyond far / off-screen
    scene = make_scene(N=40, dtype=dtype, seed=8)
    K, T = scene["cam2img"], scene["cam2ego"]
    behind = scene["means"] - 2 * (scene["means"] - T[:, 0, None, :3, 3])  # mirrored
    for means in (behind, scene["means"] * 1e3):
        s2 = dict(scene, means=means.to(dtype))
        out, _ = _assert_finite_everything(s2, near=0.1, far=100.0)
        in_front = project(s2["means"], K[:, 0], T[:, 0], scene["img_aug_mat"][:, 0])[1] > 0.1
        if not in_front.any():
            assert out.alpha[:, 0].abs().max() == 0
    s3 = make_scene(N=40, dtype=dtype, seed=9, V=1, margin=0, shift=80.0, sigma_px=(0.5, 2))
    out, _ = _assert_finite_everything(s3)  # centres 80+ px right of the image
    assert out.alpha.abs().max() == 0
    # near-degenerate covariances: zero / tiny / needle / flat scales
    scene = make_scene(N=60, dtype=dtype, seed=10)
    sc = scene["scales"].clone()
    sc[:, 0::4] = 0.0
    sc[:, 1::4] = 1e-12
    sc[:, 2::4, 1:] = 1e-9
    sc[:, 3::4, 0] = 1e-10
    scene["scales"] = sc
    out, _ = _assert_finite_everything(scene)
    assert out.alpha.max() > 0
    # centres on tile borders, opacity 1, alpha clamp everywhere
    scene = make_scene(N=30, dtype=dtype, seed=11)
    scene["opacities"] = torch.ones_like(scene["opacities"])
    _assert_finite_everything(scene, tile_size=4)


@pytest.mark.parametrize("C,dtype", [(1, torch.float32), (768, torch.float32), (768, F64)])
def test_channel_counts(C, dtype):
    scene = make_scene(N=80, H=12, W=20, C=C, dtype=dtype, seed=12)
    out, grads = _assert_finite_everything(scene, chunk_channels=300 if C > 1 else 0)
    assert out.features.shape == (1, 2, C, 12, 20)
    assert out.features.dtype == dtype and out.alpha.dtype == dtype
    if C == 768 and dtype == F64:
        # each channel is an independent compositing of the same weights
        ref = _call(make_scene(N=80, H=12, W=20, C=C, dtype=dtype, seed=12), backend="torch",
                    chunk_channels=0)
        torch.testing.assert_close(out.features, ref.features, rtol=0, atol=1e-12)


def test_float32_close_to_float64():
    s64 = make_scene(N=150, seed=13)
    s32 = make_scene(N=150, seed=13, dtype=torch.float32)
    o64 = _call(s64, backend="torch")
    o32 = _call(s32, backend="torch")
    for a, b in zip(o32, o64):
        assert (a.double() - b).abs().max() < 1e-3 * max(1.0, b.abs().max().item())


def test_user_errors():
    scene = make_scene(N=10)
    with pytest.raises(GausstrError, match="quats"):
        _call(scene, quats=None)
    with pytest.raises(GausstrError, match="opacities"):
        _call(scene, opacities=scene["opacities"][..., None])
    with pytest.raises(GausstrError, match="cam2ego"):
        _call(scene, cam2ego=scene["cam2ego"][:, :1])
    with pytest.raises(GausstrError, match="backend"):
        _call(scene, backend="cuda")
    with pytest.raises(GausstrError, match="CUDA"):
        _call(scene, backend="gsplat")


def test_auto_backend_on_cpu_never_imports_gsplat():
    import sys

    before = "gsplat" in sys.modules
    _call(make_scene(N=10), backend="auto")
    assert ("gsplat" in sys.modules) == before


def test_projection_matches_gsplat_torch_impl():
    timpl = pytest.importorskip("gsplat.cuda._torch_impl")
    g = torch.Generator().manual_seed(14)
    B, V, N, H, W = 1, 3, 200, 90, 160
    K, T = random_cameras((B, V), generator=g, width=W, height=H)
    K[..., 0, 1] = 0  # gsplat's Jacobian assumes no skew
    scene = make_scene(B=B, V=V, N=N, H=H, W=W, aug=False, seed=14, margin=80)
    means = scene["means"]
    cov = covariance(scene["scales"], scene["quats"])
    p = project_gaussians(means, cov, K, T, (H, W), near=0.1, far=100.0)
    w2c = torch.linalg.inv(T[0])
    radii, m2d, depths, conics, _ = timpl._fully_fused_projection(
        means[0], cov[0], w2c, K[0, :, :3, :3], W, H, eps2d=0.3, near_plane=0.1,
        far_plane=100.0)
    valid = (p.depths[0] > 0.1) & (p.depths[0] < 100.0)
    assert valid.sum() > 50
    torch.testing.assert_close(p.means2d[0][valid], m2d[valid], rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(p.conics[0][valid], conics[valid], rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(p.depths[0], depths, rtol=0, atol=1e-12)
    # gsplat 1.5 uses per-axis radii ceil(3.33 sqrt(Sigma_xx)); ours is the isotropic bound
    r_g = radii if radii.dim() == 2 else radii.amax(-1)
    assert (p.radii[0][r_g > 0] >= r_g[r_g > 0]).all()


@pytest.mark.cuda
def test_cuda_torch_backend_matches_cpu():
    scene = make_scene(N=200, seed=15, C=4, dtype=torch.float32)
    cpu = _call(scene, backend="torch")
    cuda = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in scene.items()}
    gpu = _call(cuda, backend="torch")
    for a, b in zip(gpu, cpu):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-4, atol=1e-4)


@pytest.mark.cuda
def test_cuda_gsplat_backend_matches_torch_backend():
    pytest.importorskip("gsplat")
    names = ("means", "quats", "scales", "opacities", "features")
    scene = make_scene(N=300, seed=16, C=5, dtype=torch.float32)
    scene = {k: (v.cuda() if isinstance(v, torch.Tensor) else v) for k, v in scene.items()}
    res = {}
    for be in ("torch", "gsplat"):
        x = _leaves(scene, names)
        out = _call(scene, backend=be, **x)
        wts = _loss_weights([t.cpu() for t in out], 17)
        loss = sum((o * w.cuda()).sum() for o, w in zip(out, wts))
        res[be] = (out, torch.autograd.grad(loss, [x[k] for k in names]))
    for a, b in zip(res["gsplat"][0], res["torch"][0]):
        torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)
    for a, b in zip(res["gsplat"][1], res["torch"][1]):
        torch.testing.assert_close(a, b, rtol=1e-2, atol=1e-3 * b.abs().max().item())


def test_bench_frame_places_gaussians_in_their_views():
    from gausstr.bench.render import make_frame

    fr = make_frame(112, 200, C=4, per_view=50)
    assert fr["means"].shape == (1, 300, 3) and fr["features"].shape == (1, 300, 4)
    uv, z = project(fr["means"].double().reshape(1, 6, 50, 3), fr["cam2img"].double(),
                    fr["cam2ego"].double(), fr["img_aug_mat"].double())
    assert (z > 1.99).all() and (z < 50.01).all()
    assert (uv[..., 0] > -1e-3).all() and (uv[..., 0] < 200 + 1e-3).all()
    assert (uv[..., 1] > -1e-3).all() and (uv[..., 1] < 112 + 1e-3).all()
    # head's scale rule: (1 + 15 sigmoid(x)) * d * 7.5 / f_x, f_x = 1266 px
    ratio = fr["scales"].double().reshape(1, 6, 50, 3) / (z[..., None] * 7.5 / 1266.0)
    assert (ratio > 1).all() and (ratio < 16).all()
    out = _call(fr, backend="torch")
    assert out.features.shape == (1, 6, 4, 112, 200) and out.alpha.mean() > 0.3


def test_invalid_covariance_is_culled_not_garbage():
    scene = make_scene(N=20, seed=18)
    cov = covariance(scene["scales"], scene["quats"])
    cov[:, ::2] = -cov[:, ::2] * 100  # negative definite: not a covariance
    x = cov.clone().requires_grad_()
    out = _call(scene, backend="torch", quats=None, scales=None, covars=x)
    ok = _call(dict(scene, means=scene["means"][:, 1::2], opacities=scene["opacities"][:, 1::2],
                    features=scene["features"][:, 1::2]), backend="torch", quats=None,
               scales=None, covars=cov[:, 1::2])
    for a, b in zip(out, ok):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)
    (g,) = torch.autograd.grad(sum(t.sum() for t in out), x)
    assert torch.isfinite(g).all() and g[:, ::2].abs().max() == 0
