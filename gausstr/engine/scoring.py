"""Scoring saved predictions, and the checks every Occ3D / RayIoU result passes.

- :func:`score_predictions` scores any method's saved ``<token>.npz`` against Occ3D labels
  (``gausstr eval --pred-dir``); ``ray_iou=True`` adds SparseOcc's RayIoU
  (``gausstr.metrics.ray_iou``; origins from the sample index's lidar poses);
- :func:`_check_counted` / :func:`_check_rays`: a metric over no voxel (or no ray) is an
  error, frames whose visibility mask selects nothing are named in a warning (also used by
  :func:`gausstr.engine.evaluate.evaluate`).

Saved predictions (``eval --pred-dir``) are read with their header checked first: each
``.npz`` member's shape and dtype (``np.lib.format`` header inside the zip member, nothing
decompressed beyond it) must match the ground truth's grid and hold integer labels, so a
``.npy`` file named ``.npz``, a header claiming a huge shape, a pickled array or labels outside
``0..17`` end in one error naming the file.
"""

from __future__ import annotations

import math
import os
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from .. import distributed as D
from ..classes import NUM_CLASSES, OCC3D_SHAPE
from ..errors import GausstrError
from ..metrics import OccupancyMetric

__all__ = ["score_predictions", "MAX_LABEL_VOXELS"]


# largest grid a ground-truth file may claim in its header (64 x Occ3D's 200 x 200 x 16)
MAX_LABEL_VOXELS = 64 * math.prod(OCC3D_SHAPE)
_NPZ_ERRORS = (zipfile.BadZipFile, zlib.error, ValueError, OSError, EOFError, KeyError,
               RuntimeError, NotImplementedError)


def _npz_header(zf: zipfile.ZipFile, member: str) -> tuple[tuple, np.dtype, int]:
    """``(shape, dtype, uncompressed bytes)`` of the ``.npy`` member of ``zf`` from its header
    (only the first bytes of the member are decompressed)."""
    from numpy.lib import format as npf

    with zf.open(member) as f:
        version = npf.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = npf.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = npf.read_array_header_2_0(f)
        else:
            shape, _, dtype = npf._read_array_header(f, version)
        offset = f.tell()
    return tuple(int(n) for n in shape), dtype, offset


def _load_npz(path: Path, keys: tuple[str, ...], what: str, expect: tuple | None = None,
              like: str | None = None) -> dict:
    """The arrays ``keys`` (the first required) of the ``.npz`` file ``path``, each member's
    ``.npy`` header checked before its data is read: a plain (not pickled) integer / bool
    array of ``expect``'s shape (the first key; the others: the first's shape), at most
    :data:`MAX_LABEL_VOXELS` elements, whose stored size matches the header. ``like``: what
    ``expect`` is (for messages). Every problem is one :class:`GausstrError` naming ``path``."""
    fix = "write it again"
    if not path.is_file():
        raise GausstrError(f"{what} {path} is not a file; {fix}")
    try:
        with open(path, "rb") as f:
            head = f.read(6)
        if head == b"\x93NUMPY":
            raise GausstrError(f"{what} {path} is a single .npy array, not an .npz archive; "
                               "save it with np.savez_compressed(path, semantics=labels)")
        out = {}
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            shape0 = expect
            for i, key in enumerate(keys):
                member = next((m for m in (f"{key}.npy", key) if m in names), None)
                if member is None:
                    if i == 0:
                        have = sorted(n[:-4] if n.endswith(".npy") else n for n in names)
                        raise GausstrError(f"{what} {path} has no '{key}' array (has: "
                                           f"{', '.join(have) or 'nothing'})")
                    continue
                shape, dtype, offset = _npz_header(zf, member)
                n = math.prod(shape)
                if dtype.hasobject:
                    raise GausstrError(f"{what} {path}: '{key}' holds Python objects (a pickled "
                                       "array); refused: unpickling can run code. Save labels "
                                       "as integers")
                if not (np.issubdtype(dtype, np.integer) or (i > 0 and dtype == np.bool_)):
                    want = ("integer class ids 0..17 (take the argmax first)" if i == 0
                            else "a bool or 0/1 integer mask")
                    raise GausstrError(f"{what} {path}: '{key}' holds {dtype} values, expected "
                                       f"{want}; {fix}")
                if shape0 is not None and shape != tuple(shape0):
                    ref = (f"{like} {list(shape0)}" if i == 0 and like
                           else f"'{keys[0]}' is {list(shape0)}")
                    raise GausstrError(f"{what} {path}: '{key}' is {list(shape)} but {ref}; "
                                       f"{fix} on the labels' grid")
                if len(shape) != 3 or n > MAX_LABEL_VOXELS:
                    raise GausstrError(f"{what} {path}: '{key}' claims the shape {list(shape)}, "
                                       f"expected a 3-D grid [X, Y, Z] of at most "
                                       f"{MAX_LABEL_VOXELS} voxels (Occ3D: {list(OCC3D_SHAPE)})"
                                       f"; {fix}")
                stored = zf.getinfo(member).file_size
                if stored != offset + n * dtype.itemsize:
                    raise GausstrError(f"{what} {path}: '{key}' claims {list(shape)} {dtype} "
                                       f"({n * dtype.itemsize} bytes) but the archive holds "
                                       f"{stored - offset}; it is corrupt, {fix}")
                if i == 0:
                    shape0 = shape
                with zf.open(member) as f:
                    out[key] = np.lib.format.read_array(f, allow_pickle=False)
        return out
    except GausstrError:
        raise
    except _NPZ_ERRORS as e:
        first = str(e).splitlines()[0][:100] if str(e) else ""
        raise GausstrError(f"{what} {path} is corrupt or truncated ({type(e).__name__}"
                           f"{': ' + first if first else ''}); {fix}") from None


def _check_labels(arr: np.ndarray, path: Path, what: str) -> np.ndarray:
    """``arr`` as uint8 when every value is an Occ3D class id ``0..17``; a
    :class:`GausstrError` naming ``path`` otherwise."""
    if arr.size:
        lo, hi = int(arr.min()), int(arr.max())
        if lo < 0 or hi >= NUM_CLASSES:
            raise GausstrError(f"{what} {path}: 'semantics' holds values {lo}..{hi}, expected "
                               f"Occ3D class ids 0..{NUM_CLASSES - 1}; write it again")
    return arr.astype(np.uint8)

def _check_counted(res: dict, mask: str, empty: list[str], where: str) -> None:
    """A :class:`GausstrError` when the metric scored no voxel at all; a warning on stderr
    naming the frames whose visibility mask selected none (they add nothing to the metric)."""
    n = res.get("num_samples", 0)
    if n == 0:
        raise GausstrError(f"{where}: no frame was evaluated (the split is empty)")
    if res.get("num_voxels", 0) == 0:
        sel = "every voxel" if mask == "none" else f"mask_{mask}"
        raise GausstrError(f"{where}: no voxel was scored: {sel} selects no voxel in "
                           f"{'any of the ' if n > 1 else ''}{n} frame{'s' if n > 1 else ''}, "
                           "so every IoU would be undefined; the ground truth's "
                           "visibility masks are empty or broken -- check the labels.npz files"
                           + (", or score every voxel with --mask none" if mask != "none"
                              else ""))
    if empty and D.info().is_main:
        more = f" (and {len(empty) - 3} more)" if len(empty) > 3 else ""
        print(f"warning: {len(empty)} of {n} frames had no voxel under mask_{mask}: "
              f"{', '.join(empty[:3])}{more}; they add nothing to the metric -- check their "
              "ground truth", file=sys.stderr)


def _check_rays(r, where: str) -> None:
    """A :class:`GausstrError` when RayIoU counted no ray (no origin, or no ray hit anything
    in the ground truth): every RayIoU would be undefined."""
    if r.num_rays == 0:
        n = r.num_samples
        raise GausstrError(f"{where}: RayIoU counted no ray in {n} frame{'s' if n != 1 else ''}: no ray "
                           "origin lay inside the grid (|x|, |y| < 39 m of the lidar poses in the "
                           "sample index) or no ray hit an occupied ground-truth voxel; check the "
                           "index's lidar2ego / lidar_ego2global poses and the labels")


def _ray_setup(index, split: str, dev: torch.device):
    """A ``RayIoU`` casting on ``dev`` and the ray origins of every sample of ``split``."""
    from ..data import load_index
    from ..metrics.ray_iou import RayIoU, split_ray_origins

    return RayIoU(device=dev), split_ray_origins(load_index(index, split))


def _add_ray(res: dict, ray) -> dict:
    r = ray.compute()
    for k in ("ray_iou", "ray_iou@1", "ray_iou@2", "ray_iou@4"):
        res[k] = r[k]
    res["ray"] = r
    return res


def _gt_by_token(gt_root: Path) -> dict[str, Path]:
    return {p.parent.name: p for p in gt_root.glob("*/*/labels.npz")}


def score_predictions(pred_dir: str | os.PathLike, gt_root: str | os.PathLike | None = None,
                      index: str | os.PathLike | None = None, split: str | None = None,
                      mask: str = "camera", progress: bool = True, ray_iou: bool = False,
                      device: str | None = None) -> dict:
    """Score saved predictions ``<pred_dir>/<token>.npz`` (``semantics`` ``[200, 200, 16]``).

    Ground truth: ``<gt_root>/<scene>/<token>/labels.npz`` (Occ3D layout), or the ``occ_path``
    of each sample of ``split`` in the sample ``index`` (relative to it). With an index, every
    frame of the split needs a prediction; with only ``gt_root``, every prediction present is
    scored and needs its ground truth. Returns the metric dict (percent). ``ray_iou`` adds
    RayIoU (needs ``index``: the origins come from its lidar poses; cast on ``device``)."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise GausstrError(f"prediction directory '{pred_dir}' not found")
    preds = {p.stem: p for p in pred_dir.glob("*.npz") if not p.name.startswith(".")}
    pairs: list[tuple[str, Path, Path]] = []
    if index is not None:
        from ..data import load_index

        idx = Path(index)
        if not idx.is_dir():
            raise GausstrError(f"sample index '{idx}' not found")
        samples = load_index(idx, split or "val")
        missing = [s["token"] for s in samples if s["token"] not in preds]
        if missing:
            raise GausstrError(f"{len(missing)} of {len(samples)} frames of split "
                               f"'{split or 'val'}' have no prediction in {pred_dir} (e.g. "
                               f"{missing[0]}.npz); was the prediction run interrupted? run "
                               "it again")
        for s in samples:
            gt = (Path(gt_root) / s["scene_name"] / s["token"] / "labels.npz" if gt_root
                  else idx / s["occ_path"])
            pairs.append((s["token"], preds[s["token"]], gt))
    elif gt_root is not None:
        gts = _gt_by_token(Path(gt_root))
        if not gts:
            raise GausstrError(f"no Occ3D labels under '{gt_root}' (expected "
                               "<gt_root>/<scene>/<token>/labels.npz)")
        if not preds:
            raise GausstrError(f"no predictions (<token>.npz) in {pred_dir}")
        for t in sorted(preds):
            if t not in gts:
                raise GausstrError(f"prediction {preds[t]} has no ground truth under {gt_root} "
                                   f"(looked for */{t}/labels.npz)")
            pairs.append((t, preds[t], gts[t]))
    else:
        raise GausstrError("scoring saved predictions needs --gt-root (Occ3D gts/) or "
                           "--index (a sample index with occ paths)")
    metric = OccupancyMetric(mask)
    empty: list[str] = []
    ray = origins = None
    if ray_iou:
        if index is None:
            raise GausstrError("--ray-iou needs the sample index (--index): the ray origins "
                               "come from its lidar poses")
        from ..metrics.ray_iou import RayIoU, split_ray_origins

        origins = split_ray_origins(samples)
        ray = RayIoU(device=D.resolve_device(device, None))
    from tqdm import tqdm

    try:
        for t, pp, gp in tqdm(pairs, desc="score", unit="frame", file=sys.stderr,
                              disable=not progress, dynamic_ncols=True):
            if not gp.is_file():
                raise GausstrError(f"ground truth {gp} for {t} not found")
            g = _load_npz(gp, ("semantics", "mask_camera", "mask_lidar"), "ground truth")
            g["semantics"] = _check_labels(g["semantics"], gp, "ground truth")
            # the prediction's header must claim the ground truth's grid before it is read
            p = _load_npz(pp, ("semantics",), "prediction", expect=g["semantics"].shape,
                          like=f"its ground truth {gp} is")["semantics"]
            p = _check_labels(p, pp, "prediction")
            try:
                if int(metric.update(p, g["semantics"], mask_camera=g.get("mask_camera"),
                                     mask_lidar=g.get("mask_lidar"))[0]) == 0:
                    empty.append(t)
                if ray is not None:
                    ray.update(p, g["semantics"], origins[t])
            except GausstrError as e:  # name the files whatever the metric found
                raise GausstrError(f"scoring the prediction {pp} against {gp}: {e}") from None
    except KeyboardInterrupt:
        raise GausstrError("scoring interrupted: no metric was written; run it again") from None
    res = metric.compute()
    where = f"the predictions in {pred_dir}"
    _check_counted(res, mask, empty, where)
    if ray is not None:
        _check_rays(ray, where)
        _add_ray(res, ray)
    res.update(method=f"predictions: {pred_dir}", split=split, index=str(index) if index else None,
               gt_root=str(gt_root) if gt_root else None)
    return res
