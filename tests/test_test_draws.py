"""``model.test_draws``: inference averages the occupancy of N reference-point draws."""

from __future__ import annotations

import pytest
import torch

import gausstr
from gausstr.bench.model import synthetic_batch
from gausstr.errors import GausstrError
from gausstr.model import build_model
from gausstr.vocab import Vocabulary, predict_occupancy
from gausstr.voxelize import voxelize

pytestmark = pytest.mark.usefixtures("single_thread")

TINY = ["model.feature_dim=32", "model.neck_channels=16", "model.embed_dim=16",
        "model.num_heads=4", "model.ffn_dim=32", "model.pca_dim=8", "model.num_queries=24",
        "data.image_size=[32,64]", "model.patch_size=8", "model.scale_factor=40",
        "vocab.vol_range=[-8,-8,-1,8,8,2.2]"]


def _setup(draws: int):
    cfg = gausstr.load_config("demo", TINY + [f"model.test_draws={draws}"])
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    batch = synthetic_batch(cfg, batch_size=1, num_views=3, seed=3, pitch_deg=25)
    protos = torch.randn(len(Vocabulary.default().prompts), cfg.model.feature_dim,
                         generator=torch.Generator().manual_seed(7))
    return cfg, model, batch, protos


def _density(cfg, g):
    v = cfg.vocab
    return voxelize(g.means.double(), g.covariances.double(), g.opacities.double(),
                    torch.ones_like(g.opacities.double())[..., None],
                    vol_range=tuple(v.vol_range), voxel_size=v.voxel_size)[0]


def test_the_density_is_the_mean_of_the_draws_densities():
    cfg, model, batch, protos = _setup(3)
    torch.manual_seed(11)
    with torch.no_grad():
        pred = model.predict(batch, protos)
    # the same three draws one at a time (each decode draws its reference points in turn)
    torch.manual_seed(11)
    with torch.no_grad():
        singles = [model.gaussians(batch, last_only=True)[-1] for _ in range(3)]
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
    cfg1, model1, batch, protos = _setup(1)
    cfg3, model3, _, _ = _setup(3)
    torch.manual_seed(11)
    with torch.no_grad():
        a = model1.predict(batch, protos)
    torch.manual_seed(11)
    with torch.no_grad():
        b = model1.gaussians(batch, last_only=True)[-1]
    assert torch.equal(a.gaussians.means, b.means)
    assert torch.equal(a.gaussians.opacities, b.opacities)
    ref = torch.rand(1, 3, cfg3.model.num_queries, 2, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        c = model3.predict(batch, protos, ref_points=ref)
        d = model1.predict(batch, protos, ref_points=ref)
    assert torch.equal(c.semantics, d.semantics) and torch.equal(c.density, d.density)


def test_test_draws_must_be_a_positive_integer():
    with pytest.raises(GausstrError, match="model.test_draws"):
        gausstr.load_config("demo", ["model.test_draws=0"])


def test_a_checkpoint_evaluates_with_any_number_of_draws(tmp_path):
    # inference-only: not part of the network a checkpoint describes
    from gausstr.config import model_config_diff, with_overrides

    cfg = gausstr.load_config("demo")
    assert model_config_diff(cfg, with_overrides(cfg, "model.test_draws=8")) == []
    assert model_config_diff(cfg, with_overrides(cfg, "model.num_queries=7")) != []
