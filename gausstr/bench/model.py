"""``gausstr bench model``: one training step of GaussTR.

For each case it times the forward pass (losses) and forward + backward of one training step on
a synthetic frame (a 6-camera nuScenes-like rig looking at a ground plane, smooth random VFM
features; no dataset needed), reports the peak memory (CUDA: ``max_memory_allocated``; CPU: the
process's peak RSS) and the time spent inside the renderer separately (``render_s``, summed
over the 3 layers' render calls of the timed step; included in the totals).

Cases: ``demo`` on CPU always (the small CPU model at its own input size); with CUDA (or
``--device cuda``) also ``gausstr_talk2dino`` (random-weight ViT-B/14 run on 504 x 896 images)
and ``gausstr_featup`` (precomputed 512-d features, 432 x 768) at full resolution. ``--quick``
runs one timed repetition instead of three (after one warm-up step each).
"""

from __future__ import annotations

import math
import time

import torch

from ..config import Config, load_config
from ..data.batch import Batch
from ..geometry import unproject

__all__ = ["run", "synthetic_batch", "nuscenes_rig"]

# nuScenes-like yaw of the 6 cameras (degrees): FRONT, FRONT_RIGHT, FRONT_LEFT, BACK,
# BACK_LEFT, BACK_RIGHT
_YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)


def nuscenes_rig(batch_size: int = 1, num_views: int = 6, height: float = 1.5,
                 focal: float = 1260.0, size=(900, 1600),
                 pitch_deg: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Cameras at ``height`` m above the ground plane ``z = 0``, yawed like nuScenes and
    pitched down by ``pitch_deg``: ``cam2img [B, V, 4, 4]`` (original ``size`` = (900, 1600)
    px), ``cam2ego [B, V, 4, 4]``."""
    H0, W0 = size
    K = torch.eye(4)
    K[0, 0] = K[1, 1] = focal
    K[0, 2], K[1, 2] = W0 / 2, H0 / 2
    Ts = []
    for i in range(num_views):
        yaw = math.radians(_YAWS[i % 6] + 360.0 * (i // 6) / max(1, num_views))
        c, s = math.cos(yaw), math.sin(yaw)
        cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
        fwd = torch.tensor([c * cp, s * cp, -sp])
        right = torch.tensor([s, -c, 0.0])
        down = torch.tensor([-c * sp, -s * sp, -cp])
        T = torch.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2] = right, down, fwd
        T[:3, 3] = torch.tensor([1.0 * c, 1.0 * s, height])
        Ts.append(T)
    cam2ego = torch.stack(Ts).expand(batch_size, num_views, 4, 4).clone()
    return K.expand(batch_size, num_views, 4, 4).clone(), cam2ego


def synthetic_batch(cfg: Config, batch_size: int = 1, num_views: int = 6, image_size=None,
                    seed: int = 0, images: bool | None = None, seg: bool | None = None,
                    device: str = "cpu", pitch_deg: float = 0.0) -> Batch:
    """A frame for ``cfg.model``: the :func:`nuscenes_rig` over a flat ground plane.

    Depth = the plane's z-depth per pixel (sky: 80 m, beyond the 51.2 m limit); features
    ``[B, V, C, h, w]`` = a fixed random linear map of smooth functions of the ground
    position (and a sky code), so rendered Gaussians can actually explain them; images
    (when the model runs DINOv2, or ``images=True``) random in [0, 1]; seg (when
    ``model.seg_classes``) a label per ground cell. ``image_size`` defaults to
    ``cfg.data.image_size``; the augmentation resizes the 1600 x 900 original to the input
    width and crops the bottom. ``pitch_deg`` tilts the cameras down (25: no sky).
    """
    m = cfg.model
    H, W = image_size or cfg.data.image_size
    p, C = m.patch_size, m.feature_dim
    g = torch.Generator().manual_seed(seed)
    cam2img, cam2ego = nuscenes_rig(batch_size, num_views, pitch_deg=pitch_deg)
    s = W / 1600.0
    A = torch.eye(4).expand(batch_size, num_views, 4, 4).clone()
    A[..., 0, 0] = A[..., 1, 1] = s
    A[..., 1, 3] = -(900 * s - H)  # bottom-aligned crop
    # rays through every augmented pixel centre at z-depth 1
    v, u = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    uvd = torch.stack([u, v, torch.ones_like(u)], -1).reshape(1, 1, -1, 3).double()
    pts = unproject(uvd.expand(batch_size, num_views, -1, 3), cam2img.double(), cam2ego.double(),
                    A.double())  # ego points at depth 1
    org = cam2ego[..., None, :3, 3].double()
    dz = pts[..., 2] - org[..., 2]
    ground = dz < -1e-3
    depth = torch.where(ground, -org[..., 2] / dz.clamp(max=-1e-3), torch.full_like(dz, 80.0))
    xy = org[..., :2] + (pts[..., :2] - org[..., :2]) * depth[..., None]
    depth = depth.float().reshape(batch_size, num_views, H, W)
    # smooth scene "semantics": 8 sinusoids of the ground position, sky gets its own code
    freqs = torch.randn(8, 2, generator=g, dtype=torch.float64) * 0.5
    phase = torch.rand(8, generator=g, dtype=torch.float64) * 6.28
    code = torch.sin(xy @ freqs.T + phase)  # [B, V, HW, 8]
    code = torch.where(ground[..., None], code, torch.zeros_like(code))
    code = torch.cat([code, (~ground).double()[..., None] * 2.0], -1)  # [B, V, HW, 9]
    mix = torch.randn(9, C, generator=g, dtype=torch.float64)
    # the patch average of a linear map of the code is the linear map of the code's patch
    # average: pool the 9 code channels, then mix them up to C at the feature map's size (the
    # full-resolution C-wide map would be 12.5 GB for FeatUp's 6 x 432 x 768 x 512 in float64)
    code_px = code.reshape(batch_size * num_views, H, W, 9).permute(0, 3, 1, 2)
    pooled = torch.nn.functional.avg_pool2d(code_px, p).permute(0, 2, 3, 1)  # [BV, h, w, 9]
    feats = (pooled @ mix).float().permute(0, 3, 1, 2).reshape(batch_size, num_views, C,
                                                                H // p, W // p)
    want_images = images if images is not None else m.feature_source == "dinov2"
    want_seg = seg if seg is not None else m.seg_classes > 0
    imgs = torch.rand(batch_size, num_views, 3, H, W, generator=g) if want_images else None
    segs = None
    if want_seg:
        cls = (code[..., :3] > 0).long() @ torch.tensor([1, 2, 4]) + 1  # 1..8 on the ground
        cls = torch.where(ground, cls, torch.zeros_like(cls))  # sky: ignored
        segs = cls.clamp(max=max(1, m.seg_classes - 1)).reshape(batch_size, num_views, H, W)
    b = Batch(cam2img=cam2img, cam2ego=cam2ego, img_aug_mat=A, depth=depth,
              features=None if m.feature_source == "dinov2" else feats, images=imgs, seg=segs,
              tokens=[f"synthetic-{seed}-{i}" for i in range(batch_size)],
              meta=[{} for _ in range(batch_size)])
    return b.to(device)


class _RenderTimer:
    """Times ``model.render`` calls (forward only, seconds) while installed on the instance."""

    def __init__(self, model, device: str):
        self.model, self.sync = model, device.startswith("cuda")
        self.seconds = 0.0

    def __enter__(self):
        inner = self.model.render

        def timed(*args, **kwargs):
            if self.sync:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            out = inner(*args, **kwargs)
            if self.sync:
                torch.cuda.synchronize()
            self.seconds += time.perf_counter() - t0
            return out

        self.model.render = timed  # an instance attribute shadows the method
        return self

    def __exit__(self, *exc):
        del self.model.render


def _step(model, batch, device: str, backward: bool) -> tuple[float, float]:
    with _RenderTimer(model, device) as timer:
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        losses = model(batch)
        total = sum(losses.values())
        if backward:
            total.backward()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
    model.zero_grad(set_to_none=True)
    return dt, timer.seconds


def _render_alone(model, batch, device: str, reps: int) -> dict:
    """The renderer by itself on the step's Gaussians: one call per decoder layer with
    ``pca_dim``-wide features, forward and forward + backward (gradients to every input)."""
    from dataclasses import fields, replace

    with torch.no_grad():
        g = model.gaussians(batch)[-1]
    q = model.cfg.model.pca_dim or model.cfg.model.feature_dim
    g = replace(g, **{f.name: getattr(g, f.name).detach().float().requires_grad_(True)
                      for f in fields(g)})
    feats = torch.randn(*g.means.shape[:2], q, device=g.means.device, requires_grad=True)
    out = {}
    for key, bw in (("render_forward_s", False), ("render_forward_backward_s", True)):
        ts = []
        for _ in range(reps):
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            for _ in range(model.cfg.model.num_layers):
                r = model.render(batch, g, feats)
                if bw:
                    (r.features.sum() + r.depth.sum()).backward()
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            ts.append(time.perf_counter() - t0)
        out[key] = round(min(ts), 4)
    return out


def _case(name: str, device: str, reps: int, overrides=()) -> dict:
    from ..model import build_model, count_parameters
    from . import peak_rss_mb

    cfg = load_config(name, list(overrides) + ["model.vit.checkpoint="])
    torch.manual_seed(0)
    model = build_model(cfg).to(device).train()
    batch = synthetic_batch(cfg, device=device)
    amp = device.startswith("cuda") and cfg.train.amp
    res = {"config": name, "image_size": list(batch.image_size), "views": batch.num_views,
           "gaussians_per_frame": batch.num_views * cfg.model.num_queries,
           "trainable_params": count_parameters(model), "amp": amp}
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    with torch.autocast(device_type=torch.device(device).type, dtype=torch.float16, enabled=amp):
        _step(model, batch, device, True)  # warm-up
        for key, bw in (("forward", False), ("forward_backward", True)):
            ts, rs = zip(*[_step(model, batch, device, bw) for _ in range(reps)])
            res[f"{key}_s"] = round(min(ts), 4)
            res[f"{key}_render_s"] = round(min(rs), 4)
        res.update(_render_alone(model, batch, device, reps))
    if device.startswith("cuda"):
        res["peak_mem_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    else:
        res["peak_rss_mb"] = round(peak_rss_mb(), 1)
    return res


def run(args) -> dict:
    device = getattr(args, "device", None) or "cpu"
    reps = 1 if getattr(args, "quick", False) else 3
    cases = [_case("demo", "cpu", reps)]
    if device.startswith("cuda"):
        for name in ("gausstr_talk2dino", "gausstr_featup"):
            cases.append(_case(name, device, reps))
    return {"cases": cases,
            "note": "seconds per training step (min over repetitions). forward_render_s / "
                    "forward_backward_render_s: time inside gausstr.render.rasterize's forward "
                    "calls during the step (one per decoder layer); render_forward_s / "
                    "render_forward_backward_s: the renderer alone on the step's Gaussians "
                    "(same number of calls, pca_dim channels, backward included). CPU threads: "
                    "machine.threads (OMP_NUM_THREADS=1 is steadier on a loaded box)"}
