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
               the image as written; or 4x4 [[K, 0], [0, 1]]), "cam2ego": 4x4,
               "ego2global": 4x4, optional:
               "image_size": [H, W], "feature_stride": [sx, sy], "feature_origin": [u0, v0],
               "depth_gt_path", "semantic_path", "timestamp"}, ... 6 cameras]}

Matrices are nested lists (metres, pixels). :func:`load_index` checks every sample as it reads
it (see its Raises) and names the sample and camera of anything malformed. Paths are absolute or relative to the index's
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


class _Checker:
    """Validates the samples of one split: the structure of each sample and camera as it is
    converted (:meth:`sample`, :meth:`camera`), then every matrix of the split at once
    (:meth:`finish`, which also puts them in place as float64 arrays; the cameras' optional
    ``image_size`` / ``feature_stride`` / ``feature_origin`` are checked by the dataset item
    that uses them). Every message names the index file, the split, the sample token and the camera."""

    def __init__(self, where: Path, split: str, camera_names):
        self.where, self.split = where, split
        self.camera_names = (list(camera_names) if isinstance(camera_names, list)
                             and all(isinstance(n, str) for n in camera_names) else None)
        self.n_cams: int | None = len(self.camera_names) if self.camera_names else None
        self.first: str | None = None  # token of the sample that fixed n_cams
        self.tokens: dict[str, int] = {}
        self.samples: list[dict] = []  # the converted samples
        self.cams: list[dict] = []  # their cameras, in order
        self.owners: list[str] = []  # the token of each camera's sample

    def fail(self, what: str, token=None, cam=None,
             fix: str = "fix or re-create the index") -> GausstrError:
        at = "" if token is None else f" sample '{token}'"
        at += "" if cam is None else f" camera '{cam}'"
        return GausstrError(f"sample index {self.where} (split '{self.split}'){at}: {what}; "
                            f"{fix}")

    def sample(self, s, i: int) -> str:
        if not isinstance(s, dict):
            raise self.fail(f"entry {i} is {str(s)[:40]!r}, not a sample mapping")
        for key in ("token", "occ_path", "cams"):
            if key not in s:
                raise self.fail(f"entry {i} has no '{key}'", s.get("token"))
        tok = s["token"]
        if not isinstance(tok, str) or not tok:
            raise self.fail(f"entry {i} has the token {tok!r}; a token must be a non-empty "
                            "string")
        if tok in self.tokens:
            raise self.fail(f"the sample appears twice (entries {self.tokens[tok]} and {i})",
                            tok, fix="remove the duplicate")
        self.tokens[tok] = i
        if not isinstance(s["occ_path"], str):
            raise self.fail(f"'occ_path' must be a path string, got {s['occ_path']!r}", tok)
        cams = s["cams"]
        if not isinstance(cams, list) or not cams:
            raise self.fail("'cams' must be a non-empty list of cameras", tok)
        if self.n_cams is None:
            self.n_cams, self.first = len(cams), tok
        names = [c.get("name") if isinstance(c, dict) else None for c in cams]
        if len(cams) != self.n_cams:
            have = ", ".join(str(n) for n in names)
            if self.camera_names:
                missing = [n for n in self.camera_names if n not in names]
                ref = (f"the index's camera_names lists {self.n_cams}"
                       + (f" (missing: {', '.join(missing)})" if missing else ""))
            else:
                ref = f"sample '{self.first}' has {self.n_cams}"
            raise self.fail(f"{len(cams)} cameras ({have}) but {ref}", tok,
                            fix="every sample needs the same cameras")
        if len(set(names)) < len(names):
            dup = sorted({str(n) for n in names if n is not None and names.count(n) > 1})
            if dup:
                raise self.fail(f"camera {dup[0]} appears twice", tok)
        return tok

    def camera(self, c, tok: str, v: int) -> None:
        if not isinstance(c, dict):
            raise self.fail(f"camera {v} is {str(c)[:40]!r}, not a mapping", tok)
        image = c.get("image_path")
        if image is None or c.get("cam2img") is None or c.get("cam2ego") is None:
            missing = next(k for k in ("image_path", "cam2img", "cam2ego") if c.get(k) is None)
            raise self.fail(f"no '{missing}' (every camera needs image_path, cam2img and "
                            "cam2ego)", tok, c.get("name", v))
        depth, feature = c.get("depth_path"), c.get("feature_path")
        if (type(image) is not str or (depth is not None and type(depth) is not str)
                or (feature is not None and type(feature) is not str)):
            key = next(k for k in ("image_path", "depth_path", "feature_path")
                       if c.get(k) is not None and type(c[k]) is not str)
            raise self.fail(f"'{key}' must be a path string"
                            f"{'' if key == 'image_path' else ' or null'}, got {c[key]!r}",
                            tok, c.get("name", v))

    def add(self, s: dict) -> None:
        """Queue the converted sample ``s`` (its matrices still nested lists) for
        :meth:`finish`."""
        self.samples.append(s)
        self.cams.extend(s["cams"])
        self.owners.extend([s["token"]] * len(s["cams"]))

    def _where(self, holders: list[dict], i: int) -> tuple:
        """``(token, camera name)`` of ``holders[i]`` (a sample or one of the cameras)."""
        h = holders[i]
        if "cams" in h:
            return h["token"], None
        j = next(k for k, c in enumerate(self.cams) if c is h)
        return self.owners[j], h.get("name", j)

    def _one(self, value, kind: str, key: str, where: tuple) -> np.ndarray:
        """One matrix, its shape checked (the slow path of :meth:`_matrices`)."""
        try:
            m = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(f"'{key}' is not a matrix of numbers", *where) from None
        if kind == "intrinsic":
            if m.shape == (4, 4):  # [[K, 0], [0, 1]] (mmdet3d's padded form) -> K
                if not (np.all(np.isfinite(m)) and np.allclose(m[3], [0, 0, 0, 1], atol=1e-6)
                        and np.allclose(m[:3, 3], 0, atol=1e-6)):
                    raise self.fail(f"'{key}' is 4x4 but not [[K, 0], [0, 1]] (a 3x3 pinhole "
                                    f"matrix K padded with the identity): {m.tolist()}", *where)
                m = m[:3, :3]
            elif m.shape != (3, 3):
                raise self.fail(f"'{key}' must be the 3x3 (or 4x4 padded) pinhole intrinsic "
                                f"matrix in pixels, got shape {list(m.shape)}", *where)
        elif m.shape != (4, 4):
            raise self.fail(f"'{key}' must be a 4x4 rigid transform (metres), got shape "
                            f"{list(m.shape)}", *where)
        return m

    def _matrices(self, holders: list[dict], key: str, kind: str) -> None:
        """Convert ``h[key]`` of every holder to float64 (``"intrinsic"``: 3x3, ``"rigid"``:
        4x4; one conversion when all have the plain shape), check the values, put them back."""
        if not holders:
            return
        raw = [h[key] for h in holders]
        shape = (3, 3) if kind == "intrinsic" else (4, 4)
        arr = None
        try:
            arr = np.asarray(raw, dtype=np.float64)
        except (TypeError, ValueError):  # ragged or not numbers: found one by one below
            pass
        if arr is None or arr.shape != (len(raw),) + shape:
            arr = np.stack([self._one(v, kind, key, self._where(holders, i))
                            for i, v in enumerate(raw)])
        with np.errstate(all="ignore"):
            if kind == "intrinsic":
                bad = (~np.isfinite(arr).all((1, 2)) | (arr[:, 0, 0] <= 0) | (arr[:, 1, 1] <= 0)
                       | (np.abs(arr[:, 2] - [0, 0, 1]).max(1) > 1e-6)
                       | ~(np.linalg.det(np.nan_to_num(arr)) > 0))
                what = ("is not a valid pinhole intrinsic matrix (finite, f_x > 0, f_y > 0, "
                        "last row [0, 0, 1], invertible)")
            else:
                R = np.nan_to_num(arr[:, :3, :3])
                orth = np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max((1, 2))
                bad = (~np.isfinite(arr).all((1, 2)) | (orth > 1e-3) | ~(np.linalg.det(R) > 0)
                       | (np.abs(arr[:, 3] - [0, 0, 0, 1]).max(1) > 1e-6))
                what = ("is not a rigid transform (finite, rotation block orthonormal with "
                        "determinant +1, last row [0, 0, 0, 1])")
        if bad.any():
            i = int(np.argmax(bad))
            raise self.fail(f"'{key}' {arr[i].tolist()} {what}", *self._where(holders, i))
        for h, m in zip(holders, arr):
            h[key] = m

    def finish(self) -> None:
        """Check the split's matrices -- pinhole intrinsics (finite, f_x, f_y > 0, last row
        ``[0, 0, 1]``, invertible), rigid transforms (finite, orthonormal rotation with
        determinant +1, last row ``[0, 0, 0, 1]``) -- and put them in place as float64
        arrays."""
        self._matrices(self.cams, "cam2img", "intrinsic")
        self._matrices(self.cams, "cam2ego", "rigid")
        self._matrices([c for c in self.cams if c.get("ego2global") is not None], "ego2global",
                       "rigid")
        for key in _MATS:
            self._matrices([s for s in self.samples if s.get(key) is not None], key, "rigid")


def _convert(sample: dict, i: int, index_dir: Path, split: str, root: Path,
             check: _Checker) -> dict:
    """A copy of ``sample`` with the loader's fields, its structure checked by ``check`` (and
    queued there for the matrix checks)."""
    tok = check.sample(sample, i)
    s = dict(sample)
    cams = []
    for v, c in enumerate(s["cams"]):
        check.camera(c, tok, v)
        cams.append(dict(c))
    s["cams"] = cams
    s.setdefault("scene_name", "")
    s.setdefault("scene_token", "")
    s.setdefault("frame", 0)
    s.setdefault("timestamp", 0)
    s["split"] = split
    s["index_dir"] = str(index_dir)
    s["root"] = str(root)
    s.setdefault("prev", "")
    s.setdefault("next", "")
    check.add(s)
    return s


def load_index(index_dir, split: str) -> list[dict]:
    """Read the samples of ``split`` from the index in ``index_dir``.

    Returns:
        list of sample dicts (see the module docstring) with matrices as float64 numpy arrays
        (``ego2global``, ``lidar2ego``, ``lidar_ego2global`` ``[4, 4]``; per camera ``cam2img``
        ``[3, 3]`` (a 4x4 ``[[K, 0], [0, 1]]`` in the file gives its ``K``), ``cam2ego``
        ``[4, 4]``, ``ego2global`` ``[4, 4]``), paths as written
        (relative to the index's dataroot: ``resolve(sample["root"], path)``), plus ``"split"``,
        ``"index_dir"`` and ``"root"`` (the dataroot the relative paths start from; absolute).
    Raises:
        GausstrError: the directory, the index or the split is missing or malformed, naming the
            file, sample token and camera: a sample that is no mapping or lacks ``token`` /
            ``occ_path`` / ``cams``, a token twice in the split, a sample whose cameras differ
            in number from the index's ``camera_names`` (or the split's first sample), a camera
            without ``image_path`` / ``cam2img`` / ``cam2ego``, an intrinsic matrix that is not
            a pinhole one (finite, positive focal lengths, last row ``[0, 0, 1]``), a pose that
            is not rigid (finite, orthonormal rotation, last row ``[0, 0, 0, 1]``).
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
        camera_names = data.get("camera_names")
        if not isinstance(samples, list):
            raise GausstrError(f"sample index {main}: split '{split}' holds no list of samples")
        if data.get("dataroot"):
            root = resolve(index_dir, data["dataroot"]).resolve()
    elif per_split.is_file():
        data = _read_json(per_split)
        samples = data.get("samples") if isinstance(data, dict) else data
        where = per_split
        camera_names = data.get("camera_names") if isinstance(data, dict) else None
        if not isinstance(samples, list):
            raise GausstrError(f"{per_split} holds no list of samples")
    else:
        have = sorted(p.name for p in index_dir.glob("*.json"))
        raise GausstrError(f"no sample index for split '{split}' in {index_dir} (neither "
                           f"index.json nor {split}.json; found: {', '.join(have) or 'nothing'})"
                           f"; {_hint(index_dir)}")
    absdir = index_dir.resolve()
    check = _Checker(where, split, camera_names)
    out = [_convert(s, i, absdir, split, root, check) for i, s in enumerate(samples)]
    check.finish()
    for s in out:
        if "lidar_ego2global" not in s and "ego2global" in s:
            s["lidar_ego2global"] = s["ego2global"]
    return out
