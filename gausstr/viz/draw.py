"""Pure drawing functions: numpy arrays / tensors in, one PNG out (matplotlib, Agg, no display).

Every ``plot_*`` function takes arrays (numpy or torch, any device; they are copied to the CPU),
writes one PNG atomically (a temporary file in the same folder, then a rename, so a failed or
interrupted call never leaves a half-written picture) and returns the written ``Path``.
``figsize`` (inches) and ``dpi`` fix the PNG's size exactly: ``round(figsize * dpi)`` pixels
(``None`` picks a size from the content). Matplotlib is imported only when a function runs;
figures are built on :class:`matplotlib.figure.Figure` directly (no ``pyplot``, no global state),
so they work in threads and on machines without a display.

Conventions: ego frame x forward, y left, z up (metres). Bird's-eye views put x forward *up* in
the picture and y left *left*, with the ego car at the centre. Occupancy grids are indexed
``[x, y, z]`` with Occ3D labels (``gausstr.classes``; 17 = free, anything >= 17 counts as free).
Camera views are placed in the nuScenes layout: top row front-left, front, front-right; bottom
row back-left, back, back-right.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..classes import FREE, OCC3D_CLASSES, OCC3D_COLORS, OCC3D_RANGE
from ..errors import GausstrError

__all__ = [
    "plot_images", "plot_renders", "plot_bev", "plot_voxels_3d", "plot_gaussians",
    "plot_activation", "bev_labels", "bev_image", "pca_colors", "view_layout",
    "NUSCENES_CAMERAS", "UNOBSERVED_COLOR",
]

# nuScenes camera order (the order the sample index stores the six views in).
NUSCENES_CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                    "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
# (row, col) of each camera in the 2 x 3 picture
_GRID_POS = {"FRONT_LEFT": (0, 0), "FRONT": (0, 1), "FRONT_RIGHT": (0, 2),
             "BACK_LEFT": (1, 0), "BACK": (1, 1), "BACK_RIGHT": (1, 2)}
UNOBSERVED_COLOR = (200, 200, 200)  # BEV: free columns entirely outside the visibility mask
UNOBSERVED_FADE = 0.4  # BEV: occupied voxels outside the mask keep this share of their colour
_COLORS = np.asarray(OCC3D_COLORS, dtype=np.uint8)  # [18, 3]
_GAUSS_COLORS = _COLORS.copy()
_GAUSS_COLORS[FREE] = (170, 170, 170)  # "free" (sky) Gaussians: grey, visible on white


# --------------------------------------------------------------------------------- helpers


def _np(x, name: str, dtype=None) -> np.ndarray:
    """A numpy copy of an array / tensor (detached, on the CPU)."""
    if x is None:
        raise GausstrError(f"{name} is None")
    if hasattr(x, "detach"):  # torch.Tensor, without importing torch
        x = x.detach().cpu()
        if dtype is not None and not x.is_floating_point() and np.dtype(dtype).kind == "f":
            x = x.float()
        x = x.numpy()
    a = np.asarray(x)
    return a.astype(dtype, copy=False) if dtype is not None else a


def _check_ndim(a: np.ndarray, ndim: int, name: str, shape: str) -> None:
    if a.ndim != ndim:
        raise GausstrError(f"{name} must have shape {shape}, got {tuple(a.shape)}")


def _labels(x, name: str) -> np.ndarray:
    """Occupancy labels ``[X, Y, Z]`` as int64, values >= 17 (free / ignore) mapped to 17."""
    a = _np(x, name)
    _check_ndim(a, 3, name, "[X, Y, Z] (Occ3D labels)")
    if a.dtype.kind == "f":
        a = np.rint(a)
    a = a.astype(np.int64)
    return np.where((a < 0) | (a > FREE), FREE, a)


def _figure(figsize, dpi):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=dpi)


def _save(fig, path) -> Path:
    """Write ``fig`` to ``path`` as PNG atomically (temporary file + rename); return the path."""
    from ..atomic import atomic_write

    path = Path(path)
    with atomic_write(path, unique=True) as f:  # unique: threads may draw the same picture
        fig.savefig(f, format="png", dpi=fig.dpi)
    return path


def view_layout(num_views: int, names: Sequence[str] | None = None) -> tuple[int, int, list]:
    """Grid ``(rows, cols, [(row, col) per view])`` for ``num_views`` camera pictures.

    Six views go in the nuScenes layout (front-left, front, front-right / back-left, back,
    back-right), placed by ``names`` when given (``CAM_FRONT_LEFT`` ... any case, with or
    without the ``CAM_`` prefix), else assuming the nuScenes order :data:`NUSCENES_CAMERAS`.
    Other counts (or unrecognised names) fill a grid of 3 columns in the given order.
    """
    if names is not None and len(names) != num_views:
        raise GausstrError(f"names has {len(names)} entries for {num_views} views")
    if num_views == 6:
        names = list(names) if names is not None else NUSCENES_CAMERAS
        keys = [str(n).upper().replace("CAM_", "", 1).strip("_ ") for n in names]
        pos = [_GRID_POS.get(k) for k in keys]
        if all(p is not None for p in pos) and len(set(pos)) == 6:
            return 2, 3, pos
    cols = min(3, max(1, num_views))
    rows = (num_views + cols - 1) // cols
    return rows, cols, [(i // cols, i % cols) for i in range(num_views)]


def _view_axes(fig, num_views, names, top=0.0, right=0.0, titles=True):
    """One axes per view in :func:`view_layout`'s grid; returns (axes per view, rows, cols)."""
    rows, cols, pos = view_layout(num_views, names)
    gs = fig.add_gridspec(rows, cols, left=0.01, right=1.0 - right - 0.01, bottom=0.01,
                          top=1.0 - top - 0.01, wspace=0.03, hspace=0.12 if titles else 0.03)
    axes = []
    for v in range(num_views):
        ax = fig.add_subplot(gs[pos[v][0], pos[v][1]])
        ax.set_axis_off()
        axes.append(ax)
    return axes, rows, cols


def _images(images, name="images") -> np.ndarray:
    """``[V, 3, H, W]`` (or ``[V, H, W, 3]``) in [0, 1] (or uint8 0-255) -> ``[V, H, W, 3]``."""
    a = _np(images, name)
    _check_ndim(a, 4, name, "[V, 3, H, W]")
    if a.shape[1] == 3 and a.shape[-1] != 3:
        a = a.transpose(0, 2, 3, 1)
    elif a.shape[-1] != 3:
        raise GausstrError(f"{name} must have shape [V, 3, H, W], got {tuple(a.shape)}")
    if a.dtype == np.uint8:
        return a.astype(np.float32) / 255.0
    return np.clip(a.astype(np.float32), 0.0, 1.0)


def _view_names(names, num_views):
    if names is None:
        return NUSCENES_CAMERAS if num_views == 6 else [f"view {i}" for i in range(num_views)]
    return [str(n) for n in names]


# --------------------------------------------------------------------------------- (a) images


def plot_images(images, path, names: Sequence[str] | None = None, figsize=None, dpi: int = 100,
                title: str | None = None) -> Path:
    """The input images in the nuScenes 2 x 3 layout.

    Args:
        images: ``[V, 3, H, W]`` RGB in [0, 1] (float) or 0-255 (uint8); ``[V, H, W, 3]`` too.
        path: PNG to write.
        names: ``V`` camera names (``CAM_FRONT``, ...) used for placement and titles; default:
            the nuScenes order :data:`NUSCENES_CAMERAS`.
        figsize: ``(width, height)`` inches; the PNG is exactly ``figsize * dpi`` pixels.
        title: optional figure title (e.g. the sample token).
    Returns:
        the written path.
    """
    imgs = _images(images)
    V, H, W, _ = imgs.shape
    rows, cols, _ = view_layout(V, names)
    if figsize is None:
        pw = 3.6
        figsize = (cols * pw, rows * pw * H / W * 1.12 + (0.4 if title else 0.1))
    fig = _figure(figsize, dpi)
    top = 0.4 / figsize[1] if title else 0.0
    axes, _, _ = _view_axes(fig, V, names, top=top)
    for ax, img, n in zip(axes, imgs, _view_names(names, V)):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(n, fontsize=8, pad=2)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


# --------------------------------------------------------------------------------- (b) renders


def _blas_single_thread():
    """Limit BLAS to one thread when ``threadpoolctl`` is installed (small matrices: threads
    only cost, and on a loaded machine OpenBLAS' spinning threads can make an SVD 100x slower);
    a no-op otherwise."""
    import contextlib

    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def pca_colors(target, others=(), normalize: bool = True, q: float = 1.0):
    """Colour feature maps by one 3-component PCA fitted on ``target``.

    Args:
        target: ``[V, C, h, w]`` feature maps the PCA is fitted on (all pixels of all views).
        others: more ``[V', C, H', W']`` maps projected on the same components and coloured
            with the same scaling, so their colours are comparable with the target's.
        normalize: L2-normalise every feature vector first (the losses compare directions).
        q: percentile (per component, over the target) mapped to 0 and ``100 - q`` to 1.
    Returns:
        ``[rgb [V, h, w, 3] of target] + [rgb of each of others]``, float32 in [0, 1]; pixels
        whose feature vector is zero are black. Components have a fixed sign (largest loading
        positive), so the colours are deterministic.
    """
    t = _np(target, "target features", np.float64)
    _check_ndim(t, 4, "target features", "[V, C, h, w]")
    C = t.shape[1]
    mats = [_np(o, "features", np.float32) for o in others]
    for m in mats:
        _check_ndim(m, 4, "features", "[V, C, H, W]")
        if m.shape[1] != C:
            raise GausstrError(f"rendered features have {m.shape[1]} channels, targets {C}")

    def rows(view, dtype):  # [C, h, w] -> ([h*w, C] maybe normalised, zero-vector mask)
        x = view.reshape(C, -1).T.astype(dtype, copy=False)
        n = np.linalg.norm(x, axis=1, keepdims=True)
        zero = n[:, 0] <= 1e-12
        return (x / np.maximum(n, 1e-12) if normalize else x), zero

    with _blas_single_thread():
        X = np.concatenate([rows(v, np.float64)[0] for v in t])
        mean = X.mean(0)
        Xc = X - mean
        k = min(3, C, max(1, X.shape[0]))
        _, _, vt = np.linalg.svd(Xc, full_matrices=False)
        comp = vt[:k].T  # [C, k]
        for j in range(k):  # fixed sign: the largest-magnitude loading is positive
            if comp[np.argmax(np.abs(comp[:, j])), j] < 0:
                comp[:, j] *= -1
        proj_t = Xc @ comp
        lo = np.percentile(proj_t, q, axis=0)
        hi = np.percentile(proj_t, 100 - q, axis=0)
        span = np.where(hi - lo > 1e-12, hi - lo, 1.0)

        def colour(m, dtype):
            V, _, h, w = m.shape
            out = np.zeros((V, h * w, 3), np.float32)
            cm, mu = comp.astype(dtype), mean.astype(dtype)
            for v in range(V):  # per view: bounded memory for full-resolution renders
                x, zero = rows(m[v], dtype)
                p = np.clip(((x - mu) @ cm - lo) / span, 0.0, 1.0)
                if k < 3:
                    p = np.concatenate([p, np.repeat(p[:, :1], 3 - k, axis=1)], axis=1)
                p[zero] = 0.0
                out[v] = p
            return out.reshape(V, h, w, 3)

        return [colour(t, np.float64)] + [colour(m, np.float32) for m in mats]


def plot_renders(rendered_depth, target_depth, rendered_feat, target_feat, path,
                 names: Sequence[str] | None = None, depth_max: float | None = None,
                 figsize=None, dpi: int = 100) -> Path:
    """Rendered depth and PCA-coloured rendered features next to their targets, one row per view.

    Columns: target depth, rendered depth (one colour scale, metres, 0 = no value is black),
    target features, rendered features (one shared 3-component PCA fitted on the targets'
    L2-normalised features, so colours are comparable; the targets' patch grid is stretched over
    the image).

    Args:
        rendered_depth: ``[V, H, W]`` metres (accumulated depth, as the renderer returns it).
        target_depth: ``[V, H, W]`` metres (0 = no value).
        rendered_feat: ``[V, C, H, W]`` rendered Gaussian features.
        target_feat: ``[V, C, h, w]`` the VFM's patch features (``h = H / patch``).
        path: PNG to write.
        names: ``V`` row labels (default: nuScenes camera names for 6 views).
        depth_max: top of the depth colour scale (default: 99th percentile of valid targets).
    Returns:
        the written path.
    """
    rd = _np(rendered_depth, "rendered_depth", np.float32)
    td = _np(target_depth, "target_depth", np.float32)
    _check_ndim(rd, 3, "rendered_depth", "[V, H, W]")
    _check_ndim(td, 3, "target_depth", "[V, H, W]")
    rf = _np(rendered_feat, "rendered_feat", np.float32)
    tf = _np(target_feat, "target_feat", np.float32)
    _check_ndim(rf, 4, "rendered_feat", "[V, C, H, W]")
    _check_ndim(tf, 4, "target_feat", "[V, C, h, w]")
    V, H, W = rd.shape
    if td.shape[0] != V or rf.shape[0] != V or tf.shape[0] != V:
        raise GausstrError(f"plot_renders: view counts differ (rendered_depth {V}, target_depth "
                           f"{td.shape[0]}, rendered_feat {rf.shape[0]}, target_feat {tf.shape[0]})")
    if td.shape[1:] != (H, W) or rf.shape[2:] != (H, W):
        raise GausstrError(f"plot_renders: image sizes differ (rendered_depth {(H, W)}, target_depth"
                           f" {td.shape[1:]}, rendered_feat {rf.shape[2:]})")
    t_rgb, r_rgb = pca_colors(tf, [rf])
    valid = td[td > 0]
    if depth_max is None:
        depth_max = float(np.percentile(valid, 99)) if valid.size else float(max(rd.max(), 1.0))
    depth_max = max(float(depth_max), 1e-3)

    import matplotlib

    cmap = matplotlib.colormaps["turbo"].with_extremes(bad="black", under="black")
    if figsize is None:
        pw = 2.6
        figsize = (4 * pw + 0.9, V * pw * H / W * 1.15 + 0.35)
    fig = _figure(figsize, dpi)
    right = 0.9 / figsize[0]
    gs = fig.add_gridspec(V, 4, left=0.05, right=1.0 - right, bottom=0.01,
                          top=1.0 - 0.35 / figsize[1], wspace=0.03, hspace=0.06)
    heads = ["target depth", "rendered depth", "target features (PCA)",
             "rendered features (PCA)"]
    row_names = _view_names(names, V)
    im = None
    for v in range(V):
        panels = [(np.where(td[v] > 0, td[v], np.nan), True), (rd[v], True),
                  (t_rgb[v], False), (r_rgb[v], False)]
        for c, (img, is_depth) in enumerate(panels):
            ax = fig.add_subplot(gs[v, c])
            ax.set_xticks([])
            ax.set_yticks([])
            extent = (0, W, H, 0)  # the patch grid is stretched over the full image
            if is_depth:
                im = ax.imshow(img, cmap=cmap, vmin=1e-3, vmax=depth_max, extent=extent,
                               interpolation="nearest")
            else:
                ax.imshow(img, extent=extent, interpolation="nearest")
            if v == 0:
                ax.set_title(heads[c], fontsize=8, pad=3)
            if c == 0:
                ax.set_ylabel(row_names[v], fontsize=7)
    cax = fig.add_axes((1.0 - right + 0.15 / figsize[0], 0.1, 0.15 / figsize[0], 0.8))
    cb = fig.colorbar(im, cax=cax)
    cb.set_label("depth (m)", fontsize=8)
    cb.ax.tick_params(labelsize=7)
    return _save(fig, path)


# --------------------------------------------------------------------------------- (c) BEV


def _pred_gt(pred, gt) -> list:
    """``[pred]`` or ``[pred, gt]`` as label arrays of one shape (else a clear error)."""
    grids = [_labels(pred, "pred")]
    if gt is not None:
        grids.append(_labels(gt, "gt"))
        if grids[1].shape != grids[0].shape:
            raise GausstrError(f"pred has shape {grids[0].shape}, gt {grids[1].shape}")
    return grids


def bev_labels(sem, mask=None) -> np.ndarray:
    """The class of the topmost non-free voxel of every column.

    Args:
        sem: ``[X, Y, Z]`` Occ3D labels (17 or more = free).
        mask: ``[X, Y, Z]`` bool, voxels to consider (others count as free), or None.
    Returns:
        ``[X, Y]`` int64 labels in the grid's own indexing (17 where a column is all free).
    """
    s = _labels(sem, "sem")
    occ = s != FREE
    if mask is not None:
        m = _np(mask, "mask").astype(bool)
        if m.shape != s.shape:
            raise GausstrError(f"mask has shape {tuple(m.shape)}, labels {tuple(s.shape)}")
        occ &= m
    Z = s.shape[2]
    top = Z - 1 - np.argmax(occ[:, :, ::-1], axis=2)  # highest occupied z per column
    lab = np.take_along_axis(s, top[..., None], axis=2)[..., 0]
    return np.where(occ.any(axis=2), lab, FREE)


def bev_image(sem, mask=None) -> np.ndarray:
    """Bird's-eye RGB picture ``[X, Y, 3]`` uint8 of :func:`bev_labels`, oriented for display:
    row 0 is the front (largest x), column 0 the left (largest y). Free columns are white.
    With ``mask``, a column shows its topmost *visible* occupied voxel in full colour (what the
    metric scores); a column with occupied voxels but none visible shows its topmost one faded
    toward white (:data:`UNOBSERVED_FADE`: there, e.g. between the rays of a sparse camera
    mask, the grid is not scored), and a free column with no visible voxel is light grey
    (:data:`UNOBSERVED_COLOR`)."""
    lab = bev_labels(sem, mask)
    rgb = _COLORS[lab]
    if mask is not None:
        seen = _np(mask, "mask").astype(bool).any(axis=2)
        top = bev_labels(sem)
        faded = (lab == FREE) & (top != FREE)
        rgb[faded] = np.round(255 - UNOBSERVED_FADE * (255.0 - _COLORS[top[faded]])).astype(
            np.uint8)
        rgb[~seen & ~faded] = UNOBSERVED_COLOR
    return np.ascontiguousarray(rgb[::-1, ::-1])


def _legend(fig, classes, loc="center right", bbox=None, ncol=1, fontsize=7, colors=_COLORS,
            extra=()):
    """A legend of the Occ3D ``classes`` (``"<label> <name>"``), then the ``extra``
    ``(rgb 0..255, text)`` entries (what non-class colours mean)."""
    from matplotlib.patches import Patch

    handles = [Patch(facecolor=colors[c] / 255.0, edgecolor="0.3",
                     linewidth=0.4, label=f"{c} {OCC3D_CLASSES[c]}") for c in classes]
    if handles and extra:
        handles.append(Patch(facecolor="none", edgecolor="none", label=""))
    handles += [Patch(facecolor=np.asarray(rgb) / 255.0, edgecolor="0.3", linewidth=0.4,
                      label=text) for rgb, text in extra]
    if handles:
        fig.legend(handles=handles, loc=loc, bbox_to_anchor=bbox, ncol=ncol, fontsize=fontsize,
                   frameon=False, handlelength=1.2, handleheight=1.0, borderaxespad=0.2)


def _ego_marker(ax, color="black"):
    # a triangle at the ego origin pointing forward (up in the picture)
    ax.plot([0], [0], marker="^", markersize=7, color=color, markeredgecolor="white",
            markeredgewidth=0.8, linestyle="none")


def _bev_key(grids, mask) -> list[tuple]:
    """The BEV legend's entries for the colours that are not classes (see :func:`bev_image`);
    the faded sample is the commonest class of the columns."""
    key = [((255, 255, 255), "white: free column")]
    if mask is not None:
        counts = np.bincount(np.concatenate([bev_labels(g).ravel() for g in grids]),
                             minlength=FREE + 1)[:FREE]
        c = _COLORS[int(counts.argmax()) if counts.any() else 11].astype(np.float64)
        faded = tuple(np.round(255 - UNOBSERVED_FADE * (255.0 - c)).astype(int))
        key += [(faded, "faded: occupied, not\nvisible (not scored)"),
                (UNOBSERVED_COLOR, "grey: nothing visible\n(not scored)")]
    return key


def plot_bev(pred, gt, path, mask=None, vol_range=OCC3D_RANGE, titles=("prediction",
             "ground truth"), figsize=None, dpi: int = 100) -> Path:
    """Bird's-eye class maps of prediction and ground truth side by side (Occ3D colours).

    Every column shows the class of its topmost non-free voxel (:func:`bev_labels`); x forward
    is up, y left is left, the ego car (a black triangle) is at the origin, axes in metres; a
    legend lists the classes present and what white (free), faded and grey (with ``mask``:
    not visible, not scored) cells mean.

    Args:
        pred: ``[X, Y, Z]`` predicted Occ3D labels.
        gt: ``[X, Y, Z]`` ground-truth labels, or None (then only the prediction is drawn).
        path: PNG to write.
        mask: ``[X, Y, Z]`` bool visibility mask (e.g. ``mask_camera``) applied to both grids
            (:func:`bev_image`): visible voxels in full colour, occupied but invisible columns
            faded, free invisible columns grey. None: all voxels in full colour.
        vol_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` metres of the grid.
    Returns:
        the written path.
    """
    grids = _pred_gt(pred, gt)
    imgs = [bev_image(g, mask) for g in grids]
    # every class a column shows, in full colour or faded
    present = sorted({int(c) for g in grids for c in np.unique(bev_labels(g)) if c != FREE})
    n = len(grids)
    if figsize is None:
        figsize = (4.6 * n + 1.9, 4.9)
    fig = _figure(figsize, dpi)
    legend_w = 1.9 / figsize[0]
    gs = fig.add_gridspec(1, n, left=0.6 / figsize[0], right=1.0 - legend_w, bottom=0.1,
                          top=0.92, wspace=0.18)
    x0, y0, _, x1, y1, _ = vol_range
    for i, img in enumerate(imgs):
        ax = fig.add_subplot(gs[0, i])
        ax.imshow(img, extent=(y1, y0, x0, x1), interpolation="nearest", aspect="equal")
        ax.set_xlim(y1, y0)
        ax.set_ylim(x0, x1)
        _ego_marker(ax)
        ax.set_title(titles[i], fontsize=10)
        ax.set_xlabel("y (m, left +)", fontsize=8)
        if i == 0:
            ax.set_ylabel("x (m, forward +)", fontsize=8)
        ax.tick_params(labelsize=7)
    _legend(fig, present, loc="center left", bbox=(1.0 - legend_w + 0.01, 0.5),
            extra=_bev_key(grids, mask))
    return _save(fig, path)


# --------------------------------------------------------------------------------- (d) 3D


def _surface(sem, mask=None):
    """Occupied voxels with at least one free neighbour (above or sideways): indices, labels."""
    occ = sem != FREE
    if mask is not None:
        occ &= _np(mask, "mask").astype(bool)
    p = np.pad(occ, 1, constant_values=False)
    c = p[1:-1, 1:-1, 1:-1]
    inner = (p[2:, 1:-1, 1:-1] & p[:-2, 1:-1, 1:-1] & p[1:-1, 2:, 1:-1] & p[1:-1, :-2, 1:-1]
             & p[1:-1, 1:-1, 2:])
    idx = np.argwhere(c & ~inner)
    return idx, sem[idx[:, 0], idx[:, 1], idx[:, 2]]


def plot_voxels_3d(pred, gt, path, mask=None, vol_range=OCC3D_RANGE, max_points: int = 60000,
                   elev: float = 40.0, azim: float = -160.0, titles=("prediction", "ground truth"),
                   figsize=None, dpi: int = 100) -> Path:
    """3D rendering of prediction and ground truth: the surface voxels' centres as squares in
    their class colours, darker the lower they are (height shading), painter-sorted by depth.

    Fast (a scatter, not ``Axes3D.voxels``): about a second per panel at 200 x 200 x 16.
    The view looks at the scene from behind-left of the ego car (``azim`` -160 degrees puts x
    forward into the picture), z exaggerated 2x.

    Args:
        pred: ``[X, Y, Z]`` predicted Occ3D labels.
        gt: ``[X, Y, Z]`` ground truth, or None (prediction only).
        path: PNG to write.
        mask: optional ``[X, Y, Z]`` bool; voxels outside it are not drawn.
        vol_range: grid extent in metres.
        max_points: per panel; more surface voxels are subsampled (deterministically).
        elev, azim: camera angles (degrees) of the 3D view.
    Returns:
        the written path.
    """
    grids = _pred_gt(pred, gt)
    X, Y, Z = grids[0].shape
    x0, y0, z0, x1, y1, z1 = vol_range
    vs = np.array([(x1 - x0) / X, (y1 - y0) / Y, (z1 - z0) / Z])
    n = len(grids)
    if figsize is None:
        figsize = (5.2 * n + 1.9, 5.0)
    fig = _figure(figsize, dpi)
    legend_w = 1.9 / figsize[0]
    panel_w_pt = 72.0 * figsize[0] * (1.0 - legend_w) / n
    size = (1.1 * panel_w_pt / max(X, Y)) ** 2  # marker area (points^2) ~ one voxel
    present = set()
    rng = np.random.default_rng(0)
    panel = (1.0 - legend_w) / n
    for i, g in enumerate(grids):
        ax = fig.add_subplot(1, n, i + 1, projection="3d", computed_zorder=False)
        # a margin around each panel: the box's corners and tick labels stay inside the figure
        # and clear of the neighbouring panel's
        ax.set_position((i * panel + 0.1 * panel, 0.02, 0.86 * panel, 0.9))
        idx, lab = _surface(g, mask)
        if len(idx) > max_points:
            keep = np.sort(rng.choice(len(idx), max_points, replace=False))
            idx, lab = idx[keep], lab[keep]
        present.update(int(c) for c in np.unique(lab))
        xyz = np.asarray([x0, y0, z0]) + (idx + 0.5) * vs
        shade = 0.55 + 0.45 * (idx[:, 2:3] + 1) / Z
        col = np.clip(_COLORS[lab] / 255.0 * shade, 0, 1)
        if len(xyz):
            ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=col, s=size, marker="s",
                       linewidths=0, depthshade=False)
        ax.plot([0], [0], [0], marker="^", color="black", markersize=6, linestyle="none")
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        ax.set_zlim(z0, z1)
        ax.set_box_aspect((x1 - x0, y1 - y0, 2.0 * (z1 - z0)), zoom=1.0)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(titles[i], fontsize=10, pad=0)
        ax.tick_params(labelsize=6, pad=0)
        ax.set_xlabel("x (m, forward)", fontsize=7, labelpad=-4)
        ax.set_ylabel("y (m, left)", fontsize=7, labelpad=-4)
        # the z extent is a few voxels: its two end ticks, away from the axis, and a label
        ax.set_zticks([z0, z1])
        ax.set_zticklabels([f"{z0:g}", f"{z1:g}"])
        ax.tick_params(axis="z", pad=2)
        ax.zaxis.set_rotate_label(False)
        ax.set_zlabel("z (m)", fontsize=7, labelpad=-2, rotation=90)
    _legend(fig, sorted(present), loc="center left", bbox=(1.0 - legend_w + 0.01, 0.5))
    return _save(fig, path)


# --------------------------------------------------------------------------------- (e) Gaussians


def plot_gaussians(means, labels, path, opacities=None, vol_range=OCC3D_RANGE, max_points=20000,
                   title: str | None = None, figsize=None, dpi: int = 100) -> Path:
    """The Gaussians' centres coloured by class: a bird's-eye view and a side view.

    Bird's-eye: x forward up, y left left, ego at the centre. Side view: x forward to the right,
    z up. The Occ3D volume is outlined; Gaussians outside it are still drawn when within the
    plot. Drawn in order of height (bird's-eye) / of -y (side) so nearer ones cover farther.

    Args:
        means: ``[M, 3]`` centres in the ego frame (metres).
        labels: ``[M]`` Occ3D class ids (0..17, coloured with ``OCC3D_COLORS``), or ``[M, 3]``
            RGB colours in [0, 1].
        path: PNG to write.
        opacities: optional ``[M]`` in [0, 1]: marker transparency (floored at 0.15).
        vol_range: the volume outlined and the plot limits (metres, with a 10% margin).
        max_points: more Gaussians than this are subsampled (deterministically).
    Returns:
        the written path.
    """
    m = _np(means, "means", np.float64)
    if m.ndim != 2 or m.shape[1] != 3:
        raise GausstrError(f"means must have shape [M, 3], got {tuple(m.shape)}")
    M = m.shape[0]
    lab = _np(labels, "labels")
    classes = None
    if lab.ndim == 1 and lab.shape[0] == M:
        classes = np.clip(lab.astype(np.int64), 0, FREE)
        rgb = _GAUSS_COLORS[classes] / 255.0
    elif lab.ndim == 2 and lab.shape == (M, 3):
        rgb = np.clip(lab.astype(np.float64), 0.0, 1.0)
    else:
        raise GausstrError(f"labels must be [M] class ids or [M, 3] colours for M={M} means, "
                           f"got {tuple(lab.shape)}")
    alpha = np.ones(M)
    if opacities is not None:
        op = _np(opacities, "opacities", np.float64).reshape(-1)
        if op.shape[0] != M:
            raise GausstrError(f"opacities has {op.shape[0]} entries for {M} means")
        alpha = np.clip(op, 0.15, 1.0)
    if M > max_points:
        keep = np.sort(np.random.default_rng(0).choice(M, max_points, replace=False))
        m, rgb, alpha = m[keep], rgb[keep], alpha[keep]
        classes = classes[keep] if classes is not None else None
    rgba = np.concatenate([rgb, alpha[:, None]], axis=1)
    x0, y0, z0, x1, y1, z1 = vol_range
    if figsize is None:
        figsize = (11.0 if classes is not None else 9.5, 5.0)
    fig = _figure(figsize, dpi)
    legend_w = 1.9 / figsize[0] if classes is not None else 0.02
    gs = fig.add_gridspec(1, 2, width_ratios=(1.0, 1.2), left=0.6 / figsize[0],
                          right=1.0 - legend_w, bottom=0.11, top=0.9 if title else 0.93,
                          wspace=0.25)
    s = max(1.0, min(12.0, 3.0e4 / max(len(m), 1)))
    # bird's-eye
    ax = fig.add_subplot(gs[0, 0])
    o = np.argsort(m[:, 2], kind="stable")
    ax.scatter(m[o, 1], m[o, 0], c=rgba[o], s=s, linewidths=0)
    ax.add_patch(_rect(y0, x0, y1 - y0, x1 - x0))
    _ego_marker(ax)
    my, mx = 0.1 * (y1 - y0), 0.1 * (x1 - x0)
    ax.set_xlim(y1 + my, y0 - my)
    ax.set_ylim(x0 - mx, x1 + mx)
    ax.set_aspect("equal")
    ax.set_title(f"bird's-eye ({len(m)} Gaussians)", fontsize=9)
    ax.set_xlabel("y (m, left +)", fontsize=8)
    ax.set_ylabel("x (m, forward +)", fontsize=8)
    ax.tick_params(labelsize=7)
    # side view (looking from the left: x to the right, z up)
    ax = fig.add_subplot(gs[0, 1])
    o = np.argsort(-m[:, 1], kind="stable")
    ax.scatter(m[o, 0], m[o, 2], c=rgba[o], s=s, linewidths=0)
    ax.add_patch(_rect(x0, z0, x1 - x0, z1 - z0))
    ax.plot([0], [0], marker=">", markersize=7, color="black", linestyle="none")
    zm = 0.5 * (z1 - z0)
    ax.set_xlim(x0 - mx, x1 + mx)
    ax.set_ylim(z0 - zm, z1 + zm)
    ax.set_title("side view", fontsize=9)
    ax.set_xlabel("x (m, forward +)", fontsize=8)
    ax.set_ylabel("z (m, up +)", fontsize=8)
    ax.tick_params(labelsize=7)
    if classes is not None:
        _legend(fig, [int(c) for c in np.unique(classes)], loc="center left",
                bbox=(1.0 - legend_w + 0.01, 0.5), colors=_GAUSS_COLORS)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def _rect(x, y, w, h):
    from matplotlib.patches import Rectangle

    return Rectangle((x, y), w, h, fill=False, edgecolor="0.4", linewidth=0.8, linestyle="--")


# --------------------------------------------------------------------------------- (f) query


def plot_activation(images, act_maps, bev_act, prompt: str, path, names=None,
                    vol_range=OCC3D_RANGE, vmax: float | None = None, figsize=None,
                    dpi: int = 100, note: str = "") -> Path:
    """Where in the scene is ``prompt``: per-view activation heat maps over the images (2 x 3
    nuScenes layout) and a bird's-eye activation map (x forward up, ego at the centre).

    Args:
        images: ``[V, 3, H, W]`` RGB in [0, 1], or None (heat maps on black).
        act_maps: ``[V, H', W']`` the prompt's activation per pixel (e.g. its softmax probability
            on the rendered features; stretched over the image if ``H', W'`` differ).
        bev_act: ``[X, Y]`` bird's-eye activation (e.g. the max over z of the prompt's voxel
            activation), indexed like the grid.
        prompt: the text prompt (the title).
        path: PNG to write.
        names: camera names for placement / titles.
        vmax: top of the colour scale (default: the largest activation, at least 1e-6);
            the bottom is 0.
        note: appended to the title (e.g. "not found (max p = 1e-06 < 0.5)").
    Returns:
        the written path.
    """
    act = _np(act_maps, "act_maps", np.float32)
    _check_ndim(act, 3, "act_maps", "[V, H, W]")
    bev = _np(bev_act, "bev_act", np.float32)
    _check_ndim(bev, 2, "bev_act", "[X, Y]")
    V = act.shape[0]
    imgs = _images(images) if images is not None else None
    if imgs is not None and imgs.shape[0] != V:
        raise GausstrError(f"images has {imgs.shape[0]} views, act_maps {V}")
    H, W = (imgs.shape[1:3] if imgs is not None else act.shape[1:])
    if vmax is None:
        vmax = max(float(np.nanmax(act, initial=0.0)), float(np.nanmax(bev, initial=0.0)), 1e-6)
    rows, cols, _ = view_layout(V, names)
    if figsize is None:
        pw = 2.7
        img_w, img_h = cols * pw, rows * pw * H / W * 1.12
        figsize = (img_w + img_h + 1.4, img_h + 0.45)
    fig = _figure(figsize, dpi)
    img_frac = (figsize[0] - figsize[1] - 0.95) / figsize[0]
    top = 0.45 / figsize[1]
    rows, cols, pos = view_layout(V, names)
    gs = fig.add_gridspec(rows, cols, left=0.005, right=img_frac, bottom=0.01, top=1.0 - top,
                          wspace=0.03, hspace=0.15)
    import matplotlib

    cmap = matplotlib.colormaps["inferno"]
    for v, n in enumerate(_view_names(names, V)):
        ax = fig.add_subplot(gs[pos[v][0], pos[v][1]])
        ax.set_axis_off()
        extent = (0, W, H, 0)
        if imgs is not None:
            gray = imgs[v].mean(axis=2)
            ax.imshow(gray, cmap="gray", vmin=0, vmax=1, extent=extent, interpolation="nearest")
            ax.imshow(act[v], cmap=cmap, vmin=0, vmax=vmax, alpha=0.6, extent=extent,
                           interpolation="bilinear")
        else:
            ax.imshow(act[v], cmap=cmap, vmin=0, vmax=vmax, extent=extent,
                           interpolation="bilinear")
        ax.set_title(n, fontsize=7, pad=2)
    x0, y0, _, x1, y1, _ = vol_range
    bw = (figsize[1] - 0.9) / figsize[0]
    bx = img_frac + 0.55 / figsize[0]
    ax = fig.add_axes((bx, 0.11, bw, (figsize[1] - 0.9) / figsize[1]))
    ax.imshow(bev[::-1, ::-1], cmap=cmap, vmin=0, vmax=vmax, extent=(y1, y0, x0, x1),
              interpolation="nearest")
    ax.set_xlim(y1, y0)
    ax.set_ylim(x0, x1)
    _ego_marker(ax, color="cyan")
    ax.set_title("bird's-eye (max over z)", fontsize=8)
    ax.set_xlabel("y (m, left +)", fontsize=7)
    ax.set_ylabel("x (m, forward +)", fontsize=7)
    ax.tick_params(labelsize=6)
    cax = fig.add_axes((bx + bw + 0.1 / figsize[0], 0.11,
                        0.12 / figsize[0], (figsize[1] - 0.9) / figsize[1]))
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    cb = fig.colorbar(ScalarMappable(norm=Normalize(0, vmax), cmap=cmap), cax=cax)
    cb.ax.tick_params(labelsize=6)
    cb.set_label("activation", fontsize=7)
    fig.suptitle(f"query: \u201c{prompt}\u201d" + (f" \u2014 {note}" if note else ""), fontsize=10)
    return _save(fig, path)
