import math

import numpy as np
import pytest
import torch

from gausstr.classes import DEFAULT_GROUP_LABELS, DEFAULT_PROMPTS, FREE
from gausstr.config import VocabConfig, load_config
from gausstr.errors import GausstrError
from gausstr.geometry import covariance
from gausstr.model.gaussians import Gaussians
from gausstr.vocab import (
    Vocabulary,
    _column_max,
    _dense_decision,
    denoise_prompts,
    labels_from_probabilities,
    load_prototypes,
    merge_groups,
    predict_occupancy,
    prompt_activations,
    resolve_prototypes,
    save_prototypes,
)
from gausstr.voxelize.reference import loop_voxelize as reference

SMALL = [-2.0, -2.0, -0.8, 2.0, 2.0, 0.8]  # 10 x 10 x 4 voxels of 0.4 m


def small_cfg(**kw):
    return VocabConfig(vol_range=list(SMALL), voxel_size=0.4, **kw)


def make_gaussians(means, scales, opac, feats):
    means = torch.as_tensor(means, dtype=torch.float64)[None]
    B, N = means.shape[:2]
    scales = torch.as_tensor(scales, dtype=torch.float64).expand(B, N, 3)
    g = torch.Generator().manual_seed(0)
    q = torch.randn(B, N, 4, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=-1, keepdim=True)
    return Gaussians(means=means, quats=q, scales=scales, covariances=covariance(scales, q),
                     opacities=torch.as_tensor(opac, dtype=torch.float64)[None],
                     features=torch.as_tensor(feats, dtype=torch.float64)[None])


# ----------------------------------------------------------------------------- vocabulary


def test_default_vocabulary():
    v = Vocabulary.default()
    assert len(v) == 16 and v.prompts == DEFAULT_PROMPTS and len(v.prompts) == 21
    assert v.group_labels == DEFAULT_GROUP_LABELS
    assert 0 not in v.group_labels and 12 not in v.group_labels
    assert v.group_labels[v.groups.index(["sky"])] == FREE
    assert v.prompt_group.tolist()[12:15] == [12, 12, 13]  # terrain | grass, building...
    assert Vocabulary.from_config(VocabConfig()) == v


def test_user_groups_from_strings_yaml_and_config(tmp_path):
    v = Vocabulary.from_strings(["car|vehicle=4", "road=driveable surface", "sky=free",
                                 "tree | bush = Vegetation"])
    assert v.groups == [["car", "vehicle"], ["road"], ["sky"], ["tree", "bush"]]
    assert v.group_labels == [4, 11, 17, 16]
    y = tmp_path / "groups.yaml"
    y.write_text("- {label: car, prompts: [car, vehicle]}\n- {label: 11, prompts: road}\n"
                 "- {label: sky, prompts: [sky]}\n- {label: 16, prompts: [tree, bush]}\n")
    assert Vocabulary.from_yaml(y) == v
    assert Vocabulary.from_config(small_cfg(groups=[str(y)])) == v
    cfg = load_config("demo", [f"vocab.groups={v.to_list()}"])
    assert Vocabulary.from_config(cfg.vocab) == v
    assert Vocabulary.from_list(v.to_list()) == v


@pytest.mark.parametrize("make,match", [
    (lambda: Vocabulary([["car"], []], [4, 11]), "group 1.*empty"),
    (lambda: Vocabulary([["car"], ["road", " "]], [4, 11]), "group 1.*empty"),
    (lambda: Vocabulary([["car"], ["road"]], [4]), "1 labels for 2 prompt groups"),
    (lambda: Vocabulary([["car"], ["road"]], [4, "spaceship"]), "unknown Occ3D label"),
    (lambda: Vocabulary([["car"], ["road"]], [4, 18]), "out of range"),
    (lambda: Vocabulary([["car"], ["Car"]], [4, 11]), "one group only"),
    (lambda: Vocabulary([], []), "at least one"),
    (lambda: Vocabulary.from_strings(["car|vehicle"]), "no label"),
    (lambda: Vocabulary.from_strings(["car||vehicle=4"]), "empty"),
    (lambda: Vocabulary.from_list([{"label": 4}]), "group 0 must be"),
    (lambda: Vocabulary.from_yaml("/nonexistent/groups.yaml"), "not found"),
])
def test_vocabulary_errors(make, match):
    with pytest.raises(GausstrError, match=match):
        make()


# ----------------------------------------------------------------------------- decision steps


def test_prompt_denoising_known_answers():
    # frame 0: prompt 1 is runner-up by 0.02 somewhere -> softmax(100 P) = 1 / (1 + e^2) = 0.119
    # (kept); prompt 2 is never close -> zeroed. frame 1: prompt 1 by 0.03 -> 0.047 (zeroed).
    P = torch.zeros(2, 2, 1, 1, 3, dtype=torch.float64)
    P[0, 0, 0, 0] = torch.tensor([0.50, 0.48, 0.02])
    P[0, 1, 0, 0] = torch.tensor([0.70, 0.10, 0.20])
    P[1, 0, 0, 0] = torch.tensor([0.50, 0.47, 0.03])
    P[1, 1, 0, 0] = torch.tensor([0.60, 0.10, 0.30])
    assert 1 / (1 + math.exp(-2)) > 0.1 > 1 / (1 + math.exp(3))
    out = denoise_prompts(P, threshold=0.1, temperature=100.0)
    assert torch.equal(out[0, ..., 0], P[0, ..., 0]) and torch.equal(out[0, ..., 1], P[0, ..., 1])
    assert (out[0, ..., 2] == 0).all()
    assert torch.equal(out[1, ..., 0], P[1, ..., 0])
    assert (out[1, ..., 1] == 0).all() and (out[1, ..., 2] == 0).all()
    # a lower threshold keeps frame 1's prompt 1 (0.047 > 0.04)
    assert torch.equal(denoise_prompts(P, threshold=0.04)[1, ..., 1], P[1, ..., 1])


def test_group_merge_by_max_and_label_mapping():
    v = Vocabulary([["car"], ["tree", "bush"], ["sky"]], [4, 16, 17])
    probs = torch.tensor([
        [0.30, 0.20, 0.25, 0.25],  # max merge: car 0.30 > veg 0.25 (a sum would pick veg)
        [0.10, 0.35, 0.30, 0.25],  # vegetation
        [0.10, 0.10, 0.10, 0.70],  # sky -> free
        [0.90, 0.05, 0.03, 0.02],  # car, but density exactly at the threshold -> free
        [0.90, 0.05, 0.03, 0.02],  # car, density just above it
    ])
    assert torch.allclose(merge_groups(probs, v), torch.tensor([
        [0.30, 0.25, 0.25], [0.10, 0.35, 0.25], [0.10, 0.10, 0.70], [0.90, 0.05, 0.02],
        [0.90, 0.05, 0.02]]))
    density = torch.tensor([1.0, 1.0, 1.0, 0.04, 0.0401])
    labels = labels_from_probabilities(probs, density, v, density_threshold=0.04)
    assert labels.dtype == torch.uint8 and labels.tolist() == [4, 16, 17, 17, 4]
    with pytest.raises(GausstrError, match="3 prompt channels"):
        merge_groups(probs[:, :3], v)


@pytest.mark.parametrize("threshold", [0.1, 0.01])
def test_denoise_and_labels_on_a_mostly_empty_grid_equal_the_dense_formulas(threshold):
    # the decision skips empty voxels (all-zero probabilities, density at or below the
    # threshold); written out densely here, every voxel included
    g = torch.Generator().manual_seed(3)
    B, K = 2, 5
    probs = torch.rand(B, 6, 7, 4, K, generator=g)
    empty = torch.rand(B, 6, 7, 4, generator=g) < 0.8
    probs[empty] = 0
    probs[1] = 0  # a frame with nothing in it
    density = torch.rand(B, 6, 7, 4, generator=g) * (~empty)
    density[0, 0, 0, 0] = float("nan")  # NaN is not <= the threshold: it gets a class
    sharp = torch.softmax(100.0 * probs.reshape(B, -1, K), -1)
    keep = sharp.amax(1) >= threshold
    expect = probs * keep.float().view(B, 1, 1, 1, K)
    assert torch.equal(denoise_prompts(probs, threshold, 100.0), expect)
    assert bool(keep[1].all()) == (1 / K >= threshold)  # the empty frame: uniform softmax
    v = Vocabulary([["a"], ["b", "c"], ["d", "e"]], [4, 16, 17])
    merged = torch.stack([probs[..., 0], probs[..., 1:3].amax(-1), probs[..., 3:].amax(-1)], -1)
    lut = torch.tensor([4, 16, 17], dtype=torch.uint8)
    dense = torch.where(density <= 0.3, torch.full(density.shape, FREE, dtype=torch.uint8),
                        lut[merged.argmax(-1)])
    assert torch.equal(labels_from_probabilities(probs, density, v, 0.3), dense)


@pytest.mark.parametrize("threshold", [0.1, 1 / 5, 0.01])
def test_denoise_and_labels_on_a_mostly_occupied_grid_equal_the_dense_formulas(threshold):
    # most voxels non-empty: the decision runs on the whole grid (no filtered copies); the
    # same values as the plain formulas, also with ties, a few empty voxels (their softmax is
    # the uniform one; threshold 1/5 sits exactly on it) and an odd voxel count (the column
    # max's tail rows)
    g = torch.Generator().manual_seed(4)
    B, K = 2, 5
    probs = (torch.rand(B, 9, 7, 5, K, generator=g) * 4).floor() / 4  # many exact ties
    empty = torch.rand(B, 9, 7, 5, generator=g) < 0.1
    probs[empty] = 0
    probs[0, 0, 0, 0] = 0.25  # a tie across every prompt
    density = torch.rand(B, 9, 7, 5, generator=g)
    density[0, 0, 0, 1] = float("nan")
    sharp = torch.softmax(100.0 * probs.reshape(B, -1, K), -1)
    keep = sharp.amax(1) >= threshold
    expect = probs * keep.float().view(B, 1, 1, 1, K)
    assert torch.equal(denoise_prompts(probs, threshold, 100.0), expect)
    v = Vocabulary([["a"], ["b", "c"], ["d", "e"]], [4, 16, 17])
    merged = torch.stack([expect[..., 0], expect[..., 1:3].amax(-1), expect[..., 3:].amax(-1)],
                         -1)
    lut = torch.tensor([4, 16, 17], dtype=torch.uint8)
    dense = torch.where(density <= 0.3, torch.full(density.shape, FREE, dtype=torch.uint8),
                        lut[merged.argmax(-1)])
    assert torch.equal(labels_from_probabilities(expect, density, v, 0.3), dense)
    # NaN probabilities pick the first group holding one, as the group argmax does
    nan = expect.clone()
    nan[1, 2, 3, 4, 2] = nan[1, 2, 3, 4, 4] = float("nan")
    merged = torch.stack([nan[..., 0], nan[..., 1:3].amax(-1), nan[..., 3:].amax(-1)], -1)
    ref = torch.where(density <= 0.3, torch.full(density.shape, FREE, dtype=torch.uint8),
                      lut[merged.argmax(-1)])
    assert torch.equal(labels_from_probabilities(nan, density, v, 0.3), ref)


@pytest.mark.parametrize("threshold", [0.1, 0.3, 1 / 6, 0.0, 1.5])
def test_the_dense_decision_equals_denoise_then_labels(threshold):
    # predict_occupancy's path for mostly occupied grids (the softmax on the voxels that can
    # reach the threshold only, the raw argmax with fix-ups) against the plain steps: sharp
    # and flat voxels, prompts zeroed while being some voxels' argmax, ties, empty voxels
    g = torch.Generator().manual_seed(6)
    B, K = 2, 6
    logits = torch.randn(B, 11, 9, 4, K, generator=g) * 3
    logits[..., 5] -= 8  # a prompt that is tiny everywhere but in a few flat voxels
    probs = torch.softmax(logits, -1)
    probs[0, :2] = 1 / K  # flat voxels (uniform softmax)
    probs[1, 0, 0, 0] = torch.tensor([0.3, 0.3, 0.1, 0.1, 0.1, 0.1])  # a tie
    # nearly flat voxels that prompt 5 wins by a little: softmax(20 p)_5 = 0.215, zeroed at
    # threshold 0.3 while being these voxels' argmax (the fix-up path)
    probs[:, 3, 4, :2] = torch.tensor([0.17, 0.16, 0.17, 0.16, 0.16, 0.18])
    probs[torch.rand(B, 11, 9, 4, generator=g) < 0.05] = 0  # empty voxels
    density = torch.rand(B, 11, 9, 4, generator=g) + 0.02
    v = Vocabulary([["a"], ["b", "c"], ["d"], ["e", "f"]], [4, 16, 11, 17])
    cfg = VocabConfig(denoise_threshold=threshold, denoise_temperature=20.0)
    sharp = torch.softmax(20.0 * probs.reshape(B, -1, K), -1)
    keep = sharp.amax(1) >= threshold
    if threshold == 0.3:
        assert not bool(keep[:, 5].any())  # prompt 5 zeroed in both frames ...
        assert bool((probs.argmax(-1) == 5).any())  # ... while some voxels' argmax
    if threshold == 1.5:
        assert not bool(keep.any())
    den = probs * keep.float().view(B, 1, 1, 1, K)
    expect = labels_from_probabilities(den, density, v, cfg.density_threshold)
    merged = torch.stack([den[..., 0], den[..., 1:3].amax(-1), den[..., 3],
                          den[..., 4:].amax(-1)], -1)
    lut = torch.tensor([4, 16, 11, 17], dtype=torch.uint8)
    plain = torch.where(density <= cfg.density_threshold,
                        torch.full(density.shape, FREE, dtype=torch.uint8), lut[merged.argmax(-1)])
    assert torch.equal(expect, plain)
    got = _dense_decision(probs, density, v, cfg)
    assert got is not None and torch.equal(got, plain)
    # a mostly free grid is left to the plain steps
    assert _dense_decision(probs, density * 0, v, cfg) is None


def test_column_max_equals_amax():
    g = torch.Generator().manual_seed(5)
    for n in (1, 63, 64, 65, 64 * 7 + 13, 3000):
        x = torch.randn(n, 21, generator=g)
        assert torch.equal(_column_max(x), x.amax(0)), n
    x = torch.randn(200, 5, generator=g)
    assert torch.equal(_column_max(x.T.contiguous().T), x.amax(0))  # a strided input


# ----------------------------------------------------------------------------- end to end


def _pipeline_reference(g, protos, vocab, cfg):
    """Float64 brute force of the whole decision, from the test's own voxelizer reference."""
    probs = torch.softmax(g.features.double() @ protos.double().T, -1)
    keep = torch.ones(g.opacities.shape, dtype=torch.bool)
    if cfg.filter_gaussians:
        lo, hi = torch.tensor(cfg.vol_range[:3]), torch.tensor(cfg.vol_range[3:])
        diag = g.covariances.diagonal(dim1=-2, dim2=-1)
        keep = ((g.opacities > cfg.filter_opacity) & ((g.means >= lo) & (g.means <= hi)).all(-1)
                & (6 * diag.amin(-1) > cfg.filter_scale))
    k = keep[0]
    dens, P = reference(g.means[:, k], g.covariances[:, k], g.opacities[:, k], probs[:, k],
                        cfg.vol_range, cfg.voxel_size)
    K = P.shape[-1]
    if cfg.denoise:
        sharp = torch.softmax(cfg.denoise_temperature * P.reshape(1, -1, K), -1)
        P = P * (sharp.amax(1) >= cfg.denoise_threshold).double()
    cols, start = [], 0
    for grp in vocab.groups:
        cols.append(P[..., start:start + len(grp)].amax(-1))
        start += len(grp)
    lab = torch.tensor(vocab.group_labels)[torch.stack(cols, -1).argmax(-1)]
    lab[dens <= cfg.density_threshold] = FREE
    return lab.to(torch.uint8), dens


def _scene(n=24, C=8, seed=0):
    gen = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 4.6 - 2.3) * torch.tensor(
        [1.0, 1.0, 0.4])
    scales = 0.1 + 0.5 * torch.rand(n, 3, generator=gen, dtype=torch.float64)
    opac = torch.rand(n, generator=gen, dtype=torch.float64)
    feats = torch.randn(n, C, generator=gen, dtype=torch.float64) * 3
    return make_gaussians(means, scales[None], opac, feats)


@pytest.mark.parametrize("filt", [False, True])
def test_predict_occupancy_matches_brute_force(filt):
    vocab = Vocabulary([["car", "vehicle"], ["road"], ["tree"], ["sky"]], [4, 11, "vegetation", 17])
    g = _scene()
    protos = torch.randn(5, 8, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    cfg = small_cfg(filter_gaussians=filt, filter_scale=0.05)
    labels, density = predict_occupancy(g, protos, vocab, cfg)
    ref_l, ref_d = _pipeline_reference(g, protos, vocab, cfg)
    assert labels.shape == (1, 10, 10, 4) and labels.dtype == torch.uint8
    assert torch.allclose(density, ref_d, rtol=1e-9, atol=1e-12)
    assert torch.equal(labels, ref_l)
    assert set(labels.unique().tolist()) > {FREE}  # some voxels are occupied
    # prototypes given in another order with their names: same answer
    perm = torch.tensor([3, 0, 4, 2, 1])
    names = [vocab.prompts[i] for i in perm.tolist()]
    labels2, _ = predict_occupancy(g, protos[perm], vocab, cfg, prompts=names)
    assert torch.equal(labels2, labels)


def test_predict_occupancy_known_scene():
    # two compact Gaussians with one-hot-like features: a car at (1, 1, 0), road at (-1, -1, 0)
    protos = 10 * torch.eye(3, dtype=torch.float64)  # car, road, sky
    vocab = Vocabulary([["car"], ["road"], ["sky"]], [4, 11, 17])
    g = make_gaussians([[1.0, 1.0, 0.0], [-1.0, -1.0, 0.0], [0.2, 1.8, 0.4]], [[0.2, 0.2, 0.2]],
                       [0.9, 0.9, 0.02], [[1, 0, 0], [0, 1, 0], [0, 0, 1]])
    labels, density = predict_occupancy(g, protos, vocab, small_cfg())
    # voxel (7, 7, 2) holds (1.0, 1.0, 0.0) on a corner: x index floor(3.0 / 0.4) = 7
    assert labels[0, 7, 7, 2] == 4 and labels[0, 2, 2, 2] == 11
    assert labels[0, 0, 9, 0] == FREE and density[0, 0, 9, 0] == 0
    assert (labels[0, 5, 9] == FREE).all()  # the faint Gaussian: density below 0.04
    assert ((labels == 4) | (labels == 11) | (labels == FREE)).all()


def test_width_and_count_errors():
    g = _scene(n=4, C=8)
    vocab = Vocabulary.default()
    with pytest.raises(GausstrError, match=r"768-d but the Gaussian features are 8-d"):
        predict_occupancy(g, torch.zeros(21, 768), vocab, small_cfg())
    with pytest.raises(GausstrError, match="20 rows but the vocabulary has 21 prompts"):
        predict_occupancy(g, torch.zeros(20, 8), vocab, small_cfg())
    with pytest.raises(GausstrError, match="no text prototype for prompt"):
        predict_occupancy(g, torch.zeros(2, 8), vocab, small_cfg(), prompts=["car", "road"])
    with pytest.raises(GausstrError, match="3 prompts for 2 prototype rows"):
        predict_occupancy(g, torch.zeros(2, 8), vocab, small_cfg(), prompts=["a", "b", "c"])
    with pytest.raises(GausstrError, match="768-d but the Gaussian features are 8-d"):
        prompt_activations(g, torch.zeros(3, 768), small_cfg())


def test_prompt_activations():
    g = _scene(n=10, C=8)
    protos = torch.randn(6, 8, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    cfg = small_cfg()
    act = prompt_activations(g, protos, cfg)
    probs = torch.softmax(g.features @ protos.T, -1)
    dens, ref = reference(g.means, g.covariances, g.opacities, probs, SMALL, 0.4)
    assert act.shape == (1, 10, 10, 4, 6)
    assert torch.allclose(act, ref, atol=1e-10)
    occ = dens >= 1e-6
    assert torch.allclose(act.sum(-1)[occ], torch.ones(()).double())  # a mean of distributions
    sub = prompt_activations(g, protos, cfg, prompts=[4, 1])
    assert torch.allclose(sub, act[..., [4, 1]])
    cos = prompt_activations(g, protos, cfg, mode="cosine")
    assert cos.shape == act.shape and cos.abs().max() <= 1 + 1e-9
    with pytest.raises(GausstrError, match="out of range"):
        prompt_activations(g, protos, cfg, prompts=[6])


# ----------------------------------------------------------------------------- files


def test_prototype_file_round_trip(tmp_path):
    t = torch.randn(21, 16)
    p = tmp_path / "sub" / "prototypes.pt"
    save_prototypes(p, t, DEFAULT_PROMPTS, model="test-model")
    assert sorted(x.name for x in p.parent.iterdir()) == ["prototypes.pt"]  # no tmp left
    obj = torch.load(p, weights_only=True)
    assert set(obj) == {"prototypes", "prompts", "model"} and obj["model"] == "test-model"
    assert obj["prototypes"].dtype == torch.float32
    t2, prompts = load_prototypes(p)
    assert torch.equal(t2, t) and prompts == DEFAULT_PROMPTS
    torch.save(t.double(), tmp_path / "bare.pt")
    t3, pr3 = load_prototypes(tmp_path / "bare.pt")
    assert t3.dtype == torch.float32 and torch.allclose(t3, t) and pr3 is None
    np.save(tmp_path / "bare.npy", t.numpy())
    t4, pr4 = load_prototypes(tmp_path / "bare.npy")
    assert torch.equal(t4, t) and pr4 is None
    save_prototypes(tmp_path / "x.npy", t, None)
    assert torch.equal(load_prototypes(tmp_path / "x.npy")[0], t)


def test_resolve_prototypes_precedence(tmp_path):
    """config file > checkpoint's > training state's config > run dataset's prototypes.pt."""
    run_idx, ck_idx = tmp_path / "run_index", tmp_path / "ck_index"
    files = {}
    for name, path in (("config", tmp_path / "cfg.pt"), ("run", run_idx / "prototypes.pt"),
                       ("ck_cfg", ck_idx / "prototypes.pt")):
        files[name] = torch.randn(3, 4)
        save_prototypes(path, files[name], [f"{name}{i}" for i in range(3)])
    stored = (torch.randn(3, 4), ["s0", "s1", "s2"])
    with_file = load_config("demo", [f"vocab.prototypes={tmp_path / 'cfg.pt'}",
                                     f"data.index={run_idx}"])
    plain = load_config("demo", [f"data.index={run_idx}"])
    ck_cfg = load_config("demo", [f"data.index={ck_idx}"])

    p, prompts, src = resolve_prototypes(with_file, stored, ck_cfg)
    assert torch.equal(p, files["config"]) and prompts[0] == "config0" and src.endswith("cfg.pt")
    p, prompts, src = resolve_prototypes(plain, stored, ck_cfg)
    assert torch.equal(p, stored[0]) and prompts == stored[1] and src == "checkpoint"
    p, prompts, _ = resolve_prototypes(plain, (None, None), ck_cfg)
    assert torch.equal(p, files["ck_cfg"]) and prompts[0] == "ck_cfg0"
    p, prompts, src = resolve_prototypes(plain, (None, None))
    assert torch.equal(p, files["run"]) and src == str(run_idx / "prototypes.pt")
    assert resolve_prototypes(load_config("demo", [f"data.index={tmp_path}"])) == (None, None,
                                                                                  None)
    assert resolve_prototypes() == (None, None, None)
    missing = load_config("demo", [f"vocab.prototypes={tmp_path / 'nope.pt'}"])
    with pytest.raises(GausstrError, match=r"nope\.pt.*vocab\.prototypes"):
        resolve_prototypes(missing, stored)  # a configured file never falls back silently


def test_prototype_file_errors(tmp_path):
    with pytest.raises(GausstrError, match="not found"):
        load_prototypes(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(GausstrError, match="cannot be read"):
        load_prototypes(tmp_path / "junk.pt")
    torch.save({"weights": torch.zeros(2, 3)}, tmp_path / "nokey.pt")
    with pytest.raises(GausstrError, match="no 'prototypes' entry"):
        load_prototypes(tmp_path / "nokey.pt")
    torch.save(torch.zeros(2, 3, 4), tmp_path / "3d.pt")
    with pytest.raises(GausstrError, match=r"must be \[K, C\]"):
        load_prototypes(tmp_path / "3d.pt")
    torch.save({"prototypes": torch.zeros(2, 3), "prompts": ["a"], "model": ""},
               tmp_path / "mismatch.pt")
    with pytest.raises(GausstrError, match="1 prompts for 2 rows"):
        load_prototypes(tmp_path / "mismatch.pt")
    with pytest.raises(GausstrError, match="3 prompts for 2 rows"):
        save_prototypes(tmp_path / "bad.pt", torch.zeros(2, 3), ["a", "b", "c"])
