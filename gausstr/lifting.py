"""Lifting of per-pixel depth (and per-pixel values) into the voxel grid.

One geometry, two users:

* the ``unproject`` baseline (:func:`gausstr.baselines.unproject_baseline`): every pixel's
  nearest-prompt label votes in the voxel its depth lands in;
* the model's 3D loss (:mod:`gausstr.model.lifted_loss`): the same lifted voxels, with the mean
  VFM feature of their pixels, form a *pseudo-occupancy* of the frame's own inputs (no ground
  truth), optionally accumulated over adjacent frames (poses relative to the key frame's ego).

Pixel ``(i, j)`` is lifted at its centre ``(u, v) = (j + 0.5, i + 0.5)`` of the augmented image
with its z-depth (:func:`gausstr.geometry.unproject`); a point falls into voxel
``floor((p - lo) / voxel_size)``; flat voxel ids are ``(x * Y + y) * Z + z``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .classes import OCC3D_RANGE
from .errors import GausstrError
from .geometry import unproject

__all__ = ["LiftedPixels", "lift_pixels", "PseudoOccupancy", "pseudo_occupancy",
           "merge_pseudo_occupancy", "pixel_features", "group_pixel_features"]


@dataclass
class LiftedPixels:
    """The pixels of ``V`` views that land inside the grid.

    Attributes:
        pixel: ``[N]`` int64 flat pixel ids ``(v * H + i) * W + j`` into ``[V, H, W]`` maps.
        voxel: ``[N]`` int64 flat voxel ids ``(x * Y + y) * Z + z``.
        points: ``[N, 3]`` float64 lifted points (metres, the frame of ``cam2ego``).
    """

    pixel: Tensor
    voxel: Tensor
    points: Tensor


def _voxel_ids(pts: Tensor, vol_range, voxel_size: float, shape) -> tuple[Tensor, Tensor]:
    """``(flat ids [N] int64, inside [N] bool)`` of points ``[N, 3]`` (metres)."""
    X, Y, Z = shape
    lo = torch.tensor(vol_range[:3], dtype=torch.float64, device=pts.device)
    dims = torch.tensor([X, Y, Z], device=pts.device)
    ijk = torch.floor((pts.double() - lo) / voxel_size).long()
    inside = ((ijk >= 0) & (ijk < dims)).all(-1)
    flat = (ijk[:, 0] * Y + ijk[:, 1]) * Z + ijk[:, 2]
    return flat, inside


@torch.no_grad()
def lift_pixels(depth: Tensor, cam2img: Tensor, cam2ego: Tensor, img_aug_mat: Tensor | None,
                keep: Tensor | None = None, *, vol_range=OCC3D_RANGE, voxel_size: float = 0.4,
                shape=(200, 200, 16), depth_max: float = 51.2, scale: float = 1.0,
                stride: int = 1) -> LiftedPixels:
    """Lift the pixels of ``V`` views with their depth.

    Args:
        depth: ``[V, H, W]`` z-depth (metres); pixels with ``depth <= 0`` or ``>= depth_max``
            are skipped.
        cam2img: ``[V, 4, 4]`` original intrinsics; cam2ego: ``[V, 4, 4]`` camera -> target
            frame (metres); img_aug_mat: ``[V, 4, 4]`` original -> augmented pixels, or None.
        keep: optional ``[V, H, W]`` bool; False pixels are skipped.
        vol_range, voxel_size, shape: the grid (metres, metres, voxels).
        scale: the lifted depth is ``scale * depth`` (``< 1``: points in front of the surface,
            the free-space samples of :func:`pseudo_occupancy`).
        stride: lift every ``stride``-th pixel row and column only (from ``stride // 2``).
    Returns:
        :class:`LiftedPixels` of the kept pixels that land inside the grid.
    """
    return _lift_layers([(depth, keep, scale)], cam2img, cam2ego, img_aug_mat,
                        vol_range=vol_range, voxel_size=voxel_size, shape=shape,
                        depth_max=depth_max, stride=stride)


def _lift_layers(layers, cam2img: Tensor, cam2ego: Tensor, img_aug_mat: Tensor | None, *,
                 vol_range, voxel_size: float, shape, depth_max: float, stride: int
                 ) -> LiftedPixels:
    """:func:`lift_pixels` of several depth layers of the same ``V`` cameras at once:
    ``layers = [(depth [V, H, W], keep [V, H, W] | None, scale), ...]``; the result lists
    layer by layer (pixel ids index each layer's ``[V, H, W]``). One unprojection per view
    for all layers (the points are those of one :func:`lift_pixels` per layer)."""
    V, H, W = layers[0][0].shape
    dev = layers[0][0].device
    sub = None
    if stride > 1:
        sub = torch.zeros(H, W, dtype=torch.bool, device=dev)
        sub[stride // 2::stride, stride // 2::stride] = True
    pixs, zs = [], []
    for depth, keep, scale in layers:
        d = depth.float()
        ok = (d > 0) & (d < depth_max)
        if keep is not None:
            ok = ok & keep.to(dev, torch.bool)
        if sub is not None:
            ok = ok & sub
        pix = ok.reshape(-1).nonzero().squeeze(1)
        pixs.append(pix)
        zs.append(d.reshape(-1)[pix].double() * scale)
    pix, z = torch.cat(pixs), torch.cat(zs)
    if pix.numel() == 0:
        e = torch.zeros(0, dtype=torch.int64, device=dev)
        return LiftedPixels(e, e, torch.zeros(0, 3, dtype=torch.float64, device=dev))
    v = pix // (H * W)
    i = (pix // W) % H
    j = pix % W
    uvd = torch.stack([j.double() + 0.5, i.double() + 0.5, z], -1)
    pts = torch.empty(pix.numel(), 3, dtype=torch.float64, device=dev)
    # per view: one 4x4 inverse each, no [N, 4, 4] broadcast; the rows of a view (over all
    # layers) gathered once when there are several layers (one layer's pixel ids ascend, so
    # each view is one contiguous run of rows: a slice)
    order = None if len(layers) == 1 else torch.sort(v, stable=True).indices
    start = 0
    for view, n in enumerate(torch.bincount(v, minlength=V).tolist()):
        if n:
            rows = slice(start, start + n) if order is None else order[start:start + n]
            A = None if img_aug_mat is None else img_aug_mat[view].double()
            pts[rows] = unproject(uvd[rows], cam2img[view].double(), cam2ego[view].double(),
                                  A)
        start += n
    flat, inside = _voxel_ids(pts, vol_range, voxel_size, shape)
    return LiftedPixels(pix[inside], flat[inside], pts[inside])


def pixel_features(features: Tensor, image_size) -> Tensor:
    """Per-pixel features ``[V, H, W, C]`` of patch features ``[V, C, h, w]``: bilinear
    upsampling to ``image_size = (H, W)`` (``align_corners=False``), as the feature loss's
    targets."""
    up = F.interpolate(features.float(), size=tuple(image_size), mode="bilinear",
                       align_corners=False)
    return up.permute(0, 2, 3, 1)


def _bilinear_taps(n_out: int, n_in: int, device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(i0, i1, w0, w1)``, each ``[n_out]``: the two source cells and their weights of every
    output cell of a 1-D bilinear resize ``n_in -> n_out`` (``align_corners=False``, as
    ``F.interpolate``: source ``(o + 0.5) * n_in / n_out - 0.5``, clamped at 0)."""
    src = ((torch.arange(n_out, device=device, dtype=torch.float64) + 0.5) * (n_in / n_out)
           - 0.5).clamp_min(0)
    i0 = src.floor().long().clamp_max(n_in - 1)
    i1 = (i0 + 1).clamp_max(n_in - 1)
    w1 = src - i0
    return i0, i1, 1 - w1, w1


def group_pixel_features(features: Tensor, image_size, pixel: Tensor, group: Tensor,
                         groups: int) -> Tensor:
    """Sum of :func:`pixel_features` over groups of pixels, without the per-pixel maps.

    Args:
        features: ``[V, C, h, w]`` patch features.
        image_size: ``(H, W)`` pixels.
        pixel: ``[N]`` int64 flat pixel ids ``(v * H + i) * W + j``.
        group: ``[N]`` int64 group of each pixel, in ``[0, groups)``.
    Returns:
        ``[groups, C]`` float32: ``out[k] = sum over pixels p of group k of pf[p]`` with ``pf``
        the bilinearly upsampled features. Each pixel's feature is its four source cells
        weighted; the weights of a group are summed per cell first (float64) and the sums
        make one sparse ``[groups, V * h * w]`` matrix times the cells' features (its rows are
        sorted and well formed by construction), so no ``[V, H, W, C]`` map is built.
    """
    V, C, h, w = features.shape
    H, W = image_size
    dev = features.device
    y0, y1, wy0, wy1 = _bilinear_taps(H, h, dev)
    x0, x1, wx0, wx1 = _bilinear_taps(W, w, dev)
    v, i, j = pixel // (H * W), (pixel // W) % H, pixel % W
    rows, cols, vals = [], [], []
    for yy, wy in ((y0, wy0), (y1, wy1)):
        for xx, wx in ((x0, wx0), (x1, wx1)):
            rows.append(group)
            cols.append((v * h + yy[i]) * w + xx[j])
            vals.append(wy[i] * wx[j])
    n_cells = V * h * w
    # (group, cell) pairs summed in float64 through one key sort
    key = torch.cat(rows) * n_cells + torch.cat(cols)
    key, inv = torch.unique(key, return_inverse=True)
    wsum = torch.zeros(key.numel(), dtype=torch.float64, device=dev).index_add_(
        0, inv, torch.cat(vals))
    grp, cell = key // n_cells, key % n_cells
    crow = torch.zeros(groups + 1, dtype=torch.int64, device=dev)
    crow[1:] = torch.bincount(grp, minlength=groups).cumsum(0)
    cells = features.float().permute(0, 2, 3, 1).reshape(n_cells, C)
    # float32 under autocast too (no sparse bfloat16 / float16 product on CPU); without
    # torch's "sparse CSR is beta" notice
    with warnings.catch_warnings(), torch.autocast(dev.type, enabled=False):
        warnings.simplefilter("ignore", UserWarning)
        mat = torch.sparse_csr_tensor(crow, cell, wsum.float(), (groups, n_cells),
                                      check_invariants=False)
        return mat @ cells


@dataclass
class PseudoOccupancy:
    """What one frame's inputs say about the grid (no ground truth).

    Attributes:
        occupied: ``[K]`` int64 sorted flat ids of the voxels some pixel's depth lands in.
        counts: ``[K]`` float32 number of pixels landing in each.
        features: ``[K, C]`` float32 mean per-pixel feature of those pixels (None without
            features).
        free: ``[F]`` int64 sorted flat ids of voxels crossed by some pixel's ray in front of
            its surface (and not occupied).
        shape: ``(X, Y, Z)`` of the grid.
    """

    occupied: Tensor
    counts: Tensor
    features: Tensor | None
    free: Tensor
    shape: tuple


FREE_FRACTIONS = (0.15, 0.3, 0.45, 0.6, 0.75, 0.9)


@torch.no_grad()
def pseudo_occupancy(depth: Tensor, cam2img: Tensor, cam2ego: Tensor, img_aug_mat: Tensor | None,
                     features: Tensor | None = None, *, vol_range=OCC3D_RANGE,
                     voxel_size: float = 0.4, shape=(200, 200, 16), depth_max: float = 51.2,
                     stride: int = 1, free_stride: int = 2,
                     free_fractions=FREE_FRACTIONS, free_margin: float = 0.8,
                     free_offsets=()) -> PseudoOccupancy:
    """Lifted pseudo-occupancy of ``V`` views: occupied voxels with mean features, free voxels.

    Args:
        depth, cam2img, cam2ego, img_aug_mat: as in :func:`lift_pixels` (``[V, ...]``).
        features: ``[V, C, h, w]`` VFM patch features (upsampled per pixel as
            :func:`pixel_features`), or None.
        stride: pixel stride of the occupied lift; free_stride: that of the free-space samples.
        free_fractions: each ray is sampled at these fractions of its depth (sky pixels,
            depth ``>= depth_max``, at fractions of ``depth_max``); samples less than
            ``free_margin`` metres in front of the surface are dropped.
        free_offsets: more free samples at these distances (metres, > 0) in front of each
            non-sky pixel's surface (depth ``d - offset``, kept where positive): the band just
            in front of a far surface, which the fractions leave out (at 40 m, 0.9 of the
            depth is 4 m short of it).
    Returns:
        :class:`PseudoOccupancy`.
    """
    H, W = depth.shape[-2:]
    kw = dict(vol_range=vol_range, voxel_size=voxel_size, shape=shape, depth_max=depth_max)
    lp = lift_pixels(depth, cam2img, cam2ego, img_aug_mat, stride=stride, **kw)
    occ, inv, counts = torch.unique(lp.voxel, return_inverse=True, return_counts=True)
    feats = None
    if features is not None:
        feats = group_pixel_features(features, (H, W), lp.pixel, inv, occ.numel())
        feats = feats / counts[:, None].float()
    # free space: samples along each ray in front of its surface; sky rays up to depth_max
    d = depth.float()
    sky = d >= depth_max
    d_free = torch.where(sky, torch.full_like(d, depth_max * 0.999), d)
    layers = [(d_free, d_free * (1 - f) >= free_margin, f) for f in free_fractions]
    for off in free_offsets:
        if not off > 0:
            raise GausstrError(f"free_offsets must be > 0 metres, got {off}")
        near = d - float(off)
        layers.append((near, ~sky & (near > 0), 1.0))
    free = ([_lift_layers(layers, cam2img, cam2ego, img_aug_mat, stride=free_stride,
                          **kw).voxel] if layers else [])
    free = torch.unique(torch.cat(free)) if free else occ.new_zeros(0)
    free = free[~torch.isin(free, occ)]
    return PseudoOccupancy(occ, counts.float(), feats, free, tuple(shape))


def merge_pseudo_occupancy(parts: list[PseudoOccupancy]) -> PseudoOccupancy:
    """Union of several frames' :class:`PseudoOccupancy` (same grid): counts add, features are
    count-weighted means, a voxel occupied in any part is not free."""
    if len(parts) == 1:
        return parts[0]
    occ_all = torch.cat([p.occupied for p in parts])
    occ, inv = torch.unique(occ_all, return_inverse=True)
    counts = torch.zeros(occ.numel(), device=occ.device)
    counts.index_add_(0, inv, torch.cat([p.counts for p in parts]))
    feats = None
    if all(p.features is not None for p in parts):
        fs = torch.cat([p.features * p.counts[:, None] for p in parts])
        feats = torch.zeros(occ.numel(), fs.shape[1], device=fs.device)
        feats.index_add_(0, inv, fs)
        feats = feats / counts[:, None]
    free = torch.unique(torch.cat([p.free for p in parts]))
    free = free[~torch.isin(free, occ)]
    return PseudoOccupancy(occ, counts, feats, free, parts[0].shape)
