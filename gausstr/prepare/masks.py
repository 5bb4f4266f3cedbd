"""``gausstr prepare masks``: auxiliary segmentation labels (Grounded-SAM 2) per camera image.

Usage::

    gausstr prepare masks --index I --out data/nuscenes_grounded_sam2 \\
        --model my_gsam2:build          # a factory importable from PYTHONPATH
    gausstr prepare masks --index I --out DIR --hub /models/gsam2_hub grounded_sam2

The factory (``module:function``, or the torch.hub entry ``--model`` of ``--hub``) is called
once with the ``--model-arg key=value`` keywords (and ``prompts=[...]`` when ``--prompts`` is
given) and returns a callable ``segment(image) -> labels``: ``image`` an RGB ``uint8
[H, W, 3]`` numpy array, ``labels`` integer ``[H, W]`` (numpy or tensor; 0 = unlabelled, as
the segmentation loss ignores label 0). Grounded-SAM 2 itself is not vendored: wrap its
predictor in such a callable.

Writes ``OUT/<image stem>.png`` (8-bit greyscale; or ``.npy`` uint8 with ``--format npy``),
as ``data.seg_dir`` is read by :class:`gausstr.data.OccDataset`.
"""

from __future__ import annotations

import argparse

import numpy as np

from ..errors import GausstrError
from . import plain_help
from .common import (
    add_common_args,
    autocast,
    load_model,
    pick_device,
    prepare_items,
    report,
    run_images,
)

__all__ = ["main", "to_uint8_labels"]


def to_uint8_labels(labels, shape, source: str = "mask model") -> np.ndarray:
    """Integer labels ``[H, W]`` (numpy / tensor) -> ``uint8 [H, W]``; checks shape and range."""
    if hasattr(labels, "detach"):
        labels = labels.detach().cpu().numpy()
    a = np.asarray(labels)
    if a.ndim == 3 and a.shape[0] == 1:
        a = a[0]
    if a.shape != tuple(shape):
        raise GausstrError(f"{source} returned labels of shape {a.shape}, expected {tuple(shape)}"
                           " (one integer label per pixel)")
    if a.dtype.kind == "f":
        if not np.all(np.isfinite(a)) or np.any(a != np.round(a)):
            raise GausstrError(f"{source} returned non-integer labels")
    elif a.dtype.kind not in "iub":
        raise GausstrError(f"{source} returned labels of dtype {a.dtype}, expected integers")
    if a.size and (a.min() < 0 or a.max() > 255):
        raise GausstrError(f"{source} returned labels in [{a.min()}, {a.max()}]; uint8 maps need "
                           f"0..255")
    return a.astype(np.uint8)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gausstr prepare masks", description=plain_help(__doc__))
    add_common_args(p, batch_size=1)
    p.add_argument("--model", default=None,
                   help="module:function factory, or the torch.hub entry of --hub")
    p.add_argument("--hub", nargs="+", default=None, metavar=("DIR", "NAME"),
                   help="local torch.hub directory (or GitHub repo), optionally followed by "
                        "the entry name (else --model)")
    p.add_argument("--prompts", default=None,
                   help="YAML of prompts passed to the factory as prompts=[...]")
    p.add_argument("--model-arg", action="append", default=[],
                   help="key=value keyword for the factory (repeatable)")
    p.add_argument("--format", default="png", choices=["png", "npy"],
                   help="mask file format: png (uint8 label image) or npy (default png)")
    return p


def main(argv: list[str]) -> int:
    import torch

    from .features import _parse_kv

    args = build_parser().parse_args(argv)
    device = pick_device(args.device)
    items, shard = prepare_items(args)
    kwargs = _parse_kv(args.model_arg)
    if args.prompts:
        from .text import read_prompts

        kwargs["prompts"] = read_prompts(args.prompts)
    hub, name = None, args.model
    if args.hub:
        if len(args.hub) > 2:
            raise GausstrError("--hub takes DIR [NAME]")
        hub = args.hub[0]
        if len(args.hub) == 2:
            name = args.hub[1]
    if not name:
        raise GausstrError("prepare masks needs --model module:function, or --hub DIR NAME")
    segment = load_model(name, hub, what="mask model", **kwargs)
    if not callable(segment):
        raise GausstrError(f"mask model '{name}' returned a {type(segment).__name__}, not "
                           f"a callable segment(image) -> [H, W] labels")
    if hasattr(segment, "to") and hasattr(segment, "eval"):
        segment = segment.to(device).eval()
    fp16 = not args.fp32

    @torch.no_grad()
    def process(batch_items, images):
        outs = []
        for it, im in zip(batch_items, images):
            with autocast(device, fp16):
                lab = segment(im)
            outs.append(to_uint8_labels(lab, im.shape[:2], f"mask model (on {it.path.name})"))
        return outs

    ext = f".{args.format}"
    summary = run_images(items, args.out, ext, process, args.batch_size, "masks", args.workers,
                         not args.no_progress)
    return report(summary, "masks", args.out, shard)
