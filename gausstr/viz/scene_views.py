"""Pictures of the scene in the ego frame: bird's-eye class maps, a 3D view of the occupancy
grid's surface voxels, and the Gaussians' centres (bird's-eye and side view), all in the Occ3D
class colours with a legend of the classes shown.

Conventions (x forward up in bird's-eye views, ego at the centre, grids indexed ``[x, y, z]``)
and the ``figsize`` / ``dpi`` contract: :mod:`gausstr.viz.draw`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..classes import FREE, OCC3D_CLASSES, OCC3D_COLORS, OCC3D_RANGE
from ..errors import GausstrError
from .canvas import _ego_marker, _figure, _labels, _np, _save

# ------------------------------------------------------------------------- colours and legend

UNOBSERVED_COLOR = (200, 200, 200)  # BEV: free columns entirely outside the visibility mask
UNOBSERVED_FADE = 0.4  # BEV: occupied voxels outside the mask keep this share of their colour
_COLORS = np.asarray(OCC3D_COLORS, dtype=np.uint8)  # [18, 3]
_GAUSS_COLORS = _COLORS.copy()
_GAUSS_COLORS[FREE] = (170, 170, 170)  # "free" (sky) Gaussians: grey, visible on white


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


# --------------------------------------------------------------------------------- bird's-eye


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


# --------------------------------------------------------------------------------- 3D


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

    A scatter, not ``Axes3D.voxels``, so that a full-size grid draws fast.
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


# --------------------------------------------------------------------------------- Gaussians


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

