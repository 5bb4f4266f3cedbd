"""The gsplat backend's plumbing on the CPU (render/gsplat_backend.py): gsplat's own
pure-PyTorch tile binning and a compositor written from its kernel's rules
(tests/gsplat_reference.py) in place of the CUDA kernels, against the torch backend: features,
depth, alpha and gradients, with more channels than one chunk; two deliberate plumbing breaks
must fail the comparison."""

from __future__ import annotations

import pytest
import torch

from gausstr.geometry import covariance
from gausstr.render.gsplat_backend import GsplatOps, rasterize_projected_gsplat
from gausstr.render.projection import project_gaussians
from gausstr.render.torch_backend import rasterize_projected
from tests.test_render import make_scene

pytest.importorskip("gsplat.cuda._torch_impl")
from tests.gsplat_reference import cpu_ops  # noqa: E402

H, W = 40, 56  # several tiles of 16 each way, the last ones partial


def _projected(seed: int, C: int):
    scene = make_scene(B=1, V=2, N=60, H=H, W=W, aug=False, seed=seed, C=C,
                       dtype=torch.float32)
    cov = covariance(scene["scales"], scene["quats"])
    p = project_gaussians(scene["means"], cov, scene["cam2img"], scene["cam2ego"], (H, W),
                          near=0.1, far=100.0)
    # opacities in (0.2, 1): every Gaussian that lands is visible
    g = torch.Generator().manual_seed(seed)
    opa = 0.2 + 0.8 * torch.rand(scene["opacities"].shape, generator=g)
    leaves = [p.means2d.detach().clone(), p.conics.detach().clone(), opa,
              p.depths.detach().clone(), scene["features"].detach().clone()]
    for t in leaves:
        t.requires_grad_(True)
    return leaves, p.radii


def _render(fn, leaves, radii, **kw):
    m2d, con, opa, z, feat = leaves
    return fn(m2d, con, opa, z, radii, feat, (H, W), **kw)


def _grads(outs, leaves, seed=0):
    g = torch.Generator().manual_seed(seed)
    loss = sum((o * torch.randn(o.shape, generator=g)).sum() for o in outs)
    return torch.autograd.grad(loss, leaves, allow_unused=True)


def _compare(a, b, atol=2e-5, rtol=1e-4):
    for x, y in zip(a, b):
        torch.testing.assert_close(x, y, rtol=rtol, atol=atol)


@pytest.mark.parametrize("C, chunk", [(3, 256), (7, 3)])  # (7, 3): 8 channels in 3 chunks
def test_gsplat_backend_on_cpu_matches_the_torch_backend(C, chunk):
    leaves, radii = _projected(21 + C, C)
    ref = _render(rasterize_projected, leaves, radii)
    out = _render(rasterize_projected_gsplat, leaves, radii, ops=cpu_ops(), channel_chunk=chunk)
    assert out[2].amax() > 0.5 and (out[2] == 0).any()  # something drawn, something empty
    _compare(out, ref)
    # gradients: float32 sums in another order (autograd vs the analytic backward)
    _compare(_grads(out, leaves), _grads(ref, leaves), atol=1e-4, rtol=1e-3)


def _broken_tiles():
    ops = cpu_ops()

    def isect(m, r, z, ts, tw, th):  # tile width and height swapped
        return ops.isect_tiles(m, r, z, ts, th, tw)

    def encode(ids, S, tw, th):
        return ops.isect_offset_encode(ids, S, th, tw)

    return ops._replace(isect_tiles=isect, isect_offset_encode=encode)


def _broken_depth():
    ops = cpu_ops()

    def raster(m, con, colors, *a):  # the depth channel read from the wrong index
        img, alpha = ops.rasterize_to_pixels(m, con, colors, *a)
        return img.roll(1, dims=-1), alpha

    return ops._replace(rasterize_to_pixels=raster)


@pytest.mark.parametrize("broken", [_broken_tiles, _broken_depth])
def test_a_plumbing_break_fails_the_comparison(broken):
    leaves, radii = _projected(30, 4)
    ref = _render(rasterize_projected, leaves, radii)
    ops = broken()
    assert isinstance(ops, GsplatOps)
    try:  # a swapped tile grid may not even index: that fails loudly too
        out = _render(rasterize_projected_gsplat, leaves, radii, ops=ops)
    except (AssertionError, IndexError, RuntimeError):
        return
    with pytest.raises(AssertionError):
        _compare(out, ref)
