"""The Occ3D-nuScenes occupancy metric as GaussTR and the Occ3D benchmark compute it.

A confusion matrix ``[18, 18]`` (rows: ground truth, columns: prediction, int64 voxel counts) is
accumulated over the voxels selected by a visibility mask (camera by default). From it:

- per-class IoU for the semantic classes 0..16: ``TP / (TP + FP + FN)``, NaN when a class is
  neither present nor predicted;
- ``miou``: NaN-mean over the 17 classes 0..16 -- the protocol of GaussTR's published numbers
  (the always-zero "others" and "other flat" are in the mean);
- ``miou_15``: NaN-mean over the 15 classes without "others" (0) and "other flat" (12) -- the
  protocol of most self-supervised peers (SelfOcc, OccNeRF, GaussianOcc, GaussianFlowOcc);
- ``iou``: geometric IoU, occupied (label != 17) vs free, over the same voxels.

All reported values are percentages. ``OccupancyMetric.all_reduce()`` sums the confusion matrix
over the ranks of a ``torch.distributed`` process group, so each rank can evaluate its shard.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import torch

from ..classes import FREE, NUM_CLASSES, OCC3D_CLASSES, OTHER_FLAT, OTHERS
from ..distributed import all_reduce_sum
from ..errors import GausstrError
from .labels import check_label_range, label_pair, to_tensor

__all__ = [
    "OccupancyMetric", "MASK_MODES", "SEMANTIC_CLASSES", "PEER_CLASSES", "metrics_from_confusion",
    "format_table", "write_json", "TABLE_WIDTH",
]

MASK_MODES = ("camera", "lidar", "both", "none")
# the Occ3D label fields each mode ANDs together ("none": no mask, every voxel)
MASK_FIELDS = {"camera": ("mask_camera",), "lidar": ("mask_lidar",),
               "both": ("mask_camera", "mask_lidar"), "none": ()}
SEMANTIC_CLASSES = list(range(FREE))  # 0..16
PEER_CLASSES = [c for c in SEMANTIC_CLASSES if c not in (OTHERS, OTHER_FLAT)]  # 15 classes

PROTOCOL_17 = "mIoU over 17 classes 0..16 (GaussTR protocol)"
PROTOCOL_15 = ("mIoU over 15 classes, without others/other_flat (SelfOcc/OccNeRF/GaussianOcc "
               "protocol)")


def metrics_from_confusion(conf: np.ndarray | torch.Tensor) -> dict:
    """Metric dict (percent) from a ``[18, 18]`` confusion matrix (rows gt, columns pred).

    Returns ``{"miou", "miou_15", "iou", "per_class": {name: iou}, "num_voxels"}``; values are
    floats in [0, 100] or NaN (class never present nor predicted / no voxels at all).
    """
    h = np.asarray(conf.cpu().numpy() if isinstance(conf, torch.Tensor) else conf,
                   dtype=np.float64)
    if h.shape != (NUM_CLASSES, NUM_CLASSES):
        raise GausstrError(f"metric: confusion matrix must be [{NUM_CLASSES}, {NUM_CLASSES}], "
                           f"got {list(h.shape)}")
    tp = np.diag(h)
    union = h.sum(0) + h.sum(1) - tp
    with np.errstate(divide="ignore", invalid="ignore"):
        iou = np.where(union > 0, tp / np.where(union > 0, union, 1.0), np.nan)
    sem = iou[SEMANTIC_CLASSES]
    peer = iou[PEER_CLASSES]
    # geometry: occupied = any class != free
    occ_tp = h[:FREE, :FREE].sum()
    occ_fp = h[FREE, :FREE].sum()  # free in gt, occupied predicted
    occ_fn = h[:FREE, FREE].sum()
    denom = occ_tp + occ_fp + occ_fn
    geo = occ_tp / denom if denom > 0 else math.nan

    def nanmean(v: np.ndarray) -> float:
        return float(np.nanmean(v)) * 100.0 if np.isfinite(v).any() else math.nan

    return {
        "miou": nanmean(sem),
        "miou_15": nanmean(peer),
        "iou": float(geo) * 100.0 if not math.isnan(geo) else math.nan,
        "per_class": {OCC3D_CLASSES[c]: float(iou[c]) * 100.0 for c in SEMANTIC_CLASSES},
        "num_voxels": int(h.sum()),
    }


class OccupancyMetric:
    """Accumulating Occ3D metric.

    Args:
        mask: which voxels count: ``"camera"`` (``mask_camera``, the standard), ``"lidar"``,
            ``"both"`` (camera AND lidar) or ``"none"`` (every voxel).

    ``update(pred, gt, mask_camera=None, mask_lidar=None)`` takes integer labels ``[B, X, Y, Z]``
    or unbatched ``[X, Y, Z]`` (Occ3D: ``[200, 200, 16]``, values 0..17) as numpy arrays or
    tensors, masks as bool arrays of the same shape. ``compute()`` returns percentages.
    """

    def __init__(self, mask: str = "camera"):
        if mask not in MASK_MODES:
            raise GausstrError(f"metric: unknown mask '{mask}' (choose one of "
                               f"{', '.join(MASK_MODES)})")
        self.mask = mask
        self.confusion = torch.zeros(NUM_CLASSES, NUM_CLASSES, dtype=torch.int64)
        self.num_samples = 0

    def reset(self) -> None:
        self.confusion.zero_()
        self.num_samples = 0

    def _select(self, shape: torch.Size, mask_camera, mask_lidar) -> torch.Tensor | None:
        def get(m, name):
            if m is None:
                raise GausstrError(f"metric: mask '{self.mask}' needs '{name}' (pass it to "
                                   f"update(), or use OccupancyMetric(mask='none'))")
            m = to_tensor(m, name)
            if m.shape != shape:
                raise GausstrError(f"metric: '{name}' has shape {list(m.shape)}, labels have "
                                   f"{list(shape)}")
            return m.bool()

        if self.mask == "none":
            return None
        if self.mask == "camera":
            return get(mask_camera, "mask_camera")
        if self.mask == "lidar":
            return get(mask_lidar, "mask_lidar")
        return get(mask_camera, "mask_camera") & get(mask_lidar, "mask_lidar")

    def update(self, pred, gt, mask_camera=None, mask_lidar=None) -> torch.Tensor:
        """Add ``pred`` vs ``gt`` (integer labels ``[B, X, Y, Z]`` or ``[X, Y, Z]``, 0..17).
        Returns the number of voxels counted per sample (``[B]`` int64; ``[1]`` unbatched):
        0 where the visibility mask selects none."""
        p, g = label_pair(pred, gt)
        sel = self._select(p.shape, mask_camera, mask_lidar)
        n = 1 if p.dim() == 3 else int(p.shape[0])
        p = p.long()
        g = g.long()
        if sel is not None:
            counted = sel.reshape(n, -1).sum(1)
            p, g = p[sel], g[sel]
        else:
            counted = torch.full((n,), p[0].numel() if p.dim() == 4 else p.numel(),
                                 dtype=torch.int64)
            p, g = p.reshape(-1), g.reshape(-1)
        if p.numel():
            check_label_range(p, g)
            self.confusion += torch.bincount(g * NUM_CLASSES + p, minlength=NUM_CLASSES ** 2
                                             ).view(NUM_CLASSES, NUM_CLASSES)
        self.num_samples += n
        return counted

    def merge(self, other: OccupancyMetric) -> OccupancyMetric:
        """Add another metric's counts into this one (same mask mode); returns self."""
        if other.mask != self.mask:
            raise GausstrError(f"metric: cannot merge mask '{other.mask}' into '{self.mask}'")
        self.confusion += other.confusion
        self.num_samples += other.num_samples
        return self

    def all_reduce(self) -> OccupancyMetric:
        """Sum the counts over all ranks of the default ``torch.distributed`` group (no-op when
        it is not initialised). Every rank ends with the global counts; returns self."""
        buf = all_reduce_sum(torch.cat([
            self.confusion.reshape(-1), torch.tensor([self.num_samples], dtype=torch.int64)]))
        self.confusion = buf[:-1].reshape(NUM_CLASSES, NUM_CLASSES).clone()
        self.num_samples = int(buf[-1])
        return self

    def compute(self) -> dict:
        """``{"miou", "miou_15", "iou", "per_class": {name: iou}, "num_voxels", "num_samples",
        "mask", "protocols"}``; IoUs in percent (NaN for a class never seen nor predicted)."""
        out = metrics_from_confusion(self.confusion)
        out["num_samples"] = self.num_samples
        out["mask"] = self.mask
        out["protocols"] = {"miou": PROTOCOL_17, "miou_15": PROTOCOL_15,
                            "iou": "geometric IoU, occupied vs free"}
        return out

    def state_dict(self) -> dict:
        return {"mask": self.mask, "confusion": self.confusion.clone(),
                "num_samples": self.num_samples}

    def load_state_dict(self, state: dict) -> None:
        self.mask = state["mask"]
        self.confusion = state["confusion"].clone().to(torch.int64)
        self.num_samples = int(state["num_samples"])

    def table(self, title: str | None = None) -> str:
        return format_table(self.compute(), title=title)


def _fmt(v: float) -> str:
    return "nan" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


TABLE_WIDTH = 100  # the tables fit a terminal of this many columns


def format_table(results: dict | list[tuple[str, dict]], title: str | None = None) -> str:
    """A text table of one or more ``compute()`` dicts that fits :data:`TABLE_WIDTH` columns.

    First the summary, one line per method: IoU, mIoU over 17 classes (GaussTR's protocol) and
    over 15 classes (the peers' protocol); then the per-class IoU block, one line per class
    (all 17 semantic classes, in Occ3D order; the two only mIoU17 counts are marked ``*``), one
    column per method (numbered ``[1]``, ``[2]``, ... when the names do not fit); then what the
    columns mean. ``results`` is one ``compute()`` dict or a list of ``(method name, dict)``."""
    rows = [("", results)] if isinstance(results, dict) else list(results)
    rows = [(name or "result", r) for name, r in rows]
    lines = [title] if title else []
    mw = min(max([6] + [len(n) for n, _ in rows]), TABLE_WIDTH - 30)
    many = len(rows) > 1
    tag = [f"[{i + 1}] " if many else "" for i in range(len(rows))]
    tw = max(len(t) for t in tag)
    lines.append(f"{'':<{tw}}{'method':<{mw}}  {'IoU':>7}  {'mIoU17':>7}  {'mIoU15':>7}")
    for t, (name, r) in zip(tag, rows):
        short = name if len(name) <= mw else name[:mw - 3] + "..."
        lines.append(f"{t:<{tw}}{short:<{mw}}  {_fmt(r['iou']):>7}  {_fmt(r['miou']):>7}  "
                     f"{_fmt(r['miou_15']):>7}")
    # per-class block: classes down, methods across
    cw = 22
    heads = [n for n, _ in rows]
    colw = max(7, max(len(h) for h in heads))
    if cw + len(rows) * (colw + 2) > TABLE_WIDTH:
        heads = [f"[{i + 1}]" for i in range(len(rows))]
        colw = 7
    lines.append("")
    lines.append(f"{'IoU per class':<{cw}}" + "".join(f"  {h:>{colw}}" for h in heads))
    for c in SEMANTIC_CLASSES:
        name = OCC3D_CLASSES[c] + (" *" if c in (OTHERS, OTHER_FLAT) else "")
        lines.append(f"{name:<{cw}}" + "".join(f"  {_fmt(r['per_class'][OCC3D_CLASSES[c]]):>{colw}}"
                                              for _, r in rows))
    lines.append("")
    mask = rows[0][1].get("mask") if rows else None
    voxels = f"voxels under mask_{mask}" if mask and mask != "none" else "all voxels"
    lines += ["mIoU17: mean IoU over the 17 classes 0..16 (GaussTR's protocol).",
              "mIoU15: mean IoU over 15 classes, without the two marked * (SelfOcc, OccNeRF, "
              "GaussianOcc).",
              f"IoU: geometric, occupied vs free. Values in %, {voxels}; nan: a class neither",
              "in the ground truth nor predicted."]
    return "\n".join(lines)


def _jsonable(v):
    if isinstance(v, float) and math.isnan(v):
        return None
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    return v


def write_json(path: str | os.PathLike, results: dict) -> Path:
    """Write ``results`` as JSON atomically (NaN becomes null); returns the path."""
    from ..atomic import atomic_write_text

    return atomic_write_text(path, json.dumps(_jsonable(results), indent=2, allow_nan=False)
                             + "\n")

