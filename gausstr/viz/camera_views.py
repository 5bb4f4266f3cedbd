"""Pictures in the cameras' image space: the input images, rendered depth and features next to
their targets, and an open-vocabulary query's heat maps, each view in the nuScenes 2 x 3 layout
(top row front-left, front, front-right; bottom row back-left, back, back-right).

Conventions and the ``figsize`` / ``dpi`` contract: :mod:`gausstr.viz.draw`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..classes import OCC3D_RANGE
from ..errors import GausstrError
from .canvas import _check_ndim, _ego_marker, _figure, _np, _save

# nuScenes camera order (the order the sample index stores the six views in).
NUSCENES_CAMERAS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                    "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
# (row, col) of each camera in the 2 x 3 picture
_GRID_POS = {"FRONT_LEFT": (0, 0), "FRONT": (0, 1), "FRONT_RIGHT": (0, 2),
             "BACK_LEFT": (1, 0), "BACK": (1, 1), "BACK_RIGHT": (1, 2)}


# --------------------------------------------------------------------------------- layout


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


# --------------------------------------------------------------------------------- images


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


# --------------------------------------------------------------------------------- renders


def _blas_single_thread():
    """Limit BLAS to one thread when ``threadpoolctl`` is installed (small matrices: threads
    only cost, and on a loaded machine OpenBLAS' spinning threads slow an SVD down badly);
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



# --------------------------------------------------------------------------------- query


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
