"""``gausstr prepare WHAT ...``: real-data preparation.

``WHAT`` is one of the modules of this package (``nuscenes``: the Occ3D-nuScenes sample index;
``depth``, ``features``, ``text``, ``masks``: foundation-model preprocessing), each exposing
``main(argv: list[str]) -> int`` with its own argument parser.
"""

from __future__ import annotations

import importlib
import re

from ..errors import GausstrError

__all__ = ["cli_prepare", "STEPS", "plain_help"]

# step -> (module, one-line help)
STEPS = {
    "nuscenes": ("nuscenes", "nuScenes JSON tables + Occ3D gts -> the gausstr sample index"),
    "depth": ("depth", "metric depth maps (Metric3D v2) for every camera image of an index"),
    "features": ("features", "VFM patch feature maps for every camera image of an index"),
    "text": ("text", "text prototypes for a prompt vocabulary (CLIP / Talk2DINO)"),
    "masks": ("masks", "Grounded-SAM 2 auxiliary segmentation masks"),
}


def plain_help(doc: str) -> str:
    """The first paragraph of a module docstring as ``--help`` text: reST markup
    (````code````, ``:func:`x```) removed and a leading ```gausstr prepare X``: `` dropped."""
    first = " ".join((doc or "").strip().split("\n\n")[0].split())
    first = re.sub(r":\w+:`([^`]*)`", r"\1", first).replace("``", "")
    first = re.sub(r"^gausstr prepare \w+:\s*", "", first)
    return first[:1].upper() + first[1:]


def cli_prepare(args) -> int:
    what = args.what
    if what is None or what not in STEPS:
        listing = "; ".join(f"{k}: {v[1]}" for k, v in STEPS.items())
        raise GausstrError(f"gausstr prepare needs one of: {listing}"
                           if what is None else f"unknown prepare step '{what}' ({listing})")
    mod = importlib.import_module(f"{__name__}.{STEPS[what][0]}")
    try:
        return int(mod.main(list(args.rest)) or 0)
    except SystemExit as e:  # the step's own parser: --help (0) or a usage error (2), printed
        return e.code if isinstance(e.code, int) else 2
