"""``gausstr prepare WHAT ...``: real-data preparation.

``WHAT`` is one of the modules of this package (``nuscenes``: the Occ3D-nuScenes sample index;
``depth``, ``features``, ``text``, ``masks``: foundation-model preprocessing), each exposing
``main(argv: list[str]) -> int`` with its own argument parser.
"""

from __future__ import annotations

import importlib

from ..errors import GausstrError

__all__ = ["cli_prepare", "STEPS"]

# step -> (module, one-line help)
STEPS = {
    "nuscenes": ("nuscenes", "nuScenes JSON tables + Occ3D gts -> the gausstr sample index"),
    "depth": ("depth", "metric depth maps (Metric3D v2) for every camera image of an index"),
    "features": ("features", "VFM patch feature maps for every camera image of an index"),
    "text": ("text", "text prototypes for a prompt vocabulary (CLIP / Talk2DINO)"),
    "masks": ("masks", "Grounded-SAM 2 auxiliary segmentation masks"),
}


def cli_prepare(args) -> int:
    what = args.what
    if what is None or what not in STEPS:
        listing = "; ".join(f"{k}: {v[1]}" for k, v in STEPS.items())
        raise GausstrError(f"gausstr prepare needs one of: {listing}"
                           if what is None else f"unknown prepare step '{what}' ({listing})")
    mod = importlib.import_module(f"{__name__}.{STEPS[what][0]}")
    return int(mod.main(list(args.rest)) or 0)
