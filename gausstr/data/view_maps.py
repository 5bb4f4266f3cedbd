"""A camera view's per-pixel maps and feature grid, checked and mapped through the augmentation.

Used by :class:`gausstr.data.OccDataset` (see :mod:`gausstr.data.dataset` for the pipeline):

- :func:`_nearest` resamples a per-pixel map (depth, segmentation) through ``img_aug_mat``
  with nearest neighbour (0 outside the original image); :func:`_map_scale` maps a stored map
  at a scaled size (same aspect ratio) to original image pixels; :func:`_plane` checks a map
  is ``[H, W]`` (``[1, H, W]`` squeezed);
- :func:`_mask_non_finite` masks NaN / -inf depth pixels (an error in evaluation) and
  :func:`_check_depth_range` reports a depth map with no pixel in ``(0, model.depth_max)``;
- :func:`_resample_features` maps stored VFM features ``[C, h0, w0]`` onto the augmented
  image's patch grid (exact copies when cell centres coincide, else bilinear), with the grid
  geometry :func:`_read_feature_grids` reads from ``features.json``.

Every problem is a :class:`GausstrError` (or a warning in training) naming the file.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..errors import GausstrError
from .files import open_regular, something_there


def _nearest(arr: np.ndarray, A: np.ndarray, out_size: tuple[int, int]) -> np.ndarray:
    """Resample ``arr [H0, W0]`` through the pixel map ``A`` with nearest neighbour (0 outside)."""
    H, W = out_size
    M = A[:2, :2]
    t = A[:2, 3]
    v, u = np.meshgrid(np.arange(H) + 0.5, np.arange(W) + 0.5, indexing="ij")
    src = np.linalg.solve(M, np.stack([u.ravel() - t[0], v.ravel() - t[1]]))
    ui, vi = np.floor(src[0] + 1e-9).astype(np.int64), np.floor(src[1] + 1e-9).astype(np.int64)
    ok = (ui >= 0) & (ui < arr.shape[1]) & (vi >= 0) & (vi < arr.shape[0])
    out = np.zeros(H * W, dtype=arr.dtype)
    out[ok] = arr[vi[ok], ui[ok]]
    return out.reshape(H, W)


def _mask_non_finite(depth: np.ndarray, what: str, path: Path, cam,
                     strict: bool = False) -> np.ndarray:
    """``depth [H0, W0]`` (metres) with its NaN and -inf pixels set to 0, i.e. masked: no depth
    there (+inf stays: sky). Warns, naming the file and camera, when no pixel is valid.
    Masked here, where the maps enter, because the depth also places the Gaussians (a NaN
    depth gives NaN Gaussians and NaN gradients, whatever the loss masks). ``strict``
    (evaluation, which would score Gaussians placed at masked depths): such pixels are an
    error naming the file instead."""
    ok = ~(np.isnan(depth) | np.isneginf(depth))
    if ok.all():
        return depth
    if strict:
        raise GausstrError(f"{what} map {path} (camera {cam.get('name', '?')}) holds "
                           f"{int((~ok).sum())} NaN / -inf pixels; recompute it (evaluation "
                           "does not mask them)")
    if not (ok & np.isfinite(depth)).any():
        import warnings

        warnings.warn(f"{what} map {path} (camera {cam.get('name', '?')}) has no finite value "
                      f"(NaN/inf everywhere); the view gets no {what} supervision: recompute it",
                      stacklevel=3)
    return np.where(ok, depth, np.zeros((), depth.dtype))


def _check_depth_range(depth: np.ndarray, path: Path, cam, depth_max: float,
                       strict: bool = False) -> None:
    """Warn (``strict``, evaluation: GausstrError), naming the file and camera, when the masked
    depth map ``[H0, W0]`` (metres, >= 0) has no pixel in ``(0, depth_max)``: every pixel 0 (no
    value) or at / beyond the depth range (sky), e.g. 1e30 everywhere -- no depth supervision
    at all, and Gaussians placed from nothing."""
    if ((depth > 0) & (depth < depth_max)).any():
        return
    top = float(depth.max())
    why = ("every pixel is 0 (no value)" if top == 0 else
           f"no pixel lies between 0 and model.depth_max={depth_max:g} m (all are 0 or at / "
           f"beyond it, up to {top:g}: sky everywhere; are they metres?)")
    msg = f"depth map {path} (camera {cam.get('name', '?')}) has no valid depth: {why}"
    if strict:
        raise GausstrError(f"{msg}; recompute it (evaluation would place every Gaussian of the "
                           "view from it)")
    import warnings

    warnings.warn(f"{msg}; the view gets no depth supervision: recompute it", stacklevel=3)


def _resample_features(feat: np.ndarray, A: np.ndarray, out_grid: tuple[int, int], patch: int,
                       stride: tuple[float, float], origin: tuple[float, float],
                       path=None) -> np.ndarray:
    """Stored features ``[C, h0, w0]`` -> ``[C, h, w]`` of the augmented image's patch grid.

    Raises GausstrError (naming ``path``) when an output cell's centre falls more than half a
    stored cell outside the stored grid: the grid does not cover what the network sees."""
    h, w = out_grid
    C, h0, w0 = feat.shape
    v, u = np.meshgrid((np.arange(h) + 0.5) * patch, (np.arange(w) + 0.5) * patch, indexing="ij")
    src = np.linalg.solve(A[:2, :2], np.stack([u.ravel() - A[0, 3], v.ravel() - A[1, 3]]))
    gx = (src[0] - origin[0]) / stride[0] - 0.5
    gy = (src[1] - origin[1]) / stride[1] - 0.5
    if gx.size and (gx.min() < -1 - 1e-6 or gy.min() < -1 - 1e-6 or gx.max() > w0 + 1e-6
                    or gy.max() > h0 + 1e-6):
        raise GausstrError(
            f"feature map {path} is a {h0}x{w0} grid (cells of {stride[0]:g}x{stride[1]:g} px "
            f"from ({origin[0]:g}, {origin[1]:g}) in the original image) that does not cover "
            f"the network input (data.image_size, data.resize), which needs its cells up to "
            f"column {gx.max() + 0.5:.1f}, row {gy.max() + 0.5:.1f}; is it this image's feature "
            "map, and are the camera's feature_stride / feature_origin right?")
    rx, ry = np.round(gx), np.round(gy)
    exact = (np.abs(gx - rx).max() < 1e-6 and np.abs(gy - ry).max() < 1e-6 and rx.min() >= 0
             and ry.min() >= 0 and rx.max() < w0 and ry.max() < h0)
    if exact:
        return feat[:, ry.astype(np.int64), rx.astype(np.int64)].reshape(C, h, w)
    grid = torch.tensor(np.stack([(2 * gx + 1) / w0 - 1, (2 * gy + 1) / h0 - 1], -1),
                        dtype=torch.float32).reshape(1, h, w, 2)
    out = torch.nn.functional.grid_sample(torch.as_tensor(feat, dtype=torch.float32)[None], grid,
                                          mode="bilinear", padding_mode="border",
                                          align_corners=False)
    return out[0].numpy()


def _read_feature_grids(feature_dir: str) -> dict:
    """``{"H0xW0": {"grid", "feature_stride", "feature_origin"}}`` from the ``features.json``
    that ``gausstr prepare features`` writes next to its maps (``{}`` when there is none)."""
    if not feature_dir:
        return {}
    p = Path(feature_dir) / "features.json"
    if not something_there(p):
        return {}
    import json

    fix = "re-run gausstr prepare features"
    try:
        with open_regular(p, "feature grid", fix) as f:
            grids = json.loads(f.read().decode("utf-8")).get("grids") or {}
    except (json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        raise GausstrError(f"{p} is not valid JSON; re-run gausstr prepare features") from None
    return grids if isinstance(grids, dict) else {}


def _map_scale(shape, orig_size: tuple[int, int], path, kind: str) -> np.ndarray:
    """4x4 map from the pixels of a stored per-pixel map ``[h, w]`` to original image pixels.

    A map is taken to span the whole original image ``(H0, W0)``: at the original resolution
    (identity) or at any scaled size of the same aspect ratio, e.g. the reference's Metric3D
    maps written at the test-time input size (900x1600 * 0.56 = 504x896)."""
    h, w = int(shape[0]), int(shape[1])
    H0, W0 = orig_size
    S = np.eye(4)
    if (h, w) == (H0, W0):
        return S
    if len(shape) != 2 or abs((W0 / w) / (H0 / h) - 1) > 0.01:
        raise GausstrError(f"{kind} map {path} is {'x'.join(map(str, shape))} but its image is "
                           f"{H0}x{W0} (a map must cover the whole image, at its resolution or "
                           f"scaled with the same aspect ratio)")
    S[0, 0], S[1, 1] = W0 / w, H0 / h
    return S


def _plane(arr: np.ndarray, path: Path, kind: str, unit: str) -> np.ndarray:
    """A per-pixel map ``[H, W]`` (``[1, H, W]`` squeezed); GausstrError otherwise."""
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2 or arr.size == 0:
        raise GausstrError(f"{kind} map {path} has shape {list(arr.shape)}, expected [H, W] "
                           f"({unit} per pixel of the image; [1, H, W] is accepted too)")
    return arr
