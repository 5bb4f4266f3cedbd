"""Pictures of what GaussTR sees and predicts (matplotlib, PNG, no display needed).

Drawing functions (:mod:`gausstr.viz.draw`) work on plain arrays / tensors; the CLI handlers
``gausstr viz`` and ``gausstr query`` (:mod:`gausstr.viz.cli`) load a sample (and a checkpoint)
and call them.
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

__all__ = [
    "plot_images", "plot_renders", "plot_bev", "plot_voxels_3d", "plot_gaussians",
    "plot_activation", "bev_labels", "bev_image", "pca_colors", "view_layout",
    "NUSCENES_CAMERAS", "UNOBSERVED_COLOR", "UNOBSERVED_FADE", "cli_viz", "cli_query",
]


def cli_viz(args) -> int:
    """``gausstr viz`` (see :func:`gausstr.viz.cli.cli_viz`)."""
    from .cli import cli_viz as _f

    return _f(args)


def cli_query(args) -> int:
    """``gausstr query`` (see :func:`gausstr.viz.cli.cli_query`)."""
    from .cli import cli_query as _f

    return _f(args)
