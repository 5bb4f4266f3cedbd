"""The viewer's layers as a rerun recording (``.rrd``; the ``rerun`` extra, rerun-sdk).

:func:`write_rerun` logs, in the ego frame (metres, z up), one entity per layer, so each can be
shown or hidden in the rerun viewer:

- ``world/prediction/<class>`` and ``world/ground_truth/<class>``: the occupied voxels as
  boxes, one entity per Occ3D class, in its colour; ``world/<grid>/outside_mask``: those
  outside the scored mask;
- ``world/gaussians``: ellipsoids at the means with the scales and rotations, coloured by class,
  alpha the opacity;
- ``world/ego``: the ego car; ``world/cameras/<name>``: each camera's pose and pinhole, with its
  image under ``.../image``;
- ``world/query/<prompt>``: the voxels above ``query_threshold`` of each queried prompt.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from ..classes import FREE, OCC3D_CLASSES, OCC3D_COLORS, OCC3D_RANGE
from ..errors import GausstrError
from .viewer import _centres, _np

__all__ = ["write_rerun"]


def _rerun():
    try:
        import rerun as rr
    except ImportError:
        raise GausstrError("the rerun export needs rerun-sdk: pip install 'gausstr[rerun]' (or "
                           "pip install rerun-sdk)") from None
    return rr


def write_rerun(path, *, prediction=None, ground_truth=None, mask=None,
                gaussians: dict | None = None, cam2ego=None, cam2img=None,
                image_size: Sequence[int] | None = None, images=None,
                camera_names: Sequence[str] | None = None, queries: dict | None = None,
                vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
                query_threshold: float = 0.05) -> Path:
    """Write the layers of one sample (module docstring) to the rerun file ``path``.

    Arguments as :func:`gausstr.viz.viewer.write_viewer`, plus ``gaussians["quats"] [N, 4]``
    (w, x, y, z; optional), ``images`` ``[V, 3, H, W]`` RGB in [0, 1] (optional) and the
    ``camera_names``. Returns ``path`` (written to a temporary name, then renamed).
    """
    rr = _rerun()
    if prediction is None and ground_truth is None and not gaussians and not queries:
        raise GausstrError("write_rerun: nothing to log; give a prediction, the ground truth, "
                           "Gaussians or query activations")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        rec = rr.RecordingStream("gausstr")
        rec.save(str(tmp))
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        half = [voxel_size / 2] * 3
        m = None if mask is None else _np(mask, "mask", 3).astype(bool)
        for name, grid in (("prediction", prediction), ("ground_truth", ground_truth)):
            if grid is None:
                continue
            sem = _np(grid, name, 3).astype(np.int64)
            occ = sem < FREE
            inside = occ if m is None else occ & m
            for c in np.unique(sem[inside]).tolist():
                xyz = _centres(np.argwhere(inside & (sem == c)), vol_range, voxel_size)
                rec.log(f"world/{name}/{OCC3D_CLASSES[c]}",
                        rr.Boxes3D(centers=xyz, half_sizes=np.tile(half, (len(xyz), 1)),
                                   colors=np.tile(OCC3D_COLORS[c], (len(xyz), 1)).astype(np.uint8),
                                   fill_mode="solid"), static=True)
            if m is not None and (occ & ~m).any():
                xyz = _centres(np.argwhere(occ & ~m), vol_range, voxel_size)
                rec.log(f"world/{name}/outside_mask",
                        rr.Points3D(xyz, radii=voxel_size / 4, colors=[190, 190, 190]), static=True)
        if gaussians:
            means = _np(gaussians["means"], "gaussian means", 2).astype(np.float32)
            scales = _np(gaussians["scales"], "gaussian scales", 2).astype(np.float32)
            op = np.clip(_np(gaussians["opacities"], "gaussian opacities", 1), 0, 1)
            lab = _np(gaussians["labels"], "gaussian labels", 1).astype(np.int64)
            rgba = np.concatenate([np.asarray(OCC3D_COLORS, np.uint8)[lab],
                                   (255 * op).astype(np.uint8)[:, None]], 1)
            kw = {}
            if gaussians.get("quats") is not None:
                q = _np(gaussians["quats"], "gaussian quats", 2).astype(np.float32)
                kw["quaternions"] = np.concatenate([q[:, 1:], q[:, :1]], 1)  # rerun: x, y, z, w
            rec.log("world/gaussians", rr.Ellipsoids3D(centers=means, half_sizes=scales,
                                                       colors=rgba, **kw), static=True)
        rec.log("world/ego", rr.Boxes3D(centers=[[0.0, 0.0, 0.8]], half_sizes=[[2.25, 1.0, 0.8]],
                                        colors=[[60, 60, 60]], labels=["ego"]), static=True)
        if cam2ego is not None and cam2img is not None and image_size is not None:
            T = _np(cam2ego, "cam2ego", 3).astype(np.float64)
            K = _np(cam2img, "cam2img", 3).astype(np.float64)[:, :3, :3]
            imgs = None if images is None else _np(images, "images", 4)
            for v in range(T.shape[0]):
                name = camera_names[v] if camera_names else f"cam{v}"
                ent = f"world/cameras/{name}"
                rec.log(ent, rr.Transform3D(translation=T[v, :3, 3], mat3x3=T[v, :3, :3]),
                        static=True)
                rec.log(ent, rr.Pinhole(image_from_camera=K[v],
                                        resolution=[int(image_size[1]), int(image_size[0])]),
                        static=True)
                if imgs is not None:
                    rgb = (np.clip(imgs[v].transpose(1, 2, 0), 0, 1) * 255).astype(np.uint8)
                    rec.log(f"{ent}/image", rr.Image(rgb), static=True)
        for q, act in (queries or {}).items():
            a = _np(act, f"query activation '{q}'", 3)
            idx = np.argwhere(a > query_threshold)
            val = a[tuple(idx.T)]
            col = np.stack([255 * val, 120 * val, 255 * (1 - val)], 1).astype(np.uint8)
            rec.log(f"world/query/{q.replace('/', '_')}",
                    rr.Points3D(_centres(idx, vol_range, voxel_size), radii=voxel_size / 2.5,
                                colors=col), static=True)
        rec.flush()
        rec.disconnect()
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # nothing half-written is left
        raise
    return path
