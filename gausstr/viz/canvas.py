"""The canvas shared by the drawing modules: array inputs checked and copied to the CPU, a
matplotlib :class:`~matplotlib.figure.Figure` without ``pyplot``, its atomic PNG write, and the
ego-car marker of the bird's-eye panels.

Matplotlib is imported only inside the functions, so importing this module stays light.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..classes import FREE
from ..errors import GausstrError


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


def _ego_marker(ax, color="black"):
    # a triangle at the ego origin pointing forward (up in the picture)
    ax.plot([0], [0], marker="^", markersize=7, color=color, markeredgecolor="white",
            markeredgewidth=0.8, linestyle="none")

