"""``gausstr prepare WHAT ...``: real-data preparation.

``WHAT`` is one of the modules of this package (``nuscenes``: the Occ3D-nuScenes sample index;
``depth``, ``features``, ``text``, ``masks``: foundation-model preprocessing), each exposing
``main(argv: list[str]) -> int`` with its own argument parser.
"""

from __future__ import annotations

import importlib

from ..errors import GausstrError, NotYetAvailable

__all__ = ["cli_prepare", "STEPS"]

# step -> (module, one-line help, issue that builds it)
STEPS = {
    "nuscenes": ("nuscenes", "nuScenes JSON tables + Occ3D gts -> the gausstr sample index", 8),
    "depth": ("depth", "metric depth maps (Metric3D v2) for every camera image of an index", 9),
    "features": ("features", "VFM patch feature maps for every camera image of an index", 9),
    "text": ("text", "text prototypes for a prompt vocabulary (CLIP / Talk2DINO)", 9),
    "masks": ("masks", "Grounded-SAM 2 auxiliary segmentation masks", 9),
}


def cli_prepare(args) -> int:
    what = args.what
    if what is None or what not in STEPS:
        listing = "; ".join(f"{k}: {v[1]}" for k, v in STEPS.items())
        raise GausstrError(f"gausstr prepare needs one of: {listing}"
                           if what is None else f"unknown prepare step '{what}' ({listing})")
    mod_name, _, issue = STEPS[what]
    try:
        mod = importlib.import_module(f"{__name__}.{mod_name}")
    except ModuleNotFoundError as e:
        if e.name == f"{__name__}.{mod_name}":
            raise NotYetAvailable(f"'gausstr prepare {what}' is not built yet (issue {issue})") \
                from None
        raise
    return int(mod.main(list(args.rest)) or 0)
