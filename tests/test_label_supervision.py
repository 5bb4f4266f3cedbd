"""Label supervision (train.labels): the loss terms against plain references, the gradient's
direction on a lone Gaussian, the labelled-scene subset, and label-free training that never
touches a label file."""

import itertools
import json
import shutil

import numpy as np
import pytest
import torch

from gausstr.classes import FREE
from gausstr.config import load_config
from gausstr.data import collate
from gausstr.engine import label_subset as LS
from gausstr.errors import GausstrError
from gausstr.model import label_loss as LB
from gausstr.model.gaussians import Gaussians
from tests.test_engine import tiny_overrides, write_plane_world

pytestmark = pytest.mark.usefixtures("single_thread")


# ------------------------------------------------------------------ Lovasz against its definition


def _jaccard_loss(mispredicted: set, fg: set) -> float:
    """Delta_J(M) = |M| / |F u M| (Berman et al. 2018, eq. 6), 0 for an empty M."""
    return len(mispredicted) / len(fg | mispredicted) if mispredicted else 0.0


def _lovasz_brute(P: np.ndarray, y: np.ndarray) -> float:
    """The Lovasz extension of Delta_J per present class by its definition (sets, float64):
    sum_i m_(i) (Delta({1..i}) - Delta({1..i-1})) with the errors m sorted decreasingly."""
    out = []
    for c in sorted(set(y.tolist())):
        fg = set(np.nonzero(y == c)[0].tolist())
        m = np.abs((y == c).astype(np.float64) - P[:, c])
        order = sorted(range(len(m)), key=lambda i: -m[i])
        total, prev = 0.0, 0.0
        for i in range(1, len(order) + 1):
            cur = _jaccard_loss(set(order[:i]), fg)
            total += m[order[i - 1]] * (cur - prev)
            prev = cur
        out.append(total)
    return float(np.mean(out))


def test_lovasz_softmax_equals_its_definition_float64():
    gen = torch.Generator().manual_seed(0)
    for n, L in ((7, 3), (30, 5), (45, 18)):
        P = torch.softmax(torch.randn(n, L, generator=gen, dtype=torch.float64) * 2, -1)
        y = torch.randint(0, L, (n,), generator=gen)
        got = LB.lovasz_softmax(P, y)
        want = _lovasz_brute(P.numpy(), y.numpy())
        assert abs(float(got) - want) < 1e-12, (n, L, float(got), want)


def test_lovasz_counts_left_out_free_voxels_exactly():
    # voxels with P(free) = 1 and label free (no Gaussian near an empty voxel) left out of
    # the sort but counted give the same loss as sorting them too
    gen = torch.Generator().manual_seed(1)
    P = torch.softmax(torch.randn(40, 18, generator=gen, dtype=torch.float64), -1)
    y = torch.randint(0, 18, (40,), generator=gen)
    idle = torch.zeros(25, 18, dtype=torch.float64)
    idle[:, FREE] = 1.0
    full = LB.lovasz_softmax(torch.cat([P, idle]), torch.cat([y, torch.full((25,), FREE)]))
    part = LB.lovasz_softmax(P, y, extra_free=25)
    assert abs(float(full) - float(part)) < 1e-13
    assert abs(float(full) - _lovasz_brute(torch.cat([P, idle]).numpy(),
                                           torch.cat([y, torch.full((25,), FREE)]).numpy())) < 1e-12


def test_voxel_class_probabilities_sum_to_one():
    q = torch.softmax(torch.randn(4, 18, dtype=torch.float64), -1)
    d = torch.tensor([0.0, 0.04, 1.0, 10.0], dtype=torch.float64)
    P = LB.voxel_class_probabilities(d, q)
    torch.testing.assert_close(P.sum(-1), torch.ones(4, dtype=torch.float64))
    o = 1 - np.exp(-d.numpy())  # independently: 0, 0.0392, 0.632, 0.99995
    torch.testing.assert_close(P[:, :FREE].sum(-1), torch.tensor(o) * q[:, :FREE].sum(-1))
    torch.testing.assert_close(P[:, FREE], torch.tensor(1 - o) + torch.tensor(o) * q[:, FREE])
    assert float(P[0, FREE]) == 1.0


# ------------------------------------------------------------------ the gradient on one Gaussian

VOL = [-2.0, -2.0, -1.0, 2.0, 2.0, 1.4]


def _lone(label: int):
    """One Gaussian at the origin, its prompt probabilities near uniform, and the voxels of
    its box labelled ``label``; returns (loss, its leaves, the prototypes, prompt labels)."""
    cfg = load_config("demo", ["train.labels.ce_weight=1", "train.labels.lovasz_weight=0",
                               f"vocab.vol_range={VOL}"])
    gen = torch.Generator().manual_seed(3)
    protos = torch.nn.functional.normalize(torch.randn(3, 16, generator=gen), dim=-1)
    lut = torch.tensor([4, 9, 11])  # car, pedestrian, driveable surface
    means = torch.tensor([[[0.2, 0.2, 0.2]]], requires_grad=True)
    cov = (0.3 ** 2 * torch.eye(3))[None, None].clone()
    opac = torch.tensor([[0.3]], requires_grad=True)
    feats = (0.1 * torch.randn(1, 1, 16, generator=gen)).requires_grad_()
    g = Gaussians(means=means, quats=torch.zeros(1, 1, 4), scales=torch.ones(1, 1, 3),
                  covariances=cov, opacities=opac, features=feats)
    ids = torch.arange(10 * 10 * 6).view(10, 10, 6)[3:7, 3:7, 1:5].reshape(-1)  # near it
    tgt = LB.LabelTargets(ids, torch.full((ids.numel(),), label))
    losses = LB.label_losses(cfg, g, [tgt], protos, lut, 0)
    return losses["label_ce_0"], (means, opac, feats), protos, lut


def test_label_cross_entropy_pulls_a_lone_gaussian_to_its_labels_prototype():
    loss, (means, opac, feats), protos, lut = _lone(9)  # labelled pedestrian (prompt 1)
    g_o, g_f = torch.autograd.grad(loss, (opac, feats))
    assert float(g_o) < 0  # more opacity in voxels labelled occupied: lower loss
    f2 = feats.detach() - 0.5 * g_f / g_f.norm()
    cos = lambda f: torch.nn.functional.cosine_similarity(f[0, 0], protos, dim=-1)  # noqa: E731
    before, after = cos(feats.detach()), cos(f2)
    assert after[1] > before[1]  # towards the labelled class's prototype
    assert (after[1] - before[1]) > (after[[0, 2]] - before[[0, 2]]).max()
    p = lambda f: torch.softmax(f[0, 0] @ protos.T, -1)  # noqa: E731
    assert p(f2)[1] > p(feats.detach())[1]


def test_label_cross_entropy_lowers_opacity_in_voxels_labelled_free():
    loss, (means, opac, feats), _, _ = _lone(FREE)
    g_o, g_f = torch.autograd.grad(loss, (opac, feats))
    assert float(g_o) > 0  # less opacity where the labels say free
    # free voxels carry no class: the features' gradient is only through the (sky-free)
    # occupancy share, orders of magnitude below the opacity's
    assert float(g_f.abs().max()) < 1e-6


def test_class_weighted_cross_entropy_is_the_weighted_mean():
    P = torch.softmax(torch.randn(6, 18, dtype=torch.float64), -1)
    y = torch.tensor([0, 3, 3, 17, 17, 17])
    w = torch.arange(18, dtype=torch.float64) + 1
    want = -sum(w[c] * torch.log(P[i, c]) for i, c in enumerate(y.tolist())) / w[y].sum()
    torch.testing.assert_close(LB.cross_entropy(P, y, w), want)
    torch.testing.assert_close(LB.cross_entropy(P, y), -torch.log(P[torch.arange(6), y]).mean())


# ------------------------------------------------------------------ which scenes carry labels


def _cfg(**kw):
    return load_config("demo", [f"train.labels.{k}={json.dumps(v)}" for k, v in kw.items()])


def test_label_scenes_by_fraction_are_exact_and_reproducible():
    names = [f"scene-{i:04d}" for i in range(10)][::-1]  # any order in
    for frac, n in ((0.1, 1), (0.25, 3), (0.5, 5), (0.74, 7), (1.0, 10), (0.01, 1)):
        got = LS.label_scenes(_cfg(fraction=frac), names)
        assert len(got) == n and got == sorted(got) and set(got) <= set(names)
        assert got == LS.label_scenes(_cfg(fraction=frac), sorted(names))  # order-free
    # the run seed does not enter; the subset seed does
    a = LS.label_scenes(load_config("demo", ["seed=5", "train.labels.fraction=0.3"]), names)
    assert a == LS.label_scenes(_cfg(fraction=0.3), names)
    picks = {tuple(LS.label_scenes(_cfg(fraction=0.3, subset_seed=s), names)) for s in range(8)}
    assert len(picks) > 1
    # pinned: seed 0 picks the first 3 of torch.randperm(10) of the sorted names
    perm = torch.randperm(10, generator=torch.Generator().manual_seed(0))[:3].tolist()
    assert LS.label_scenes(_cfg(fraction=0.25), names) == sorted(f"scene-{i:04d}" for i in perm)
    # smaller fractions pick no scene outside the larger ones' draws
    for f1, f2 in itertools.combinations((0.1, 0.25, 0.5, 1.0), 2):
        assert set(LS.label_scenes(_cfg(fraction=f1), names)) <= set(
            LS.label_scenes(_cfg(fraction=f2), names))


def test_label_scenes_by_name_and_a_name_not_in_the_split():
    names = ["scene-a", "scene-b", "scene-c"]
    assert LS.label_scenes(_cfg(scenes=["scene-c", "scene-a"]), names) == ["scene-a", "scene-c"]
    with pytest.raises(GausstrError, match=r"scene-x.*scene-a, scene-b, scene-c"):
        LS.label_scenes(_cfg(scenes=["scene-x"]), names)


def test_mixed_batch_keeps_each_frames_labels():
    occ = torch.full((200, 200, 16), 3, dtype=torch.uint8)
    base = {"cam2img": torch.eye(4)[None], "cam2ego": torch.eye(4)[None],
            "img_aug_mat": torch.eye(4)[None], "token": "t", "meta": {}}
    lab = dict(base, occ=occ, mask_camera=torch.ones(occ.shape, dtype=torch.bool),
               mask_lidar=None)
    b = collate([lab, dict(base, occ=None, mask_camera=None, mask_lidar=None)])
    assert b.occ.shape == (2, 200, 200, 16) and int(b.occ[1].max()) == 255
    assert bool(b.mask_camera[0].all()) and not bool(b.mask_camera[1].any())
    cfg = _cfg(ce_weight=1.0)
    t = LB.label_targets(cfg, b, torch.ones(18, dtype=torch.bool))
    assert t[0].voxels.numel() == occ.numel() and t[1] is None
    with pytest.raises(GausstrError, match="mask_lidar"):
        LB.label_targets(_cfg(ce_weight=1.0, mask="lidar"), b, torch.ones(18, dtype=torch.bool))
    small = load_config("demo", [f"vocab.vol_range={VOL}"])
    with pytest.raises(GausstrError, match=r"\(10, 10, 6\) of vocab.vol_range"):
        LB.label_targets(small, b, torch.ones(18, dtype=torch.bool))


# ------------------------------------------------------------------ training reads labels only then


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return write_plane_world(tmp_path_factory.mktemp("label_world"))


def _train(index, out, extra=()):
    from gausstr.engine import train

    cfg = load_config("demo", tiny_overrides(index) + ["train.max_iters=2"] + list(extra))
    return train(cfg, out, device="cpu", progress=False)


def _record_label_reads(monkeypatch):
    import gausstr.data.dataset as DS

    seen = []
    real_load, real_there = DS._load_labels, DS.something_there
    monkeypatch.setattr(DS, "_load_labels", lambda p: seen.append(str(p)) or real_load(p))
    monkeypatch.setattr(DS, "something_there",
                        lambda p: (seen.append(str(p)) if "labels" in str(p) else None)
                        or real_there(p))
    real_np = np.load
    monkeypatch.setattr(np, "load", lambda p, *a, **k: (seen.append(str(p)) if "labels"
                                                        in str(p) else None) or real_np(p, *a, **k))
    return seen


def test_label_free_training_never_touches_a_label_file(world, tmp_path, monkeypatch):
    seen = _record_label_reads(monkeypatch)
    _train(world, tmp_path / "run")
    assert seen == []
    # and it trains with every training label file gone
    data = tmp_path / "data"
    shutil.copytree(world, data)
    for s in json.loads((data / "index.json").read_text())["splits"]["train"]:
        (data / s["occ_path"]).unlink()
    assert (_train(data, tmp_path / "run2")).is_file()


def test_semi_supervised_training_reads_only_the_labelled_scenes(world, tmp_path, monkeypatch):
    seen = _record_label_reads(monkeypatch)
    out = tmp_path / "run"
    _train(world, out, ["train.labels.ce_weight=1", "train.labels.lovasz_weight=1",
                        "train.labels.scenes=[scene-b]", "train.labels.class_weighting=frequency"])
    assert seen and all("/scene-b/" in p for p in seen)
    cfg = load_config(str(out / "config.yaml"))
    assert cfg.train.labels.scenes == ["scene-b"]
    recs = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert recs[0]["labelled_scenes"] == ["scene-b"] and recs[0]["training_scenes"] == 2
    steps = [r for r in recs if "loss" in r]
    assert all("label_ce_0" in r and "label_lovasz_0" in r for r in steps)
    # the frames of scene-a (unlabelled) give 0, those of scene-b a positive term
    assert any(r["label_ce_0"] > 0 for r in steps)


def test_fraction_picks_the_scenes_the_run_records(world, tmp_path):
    out = tmp_path / "run"
    _train(world, out, ["train.labels.ce_weight=1", "train.labels.fraction=0.5"])
    want = LS.label_scenes(_cfg(fraction=0.5), ["scene-a", "scene-b"])
    assert load_config(str(out / "config.yaml")).train.labels.scenes == want


def test_synthetic_batch_labels_the_plane():
    from gausstr.testing import synthetic_batch

    b = synthetic_batch(load_config("demo"), labels=True)
    assert b.occ.shape == (1, 200, 200, 16) and set(b.occ.unique().tolist()) == {11, 17}
    assert bool((b.occ[..., 2] == 11).all()) and bool(b.mask_camera[..., 2:8].all())
    assert not bool(b.mask_camera[..., :2].any()) and bool(b.mask_lidar.all())
    assert synthetic_batch(load_config("demo")).occ is None


def test_demo_labels_values():
    from gausstr.demo import labels_tag, parse_labels

    assert parse_labels("none") is None and parse_labels("all") == 1.0
    assert parse_labels("0.25") == 0.25 and parse_labels("10%") == 0.1
    assert labels_tag(1.0)[1] == "all" and labels_tag(0.25) == (
        "GaussTR (demo, labels: 25 % of scenes)", "25pct")
    for bad in ("0", "1.5", "-0.1", "nan", "x"):
        with pytest.raises(GausstrError, match="--labels"):
            parse_labels(bad)
