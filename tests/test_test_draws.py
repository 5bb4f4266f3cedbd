"""``inference.draws``: inference averages the occupancy of N reference-point draws."""

from __future__ import annotations

import pytest
import torch

import gausstr
from gausstr.errors import GausstrError
from gausstr.testing import synthetic_batch
from gausstr.vocab import Vocabulary, predict_occupancy
from gausstr.voxelize import voxelize

pytestmark = pytest.mark.usefixtures("single_thread")

TINY = ["model.feature_dim=32", "model.neck_channels=16", "model.embed_dim=16",
        "model.num_heads=4", "model.ffn_dim=32", "model.pca_dim=8", "model.num_queries=24",
        "data.image_size=[32,64]", "model.patch_size=8", "model.scale_factor=40",
        "vocab.vol_range=[-8,-8,-1,8,8,2.2]",
        # the paper's depth refinement and scales at inference (the demo preset changes them)
        "inference.depth_refine=1", "inference.scale=1", "inference.depth_sample=bilinear"]


def _setup(draws: int):
    cfg = gausstr.load_config("demo", TINY + [f"inference.draws={draws}"])
    torch.manual_seed(0)
    model, _, inference = gausstr.build(cfg)
    model.eval()
    batch = synthetic_batch(cfg, batch_size=1, num_views=3, seed=3, pitch_deg=25)
    protos = torch.randn(len(Vocabulary.default().prompts), cfg.model.feature_dim,
                         generator=torch.Generator().manual_seed(7))
    return cfg, model, inference, batch, protos


def _seeded(seed, fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` without autograd after ``torch.manual_seed(seed)`` (the same
    random reference points for every call with the same seed)."""
    torch.manual_seed(seed)
    with torch.no_grad():
        return fn(*args, **kwargs)


def _density(cfg, g):
    v = cfg.vocab
    return voxelize(g.means.double(), g.covariances.double(), g.opacities.double(),
                    torch.ones_like(g.opacities.double())[..., None],
                    vol_range=tuple(v.vol_range), voxel_size=v.voxel_size)[0]


def test_the_density_is_the_mean_of_the_draws_densities():
    cfg, model, inference, batch, protos = _setup(3)
    pred = _seeded(11, inference.predict, model, batch, protos)
    # the same three draws one at a time (each decode draws its reference points in turn)
    singles = _seeded(11, lambda: [model.gaussians(batch, last_only=True)[-1] for _ in range(3)])
    assert pred.gaussians.means.shape[1] == 3 * singles[0].means.shape[1]
    mean = sum(_density(cfg, g) for g in singles) / 3
    assert mean.max() > 0.1  # the Gaussians reach the grid
    assert (pred.density.double() - mean).abs().max() <= 1e-5 * mean.max()
    # the draws differ (else averaging would be a no-op)
    assert not torch.allclose(singles[0].means, singles[1].means)
    # labels follow from the averaged Gaussians by the usual decision
    labels, _ = predict_occupancy(pred.gaussians, protos, None, cfg.vocab)
    assert torch.equal(labels, pred.semantics)


def test_one_draw_and_given_reference_points_are_the_paper_path():
    cfg1, model1, inference1, batch, protos = _setup(1)
    cfg3, model3, inference3, _, _ = _setup(3)
    a = _seeded(11, inference1.predict, model1, batch, protos)
    b = _seeded(11, model1.gaussians, batch, last_only=True)[-1]
    assert torch.equal(a.gaussians.means, b.means)
    assert torch.equal(a.gaussians.opacities, b.opacities)
    ref = torch.rand(1, 3, cfg3.model.num_queries, 2, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        c = inference3.predict(model3, batch, protos, ref_points=ref)
        d = inference1.predict(model1, batch, protos, ref_points=ref)
    assert torch.equal(c.semantics, d.semantics) and torch.equal(c.density, d.density)


def test_test_draws_must_be_a_positive_integer():
    with pytest.raises(GausstrError, match="inference.draws"):
        gausstr.load_config("demo", ["inference.draws=0"])
    # the old flat key still loads (moved to inference.draws) and the check names the new key
    with pytest.raises(GausstrError, match="inference.draws"):
        gausstr.load_config("demo", ["model.test_draws=0"])


def test_a_checkpoint_evaluates_with_any_number_of_draws(tmp_path):
    # inference-only: not part of the network a checkpoint describes
    from gausstr.config import model_config_diff, with_overrides

    cfg = gausstr.load_config("demo")
    assert model_config_diff(cfg, with_overrides(cfg, "inference.draws=8")) == []
    assert model_config_diff(cfg, with_overrides(cfg, "model.num_queries=7")) != []


# ------------------------------------------------------------------ depth_refine, scale


def test_depth_refine_and_scale_act_on_the_heads_output_only_at_inference():
    from gausstr.geometry import unproject
    from gausstr.model.head import GaussianHead, sample_depth
    from tests.test_extensions import _head_inputs

    hidden, pts, depth, K, T, _, (H, W) = _head_inputs(Q=6)
    B, V, Q, E = hidden.shape
    torch.manual_seed(1)
    head = GaussianHead(embed_dim=E, feature_dim=3, scale_factor=1.0)
    args = (hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, (H, W))
    paper, p = head(*args)
    same, _ = head(*args, depth_refine=1.0, scale_mult=1.0)
    for k in ("means", "scales", "covariances", "opacities", "features"):
        assert torch.equal(getattr(paper, k), getattr(same, k))
    # k = 0: the mean sits at the sampled depth d0 of its point (no refinement), by hand
    flat, _ = head(*args, depth_refine=0.0)
    d0 = sample_depth(depth.flatten(0, 1), p.flatten(0, 1)).view(B, V, Q)
    uvd = torch.cat([p * torch.tensor([W, H]), d0[..., None]], -1)
    assert torch.allclose(flat.means, unproject(uvd, K, T, None).reshape(B, V * Q, 3), atol=1e-5)
    # k = 0.5: half the refinement dd = d / d0 - 1 of the paper's mean (depth along z here)
    half, _ = head(*args, depth_refine=0.5)
    dd = paper.means[..., 2] / flat.means[..., 2] - 1
    assert dd.abs().min() > 1e-3
    assert torch.allclose(half.means[..., 2] / flat.means[..., 2] - 1, dd / 2, atol=1e-5)
    # scales times 0.75 (and the covariances follow: times 0.75 ** 2)
    small, _ = head(*args, scale_mult=0.75)
    assert torch.allclose(small.scales, 0.75 * paper.scales)
    assert torch.allclose(small.covariances, 0.5625 * paper.covariances, rtol=1e-5, atol=1e-9)
    assert torch.equal(small.means, paper.means)


def test_inference_switches_leave_training_alone_and_any_checkpoint_takes_them():
    from gausstr.config import model_config_diff

    cfg, model, inference, batch, protos = _setup(1)
    base = _seeded(5, inference.predict, model, batch, protos)
    torch.manual_seed(5)
    train_g = model.gaussians(batch)[-1]
    inference.cfg.scale, inference.cfg.depth_refine = 0.5, 0.0
    shrunk = _seeded(5, inference.predict, model, batch, protos)
    torch.manual_seed(5)
    assert torch.equal(model.gaussians(batch)[-1].scales, train_g.scales)  # training path
    assert torch.allclose(shrunk.gaussians.scales, 0.5 * base.gaussians.scales)
    assert not torch.allclose(shrunk.gaussians.means, base.gaussians.means)
    other = gausstr.load_config("demo", TINY + ["inference.scale=0.5",
                                                "inference.depth_refine=0"])
    assert model_config_diff(cfg, other) == []
    for bad in ("inference.scale=0", "inference.depth_refine=-1"):
        with pytest.raises(GausstrError, match=bad.split("=")[0]):
            gausstr.load_config("demo", TINY + [bad])


# ------------------------------------------------------------------ query_scale


def test_query_gaussians_are_the_occupancys_with_only_the_scales_changed():
    cfg, model, inference, batch, protos = _setup(2)
    inference.cfg.scale = 0.5
    occ = _seeded(5, inference.gaussians, model, batch)
    # null (the default): the queries voxelise exactly the occupancy's Gaussians
    from gausstr.config import InferenceConfig

    assert InferenceConfig().query_scale is None
    inference.cfg.query_scale = None
    same = _seeded(5, inference.gaussians, model, batch, query=True)
    for k in ("means", "scales", "covariances", "opacities", "features"):
        assert torch.equal(getattr(same, k), getattr(occ, k))
    # query_scale 1.0 with scale 0.5: twice the scales, four times the covariances, and
    # the same draws (means, opacities, features) as the occupancy's
    inference.cfg.query_scale = 1.0
    q = _seeded(5, inference.gaussians, model, batch, query=True)
    assert torch.allclose(q.scales, 2 * occ.scales)
    assert torch.allclose(q.covariances, 4 * occ.covariances, rtol=1e-5, atol=1e-9)
    for k in ("means", "opacities", "features"):
        assert torch.equal(getattr(q, k), getattr(occ, k))
    # the occupancy itself does not change
    again = _seeded(5, inference.gaussians, model, batch)
    assert torch.equal(again.scales, occ.scales)


def test_query_scale_is_validated_and_free_between_checkpoint_and_config():
    from gausstr.config import model_config_diff

    cfg = gausstr.load_config("demo", TINY)
    other = gausstr.load_config("demo", TINY + ["inference.query_scale=0.7"])
    assert other.inference.query_scale == 0.7 and model_config_diff(cfg, other) == []
    assert gausstr.load_config("demo", TINY + ["inference.query_scale=null"]
                               ).inference.query_scale is None
    for bad in ("inference.query_scale=0", "inference.query_scale=-1",
                "inference.query_scale=big"):
        with pytest.raises(GausstrError, match="inference.query_scale"):
            gausstr.load_config("demo", TINY + [bad])


# ------------------------------------------------------------------ depth_sample


def test_nearest_depth_sampling_takes_the_pixel_the_point_lies_in():
    from gausstr.model.head import sample_depth

    g = torch.Generator().manual_seed(4)
    depth = torch.rand(2, 5, 7, generator=g, dtype=torch.float64) * 50
    pts = torch.rand(2, 40, 2, generator=g, dtype=torch.float64)
    got = sample_depth(depth, pts, "nearest")
    for n in range(2):
        for q in range(40):
            i, j = int(pts[n, q, 1] * 5), int(pts[n, q, 0] * 7)  # the pixel [i, i + 1) x [j, j + 1)
            assert got[n, q] == depth[n, i, j]
    # a thin near object in front of a far wall: bilinear puts the point between them
    wall = torch.full((1, 4, 4), 40.0, dtype=torch.float64)
    wall[0, :, 1] = 5.0
    edge = torch.tensor([[[1.95 / 4, 0.5]]], dtype=torch.float64)  # x = 1.95 pixels: in pixel 1
    assert sample_depth(wall, edge, "nearest").item() == 5.0
    assert abs(sample_depth(wall, edge).item() - (0.55 * 5 + 0.45 * 40)) < 1e-9  # in between
    with pytest.raises(GausstrError, match="nearest"):
        sample_depth(wall, edge, "bicubic")


def test_depth_sample_switch_acts_only_at_inference():
    from gausstr.config import model_config_diff

    cfg, model, inference, batch, protos = _setup(1)
    torch.manual_seed(5)
    train_g = model.gaussians(batch)[-1]
    base = _seeded(5, inference.predict, model, batch, protos)
    inference.cfg.depth_sample = "nearest"
    near = _seeded(5, inference.predict, model, batch, protos)
    torch.manual_seed(5)
    assert torch.equal(model.gaussians(batch)[-1].means, train_g.means)  # training path
    assert torch.equal(near.gaussians.opacities, base.gaussians.opacities)
    assert not torch.allclose(near.gaussians.means, base.gaussians.means)
    other = gausstr.load_config("demo", TINY + ["inference.depth_sample=nearest"])
    assert model_config_diff(cfg, other) == []
    with pytest.raises(GausstrError, match="inference.depth_sample"):
        gausstr.load_config("demo", TINY + ["inference.depth_sample=cubic"])
