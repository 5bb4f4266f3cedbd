"""RayIoU (gausstr.metrics.ray_iou): the voxel walk against a brute-force marcher, hand-made
grids, the metric's extremes, SparseOcc's origin rule and `gausstr eval --ray-iou` end to end."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from gausstr.classes import FREE, OCC3D_RANGE
from gausstr.errors import GausstrError
from gausstr.metrics import RayIoU
from gausstr.metrics.ray_iou import (
    lidar_pitches,
    lidar_rays,
    ray_origins,
    select_origins,
    split_ray_origins,
    traverse,
)

VS = 0.4


pytestmark = pytest.mark.usefixtures("single_thread")


def march(grid, lo, o, d, h):
    """Brute force, float64: sample o + t d at t = 0, h, 2h, ... (t < t_max); returns per ray
    (label, voxel, distance where the samples leave the reported voxel, grazing flag).
    Grazing: some sample before the answer lies within 2h of two voxel faces at once."""
    X, Y, Z = grid.shape
    size = np.array([X, Y, Z])
    t = np.arange(0, (X + Y + Z) * VS * 1.01, h)
    out = []
    for oi, di in zip(o, d):
        p = (oi[None] + t[:, None] * di[None] - lo) / VS
        v = np.floor(p).astype(int)
        inside = ((v >= 0) & (v < size)).all(1)
        first_out = np.argmax(~inside) if (~inside).any() else len(t)
        v, p = v[:first_out], p[:first_out]
        labs = grid[v[:, 0], v[:, 1], v[:, 2]]
        occ = np.nonzero(labs != FREE)[0]
        k = occ[0] if len(occ) else len(v) - 1
        same = (v[k:] == v[k]).all(1)
        last = k + (np.argmin(same) if not same.all() else len(same)) - 1
        frac = np.abs(p[:last + 2] - np.round(p[:last + 2]))
        graze = ((frac < 2 * h / VS).sum(1) >= 2).any()
        out.append((int(labs[k]), v[k], t[min(last + 1, len(t) - 1)], graze))
    return out


def random_dirs(n, gen):
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    return d / d.norm(dim=1, keepdim=True)


def test_traversal_matches_a_brute_force_marcher_on_random_grids():
    gen = torch.Generator().manual_seed(0)
    h = 0.002
    checked = 0
    for trial, (shape, p_occ) in enumerate([((9, 8, 6), 0.08), ((12, 5, 7), 0.03),
                                            ((6, 6, 6), 0.0)]):
        grid = torch.full(shape, FREE, dtype=torch.uint8)
        occ = torch.rand(shape, generator=gen) < p_occ
        grid[occ] = torch.randint(0, FREE, shape, generator=gen, dtype=torch.uint8)[occ]
        lo = np.array([-1.0, 2.0, -0.6])
        hi = lo + np.array(shape) * VS
        vr = tuple(lo) + tuple(hi)
        origins = torch.tensor(lo) + torch.rand(3, 3, generator=gen, dtype=torch.float64) * \
            torch.tensor(hi - lo)
        dirs = random_dirs(40, gen)
        dirs[:4] = torch.tensor([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0], [0.6, 0.8, 0]])
        labels, dist, vox = traverse(grid, origins, dirs, vol_range=vr, voxel_size=VS)
        assert labels.shape == (1, 3, 40) and dist.dtype == torch.float64
        g = grid.numpy()
        for oi in range(3):
            ref = march(g, lo, origins[oi:oi + 1].numpy().repeat(40, 0), dirs.numpy(), h)
            for r, (lab, v, dm, graze) in enumerate(ref):
                if graze:
                    continue
                checked += 1
                assert int(labels[0, oi, r]) == lab, (trial, oi, r)
                assert vox[0, oi, r].tolist() == v.tolist(), (trial, oi, r)
                assert abs(float(dist[0, oi, r]) - dm) <= h + 1e-9, (trial, oi, r)
    assert checked > 300  # grazing rays are rare


def kernel_loop(grid, o_vox, d):
    """SparseOcc's per-ray loop (its CUDA kernel's logic, in voxel units, float64, one ray):
    returns (voxel, exit distance in voxels) of the first occupied voxel, else the last one."""
    X, Y, Z = grid.shape
    v = [int(math.floor(c)) for c in o_vox]
    st = [1 if c >= 0 else -1 for c in d]
    tm = [((v[i] + (st[i] > 0)) - o_vox[i]) / d[i] if d[i] != 0 else math.inf for i in range(3)]
    td = [st[i] / d[i] if d[i] != 0 else math.inf for i in range(3)]
    path, dist, was_inside = [], [], False
    for _ in range(1001):
        inside = 0 <= v[0] < X and 0 <= v[1] < Y and 0 <= v[2] < Z
        if inside:
            was_inside = True
            path.append(tuple(v))
        elif was_inside:
            break
        if tm[0] < tm[1]:
            ax = 0 if tm[0] < tm[2] else 2
        else:
            ax = 1 if tm[1] < tm[2] else 2
        t = tm[ax]
        v[ax] += st[ax]
        tm[ax] += td[ax]
        if inside:
            dist.append(t)
    for p, t in zip(path, dist):
        if grid[p] != FREE:
            return p, t
    return path[-1], dist[-1]


def test_traversal_matches_sparseocc_kernel_loop_on_the_lidar_pattern():
    gen = torch.Generator().manual_seed(5)
    grid = torch.full((200, 200, 16), FREE, dtype=torch.uint8)
    occ = torch.rand(grid.shape, generator=gen) < 0.004
    grid[occ] = 4
    grid[:, :, 0] = 11
    dirs = lidar_rays()[torch.randperm(len(lidar_rays()), generator=gen)[:150]]
    o = torch.tensor([[3.17, -1.93, 1.84]], dtype=torch.float64)
    lab, dist, vox = traverse(grid, o, dirs)
    g = grid.numpy()
    o_vox = ((o[0] - torch.tensor(OCC3D_RANGE[:3], dtype=torch.float64)) / VS).tolist()
    for r in range(len(dirs)):
        p, t = kernel_loop(g, o_vox, dirs[r].tolist())
        assert tuple(vox[0, 0, r].tolist()) == p and int(lab[0, 0, r]) == g[p]
        assert abs(float(dist[0, 0, r]) - t * VS) < 1e-9


def test_several_grids_share_the_rays():
    gen = torch.Generator().manual_seed(1)
    grids = torch.full((3, 10, 10, 5), FREE, dtype=torch.uint8)
    for g in range(3):
        m = torch.rand(10, 10, 5, generator=gen) < 0.05 * (g + 1)
        grids[g][m] = g
    vr = (0.0, 0.0, 0.0, 4.0, 4.0, 2.0)
    o = torch.tensor([[2.1, 1.9, 1.0], [0.3, 3.3, 0.5]], dtype=torch.float64)
    d = random_dirs(50, gen)
    lab, dist, vox = traverse(grids, o, d, vol_range=vr)
    for g in range(3):
        l1, d1, v1 = traverse(grids[g], o, d, vol_range=vr)
        assert torch.equal(lab[g], l1[0]) and torch.equal(dist[g], d1[0])
        assert torch.equal(vox[g], v1[0])
    # chunking does not change anything
    l2, d2, _ = traverse(grids, o, d, vol_range=vr, chunk=7)
    assert torch.equal(l2, lab) and torch.equal(d2, dist)


def test_hand_made_grids_axis_aligned_and_diagonal():
    grid = torch.full((200, 200, 16), FREE, dtype=torch.uint8)
    grid[:, :, 0] = 11  # floor: z in [-1, -0.6)
    grid[150, :, :] = 15  # wall: x in [20, 20.4)
    o = torch.tensor([[0.2, 0.2, 1.9]], dtype=torch.float64)  # voxel (100, 100, 7)
    d = torch.tensor([[1.0, 0, 0], [0, 0, -1.0], [-1.0, 0, 0], [0, 0, 1.0]])
    lab, dist, vox = traverse(grid, o, d)
    assert lab[0, 0].tolist() == [15, 11, FREE, FREE]
    assert vox[0, 0].tolist() == [[150, 100, 7], [100, 100, 0], [0, 100, 7], [100, 100, 15]]
    # the distance where the ray LEAVES the hit voxel (far face), or leaves the grid
    assert np.allclose(dist[0, 0].numpy(), [20.4 - 0.2, 1.9 + 1.0, 40.2, 5.4 - 1.9])

    # diagonal through voxel corners from a voxel centre: ties step z, then y, then x
    g = torch.full((8, 8, 8), FREE, dtype=torch.uint8)
    g[3, 3, 3] = 4
    vr = (0.0, 0.0, 0.0, 3.2, 3.2, 3.2)
    o = torch.tensor([[0.2, 0.2, 0.2]], dtype=torch.float64)  # centre of voxel (0, 0, 0)
    d = torch.tensor([[1.0, 1.0, 1.0]], dtype=torch.float64) / math.sqrt(3)
    lab, dist, vox = traverse(g, o, d, vol_range=vr)
    assert int(lab) == 4 and vox[0, 0, 0].tolist() == [3, 3, 3]
    assert math.isclose(float(dist), 3.5 * math.sqrt(3) * VS, rel_tol=1e-12)
    g[0, 0, 1] = 7  # the voxel the z-first tie rule visits right after the origin's
    lab, dist, _ = traverse(g, o, d, vol_range=vr)
    # (it enters and leaves (0, 0, 1) at the same corner: the exit distance is the corner's)
    assert int(lab) == 7 and math.isclose(float(dist), 0.5 * math.sqrt(3) * VS, rel_tol=1e-12)
    # a planar diagonal (no ties): from (0.1, 0.3) voxel fractions along (2, 1, 0)/sqrt(5)
    g = torch.full((8, 8, 1), FREE, dtype=torch.uint8)
    g[4, 2, 0] = 9
    o = torch.tensor([[0.1 * VS, 0.3 * VS, 0.2]], dtype=torch.float64)
    d = torch.tensor([[2.0, 1.0, 0.0]], dtype=torch.float64) / math.sqrt(5)
    lab, dist, vox = traverse(g, o, d, vol_range=(0.0, 0.0, 0.0, 3.2, 3.2, 0.4))
    # the line y = 0.3 + (x - 0.1) / 2 (voxel units) enters x in [4, 5) at y = 2.25 and leaves
    # the voxel through x = 5 (y = 2.75 < 3)
    assert int(lab) == 9
    assert math.isclose(float(dist), (5 - 0.1) * VS * math.sqrt(5) / 2, rel_tol=1e-12)
    # an origin inside an occupied voxel hits it at once
    lab, dist, _ = traverse(g, torch.tensor([[1.7, 0.9, 0.2]]), d,
                            vol_range=(0.0, 0.0, 0.0, 3.2, 3.2, 0.4))
    assert int(lab) == 9 and float(dist) < VS * math.sqrt(5) / 2 + 1e-9


def test_rays_from_outside_the_grid_enter_or_report_free():
    g = torch.full((5, 5, 5), FREE, dtype=torch.uint8)
    g[2, 2, 2] = 3
    vr = (0.0, 0.0, 0.0, 2.0, 2.0, 2.0)
    o = torch.tensor([[-1.0, 1.0, 1.0]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0, 0], [-1.0, 0, 0]], dtype=torch.float64)
    lab, dist, _ = traverse(g, o, d, vol_range=vr)
    assert lab[0, 0].tolist() == [3, FREE]
    assert math.isclose(float(dist[0, 0, 0]), 2.2) and float(dist[0, 0, 1]) == -1.0


def test_lidar_pattern():
    p = lidar_pitches()
    assert math.isclose(p[0], -math.pi / 4) and math.isclose(p[9], -(math.pi / 2 - math.atan(10)))
    steps = np.diff(p[9:])
    assert np.allclose(steps, p[9] - p[8]) and p[-2] < 0.21 <= p[-1]
    d = lidar_rays()
    assert d.shape == (len(p) * 360, 3) and torch.allclose(d.norm(dim=1), torch.ones(len(d),
                                                                                       dtype=d.dtype))
    # ray i: pitch i // 360, azimuth i % 360 degrees
    i = 5 * 360 + 90
    assert torch.allclose(d[i], torch.tensor([0.0, math.cos(p[5]), math.sin(p[5])],
                                             dtype=d.dtype), atol=1e-12)


def scene_grid():
    g = torch.full((200, 200, 16), FREE, dtype=torch.uint8)
    g[:, :, 0:2] = 11
    g[:, 150:, 2:6] = 13
    g[120:124, 80:90, 2:6] = 4  # a car
    g[40:42, :, :] = 15
    g[:, 20, 2:] = 16
    return g


def test_perfect_prediction_scores_100_and_free_scores_0():
    g = scene_grid()
    o = torch.tensor([[0.98, 0.0, 1.84], [10.0, -5.0, 1.9]])
    m = RayIoU()
    m.update(g, g, o)
    r = m.compute()
    assert r["ray_iou"] == 100 and r["ray_iou@1"] == r["ray_iou@4"] == 100
    assert r["per_class"]["car"]["ray_iou@1"] == 100
    assert math.isnan(r["per_class"]["bus"]["ray_iou@2"])  # neither hit nor predicted
    assert 0 < r["num_rays"] <= 2 * len(lidar_rays()) and r["num_samples"] == 1
    free = RayIoU()
    free.update(torch.full_like(g, FREE)[None], g[None], o[None])
    assert free.compute()["ray_iou"] == 0


def wall_world(x_index, y_half, z_lo, z_hi):
    g = torch.full((200, 200, 16), FREE, dtype=torch.uint8)
    g[x_index:x_index + 2, 100 - y_half:100 + y_half, z_lo:z_hi] = 15
    return g


def test_shifting_a_wall_keeps_ray_iou_at_2_and_4_and_loses_at_1():
    # GT: a wall 10 m ahead (x index 125), 4 m wide, z in [0.6, 4.2); the prediction: the same
    # wall shifted back by 1.2 m or 1.6 m (a 1.5 m shift is not on the 0.4 m grid; these
    # bracket it) and wider / taller, so every ray that hits the GT wall hits the predicted
    # one, shift / (cos pitch cos azimuth) farther on, +- a voxel face (exit distances)
    gt = wall_world(125, 5, 4, 13)
    o = torch.tensor([[0.2, 0.2, 1.84]])
    res = {}
    for shift in (3, 4):
        m = RayIoU()
        m.update(wall_world(125 + shift, 30, 0, 16), gt, o)
        res[shift] = m.compute()
        assert res[shift]["num_rays"] > 300
        assert res[shift]["ray_iou@4"] == 100
    assert res[3]["ray_iou@2"] == 100 and res[3]["ray_iou@1"] < 10
    assert res[4]["ray_iou@2"] > 95 and res[4]["ray_iou@1"] == 0
    assert res[4]["ray_iou"] < res[3]["ray_iou"] < 100
    # the same prediction with the wall in place scores 100 at every threshold
    m2 = RayIoU()
    m2.update(wall_world(125, 30, 0, 16), gt, o)
    assert m2.compute()["ray_iou@1"] == 100


def test_metric_counts_against_a_direct_computation():
    gen = torch.Generator().manual_seed(3)
    gt = scene_grid()
    pred = gt.clone()
    noise = torch.rand(gt.shape, generator=gen) < 0.02
    pred[noise] = torch.randint(0, 18, gt.shape, generator=gen, dtype=torch.uint8)[noise]
    o = torch.tensor([[0.98, 0.0, 1.84]])
    m = RayIoU()
    m.update(pred, gt, o)
    pl, pd, gl, gd = m.cast(pred, gt, o)
    keep = gl != FREE
    pl, pd, gl, gd = pl[keep].numpy(), pd[keep].numpy(), gl[keep].numpy(), gd[keep].numpy()
    ious = []
    for t in (1, 2, 4):
        per = []
        for c in range(17):
            tp = ((pl == c) & (gl == c) & (np.abs(pd - gd) < t)).sum()
            den = (gl == c).sum() + (pl == c).sum() - tp
            per.append(tp / den if den else np.nan)
        ious.append(np.nanmean(per) * 100)
    r = m.compute()
    assert np.allclose([r["ray_iou@1"], r["ray_iou@2"], r["ray_iou@4"]], ious)
    assert math.isclose(r["ray_iou"], float(np.mean(ious)))
    assert 0 < r["ray_iou"] < 100
    # merge / state_dict round trip
    a = RayIoU()
    a.load_state_dict(m.state_dict())
    a.merge(m)
    assert a.compute()["ray_iou"] == r["ray_iou"] and a.num_rays == 2 * m.num_rays


def test_bad_inputs_are_one_clear_message():
    g = torch.full((200, 200, 16), FREE, dtype=torch.uint8)
    m = RayIoU()
    with pytest.raises(GausstrError, match="origins"):
        m.update(g[None].repeat(2, 1, 1, 1), g[None].repeat(2, 1, 1, 1), torch.zeros(1, 3))
    with pytest.raises(GausstrError, match="argmax"):
        m.update(g.float(), g.float(), torch.zeros(1, 3))
    with pytest.raises(GausstrError, match="0..17"):
        m.update(g + 5, g, torch.zeros(1, 3))


def pose(yaw, t):
    c, s = math.cos(yaw), math.sin(yaw)
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def test_origins_follow_sparseocc_rule():
    # 20 key frames driving along a curve, 3 m apart; a lidar 0.98 m ahead, 1.84 m up, yawed
    lidar2ego = pose(0.05, [0.98, 0.01, 1.84])
    samples = [{"token": f"t{i}", "scene_name": "s", "frame": i, "timestamp": i,
                "lidar_ego2global": pose(0.02 * i, [3.0 * i, 0.1 * i * i, 0.0]),
                "lidar2ego": lidar2ego} for i in range(20)]
    ref = samples[4]
    # independent: the lidar positions in global, then into the reference ego frame
    R = ref["lidar_ego2global"]
    expected = []
    for s in samples:
        p_global = s["lidar_ego2global"][:3, :3] @ lidar2ego[:3, 3] + s["lidar_ego2global"][:3, 3]
        expected.append(R[:3, :3].T @ (p_global - R[:3, 3]))
    expected = np.array(expected)
    kept = expected[(np.abs(expected[:, 0]) < 39) & (np.abs(expected[:, 1]) < 39)]
    assert 8 < len(kept) < 20  # the filter removes far frames and the thinning applies
    sel = kept[np.round(np.linspace(0, len(kept) - 1, 8)).astype(int)]
    got = ray_origins(ref, samples)
    assert got.shape == (8, 3) and np.allclose(got.numpy(), sel, atol=1e-9)
    # the sample's own lidar is among the candidates, exactly lidar2ego's translation
    assert np.allclose(ray_origins(ref, [ref]).numpy(), [lidar2ego[:3, 3]])
    # split helper: groups by scene and sorts by frame
    shuffled = samples[::-1] + [dict(samples[0], token="other", scene_name="b")]
    per = split_ray_origins(shuffled)
    assert np.allclose(per["t4"].numpy(), sel) and per["other"].shape == (1, 3)
    # select_origins directly: the filter and the 8-of-n rule
    cand = np.array([[i, 0.0, 0.0] for i in range(-45, 46, 5)] + [[0.0, 39.0, 0.0]])
    out = select_origins(cand).numpy()
    inner = cand[(np.abs(cand[:, 0]) < 39) & (np.abs(cand[:, 1]) < 39)]
    assert len(inner) == 15
    assert np.allclose(out, inner[[0, 2, 4, 6, 8, 10, 12, 14]])
    assert select_origins(inner[:5]).shape == (5, 3)


def test_eval_ray_iou_end_to_end(tmp_path, capsys):
    from gausstr.cli import main
    from gausstr.config import load_config
    from gausstr.engine import evaluate
    from tests.test_engine import tiny_overrides, write_plane_world

    (tmp_path / "w").mkdir()
    world = write_plane_world(tmp_path / "w", scenes=(("scene-v", 2),), val=("scene-v",))
    pred = tmp_path / "pred"
    pred.mkdir()
    for f in range(2):
        with np.load(world / "gts" / "scene-v" / f"scene-v-{f}" / "labels.npz") as z:
            np.savez_compressed(pred / f"scene-v-{f}.npz", semantics=z["semantics"])
    out = tmp_path / "m.json"
    rc = main(["eval", "--pred-dir", str(pred), "--index", str(world), "--split", "val",
               "--ray-iou", "--out", str(out)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "RayIoU" in text and "MEAN" in text
    import json

    res = json.loads(out.read_text())
    assert res["ray_iou"] == 100 and res["ray"]["num_samples"] == 2 and res["miou"] == 100
    # a baseline through the model path: everything free -> 0
    cfg = load_config("demo", tiny_overrides(world))
    free = evaluate(cfg, baseline="free", split="val", device="cpu", progress=False,
                    ray_iou=True)
    assert free["ray_iou"] == 0 and free["ray"]["num_rays"] > 0
    # without poses nothing can be cast
    with pytest.raises(GausstrError, match="--index"):
        evaluate(pred_dir=pred, gt_root=world / "gts", progress=False, ray_iou=True)


@pytest.mark.cuda
def test_cuda_matches_cpu():
    if not torch.cuda.is_available():
        pytest.skip("no CUDA")
    g = scene_grid()
    o = torch.tensor([[0.98, 0.0, 1.84], [10.0, -5.0, 1.9]])
    a = traverse(torch.stack([g, g.flip(0)]), o, lidar_rays())
    b = traverse(torch.stack([g, g.flip(0)]).cuda(), o, lidar_rays())
    assert torch.equal(a[0], b[0].cpu()) and torch.allclose(a[1], b[1].cpu())
    m = RayIoU(device="cuda")
    m.update(g.flip(0), g, o)
    c = RayIoU()
    c.update(g.flip(0), g, o)
    assert m.compute()["ray_iou"] == c.compute()["ray_iou"]


def test_range_constant_is_the_occ3d_grid():
    assert OCC3D_RANGE == (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
