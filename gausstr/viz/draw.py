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

The functions live in two modules, re-exported here so that ``draw.plot_xxx`` is the one place to
call them from:

* :mod:`gausstr.viz.camera_views`: pictures in the cameras' image space (:func:`plot_images`,
  :func:`plot_renders`, :func:`plot_activation`, with :func:`view_layout` and
  :func:`pca_colors`);
* :mod:`gausstr.viz.scene_views`: pictures of the scene in the ego frame (:func:`plot_bev`,
  :func:`plot_voxels_3d`, :func:`plot_gaussians`, with :func:`bev_labels` and
  :func:`bev_image`) in the Occ3D class colours;

both on :mod:`gausstr.viz.canvas` (array inputs, the figure, the atomic PNG write).
"""

from .camera_views import (
    NUSCENES_CAMERAS,
    pca_colors,
    plot_activation,
    plot_images,
    plot_renders,
    view_layout,
)
from .scene_views import (
    UNOBSERVED_COLOR,
    UNOBSERVED_FADE,
    _surface,  # noqa: F401  (private, but imported from here by earlier code)
    bev_image,
    bev_labels,
    plot_bev,
    plot_gaussians,
    plot_voxels_3d,
)

__all__ = [
    "plot_images", "plot_renders", "plot_bev", "plot_voxels_3d", "plot_gaussians",
    "plot_activation", "bev_labels", "bev_image", "pca_colors", "view_layout",
    "NUSCENES_CAMERAS", "UNOBSERVED_COLOR", "UNOBSERVED_FADE",
]
