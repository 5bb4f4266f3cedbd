"""``gausstr bench ray_iou``: time per sample of RayIoU (``gausstr.metrics.ray_iou``).

Set-up: a street-like Occ3D ground truth ``[200, 200, 16]`` (road / sidewalk / terrain floor,
building and vegetation walls along both sides, 40 random cars, trucks, pedestrians and
cones), a prediction made from it (objects moved by up to 1.2 m, 3 % of its occupied voxels given a random class),
8 origins along the road (the most SparseOcc's rule keeps), the full lidar pattern
(``len(lidar_rays())`` rays per origin), both grids cast together.

Reported: wall time of one ``RayIoU.update`` (both grids, filtering and counting included;
best of 3, float64 and float32 traversal) per sample, rays cast per second, the RayIoU of the
prediction, and the 1-minute load average (on a shared machine it dominates wall times).
``--quick``: 2 origins, one run.
"""

from __future__ import annotations

import os
import time

import torch

from ..classes import FREE
from ..metrics.ray_iou import RayIoU, lidar_rays
from . import peak_rss_mb

__all__ = ["run", "street_grids"]


def street_grids(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """``(pred, gt)`` uint8 ``[200, 200, 16]``: a street along x and a perturbed copy."""
    gen = torch.Generator().manual_seed(seed)
    gt = torch.full((200, 200, 16), FREE, dtype=torch.uint8)
    gt[:, :, 0:2] = 14  # terrain
    gt[:, 80:120, 0:2] = 11  # road, |y| < 8 m
    gt[:, 70:80, 0:3] = 13  # sidewalks
    gt[:, 120:130, 0:3] = 13
    gt[:, 130:136, 2:14] = 15  # buildings
    gt[:, 60:66, 2:12] = 15
    for x0 in range(0, 200, 17):  # trees
        gt[x0:x0 + 5, 136:142, 4:12] = 16
        gt[x0 + 8:x0 + 12, 54:60, 3:10] = 16
    objects = []
    for _ in range(40):
        cls = int(torch.tensor([4, 4, 4, 10, 7, 8])[torch.randint(6, (1,), generator=gen)])
        size = {4: (11, 5, 4), 10: (20, 6, 8), 7: (2, 2, 5), 8: (1, 1, 2)}[cls]
        x = int(torch.randint(0, 200 - size[0], (1,), generator=gen))
        y = int(torch.randint(82, 118 - size[1], (1,), generator=gen))
        objects.append((cls, x, y, size))
        gt[x:x + size[0], y:y + size[1], 2:2 + size[2]] = cls
    pred = gt.clone()
    for cls, x, y, size in objects:  # move each object by up to 3 voxels along x
        pred[x:x + size[0], y:y + size[1], 2:2 + size[2]] = FREE
        dx = int(torch.randint(-3, 4, (1,), generator=gen))
        xs = max(0, min(200 - size[0], x + dx))
        pred[xs:xs + size[0], y:y + size[1], 2:2 + size[2]] = cls
    noise = (torch.rand(gt.shape, generator=gen) < 0.03) & (pred != FREE)
    pred[noise] = torch.randint(0, FREE, gt.shape, generator=gen, dtype=torch.uint8)[noise]
    return pred, gt


def run(args) -> dict:
    device = torch.device(args.device)
    n_origins = 2 if args.quick else 8
    repeats = 1 if args.quick else 3
    pred, gt = street_grids()
    xs = torch.linspace(-30.0, 30.0, n_origins, dtype=torch.float64)
    origins = torch.stack([xs, torch.zeros_like(xs), torch.full_like(xs, 1.84)], -1)
    n_rays = len(lidar_rays())
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    res: dict = {"origins": n_origins, "rays_per_origin": n_rays, "grids": 2,
                 "threads": torch.get_num_threads(), "load_avg_1min": load}
    p, g = pred.to(device), gt.to(device)
    for dtype in (torch.float64, torch.float32):
        name = str(dtype).replace("torch.", "")
        times = []
        for _ in range(repeats):
            m = RayIoU(device=device, dtype=dtype)
            m.rays(device)
            if device.type == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            m.update(p, g, origins)
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - t0)
        r = m.compute()
        res[f"sec_per_sample_{name}"] = round(min(times), 4)
        res[f"rays_per_sec_{name}"] = round(2 * n_origins * n_rays / min(times))
        res[f"ray_iou_{name}"] = round(r["ray_iou"], 3)
        res[f"ray_iou@1,2,4_{name}"] = [round(r[k], 3) for k in
                                        ("ray_iou@1", "ray_iou@2", "ray_iou@4")]
        res["rays_kept"] = r["num_rays"]
    res["peak_rss_mb"] = round(peak_rss_mb(), 1)
    if device.type == "cuda":
        res["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated(device) / 2**20, 1)
    return res
