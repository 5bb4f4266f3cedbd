"""``gausstr prepare nuscenes`` on a tiny nuScenes-format dataroot, and the dataset on real-data
layout: poses against an independent quaternion algebra, missing files, wrong dataroot,
augmentation consistency at the paper presets' resize factors, a model forward."""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from gausstr.cli import main as cli_main
from gausstr.config import load_config
from gausstr.data import OccDataset, collate, load_index, resolve
from gausstr.errors import GausstrError
from gausstr.geometry import project

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
        "CAM_BACK_RIGHT"]
W0, H0 = 400, 225  # nuScenes' 1600 x 900, scaled by 1/4
SCENES = [("scene-0061", 3), ("scene-0103", 2)]  # mini_train, mini_val
FEAT = (512, 7, 12)  # FeatUp width, stored grid


# ------------------------------------------------------------------ independent pose algebra
def _qmul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _pose(rotation, translation):
    """4x4 from (w, x, y, z) + t by rotating the basis vectors: q e q* (Hamilton product)."""
    q = np.asarray(rotation, dtype=np.float64)
    q = q / np.linalg.norm(q)
    qc = q * [1, -1, -1, -1]
    T = np.eye(4)
    for i in range(3):
        e = np.zeros(4)
        e[1 + i] = 1.0
        T[:3, i] = _qmul(_qmul(q, e), qc)[1:]
    T[:3, 3] = translation
    return T


def _rand_quat(rng):
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q) * np.sign(q[0])).tolist()


# ------------------------------------------------------------------ tiny dataroot
def _gradient_image():
    u = (np.arange(W0) + 0.5) / W0
    v = (np.arange(H0) + 0.5) / H0
    img = np.zeros((H0, W0, 3), np.uint8)
    img[..., 0] = np.round(255 * u)[None, :]
    img[..., 1] = np.round(255 * v)[:, None]
    img[..., 2] = 128
    return img


def write_dataroot(root: Path, seed: int = 0) -> dict:
    """nuScenes v1.0-mini layout + Occ3D gts + depth / feature / seg maps. Returns the truth."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    tdir = root / "v1.0-mini"
    tdir.mkdir(parents=True)
    T = {k: [] for k in ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose",
                         "sensor", "log")}
    T["log"].append({"token": "log0", "logfile": "n008-2018-08-01", "vehicle": "n008",
                     "date_captured": "2018-08-01", "location": "singapore-onenorth"})
    calib = {}
    for ch in CAMS + ["LIDAR_TOP"]:
        T["sensor"].append({"token": f"sens_{ch}", "channel": ch,
                            "modality": "lidar" if ch == "LIDAR_TOP" else "camera"})
        K = [] if ch == "LIDAR_TOP" else [[316.0 + rng.uniform(-5, 5), 0.0, 200.0 + rng.normal()],
                                          [0.0, 316.0 + rng.uniform(-5, 5), 112.0 + rng.normal()],
                                          [0.0, 0.0, 1.0]]
        cs = {"token": f"cs_{ch}", "sensor_token": f"sens_{ch}",
              "translation": rng.normal(size=3).tolist(), "rotation": _rand_quat(rng),
              "camera_intrinsic": K}
        calib[ch] = cs
        T["calibrated_sensor"].append(cs)
    img = Image.fromarray(_gradient_image())
    truth = {"samples": {}, "depth_dir": root / "nuscenes_metric3d",
             "feature_dir": root / "nuscenes_featup", "seg_dir": root / "nuscenes_grounded_sam2"}
    for d in ("depth_dir", "feature_dir", "seg_dir"):
        truth[d].mkdir()
    depth = (1.0 + (np.arange(H0)[:, None] * W0 + np.arange(W0)[None, :]) / 2000.0)
    ts = 1533151603547590
    for si, (name, n) in enumerate(SCENES):
        stoks = [f"{name}_s{k}" for k in range(n)]
        T["scene"].append({"token": f"scn{si}", "log_token": "log0", "nbr_samples": n,
                           "first_sample_token": stoks[0], "last_sample_token": stoks[-1],
                           "name": name, "description": "tiny"})
        for k, tok in enumerate(stoks):
            ts += 500000
            T["sample"].append({"token": tok, "timestamp": ts, "scene_token": f"scn{si}",
                                "prev": stoks[k - 1] if k else "",
                                "next": stoks[k + 1] if k + 1 < n else ""})
            truth["samples"][tok] = {"scene": name, "frame": k, "timestamp": ts, "cams": {}}
            for ci, ch in enumerate(CAMS + ["LIDAR_TOP"]):
                ep = {"token": f"ep_{tok}_{ch}", "timestamp": ts + 10 * ci,
                      "rotation": _rand_quat(rng), "translation": rng.normal(size=3).tolist()}
                T["ego_pose"].append(ep)
                folder = "samples/" + ch
                ext = "pcd.bin" if ch == "LIDAR_TOP" else "jpg"
                fname = f"{folder}/n008-2018-08-01__{ch}__{ts + 10 * ci}.{ext}"
                (root / folder).mkdir(parents=True, exist_ok=True)
                sd = {"token": f"sd_{tok}_{ch}", "sample_token": tok, "ego_pose_token": ep["token"],
                      "calibrated_sensor_token": f"cs_{ch}", "timestamp": ts + 10 * ci,
                      "fileformat": ext.split(".")[0], "is_key_frame": True,
                      "height": 0 if ch == "LIDAR_TOP" else H0,
                      "width": 0 if ch == "LIDAR_TOP" else W0,
                      "filename": fname, "prev": "", "next": ""}
                T["sample_data"].append(sd)
                # a sweep (not a key frame) that must be ignored
                T["sample_data"].append(dict(sd, token=sd["token"] + "_sweep", is_key_frame=False,
                                             filename=fname.replace("samples", "sweeps")))
                if ch == "LIDAR_TOP":
                    (root / fname).write_bytes(b"")
                    truth["samples"][tok]["lidar"] = (calib[ch], ep)
                    continue
                img.save(root / fname, quality=100, subsampling=0)
                stem = Path(fname).stem
                np.save(truth["depth_dir"] / f"{stem}.npy", depth.astype(np.float32))
                np.save(truth["feature_dir"] / f"{stem}.npy",
                        rng.normal(size=FEAT).astype(np.float32))
                np.save(truth["seg_dir"] / f"{stem}.npy",
                        rng.integers(0, 26, size=(H0, W0)).astype(np.int64))
                truth["samples"][tok]["cams"][ch] = (calib[ch], ep, fname)
            occ = root / "gts" / name / tok
            occ.mkdir(parents=True)
            sem = rng.integers(0, 18, size=(200, 200, 16)).astype(np.uint8)
            np.savez_compressed(occ / "labels.npz", semantics=sem,
                                mask_camera=np.ones((200, 200, 16), bool),
                                mask_lidar=np.ones((200, 200, 16), bool))
    for k, rows in T.items():
        (tdir / f"{k}.json").write_text(json.dumps(rows))
    return truth


@pytest.fixture(scope="module")
def nus(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    truth = write_dataroot(root)
    out = root.parent / (root.name + "_index")
    rc = cli_main(["prepare", "nuscenes", "--dataroot", str(root), "--version", "v1.0-mini",
                   "--occ-root", str(root / "gts"), "--out", str(out)])
    assert rc == 0
    return root, out, truth


def _cfg(nus, preset="gausstr_featup", *over):
    root, out, truth = nus
    return load_config(preset, [
        f"data.index={out}", f"data.dataroot={root}", f"data.occ_root={root / 'gts'}",
        f"data.depth_dir={truth['depth_dir']}", f"data.feature_dir={truth['feature_dir']}",
        f"data.seg_dir={truth['seg_dir']}", "data.num_workers=0", *over])


# ------------------------------------------------------------------ the index
def test_index_matrices_equal_independent_poses(nus):
    root, out, truth = nus
    train, val = load_index(out, "train"), load_index(out, "val")
    assert [s["scene_name"] for s in train] == ["scene-0061"] * 3
    assert [s["scene_name"] for s in val] == ["scene-0103"] * 2
    for s in train + val:
        t = truth["samples"][s["token"]]
        assert s["frame"] == t["frame"] and s["timestamp"] == t["timestamp"]
        assert s["occ_path"] == f"gts/{t['scene']}/{s['token']}/labels.npz"
        assert resolve(s["root"], s["occ_path"]).is_file()
        lcs, lep = t["lidar"]
        np.testing.assert_allclose(s["lidar2ego"], _pose(lcs["rotation"], lcs["translation"]),
                                   atol=1e-12)
        np.testing.assert_allclose(s["lidar_ego2global"],
                                   _pose(lep["rotation"], lep["translation"]), atol=1e-12)
        assert [c["name"] for c in s["cams"]] == CAMS
        for c in s["cams"]:
            cs, ep, fname = t["cams"][c["name"]]
            assert c["image_path"] == fname and resolve(s["root"], fname).is_file()
            assert c["depth_path"] is None and c["feature_path"] is None  # left to the config
            assert c["cam2img"].shape == (3, 3)
            np.testing.assert_allclose(c["cam2img"], cs["camera_intrinsic"], atol=0)
            np.testing.assert_allclose(c["cam2ego"], _pose(cs["rotation"], cs["translation"]),
                                       atol=1e-12)
            np.testing.assert_allclose(c["ego2global"], _pose(ep["rotation"], ep["translation"]),
                                       atol=1e-12)
    # adjacency and scene order
    assert [s["prev"] for s in train] == ["", train[0]["token"], train[1]["token"]]
    assert [s["next"] for s in train] == [train[1]["token"], train[2]["token"], ""]
    meta = json.loads((out / "index.json").read_text())
    assert meta["dataroot"] == str(root.resolve()) and meta["image_size"] == [H0, W0]


def test_index_matches_devkit(nus):
    pytest.importorskip("nuscenes")
    from nuscenes.nuscenes import NuScenes
    from pyquaternion import Quaternion

    root, out, _ = nus
    nusc = NuScenes(version="v1.0-mini", dataroot=str(root), verbose=False)

    def mat(rec):
        T = np.eye(4)
        T[:3, :3] = Quaternion(rec["rotation"]).rotation_matrix
        T[:3, 3] = rec["translation"]
        return T

    for s in load_index(out, "train") + load_index(out, "val"):
        sample = nusc.get("sample", s["token"])
        for c in s["cams"]:
            sd = nusc.get("sample_data", sample["data"][c["name"]])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            np.testing.assert_allclose(c["cam2ego"], mat(cs), atol=1e-9)
            np.testing.assert_allclose(c["ego2global"],
                                       mat(nusc.get("ego_pose", sd["ego_pose_token"])), atol=1e-9)
            np.testing.assert_allclose(c["cam2img"], cs["camera_intrinsic"])


def test_missing_files_fail_or_skip(tmp_path, capsys):
    root = tmp_path / "nus"
    truth = write_dataroot(root, seed=1)
    tok_l, tok_i = "scene-0061_s1", "scene-0103_s0"
    (root / "gts" / "scene-0061" / tok_l / "labels.npz").unlink()
    (root / truth["samples"][tok_i]["cams"]["CAM_BACK"][2]).unlink()
    out = tmp_path / "index"
    out.mkdir()
    (out / "index.json").write_text("OLD")
    args = ["prepare", "nuscenes", "--dataroot", str(root), "--version", "v1.0-mini",
            "--out", str(out)]
    assert cli_main(args) == 2
    err = capsys.readouterr().err
    assert "1 of 3" in err and tok_l in err and "1 of 2" in err and tok_i in err
    assert "--skip-missing" in err
    assert (out / "index.json").read_text() == "OLD" and len(list(out.iterdir())) == 1
    assert cli_main(args + ["--skip-missing"]) == 0
    assert [s["token"] for s in load_index(out, "train")] == ["scene-0061_s0", "scene-0061_s2"]
    assert [s["token"] for s in load_index(out, "val")] == ["scene-0103_s1"]
    assert sorted(p.name for p in out.iterdir()) == ["index.json"]  # no temporary left


def test_wrong_dataroot_names_the_table(tmp_path, capsys):
    root = tmp_path / "nus"
    (root / "v1.0-mini").mkdir(parents=True)
    for k in ("scene", "sample", "sample_data", "calibrated_sensor"):
        (root / "v1.0-mini" / f"{k}.json").write_text("[]")
    args = ["prepare", "nuscenes", "--dataroot", str(root), "--version", "v1.0-mini",
            "--out", str(tmp_path / "o")]
    assert cli_main(args) == 2
    assert "ego_pose.json is missing" in capsys.readouterr().err
    args[3] = str(tmp_path)  # the parent: no v1.0-mini/ inside
    assert cli_main(args) == 2
    assert "v1.0-mini" in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_mmdet3d_infos_convert_to_the_same_index(nus, tmp_path):
    root, out, _ = nus
    for split in ("train", "val"):
        data_list = []
        for s in load_index(out, split):
            images = {}
            for c in s["cams"]:
                cam2lidar = (np.linalg.inv(s["lidar2ego"]) @ np.linalg.inv(s["lidar_ego2global"])
                             @ c["ego2global"] @ c["cam2ego"])
                images[c["name"]] = {"img_path": Path(c["image_path"]).name,
                                     "cam2img": c["cam2img"].tolist(),
                                     "cam2ego": c["cam2ego"].tolist(),
                                     "lidar2cam": np.linalg.inv(cam2lidar).tolist(),
                                     "timestamp": c["timestamp"] / 1e6}
            data_list.append({"token": s["token"], "timestamp": s["timestamp"] / 1e6,
                              "ego2global": s["lidar_ego2global"].tolist(),
                              "lidar_points": {"lidar2ego": s["lidar2ego"].tolist(),
                                               "lidar_path": "x.pcd.bin"},
                              "images": images, "scene_token": s["scene_token"],
                              "scene_idx": s["scene_name"]})
        with open(tmp_path / f"nuscenes_infos_{split}.pkl", "wb") as f:
            pickle.dump({"metainfo": {"version": "v1.0-mini"}, "data_list": data_list[::-1]}, f)
    out2 = tmp_path / "idx"
    assert cli_main(["prepare", "nuscenes", "--dataroot", str(root), "--out", str(out2),
                     "--from-mmdet3d-infos", str(tmp_path / "nuscenes_infos_train.pkl"),
                     str(tmp_path / "nuscenes_infos_val.pkl")]) == 0
    for split in ("train", "val"):
        a = load_index(out, split)
        b = sorted(load_index(out2, split), key=lambda s: s["frame"])
        assert [s["token"] for s in a] == [s["token"] for s in b]
        for sa, sb in zip(a, b):
            assert (sa["occ_path"], sa["prev"], sa["next"], sa["frame"]) == \
                (sb["occ_path"], sb["prev"], sb["next"], sb["frame"])
            for k in ("lidar2ego", "lidar_ego2global"):
                np.testing.assert_allclose(sa[k], sb[k], atol=1e-9)
            for ca, cb in zip(sa["cams"], sb["cams"]):
                assert ca["image_path"] == cb["image_path"]
                for k in ("cam2img", "cam2ego", "ego2global"):
                    np.testing.assert_allclose(ca[k], cb[k], atol=1e-9)


# ------------------------------------------------------------------ the dataset
def _bilinear(img, uv):
    """Sample ``img [3, H, W]`` at pixel coordinates ``uv [N, 2]`` (centres at +0.5)."""
    x, y = uv[:, 0] - 0.5, uv[:, 1] - 0.5
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    fx, fy = x - x0, y - y0
    g = lambda yy, xx: img[:, yy, xx]  # noqa: E731
    return (g(y0, x0) * (1 - fx) * (1 - fy) + g(y0, x0 + 1) * fx * (1 - fy)
            + g(y0 + 1, x0) * (1 - fx) * fy + g(y0 + 1, x0 + 1) * fx * fy).T


@pytest.mark.parametrize("resize,size", [(0.56, [120, 208]), (0.48, [96, 176])])
@pytest.mark.parametrize("train", [True, False])
def test_augmentation_keeps_image_content(nus, resize, size, train):
    torch.manual_seed(3)
    cfg = _cfg(nus, "gausstr_featup", f"data.resize={resize}", f"data.image_size={size}",
               f"data.flip={train}", "data.random_crop=true")
    ds = OccDataset(cfg, "train", train=train)
    orig = _gradient_image().transpose(2, 0, 1).astype(np.float64) / 255.0
    rng = np.random.default_rng(0)
    flips, offsets = set(), set()
    for i in range(len(ds)):
        item = ds[i]
        H, W = size
        assert item["images"].shape == (6, 3, H, W) and item["depth"].shape == (6, H, W)
        assert item["features"].shape == (6, 512, H // 16, W // 16)
        assert item["seg"].shape == (6, H, W) and item["seg"].dtype == torch.int64
        for v in range(6):
            K, E, A = item["cam2img"][v].double(), item["cam2ego"][v].double(), \
                item["img_aug_mat"][v].double()
            flips.add(bool(A[0, 0] < 0))
            offsets.add(round(float(A[0, 3]), 3))
            # 3D points seen by this camera: pixels of the original image at 5..30 m
            uv0 = np.stack([rng.uniform(20, W0 - 20, 64), rng.uniform(20, H0 - 20, 64)], -1)
            d = rng.uniform(5, 30, 64)
            Kn, En = K.numpy(), E.numpy()
            xyz_cam = np.concatenate([(uv0 - Kn[:2, 2]) / np.diag(Kn)[:2] * d[:, None],
                                      d[:, None], np.ones((64, 1))], -1)
            pts = torch.as_tensor(xyz_cam @ En.T)[:, :3]
            uv_o, _ = project(pts, K, E)
            uv_a, _ = project(pts, K, E, A)
            uv_o, uv_a = uv_o.numpy(), uv_a.numpy()
            np.testing.assert_allclose(uv_o, uv0, atol=1e-3)  # float32 poses
            ok = ((uv_a[:, 0] > 2) & (uv_a[:, 0] < W - 2) & (uv_a[:, 1] > 2)
                  & (uv_a[:, 1] < H - 2))
            assert ok.sum() > 10
            aug = item["images"][v].double().numpy()
            np.testing.assert_allclose(_bilinear(aug, uv_a[ok]), _bilinear(orig, uv_o[ok]),
                                       atol=2.5 / 255)
            # depth (nearest): the value at the augmented pixel is the one of the original
            # pixel under it (ids encode the original pixel)
            ui, vi = np.floor(uv_a[ok]).astype(int).T
            ids = np.round((item["depth"][v].double().numpy()[vi, ui] - 1.0) * 2000).astype(int)
            src_u, src_v = ids % W0 + 0.5, ids // W0 + 0.5
            assert np.abs(src_u - uv_o[ok, 0]).max() <= 1.0 / resize + 0.5
            assert np.abs(src_v - uv_o[ok, 1]).max() <= 1.0 / resize + 0.5
        # bottom-aligned: the last output row comes from the last resized row
        assert np.allclose(item["img_aug_mat"][:, 1, 3].numpy(), -(round(H0 * resize) - H))
    if train:
        assert flips == {True, False} and len(offsets) > 2
    else:  # centred, no flip
        assert flips == {False} and len(offsets) == 1


def test_dataset_batch_feeds_the_featup_model(nus):
    from gausstr.model import build_model
    from gausstr.model.criterion import Criterion

    # the FeatUp preset (512-d features, patch 16, seg head) at reduced width and size
    cfg = _cfg(nus, "gausstr_featup", "data.image_size=[48,96]", "model.num_queries=8",
               "model.embed_dim=32", "model.ffn_dim=64", "model.pca_dim=16",
               "data.extensions.adjacent=[-1,1]")
    ds = OccDataset(cfg, "train", train=True, labels=True)  # (training reads none by default)
    item = ds[1]
    batch = collate([item])
    assert batch.occ.shape == (1, 200, 200, 16) and batch.mask_camera.dtype == torch.bool
    assert OccDataset(cfg, "train", train=True)[1]["occ"] is None
    assert batch.tokens == ["scene-0061_s1"]
    # adjacent frames: camera poses relative to the key frame's ego, computed here
    adj = batch.meta[0]["adjacent"]
    assert adj["tokens"] == ["scene-0061_s0", "scene-0061_s2"] and adj["valid"].all()
    assert adj["images"].shape == (2, 6, 3, 48, 96)
    key = ds.samples[1]
    for t, tok in enumerate(adj["tokens"]):
        s = ds.samples[ds._by_token[tok]]
        for v, c in enumerate(s["cams"]):
            ref = np.linalg.inv(key["lidar_ego2global"]) @ c["ego2global"] @ c["cam2ego"]
            np.testing.assert_allclose(adj["cam2key"][t, v].numpy(), ref, atol=1e-4)
    assert ds[0]["meta"]["adjacent"]["valid"].tolist() == [False, True]  # scene start
    torch.manual_seed(0)
    model = build_model(cfg)
    model.train()
    losses = Criterion(cfg)(model(batch), batch)
    assert {"feat_0", "depth_0", "seg_0"} <= set(losses)
    assert all(torch.isfinite(v) for v in losses.values())


def test_dataset_errors(nus, tmp_path):
    root, out, truth = nus
    small_input = "data.image_size=[96, 192]"  # the preset's 432 x 768 exceeds 225 x 400 * 0.48
    stem = Path(truth["samples"]["scene-0061_s0"]["cams"]["CAM_FRONT"][2]).stem
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(GausstrError, match=rf"depth file .*{stem}\.npy is missing"):
        OccDataset(_cfg(nus, "gausstr_featup", small_input, f"data.depth_dir={empty}"), "train")[0]
    with pytest.raises(GausstrError, match=rf"feature file .*{stem}\.npy is missing"):
        OccDataset(_cfg(nus, "gausstr_featup", small_input, f"data.feature_dir={empty}"), "train")[0]
    narrow = tmp_path / "narrow"
    shutil.copytree(truth["feature_dir"], narrow)
    np.save(narrow / f"{stem}.npy", np.zeros((64, 7, 12), np.float32))
    with pytest.raises(GausstrError, match=r"width \(channels\) 64 .*feature_dim is 512"):
        OccDataset(_cfg(nus, "gausstr_featup", small_input, f"data.feature_dir={narrow}"), "train")[0]
    gts = tmp_path / "gts"
    p = gts / "scene-0061" / "scene-0061_s0" / "labels.npz"
    p.parent.mkdir(parents=True)
    np.savez(p, semantics=np.zeros((200, 200, 8), np.uint8))
    with pytest.raises(GausstrError, match=r"shape \(200, 200, 8\), expected \(200, 200, 16\)"):
        OccDataset(_cfg(nus, "gausstr_featup", small_input, f"data.occ_root={gts}"), "train")[0]


def test_presets_point_at_the_conventional_folders():
    for name, feat in (("gausstr_featup", "data/nuscenes_featup"), ("gausstr_talk2dino", "")):
        d = load_config(name).data
        assert (d.dataroot, d.occ_root, d.depth_dir) == ("data/nuscenes", "data/nuscenes/gts",
                                                         "data/nuscenes_metric3d")
        assert d.feature_dir == feat
    assert load_config("gausstr_featup").data.seg_dir == "data/nuscenes_grounded_sam2"


def test_depth_maps_at_a_scaled_size(nus, tmp_path):
    # the reference writes Metric3D maps at the test input size (x 0.56): same aspect ratio
    root, out, truth = nus
    small = tmp_path / "small"
    small.mkdir()
    h, w = 126, 224  # 225 x 400 * 0.56
    for p in truth["depth_dir"].glob("*.npy"):
        np.save(small / p.name, 1.0 + np.arange(h * w, dtype=np.float32).reshape(h, w) / 2000)
    cfg = _cfg(nus, "gausstr_featup", f"data.depth_dir={small}", "data.image_size=[96,176]")
    item = OccDataset(cfg, "val")[0]
    A = item["img_aug_mat"][0].double().numpy()
    vv, uu = np.meshgrid(np.arange(96) + 0.5, np.arange(176) + 0.5, indexing="ij")
    u0 = (uu - A[0, 3]) / A[0, 0]  # original pixels
    v0 = (vv - A[1, 3]) / A[1, 1]
    ref = 1.0 + (np.floor(v0 * h / H0) * w + np.floor(u0 * w / W0)) / 2000
    np.testing.assert_allclose(item["depth"][0].numpy(), ref, rtol=1e-6)
    stem = Path(truth["samples"]["scene-0103_s0"]["cams"]["CAM_BACK"][2]).stem
    np.save(small / f"{stem}.npy", np.ones((100, 100), np.float32))
    with pytest.raises(GausstrError, match=r"100x100 but its image is 225x400"):
        OccDataset(cfg, "val")[0]


def test_official_scene_splits():
    from gausstr.prepare.nuscenes_splits import SPLITS

    n = {k: len(v) for k, v in SPLITS.items()}
    assert n == {"train": 700, "val": 150, "test": 150, "mini_train": 8, "mini_val": 2}
    tr, va, te = set(SPLITS["train"]), set(SPLITS["val"]), set(SPLITS["test"])
    assert len(tr | va | te) == 1000 and not (tr & va or tr & te or va & te)
    assert set(SPLITS["mini_train"] + SPLITS["mini_val"]) <= tr | va
    assert SPLITS["train"][:3] == ["scene-0001", "scene-0002", "scene-0004"]
    assert SPLITS["val"][-1] == "scene-1073" and SPLITS["mini_val"] == ["scene-0103", "scene-0916"]


def test_pose_matrix_matches_pyquaternion():
    pyq = pytest.importorskip("pyquaternion")  # the devkit's quaternion library
    from gausstr.prepare.nuscenes import pose_matrix

    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        T = pose_matrix(q.tolist(), [1.0, 2.0, 3.0])
        np.testing.assert_allclose(T[:3, :3], pyq.Quaternion(q).rotation_matrix, atol=1e-12)


def test_dataloader_with_a_worker(nus):
    from gausstr.data import build_dataloader

    cfg = _cfg(nus, "gausstr_featup", "data.image_size=[48,96]", "data.num_workers=1",
               "data.extensions.adjacent=[-1]")
    batch = next(iter(build_dataloader(cfg, "val", train=True, batch_size=2,
                                          labels=True)))
    assert batch.images.shape == (2, 6, 3, 48, 96) and batch.features.shape[2] == 512
    assert sorted(batch.tokens) == ["scene-0103_s0", "scene-0103_s1"]
    assert batch.seg.dtype == torch.int64 and batch.occ.dtype == torch.uint8
