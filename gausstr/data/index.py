"""The sample index: one JSON file that lists every sample with its calibration and files.

Written by ``gausstr synth`` (synthetic world) and ``gausstr prepare nuscenes`` (nuScenes). A
directory ``DIR`` holds either ``DIR/index.json``::

    {"format": "gausstr-index", "version": 1, "dataset": "...", "camera_names": [...],
     "image_size": [H, W], "depth": {...}, "features": {...}, "prototypes": "prototypes.pt",
     "splits": {"train": [sample, ...], "val": [sample, ...]}}

or one file per split, ``DIR/<split>.json``, holding ``{"samples": [...]}`` (or a bare list).
A sample::

    {"token": str, "scene_token": str, "scene_name": str, "timestamp": int (us),
     "frame": int (index of the frame in its scene), "occ_path": str,
     "ego2global": 4x4, "lidar2ego": 4x4, "lidar_ego2global": 4x4,
     "cams": [{"name", "image_path", "depth_path", "feature_path", "cam2img": 3x3 (pixels of
               the image as written), "cam2ego": 4x4, "ego2global": 4x4, optional:
               "image_size": [H, W], "feature_stride": [sx, sy], "feature_origin": [u0, v0],
               "depth_gt_path", "semantic_path", "timestamp"}, ... 6 cameras]}

Matrices are nested lists (metres, pixels). Paths are absolute or relative to the index's
*dataroot*: the top-level ``"dataroot"`` of ``index.json`` when present (absolute, or relative to
``DIR``; ``gausstr prepare nuscenes`` records the nuScenes root there, so ``image_path`` is e.g.
``samples/CAM_FRONT/<name>.jpg`` and ``occ_path`` ``gts/<scene>/<token>/labels.npz``), else ``DIR``
itself (the synthetic world). ``depth_path`` / ``feature_path`` may be ``null``: the dataset then
takes ``<data.depth_dir | data.feature_dir>/<image stem>.npy`` (the reference's convention).
A nuScenes sample also carries ``prev`` / ``next`` (neighbouring sample tokens of its scene,
``""`` at the ends) and ``scene_frames``. ``DIR/prototypes.pt`` holds the dataset's text
prototypes (``gausstr.vocab``'s format; a nuScenes index has none: use ``vocab.prototypes``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import GausstrError

__all__ = ["load_index", "read_index_meta", "resolve", "INDEX_FORMAT"]

INDEX_FORMAT = "gausstr-index"
_MATS = ("ego2global", "lidar2ego", "lidar_ego2global")
_CAM_MATS = ("cam2img", "cam2ego", "ego2global")


def _hint(index_dir: Path) -> str:
    return f"write one with `gausstr synth --out {index_dir}` (or `gausstr prepare` for nuScenes)"


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise GausstrError(f"sample index {path} is not valid JSON ({e}); "
                           f"re-create it") from None


def read_index_meta(index_dir) -> dict:
    """Top-level fields of ``DIR/index.json`` without the samples (``{}`` when the directory
    only has per-split files). Adds ``"split_names"``."""
    index_dir = Path(index_dir)
    p = index_dir / "index.json"
    if p.is_file():
        data = _read_json(p)
        meta = {k: v for k, v in data.items() if k != "splits"}
        meta["split_names"] = sorted(data.get("splits", {}))
        return meta
    if not index_dir.is_dir():
        raise GausstrError(f"sample index directory {index_dir} does not exist; "
                           f"{_hint(index_dir)}")
    return {"split_names": sorted(q.stem for q in index_dir.glob("*.json"))}


def resolve(index_dir, path: str) -> Path:
    """Absolute path of an index entry (relative to ``index_dir`` unless absolute)."""
    p = Path(path)
    return p if p.is_absolute() else Path(index_dir) / p


def _convert(sample: dict, index_dir: Path, split: str, where: Path, root: Path) -> dict:
    s = dict(sample)
    for key in ("token", "occ_path", "cams"):
        if key not in s:
            raise GausstrError(f"sample index {where}: a sample has no '{key}'")
    for k in _MATS:
        if k in s and s[k] is not None:
            s[k] = np.asarray(s[k], dtype=np.float64)
    cams = []
    for c in s["cams"]:
        c = dict(c)
        for k in _CAM_MATS:
            if k in c and c[k] is not None:
                c[k] = np.asarray(c[k], dtype=np.float64)
        cams.append(c)
    s["cams"] = cams
    s.setdefault("scene_name", "")
    s.setdefault("scene_token", "")
    s.setdefault("frame", 0)
    s.setdefault("timestamp", 0)
    if "lidar_ego2global" not in s and "ego2global" in s:
        s["lidar_ego2global"] = s["ego2global"]
    s["split"] = split
    s["index_dir"] = str(index_dir)
    s["root"] = str(root)
    s.setdefault("prev", "")
    s.setdefault("next", "")
    return s


def load_index(index_dir, split: str) -> list[dict]:
    """Read the samples of ``split`` from the index in ``index_dir``.

    Returns:
        list of sample dicts (see the module docstring) with matrices as float64 numpy arrays
        (``ego2global``, ``lidar2ego``, ``lidar_ego2global`` ``[4, 4]``; per camera ``cam2img``
        ``[3, 3]``, ``cam2ego`` ``[4, 4]``, ``ego2global`` ``[4, 4]``), paths as written
        (relative to the index's dataroot: ``resolve(sample["root"], path)``), plus ``"split"``,
        ``"index_dir"`` and ``"root"`` (the dataroot the relative paths start from; absolute).
    Raises:
        GausstrError: the directory, the index or the split is missing or malformed.
    """
    index_dir = Path(index_dir)
    if not index_dir.is_dir():
        raise GausstrError(f"sample index directory {index_dir} does not exist; "
                           f"{_hint(index_dir)}")
    main = index_dir / "index.json"
    root = index_dir.resolve()
    per_split = index_dir / f"{split}.json"
    if main.is_file():
        data = _read_json(main)
        if not isinstance(data, dict) or data.get("format", INDEX_FORMAT) != INDEX_FORMAT:
            raise GausstrError(f"{main} is not a gausstr sample index; {_hint(index_dir)}")
        splits = data.get("splits", {})
        if split not in splits:
            raise GausstrError(f"sample index {main} has no split '{split}' (it has: "
                               f"{', '.join(sorted(splits)) or 'none'}); choose one with "
                               f"data.train_split / data.val_split or --split")
        samples, where = splits[split], main
        if data.get("dataroot"):
            root = resolve(index_dir, data["dataroot"]).resolve()
    elif per_split.is_file():
        data = _read_json(per_split)
        samples = data.get("samples") if isinstance(data, dict) else data
        where = per_split
        if not isinstance(samples, list):
            raise GausstrError(f"{per_split} holds no list of samples")
    else:
        have = sorted(p.name for p in index_dir.glob("*.json"))
        raise GausstrError(f"no sample index for split '{split}' in {index_dir} (neither "
                           f"index.json nor {split}.json; found: {', '.join(have) or 'nothing'})"
                           f"; {_hint(index_dir)}")
    absdir = index_dir.resolve()
    return [_convert(s, absdir, split, where, root) for s in samples]
