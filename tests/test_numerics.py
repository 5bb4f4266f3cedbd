"""Renderer and voxelizer numerics at the edges: non-finite Gaussians are errors naming the
input, huge Gaussians clamp (finite frames and gradients), singular covariances are floored."""

from __future__ import annotations

import pytest
import torch

from gausstr.errors import GausstrError
from gausstr.render import MAX_SCALE, rasterize
from gausstr.voxelize import voxelize
from tests.helpers import random_cameras

pytestmark = pytest.mark.usefixtures("single_thread")


def _scene(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    K, T = random_cameras((1, 2), dtype=torch.float32, generator=g, width=64, height=48)
    means = torch.randn(1, n, 3, generator=g) * 3
    quats = torch.nn.functional.normalize(torch.randn(1, n, 4, generator=g), dim=-1)
    scales = torch.rand(1, n, 3, generator=g) * 0.5 + 0.1
    opac = torch.rand(1, n, generator=g)
    feats = torch.rand(1, n, 4, generator=g)
    return means, quats, scales, opac, feats, K, T


def _render(means, quats, scales, opac, feats, K, T, **kw):
    return rasterize(means, quats, scales, opac, feats, K, T, image_size=(48, 64),
                     backend="torch", **kw)


@pytest.mark.parametrize("name", ["means", "quats", "scales", "opacities", "features"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_rasterize_refuses_non_finite_gaussians_by_name(name, bad):
    means, quats, scales, opac, feats, K, T = _scene()
    args = dict(means=means, quats=quats, scales=scales, opac=opac, feats=feats)
    key = {"opacities": "opac", "features": "feats"}.get(name, name)
    args[key] = args[key].clone()
    args[key].view(-1)[1] = bad
    with pytest.raises(GausstrError, match=rf"rasterize: {name} has 1 non-finite"):
        _render(args["means"], args["quats"], args["scales"], args["opac"], args["feats"], K, T)


@pytest.mark.parametrize("big", [1e10, 1e20, 1e30])
def test_huge_gaussians_render_finite_frames_and_gradients(big):
    means, quats, scales, opac, feats, K, T = _scene()
    scales = scales.clone()
    scales[0, 2] = big
    scales.requires_grad_(True)
    means.requires_grad_(True)
    out = _render(means, quats, scales, opac, feats, K, T)
    for t in (out.features, out.depth, out.alpha):
        assert torch.isfinite(t).all()
    (out.features.sum() + out.depth.sum()).backward()
    assert torch.isfinite(scales.grad).all() and torch.isfinite(means.grad).all()
    # the same as a Gaussian of MAX_SCALE (the clamp), not a NaN frame
    ref_scales = scales.detach().clone()
    ref_scales[0, 2] = MAX_SCALE
    ref = _render(means.detach(), quats, ref_scales, opac, feats, K, T)
    assert torch.allclose(out.features, ref.features) and torch.allclose(out.alpha, ref.alpha)
    # given as a covariance, a huge one is scaled down the same way
    cov = torch.diag_embed(scales.detach() ** 2).clamp(max=3e38)
    outc = _render(means.detach(), None, None, opac, feats, K, T, covars=cov)
    assert torch.isfinite(outc.features).all() and torch.isfinite(outc.alpha).all()


def test_voxelize_refuses_non_finite_and_floors_singular_covariances():
    means = torch.tensor([[[0.2, 0.2, 1.0], [5.0, 5.0, 2.0]]])
    cov = torch.diag_embed(torch.tensor([[[0.3, 0.3, 0.3], [0.5, 0.5, 0.5]]]) ** 2)
    opac = torch.tensor([[0.9, 0.8]])
    feats = torch.rand(1, 2, 3)
    for name, t in (("means", means), ("covariances", cov), ("opacities", opac),
                    ("features", feats)):
        bad = t.clone()
        bad.view(-1)[0] = float("nan")
        args = dict(means=means, covariances=cov, opacities=opac, features=feats)
        args[name] = bad
        with pytest.raises(GausstrError, match=rf"voxelize: {name} has 1 non-finite"):
            voxelize(**args)
    # a zero covariance (a point) and a flat one: floored, finite, no error
    sing = cov.clone()
    sing[0, 0] = 0.0
    sing[0, 1, 2, 2] = 0.0
    density, f = voxelize(means, sing, opac, feats)
    assert torch.isfinite(density).all() and torch.isfinite(f).all()
    assert density.sum() > 0  # the flat Gaussian still fills its slab
    # an indefinite covariance is an error naming the Gaussian
    neg = cov.clone()
    neg[0, 1, 0, 0] = -0.25
    with pytest.raises(GausstrError, match="Gaussian 1 in frame 0 is not positive definite"):
        voxelize(means, neg, opac, feats)
