"""``gausstr prepare depth``: metric depth maps (Metric3D v2) for every camera image of an index.

Usage::

    gausstr prepare depth --index data/nuscenes_index --out data/nuscenes_metric3d \\
        --model metric3d_vit_large --hub /models/Metric3D [--weights metric_depth_vit_large.pth]

Writes ``OUT/<image stem>.npy``: float16 ``[H0, W0]`` metric depth (metres) of the original
image, as ``data.depth_dir`` is read by :class:`gausstr.data.OccDataset`.

Metric3D v2 conventions (its hubconf / README): the image is resized to fit
``616 x 1064`` keeping its aspect ratio (``scale = min(616 / H0, 1064 / W0)``, size
``int(H0 * scale) x int(W0 * scale)``, bilinear), padded symmetrically (the extra row / column
at the bottom / right) with the ImageNet mean colour, normalised with the ImageNet mean / std in
0-255 units (so the padding is 0), and ``model.inference({"input": x})`` returns
``(pred_depth [B, 1, 616, 1064], confidence, output_dict)``. The prediction is unpadded,
resized back to ``H0 x W0`` (bilinear), and the canonical depth (camera focal 1000) is made
metric by ``f_x * scale / 1000`` (``f_x`` of the index's ``cam2img``), then clamped to
``[0, 300]`` m.

The model comes from ``--hub`` (a local checkout of YvanYin/Metric3D, or the GitHub repo name
when online) or a ``module:function`` factory; any model with the same ``inference``
interface (or a plain ``model(x) -> [B, 1, h, w]``) works.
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

__all__ = ["main", "metric3d_geometry", "preprocess", "postprocess", "INPUT_SIZE",
           "CANONICAL_FOCAL", "MEAN", "STD"]

INPUT_SIZE = (616, 1064)  # (H, W) of Metric3D v2's ViT models
CANONICAL_FOCAL = 1000.0  # pixels
MEAN = (123.675, 116.28, 103.53)  # ImageNet, 0-255 units
STD = (58.395, 57.12, 57.375)
MAX_DEPTH = 300.0  # metres
DEFAULT_HUB = "yvanyin/metric3d"  # torch.hub repo of the metric3d_* entries (needs internet
# unless already in torch.hub's cache)

HOW_TO_GET = ("on a machine with internet: `git clone https://github.com/YvanYin/Metric3D` and "
              "download metric_depth_vit_large_800k.pth (its README's model zoo); copy both here "
              "and run with --hub <checkout dir> --weights <file>")


def metric3d_geometry(h: int, w: int, input_size=INPUT_SIZE):
    """Resize and padding of an ``h x w`` image for Metric3D.

    Returns:
        ``(scale, (nh, nw), (top, bottom, left, right))``: the resize factor, the resized size
        (pixels) and the padding to ``input_size`` (pixels).
    """
    H, W = input_size
    scale = min(H / h, W / w)
    nh, nw = int(h * scale), int(w * scale)
    ph, pw = H - nh, W - nw
    return scale, (nh, nw), (ph // 2, ph - ph // 2, pw // 2, pw - pw // 2)


def preprocess(images, device: str, input_size=INPUT_SIZE):
    """RGB images (``uint8 [H, W, 3]`` each, sizes may differ) -> Metric3D input
    ``[B, 3, 616, 1064]`` float32 and per-image ``(scale, (nh, nw), pad)``."""
    import torch
    import torch.nn.functional as F

    mean = torch.tensor(MEAN, device=device).view(3, 1, 1)
    std = torch.tensor(STD, device=device).view(3, 1, 1)
    xs, geo = [], []
    for img in images:
        h, w = img.shape[:2]
        scale, (nh, nw), (t, b, left, r) = metric3d_geometry(h, w, input_size)
        x = torch.from_numpy(np.ascontiguousarray(img)).to(device).permute(2, 0, 1).float()
        if (nh, nw) != (h, w):
            x = F.interpolate(x[None], size=(nh, nw), mode="bilinear", align_corners=False)[0]
        x = (x - mean) / std  # the mean-colour padding becomes 0
        xs.append(F.pad(x, (left, r, t, b), value=0.0))
        geo.append((scale, (nh, nw), (t, b, left, r)))
    return torch.stack(xs), geo


def postprocess(pred, geo, sizes, fx) -> list[np.ndarray]:
    """Canonical depth ``[B, 1|-, 616, 1064]`` -> metric depth ``float16 [H0, W0]`` per image.

    Args:
        pred: the model's canonical depth; geo: :func:`preprocess`'s per-image geometry;
        sizes: original ``(H0, W0)``; fx: original focal lengths f_x (pixels).
    """
    import torch.nn.functional as F

    if pred.ndim == 3:
        pred = pred[:, None]
    out = []
    for k, ((scale, (nh, nw), (t, _b, left, _r)), (h, w)) in enumerate(zip(geo, sizes)):
        d = pred[k:k + 1, :1, t:t + nh, left:left + nw].float()
        if (nh, nw) != (h, w):
            d = F.interpolate(d, size=(h, w), mode="bilinear", align_corners=False)
        d = d[0, 0] * (float(fx[k]) * scale / CANONICAL_FOCAL)
        out.append(d.clamp(0.0, MAX_DEPTH).cpu().numpy().astype(np.float16))
    return out


def _predict(model, x):
    if hasattr(model, "inference"):
        res = model.inference({"input": x})
    else:
        res = model(x)
    if isinstance(res, (tuple, list)):
        res = res[0]
    if isinstance(res, dict):
        res = res.get("prediction", res.get("pred_depth"))
    if res is None or not hasattr(res, "ndim"):
        raise GausstrError("the depth model returned no depth tensor (expected Metric3D's "
                           "inference() -> (pred_depth, confidence, output_dict))")
    return res


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="gausstr prepare depth", description=plain_help(__doc__))
    add_common_args(p, batch_size=4)
    p.add_argument("--model", default="metric3d_vit_large",
                   help="torch.hub entry of --hub, or module:function (default: "
                        "metric3d_vit_large)")
    p.add_argument("--hub", default=None,
                   help="local Metric3D checkout (with hubconf.py) or a GitHub repo "
                        "(default for metric3d_* entries: yvanyin/metric3d, from torch.hub's "
                        "cache or the internet)")
    p.add_argument("--weights", default=None,
                   help="local checkpoint file loaded into the model (then the hub entry gets "
                        "pretrain=False)")
    return p


def main(argv: list[str]) -> int:
    import torch

    args = build_parser().parse_args(argv)
    device = pick_device(args.device)
    items, shard = prepare_items(args)
    kwargs = {}
    if args.model.startswith("metric3d"):
        kwargs["pretrain"] = not args.weights
    hub = args.hub
    if hub is None and args.model.startswith("metric3d") and ":" not in args.model:
        hub = DEFAULT_HUB
    model = load_model(args.model, hub, what="depth model", how_to_get=HOW_TO_GET, **kwargs)
    if args.weights:
        from pathlib import Path

        wp = Path(args.weights)
        if not wp.is_file():
            raise GausstrError(f"--weights {wp} not found; {HOW_TO_GET}")
        try:
            sd = torch.load(wp, map_location="cpu", weights_only=True)
        except Exception as e:  # unpickling / zip / permission errors: all mean "unreadable"
            reason = str(e).strip().splitlines()[0][:160] if str(e).strip() else ""
            raise GausstrError(f"--weights {wp} cannot be read as a PyTorch state dict "
                               f"({type(e).__name__}{': ' + reason if reason else ''}); give the "
                               f"checkpoint file itself; {HOW_TO_GET}") from None
        sd = sd.get("model_state_dict", sd.get("state_dict", sd)) if isinstance(sd, dict) else sd
        try:
            model.load_state_dict(sd, strict=True)
        except RuntimeError as e:
            raise GausstrError(f"--weights {wp} does not fit the model '{args.model}': "
                               f"{str(e).splitlines()[0]}") from None
    model = model.to(device).eval()
    fp16 = not args.fp32

    @torch.no_grad()
    def process(batch_items, images):
        x, geo = preprocess(images, device)
        with autocast(device, fp16):
            pred = _predict(model, x)
        return postprocess(pred, geo, [im.shape[:2] for im in images],
                           [it.cam2img[0, 0] for it in batch_items])

    summary = run_images(items, args.out, ".npy", process, args.batch_size, "depth",
                         args.workers, not args.no_progress)
    return report(summary, "depth", args.out, shard)
