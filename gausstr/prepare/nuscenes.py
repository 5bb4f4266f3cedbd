"""``gausstr prepare nuscenes``: nuScenes JSON tables + Occ3D ``gts/`` -> the gausstr sample index.

Reads ``DATAROOT/VERSION/{scene,sample,sample_data,calibrated_sensor,ego_pose,sensor,log}.json``
directly (no nuscenes-devkit needed) and writes ``OUT/index.json`` (the format of
:mod:`gausstr.data.index`) with the ``train`` and ``val`` splits: the official nuScenes scene
splits (:mod:`gausstr.prepare.nuscenes_splits`; ``v1.0-mini`` uses ``mini_train`` / ``mini_val``).

Per sample (the key frame of the lidar ``LIDAR_TOP``):

* ``token``, ``scene_token``, ``scene_name``, ``timestamp`` (us), ``frame`` (index in its scene,
  0-based, in time order), ``prev`` / ``next`` (sample tokens of the neighbouring frames of the
  same scene, ``""`` at the ends), ``scene_frames`` (frames in the scene), ``location``;
* ``lidar2ego`` (the lidar's calibrated_sensor), ``lidar_ego2global`` (the ego pose of the lidar
  sweep) and ``ego2global`` (= ``lidar_ego2global``: the Occ3D labels live in this ego frame);
* ``occ_path``: ``gts/<scene name>/<sample token>/labels.npz`` under ``--occ-root``;
* ``cams``: six cameras in the reference's order (:data:`CAMERAS`), each with ``name``,
  ``image_path`` (the sample_data ``filename``), ``cam2img`` (3x3 ``camera_intrinsic``),
  ``cam2ego`` (calibrated_sensor rotation w,x,y,z + translation), ``ego2global`` (the ego pose
  at the image's timestamp), ``image_size`` [H, W], ``timestamp``, ``sample_data_token``, and
  ``depth_path`` / ``feature_path``: ``null`` (the dataset takes them from ``data.depth_dir`` /
  ``data.feature_dir``: ``<dir>/<image stem>.npy``, the reference's convention) unless
  ``--depth-dir`` / ``--feature-dir`` are given.

Paths: ``image_path`` and ``occ_path`` are relative to the index's ``dataroot`` (recorded, absolute,
at the top of ``index.json``); an ``--occ-root`` outside the dataroot is written absolute.
``cfg.data.dataroot`` / ``cfg.data.occ_root`` override them when the data moves.

Matrices follow the devkit: ``Quaternion(rotation).rotation_matrix`` with ``translation`` gives
the 4x4 ``[[R, t], [0, 1]]`` (sensor -> ego, ego -> global).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..atomic import atomic_write_text
from ..errors import GausstrError
from .nuscenes_splits import SPLITS, VERSION_SPLITS

__all__ = ["main", "CAMERAS", "TABLES", "read_tables", "build_samples", "samples_from_infos",
           "pose_matrix"]

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
           "CAM_BACK_RIGHT")
LIDAR = "LIDAR_TOP"
TABLES = ("scene", "sample", "sample_data", "calibrated_sensor", "ego_pose", "sensor", "log")
_SHOW = 5  # tokens listed in a "missing" report


def pose_matrix(rotation, translation) -> np.ndarray:
    """4x4 float64 rigid transform from a nuScenes quaternion ``(w, x, y, z)`` (normalised here)
    and a translation (metres)."""
    w, x, y, z = (float(v) for v in rotation)
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0:
        raise GausstrError(f"zero quaternion {list(rotation)} in the nuScenes tables")
    w, x, y, z = w / n, x / n, y / n, z / n
    T = np.eye(4)
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                 [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                 [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = [float(v) for v in translation]
    return T


def read_tables(dataroot: Path, version: str) -> dict[str, list[dict]]:
    """Load the JSON tables of ``dataroot/version`` (GausstrError naming a missing table)."""
    tdir = Path(dataroot) / version
    if not Path(dataroot).is_dir():
        raise GausstrError(f"nuScenes dataroot {dataroot} does not exist; pass --dataroot "
                           f"the folder that holds {version}/, samples/ and sweeps/")
    if not tdir.is_dir():
        have = sorted(p.name for p in Path(dataroot).iterdir() if p.is_dir())
        raise GausstrError(f"{tdir} does not exist (the table folder of --version {version}); "
                           f"{dataroot} has: {', '.join(have) or 'nothing'}; check --dataroot "
                           f"and --version")
    tables = {}
    for name in TABLES:
        p = tdir / f"{name}.json"
        if not p.is_file():
            raise GausstrError(f"nuScenes table {name}.json is missing in {tdir}; --dataroot must "
                               f"be the nuScenes root with {version}/{name}.json (the metadata "
                               f"archive of {version})")
        try:
            tables[name] = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise GausstrError(f"nuScenes table {p} is not valid JSON ({e})") from None
    return tables


def _rel_or_abs(path: Path, root: Path) -> str:
    try:
        return path.resolve().relative_to(root.resolve()).as_posix()
    except ValueError:
        return str(path.resolve())


def _cam_extra_paths(stem: str, depth_dir, feature_dir) -> dict:
    return {"depth_path": str(Path(depth_dir).resolve() / f"{stem}.npy") if depth_dir else None,
            "feature_path": (str(Path(feature_dir).resolve() / f"{stem}.npy")
                             if feature_dir else None)}


def build_samples(tables: dict, occ_rel, depth_dir=None, feature_dir=None) -> dict[str, list]:
    """Samples of every scene from the tables, grouped by scene name (in time order).

    Args:
        tables: :func:`read_tables` output; occ_rel: ``f(scene_name, token) -> occ_path``.
    Returns:
        ``{scene_name: [sample dict, ...]}`` (see the module docstring).
    """
    by_tok = {k: {r["token"]: r for r in tables[k]} for k in TABLES if k != "sample_data"}
    channel = {t: r["channel"] for t, r in by_tok["sensor"].items()}
    # key-frame sample_data of each sample, per channel
    keyframes: dict[str, dict[str, dict]] = {}
    for sd in tables["sample_data"]:
        if not sd.get("is_key_frame", False):
            continue
        cs = by_tok["calibrated_sensor"].get(sd["calibrated_sensor_token"])
        if cs is None:
            raise GausstrError(f"sample_data {sd['token']} names calibrated_sensor "
                               f"{sd['calibrated_sensor_token']}, which is not in the table")
        ch = channel.get(cs["sensor_token"])
        keyframes.setdefault(sd["sample_token"], {})[ch] = sd

    def ego(sd):
        ep = by_tok["ego_pose"].get(sd["ego_pose_token"])
        if ep is None:
            raise GausstrError(f"sample_data {sd['token']} names ego_pose {sd['ego_pose_token']}, "
                               f"which is not in the table")
        return pose_matrix(ep["rotation"], ep["translation"])

    out: dict[str, list] = {}
    for scene in tables["scene"]:
        log = by_tok["log"].get(scene.get("log_token"), {})
        tokens, tok = [], scene["first_sample_token"]
        while tok:
            if tok not in by_tok["sample"]:
                raise GausstrError(f"scene {scene['name']}: sample {tok} is not in sample.json")
            tokens.append(tok)
            tok = by_tok["sample"][tok].get("next", "")
        samples = []
        for fi, tok in enumerate(tokens):
            rec = by_tok["sample"][tok]
            kf = keyframes.get(tok, {})
            missing = [c for c in (LIDAR, *CAMERAS) if c not in kf]
            if missing:
                raise GausstrError(f"sample {tok} (scene {scene['name']}) has no key-frame "
                                   f"sample_data for {', '.join(missing)}")
            lsd = kf[LIDAR]
            lcs = by_tok["calibrated_sensor"][lsd["calibrated_sensor_token"]]
            lidar_e2g = ego(lsd)
            cams = []
            for name in CAMERAS:
                sd = kf[name]
                cs = by_tok["calibrated_sensor"][sd["calibrated_sensor_token"]]
                K = np.asarray(cs.get("camera_intrinsic") or [], dtype=np.float64)
                if K.shape != (3, 3):
                    raise GausstrError(f"calibrated_sensor {cs['token']} of {name} has no 3x3 "
                                       f"camera_intrinsic")
                cam = {"name": name, "image_path": sd["filename"],
                       "cam2img": K.tolist(),
                       "cam2ego": pose_matrix(cs["rotation"], cs["translation"]).tolist(),
                       "ego2global": ego(sd).tolist(),
                       "timestamp": int(sd["timestamp"]), "sample_data_token": sd["token"]}
                if sd.get("height") and sd.get("width"):
                    cam["image_size"] = [int(sd["height"]), int(sd["width"])]
                cam.update(_cam_extra_paths(Path(sd["filename"]).stem, depth_dir, feature_dir))
                cams.append(cam)
            samples.append({
                "token": tok, "scene_token": scene["token"], "scene_name": scene["name"],
                "timestamp": int(rec["timestamp"]), "frame": fi, "scene_frames": len(tokens),
                "prev": rec.get("prev", "") or "", "next": rec.get("next", "") or "",
                "location": log.get("location", ""),
                "occ_path": occ_rel(scene["name"], tok),
                "lidar2ego": pose_matrix(lcs["rotation"], lcs["translation"]).tolist(),
                "lidar_ego2global": lidar_e2g.tolist(), "ego2global": lidar_e2g.tolist(),
                "lidar_path": lsd["filename"], "cams": cams})
        out[scene["name"]] = samples
    return out


def samples_from_infos(path: Path, occ_rel, depth_dir=None, feature_dir=None) -> list[dict]:
    """Samples of one mmdet3d v2 info ``.pkl`` (``{"metainfo", "data_list"}``) extended with
    ``scene_token`` / ``scene_idx`` (scene name) as the reference's. The file is read with the
    restricted unpickler (:func:`gausstr.safe_pickle.load_info_pickle`: dicts, lists, numbers,
    strings and numpy arrays only; any other object is refused by name, no code runs); a file
    with no samples is an error."""
    from ..safe_pickle import load_info_pickle

    data = load_info_pickle(path, f"mmdet3d info file {path}")
    items = data.get("data_list") if isinstance(data, dict) else None
    if not isinstance(items, list):
        raise GausstrError(f"{path} is not an mmdet3d v2 info file (no 'data_list'; convert old "
                           f"infos with mmdet3d's update_infos_to_v2, or use the JSON tables)")
    if not items:
        raise GausstrError(f"mmdet3d info file {path} holds no samples (its 'data_list' is "
                           "empty): nothing to index")
    try:
        samples = _samples_of_items(path, items, occ_rel, depth_dir, feature_dir)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError,
            np.linalg.LinAlgError) as e:
        what = f"key {e}" if isinstance(e, KeyError) else f"{type(e).__name__}: {e}"
        raise GausstrError(f"mmdet3d info file {path}: a sample is not in the mmdet3d v2 layout "
                           f"({what}); expected token, scene_idx, ego2global, lidar_points, "
                           f"images.<camera>.{{img_path, cam2img, cam2ego, lidar2cam}}"
                           ) from None
    return samples


def _samples_of_items(path, items, occ_rel, depth_dir, feature_dir) -> list[dict]:
    samples = []
    for it in items:
        tok = it.get("token") or it.get("sample_idx")
        scene_name = it.get("scene_idx") or it.get("scene_name")
        if tok is None or scene_name is None:
            raise GausstrError(f"{path}: a sample has no 'token' or no 'scene_idx' (scene name): "
                               f"the reference's infos add scene_token / scene_idx")
        lp = it.get("lidar_points", {})
        lidar2ego = np.asarray(lp.get("lidar2ego", np.eye(4)), dtype=np.float64)
        e2g = np.asarray(it["ego2global"], dtype=np.float64)
        cams = []
        for name in CAMERAS:
            im = it.get("images", {}).get(name)
            if im is None:
                raise GausstrError(f"{path}: sample {tok} has no image {name}")
            ip = str(im["img_path"])
            if "/" not in ip:
                ip = f"samples/{name}/{ip}"
            cam2ego = np.asarray(im["cam2ego"], dtype=np.float64)
            if "ego2global" in im:
                cam_e2g = np.asarray(im["ego2global"], dtype=np.float64)
            else:  # lidar2cam = inv(cam -> lidar) folds both ego poses in
                cam2lidar = np.linalg.inv(np.asarray(im["lidar2cam"], dtype=np.float64))
                cam_e2g = e2g @ lidar2ego @ cam2lidar @ np.linalg.inv(cam2ego)
            cam = {"name": name, "image_path": ip,
                   "cam2img": np.asarray(im["cam2img"], dtype=np.float64)[:3, :3].tolist(),
                   "cam2ego": cam2ego.tolist(), "ego2global": cam_e2g.tolist(),
                   "sample_data_token": im.get("sample_data_token", "")}
            if "timestamp" in im:
                cam["timestamp"] = int(round(float(im["timestamp"]) * 1e6))
            cam.update(_cam_extra_paths(Path(ip).stem, depth_dir, feature_dir))
            cams.append(cam)
        samples.append({
            "token": tok, "scene_token": it.get("scene_token", ""), "scene_name": scene_name,
            "timestamp": int(round(float(it.get("timestamp", 0)) * 1e6)),
            "occ_path": occ_rel(scene_name, tok), "lidar2ego": lidar2ego.tolist(),
            "lidar_ego2global": e2g.tolist(), "ego2global": e2g.tolist(),
            "lidar_path": lp.get("lidar_path", ""), "cams": cams})
    # frame order, prev / next from the timestamps within each scene
    by_scene: dict[str, list] = {}
    for s in samples:
        by_scene.setdefault(s["scene_name"], []).append(s)
    for lst in by_scene.values():
        lst.sort(key=lambda s: s["timestamp"])
        for i, s in enumerate(lst):
            s.update(frame=i, scene_frames=len(lst), prev=lst[i - 1]["token"] if i else "",
                     next=lst[i + 1]["token"] if i + 1 < len(lst) else "")
    return samples


def _infos_split(path: Path) -> str:
    stem = path.stem.lower()
    if "val" in stem:
        return "val"
    if "train" in stem:
        return "train"
    if "test" in stem:
        return "test"
    raise GausstrError(f"cannot tell the split of {path} from its name (expected 'train' or "
                       f"'val' in it, as nuscenes_infos_train.pkl)")


def _check_files(samples: list[dict], dataroot: Path, occ_root: Path) -> list[tuple[str, str]]:
    """``[(token, what is missing), ...]`` for samples whose labels or images are missing."""
    bad = []
    for s in samples:
        occ = Path(s["occ_path"])
        occ = occ if occ.is_absolute() else dataroot / occ
        if not occ.is_file():
            bad.append((s["token"], f"labels {occ}"))
            continue
        for c in s["cams"]:
            ip = Path(c["image_path"])
            ip = ip if ip.is_absolute() else dataroot / ip
            if not ip.is_file():
                bad.append((s["token"], f"image {ip}"))
                break
    return bad


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="gausstr prepare nuscenes",
        description="Write the gausstr sample index (OUT/index.json, splits train and val) from "
                    "the nuScenes JSON tables and the Occ3D-nuScenes gts/.")
    p.add_argument("--dataroot", required=True,
                   help="nuScenes root (holds VERSION/*.json, samples/, sweeps/)")
    p.add_argument("--version", default="v1.0-trainval", choices=sorted(VERSION_SPLITS),
                   help="nuScenes release: the folder of JSON tables (default v1.0-trainval)")
    p.add_argument("--occ-root", default=None,
                   help="Occ3D-nuScenes gts/ folder (default: DATAROOT/gts)")
    p.add_argument("--out", required=True, help="index directory to write (OUT/index.json)")
    p.add_argument("--skip-missing", action="store_true",
                   help="leave out samples whose labels.npz or images are missing (default: "
                        "report them and write nothing)")
    p.add_argument("--depth-dir", default=None,
                   help="record DIR/<image stem>.npy as each camera's depth_path (default: "
                        "none; the config's data.depth_dir supplies them)")
    p.add_argument("--feature-dir", default=None,
                   help="record DIR/<image stem>.npy as each camera's feature_path (default: "
                        "none; data.feature_dir)")
    p.add_argument("--splits-file", default=None,
                   help="JSON {split: [scene names]} replacing the official scene splits")
    p.add_argument("--from-mmdet3d-infos", nargs="+", default=None, metavar="PKL",
                   help="convert mmdet3d v2 info .pkl files (nuscenes_infos_train.pkl / _val.pkl,"
                        " split taken from the file name) instead of reading the JSON tables. "
                        "They are read with a restricted unpickler (dicts, lists, numbers, "
                        "strings, numpy arrays): any other object is refused, no code runs")
    return p


def main(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    dataroot = Path(args.dataroot)
    occ_root = Path(args.occ_root) if args.occ_root else dataroot / "gts"
    out = Path(args.out)

    def occ_rel(scene_name, token):
        return _rel_or_abs(occ_root / scene_name / token / "labels.npz", dataroot)

    splits: dict[str, list] = {}
    if args.from_mmdet3d_infos:
        if not dataroot.is_dir():
            raise GausstrError(f"nuScenes dataroot {dataroot} does not exist; pass --dataroot")
        for pkl in args.from_mmdet3d_infos:
            pkl = Path(pkl)
            if not pkl.is_file():
                raise GausstrError(f"mmdet3d info file {pkl} does not exist")
            splits.setdefault(_infos_split(pkl), []).extend(
                samples_from_infos(pkl, occ_rel, args.depth_dir, args.feature_dir))
        source = "mmdet3d-infos"
    else:
        tables = read_tables(dataroot, args.version)
        by_scene = build_samples(tables, occ_rel, args.depth_dir, args.feature_dir)
        if args.splits_file:
            try:
                scene_splits = json.loads(Path(args.splits_file).read_text())
            except (OSError, json.JSONDecodeError) as e:
                raise GausstrError(f"cannot read --splits-file {args.splits_file}: {e}") from None
        else:
            scene_splits = {k: SPLITS[v] for k, v in VERSION_SPLITS[args.version].items()}
        for split, names in scene_splits.items():
            splits[split] = [s for n in names for s in by_scene.get(n, [])]
        if not any(splits.values()):
            raise GausstrError(f"none of the scenes in {dataroot / args.version}/scene.json is in "
                               f"the {args.version} splits ({', '.join(scene_splits)}); check "
                               f"--version")
        source = "nuscenes-tables"

    report = []
    for split, samples in splits.items():
        bad = _check_files(samples, dataroot, occ_root)
        if bad:
            report.append((split, len(samples), bad))
            if args.skip_missing:
                drop = {t for t, _ in bad}
                splits[split] = [s for s in samples if s["token"] not in drop]
    if report:
        lines = [f"{split}: {len(bad)} of {n} samples have missing files (first: "
                 + "; ".join(f"{t} ({w})" for t, w in bad[:_SHOW]) + ")"
                 for split, n, bad in report]
        if not args.skip_missing:
            raise GausstrError("; ".join(lines) + f"; check --occ-root {occ_root} and --dataroot "
                               f"{dataroot}, or pass --skip-missing to leave them out (nothing "
                               f"was written)")
        for line in lines:
            print(f"skipped {line}")
        if not any(splits.values()):
            raise GausstrError(f"every sample has missing files, so the index would be empty "
                               f"(nothing was written); check --occ-root {occ_root} and "
                               f"--dataroot {dataroot}")

    first = next((s for v in splits.values() for s in v), None)
    image_size = (first["cams"][0].get("image_size") if first else None) or [900, 1600]
    index = {"format": "gausstr-index", "version": 1, "dataset": "nuscenes",
             "nuscenes_version": args.version, "source": source,
             "dataroot": str(dataroot.resolve()), "occ_root": str(occ_root.resolve()),
             "camera_names": list(CAMERAS), "image_size": image_size,
             "depth": {"dir": str(Path(args.depth_dir).resolve()) if args.depth_dir else None},
             "features": {"dir": (str(Path(args.feature_dir).resolve())
                                  if args.feature_dir else None)},
             "splits": splits}
    # compact: v1.0-trainval is ~34k samples (pretty-printing would triple the size)
    atomic_write_text(out / "index.json", json.dumps(index, separators=(",", ":")))
    counts = ", ".join(f"{k}: {len(v)}" for k, v in splits.items())
    print(f"wrote {out / 'index.json'} ({counts} samples)")
    return 0
