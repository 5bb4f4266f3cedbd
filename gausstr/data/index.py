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
it (see its Raises) and names the sample and camera of anything malformed. A sample token (and
a non-empty ``scene_name``) becomes a file or folder name (``<token>.npz`` predictions,
``gts/<scene>/<token>/``), so it must be a plain file name (:func:`file_name_problem`: printable,
no ``/`` or ``\\``, not starting with ``.``, at most :data:`MAX_NAME_BYTES` bytes); nuScenes
tokens are 32 hex digits. Paths are absolute or relative to the index's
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
import math
import os
import stat
from pathlib import Path

import numpy as np

from ..errors import GausstrError
from .files import file_problem, open_regular, something_there

__all__ = ["load_index", "read_index_meta", "resolve", "INDEX_FORMAT", "file_name_problem",
           "MAX_NAME_BYTES"]

INDEX_FORMAT = "gausstr-index"
_MATS = ("ego2global", "lidar2ego", "lidar_ego2global")
# a token / scene name is a file name (with ``.npz`` and the temporary ``.<name>.tmp<pid>``
# around it, under the usual 255-byte limit of a file name)
MAX_NAME_BYTES = 200


def file_name_problem(name) -> str | None:
    """Why ``name`` (a sample token, a scene name) cannot be used as a plain file name inside
    an output folder, or None when it can: it must be a non-empty string of printable
    characters (no control characters such as NUL or a newline), hold no ``/`` or ``\\``, not
    start with ``.`` (``.`` / ``..`` and the hidden files gausstr skips), not start or end with
    a space, and be at most :data:`MAX_NAME_BYTES` bytes of UTF-8."""
    if not isinstance(name, str) or not name:
        return "it must be a non-empty string"
    if not name.isprintable():
        bad = next(c for c in name if not c.isprintable())
        return f"it holds the control / unprintable character {bad!r}"
    if "/" in name or "\\" in name:
        return "it holds a path separator ('/' or '\\')"
    if name.startswith("."):
        return "it starts with '.' (a relative path or a hidden file)"
    if name != name.strip():
        return "it starts or ends with a space"
    n = len(name.encode("utf-8"))
    if n > MAX_NAME_BYTES:
        return f"it is {n} bytes long (at most {MAX_NAME_BYTES})"
    return None


def _shown(name, limit: int = 60) -> str:
    """``name`` quoted for a one-line message: ``'name'`` when it is a printable string, else
    its ``repr`` (control characters escaped), shortened to about ``limit`` characters."""
    name = name if isinstance(name, str) else str(name)
    text = f"'{name}'" if name.isprintable() else repr(name)
    return text if len(text) <= limit else text[:limit - 4] + "...'"


def _time_problem(holder: dict) -> str | None:
    """Why ``holder``'s (a sample's or a camera's) ``timestamp`` / ``frame`` is unusable, or
    None: a timestamp must be a finite int or float (microseconds; not a bool, not a string),
    a frame an int (not a bool). Absent keys are fine. Scenes' frames are sorted by
    ``(frame, timestamp)`` (ray origins, adjacent frames), so a string would fail to compare
    with a number or, compared with strings, order the frames wrongly."""
    order = "each scene's frames are ordered by (frame, timestamp)"
    if "timestamp" in holder:
        ts = holder["timestamp"]
        if (isinstance(ts, bool) or not isinstance(ts, (int, float))
                or (isinstance(ts, float) and not math.isfinite(ts))):
            return (f"has the timestamp {_value(ts)}, which is not a number: 'timestamp' must "
                    f"be a finite int or float (microseconds; {order})")
    if "frame" in holder:
        fr = holder["frame"]
        if isinstance(fr, bool) or not isinstance(fr, int):
            return (f"has the frame {_value(fr)}, which is not an integer: 'frame' must be an "
                    f"int (the index of the frame in its scene; {order})")
    return None


def _value(v, limit: int = 60) -> str:
    """``repr(v)`` shortened to about ``limit`` characters, for a one-line message."""
    text = repr(v)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _hint(index_dir: Path) -> str:
    return f"write one with `gausstr synth --out {index_dir}` (or `gausstr prepare` for nuScenes)"


def _dir_problem(index_dir: Path) -> str | None:
    """None when ``index_dir`` is (or links to) a directory; else what it is, as a phrase that
    follows the path (``"does not exist"``, ``"is a file, not a directory"``, ``"is not a
    regular file (a FIFO (named pipe))"``, ...). Never opens the path."""
    try:
        if stat.S_ISDIR(os.stat(index_dir).st_mode):
            return None
    except OSError:
        pass
    problem = file_problem(index_dir)
    if problem is None:
        return "is a file, not a directory"
    return "does not exist" if problem == "is missing" else problem


def _check_dir(index_dir: Path) -> None:
    problem = _dir_problem(index_dir)
    if problem is not None:
        raise GausstrError(f"sample index directory {index_dir} {problem}; "
                           + ("data.index names the folder that holds index.json (or "
                              "<split>.json)" if problem != "does not exist" else _hint(index_dir)))


def _read_json(path: Path):
    """The JSON document in ``path``; one :class:`GausstrError` naming the file when it is no
    regular file (a directory, a FIFO -- never opened --, a broken symlink, ...), cannot be
    read, is not UTF-8 text, not JSON, or nested too deeply to parse."""
    fix = "re-create it (or fix the file)"
    try:
        with open_regular(path, "sample index",
                          "it must be a regular JSON file: replace it (or re-create the "
                          "index)") as f:
            raw = f.read()
    except OSError as e:
        raise GausstrError(f"sample index {path} cannot be read ({e.strerror or e}); "
                           "check the path and its permissions") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise GausstrError(f"sample index {path} is not UTF-8 text (byte {e.start} is "
                           f"{raw[e.start:e.start + 1]!r}); {fix}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise GausstrError(f"sample index {path} is not valid JSON ({e}); {fix}") from None
    except RecursionError:
        raise GausstrError(f"sample index {path} is nested too deeply to read (lists / objects "
                           f"inside each other thousands of levels deep); {fix}") from None
    except ValueError as e:  # e.g. an integer of more digits than Python converts
        raise GausstrError(f"sample index {path} cannot be read as JSON "
                           f"({str(e).splitlines()[0][:120]}); {fix}") from None


def _splits_of(data: dict, path: Path) -> dict:
    splits = data.get("splits", {})
    if not isinstance(splits, dict):
        raise GausstrError(f"sample index {path}: 'splits' is {type(splits).__name__}, not a "
                           "mapping of split names to lists of samples; "
                           "re-create it (or fix the file)")
    return splits


def read_index_meta(index_dir) -> dict:
    """Top-level fields of ``DIR/index.json`` without the samples (``{}`` when the directory
    only has per-split files). Adds ``"split_names"``."""
    index_dir = Path(index_dir)
    _check_dir(index_dir)
    p = index_dir / "index.json"
    if something_there(p):  # anything but a regular file is named by _read_json
        data = _read_json(p)
        if not isinstance(data, dict):
            raise GausstrError(f"{p} is not a gausstr sample index (a JSON "
                               f"{type(data).__name__}, not an object); {_hint(index_dir)}")
        meta = {k: v for k, v in data.items() if k != "splits"}
        meta["split_names"] = sorted(str(k) for k in _splits_of(data, p))
        return meta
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
        at = "" if token is None else f" sample {_shown(token)}"
        at += "" if cam is None else f" camera {_shown(cam)}"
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
        why = file_name_problem(tok)
        if why is not None:
            raise self.fail(f"entry {i} has the token {_shown(tok)}, which cannot be a file "
                            f"name ({why}; predictions are written as <token>.npz)",
                            fix="use plain tokens such as nuScenes' 32 hex digits (letters, "
                                "digits, '-', '_')")
        scene = s.get("scene_name")
        if scene is not None and (not isinstance(scene, str)
                                  or (scene and file_name_problem(scene) is not None)):
            why = ("it must be a string" if not isinstance(scene, str)
                   else file_name_problem(scene))
            raise self.fail(f"the scene_name {_shown(scene)} cannot be a folder name ({why}; "
                            "labels are looked up as <scene_name>/<token>/labels.npz)", tok,
                            fix="use plain scene names such as 'scene-0061'")
        if tok in self.tokens:
            raise self.fail(f"the sample appears twice (entries {self.tokens[tok]} and {i})",
                            tok, fix="remove the duplicate")
        self.tokens[tok] = i
        why = _time_problem(s)
        if why is not None:
            raise self.fail(why, tok)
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
        why = _time_problem(c)
        if why is not None:
            raise self.fail(why, tok, c.get("name", v))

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
        # finite but beyond float32, in which the model computes: a focal length of 1e308 has
        # an infinite (so "positive") determinant here and becomes inf / NaN later
        top = float(np.finfo(np.float32).max)
        peak = np.abs(arr).max((1, 2))
        big = peak > top
        if big.any():
            i = int(np.argmax(big))
            raise self.fail(f"'{key}' holds {float(peak[i]):g}, beyond float32's range "
                            f"(+-{top:.3g}), in which the model computes (it would become "
                            "inf)", *self._where(holders, i),
                            fix="fix the index (intrinsics in pixels, poses in metres)")
        for h, m in zip(holders, arr):
            h[key] = m

    def finish(self) -> None:
        """Check the split's matrices -- pinhole intrinsics (finite, f_x, f_y > 0, last row
        ``[0, 0, 1]``, invertible), rigid transforms (finite, orthonormal rotation with
        determinant +1, last row ``[0, 0, 0, 1]``), every value within float32's range -- and
        put them in place as float64 arrays."""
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
            is not rigid (finite, orthonormal rotation, last row ``[0, 0, 0, 1]``), a matrix
            value beyond float32's range, a sample's or camera's ``timestamp`` that is no
            finite int / float or ``frame`` that is no int; ``DIR``, ``index.json`` or
            ``<split>.json`` that is something else than a directory / regular file (a file, a
            FIFO -- never opened --, a directory, a broken symlink, ...) is named as what it is.
    """
    index_dir = Path(index_dir)
    _check_dir(index_dir)
    main = index_dir / "index.json"
    root = index_dir.resolve()
    per_split = index_dir / f"{split}.json"
    if something_there(main):  # anything but a regular file is named by _read_json
        data = _read_json(main)
        if not isinstance(data, dict) or data.get("format", INDEX_FORMAT) != INDEX_FORMAT:
            raise GausstrError(f"{main} is not a gausstr sample index; {_hint(index_dir)}")
        splits = _splits_of(data, main)
        if split not in splits:
            raise GausstrError(f"sample index {main} has no split '{split}' (it has: "
                               f"{', '.join(sorted(splits)) or 'none'}); choose one with "
                               f"data.train_split / data.val_split or --split")
        samples, where = splits[split], main
        camera_names = data.get("camera_names")
        if not isinstance(samples, list):
            raise GausstrError(f"sample index {main}: split '{split}' holds no list of samples")
        if data.get("dataroot"):
            if not isinstance(data["dataroot"], str) or "\0" in data["dataroot"]:
                raise GausstrError(f"sample index {main}: 'dataroot' must be a path string, "
                                   f"got {_shown(data['dataroot'])}; fix or re-create the index")
            root = resolve(index_dir, data["dataroot"]).resolve()
    elif something_there(per_split):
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
