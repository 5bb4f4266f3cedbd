"""One self-contained HTML file per sample, to turn the scene around in a browser.

:func:`write_viewer` writes a plotly figure with plotly.js inside the file (from the ``plotly``
package, the ``viewer`` extra): no server, no network, no CDN; it opens from disk anywhere.

Layers (click a legend entry to hide or show it; the buttons above switch between the
prediction, the ground truth and both):

- the occupied voxels of the prediction and of the ground truth, one trace per Occ3D class in
  the Occ3D colours (free voxels are empty space and not drawn); with a mask, the voxels
  outside it (not scored) are one grey "outside the mask" trace, as the faded / grey of the
  PNG pictures;
- the Gaussians: a point at each mean, sized by its largest scale, coloured by its class
  (the nearest prompt group) with its opacity as the point's alpha, hover showing both;
- the ego car (a box at the origin) and each camera's frustum (lines to ``frustum_depth``);
- open-vocabulary query activations, one per prompt (a slider picks the prompt): the voxels
  whose activation is above ``query_threshold``, coloured by it.

Hover gives the class, the voxel centre (metres, ego frame) and the density or activation.
Coordinates are written to centimetres, so a frame of ~60k occupied voxels stays a few MB
beside plotly.js' ~4.7 MB.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..classes import FREE, OCC3D_CLASSES, OCC3D_COLORS, OCC3D_RANGE
from ..errors import GausstrError

__all__ = ["write_viewer", "viewer_figure"]

_GREY = "rgb(190,190,190)"


def _plotly():
    try:
        import plotly.graph_objects as go
    except ImportError:
        raise GausstrError("the HTML viewer needs plotly: pip install 'gausstr[viewer]' (or "
                           "pip install plotly)") from None
    return go


def _np(x, name: str, ndim: int | None = None) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    if ndim is not None and a.ndim != ndim:
        raise GausstrError(f"write_viewer: {name} must have {ndim} dimensions, got shape "
                           f"{tuple(a.shape)}")
    return a


def _rgb(label: int) -> str:
    r, g, b = OCC3D_COLORS[label]
    return f"rgb({r},{g},{b})"


def _centres(idx: np.ndarray, vol_range, voxel_size: float) -> np.ndarray:
    """``[n, 3]`` voxel centres (metres) of the integer indices ``idx [n, 3]``."""
    lo = np.asarray(vol_range[:3], np.float64)
    return np.round(lo + (idx + 0.5) * voxel_size, 2).astype(np.float32)


def _voxel_traces(go, sem: np.ndarray, which: str, vol_range, voxel_size, mask, density,
                  size: float) -> list:
    """One Scatter3d per class present in ``sem [X, Y, Z]`` (``which``: the group), plus the
    occupied voxels outside ``mask`` as one grey trace."""
    occ = sem < FREE
    traces = []
    inside = occ if mask is None else occ & mask
    for c in np.unique(sem[inside]).tolist():
        idx = np.argwhere(inside & (sem == c))
        xyz = _centres(idx, vol_range, voxel_size)
        extra = "" if density is None else "<br>density %{customdata[0]:.3f}"
        traces.append(go.Scatter3d(
            x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers",
            name=f"{which}: {c} {OCC3D_CLASSES[c]}", legendgroup=which,
            marker=dict(size=size, color=_rgb(c), symbol="square"),
            customdata=(None if density is None else
                        density[tuple(idx.T)].astype(np.float32)[:, None]),
            hovertemplate=(f"{OCC3D_CLASSES[c]} ({which})<br>x %{{x}} m, y %{{y}} m, "
                           f"z %{{z}} m{extra}<extra></extra>")))
    if mask is not None and (occ & ~mask).any():
        idx = np.argwhere(occ & ~mask)
        xyz = _centres(idx, vol_range, voxel_size)
        traces.append(go.Scatter3d(
            x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers",
            name=f"{which}: outside the mask (not scored)", legendgroup=which,
            visible="legendonly", marker=dict(size=size * 0.8, color=_GREY, opacity=0.35),
            hovertemplate=f"outside the mask ({which})<br>x %{{x}} m, y %{{y}} m, z %{{z}} m"
                          "<extra></extra>"))
    return traces


def _gaussian_traces(go, means, scales, opacities, labels) -> list:
    m = np.round(_np(means, "gaussian means", 2).astype(np.float64), 2).astype(np.float32)
    s = _np(scales, "gaussian scales", 2).max(1)
    o = _np(opacities, "gaussian opacities", 1)
    lab = _np(labels, "gaussian labels", 1).astype(np.int64)
    size = np.clip(2.0 + 6.0 * s / max(float(np.percentile(s, 95)), 1e-6), 2.0, 10.0)
    traces = []
    for c in np.unique(lab).tolist():
        k = lab == c
        r, g, b = OCC3D_COLORS[c] if c != FREE else (190, 190, 190)
        # each point's alpha is its Gaussian's opacity (at least 0.15 to stay visible)
        rgba = [f"rgba({r},{g},{b},{a:.2f})" for a in np.clip(o[k], 0.15, 1.0)]
        traces.append(go.Scatter3d(
            x=m[k, 0], y=m[k, 1], z=m[k, 2], mode="markers", legendgroup="gaussians",
            name=f"Gaussians: {OCC3D_CLASSES[c]}", visible="legendonly",
            marker=dict(size=size[k].astype(np.float32), color=rgba, line=dict(width=0)),
            customdata=np.stack([o[k], s[k]], 1).astype(np.float32),
            hovertemplate=(f"Gaussian, {OCC3D_CLASSES[c]}<br>x %{{x}} m, y %{{y}} m, z %{{z}} m"
                           "<br>opacity %{customdata[0]:.3f}, largest scale %{customdata[1]:.2f} m"
                           "<extra></extra>")))
    return traces


def _rig_traces(go, cam2ego, cam2img, image_size, depth: float) -> list:
    """The ego car (a 4.5 x 2 x 1.6 m box) and one frustum per camera."""
    L, W, H = 4.5, 2.0, 1.6
    x = [-L / 2, L / 2, L / 2, -L / 2] * 2
    y = [-W / 2, -W / 2, W / 2, W / 2] * 2
    z = [0.0] * 4 + [H] * 4
    faces = [(0, 1, 2), (0, 2, 3), (4, 5, 6), (4, 6, 7), (0, 1, 5), (0, 5, 4), (1, 2, 6),
             (1, 6, 5), (2, 3, 7), (2, 7, 6), (3, 0, 4), (3, 4, 7)]
    i, j, k = zip(*faces)
    out = [go.Mesh3d(x=x, y=y, z=z, i=i, j=j, k=k, color="rgb(60,60,60)", opacity=0.8,
                     name="ego car", showlegend=True, hoverinfo="name")]
    if cam2ego is None or cam2img is None or image_size is None:
        return out
    T = _np(cam2ego, "cam2ego", 3).astype(np.float64)
    K = _np(cam2img, "cam2img", 3).astype(np.float64)[:, :3, :3]
    Hh, Ww = image_size
    xs, ys, zs = [], [], []
    for v in range(T.shape[0]):
        corners = np.array([[0, 0, 1], [Ww, 0, 1], [Ww, Hh, 1], [0, Hh, 1]], np.float64)
        rays = corners @ np.linalg.inv(K[v]).T * depth  # camera frame, z = depth
        pts = rays @ T[v, :3, :3].T + T[v, :3, 3]
        c = T[v, :3, 3]
        ring = np.vstack([pts, pts[:1]])
        # the apex to each corner, then the far rectangle; None breaks the line
        for p in pts:
            for lst, a in ((xs, 0), (ys, 1), (zs, 2)):
                lst += [round(float(c[a]), 2), round(float(p[a]), 2), None]
        for lst, a in ((xs, 0), (ys, 1), (zs, 2)):
            lst += [round(float(x), 2) for x in ring[:, a]] + [None]
    out.append(go.Scatter3d(x=xs, y=ys, z=zs, mode="lines",
                            line=dict(color="rgb(30,30,200)", width=3), name="camera frusta",
                            hoverinfo="name"))
    return out


def viewer_figure(*, prediction=None, ground_truth=None, mask=None, density=None,
                  gaussians: dict | None = None, cam2ego=None, cam2img=None,
                  image_size: Sequence[int] | None = None, queries: dict | None = None,
                  vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
                  title: str = "", frustum_depth: float = 4.0, query_threshold: float = 0.05,
                  voxel_px: float = 2.6):
    """The plotly figure :func:`write_viewer` writes (arguments there)."""
    go = _plotly()
    if prediction is None and ground_truth is None and not gaussians and not queries:
        raise GausstrError("write_viewer: nothing to show; give a prediction, the ground "
                           "truth, Gaussians or query activations")
    grids = {}
    for name, g in (("prediction", prediction), ("ground truth", ground_truth)):
        if g is not None:
            grids[name] = _np(g, name, 3).astype(np.int64)
    shapes = {v.shape for v in grids.values()}
    m = None if mask is None else _np(mask, "mask", 3).astype(bool)
    dens = None if density is None else _np(density, "density", 3)
    for a in (m, dens):
        if a is not None:
            shapes.add(a.shape)
    if len(shapes) > 1:
        raise GausstrError(f"write_viewer: the grids differ in shape: {sorted(shapes)}")
    traces, groups = [], []
    for name, g in grids.items():
        t = _voxel_traces(go, g, name, vol_range, voxel_size, m,
                          dens if name == "prediction" else None, voxel_px)
        traces += t
        groups += [name] * len(t)
    if gaussians:
        t = _gaussian_traces(go, gaussians["means"], gaussians["scales"],
                             gaussians["opacities"], gaussians["labels"])
        traces += t
        groups += ["gaussians"] * len(t)
    t = _rig_traces(go, cam2ego, cam2img, image_size, frustum_depth)
    traces += t
    groups += ["rig"] * len(t)
    qnames = list(queries or {})
    for q in qnames:
        act = _np(queries[q], f"query activation '{q}'", 3)
        idx = np.argwhere(act > query_threshold)
        xyz = _centres(idx, vol_range, voxel_size)
        traces.append(go.Scatter3d(
            x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], mode="markers", name=f"query: {q}",
            visible=q == qnames[0],
            marker=dict(size=voxel_px + 1, color=act[tuple(idx.T)].astype(np.float32),
                        colorscale="Inferno", cmin=0.0, cmax=1.0,
                        colorbar=dict(title=dict(text="activation"), x=0.0, xanchor="left",
                                      y=0.35, len=0.45, thickness=12)),
            hovertemplate=(f"'{q}'<br>x %{{x}} m, y %{{y}} m, z %{{z}} m<br>activation "
                           "%{marker.color:.3f}<extra></extra>")))
        groups.append(f"query:{q}")
    fig = go.Figure(traces)

    def visible(show: set):
        vis = []
        for tr, g in zip(traces, groups):
            if g in ("prediction", "ground truth"):
                outside = "outside" in (tr.name or "")
                vis.append(False if g not in show else "legendonly" if outside else True)
            else:
                vis.append(tr.visible if tr.visible is not None else True)
        return vis

    menus = []
    if len(grids) == 2:
        menus.append(dict(type="buttons", direction="right", x=0.0, y=1.0, xanchor="left",
                          yanchor="top",
                          buttons=[dict(label=lab, method="restyle", args=[{"visible":
                                                                            visible(s)}])
                                   for lab, s in (("prediction", {"prediction"}),
                                                  ("ground truth", {"ground truth"}),
                                                  ("both", {"prediction", "ground truth"}))]))
        for tr, vis in zip(fig.data, visible({"prediction"})):
            tr.visible = vis  # the prediction first
    sliders = []
    if len(qnames) > 1:
        first = len(traces) - len(qnames)
        steps = []
        for n, q in enumerate(qnames):
            vis = [tr.visible if i < first else (i - first == n)
                   for i, tr in enumerate(fig.data)]
            steps.append(dict(label=q, method="restyle", args=[{"visible": vis}]))
        sliders.append(dict(active=0, steps=steps, currentvalue=dict(prefix="query: "),
                            x=0.05, len=0.6, y=0.0))
    lo, hi = np.asarray(vol_range[:3], float), np.asarray(vol_range[3:], float)
    span = hi - lo
    fig.update_layout(
        title=dict(text=title, x=0.5, xanchor="center"), updatemenus=menus, sliders=sliders,
        legend=dict(itemsizing="constant", font=dict(size=10)),
        margin=dict(l=0, r=0, t=40, b=0), paper_bgcolor="white",
        scene=dict(xaxis=dict(title="x (m, forward)", range=[lo[0], hi[0]]),
                   yaxis=dict(title="y (m, left)", range=[lo[1], hi[1]]),
                   zaxis=dict(title="z (m)", range=[lo[2], hi[2]]),
                   aspectmode="manual",
                   aspectratio=dict(x=1.0, y=span[1] / span[0], z=max(span[2] / span[0], 0.15)),
                   camera=dict(eye=dict(x=-0.9, y=-0.9, z=0.7))))
    return fig


def write_viewer(path, *, prediction=None, ground_truth=None, mask=None, density=None,
                 gaussians: dict | None = None, cam2ego=None, cam2img=None,
                 image_size: Sequence[int] | None = None, queries: dict | None = None,
                 vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
                 title: str = "", **kw) -> Path:
    """Write one self-contained HTML viewer of a sample (module docstring) to ``path``.

    Args:
        prediction, ground_truth: ``[X, Y, Z]`` Occ3D labels (uint8; 17 = free), either.
        mask: ``[X, Y, Z]`` bool, the scored voxels (e.g. ``mask_camera``), or None.
        density: ``[X, Y, Z]`` the prediction's voxel density (hover), or None.
        gaussians: ``{"means" [N, 3] m, "scales" [N, 3] m, "opacities" [N], "labels" [N]}``
            (ego frame), or None.
        cam2ego: ``[V, 4, 4]`` camera poses (m); cam2img: ``[V, 3|4, 3|4]`` intrinsics of
            the image of ``image_size = (H, W)`` pixels (the frusta; all three or none).
        queries: ``{prompt: [X, Y, Z] activation in [0, 1]}``, or None.
        vol_range, voxel_size: the grid (metres).
        title: the page title.
    Returns:
        ``path``, written through a temporary name (nothing half-written is left).
    """
    from ..atomic import atomic_write_text

    fig = viewer_figure(prediction=prediction, ground_truth=ground_truth, mask=mask,
                        density=density, gaussians=gaussians, cam2ego=cam2ego, cam2img=cam2img,
                        image_size=image_size, queries=queries, vol_range=vol_range,
                        voxel_size=voxel_size, title=title, **kw)
    html = fig.to_html(include_plotlyjs=True, full_html=True,
                       config={"displaylogo": False, "responsive": True})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, html)
    return path
