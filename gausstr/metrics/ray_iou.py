"""RayIoU, the ray-based occupancy metric of SparseOcc (Liu et al., CVPR 2024), in pure PyTorch.

Voxel mIoU rewards thick surfaces and cannot see depth errors along a line of sight. RayIoU
casts a synthetic lidar pattern from a few origins per sample through both the prediction and
the ground truth and compares, per ray, the class of the first occupied voxel and the distance
at which the ray leaves it.

Definition (as SparseOcc's ``ray_metrics.py`` / ``ego_pose_dataset.py`` compute it):

- Rays (:func:`lidar_rays`): pitch angles ``-(pi/2 - atan(k + 1))`` for ``k = 0..9``, then the
  last step is repeated until the angle reaches 0.21 rad (44 pitches); azimuths 0..359 degrees
  in 1-degree steps; 44 x 360 = 15,840 unit directions ``(cos p cos a, cos p sin a, sin p)``.
- Origins (:func:`ray_origins`): the lidar position at every key frame of the sample's scene,
  expressed in the sample's ego frame, kept where ``|x| < 39`` and ``|y| < 39`` m; more than 8
  are thinned to 8 by ``round(linspace(0, n - 1, 8))``.
- Traversal (:func:`traverse`): Amanatides-Woo voxel walk from the origin's own voxel; the first
  voxel whose label is not free (17) is the hit: its label, and the distance (metres) at which
  the ray leaves that voxel. A ray that hits nothing reports free and the distance at which it
  leaves the grid. Ties between axes step z first, then y, then x (as the reference kernel).
- Metric (:class:`RayIoU`): only rays whose ground-truth ray hits something count. For
  ``t in (1, 2, 4)`` m a ray is a true positive of class ``c`` when both rays hit class ``c``
  and ``|d_pred - d_gt| < t``. Per-class IoU ``TP / (N_gt + N_pred - TP)`` over all rays of all
  samples (classes 0..16); ``RayIoU@t`` = NaN-mean over classes; ``RayIoU`` = mean of the three.

Deliberate differences from the reference CUDA kernel: the origin's voxel is ``floor`` of its
grid coordinate (the kernel truncates toward zero; identical for origins inside the grid), and a
ray that never enters the grid reports free at distance -1 (the kernel leaves such rays at
voxel (0, 0, 0)); neither case arises for origins inside the grid.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np
import torch

from ..classes import FREE, NUM_CLASSES, OCC3D_CLASSES, OCC3D_RANGE, VOXEL_SIZE
from ..distributed import all_reduce_sum
from ..errors import GausstrError
from .labels import check_label_range, label_pair, to_tensor

__all__ = [
    "RayIoU", "lidar_rays", "lidar_pitches", "traverse", "ray_origins", "split_ray_origins",
    "select_origins", "format_ray_table", "THRESHOLDS", "ORIGIN_LIMIT", "MAX_ORIGINS",
]

THRESHOLDS = (1.0, 2.0, 4.0)  # metres
ORIGIN_LIMIT = 39.0  # |x|, |y| < 39 m in the sample's ego frame
MAX_ORIGINS = 8


# ---------------------------------------------------------------------------------------------
# rays and origins


def lidar_pitches() -> list[float]:
    """The 44 pitch angles (radians, ascending from -pi/4 to just above 0.21)."""
    pitches = [-(math.pi / 2 - math.atan(k + 1)) for k in range(10)]
    while pitches[-1] < 0.21:
        pitches.append(pitches[-1] + (pitches[-1] - pitches[-2]))
    return pitches


def lidar_rays(dtype: torch.dtype = torch.float64, device: str | torch.device = "cpu"
               ) -> torch.Tensor:
    """Unit ray directions ``[15840, 3]`` (ego axes, pitch-major: ray ``i`` has pitch
    ``i // 360`` and azimuth ``i % 360`` degrees)."""
    p = torch.tensor(lidar_pitches(), dtype=torch.float64)[:, None]
    a = torch.deg2rad(torch.arange(360, dtype=torch.float64))[None, :]
    d = torch.stack([torch.cos(p) * torch.cos(a), torch.cos(p) * torch.sin(a),
                     torch.sin(p).expand(-1, 360)], -1)
    return d.reshape(-1, 3).to(dtype=dtype, device=device)


def select_origins(origins, limit: float = ORIGIN_LIMIT, max_origins: int = MAX_ORIGINS
                   ) -> torch.Tensor:
    """Apply SparseOcc's origin rule to candidate origins ``[n, 3]`` (metres, sample ego frame,
    in scene order): keep ``|x| < limit`` and ``|y| < limit``; if more than ``max_origins``
    remain keep those at ``round(linspace(0, n - 1, max_origins))``. Returns ``[O, 3]``
    float64 (``O <= max_origins``)."""
    o = torch.as_tensor(np.asarray(origins, dtype=np.float64)).reshape(-1, 3)
    o = o[(o[:, 0].abs() < limit) & (o[:, 1].abs() < limit)]
    if o.shape[0] > max_origins:
        idx = np.round(np.linspace(0, o.shape[0] - 1, max_origins)).astype(np.int64)
        o = o[torch.from_numpy(idx)]
    return o


def _pose(sample: dict, key: str) -> np.ndarray:
    m = sample.get(key)
    if m is None and key == "lidar_ego2global":
        m = sample.get("ego2global")
    if m is None:
        if key == "lidar2ego":
            raise GausstrError(f"RayIoU: sample '{sample.get('token', '?')}' has no 'lidar2ego' "
                               "pose in the sample index; re-create the index (gausstr synth / "
                               "gausstr prepare) or pass the origins to RayIoU.update()")
        raise GausstrError(f"RayIoU: sample '{sample.get('token', '?')}' has no ego pose "
                           "('lidar_ego2global' / 'ego2global') in the sample index")
    try:
        m = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError):
        m = np.zeros(0)
    if m.shape != (4, 4):
        raise GausstrError(f"RayIoU: sample '{sample.get('token', '?')}': '{key}' must be 4x4, "
                           f"got {list(m.shape)}")
    if not np.isfinite(m).all():
        raise GausstrError(f"RayIoU: sample '{sample.get('token', '?')}': its '{key}' pose in the "
                           "sample index holds NaN or infinite values; fix the index (re-create "
                           "it with gausstr synth / gausstr prepare)")
    return m


def ray_origins(sample: dict, scene_samples: Sequence[dict]) -> torch.Tensor:
    """Ray origins ``[O, 3]`` (float64 metres, the sample's ego frame) of one sample.

    Args:
        sample: an index sample (``gausstr.data.load_index``) with ``lidar_ego2global`` (ego
            pose at the lidar time; falls back to ``ego2global``) and ``lidar2ego`` (4x4).
        scene_samples: the key frames of the sample's scene (the sample included), in time
            order (as in the index: sorted by ``frame`` / ``timestamp``).
    Returns:
        the lidar position of every frame of ``scene_samples`` in the sample's ego frame,
        filtered and thinned by :func:`select_origins`.
    """
    ego_from_global = np.linalg.inv(_pose(sample, "lidar_ego2global"))
    cands = []
    for s in scene_samples:
        if s is sample or s.get("token") == sample.get("token"):
            pos = _pose(sample, "lidar2ego")[:3, 3]  # the sample's own lidar, exactly
        else:
            lidar2global = _pose(s, "lidar_ego2global") @ _pose(s, "lidar2ego")
            pos = (ego_from_global @ lidar2global[:, 3])[:3]
        cands.append(pos)
    if not cands:
        cands = [_pose(sample, "lidar2ego")[:3, 3]]
    return select_origins(np.stack(cands))


def split_ray_origins(samples: Sequence[dict]) -> dict[str, torch.Tensor]:
    """``{token: origins [O, 3]}`` for every sample of a split (``load_index`` output); the
    scene's key frames are the split's samples with the same ``scene_name`` (SparseOcc uses the
    evaluated split's infos), ordered by ``(frame, timestamp)``."""
    scenes: dict[str, list[dict]] = {}
    for s in samples:
        scenes.setdefault(s.get("scene_name", ""), []).append(s)
    for v in scenes.values():
        v.sort(key=lambda s: (s.get("frame", 0), s.get("timestamp", 0)))
    return {s["token"]: ray_origins(s, scenes[s.get("scene_name", "")]) for s in samples}


# ---------------------------------------------------------------------------------------------
# traversal


def traverse(grids: torch.Tensor, origins: torch.Tensor, dirs: torch.Tensor,
             vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float | Sequence[float] =
             VOXEL_SIZE, free: int = FREE, max_steps: int | None = None,
             dtype: torch.dtype = torch.float64, chunk: int = 1 << 18
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cast every ray from every origin through each grid (Amanatides-Woo voxel walk).

    All rays of all origins are stepped together, one voxel boundary per iteration, on the
    device of ``grids``; rays that have finished in every grid are dropped as they finish.

    Args:
        grids: integer labels ``[G, X, Y, Z]`` (or ``[X, Y, Z]``) over ``vol_range``; ``free``
            marks empty voxels. The G grids share the rays (e.g. prediction and ground truth).
        origins: ``[O, 3]`` ray origins in metres (same frame as ``vol_range``).
        dirs: ``[R, 3]`` unit ray directions.
        vol_range: ``(x0, y0, z0, x1, y1, z1)`` metres; voxel_size: metres (scalar or per axis).
        max_steps: cap on the boundary crossings per ray (default ``X + Y + Z + 3`` when every
            origin is inside the grid, else 1000 as the reference kernel).
        dtype: float type of the walk (float64 default; float32 is faster on GPUs).
        chunk: rays stepped at once (bounds memory: about 200 bytes a ray).
    Returns:
        ``labels [G, O, R]`` int64 (label of the first non-free voxel, else ``free``),
        ``dist [G, O, R]`` (metres, ``dtype``: where the ray leaves that voxel, or leaves the
        grid when nothing is hit; -1 for a ray that never enters the grid) and
        ``voxel [G, O, R, 3]`` int64 (the reported voxel; -1 when never inside).
    """
    if grids.dim() == 3:
        grids = grids[None]
    if grids.dim() != 4:
        raise GausstrError(f"RayIoU: grids must be [G, X, Y, Z] or [X, Y, Z], got "
                           f"{list(grids.shape)}")
    dev = grids.device
    G, X, Y, Z = grids.shape
    origins = torch.as_tensor(origins).to(device=dev, dtype=dtype).reshape(-1, 3)
    dirs = torch.as_tensor(dirs).to(device=dev, dtype=dtype).reshape(-1, 3)
    O, R = origins.shape[0], dirs.shape[0]
    lo = torch.tensor(vol_range[:3], dtype=dtype, device=dev)
    vs = torch.as_tensor(voxel_size, dtype=dtype, device=dev).expand(3).clone()
    size = torch.tensor([X, Y, Z], device=dev)
    inside0 = ((origins - lo) >= 0).all() and ((origins - lo) < vs * size.to(dtype)).all()
    if max_steps is None:
        max_steps = X + Y + Z + 3 if bool(inside0) else 1000
    flat = grids.reshape(G, -1).long()
    N = O * R
    labels = torch.full((G, N), free, dtype=torch.long, device=dev)
    dist = torch.full((G, N), -1.0, dtype=dtype, device=dev)
    voxel = torch.full((G, N, 3), -1, dtype=torch.long, device=dev)
    for start in range(0, N, chunk):
        ids = torch.arange(start, min(N, start + chunk), device=dev)
        _walk(flat, (X, Y, Z), origins[ids // R], dirs[ids % R], lo, vs, free, max_steps,
              ids, labels, dist, voxel)
    return labels.view(G, O, R), dist.view(G, O, R), voxel.view(G, O, R, 3)


def _walk(flat, shape, o, d, lo, vs, free, max_steps, ids, labels, dist, voxel) -> None:
    """Walk rays ``o + t d`` (``[n, 3]``); writes results at ``ids`` of ``labels`` / ``dist`` /
    ``voxel`` (``[G, N(, 3)]``, pre-filled with the never-inside answer ``free`` / -1 / -1).

    A grid without a hit keeps ``free`` as its label (every voxel it crossed was free); its
    distance / voxel are those of the step on which the ray leaves the grid."""
    dev, dtype = o.device, o.dtype
    G = flat.shape[0]
    X, Y, Z = shape
    size = torch.tensor([X, Y, Z], device=dev)
    stride = torch.tensor([Y * Z, Z, 1], device=dev)
    v = torch.floor((o - lo) / vs).long()
    step = torch.where(d >= 0, 1, -1)
    inf = torch.tensor(math.inf, dtype=dtype, device=dev)
    nz = d != 0
    safe = torch.where(nz, d, torch.ones_like(d))
    bound = lo + (v + (step > 0).long()).to(dtype) * vs
    tmax = torch.where(nz, (bound - o) / safe, inf)
    tdelta = torch.where(nz, vs / safe.abs(), inf)
    done = torch.zeros(G, o.shape[0], dtype=torch.bool, device=dev)  # hit found in grid g
    inside = ((v >= 0) & (v < size)).all(1)
    alive = torch.ones_like(inside)  # finished rays stay in the arrays until the next compaction
    # axis order for ties: z wins over y over x (the reference kernel's comparisons)
    order = torch.tensor([2, 1, 0], device=dev)
    axes = torch.arange(3, device=dev)
    for it in range(max_steps + 1):
        if ids.numel() == 0:
            break
        last = it == max_steps
        axis = order[tmax[:, order].argmin(1)]  # argmin takes the first minimum: z, y, x
        t_exit = tmax.gather(1, axis[:, None])[:, 0]
        lin = (v.clamp(min=0).minimum(size - 1) * stride).sum(1)
        lab = flat.index_select(1, lin)  # [G, n]: the voxel being left
        hit = (lab != free) & (inside & alive)[None, :] & ~done
        if hit.any():
            gi, ri = hit.nonzero(as_tuple=True)
            labels[gi, ids[ri]] = lab[gi, ri]
            dist[gi, ids[ri]] = t_exit[ri]
            voxel[gi, ids[ri]] = v[ri]
            done = done | hit
        one = axis[:, None] == axes
        v_next = v + torch.where(one, step, 0)
        now_in = ((v_next >= 0) & (v_next < size)).all(1)
        away = (((v_next < 0) & (step < 0)) | ((v_next >= size) & (step > 0))).any(1)
        # finished: hit in every grid, left the grid, or outside and moving away along some
        # axis (it can never enter); on the last allowed step, everything
        fin = done.all(0) | (inside & ~now_in) | (~inside & ~now_in & away)
        fin = alive if last else fin & alive
        miss = ~done & (fin & inside)[None, :]  # no hit: report the voxel being left
        if miss.any():
            gi, ri = miss.nonzero(as_tuple=True)
            dist[gi, ids[ri]] = t_exit[ri]
            voxel[gi, ids[ri]] = v[ri]
        alive = alive & ~fin
        n_alive = int(alive.sum())
        if n_alive == 0:
            break
        if n_alive < 0.75 * alive.numel():  # compact: drop the finished rays
            k = alive.nonzero()[:, 0]
            ids, v_next, tmax, tdelta, step = (ids[k], v_next[k], tmax[k], tdelta[k], step[k])
            done, now_in, one = done[:, k], now_in[k], one[k]
            alive = torch.ones_like(now_in)
        tmax = torch.where(one, tmax + tdelta, tmax)
        v, inside = v_next, now_in


# ---------------------------------------------------------------------------------------------
# the metric


def _tensor(x, name: str) -> torch.Tensor:
    return to_tensor(x, name, "RayIoU", cpu=False)


class RayIoU:
    """Accumulating RayIoU (SparseOcc's definition; see the module docstring).

    Args:
        device: where the rays are cast (default: the device of the labels passed to
            ``update``; ``"cuda"`` to cast CPU labels on the GPU).
        thresholds: distance thresholds in metres (default 1, 2, 4).
        dtype: float type of the traversal (float64 default).

    ``update(pred, gt, origins)``: integer labels ``[B, 200, 200, 16]`` or unbatched
    ``[200, 200, 16]`` (0..17, 17 = free; no visibility mask, as SparseOcc), and per sample
    origins ``[O, 3]`` (metres, the sample's ego frame): a tensor ``[O, 3]`` for an unbatched
    sample, a list of B such tensors or a tensor ``[B, O, 3]`` for a batch (see
    :func:`ray_origins` to compute them from the sample index). ``compute()`` returns percent.
    """

    def __init__(self, device: str | torch.device | None = None,
                 thresholds: Sequence[float] = THRESHOLDS, dtype: torch.dtype = torch.float64):
        self.device = torch.device(device) if device is not None else None
        self.thresholds = tuple(float(t) for t in thresholds)
        self.dtype = dtype
        self._rays: dict[tuple, torch.Tensor] = {}
        self.reset()

    def reset(self) -> None:
        T = len(self.thresholds)
        self.gt_count = torch.zeros(NUM_CLASSES, dtype=torch.int64)
        self.pred_count = torch.zeros(NUM_CLASSES, dtype=torch.int64)
        self.tp = torch.zeros(T, NUM_CLASSES, dtype=torch.int64)
        self.num_samples = 0
        self.num_rays = 0

    def rays(self, device: torch.device) -> torch.Tensor:
        key = (str(device), self.dtype)
        if key not in self._rays:
            self._rays[key] = lidar_rays(self.dtype, device)
        return self._rays[key]

    def cast(self, pred, gt, origins) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                               torch.Tensor]:
        """Cast one sample: ``pred`` / ``gt`` ``[X, Y, Z]``, ``origins`` ``[O, 3]``. Returns
        ``(pred_label, pred_dist, gt_label, gt_dist)``, each ``[O * 15840]`` (CPU; dist in
        metres), before the ground-truth hit filter."""
        p = _tensor(pred, "pred")
        g = _tensor(gt, "gt")
        dev = self.device or p.device
        grids = torch.stack([p.to(dev).long(), g.to(dev).long()])
        lab, dist, _ = traverse(grids, _tensor(origins, "origins"), self.rays(dev),
                                dtype=self.dtype)
        lab, dist = lab.reshape(2, -1).cpu(), dist.reshape(2, -1).cpu()
        return lab[0], dist[0], lab[1], dist[1]

    def update(self, pred, gt, origins) -> None:
        """Add samples (see the class docstring for the shapes)."""
        p, g = label_pair(pred, gt, "RayIoU", cpu=False)
        if p.dim() == 3:
            p, g = p[None], g[None]
            origins = [origins]
        if isinstance(origins, (torch.Tensor, np.ndarray)) and np.ndim(origins) == 2:
            origins = [origins]
        origins = list(origins)
        if len(origins) != p.shape[0]:
            raise GausstrError(f"RayIoU: {p.shape[0]} samples but {len(origins)} origin sets; "
                               "pass one [O, 3] tensor of origins per sample")
        for b in range(p.shape[0]):
            o = _tensor(origins[b], "origins")
            if o.dim() != 2 or o.shape[-1] != 3:
                raise GausstrError(f"RayIoU: origins must be [O, 3] metres per sample, got "
                                   f"{list(o.shape)}")
            check_label_range(p[b], g[b], "RayIoU")
            self.num_samples += 1
            if o.shape[0] == 0:
                continue
            pl, pd, gl, gd = self.cast(p[b], g[b], o)
            keep = gl != FREE
            pl, pd, gl, gd = pl[keep], pd[keep], gl[keep], gd[keep]
            self.num_rays += int(keep.sum())
            self.gt_count += torch.bincount(gl, minlength=NUM_CLASSES)
            self.pred_count += torch.bincount(pl, minlength=NUM_CLASSES)
            same = pl == gl
            err = (pd - gd).abs()
            for j, t in enumerate(self.thresholds):
                self.tp[j] += torch.bincount(gl[same & (err < t)], minlength=NUM_CLASSES)

    def merge(self, other: RayIoU) -> RayIoU:
        """Add another metric's counts into this one; returns self."""
        if other.thresholds != self.thresholds:
            raise GausstrError("RayIoU: cannot merge metrics with different thresholds")
        self.gt_count += other.gt_count
        self.pred_count += other.pred_count
        self.tp += other.tp
        self.num_samples += other.num_samples
        self.num_rays += other.num_rays
        return self

    def all_reduce(self) -> RayIoU:
        """Sum the counts over the ranks of the default ``torch.distributed`` group (no-op when
        it is not initialised); returns self."""
        buf = all_reduce_sum(torch.cat([self.gt_count, self.pred_count, self.tp.reshape(-1),
                                        torch.tensor([self.num_samples, self.num_rays])]))
        K = NUM_CLASSES
        self.gt_count, self.pred_count = buf[:K].clone(), buf[K:2 * K].clone()
        self.tp = buf[2 * K:-2].reshape(len(self.thresholds), K).clone()
        self.num_samples, self.num_rays = int(buf[-2]), int(buf[-1])
        return self

    def compute(self) -> dict:
        """``{"ray_iou", "ray_iou@1", "ray_iou@2", "ray_iou@4", "per_class": {name:
        {"ray_iou@1", "ray_iou@2", "ray_iou@4", "ray_iou"}}, "num_rays", "num_samples"}``
        in percent (NaN for a class neither hit in the ground truth nor predicted)."""
        gt = self.gt_count.double().numpy()[:FREE]
        pr = self.pred_count.double().numpy()[:FREE]
        tp = self.tp.double().numpy()[:, :FREE]
        union = gt[None] + pr[None] - tp
        with np.errstate(divide="ignore", invalid="ignore"):
            iou = np.where(union > 0, tp / np.where(union > 0, union, 1.0), np.nan) * 100.0
        names = [f"ray_iou@{t:g}" for t in self.thresholds]
        per_t = [float(np.nanmean(iou[j])) if np.isfinite(iou[j]).any() else math.nan
                 for j in range(len(self.thresholds))]
        out: dict = {"ray_iou": float(np.mean(per_t)) if per_t else math.nan}
        out.update(dict(zip(names, per_t)))
        per_class = {}
        for c in range(FREE):
            row = {n: float(iou[j, c]) for j, n in enumerate(names)}
            row["ray_iou"] = float(np.mean(iou[:, c]))
            per_class[OCC3D_CLASSES[c]] = row
        out["per_class"] = per_class
        out["num_rays"] = self.num_rays
        out["num_samples"] = self.num_samples
        out["thresholds"] = list(self.thresholds)
        return out

    def state_dict(self) -> dict:
        return {"thresholds": list(self.thresholds), "gt_count": self.gt_count.clone(),
                "pred_count": self.pred_count.clone(), "tp": self.tp.clone(),
                "num_samples": self.num_samples, "num_rays": self.num_rays}

    def load_state_dict(self, state: dict) -> None:
        self.thresholds = tuple(float(t) for t in state["thresholds"])
        self.gt_count = state["gt_count"].clone().long()
        self.pred_count = state["pred_count"].clone().long()
        self.tp = state["tp"].clone().long()
        self.num_samples = int(state["num_samples"])
        self.num_rays = int(state["num_rays"])

    def table(self, title: str | None = None) -> str:
        """SparseOcc-style text table (see :func:`format_ray_table`)."""
        return format_ray_table(self.compute(), title=title)


def format_ray_table(r: dict, title: str | None = None) -> str:
    """A text table of a ``RayIoU.compute()`` dict: per class RayIoU@1/@2/@4, then the means."""
    names = [f"ray_iou@{t:g}" for t in r.get("thresholds", THRESHOLDS)]

    def f(v):
        return "         nan" if v is None or v != v else f"{v:12.2f}"

    lines = [title] if title else []
    lines.append(f"{'RayIoU class':<22}" + "".join(f"{n:>12}" for n in names))
    for c, row in r["per_class"].items():
        lines.append(f"{c:<22}" + "".join(f(row[n]) for n in names))
    lines.append(f"{'MEAN':<22}" + "".join(f(r[n]) for n in names))
    lines.append(f"RayIoU {f(r['ray_iou']).strip()} ({r['num_rays']} rays, {r['num_samples']} "
                 "samples; SparseOcc protocol, no visibility mask; values in %)")
    return "\n".join(lines)
