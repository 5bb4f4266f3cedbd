"""The 3D loss's fast paths against the plain ones they replace.

* ``voxelize_at`` (the voxelizer's values at chosen voxels) against the whole grid of
  ``voxelize`` and the per-Gaussian loop, in float64, values and gradients;
* ``group_pixel_features`` (summed bilinear pixel features) against ``F.interpolate`` in
  float64;
* the 3D loss through ``voxelize_at`` against the loss read off the whole grid;
* the renderer's exponent floor leaves the render bit for bit unchanged.
"""

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from gausstr.bench.voxelize import make_gaussians
from gausstr.config import load_config
from gausstr.errors import GausstrError
from gausstr.lifting import group_pixel_features
from gausstr.model import lifted_loss as LL
from gausstr.render import torch_backend as TB
from gausstr.voxelize import grid_shape, voxelize
from gausstr.voxelize import sparse as SP
from gausstr.voxelize.reference import loop_voxelize
from gausstr.voxelize.sparse import voxelize_at

VOL = (-4.0, -4.0, -1.0, 4.0, 4.0, 1.4)
VS = 0.4


def _gaussians(n=60, C=4, seed=0, dtype=torch.float64):
    m, c, o, f = make_gaussians(n, C, seed=seed, vol_range=VOL, scale_range=(0.1, 1.5),
                                dtype=dtype)
    return [t[0].clone().requires_grad_(True) for t in (m, c, o, f)]


def _ids(seed, k):
    X, Y, Z = grid_shape(VOL, VS)
    return torch.randperm(X * Y * Z, generator=torch.Generator().manual_seed(seed))[:k]


def test_voxelize_at_equals_the_grid_and_the_loop_float64():
    m, c, o, f = _gaussians()
    ids = _ids(1, 900)  # of 20 x 20 x 6 = 2400 voxels
    d_at, f_at = voxelize_at(m, c, o, f, ids, VOL, VS)
    d, fv = voxelize(m[None], c[None], o[None], f[None], VOL, VS, workers=1)
    dl, fl = loop_voxelize(m[None].detach(), c[None].detach(), o[None].detach(),
                           f[None].detach(), VOL, VS)
    C = f.shape[1]
    assert int((d.reshape(-1)[ids] > 1e-3).sum()) > 100  # the chosen voxels see Gaussians
    for ref_d, ref_f in ((d, fv), (dl, fl)):
        torch.testing.assert_close(d_at, ref_d.reshape(-1)[ids].detach(), atol=1e-12, rtol=0)
        torch.testing.assert_close(f_at, ref_f.reshape(-1, C)[ids].detach(), atol=1e-11,
                                   rtol=0)
    # gradients of a random linear read-out, w.r.t. every input
    gen = torch.Generator().manual_seed(2)
    wd = torch.randn(ids.numel(), dtype=torch.float64, generator=gen)
    wf = torch.randn(ids.numel(), C, dtype=torch.float64, generator=gen)
    g_at = torch.autograd.grad((d_at * wd).sum() + (f_at * wf).sum(), (m, c, o, f))
    g = torch.autograd.grad((d.reshape(-1)[ids] * wd).sum()
                            + (fv.reshape(-1, C)[ids] * wf).sum(), (m, c, o, f))
    for a, b in zip(g_at, g):
        assert float(b.abs().max()) > 0
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)



def test_voxelize_at_gradients_pass_gradcheck_float64():
    # its hand-written backward (sparse products) against finite differences, features and
    # no features, with repeated voxel ids and one Gaussian's box partly outside the chosen set
    m, c, o, f = _gaussians(n=6, C=3, seed=5)
    ids = torch.cat([_ids(3, 300), _ids(3, 5)])
    for feats in (f, None):
        args = (m, c, o) + ((feats,) if feats is not None else ())

        def fn(*a):
            d, fo = voxelize_at(a[0], 0.5 * (a[1] + a[1].transpose(-1, -2)), a[2],
                                a[3] if len(a) > 3 else None, ids, VOL, VS)
            return d if fo is None else (d, fo)

        assert torch.autograd.gradcheck(fn, args, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_voxelize_at_chunked_pairs_and_edge_cases(monkeypatch):
    m, c, o, f = (t.detach() for t in _gaussians(seed=3))
    ids = _ids(4, 1500)
    whole = voxelize_at(m, c, o, f, ids, VOL, VS)
    monkeypatch.setattr(SP, "_PAIR_CHUNK", 7)  # a few Gaussians' columns per chunk
    chunked = voxelize_at(m, c, o, f, ids, VOL, VS)
    torch.testing.assert_close(chunked[0], whole[0], atol=1e-13, rtol=0)
    torch.testing.assert_close(chunked[1], whole[1], atol=1e-13, rtol=0)
    # no voxels; Gaussians far outside the volume; no features
    d0, f0 = voxelize_at(m, c, o, f, ids[:0], VOL, VS)
    assert d0.shape == (0,) and f0.shape == (0, f.shape[1])
    d1, f1 = voxelize_at(m + 100.0, c, o, f, ids, VOL, VS)
    assert not d1.any() and not f1.any()
    d2, f2 = voxelize_at(m, c, o, None, ids, VOL, VS)
    assert f2 is None and torch.equal(d2, whole[0])
    # a repeated id gets the same values at each of its positions
    d3, f3 = voxelize_at(m, c, o, f, torch.cat([ids, ids[:40]]), VOL, VS)
    assert torch.equal(d3[-40:], whole[0][:40]) and torch.equal(f3[-40:], whole[1][:40])
    with pytest.raises(GausstrError, match="voxel ids must be in"):
        voxelize_at(m, c, o, f, torch.tensor([2400]), VOL, VS)
    with pytest.raises(GausstrError, match="means must be"):
        voxelize_at(m[:, :2], c, o, f, ids, VOL, VS)


def test_group_pixel_features_equals_upsampled_sums_float64():
    gen = torch.Generator().manual_seed(0)
    V, C, h, w, H, W = 3, 5, 4, 6, 32, 48
    feats = torch.randn(V, C, h, w, generator=gen, dtype=torch.float64)
    pix = torch.randperm(V * H * W, generator=gen)[:2000].sort().values
    groups = torch.randint(0, 300, (pix.numel(),), generator=gen)
    up = F.interpolate(feats, size=(H, W), mode="bilinear", align_corners=False)
    per_pixel = up.permute(0, 2, 3, 1).reshape(-1, C)[pix]
    ref = torch.zeros(300, C, dtype=torch.float64).index_add_(0, groups, per_pixel)
    out = group_pixel_features(feats, (H, W), pix, groups, 300)
    assert out.dtype == torch.float32  # the 3D loss's targets are float32
    torch.testing.assert_close(out.double(), ref, atol=2e-5, rtol=1e-6)
    # a non-integer upsampling factor and a single-cell map take the same taps as interpolate
    for (h2, w2, H2, W2) in ((3, 5, 17, 23), (1, 1, 8, 8)):
        f2 = torch.randn(1, C, h2, w2, generator=gen, dtype=torch.float64)
        p2 = torch.arange(H2 * W2)
        ref2 = F.interpolate(f2, size=(H2, W2), mode="bilinear", align_corners=False)
        out2 = group_pixel_features(f2, (H2, W2), p2, p2, H2 * W2)
        torch.testing.assert_close(out2.double(), ref2[0].permute(1, 2, 0).reshape(-1, C),
                                   atol=2e-6, rtol=1e-6)


def test_lifted_losses_equal_the_terms_on_the_whole_grid():
    from gausstr.lifting import PseudoOccupancy
    from gausstr.model.gaussians import Gaussians

    cfg = load_config("demo")
    cfg.vocab.vol_range, cfg.vocab.voxel_size = list(VOL), VS
    m, c, o, f = (t.detach().float() for t in _gaussians(n=80, C=6, seed=5))
    g = Gaussians(means=m[None], quats=None, scales=None, covariances=c[None],
                  opacities=o[None], features=f[None])
    ids = _ids(6, 1200)
    occ, free = ids[:500].sort().values, ids[500:].sort().values
    gen = torch.Generator().manual_seed(7)
    tgt = PseudoOccupancy(occ, torch.ones(500), torch.randn(500, 6, generator=gen), free,
                          grid_shape(VOL, VS))
    got = LL.lifted_losses(cfg, g, [tgt], None, None, 0)
    d, fv = voxelize(g.means, g.covariances, g.opacities, g.features, VOL, VS, workers=1)
    occ_t, feat_t = LL.lifted_terms(d[0], fv[0], tgt, None, cfg.train.extensions.lifted_free_weight)
    w = cfg.train.extensions.lifted_loss_weight
    torch.testing.assert_close(got["lift_occ_0"], w * occ_t, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(got["lift_feat_0"],
                               w * cfg.train.extensions.lifted_feat_weight * feat_t,
                               atol=1e-6, rtol=1e-6)
    assert float(feat_t) > 0.01 and float(occ_t) > 0.01
    with pytest.raises(GausstrError, match="2 targets for a batch of 1"):
        LL.lifted_losses(cfg, g, [tgt, tgt], None, None, 0)


def test_render_exponent_floor_changes_nothing(monkeypatch):
    import gausstr
    from gausstr.render import render_gaussians
    from gausstr.testing import synthetic_batch

    cfg = load_config("demo")
    cfg.data.image_size = [48, 88]
    cfg.model.num_queries = 60
    torch.manual_seed(0)
    model, _, _ = gausstr.build(cfg)
    batch = synthetic_batch(cfg, seed=0)
    g = model(batch).gaussians[-1]
    feats = torch.randn(*g.features.shape[:2], 8, generator=torch.Generator().manual_seed(1))

    def run():
        x = feats.clone().requires_grad_(True)
        out = render_gaussians(batch, dataclasses.replace(g, features=x), cfg.model.render)
        loss = out.features.square().sum() + out.depth.sum() + out.alpha.sum()
        return (out.features, out.depth, out.alpha,
                *torch.autograd.grad(loss, (x, g.means, g.opacities), retain_graph=True))

    floored = run()
    monkeypatch.setattr(TB, "_EXP_FLOOR", -float("inf"))
    plain = run()
    assert float(floored[2].detach().max()) > 0.5
    for a, b in zip(floored, plain):
        assert torch.equal(a, b)


def test_voxelize_at_gradients_repeat_bit_for_bit():
    """Training must repeat for a seed and thread count: the gathers' backward adds in a fixed
    order (advanced indexing's ``index_put_`` accumulation on CPU does not: with 2 threads its
    mean and opacity gradients changed from call to call)."""
    torch.set_num_threads(2)
    m, c, o, f = make_gaussians(1200, 32, seed=1)
    ids = _ids_full(9, 38000)
    runs = []
    for _ in range(12):
        ts = [t[0].clone().requires_grad_(True) for t in (m, c, o, f)]
        d, fv = voxelize_at(*ts, ids)
        w = torch.linspace(0, 1, d.numel())
        runs.append(torch.autograd.grad((d * w).sum() + fv.square().sum(), ts))
    assert float(runs[0][0].abs().max()) > 0
    for r in runs[1:]:
        for a, b in zip(runs[0], r):
            assert torch.equal(a, b)


def _ids_full(seed, k):
    """``k`` distinct voxel ids of the Occ3D grid."""
    return torch.randperm(200 * 200 * 16, generator=torch.Generator().manual_seed(seed))[:k]
