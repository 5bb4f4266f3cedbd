"""``gausstr bench prepare``: images/s of ``gausstr prepare depth`` and ``prepare features``
with stand-in models, i.e. the pipeline's own cost (decode, resize, pad, unpad, write).

Set-up: a sample index of nuScenes-sized JPEG camera images (900 x 1600, random smooth
content; ``--quick``: 450 x 800) in a temporary directory, 2 frames x 6 cameras (``--quick``:
1 frame), and a local torch.hub directory with two stand-ins of the real call interfaces:
``metric3d_vit_large`` (``inference({'input': x})`` returning a constant canonical depth:
no network cost) and ``standin_features`` (2x2 average of 14-pixel patches to 768 channels by
one 1x1 convolution, about what a feature map costs to move and write). Features use the
Talk2DINO preset's augmentation (resize 0.56 -> 504 x 896, 36 x 64 x 768 float16 maps).

Reported: images/s of PIL JPEG decoding alone (one thread), of ``prepare depth`` and of
``prepare features`` (batch 4, 2 decode / write threads, fresh output directory, best of 2
runs), and the bytes written per image. The load average is recorded: on a shared machine
it dominates the figures.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import tempfile
import textwrap
import time
from contextlib import redirect_stderr
from pathlib import Path

import numpy as np

__all__ = ["run", "STANDIN_HUBCONF", "write_bench_index"]

STANDIN_HUBCONF = textwrap.dedent('''
    import torch
    import torch.nn.functional as F
    from torch import nn

    class _Depth(nn.Module):
        def __init__(self):
            super().__init__()
            self.w = nn.Parameter(torch.zeros(1))
        def inference(self, data):
            x = data["input"]
            d = torch.full_like(x[:, :1], 10.0) + self.w
            return d, torch.ones_like(d), {}

    def metric3d_vit_large(pretrain=True):
        return _Depth()

    class _Feat(nn.Module):
        def __init__(self, dim, patch):
            super().__init__()
            self.patch = patch
            self.proj = nn.Conv2d(3, dim, 1)
        def forward(self, x):
            return self.proj(F.avg_pool2d(x, self.patch))

    def standin_features(dim=768, patch=14):
        return _Feat(dim, patch)
''')


def write_bench_index(root: Path, frames: int, size: tuple[int, int]) -> Path:
    """An index of ``frames`` x 6 JPEG images of ``size = (H, W)`` under ``root``."""
    from PIL import Image

    H, W = size
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True, exist_ok=True)
    cams, samples = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                     "CAM_BACK_LEFT", "CAM_BACK_RIGHT"], []
    small = rng.integers(0, 256, (H // 16 + 1, W // 16 + 1, 3), dtype=np.uint8)
    base = Image.fromarray(small).resize((W, H), Image.BILINEAR)
    for f in range(frames):
        cs = []
        for name in cams:
            rel = f"images/f{f}_{name}.jpg"
            noise = rng.integers(0, 24, (H, W, 3), dtype=np.uint8)
            Image.fromarray(np.asarray(base) // 2 + noise).save(root / rel, quality=90)
            fx = 1266.0 * W / 1600
            cs.append({"name": name, "image_path": rel, "cam2img": [[fx, 0, W / 2],
                                                                   [0, fx, H / 2], [0, 0, 1]],
                       "cam2ego": np.eye(4).tolist(), "ego2global": np.eye(4).tolist()})
        samples.append({"token": f"t{f}", "occ_path": "none", "cams": cs})
    (root / "index.json").write_text(json.dumps({"format": "gausstr-index",
                                                 "splits": {"val": samples}}))
    return root


def _timed_main(main, argv, out: Path, n: int, rounds: int = 2) -> tuple[float, int]:
    best = float("inf")
    for _ in range(rounds):
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        with redirect_stderr(io.StringIO()):
            rc = main(argv)
        best = min(best, time.perf_counter() - t0)
        if rc != 0:
            raise RuntimeError(f"prepare returned {rc}")
    size = sum(p.stat().st_size for p in out.glob("*.npy"))
    return n / best, size // max(n, 1)


def run(args) -> dict:
    from PIL import Image

    from ..prepare import depth, features

    quick = bool(getattr(args, "quick", False))
    size = (450, 800) if quick else (900, 1600)
    frames = 1 if quick else 2
    device = getattr(args, "device", None) or "cpu"
    tmp = Path(tempfile.mkdtemp(prefix="gausstr_bench_prepare_"))
    try:
        index = write_bench_index(tmp / "index", frames, size)
        hub = tmp / "hub"
        hub.mkdir()
        (hub / "hubconf.py").write_text(STANDIN_HUBCONF)
        paths = sorted((index / "images").glob("*.jpg"))
        n = len(paths)
        t0 = time.perf_counter()
        for p in paths:
            with Image.open(p) as im:
                np.asarray(im.convert("RGB"))
        decode = n / (time.perf_counter() - t0)
        common = ["--index", str(index), "--hub", str(hub), "--batch-size", "4",
                  "--no-progress", "--device", device]
        d_ips, d_bytes = _timed_main(depth.main, common + ["--out", str(tmp / "d")],
                                     tmp / "d", n)
        f_ips, f_bytes = _timed_main(features.main, common + [
            "--out", str(tmp / "f"), "--model", "standin_features",
            "--config", "gausstr_talk2dino"], tmp / "f", n)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"image_size": list(size), "images": n, "jpeg_decode_images_per_s": round(decode, 2),
            "depth_images_per_s": round(d_ips, 2), "depth_bytes_per_image": d_bytes,
            "features_images_per_s": round(f_ips, 2), "features_bytes_per_image": f_bytes,
            "load_avg_1min": round(os.getloadavg()[0], 2)}
