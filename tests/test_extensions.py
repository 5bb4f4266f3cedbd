"""Beyond-the-paper switches: the shared lifting, the 3D loss through the voxelizer
(train.extensions.lifted_loss_weight), temporal rendering (train.extensions.temporal_weight) and
the per-pixel feature lift into the Gaussians (model.extensions.feature_lift), on hand-made
cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gausstr.config import load_config
from gausstr.errors import ConfigError, GausstrError
from gausstr.lifting import lift_pixels, merge_pseudo_occupancy, pseudo_occupancy
from gausstr.model.criterion import Criterion
from gausstr.model.lifted_loss import lifted_terms
from gausstr.render import render_gaussians
from gausstr.voxelize import voxelize

pytestmark = pytest.mark.usefixtures("single_thread")

VOL = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)


def forward_camera(f=50.0, W=32, H=16):
    """One camera at the ego origin, 1.1 m up, looking along +x (z-depth = x)."""
    K = torch.eye(4, dtype=torch.float64)
    K[0, 0] = K[1, 1] = f
    K[0, 2], K[1, 2] = W / 2, H / 2
    c2e = torch.eye(4, dtype=torch.float64)
    # camera axes (x right, y down, z forward) in the ego frame (x fwd, y left, z up)
    c2e[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]], dtype=torch.float64)
    c2e[2, 3] = 1.1
    return K[None], c2e[None]


def flat(ijk, shape=(200, 200, 16)):
    X, Y, Z = shape
    return (ijk[0] * Y + ijk[1]) * Z + ijk[2]


def test_lift_pixels_and_pseudo_occupancy_of_one_pixel():
    K, c2e = forward_camera()
    H, W = 16, 32
    depth = torch.zeros(1, H, W)
    depth[0, 8, 16] = 10.0  # the principal point's pixel: straight ahead, 10 m
    lp = lift_pixels(depth, K, c2e, None, vol_range=VOL)
    assert lp.pixel.tolist() == [8 * W + 16]
    pt = lp.points[0]
    assert abs(pt[0] - 10.0) < 1e-9 and abs(pt[1] + 0.5 / 50 * 10) < 1e-9  # u = 16.5: right
    expect = torch.floor((pt - torch.tensor(VOL[:3], dtype=torch.float64)) / 0.4).long()
    assert lp.voxel.tolist() == [flat(expect.tolist())]
    feats = torch.zeros(1, 4, 2, 4)
    feats[0, 2] = 3.0  # a constant feature map: the pixel's feature is (0, 0, 3, 0)
    po = pseudo_occupancy(depth, K, c2e, None, feats, vol_range=VOL, free_stride=1,
                          free_fractions=(0.5,))
    assert po.occupied.tolist() == lp.voxel.tolist() and po.counts.tolist() == [1.0]
    assert torch.allclose(po.features, torch.tensor([[0.0, 0, 3, 0]]))
    # the free sample: halfway along the ray (5 m ahead), not the occupied voxel
    half = torch.floor((torch.tensor([5.0, -0.05, 1.1], dtype=torch.float64)
                        - torch.tensor(VOL[:3], dtype=torch.float64)) / 0.4).long()
    assert po.free.tolist() == [flat(half.tolist())]
    # too close to the surface for a free sample: nothing is free
    near = pseudo_occupancy(depth * 0.1, K, c2e, None, vol_range=VOL, free_stride=1,
                            free_fractions=(0.9,))
    assert near.free.numel() == 0 and near.features is None


def test_free_offsets_sample_metres_in_front_of_the_surface():
    K, c2e = forward_camera()
    depth = torch.zeros(1, 16, 32)
    depth[0, 8, 16] = 40.0  # a far surface straight ahead: 0.9 of it is 4 m short
    lo = torch.tensor(VOL[:3], dtype=torch.float64)

    def vox(x):  # the voxel x metres ahead on the centre pixel's ray (u, v = 16.5, 8.5)
        return flat(torch.floor((torch.tensor([x, -0.01 * x, 1.1 - 0.01 * x], dtype=torch.float64) - lo)
                                / 0.4).long().tolist())

    po = pseudo_occupancy(depth, K, c2e, None, vol_range=VOL, free_stride=1, free_fractions=(),
                          free_offsets=(1.0, 2.5))
    assert po.free.tolist() == sorted([vox(39.0), vox(37.5)])
    both = pseudo_occupancy(depth, K, c2e, None, vol_range=VOL, free_stride=1,
                            free_fractions=(0.9,), free_offsets=(1.0,))
    assert both.free.tolist() == sorted([vox(36.0), vox(39.0)])
    # an offset beyond the surface's depth gives no sample; sky rays get none (no surface)
    assert pseudo_occupancy(depth * 0.02, K, c2e, None, vol_range=VOL, free_stride=1,
                            free_fractions=(), free_offsets=(1.0,)).free.numel() == 0
    sky = torch.full((1, 16, 32), 0.0)
    sky[0, 8, 16] = 51.2
    assert pseudo_occupancy(sky, K, c2e, None, vol_range=VOL, free_stride=1, free_fractions=(),
                            free_offsets=(1.0,)).free.numel() == 0
    with pytest.raises(Exception, match="free_offsets"):
        pseudo_occupancy(depth, K, c2e, None, vol_range=VOL, free_offsets=(0.0,))


def test_merge_adds_counts_and_occupied_is_never_free():
    K, c2e = forward_camera()
    d1 = torch.zeros(1, 16, 32)
    d1[0, 8, 16] = 10.0
    d2 = torch.zeros(1, 16, 32)
    d2[0, 8, 16] = 10.0
    d2[0, 8, 17] = 20.0  # its ray passes in front of ... and its free samples
    f = torch.ones(1, 3, 2, 4)
    a = pseudo_occupancy(d1, K, c2e, None, f, vol_range=VOL, free_stride=1)
    b = pseudo_occupancy(d2, K, c2e, None, 2 * f, vol_range=VOL, free_stride=1)
    m = merge_pseudo_occupancy([a, b])
    i = m.occupied.tolist().index(a.occupied[0].item())
    assert m.counts[i] == 2 and torch.allclose(m.features[i], torch.full((3,), 1.5))
    assert not torch.isin(m.free, m.occupied).any()


def one_gaussian(mu, sigma=0.5, opacity=0.8, C=4):
    means = torch.tensor([[mu]], dtype=torch.float64, requires_grad=True)
    cov = (sigma ** 2 * torch.eye(3, dtype=torch.float64))[None, None].requires_grad_(True)
    op = torch.tensor([[opacity]], dtype=torch.float64, requires_grad=True)
    feats = torch.zeros(1, 1, C, dtype=torch.float64)
    feats[0, 0, 0] = 1.0
    return means, cov, op, feats.requires_grad_(True)


def target_at(points, free_points=(), features=None, vol=VOL):
    from gausstr.lifting import PseudoOccupancy

    lo = torch.tensor(vol[:3], dtype=torch.float64)
    ids = lambda pts: torch.unique(torch.tensor(  # noqa: E731
        [flat(torch.floor((torch.tensor(p, dtype=torch.float64) - lo) / 0.4).long().tolist())
         for p in pts], dtype=torch.int64))
    occ = ids(points)
    return PseudoOccupancy(occ, torch.ones(occ.numel()), features,
                           ids(free_points) if free_points else occ.new_zeros(0), (200, 200, 16))


def test_3d_loss_gradient_pulls_a_gaussian_towards_the_lifted_voxels():
    mu = [10.0, 0.0, 1.1]
    target = [10.8, 0.0, 1.1]  # 0.8 m ahead in x, inside the Gaussian's 3-sigma box
    means, cov, op, feats = one_gaussian(mu)
    density, _ = voxelize(means, cov, op, None, vol_range=VOL)
    occ, _ = lifted_terms(density[0], None, target_at([target]))
    occ.backward()
    step = -means.grad[0, 0]  # the descent direction: straight at the lifted voxel's centre
    lo = torch.tensor(VOL[:3], dtype=torch.float64)
    centre = lo + (torch.floor((torch.tensor(target, dtype=torch.float64) - lo) / 0.4) + 0.5) * 0.4
    towards = centre - torch.tensor(mu, dtype=torch.float64)
    assert torch.nn.functional.cosine_similarity(step, towards, dim=0) > 1 - 1e-9
    assert op.grad[0, 0] < 0  # more opacity: more occupied there
    # free space where the Gaussian sits: the loss lowers its opacity and pushes it away
    means, cov, op, feats = one_gaussian(mu)
    density, _ = voxelize(means, cov, op, None, vol_range=VOL)
    free_target = target_at([[30.0, 0.0, 1.1]], free_points=[mu])  # occupied far away
    occ, _ = lifted_terms(density[0], None, free_target)
    occ.backward()
    assert op.grad[0, 0] > 0  # descent lowers its opacity


def test_3d_feature_term_turns_the_gaussian_feature_towards_the_lifted_one():
    means, cov, op, feats = one_gaussian([10.0, 0.0, 1.1])
    density, vf = voxelize(means, cov, op, feats, vol_range=VOL)
    tf = torch.tensor([[0.0, 1.0, 0.0, 0.0]])
    _, feat = lifted_terms(density[0], vf[0], target_at([[10.0, 0.0, 1.1]], features=tf))
    assert abs(feat.item() - 1.0) < 1e-6  # orthogonal features: 1 - cos = 1
    feat.backward()
    assert feats.grad[0, 0, 1] < 0  # descent increases the target's component
    # a basis maps the target features first (here: swaps channels 0 and 1 -> aligned)
    P = torch.eye(4)[[1, 0, 2, 3]]
    _, feat2 = lifted_terms(density[0].detach(), vf[0].detach(),
                            target_at([[10.0, 0.0, 1.1]], features=tf), basis=P)
    assert feat2.item() < 1e-6


def test_switches_are_off_in_the_paper_presets():
    for name in ("gausstr_talk2dino", "gausstr_featup"):
        cfg = load_config(name)
        t = cfg.train.extensions
        assert t.lifted_loss_weight == 0 and t.temporal_weight == 0 and not t.lifted_adjacent
        assert t.lifted_free_offsets == []
        inf = cfg.inference
        assert cfg.model.extensions.feature_lift is False and inf.draws == 1
        assert inf.depth_refine == 1 and inf.scale == 1 and inf.depth_sample == "bilinear"


# ------------------------------------------------------------------ temporal rendering


def _pose(yaw, x, y):
    T = torch.eye(4)
    T[:2, :2] = torch.tensor([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
    T[0, 3], T[1, 3] = x, y
    return T


def _tiny_cfg(*extra):
    return load_config("demo", ["model.feature_dim=8", "model.patch_size=4", "model.pca_dim=0",
                                "model.num_queries=4", "model.num_layers=1", "model.embed_dim=16",
                                "model.neck_channels=16", "model.ffn_dim=32", *extra])


def _tiny_model(*extra):
    from gausstr.model import build_model

    return build_model(_tiny_cfg(*extra))


def test_temporal_rendering_of_a_static_scene_equals_rendering_in_that_pose():
    from gausstr.data.batch import Batch
    from gausstr.geometry import transform_points
    from gausstr.model.gaussians import Gaussians
    from gausstr.model.temporal import adjacent_batch, repeat_gaussians

    g = torch.Generator().manual_seed(0)
    # a static world: Gaussians 5-15 m around, in global coordinates
    N = 30
    world = torch.randn(N, 3, generator=g) * 4 + torch.tensor([12.0, 0, 1])
    quats = torch.nn.functional.normalize(torch.randn(N, 4, generator=g), dim=-1)
    scales = 0.3 + 0.4 * torch.rand(N, 3, generator=g)
    from gausstr.geometry import quat_to_rotmat

    R = quat_to_rotmat(quats)
    cov = R @ torch.diag_embed(scales ** 2) @ R.transpose(-1, -2)
    ops = 0.5 + 0.4 * torch.rand(N, generator=g)
    feats = torch.randn(N, 8, generator=g)
    E_key, E_adj = _pose(0.1, 3.0, 1.0), _pose(0.25, 7.0, 2.0)  # ego -> global
    K, c2e = forward_camera(f=20.0, W=24, H=16)
    K, c2e = K.float()[None], c2e.float()[None]  # [1, V=1, 4, 4]

    def gaussians_in(E):
        Ei = torch.linalg.inv(E)
        return Gaussians(means=transform_points(Ei, world)[None], quats=quats[None],
                         scales=scales[None], covariances=(Ei[:3, :3] @ cov @ Ei[:3, :3].T)[None],
                         opacities=ops[None], features=feats[None])

    cam2key = torch.linalg.inv(E_key) @ E_adj @ c2e[0, 0]
    depth = torch.ones(1, 1, 16, 24)
    adj = {"valid": torch.tensor([False, True]), "cam2key": torch.stack([c2e[0], cam2key[None]]),
           "cam2img": K.expand(2, 1, 4, 4), "img_aug_mat": torch.eye(4).expand(2, 1, 4, 4),
           "depth": depth.expand(2, 1, 16, 24), "features": None}
    batch = Batch(cam2img=K, cam2ego=c2e, img_aug_mat=torch.eye(4)[None, None], depth=depth,
                  meta=[{"adjacent": adj}])
    ab, slots = adjacent_batch(batch, 0)
    assert slots.tolist() == [1] and ab.batch_size == 1
    model = _tiny_model()
    g_key = gaussians_in(E_key)
    via_key = render_gaussians(ab, repeat_gaussians(g_key, 0, 1), model.cfg.render)
    direct_batch = Batch(cam2img=K, cam2ego=c2e, img_aug_mat=torch.eye(4)[None, None], depth=depth)
    direct = render_gaussians(direct_batch, gaussians_in(E_adj), model.cfg.render)
    assert direct.alpha.max() > 0.1  # the camera sees the Gaussians
    for a, b in ((via_key.alpha, direct.alpha), (via_key.depth, direct.depth),
                 (via_key.features, direct.features)):
        assert torch.allclose(a, b, atol=2e-4, rtol=1e-4)


def test_temporal_loss_with_the_key_frame_as_neighbour_equals_the_key_frame_loss():
    from gausstr.data.batch import Batch
    from gausstr.model import build_model
    from gausstr.model import losses as L
    from gausstr.model.temporal import temporal_losses

    cfg = _tiny_cfg("train.extensions.temporal_weight=0.5")
    model, criterion = build_model(cfg), Criterion(cfg)
    K, c2e = forward_camera(f=20.0, W=24, H=16)
    K, c2e = K.float()[None], c2e.float()[None]
    g = torch.Generator().manual_seed(1)
    depth = 5 + 10 * torch.rand(1, 1, 16, 24, generator=g)
    fmap = torch.randn(1, 1, 8, 4, 6, generator=g)
    adj = {"valid": torch.tensor([True]), "cam2key": c2e, "cam2img": K,
           "img_aug_mat": torch.eye(4)[None, None], "depth": depth, "features": fmap}
    batch = Batch(cam2img=K, cam2ego=c2e, img_aug_mat=torch.eye(4)[None, None], depth=depth,
                  features=fmap, meta=[{"adjacent": adj}])
    torch.manual_seed(0)
    gs = model.gaussians(batch)[0]
    t = temporal_losses(criterion.render, cfg.model, cfg.train.extensions.temporal_weight,
                        batch, gs, gs.features, None, 0)
    out = render_gaussians(batch, gs, model.cfg.render)
    m = model.cfg
    feat = L.feature_loss(out.features.flatten(0, 1),
                          L.upsample_features(fmap.flatten(0, 1), (16, 24)), m.feat_loss_weight)
    dep = L.depth_loss(out.depth.flatten(0, 1), depth.flatten(0, 1), m.depth_max,
                       m.depth_loss_weight, m.l1_loss_weight)
    assert torch.allclose(t["tfeat_0"], 0.5 * feat, atol=1e-5)
    assert torch.allclose(t["tdepth_0"], 0.5 * dep, atol=1e-5)


# ------------------------------------------------------------------ through the dataset


def test_dataset_links_scenes_and_the_model_trains_with_both_switches(tmp_path):
    from gausstr.data.dataset import OccDataset, collate
    from gausstr.model import build_model
    from tests.test_engine import tiny_overrides, write_plane_world

    root = write_plane_world(tmp_path)
    cfg = load_config("demo", tiny_overrides(root) + [
        "data.extensions.adjacent=[-1, 1]", "data.extensions.adjacent_maps=true",
        "train.extensions.lifted_loss_weight=1.0", "train.extensions.lifted_adjacent=true",
        "train.extensions.temporal_weight=0.5"])
    ds = OccDataset(cfg, "train", train=True)
    item = ds[0]  # scene-a frame 0: no previous frame, the next one is scene-a-1
    adj = item["meta"]["adjacent"]
    assert adj["tokens"] == ["scene-a-0", "scene-a-1"] and adj["valid"].tolist() == [False, True]
    assert adj["depth"].shape == (2, 6, *item["depth"].shape[-2:])
    assert adj["features"].shape == (2, *item["features"].shape)
    batch = collate([item])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    losses = Criterion(cfg)(model(batch), batch)
    assert {"lift_occ_0", "lift_feat_0", "tfeat_0", "tdepth_0"} <= set(losses)
    total = sum(losses.values())
    total.backward()
    assert torch.isfinite(total)
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(x).all() for x in grads)
    # the paper's losses are unchanged by the switches
    cfg0 = load_config("demo", tiny_overrides(root) + ["train.extensions.lifted_loss_weight=0"])
    torch.manual_seed(0)
    model0 = build_model(cfg0).train()
    torch.manual_seed(0)
    batch0 = collate([OccDataset(cfg0, "train", train=True)[0]])
    base = Criterion(cfg0)(model0(batch0), batch0)
    assert set(base) == {"feat_0", "depth_0"}


# ------------------------------------------------------------------ query hit rates


def test_box_distance_and_hit_rate():
    from gausstr.query_hits import box_distance, hit_rate

    boxes = (torch.tensor([[10.0, 0.0, 1.0]], dtype=torch.float64),
             torch.tensor([[1.0, 0.5, 0.5]], dtype=torch.float64),
             torch.tensor([math.pi / 2], dtype=torch.float64))  # turned: 0.5 m along x, 1 m along y
    pts = torch.tensor([[10.0, 0.0, 1.0], [10.0, 1.9, 1.0], [11.5, 0.0, 1.0]], dtype=torch.float64)
    d = box_distance(pts, *boxes)[:, 0]
    assert torch.allclose(d, torch.tensor([0.0, 0.9, 1.0], dtype=torch.float64))
    act = torch.zeros(200, 200, 16)
    act[125, 100, 5] = 0.9  # voxel centre (10.2, 0.2, 1.2): inside the box
    act[150, 150, 5] = 0.8  # 20 m away
    rate = hit_rate(act, boxes, (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), 0.4, top=4)
    assert rate == 0.25  # 1 hit of the top 4; the 2 voxels at activation 0 are misses


def test_hit_rate_top_voxels_break_ties_by_id():
    """The top voxels are those of a full stable sort by (-activation, id), ties at the
    cut included: checked against that sort on coarse (tie-heavy) activations."""
    from gausstr.query_hits import _centres, box_distance, hit_rate

    vr, vs, top = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4), 0.4, 100
    g = torch.Generator().manual_seed(0)
    # one box near the lowest voxel ids (x = 0, small y), which win the ties
    boxes = (torch.tensor([[-39.8, -37.0, 1.0], [0.0, 0.0, 1.0]], dtype=torch.float64),
             torch.tensor([[0.3, 1.5, 3.0], [20.0, 8.0, 2.0]], dtype=torch.float64),
             torch.tensor([0.0, 0.3], dtype=torch.float64))
    rates = []
    for levels in (3, 7, 1000):
        act = torch.randint(0, levels, (200, 200, 16), generator=g).float() / levels
        a = act.reshape(-1).double()
        order = torch.argsort(-a, stable=True)[:top]  # the reference: sort everything
        ok = order[a[order] > 1e-6]
        d = box_distance(_centres(ok, vr, vs, (200, 200, 16)), *boxes).min(1).values
        rates.append(hit_rate(act, boxes, vr, vs, top))
        assert rates[-1] == float((d <= 1.0).sum()) / top
    assert 0 < rates[0] < 1 and 0 < rates[1] < 1  # the tie-heavy cases are not trivial


def test_query_hit_rates_run_without_autograd(monkeypatch):
    # 32 draws of Gaussians kept in an autograd graph took the demo's peak RSS to 4 GB
    import gausstr.vocab
    from gausstr.query_hits import query_hit_rates

    seen = []

    def probe(path):
        seen.append(torch.is_grad_enabled())
        raise GausstrError("probe")

    monkeypatch.setattr(gausstr.vocab, "load_prototypes", probe)
    with pytest.raises(GausstrError, match="probe"):
        query_hit_rates(load_config("demo"), ["car"])
    assert seen == [False]


def test_query_hit_rates_read_the_frames_and_name_unknown_prompts(tmp_path, monkeypatch):
    import json

    import gausstr.vocab
    from gausstr.query_hits import _generator_frames, query_hit_rates

    (tmp_path / "index.json").write_text(json.dumps({"generator": {"seed": 0, "frames": 3}}))
    assert _generator_frames(tmp_path) == 3
    with pytest.raises(GausstrError, match="generator.frames"):
        _generator_frames(tmp_path / "nowhere")
    monkeypatch.setattr(gausstr.vocab, "load_prototypes",
                        lambda path: (torch.zeros(2, 4), ["car", "traffic light"]))
    cfg = load_config("demo", [f"data.index={tmp_path}"])
    with pytest.raises(GausstrError, match="'fire hydrant'.*query one of"):
        query_hit_rates(cfg, ["Car", "fire hydrant"])


def test_prompt_boxes_take_the_dataset_seed_from_the_scene_name():
    # a model trained with another seed on the same data must be scored against the data's
    # boxes: the seed comes from the scene name, not from the config
    from gausstr.data.synth.world import PROMPT_INDEX, generate_scene
    from gausstr.query_hits import prompt_boxes

    E = np.eye(4)
    E[:3, 3] = [5.0, -2.0, 0.0]  # ego 5 m along x, -2 m along y of the world
    for seed in (0, 3):
        scene = generate_scene(seed, 1, 2)
        sel = scene.prompt == PROMPT_INDEX["fire hydrant"]
        c, half, yaw = prompt_boxes(f"scene-{seed}-1", E, "fire hydrant", 2)
        expect = scene.centre[sel] - np.array([5.0, -2.0, 0.0])
        assert c.shape == (int(sel.sum()), 3) and np.allclose(c.numpy(), expect)
        assert np.allclose(half.numpy(), scene.half[sel]) and np.allclose(yaw.numpy(), scene.yaw[sel])
    with pytest.raises(GausstrError, match="scene-<seed>-<index>"):
        prompt_boxes("my-scene", E, "fire hydrant", 2)


def test_prompt_frames_pick_the_frame_with_the_most_voxels_near_the_object(monkeypatch):
    # the query pictures are drawn on the frame that shows the most of the prompt's objects:
    # counted from the ground truth and the world's boxes only (no model involved)
    import gausstr.data.loader
    import gausstr.query_hits as QH

    cfg = load_config("demo", ["vocab.vol_range=[-2,-2,-1,2,2,0.6]"])  # 10 x 10 x 4 voxels

    def grid(cells, masked=()):
        occ = torch.full((10, 10, 4), 17, dtype=torch.uint8)
        mask = torch.ones(10, 10, 4, dtype=torch.bool)
        for c in cells:
            occ[c] = 15
        for c in masked:
            occ[c], mask[c] = 15, False
        return {"occ": occ, "mask_camera": mask, "meta": {"scene_name": "scene-0-0",
                                                          "ego2global": np.eye(4)}}
    # a 0.2 m cube at the centre of voxel (5, 5, 2) = (0.2, 0.2, 0.0) m: within 1 m lie the
    # voxels whose centres are at most 1 m from the cube (e.g. (7, 5, 2): 0.8 - 0.1 = 0.7 m),
    # not (9, 5, 2) (1.6 - 0.1 = 1.5 m)
    items = [grid([(9, 5, 2), (0, 0, 0)]),                        # nothing near: 0
             grid([(5, 5, 2), (7, 5, 2)], masked=[(6, 5, 2)]),   # 2 (the masked one not counted)
             grid([(5, 5, 2), (6, 5, 2), (4, 5, 2)]),            # 3
             grid([(5, 5, 2), (5, 6, 2), (5, 4, 2)])]            # 3 again: the earlier wins
    monkeypatch.setattr(gausstr.data.loader, "open_dataset", lambda cfg, split, train: items)
    box = (torch.tensor([[0.2, 0.2, 0.0]], dtype=torch.float64),
           torch.full((1, 3), 0.1, dtype=torch.float64), torch.zeros(1, dtype=torch.float64))
    none = tuple(torch.zeros((0,) + t.shape[1:], dtype=torch.float64) for t in box)
    monkeypatch.setattr(QH, "prompt_boxes",
                        lambda scene, ego, prompt, frames: box if prompt == "car" else none)
    assert QH.prompt_frames(cfg, ["car", "fire hydrant"], frames_per_scene=1) == {
        "car": 2, "fire hydrant": None}
    # by hand: the count of frame 1 is 2
    near = QH._near(items[1]["occ"], items[1]["mask_camera"], box, (-2, -2, -1, 2, 2, 0.6), 0.4,
                    1.0)
    assert int(near.sum()) == 2
    # without ground truth: one message naming the split and the way out
    monkeypatch.setattr(gausstr.data.loader, "open_dataset",
                        lambda cfg, split, train: [{"meta": items[0]["meta"]}])
    with pytest.raises(GausstrError, match="ground truth.*'val'.*gausstr synth"):
        QH.prompt_frames(cfg, ["car"], frames_per_scene=1)


def test_query_verdict_reads_the_fixed_threshold():
    from gausstr.viz.pictures import QUERY_FOUND, query_verdict

    assert QUERY_FOUND == 0.5
    assert query_verdict(torch.full((6, 4, 4), 1e-6), torch.zeros(5, 5)).startswith("not found")
    assert query_verdict(torch.zeros(6, 4, 4), torch.full((5, 5), 0.7)) == "found (max p = 0.70)"


# ------------------------------------------------------------------ feature lift


def _bilinear_by_hand(fmap, x, y):
    """``align_corners=False`` bilinear sample of one ``[C, h, w]`` map (float64, zeros outside)
    at normalised ``(x, y)``: pixel ``i``'s centre is at ``(i + 0.5) / w``."""
    C, h, w = fmap.shape
    u, v = x * w - 0.5, y * h - 0.5
    i0, j0 = math.floor(u), math.floor(v)
    out = torch.zeros(C, dtype=torch.float64)
    for j, wy in ((j0, 1 - (v - j0)), (j0 + 1, v - j0)):
        for i, wx in ((i0, 1 - (u - i0)), (i0 + 1, u - i0)):
            if 0 <= i < w and 0 <= j < h:
                out += wx * wy * fmap[:, j, i].double()
    return out


def _head_inputs(B=1, V=2, Q=5, E=8, H=16, W=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    hidden = torch.randn(B, V, Q, E, generator=g)
    pts = torch.rand(B, V, Q, 2, generator=g) * 1.1 - 0.05  # a few just outside the image
    depth = 5 + 10 * torch.rand(B, V, H, W, generator=g)
    K = torch.eye(4).expand(B, V, 4, 4).clone()
    K[..., 0, 0] = K[..., 1, 1] = 30.0
    K[..., 0, 2], K[..., 1, 2] = W / 2, H / 2
    T = torch.eye(4).expand(B, V, 4, 4).clone()
    fmap = torch.randn(B * V, 3, 4, 6, generator=g)  # patch 4
    return hidden, pts, depth, K, T, fmap, (H, W)


def test_sample_features_is_the_hand_bilinear_sample():
    from gausstr.model.head import sample_features

    *_, fmap, _ = _head_inputs()
    pts = torch.tensor([[[0.5, 0.5], [0.0, 0.0], [1 / 12, 1 / 8], [0.93, 0.31], [1.2, 0.5]],
                        [[0.27, 0.81], [0.99, 0.99], [0.5, 0.125], [0.04, 0.6], [0.6, -0.1]]])
    got = sample_features(fmap, pts)
    assert got.shape == (2, 5, 3)
    for n in range(2):
        for q in range(5):
            x, y = pts[n, q].double().tolist()
            assert torch.allclose(got[n, q].double(), _bilinear_by_hand(fmap[n], x, y),
                                  atol=1e-6), (n, q)
    # (1/12, 1/8) is the centre of cell (0, 0): exactly that cell's feature
    assert torch.allclose(got[0, 2], fmap[0, :, 0, 0], atol=1e-6)


def test_feature_lift_gaussian_feature_is_the_sample_at_its_point_plus_the_gated_head():
    from gausstr.model.head import GaussianHead

    hidden, pts, depth, K, T, fmap, size = _head_inputs()
    B, V, Q, E = hidden.shape
    head = GaussianHead(embed_dim=E, feature_dim=3, scale_factor=1.0, feature_lift=True)
    assert head.lift_gate.item() == 0.0  # the residual starts closed
    g0, points = head(hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, size,
                      feature_map=fmap)
    feats = g0.features.view(B, V, Q, 3)
    for v in range(V):
        for q in range(Q):
            x, y = points[0, v, q].double().tolist()
            assert torch.allclose(feats[0, v, q].double(), _bilinear_by_hand(fmap[v], x, y),
                                  atol=1e-6)
    # an open gate adds gate * feature_head(hidden), the MLP by its weights in float64
    with torch.no_grad():
        head.lift_gate.fill_(0.5)
    g1, _ = head(hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, size, feature_map=fmap)
    l0, l1 = head.feature_head.layers
    mlp = (torch.relu(hidden.double() @ l0.weight.double().T + l0.bias.double())
           @ l1.weight.double().T + l1.bias.double())
    assert torch.allclose(g1.features.view(B, V, Q, 3).double(), feats.double() + 0.5 * mlp,
                          atol=1e-5)
    # geometry is untouched by the switch
    plain = GaussianHead(embed_dim=E, feature_dim=3, scale_factor=1.0)
    plain.load_state_dict({k: v for k, v in head.state_dict().items() if k != "lift_gate"})
    gp, _ = plain(hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, size)
    for name in ("means", "scales", "opacities", "covariances"):
        assert torch.equal(getattr(gp, name), getattr(g1, name))
    with pytest.raises(ValueError, match="feature map"):
        head(hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, size)


def test_feature_lift_off_is_the_paper_head_and_layout():
    from gausstr.model.head import GaussianHead

    hidden, pts, depth, K, T, fmap, size = _head_inputs()
    B, V, Q, E = hidden.shape
    head = GaussianHead(embed_dim=E, feature_dim=3, scale_factor=1.0)
    assert not hasattr(head, "lift_gate")
    a, _ = head(hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, size)
    b, _ = head(hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, size, feature_map=fmap)
    assert torch.equal(a.features, b.features)
    assert torch.equal(a.features, head.feature_head(hidden).float().reshape(B, V * Q, 3))
    on = _tiny_model("model.extensions.feature_lift=true")
    off = _tiny_model("model.extensions.feature_lift=false")
    extra = set(on.state_dict()) - set(off.state_dict())
    assert extra == {"gauss_heads.0.lift_gate"} and set(off.state_dict()) <= set(on.state_dict())
    # the authors' layout has no lift: exporting a lifted model is refused, naming the switch
    from gausstr.convert import to_official
    from gausstr.errors import GausstrError

    with pytest.raises(GausstrError, match=r"model\.extensions\.feature_lift"):
        to_official(on, prototypes=torch.randn(3, 8))


def test_feature_lift_trains_gate_then_head_and_travels_in_checkpoints(tmp_path):
    from gausstr.data.dataset import OccDataset, collate
    from gausstr.model import build_model
    from gausstr.model.checkpoint import load_checkpoint, save_checkpoint
    from tests.test_engine import tiny_overrides, write_plane_world

    root = write_plane_world(tmp_path)
    cfg = load_config("demo", tiny_overrides(root) + ["model.extensions.feature_lift=true"])
    batch = collate([OccDataset(cfg, "train", train=True)[0]])
    torch.manual_seed(0)
    model, criterion = build_model(cfg).train(), Criterion(cfg)
    head = model.gauss_heads[-1]
    sum(criterion(model(batch), batch).values()).backward()
    # a closed gate: the gate learns, the feature head waits for it
    assert head.lift_gate.grad is not None and head.lift_gate.grad.abs() > 0
    with torch.no_grad():
        head.lift_gate.fill_(0.1)
    model.zero_grad()
    sum(criterion(model(batch), batch).values()).backward()
    fh = [p.grad for p in head.feature_head.parameters()]
    assert all(x is not None and torch.isfinite(x).all() for x in fh)
    assert any(x.abs().max() > 0 for x in fh)
    save_checkpoint(tmp_path / "m.pt", model, cfg)
    m2, cfg2 = load_checkpoint(tmp_path / "m.pt")[:2]
    assert m2.cfg.extensions.feature_lift is True and cfg2.model.extensions.feature_lift is True
    assert m2.gauss_heads[-1].lift_gate.item() == pytest.approx(0.1)
    # inference goes through the lift too: the same ref points give the same Gaussians
    model.eval()
    m2.eval()
    B, V, Q = 1, batch.num_views, cfg.model.num_queries
    ref = torch.rand(B, V, Q, 2, generator=torch.Generator().manual_seed(1))
    ga = model.gaussians(batch, ref, last_only=True)[-1]
    gb = m2.gaussians(batch, ref, last_only=True)[-1]
    assert torch.equal(ga.features, gb.features)


# ------------------------------------------------------------------ expected depth


def test_expected_depth_divides_by_alpha_on_valid_pixels_only():
    from gausstr.model.losses import expected_depth

    acc = torch.tensor([[[2.0, 3.0, 0.01, 0.2]]])
    alpha = torch.tensor([[[0.5, 1.0, 0.001, 0.01]]])
    depth = torch.tensor([[[4.0, 3.0, 100.0, 8.0]]])  # the third pixel is sky (>= 51.2 m)
    out = expected_depth(acc, alpha, depth, depth_max=51.2, min_alpha=0.05)
    # 2 / 0.5 = 4; 3 / 1 = 3; sky keeps the accumulated 0.01; alpha 0.01 is floored at 0.05
    assert torch.allclose(out, torch.tensor([[[4.0, 3.0, 0.01, 4.0]]]))


def test_expected_depth_of_a_half_transparent_gaussian_is_its_depth():
    """One Gaussian of opacity 0.5 straight ahead at 10 m: the accumulated depth at its centre
    is alpha x 10 with alpha <= 0.5 (a loss against a 10 m target then pushes the Gaussian
    behind the surface, as the learned dd does), the expected depth 10."""
    from gausstr.model.losses import expected_depth
    from gausstr.render import rasterize

    K = torch.eye(4)
    K[0, 0] = K[1, 1] = 20.0
    K[0, 2], K[1, 2] = 8.0, 8.0
    T = torch.eye(4)
    out = rasterize(torch.tensor([[[0.0, 0.0, 10.0]]]), torch.tensor([[[1.0, 0, 0, 0]]]),
                    torch.full((1, 1, 3), 0.5), torch.tensor([[0.5]]), torch.ones(1, 1, 1),
                    K[None, None], T[None, None], image_size=(16, 16), backend="torch")
    acc, alpha = out.depth[0, :, 8, 8], out.alpha[0, :, 8, 8]
    # below 1 (at most the opacity): the accumulated depth is alpha x 10 m, not 10 m
    assert 0.3 < alpha.item() <= 0.5 and abs(acc.item() - 10.0 * alpha.item()) < 1e-4
    e = expected_depth(acc.view(1, 1, 1), alpha.view(1, 1, 1), torch.full((1, 1, 1), 10.0))
    assert abs(e.item() - 10.0) < 1e-4


def test_depth_render_switch_is_checked_and_off_in_the_paper_presets():
    from gausstr.testing import synthetic_batch

    for name in ("gausstr_talk2dino", "gausstr_featup"):
        assert load_config(name).train.extensions.depth_render == "accumulated"
    # checked when the config loads, naming the key
    with pytest.raises(ConfigError, match=r"train\.extensions\.depth_render"):
        _tiny_cfg("train.extensions.depth_render=mean")
    no_3d = "train.extensions.lifted_loss_weight=0"
    cfg = _tiny_cfg("train.extensions.depth_render=expected", no_3d)
    assert cfg.train.extensions.depth_render == "expected"
    # the criterion reads it: the expected depth's alpha term is a loss of its own
    batch = synthetic_batch(cfg, num_views=2, image_size=(16, 24))
    torch.manual_seed(0)
    model = _tiny_model(no_3d)
    losses = Criterion(cfg)(model(batch), batch)
    assert set(losses) == {"feat_0", "depth_0", "alpha_0"}
    assert all(torch.isfinite(v) for v in losses.values())
    assert set(Criterion(_tiny_cfg(no_3d))(model(batch), batch)) == {"feat_0", "depth_0"}
