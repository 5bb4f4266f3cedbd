"""Pictures of what GaussTR sees and predicts (matplotlib, PNG, no display needed).

* :mod:`gausstr.viz.draw`: drawing functions on plain arrays / tensors, one PNG each (camera
  pictures in :mod:`~gausstr.viz.camera_views`, ego-frame scene pictures in
  :mod:`~gausstr.viz.scene_views`, re-exported by ``draw``);
* :mod:`gausstr.viz.pictures`: one sample's pictures and open-vocabulary queries, from files
  (:func:`draw_sample`, :func:`query`) or from a model and a batch in memory
  (:func:`draw_batch`, :func:`query_batch`);
* :mod:`gausstr.viz.cli`: the ``gausstr viz`` / ``gausstr query`` handlers, argparse adapters of
  :func:`draw_sample` / :func:`query`.

The drawing functions import nothing heavy; the rest (torch, the model, the data) loads on first
use of its names.
"""

from .draw import (
    NUSCENES_CAMERAS,
    UNOBSERVED_COLOR,
    UNOBSERVED_FADE,
    bev_image,
    bev_labels,
    pca_colors,
    plot_activation,
    plot_bev,
    plot_gaussians,
    plot_images,
    plot_renders,
    plot_voxels_3d,
    view_layout,
)

# name -> submodule that defines it, imported on first access (PEP 562)
_LAZY = {
    "draw_sample": "pictures", "draw_batch": "pictures", "query": "pictures",
    "query_batch": "pictures", "load_sample": "pictures", "camera_names": "pictures",
    "QUERY_TEMPERATURE": "pictures", "cli_viz": "cli", "cli_query": "cli",
}

__all__ = [
    "plot_images", "plot_renders", "plot_bev", "plot_voxels_3d", "plot_gaussians",
    "plot_activation", "bev_labels", "bev_image", "pca_colors", "view_layout",
    "NUSCENES_CAMERAS", "UNOBSERVED_COLOR", "UNOBSERVED_FADE", *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        value = getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
