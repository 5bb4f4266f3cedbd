"""``gausstr prepare features``: VFM patch feature maps for every camera image of an index.

Usage::

    gausstr prepare features --index I --out DIR --model dinov2_vitb14_reg \\
        --weights checkpoints/dinov2_vitb14_reg4_pretrain.pth          # the project's own ViT
    gausstr prepare features --index I --out DIR --model featup_maskclip --hub /models/FeatUp \\
        --config gausstr_featup                                          # any torch.hub model

Each image is augmented as the dataset does at test time (:func:`gausstr.data.
augmentation_matrix`: resize by ``data.resize`` of the preset, bottom-aligned horizontally
centred crop of ``data.image_size``), run through the model, and written as
``OUT/<image stem>.npy``: float16 ``[C, h, w]``.

* ``dinov2*``: :class:`gausstr.model.backbone.DINOv2Backbone` built from ``model.vit`` of the
  preset (ImageNet normalisation; L2-normalised patch tokens, exactly what
  ``model.feature_source: dinov2`` computes on the fly), weights from ``--weights`` (default
  ``model.vit.checkpoint``).
* anything else: the hub entry / ``module:function`` factory is called with ``--model-arg
  k=v`` keywords and the model as ``model(x) -> [B, C, h, w]`` on images normalised by
  ``--norm`` (imagenet | clip | none: [0, 1]). ``--feature-stride S`` average-pools the
  output to the ``(H/S) x (W/S)`` grid (full-resolution FeatUp maps of 432 x 768 x 512 would
  be 340 MB per image in float16).
* ``featup_maskclip``: alias of the entry ``maskclip`` of mhamilton723/FeatUp (``--hub`` a
  local checkout, else the GitHub repo), ``use_norm=False``, pooled to the preset's
  ``model.patch_size`` grid (27 x 48 at 432 x 768). That the reference stored FeatUp features
  at this grid is our reading of its config (patch 16), not checked against its files.

``OUT/features.json`` records the model, the preset's augmentation and, per original image
size ``"H0xW0"``, the grid geometry in original-image pixels: ``{"grids": {"900x1600":
{"grid": [h, w], "feature_stride": [sx, sy], "feature_origin": [u0, v0]}}}`` (the index's
per-camera fields of the same names). :class:`gausstr.data.OccDataset` reads it from
``data.feature_dir``; without it the dataset assumes the grid spans the whole original image,
which holds when the crop keeps the whole resized image (nuScenes at resize 0.56 / 0.48).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from ..arguments import positive_int
from ..atomic import atomic_write_text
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

__all__ = ["main", "augment", "NORMS", "ALIASES"]

NORMS = {
    "imagenet": ((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)),
    "clip": ((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)),
    "none": ((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)),
}


# --model aliases: name -> (default --hub, hub entry, entry keywords)
ALIASES = {
    # FeatUp's MaskCLIP upsampler: model(x [B,3,H,W] ImageNet-normalised) -> [B,512,H,W]
    "featup_maskclip": ("mhamilton723/FeatUp", "maskclip", {"use_norm": False}),
}
HOW_TO_GET = ("on a machine with internet, `git clone` the model's torch.hub repository (e.g. "
              "https://github.com/mhamilton723/FeatUp) and let it fetch its weights once "
              "(torch.hub's cache, ~/.cache/torch/hub), copy both here and pass --hub <checkout>")


def augment(img: np.ndarray, resize: float, out_size) -> tuple[np.ndarray, np.ndarray]:
    """The dataset's test-time augmentation of an RGB ``uint8 [H0, W0, 3]`` image.

    Returns ``(image uint8 [H, W, 3], img_aug_mat [4, 4])`` (PIL bilinear resize by ``resize``,
    bottom-aligned, horizontally centred crop of ``out_size = (H, W)``)."""
    from PIL import Image

    from ..data import augmentation_matrix

    H0, W0 = img.shape[:2]
    H, W = int(out_size[0]), int(out_size[1])
    A, (newW, newH), (x0, y0) = augmentation_matrix((H0, W0), resize, (H, W))
    im = Image.fromarray(img)
    if (newW, newH) != (W0, H0):
        im = im.resize((newW, newH), Image.BILINEAR)
    im = im.crop((x0, y0, x0 + W, y0 + H))
    return np.asarray(im), A


def _grid_meta(A: np.ndarray, out_size, grid) -> dict:
    H, W = out_size
    h, w = grid
    sx, sy = A[0, 0], A[1, 1]
    return {"feature_stride": [(W / w) / sx, (H / h) / sy],
            "feature_origin": [-A[0, 3] / sx, -A[1, 3] / sy], "grid": [h, w]}


def _parse_kv(items) -> dict:
    from ..config import yaml_value

    out = {}
    for s in items or []:
        if "=" not in s:
            raise GausstrError(f"--model-arg '{s}' must be key=value")
        k, v = s.split("=", 1)
        out[k] = yaml_value(v, f"--model-arg {k}")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gausstr prepare features",
                                description=plain_help(__doc__))
    add_common_args(p, batch_size=4)
    p.add_argument("--model", required=True,
                   help="dinov2_vitb14_reg (the project's ViT), or a torch.hub entry of --hub, "
                        "or module:function")
    p.add_argument("--hub", default=None, help="local torch.hub directory or GitHub repo")
    p.add_argument("--weights", default=None,
                   help="DINOv2 state dict (default: the preset's model.vit.checkpoint)")
    p.add_argument("--config", default=None,
                   help="preset / YAML giving data.resize, data.image_size, model.vit "
                        "(default: gausstr_talk2dino for dinov2, else gausstr_featup)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="config override a.b=value (repeatable)")
    p.add_argument("--norm", default="imagenet", choices=sorted(NORMS),
                   help="input normalisation of hub models (default imagenet)")
    p.add_argument("--model-arg", action="append", default=[],
                   help="key=value keyword for the hub entry / factory (repeatable)")
    p.add_argument("--feature-stride", type=positive_int, default=None,
                   help="average-pool the model's output to the (H/S) x (W/S) grid of the "
                        "input (default: keep it; aliases such as featup_maskclip: the "
                        "preset's model.patch_size)")
    return p


def _dinov2(cfg, weights: str | None):
    from ..model.backbone import DINOv2Backbone, DinoVisionTransformer, load_dinov2_weights

    v = cfg.model.vit
    vit = DinoVisionTransformer(v.embed_dim, v.depth, v.num_heads, v.mlp_ratio, v.patch_size,
                                v.num_registers, v.pretrained_size, v.interpolate_antialias,
                                v.interpolate_offset)
    path = weights or v.checkpoint
    if not path:
        raise GausstrError("prepare features --model dinov2*: give --weights FILE (download "
                           "dinov2_vitb14_reg4_pretrain.pth from facebookresearch/dinov2)")
    load_dinov2_weights(vit, path)
    return DINOv2Backbone(vit), None


def main(argv: list[str]) -> int:
    import torch

    from ..config import load_config

    args = build_parser().parse_args(argv)
    is_dino = args.model.startswith("dinov2") and args.hub is None
    cfg = load_config(args.config or ("gausstr_talk2dino" if is_dino else "gausstr_featup"),
                      args.overrides)
    out_size = (int(cfg.data.image_size[0]), int(cfg.data.image_size[1]))
    resize = float(cfg.data.resize)
    device = pick_device(args.device)
    items, shard = prepare_items(args)
    if is_dino:
        model, norm = _dinov2(cfg, args.weights)
    else:
        name, hub, kw = args.model, args.hub, _parse_kv(args.model_arg)
        if name in ALIASES:
            default_hub, name, akw = ALIASES[args.model]
            hub = hub or default_hub
            kw = {**akw, **kw}
        model = load_model(name, hub, what="feature model", how_to_get=HOW_TO_GET, **kw)
        norm = NORMS[args.norm]
    model = model.to(device).eval()
    fp16 = not args.fp32
    if norm is not None:
        mean = torch.tensor(norm[0], device=device).view(1, 3, 1, 1)
        std = torch.tensor(norm[1], device=device).view(1, 3, 1, 1)
    meta: dict = {}
    stride = args.feature_stride
    if stride is None and args.model in ALIASES:
        stride = int(cfg.model.patch_size)

    from ..data import augmentation_matrix

    @torch.no_grad()
    def process(batch_items, images):
        x = torch.from_numpy(np.stack(images)).to(device)
        x = x.permute(0, 3, 1, 2).float().div_(255.0)
        if norm is not None:
            x = (x - mean) / std
        with autocast(device, fp16):
            f = model(x)
        if isinstance(f, (tuple, list)):
            f = f[0]
        if stride and hasattr(f, "ndim") and f.ndim == 4:
            grid = (out_size[0] // stride, out_size[1] // stride)
            if tuple(f.shape[-2:]) != grid:
                f = torch.nn.functional.adaptive_avg_pool2d(f.float(), grid)
        if not hasattr(f, "ndim") or f.ndim != 4 or f.shape[0] != len(images):
            raise GausstrError(f"feature model '{args.model}' must return [B, C, h, w] for a "
                               f"batch of {len(images)}; got "
                               f"{getattr(f, 'shape', type(f).__name__)}")
        for it in batch_items:
            key = f"{it.orig_size[0]}x{it.orig_size[1]}"
            if key not in meta:
                A = augmentation_matrix(it.orig_size, resize, out_size)[0]
                meta[key] = _grid_meta(A, out_size, tuple(f.shape[-2:]))
        return list(f.float().cpu().numpy().astype(np.float16))

    summary = run_images(items, args.out, ".npy", process, args.batch_size, "features",
                         args.workers, not args.no_progress,
                         transform=lambda im: augment(im, resize, out_size)[0])
    if meta:
        info = {"model": args.model, "hub": args.hub, "resize": resize,
                "image_size": list(out_size), "norm": None if is_dino else args.norm,
                "pooled_to_stride": stride, "grids": meta}
        out = Path(args.out) / "features.json"
        atomic_write_text(out, json.dumps(info, indent=1) + "\n")
    return report(summary, "features", args.out, shard)
