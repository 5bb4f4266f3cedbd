import json
import math

import numpy as np
import pytest
import torch

from gausstr.classes import FREE, OCC3D_CLASSES, PAPER_COLUMNS
from gausstr.errors import GausstrError
from gausstr.metrics import OccupancyMetric, format_table, write_json

SHAPE = (20, 20, 4)  # the metric does not care about the grid size


def reference(preds, gts, masks):
    """Direct definition: per class c, IoU = |P=c & G=c| / |P=c | G=c| over masked voxels."""
    p = np.concatenate([x[m] for x, m in zip(preds, masks)]).astype(np.int64)
    g = np.concatenate([x[m] for x, m in zip(gts, masks)]).astype(np.int64)
    ious = []
    for c in range(17):
        inter = np.sum((p == c) & (g == c), dtype=np.float64)
        union = np.sum((p == c) | (g == c), dtype=np.float64)
        ious.append(inter / union if union > 0 else np.nan)
    ious = np.array(ious)
    po, go = p != FREE, g != FREE
    geo = np.sum(po & go) / np.sum(po | go)
    keep15 = [c for c in range(17) if c not in (0, 12)]
    return 100 * ious, 100 * np.nanmean(ious), 100 * np.nanmean(ious[keep15]), 100 * geo


def _random(rng, n, p_free=0.5):
    preds, gts, cams, lids = [], [], [], []
    for _ in range(n):
        g = rng.integers(0, 18, SHAPE)
        g[rng.random(SHAPE) < p_free] = FREE
        p = g.copy()
        flip = rng.random(SHAPE) < 0.6
        p[flip] = rng.integers(0, 18, int(flip.sum()))
        preds.append(p.astype(np.uint8))
        gts.append(g.astype(np.uint8))
        cams.append(rng.random(SHAPE) < 0.7)
        lids.append(rng.random(SHAPE) < 0.5)
    return preds, gts, cams, lids


@pytest.mark.parametrize("mode", ["camera", "lidar", "both", "none"])
def test_matches_definition_on_random_data(mode):
    rng = np.random.default_rng(3)
    preds, gts, cams, lids = _random(rng, 3)
    sel = {"camera": cams, "lidar": lids, "both": [c & l for c, l in zip(cams, lids)],
           "none": [np.ones(SHAPE, bool)] * 3}[mode]
    m = OccupancyMetric(mask=mode)
    # first two as a batched numpy update, the third unbatched as tensors
    m.update(np.stack(preds[:2]), np.stack(gts[:2]), mask_camera=np.stack(cams[:2]),
             mask_lidar=np.stack(lids[:2]))
    m.update(torch.from_numpy(preds[2]), torch.from_numpy(gts[2]),
             mask_camera=torch.from_numpy(cams[2]), mask_lidar=torch.from_numpy(lids[2]))
    r = m.compute()
    ious, miou, miou15, geo = reference(preds, gts, sel)
    got = np.array([r["per_class"][OCC3D_CLASSES[c]] for c in range(17)])
    np.testing.assert_allclose(got, ious, rtol=1e-12)
    assert r["miou"] == pytest.approx(miou, rel=1e-12)
    assert r["miou_15"] == pytest.approx(miou15, rel=1e-12)
    assert r["iou"] == pytest.approx(geo, rel=1e-12)
    assert r["num_samples"] == 3
    assert r["num_voxels"] == sum(int(s.sum()) for s in sel)
    assert int(m.confusion.sum()) == r["num_voxels"]


def test_perfect_prediction_is_100():
    rng = np.random.default_rng(0)
    _, gts, cams, _ = _random(rng, 2)
    m = OccupancyMetric()
    for g, c in zip(gts, cams):
        m.update(g, g, mask_camera=c)
    r = m.compute()
    assert r["miou"] == 100 and r["miou_15"] == 100 and r["iou"] == 100
    assert all(v == 100 for v in r["per_class"].values())


def test_known_small_case():
    # 1 x 1 x 4 grid: gt = [car, car, road, free]; pred = [car, road, road, car]
    g = np.array([4, 4, 11, 17]).reshape(1, 1, 4)
    p = np.array([4, 11, 11, 4]).reshape(1, 1, 4)
    m = OccupancyMetric(mask="none")
    m.update(p, g)
    r = m.compute()
    # car: TP 1, FP 1 (free voxel), FN 1 -> 1/3; road: TP 1, FP 1 -> 1/2; others absent (NaN)
    assert r["per_class"]["car"] == pytest.approx(100 / 3)
    assert r["per_class"]["driveable_surface"] == pytest.approx(50)
    assert math.isnan(r["per_class"]["bus"])
    assert r["miou"] == pytest.approx((100 / 3 + 50) / 2)
    assert r["miou_15"] == pytest.approx((100 / 3 + 50) / 2)
    # geometry: gt occupied 3 voxels, predicted occupied 4 -> 3/4
    assert r["iou"] == pytest.approx(75)


def test_two_protocols_differ_exactly_by_others_and_other_flat():
    # gt has others (0) and other_flat (12) that are never predicted: they score 0 and count in
    # the 17-class mean but not in the 15-class one.
    g = np.array([0, 12, 4, 11]).reshape(1, 1, 4)
    p = np.array([17, 17, 4, 11]).reshape(1, 1, 4)
    m = OccupancyMetric(mask="none")
    m.update(p, g)
    r = m.compute()
    assert r["miou"] == pytest.approx(50.0)  # (0 + 0 + 100 + 100) / 4
    assert r["miou_15"] == pytest.approx(100.0)


def test_mask_is_respected():
    g = np.full((2, 2, 2), 4, np.uint8)
    p = np.full((2, 2, 2), 17, np.uint8)
    cam = np.zeros((2, 2, 2), bool)
    cam[0, 0, 0] = True
    p[1] = 4  # correct only outside the camera mask
    m = OccupancyMetric("camera")
    m.update(p, g, mask_camera=cam)
    assert m.compute()["per_class"]["car"] == 0.0
    assert m.compute()["num_voxels"] == 1


def test_merge_equals_single_pass():
    rng = np.random.default_rng(1)
    preds, gts, cams, _ = _random(rng, 4)
    a, b, both = OccupancyMetric(), OccupancyMetric(), OccupancyMetric()
    for i in range(4):
        (a if i % 2 else b).update(preds[i], gts[i], mask_camera=cams[i])
        both.update(preds[i], gts[i], mask_camera=cams[i])
    a.merge(b)
    assert torch.equal(a.confusion, both.confusion)
    assert a.num_samples == 4
    a.all_reduce()  # no process group: a no-op
    assert torch.equal(a.confusion, both.confusion)


def test_bad_input_messages():
    m = OccupancyMetric("camera")
    g = np.zeros((2, 2, 2), np.uint8)
    with pytest.raises(GausstrError, match="mask_camera"):
        m.update(g, g)
    with pytest.raises(GausstrError, match="shape"):
        m.update(g, g[:1], mask_camera=np.ones((2, 2, 2), bool))
    with pytest.raises(GausstrError, match="0..17"):
        m.update(g + 18, g, mask_camera=np.ones((2, 2, 2), bool))
    with pytest.raises(GausstrError, match="integer"):
        m.update(g.astype(np.float32), g, mask_camera=np.ones((2, 2, 2), bool))
    with pytest.raises(GausstrError, match="unknown mask"):
        OccupancyMetric("lidarr")


def test_table_and_json(tmp_path):
    rng = np.random.default_rng(2)
    preds, gts, cams, _ = _random(rng, 1)
    m = OccupancyMetric()
    m.update(preds[0], gts[0], mask_camera=cams[0])
    r = m.compute()
    t = format_table([("ours", r), ("free", r)])
    lines = t.splitlines()
    head = lines[0]
    # a summary line per method, then one line per class (all 17, full names, Occ3D order: the
    # paper's columns with others / other_flat, which mIoU17 counts, marked); 100 columns wide
    assert "mIoU17" in head and "mIoU15" in head and "GaussTR" in t and "SelfOcc" in t
    assert "ours" in lines[1] and "free" in lines[2]
    names = [x.split()[0] for x in lines if x.split() and x.split()[0] in OCC3D_CLASSES]
    assert names == OCC3D_CLASSES[:17]
    assert [OCC3D_CLASSES.index(n) for n in names if n not in ("others", "other_flat")] == \
        PAPER_COLUMNS
    assert "others *" in t and "other_flat *" in t and "construction_vehicle" in t
    assert max(len(x) for x in lines) <= 100
    many = format_table([(f"a long method name number {i}", r) for i in range(5)])
    assert max(len(x) for x in many.splitlines()) <= 100 and "[5]" in many
    r["per_class"]["bus"] = float("nan")
    p = write_json(tmp_path / "m.json", r)
    d = json.loads(p.read_text())
    assert d["per_class"]["bus"] is None
    assert d["miou"] == pytest.approx(r["miou"])
    assert not list(tmp_path.glob("*.tmp*"))


# ---------------------------------------------------------------------------------------------
# `gausstr eval --pred-dir P --gt-root G`: scoring any method's saved predictions


def _write_gt_and_preds(root, rng, n=3):
    from gausstr.engine import save_prediction

    gt_root, pred_dir = root / "gts", root / "pred"
    preds, gts, cams = _random(rng, n)[:3]
    for i in range(n):
        d = gt_root / f"scene-{i % 2}" / f"tok{i}"
        d.mkdir(parents=True)
        np.savez_compressed(d / "labels.npz", semantics=gts[i], mask_camera=cams[i],
                            mask_lidar=np.ones(SHAPE, bool))
        save_prediction(pred_dir, f"tok{i}", preds[i])
    return gt_root, pred_dir, preds, gts, cams


def test_eval_scores_saved_predictions(tmp_path, capsys):
    from gausstr.cli import main

    gt_root, pred_dir, preds, gts, cams = _write_gt_and_preds(tmp_path, np.random.default_rng(5))
    rc = main(["eval", "--pred-dir", str(pred_dir), "--gt-root", str(gt_root),
               "--out", str(tmp_path / "m.json")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mIoU17" in printed and "barrier" in printed
    got = json.loads((tmp_path / "m.json").read_text())
    _, miou, miou15, geo = reference(preds, gts, cams)
    assert got["miou"] == pytest.approx(miou) and got["miou_15"] == pytest.approx(miou15)
    assert got["iou"] == pytest.approx(geo) and got["num_samples"] == 3


def test_eval_pred_dir_bad_inputs(tmp_path, capsys):
    from gausstr.cli import main

    gt_root, pred_dir, *_ = _write_gt_and_preds(tmp_path, np.random.default_rng(6))
    (pred_dir / "tok1.npz").write_bytes(b"PK\x03\x04 truncated")
    rc = main(["eval", "--pred-dir", str(pred_dir), "--gt-root", str(gt_root),
               "--out", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    msg = [line for line in err.splitlines() if line.startswith("gausstr eval: error")]
    assert rc == 2 and len(msg) == 1 and "tok1.npz" in msg[0] and "corrupt" in msg[0]
    assert not (tmp_path / "m.json").exists()
    (pred_dir / "tok1.npz").unlink()
    np.savez(pred_dir / "stray.npz", semantics=np.zeros(SHAPE, np.uint8))
    rc = main(["eval", "--pred-dir", str(pred_dir), "--gt-root", str(gt_root)])
    err = capsys.readouterr().err
    assert rc == 2 and "stray" in err and "ground truth" in err
    assert main(["eval", "--pred-dir", str(tmp_path / "nope"), "--gt-root", str(gt_root)]) == 2
    assert "not found" in capsys.readouterr().err
