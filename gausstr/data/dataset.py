"""The dataset: sample index -> per-sample dicts -> :class:`gausstr.data.Batch`.

``OccDataset(cfg, split, train)`` reads ``cfg.data.index`` (:func:`gausstr.data.load_index`)
and loads, per sample and camera: the RGB image (PIL), the depth map the model trains on (the
index's ``depth_path``, e.g. the simulated estimate or Metric3D's; float ``.npy`` ``[H0, W0]``,
metres), the precomputed VFM features (``feature_path``, ``.npy`` ``[C, h0, w0]``), and the
Occ3D labels of the sample.

Image augmentation (the authors' pipeline): resize by ``cfg.data.resize`` (PIL bilinear, to
``round(W0 * r) x round(H0 * r)``), crop the bottom-aligned window of ``cfg.data.image_size``
(horizontally centred; a uniformly random horizontal offset when ``train`` and
``cfg.data.random_crop``), then an optional horizontal flip (``train`` and ``cfg.data.flip``,
probability 0.5). Each view draws its own crop offset and flip from torch's global RNG (seeded
per item or per worker by the DataLoader, see :func:`gausstr.data.build_dataloader`).
The map is recorded as ``img_aug_mat`` (4x4; ``uv_aug = A[:2, :2] @ uv + A[:2, 3]``, pixel
centres at +0.5).

* depth (and ``seg``) maps are resampled with *nearest* neighbour through the same map
  (values are never blended across depth edges; pixels outside the original image get 0); a
  map may be stored at the image's resolution or scaled (same aspect ratio, covering the whole
  image, as the reference's Metric3D maps at 504x896);
* features stay at patch resolution: the output grid is ``(H // p) x (W // p)`` with
  ``p = cfg.model.patch_size``; each output cell takes the feature at its centre mapped back
  through ``img_aug_mat`` into the stored grid (whose cell size and origin in original pixels
  are the camera's ``feature_stride`` / ``feature_origin``, else those recorded for the image
  size in ``data.feature_dir/features.json`` by ``gausstr prepare features``, default: the grid
  spans the image).
  When the cell centres land exactly on stored cell centres (the synthetic data's default:
  resize 1, bottom-aligned crop of a whole number of patches) the values are copied exactly;
  otherwise they are interpolated bilinearly (border values outside);
* ``cam2img`` is padded to 4x4; it stays the intrinsics of the *original* image;
* NaN and -inf depth pixels are masked on load: they become 0 (no depth, like pixels outside
  the image; +inf is sky); a depth map without any valid value -- none finite, or none in
  ``(0, model.depth_max)`` (all 0, or all sky such as 1e30 everywhere) -- and an all-zero
  feature map are reported with a warning naming the file and camera in training, and are an
  error in evaluation (which would score them).

Every file is read through :mod:`gausstr.data.files` and checked as it is read, and a
:class:`GausstrError` names it: a path that is no regular file is named as what it is (missing,
a directory, a FIFO or device such as ``/dev/zero``, a symlink loop, a broken symlink) without
opening it; ``.npy`` / ``.npz`` files are loaded with ``allow_pickle=False`` (a corrupt,
truncated or pickled file is refused), depth maps must be floating-point (integer / bool /
complex depth is refused: uint16 millimetres, KITTI's 1/256 m... have no agreed unit) ``[H, W]``
(or ``[1, H, W]``) z-depth >= 0 (negative values are refused), feature maps real floating-point,
finite (within float32) ``[C, h, w]`` with a grid that covers the network input, labels
``[200, 200, 16]`` integers in ``0..17``, images 8-bit or 16-bit (16-bit: ``value / 65535``, one
``note:`` per process; 32-bit integer / float images are refused), the cameras' ``cam2img`` /
``cam2ego`` within float32, the timestamps numbers (``data.extensions.adjacent`` orders frames
by them), and ``data.image_size`` must fit inside the resized image (the crop never leaves it).

Item dict keys: ``images [V, 3, H, W]`` float32 in [0, 1], ``depth [V, H, W]`` float32 (m),
``features [V, C, h, w]`` float32 or None, ``seg [V, H, W]`` int64 or None, ``cam2img``,
``cam2ego``, ``img_aug_mat`` ``[V, 4, 4]`` float32, ``occ [200, 200, 16]`` uint8,
``mask_camera`` / ``mask_lidar`` ``[200, 200, 16]`` bool (or None), ``token``, ``meta``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..classes import NUM_CLASSES, OCC3D_SHAPE
from ..errors import GausstrError
from .batch import Batch
from .files import (
    READ_ERRORS,
    check_file,
    file_problem,
    load_array,
    open_regular,
    read_image,
    something_there,
    to_rgb,
    why_unreadable,
)
from .index import load_index, read_index_meta, resolve
from .view_maps import (
    _check_depth_range,
    _map_scale,
    _mask_non_finite,
    _nearest,
    _plane,
    _read_feature_grids,
    _resample_features,
)

__all__ = ["OccDataset", "collate", "augmentation_matrix"]


def augmentation_matrix(orig_size: tuple[int, int], resize: float, out_size: tuple[int, int],
                        crop_x: int | None = None, flip: bool = False):
    """The image augmentation as a 4x4 ``img_aug_mat`` plus its parameters.

    Args:
        orig_size: ``(H0, W0)`` original image; resize: scale factor; out_size: ``(H, W)``.
        crop_x: horizontal crop offset in resized pixels (None: centred); the crop is
            bottom-aligned.
        flip: horizontal flip after the crop.
    Returns:
        ``(A [4, 4] float64, (newW, newH), (x0, y0))``.
    """
    H0, W0 = orig_size
    H, W = out_size
    newW, newH = max(1, int(round(W0 * resize))), max(1, int(round(H0 * resize)))
    sx, sy = newW / W0, newH / H0
    x0 = (newW - W) // 2 if crop_x is None else int(crop_x)
    y0 = newH - H
    A = np.eye(4)
    A[0, 0], A[1, 1], A[0, 3], A[1, 3] = sx, sy, -x0, -y0
    if flip:
        F = np.eye(4)
        F[0, 0], F[0, 3] = -1.0, W
        A = F @ A
    return A, (newW, newH), (x0, y0)


_READ_ERRORS = READ_ERRORS
_why = why_unreadable
_load_array = load_array


def _load_labels(path: Path) -> dict:
    """Occ3D ``labels.npz`` -> ``{"semantics" uint8, "mask_camera" bool, "mask_lidar" bool}``
    (masks only when present), every array checked: the file readable (no pickles), each
    array of shape ``OCC3D_SHAPE``, the semantics integers in ``0..NUM_CLASSES - 1``."""
    fix = "write it again (or fix data.occ_root / the index's occ_path)"
    try:
        with open_regular(path, "Occ3D labels", fix) as f:
            z = np.load(f, allow_pickle=False)
            if isinstance(z, np.ndarray):
                raise GausstrError(f"Occ3D labels {path} is one .npy array, expected an .npz "
                                   f"archive with 'semantics' (and 'mask_camera', "
                                   f"'mask_lidar'); {fix}")
            with z:
                if "semantics" not in z.files:
                    raise GausstrError(f"Occ3D labels {path} have no 'semantics' array (it "
                                       f"has: {', '.join(z.files) or 'nothing'}); {fix}")
                arrays = {k: z[k] for k in ("semantics", "mask_camera", "mask_lidar")
                          if k in z.files}
    except _READ_ERRORS as e:
        raise GausstrError(f"Occ3D labels {path} cannot be read: {_why(e)}; {fix}") from None
    for key, a in arrays.items():
        if a.shape != OCC3D_SHAPE:
            raise GausstrError(f"Occ3D labels {path}: '{key}' has shape {tuple(a.shape)}, "
                               f"expected {OCC3D_SHAPE} (x, y, z); is data.occ_root the "
                               "Occ3D-nuScenes gts/?")
        if not (np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_):
            raise GausstrError(f"Occ3D labels {path}: '{key}' holds {a.dtype} values, expected "
                               "integers; " + fix)
    sem = arrays["semantics"]
    lo, hi = int(sem.min()), int(sem.max())
    if lo < 0 or hi >= NUM_CLASSES:
        raise GausstrError(f"Occ3D labels {path}: 'semantics' holds values {lo}..{hi}, "
                           f"expected Occ3D classes 0..{NUM_CLASSES - 1}; {fix}")
    out = {"semantics": sem.astype(np.uint8)}
    for key in ("mask_camera", "mask_lidar"):
        if key in arrays:
            out[key] = arrays[key].astype(bool)
    return out


def _pair(cam: dict, key: str, where: str, positive: bool = False, integer: bool = False):
    """The camera's optional ``[a, b]`` entry ``key`` as a tuple (None when absent), checked:
    two finite numbers (``positive``: > 0; ``integer``: whole)."""
    val = cam.get(key)
    if val is None:
        return None
    ok = (isinstance(val, (list, tuple)) and len(val) == 2
          and all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)
                  and (x > 0 or not positive) and (not integer or x == int(x)) for x in val))
    if not ok:
        what = ("two positive integers [H, W]" if integer else
                f"two {'positive ' if positive else ''}finite numbers [x, y]")
        raise GausstrError(f"sample index {where}: camera {cam.get('name')} has {key} "
                           f"{val!r}; it must be {what} (pixels); fix the index")
    return tuple(int(x) for x in val) if integer else tuple(float(x) for x in val)


def _missing(kind: str, path: Path, hint: str) -> GausstrError:
    return GausstrError(f"{kind} file {path} is missing; {hint}")


class OccDataset(torch.utils.data.Dataset):
    """Samples of ``split`` of the index in ``cfg.data.index`` (see the module docstring).

    Args:
        cfg: the :class:`gausstr.config.Config` (``data`` section, ``model.patch_size``,
            ``model.feature_source``).
        split: index split (e.g. ``cfg.data.train_split``).
        train: random crop / flip (when enabled in ``cfg.data``) instead of the centred crop.
        require_occ: raise when a sample's ``labels.npz`` is missing (default: ``not train``;
            otherwise a missing file gives ``occ = None``).
        load_images: read the RGB images (default True).
        labels: whose Occ3D labels are read: True (every sample's), False (none: ``occ`` and
            the masks are None and no label file is touched), or a collection of scene names
            (those scenes' samples only; semi-supervised training). Default: ``not train``
            (label-free training never reads a label).
    """

    def __init__(self, cfg, split: str, train: bool = False, require_occ: bool | None = None,
                 load_images: bool = True, labels=None):
        self.cfg = cfg
        d = cfg.data
        self.index_dir = Path(d.index)
        self.samples = load_index(self.index_dir, split)
        if not self.samples:
            raise GausstrError(f"split '{split}' of the sample index {self.index_dir} is empty; "
                               f"write more scenes (gausstr synth --scenes/--val-scenes)")
        self.meta = read_index_meta(self.index_dir)
        self.split = split
        self.train = bool(train)
        self.require_occ = (not train) if require_occ is None else bool(require_occ)
        labels = (not train) if labels is None else labels
        self.label_scenes = (None if isinstance(labels, bool) else
                             frozenset(str(x) for x in labels))  # None: all or nothing
        self.labels = bool(labels) if isinstance(labels, bool) else True
        self.load_images = load_images
        self.dataroot = Path(d.dataroot) if d.dataroot else None  # overrides the index's root
        self._by_token = {s["token"]: i for i, s in enumerate(self.samples)}
        ext = d.extensions
        if ext.adjacent:
            _link_scenes(self.samples)
        self.adjacent = [int(o) for o in ext.adjacent]
        self.out_size = (int(d.image_size[0]), int(d.image_size[1]))
        self.patch = int(cfg.model.patch_size)
        self.load_features = cfg.model.feature_source == "precomputed"
        # grid geometry of `gausstr prepare features` outputs (their features.json), if any
        self._feature_grids = _read_feature_grids(d.feature_dir) if self.load_features else {}
        self._hint = (f"re-create the dataset (gausstr synth --out {self.index_dir}) or fix "
                      f"data.index / data.depth_dir / data.feature_dir")

    def __len__(self) -> int:
        return len(self.samples)

    # paths ---------------------------------------------------------------------------------
    def _root(self, s) -> Path:
        """Base of the relative paths of sample ``s``: ``data.dataroot``, else the index's."""
        return self.dataroot or Path(s.get("root") or self.index_dir)

    def _image_path(self, cam, root: Path) -> Path:
        return resolve(root, cam["image_path"])

    def _stem(self, cam) -> str:
        return Path(cam["image_path"]).stem

    def _depth_path(self, cam, root: Path) -> Path:
        d = self.cfg.data
        if d.depth_dir:
            return Path(d.depth_dir) / f"{self._stem(cam)}.npy"
        if not cam.get("depth_path"):
            raise GausstrError(f"the sample index {self.index_dir} has no depth_path for camera "
                               f"{cam.get('name')}; set data.depth_dir")
        return resolve(root, cam["depth_path"])

    def _feature_path(self, cam, root: Path) -> Path:
        d = self.cfg.data
        if d.feature_dir:
            return Path(d.feature_dir) / f"{self._stem(cam)}.npy"
        if not cam.get("feature_path"):
            raise GausstrError(f"the sample index {self.index_dir} has no feature_path for "
                               f"camera {cam.get('name')}; set data.feature_dir or "
                               f"model.feature_source: dinov2")
        return resolve(root, cam["feature_path"])

    def _occ_path(self, s) -> Path:
        d = self.cfg.data
        if d.occ_root:
            return Path(d.occ_root) / s["scene_name"] / s["token"] / "labels.npz"
        return resolve(self._root(s), s["occ_path"])

    # loading -------------------------------------------------------------------------------
    def _view(self, cam, root: Path, aug=None, maps: bool = True):
        """One camera: image, depth, features, seg through one augmentation. ``aug``: reuse
        ``(crop_x, flip)`` (adjacent frames); ``maps=False``: the image only."""
        d = self.cfg.data
        ipath = self._image_path(cam, root)
        img, (H0, W0) = self._open_image(cam, root, ipath)
        H, W = self.out_size
        newW = max(1, int(round(W0 * d.resize)))
        newH = max(1, int(round(H0 * d.resize)))
        if H > newH or W > newW:
            raise GausstrError(f"data.image_size {[H, W]} is larger than image {ipath.name} of "
                               f"camera {cam.get('name')} ({H0}x{W0}) resized by data.resize="
                               f"{d.resize:g} ({newH}x{newW}); the crop must lie inside the "
                               "resized image: lower data.image_size or raise data.resize")
        crop_x, flip = aug if aug is not None else self._draw_augmentation(newW)
        A, (newW, newH), (x0, y0) = augmentation_matrix((H0, W0), d.resize, (H, W), crop_x, flip)
        out = {"img_aug_mat": A, "aug": (crop_x, flip)}
        if self.load_images:
            out["image"] = self._augment_image(img, ipath, (newW, newH), (x0, y0), flip)
        if not maps:
            return out
        out["depth"] = self._depth(cam, root, ipath, A, (H0, W0))
        if self.load_features:
            out["features"] = self._features(cam, root, ipath, A, (H0, W0))
        if d.seg_dir:
            out["seg"] = self._seg(cam, A, (H0, W0))
        return out

    def _open_image(self, cam, root: Path, ipath: Path):
        """``(PIL image or None, (H0, W0))``: the image opened when images are loaded or the
        index gives no ``image_size`` (pixels), checked against that size."""
        size = _pair(cam, "image_size", self.index_dir, positive=True, integer=True)
        if not (self.load_images or size is None):
            return None, size
        where = (f"data.dataroot={self.dataroot}" if self.dataroot
                 else f"the index's dataroot {root}")
        check_file(ipath, "image", f"image paths are relative to {where}; {self._hint}")
        img = read_image(ipath, "image", self._hint)
        W0, H0 = img.size
        if size is not None and size != (H0, W0):
            raise GausstrError(f"image file {ipath} is {H0}x{W0} but the index gives camera "
                               f"{cam.get('name')} the image_size {list(size)} (its "
                               "cam2img is for that size); fix the index or the image")
        return img, (H0, W0)

    def _draw_augmentation(self, newW: int) -> tuple[int | None, bool]:
        """``(crop_x, flip)`` from torch's global RNG for an image resized to width ``newW`` px
        (crop offset None: centred; no draws when not training)."""
        d = self.cfg.data
        W = self.out_size[1]
        if self.train and d.random_crop and newW > W:
            crop_x = int(torch.randint(0, newW - W + 1, ()).item())
        else:
            crop_x = None
        flip = bool(self.train and d.flip and torch.rand(()).item() < 0.5)
        return crop_x, flip

    def _augment_image(self, img, ipath: Path, new_size: tuple[int, int],
                       corner: tuple[int, int], flip: bool) -> np.ndarray:
        """``[3, H, W]`` float32 in [0, 1]: ``img`` resized to ``new_size = (newW, newH)``,
        cropped at ``corner = (x0, y0)`` (resized pixels) and optionally flipped."""
        from PIL import Image

        H, W = self.out_size
        x0, y0 = corner
        im = to_rgb(img, ipath, self._hint)
        if new_size != img.size:
            im = im.resize(new_size, Image.BILINEAR)
        im = im.crop((x0, y0, x0 + W, y0 + H))
        if flip:
            im = im.transpose(Image.FLIP_LEFT_RIGHT)
        return np.asarray(im, dtype=np.float32).transpose(2, 0, 1) / 255.0

    def _depth(self, cam, root: Path, ipath: Path, A: np.ndarray,
               orig_size: tuple[int, int]) -> np.ndarray:
        """The camera's depth map (m), checked, resampled through ``A [4, 4]`` to ``[H, W]``
        (``orig_size``: the image's ``(H0, W0)``)."""
        dpath = self._depth_path(cam, root)
        check_file(dpath, "depth", f"(the depth map of image {ipath.name}); {self._hint}")
        hint = f"it is the depth map of image {ipath.name}: write it again or {self._hint}"
        depth = _plane(load_array(dpath, "depth", hint), dpath, "depth", "z-depth in metres")
        if not np.issubdtype(depth.dtype, np.floating):
            # integer depth has no agreed unit (millimetres? KITTI's 1/256 m?): never guessed
            raise GausstrError(
                f"depth map {dpath} holds {depth.dtype} values; depth must be floating-point "
                "z-depth in metres (float16 / float32 / float64): convert it, e.g. "
                "np.save(path, (d / 1000).astype(np.float32)) for millimetres (integer depth "
                "has no agreed unit, so it is not guessed); " + hint)
        neg = np.isfinite(depth) & (depth < 0)  # in the file's precision (-1e300 too)
        if neg.any():
            raise GausstrError(f"depth map {dpath} has negative values (min "
                               f"{float(depth[neg].min()):g}, {int(neg.sum())} pixels); depth "
                               f"must be z-depth in metres >= 0 (0 = no value); {hint}")
        with np.errstate(over="ignore"):  # beyond float32: +inf (sky)
            depth = depth.astype(np.float32)
        some_finite = bool(np.isfinite(depth).any())  # else _mask_non_finite warned
        # NaN / -inf pixels are holes of the depth estimate: masked (0 = no depth); +inf is sky
        depth = _mask_non_finite(depth, "depth", dpath, cam, strict=not self.train)
        if some_finite or not self.train:
            _check_depth_range(depth, dpath, cam, float(self.cfg.model.depth_max),
                               strict=not self.train)
        return _nearest(depth, A @ _map_scale(depth.shape, orig_size, dpath, "depth"),
                        self.out_size)

    def _features(self, cam, root: Path, ipath: Path, A: np.ndarray,
                  orig_size: tuple[int, int]) -> np.ndarray:
        """The camera's precomputed features, checked, ``[C, h0, w0]`` -> ``[C, H // p, W // p]``
        float32 through ``A [4, 4]`` (``orig_size``: the image's ``(H0, W0)``)."""
        fpath = self._feature_path(cam, root)
        check_file(fpath, "feature", f"(the feature map of image {ipath.name}); {self._hint}")
        hint = (f"it is the feature map of image {ipath.name}: write it again or "
                f"{self._hint}")
        feat = load_array(fpath, "feature", hint)
        if not np.issubdtype(feat.dtype, np.floating):
            raise GausstrError(f"feature map {fpath} holds {feat.dtype} values; VFM features "
                               "must be real floating-point numbers (float16 / float32) as the "
                               f"backbone writes them (no scale of {feat.dtype} values is "
                               f"known, an imaginary part would be dropped); {hint}")
        if feat.ndim != 3 or feat.size == 0:
            raise GausstrError(f"feature map {fpath} must be [C, h, w], got "
                               f"{list(feat.shape)}")
        want = int(self.cfg.model.feature_dim)
        if feat.shape[0] != want:
            raise GausstrError(f"feature map {fpath} has width (channels) {feat.shape[0]} but "
                               f"the config's model.feature_dim is {want}; point "
                               f"data.feature_dir at features of the preset's VFM or set "
                               f"model.feature_dim={feat.shape[0]}")
        finite = np.isfinite(feat)
        if not finite.all():
            raise GausstrError(f"feature map {fpath} has {int((~finite).sum())} non-finite "
                               f"values (NaN / inf); {hint}")
        big = np.abs(feat) > np.finfo(np.float32).max
        if big.any():
            raise GausstrError(f"feature map {fpath} has {int(big.sum())} values beyond "
                               f"float32's range (up to {float(np.abs(feat).max()):g}); {hint}")
        feat = feat.astype(np.float32)
        if not feat.any():
            msg = (f"feature map {fpath} (camera {cam.get('name', '?')}) is all zeros: no VFM "
                   "writes that, so the view has no feature target")
            if not self.train:
                raise GausstrError(f"{msg} (evaluation would score it); {hint}")
            import warnings

            warnings.warn(f"{msg} and gives no feature gradient: recompute it", stacklevel=3)
        stride, origin = self._feature_cells(cam, fpath, feat.shape[1:], orig_size)
        H, W = self.out_size
        return _resample_features(feat, A, (H // self.patch, W // self.patch), self.patch,
                                  stride, origin, fpath)

    def _feature_cells(self, cam, fpath: Path, grid: tuple[int, int],
                       orig_size: tuple[int, int]) -> tuple[tuple, tuple]:
        """``(feature_stride, feature_origin)`` in original pixels of a stored feature grid
        ``(h0, w0)``: the camera's, else ``features.json``'s, else a grid spanning the image."""
        h0, w0 = grid
        H0, W0 = orig_size
        g = self._feature_grids.get(f"{H0}x{W0}") or {}
        if list(g.get("grid", ())) != [h0, w0]:
            g = {}
        stride = (_pair(cam, "feature_stride", self.index_dir, positive=True)
                  or g.get("feature_stride"))
        if stride is None:  # the grid spans the image: its cells must be (nearly) square
            stride = (W0 / w0, H0 / h0)
            if abs(stride[0] / stride[1] - 1) > 0.01 + 1 / h0 + 1 / w0:
                raise GausstrError(
                    f"feature map {fpath} is a {h0}x{w0} grid, which does not fit its image "
                    f"{H0}x{W0} (cells of {stride[0]:.3g}x{stride[1]:.3g} px); write the "
                    "features of this image, or give the camera feature_stride / "
                    "feature_origin in the index")
        origin = tuple(_pair(cam, "feature_origin", self.index_dir)
                       or g.get("feature_origin") or (0.0, 0.0))
        return tuple(stride), origin

    def _seg(self, cam, A: np.ndarray, orig_size: tuple[int, int]) -> np.ndarray:
        """The camera's segmentation (``data.seg_dir``, ``.png`` or ``.npy``), checked, int64
        ``[H, W]`` resampled through ``A [4, 4]`` (``orig_size``: the image's ``(H0, W0)``)."""
        d = self.cfg.data
        stem = self._stem(cam)
        cands = [Path(d.seg_dir) / f"{stem}.png", Path(d.seg_dir) / f"{stem}.npy"]
        spath = next((p for p in cands if file_problem(p) is None), None)
        if spath is None:  # what is there (a folder, a FIFO, a symlink loop), else missing
            there = next((p for p in cands if something_there(p)), cands[0])
            check_file(there, "segmentation", "fix data.seg_dir or set it to ''")
        hint = "write it again or fix data.seg_dir"
        if spath.suffix == ".npy":
            seg = load_array(spath, "segmentation", hint)
        else:
            try:
                seg = np.asarray(read_image(spath, "segmentation", hint))
            except OSError as e:
                raise GausstrError(f"segmentation file {spath} is not a readable image "
                                   f"({e}); {hint}") from None
        seg = _plane(seg, spath, "segmentation", "one integer label")
        if not (np.issubdtype(seg.dtype, np.integer) or seg.dtype == np.bool_):
            if not (np.isfinite(seg).all() and np.array_equal(seg, np.round(seg))):
                raise GausstrError(f"segmentation map {spath} holds non-integer labels; "
                                   f"{hint}")
        seg = seg.astype(np.int64)
        return _nearest(seg, A @ _map_scale(seg.shape, orig_size, spath, "segmentation"),
                        self.out_size)

    def _adjacent(self, s, views) -> dict:
        """Neighbouring frames (``data.extensions.adjacent`` offsets, e.g. ``[-1, 1]``) of sample ``s``:
        images through the key views' augmentation and camera poses relative to the key frame's
        ego (``cam2key [T, V, 4, 4]`` = inv(key ego2global) @ ego2global(cam) @ cam2ego), their
        intrinsics ``cam2img [T, V, 4, 4]`` and ``img_aug_mat [T, V, 4, 4]``; with
        ``data.extensions.adjacent_maps`` also ``depth [T, V, H, W]`` (metres) and, for precomputed
        features, ``features [T, V, C, h, w]`` (else None). At a scene end (or when the
        neighbour is not in this split) the key frame stands in (``valid`` False)."""
        def ego2global(sample, cam=None):
            m = (cam or {}).get("ego2global")
            m = m if m is not None else sample.get("ego2global", sample.get("lidar_ego2global"))
            if m is None:
                raise GausstrError(f"data.extensions.adjacent needs ego poses: sample '{sample['token']}' of "
                                   f"the index {self.index_dir} has no 'ego2global'")
            return np.asarray(m, dtype=np.float64)

        g2key = np.linalg.inv(ego2global(s))
        maps = bool(self.cfg.data.extensions.adjacent_maps)
        toks, valid, imgs, c2k, Ks, augs, deps, fts = [], [], [], [], [], [], [], []
        for off in self.adjacent:
            cur, ok = s, True
            for _ in range(abs(off)):
                nxt = cur.get("prev" if off < 0 else "next", "")
                if not nxt or nxt not in self._by_token:
                    ok = False
                    break
                cur = self.samples[self._by_token[nxt]]
            cur = cur if ok else s
            self._check_float32(cur)
            toks.append(cur["token"])
            valid.append(ok)
            root = self._root(cur)
            vv = [self._view(c, root, aug=v["aug"], maps=maps) for c, v in zip(cur["cams"], views)]
            if self.load_images:
                imgs.append(np.stack([v["image"] for v in vv]))
            K = np.zeros((len(vv), 4, 4))
            for vi, c in enumerate(cur["cams"]):
                K[vi, :3, :3] = c["cam2img"]
                K[vi, 3, 3] = 1.0
            Ks.append(K)
            augs.append(np.stack([v["img_aug_mat"] for v in vv]))
            if maps:
                deps.append(np.stack([v["depth"] for v in vv]))
                if self.load_features:
                    fts.append(np.stack([v["features"] for v in vv]))
            rel = np.stack([g2key @ ego2global(cur, c) @ np.asarray(c["cam2ego"])
                            for c in cur["cams"]])
            with np.errstate(all="ignore"):
                fits = np.isfinite(rel.astype(np.float32)).all()
            if not fits:
                raise GausstrError(f"sample index {_index_file(s)}: the pose of sample "
                                   f"'{cur['token']}' "
                                   f"relative to sample '{s['token']}' (data.extensions."
                                   "adjacent) is not finite in float32: an ego2global of one "
                                   "of them holds huge values; fix the index")
            c2k.append(rel)
        return {"offsets": list(self.adjacent), "tokens": toks,
                "valid": torch.tensor(valid),
                "images": torch.as_tensor(np.stack(imgs)) if imgs else None,
                "cam2key": torch.as_tensor(np.stack(c2k), dtype=torch.float32),
                "cam2img": torch.as_tensor(np.stack(Ks), dtype=torch.float32),
                "img_aug_mat": torch.as_tensor(np.stack(augs), dtype=torch.float32),
                "depth": torch.as_tensor(np.stack(deps)) if deps else None,
                "features": torch.as_tensor(np.stack(fts)) if fts else None}

    def _check_float32(self, s) -> None:
        """Every camera's ``cam2img`` / ``cam2ego`` of sample ``s`` fits float32, the precision
        the model computes in (a finite 1e308 would become inf); GausstrError naming the index,
        the sample and the camera otherwise."""
        top = float(np.finfo(np.float32).max)
        for c in s["cams"]:
            for key in ("cam2img", "cam2ego"):
                m = np.abs(np.asarray(c[key], dtype=np.float64))
                if m.size and float(m.max()) > top:
                    raise GausstrError(
                        f"sample index {_index_file(s)} sample '{s['token']}' camera "
                        f"'{c.get('name', '?')}': '{key}' holds {float(m.max()):g}, beyond "
                        f"float32's range (+-{top:.3g}), in which the model computes (it "
                        "would become inf); fix the index (intrinsics in pixels, poses in "
                        "metres)")

    def scene_names(self) -> list[str]:
        """The scenes of this split, sorted."""
        return sorted({s["scene_name"] for s in self.samples})

    def read_labels(self, i: int) -> dict:
        """Sample ``i``'s Occ3D labels alone (``{"semantics", "mask_camera", "mask_lidar"}``
        arrays), whatever ``labels`` says; a missing file is a :class:`GausstrError`."""
        opath = self._occ_path(self.samples[i])
        if not something_there(opath):
            raise _missing("Occ3D labels", opath, "fix data.occ_root or the index's occ_path")
        return _load_labels(opath)

    def __getitem__(self, i: int) -> dict:
        s = self.samples[i]
        self._check_float32(s)
        root = self._root(s)
        views = [self._view(c, root) for c in s["cams"]]
        K = np.zeros((len(views), 4, 4))
        for v, c in enumerate(s["cams"]):
            K[v, :3, :3] = c["cam2img"]
            K[v, 3, 3] = 1.0
        item = {
            "cam2img": torch.as_tensor(K, dtype=torch.float32),
            "cam2ego": torch.as_tensor(np.stack([c["cam2ego"] for c in s["cams"]]),
                                       dtype=torch.float32),
            "img_aug_mat": torch.as_tensor(np.stack([v["img_aug_mat"] for v in views]),
                                           dtype=torch.float32),
            "depth": torch.as_tensor(np.stack([v["depth"] for v in views])),
            "images": (torch.as_tensor(np.stack([v["image"] for v in views]))
                       if self.load_images else None),
            "features": (torch.as_tensor(np.stack([v["features"] for v in views]))
                         if self.load_features else None),
            "seg": (torch.as_tensor(np.stack([v["seg"] for v in views]))
                    if self.cfg.data.seg_dir else None),
            "occ": None, "mask_camera": None, "mask_lidar": None,
            "token": s["token"],
            "meta": {"scene_name": s["scene_name"], "scene_token": s["scene_token"],
                     "timestamp": s["timestamp"], "frame": s["frame"], "index": i,
                     "split": self.split, "ego2global": s.get("ego2global"),
                     "lidar2ego": s.get("lidar2ego"),
                     "lidar_ego2global": s.get("lidar_ego2global"),
                     "cam_names": [c.get("name", "") for c in s["cams"]],
                     "prev": s.get("prev", ""), "next": s.get("next", "")},
        }
        if self.adjacent:
            item["meta"]["adjacent"] = self._adjacent(s, views)
        if not self.labels or (self.label_scenes is not None
                               and s["scene_name"] not in self.label_scenes):
            return item  # no label read (label-free training, an unlabelled scene)
        opath = self._occ_path(s)
        if something_there(opath):
            # a regular file; anything else there (a folder, a FIFO, a loop) is named
            labels = _load_labels(opath)
            item["occ"] = torch.as_tensor(labels["semantics"])
            for key in ("mask_camera", "mask_lidar"):
                if key in labels:
                    item[key] = torch.as_tensor(labels[key])
        elif self.require_occ:
            raise _missing("Occ3D labels", opath, "fix data.occ_root or the index's occ_path")
        return item


def _index_file(s: dict) -> Path:
    """The index file sample ``s`` was read from (``index.json`` or ``<split>.json``)."""
    d = Path(s.get("index_dir") or ".")
    return d / "index.json" if (d / "index.json").is_file() else d / f"{s.get('split')}.json"


def _link_scenes(samples: list[dict]) -> None:
    """Fill missing ``prev`` / ``next`` tokens (indexes without them, e.g. ``gausstr synth``'s)
    from the order of ``timestamp`` within each ``scene_token``; links already there stay."""
    for s in samples:
        ts = s.get("timestamp", 0)
        if (isinstance(ts, bool) or not isinstance(ts, (int, float))
                or not np.isfinite(ts)):
            raise GausstrError(
                f"sample index {_index_file(s)}: sample '{s.get('token')}' has the "
                f"timestamp {ts!r}, which is not a number (microseconds); "
                "data.extensions.adjacent orders each scene's frames by it: fix the index")
    scenes: dict = {}
    for s in samples:
        scenes.setdefault(s.get("scene_token") or s.get("scene_name"), []).append(s)
    for group in scenes.values():
        group.sort(key=lambda s: s.get("timestamp", 0))
        for a, b in zip(group[:-1], group[1:]):
            if not a.get("next") and not b.get("prev"):
                a["next"], b["prev"] = b["token"], a["token"]


def collate(items: list[dict]) -> Batch:
    """Stack item dicts of :class:`OccDataset` into a :class:`Batch` (a field is None when any
    item lacks it). Labels are the exception: when only some items carry ``occ`` (a mixed
    batch of semi-supervised training), the others get the ignore label 255 and all-False
    masks, so each frame keeps its own."""
    if not items:
        raise ValueError("collate() needs at least one item")

    def stack(key):
        vals = [it.get(key) for it in items]
        if any(v is None for v in vals):
            return None
        return torch.stack(vals)

    occ = [it.get("occ") for it in items]
    if any(o is not None for o in occ) and any(o is None for o in occ):
        like = next(o for o in occ if o is not None)
        items = [dict(it) for it in items]
        for it in items:
            if it.get("occ") is None:
                it["occ"] = torch.full_like(like, 255)
                for key in ("mask_camera", "mask_lidar"):
                    it[key] = torch.zeros(like.shape, dtype=torch.bool)

    return Batch(cam2img=stack("cam2img"), cam2ego=stack("cam2ego"),
                 img_aug_mat=stack("img_aug_mat"), depth=stack("depth"),
                 features=stack("features"), images=stack("images"), seg=stack("seg"),
                 occ=stack("occ"), mask_camera=stack("mask_camera"),
                 mask_lidar=stack("mask_lidar"), tokens=[it["token"] for it in items],
                 meta=[it["meta"] for it in items])
