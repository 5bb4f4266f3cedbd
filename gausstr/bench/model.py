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

import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from contextlib import contextmanager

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


# the demo's training step with each beyond-the-paper loss (label -> overrides of the preset)
_TEMPORAL = ["data.adjacent=[-1, 1]", "data.adjacent_maps=true", "train.temporal_weight=0.5"]
SWITCHES = {
    "neither (the demo network, paper losses)": ["train.lifted_loss_weight=0",
                                                 "train.temporal_weight=0"],
    "+ 3D loss (the demo preset)": ["train.temporal_weight=0"],
    "+ temporal (frames -1, +1)": ["train.lifted_loss_weight=0"] + _TEMPORAL,
    "both": list(_TEMPORAL),
}


def with_static_neighbours(batch: Batch, offsets=(-1.0, 1.0)) -> Batch:
    """``batch`` (its ``meta`` set in place, and returned) with ``meta[b]["adjacent"]`` for
    temporal rendering: one neighbour per offset,
    the same cameras moved by ``offset`` metres along the ego x axis (a static scene seen from
    a car driving on) with the key frame's own maps (the cost of the step, not its meaning)."""
    T = len(offsets)
    for b in range(batch.batch_size):
        shift = torch.eye(4).repeat(T, 1, 1)
        shift[:, 0, 3] = torch.tensor(offsets)
        cam2key = shift[:, None].to(batch.cam2ego) @ batch.cam2ego[b][None]  # [T, V, 4, 4]
        batch.meta[b]["adjacent"] = {
            "valid": torch.ones(T, dtype=torch.bool),
            "tokens": [f"{batch.tokens[b]}-adj{i}" for i in range(T)],
            "cam2key": cam2key, "cam2img": batch.cam2img[b][None].expand(T, -1, -1, -1),
            "img_aug_mat": batch.img_aug_mat[b][None].expand(T, -1, -1, -1),
            "depth": batch.depth[b][None].expand(T, -1, -1, -1),
            "features": None if batch.features is None else
            batch.features[b][None].expand(T, *batch.features.shape[1:])}
    return batch


def switches_case(device: str = "cpu", reps: int = 3) -> dict:
    """The ``demo`` preset's training step (forward + backward, min over ``reps`` after a
    warm-up) with each of :data:`SWITCHES`, on :func:`synthetic_batch` (with
    :func:`with_static_neighbours` where temporal rendering is on); also the ratio to the
    first."""
    from ..model import build_model

    rows = {}
    for label, over in SWITCHES.items():
        cfg = load_config("demo", over)
        torch.manual_seed(0)
        model = build_model(cfg).to(device).train()
        batch = synthetic_batch(cfg, device=device)
        if cfg.train.temporal_weight > 0:
            batch = with_static_neighbours(batch)
        _step(model, batch, device, True)  # warm-up
        ts = [_step(model, batch, device, True)[0] for _ in range(reps)]
        rows[label] = {"step_s": round(min(ts), 4), "overrides": over}
    base = next(iter(rows.values()))["step_s"]
    for r in rows.values():
        r["ratio"] = round(r["step_s"] / base, 2)
    return {"threads": torch.get_num_threads(), "steps": rows}


# ---------------------------------------------------------------------------- measurement


def matmul_rate(device: str = "cpu", n: int = 2048, reps: int = 5) -> float:
    """The machine's fp32 matmul rate now (GFLOP/s): best of ``reps`` ``n x n`` products at the
    current thread count (the yardstick of :func:`predict_case`'s floor)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    c = torch.empty(n, n, device=device)
    torch.mm(a, b, out=c)
    best = math.inf
    for _ in range(reps):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        torch.mm(a, b, out=c)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


def _rss_mb() -> float | None:
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


STAGES = ("backbone", "neck", "decoder", "heads", "render", "voxelize_vocab", "losses",
          "backward", "other")


class StageClock:
    """Exclusive wall time (and, with ``rss``, the peak resident memory) per stage of the model
    calls inside the block.

    Stages: ``backbone``, ``neck``, ``decoder``, ``heads`` (forward hooks on ``model.backbone``,
    ``model.neck``, ``model.decoder``, each ``model.gauss_heads[i]``), ``render``
    (``model.render``), ``voxelize_vocab`` (``gausstr.vocab.predict_occupancy``: voxelizer and
    vocabulary) and whatever :meth:`stage` marks (``losses``, ``backward``); the rest of the
    block is ``other``. A stage entered inside another is charged to itself only. ``rss``
    starts a thread that reads this process's resident set every 5 ms and keeps each stage's
    peak (MiB, absolute; glibc returns blocks over 32 MiB to the system on free, so the
    resident set follows the tensors closely)."""

    def __init__(self, model, device: str = "cpu", rss: bool = False):
        self.model, self.sync = model, device.startswith("cuda")
        self.rss = rss and _rss_mb() is not None
        self.seconds = dict.fromkeys(STAGES, 0.0)
        self.peak_mb: dict[str, float] = {}
        self._stack = ["other"]
        self._handles = []
        self._restore = []

    @property
    def current(self) -> str:
        return self._stack[-1]

    def _switch(self, push: str | None):
        if self.sync:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.seconds[self._stack[-1]] += now - self._t
        self._t = now
        if push is None:
            if len(self._stack) > 1:
                self._stack.pop()
        else:
            self._stack.append(push)
        if self.rss:
            self._sample()

    def _sample(self):
        r = _rss_mb()
        if r is not None:
            k = self._stack[-1]
            if r > self.peak_mb.get(k, 0.0):
                self.peak_mb[k] = r

    def _sampler(self):
        while not self._stop.wait(0.005):
            self._sample()

    @contextmanager
    def stage(self, name: str):
        self._switch(name)
        try:
            yield
        finally:
            self._switch(None)

    def _hook(self, module, name: str):
        self._handles.append(module.register_forward_pre_hook(
            lambda m, a: self._switch(name)))
        self._handles.append(module.register_forward_hook(lambda m, a, o: self._switch(None)))

    def _wrap(self, owner, attr: str, name: str, instance: bool):
        inner = getattr(owner, attr)

        def timed(*args, **kwargs):
            with self.stage(name):
                return inner(*args, **kwargs)

        setattr(owner, attr, timed)
        self._restore.append((owner, attr, inner, instance))

    def __enter__(self):
        from .. import vocab as vocab_mod

        m = self.model
        if getattr(m, "backbone", None) is not None:
            self._hook(m.backbone, "backbone")
        self._hook(m.neck, "neck")
        self._hook(m.decoder, "decoder")
        for h in m.gauss_heads:
            self._hook(h, "heads")
        self._wrap(m, "render", "render", instance=True)
        self._wrap(vocab_mod, "predict_occupancy", "voxelize_vocab", instance=False)
        self._stop = threading.Event()
        self._thread = None
        if self.rss:
            self.base_mb = _rss_mb()
            self._thread = threading.Thread(target=self._sampler, daemon=True)
            self._thread.start()
        if self.sync:
            torch.cuda.synchronize()
        self._t0 = self._t = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self._switch(None)
        self.total = time.perf_counter() - self._t0
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        for h in self._handles:
            h.remove()
        for owner, attr, inner, instance in reversed(self._restore):
            if instance:
                delattr(owner, attr)  # the instance attribute shadowed the method
            else:
                setattr(owner, attr, inner)
        return False

    def summary(self) -> dict:
        out = {k: round(v, 4) for k, v in self.seconds.items() if v > 0}
        return out


@contextmanager
def _frozen(model):
    """Parameters temporarily without ``requires_grad`` (FlopCounterMode's module tracker
    cannot hook the grad-requiring views that ``no_grad`` code still makes of them)."""
    flags = [(p, p.requires_grad) for p in model.parameters()]
    for p, _ in flags:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in flags:
            p.requires_grad_(f)


def _cpu_sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """``q @ k^T`` and ``softmax @ v`` of CPU flash attention (``[B, H, N, D]`` operands):
    ``2 N_q N_k D + 2 N_q N_k D_v`` per batch and head (the counter has no formula for the CPU
    kernel and would count the ViT's attention, ~1/3 of its arithmetic, as 0)."""
    B, H, Nq, D = query_shape
    Nk, Dv = key_shape[-2], value_shape[-1]
    return 2 * B * H * Nq * Nk * (D + Dv)


_EXTRA_FLOPS = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops}


def count_flops(model, fn) -> tuple[int, dict[str, int]]:
    """FLOPs of ``fn()`` by ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and
    convolutions; element-wise work counts 0): the total and the share of each stage
    (``backbone``, ``neck``, ``decoder`` (with the regression branches it calls), ``heads``,
    ``other``: everything outside those modules)."""
    from torch.utils.flop_counter import FlopCounterMode

    with _frozen(model), FlopCounterMode(display=False, custom_mapping=_EXTRA_FLOPS) as fc:
        fn()
    total = int(fc.get_total_flops())
    counts = {k: int(sum(v.values())) for k, v in fc.get_flop_counts().items() if "." not in k}
    # (a module's FLOPs count for every module active around it: the regression branches the
    # decoder calls are inside its count already)
    names = {"neck": [type(model.neck).__name__], "decoder": [type(model.decoder).__name__],
             "heads": [type(model.gauss_heads[0]).__name__]}
    if getattr(model, "backbone", None) is not None:
        names["backbone"] = [type(model.backbone).__name__]
    stages = {k: sum(counts.get(n, 0) for n in v) for k, v in names.items()}
    stages["other"] = max(0, total - sum(stages.values()))
    return total, stages


# ---------------------------------------------------------------------------- preset cases

# variant -> (preset, overrides): the paper's presets; Talk2DINO also on precomputed features
# (its neck / decoder / heads without the ViT)
VARIANTS = {
    "gausstr_featup": ("gausstr_featup", []),
    "gausstr_talk2dino": ("gausstr_talk2dino", []),
    "gausstr_talk2dino_no_vit": ("gausstr_talk2dino", ["model.feature_source=precomputed"]),
}


def _preset_model(variant: str, device: str, train: bool):
    from ..model import build_model
    from ..vocab import Vocabulary

    name, overrides = VARIANTS[variant]
    cfg = load_config(name, overrides + ["model.vit.checkpoint="])
    torch.manual_seed(0)
    model = build_model(cfg).to(device).train(train)
    batch = synthetic_batch(cfg, device=device)
    g = torch.Generator().manual_seed(1)
    ref = torch.rand(batch.batch_size, batch.num_views, cfg.model.num_queries, 2, generator=g)
    protos = torch.randn(len(Vocabulary.from_config(cfg.vocab).prompts), cfg.model.feature_dim,
                         generator=g)
    return cfg, model, batch, ref.to(device), protos.to(device)


def _describe(cfg, batch) -> dict:
    m = cfg.model
    H, W = batch.image_size
    return {"config": cfg.name, "feature_source": m.feature_source,
            "image_size": [H, W], "views": batch.num_views,
            "feature_map": [m.feature_dim, H // m.patch_size, W // m.patch_size],
            "gaussians_per_frame": batch.num_views * m.num_queries}


def predict_case(variant: str, device: str = "cpu", reps: int = 3) -> dict:
    """``model.predict`` of one synthetic frame: time per stage (min over ``reps``), the FLOPs
    of one predict, the fp32 matmul rate measured before each repetition, the floor
    ``FLOPs / rate`` and the ratio of the time to it, the peak resident memory."""
    cfg, model, batch, ref, protos = _preset_model(variant, device, train=False)

    def predict():
        return model.predict(batch, protos, ref_points=ref)

    predict()  # warm-up (oneDNN primitives, allocator)
    flops, stage_flops = count_flops(model, predict)
    # the arithmetic of the formulation that projects every value cell before sampling (the
    # authors' and Deformable DETR's): the floor the target was set against
    from ..model.attention import MSDeformAttn

    saved = getattr(MSDeformAttn, "sampling", None)
    MSDeformAttn.sampling = "project"
    try:
        ref_flops, ref_stage_flops = count_flops(model, predict)
    finally:
        if saved is None:
            del MSDeformAttn.sampling
        else:
            MSDeformAttn.sampling = saved
    times, rates, stages = [], [], []
    for _ in range(reps):
        rates.append(matmul_rate(device))
        with StageClock(model, device) as clock:
            predict()
        times.append(clock.total)
        stages.append(clock.summary())
    with StageClock(model, device, rss=True) as mem:  # memory apart: the sampler costs time
        predict()
    rate = max(rates)
    best = min(range(reps), key=lambda i: times[i])
    res = _describe(cfg, batch)
    res.update({"threads": torch.get_num_threads(), "predict_s": round(times[best], 4),
                "predict_s_all": [round(t, 3) for t in times],
                "gflop": round(flops / 1e9, 2), "matmul_gflops": round(rate, 1),
                "matmul_gflops_all": [round(r, 1) for r in rates],
                "floor_s": round(flops / 1e9 / rate, 4),
                "ratio_to_floor": round(times[best] / (flops / 1e9 / rate), 3),
                "gflop_project_first": round(ref_flops / 1e9, 2),
                "floor_project_first_s": round(ref_flops / 1e9 / rate, 4),
                "ratio_to_project_first_floor": round(times[best] / (ref_flops / 1e9 / rate), 3)})
    table = {}
    for k in ("backbone", "neck", "decoder", "heads", "voxelize_vocab", "other"):
        t = min(s.get(k, 0.0) for s in stages)
        f = stage_flops.get(k, 0) if k != "voxelize_vocab" else 0
        if k == "other":
            f = stage_flops.get("other", 0)
        if t == 0 and f == 0:
            continue
        row = {"s": round(t, 4), "gflop": round(f / 1e9, 2),
               "gflop_project_first": round(ref_stage_flops.get(k, 0) / 1e9, 2)}
        if f:
            row["floor_s"] = round(f / 1e9 / rate, 4)
            row["ratio_to_floor"] = round(t / (f / 1e9 / rate), 3)
        table[k] = row
    res["stages"] = table
    res["peak_rss_mb"] = round(max(mem.peak_mb.values(), default=0.0), 1)
    res["rss_before_mb"] = round(mem.base_mb, 1) if mem.rss else None
    return res


def train_case(variant: str, device: str = "cpu", reps: int = 1) -> dict:
    """One training step (forward + backward of the summed losses) of the preset at its own
    resolution: time and peak resident memory per stage (``losses``: the losses after the
    renders; ``backward``: the whole backward pass). ``reps`` steps; the fastest is reported,
    the peaks are the maxima over all steps."""
    cfg, model, batch, ref, _ = _preset_model(variant, device, train=True)
    steps = []
    peaks: dict[str, float] = {}
    base = _rss_mb()
    for _ in range(reps):
        with StageClock(model, device, rss=True) as clock:
            losses = model(batch, ref_points=ref)
            with clock.stage("backward"):
                sum(losses.values()).backward()
        model.zero_grad(set_to_none=True)
        del losses
        s = clock.summary()
        s["losses"] = s.pop("other", 0.0)  # the forward outside the modules: the losses
        steps.append((clock.total, s))
        for k, v in clock.peak_mb.items():
            k = "losses" if k == "other" else k
            peaks[k] = max(peaks.get(k, 0.0), v)
    total, stages = min(steps, key=lambda x: x[0])
    res = _describe(cfg, batch)
    res.update({"threads": torch.get_num_threads(), "seg_classes": cfg.model.seg_classes,
                "step_s": round(total, 3), "step_s_all": [round(t, 3) for t, _ in steps],
                "stages": {k: {"s": v, "peak_rss_mb": round(peaks.get(k, 0.0), 1)}
                           for k, v in stages.items()},
                "peak_rss_mb": round(max(peaks.values(), default=0.0), 1),
                "rss_before_mb": round(base, 1) if base is not None else None})
    return res


def startup_case(variant: str) -> dict:
    """Seconds to ``import gausstr`` (no torch), then to import the model code (torch with it),
    then to build the preset's model, in a fresh interpreter."""
    name, overrides = VARIANTS[variant]
    code = ("import time, json; t0 = time.perf_counter(); import gausstr; "
            "t1 = time.perf_counter(); "
            "import gausstr.model; t2 = time.perf_counter(); "
            f"cfg = gausstr.load_config({name!r}, {overrides + ['model.vit.checkpoint=']!r}); "
            "gausstr.build_model(cfg); t3 = time.perf_counter(); "
            "print(json.dumps({'import_gausstr_s': round(t1 - t0, 3), "
            "'import_torch_and_model_s': round(t2 - t1, 3), 'build_s': round(t3 - t2, 3), "
            "'import_and_build_s': round(t3 - t0, 3)}))")
    return _python(code, timeout=300, threads=torch.get_num_threads())


# ---------------------------------------------------------------------------- child processes


def _python(code: str, timeout: float = 3600, threads: int | None = None,
            spin: bool = False) -> dict:
    """Run ``code`` in a fresh interpreter and return the JSON of its last output line. Its
    environment has the thread defaults of :mod:`gausstr.threads` (``spin``: without them, the
    OpenMP runtime's own spinning wait policy, for comparison) and ``OMP_NUM_THREADS=threads``;
    this checkout comes first on its path."""
    from ..threads import ENV_DEFAULTS, apply_env_defaults

    env = dict(os.environ)
    if spin:
        for k in ENV_DEFAULTS:
            env.pop(k, None)
    else:
        apply_env_defaults(env)
    if threads is not None:
        env["OMP_NUM_THREADS"] = str(threads)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = os.pathsep.join([root] + [p for p in [env.get("PYTHONPATH")] if p])
    out = subprocess.run([sys.executable, "-W", "ignore", "-c", code], capture_output=True,
                         text=True, timeout=timeout, env=env)
    if out.returncode != 0:
        tail = (out.stderr or out.stdout).strip().splitlines()[-3:]
        return {"error": f"exit {out.returncode}: " + " | ".join(tail)}
    return json.loads(out.stdout.strip().splitlines()[-1])


def _child(fn: str, variant: str, device: str, reps: int, threads: int) -> dict:
    code = ("import json, torch; from gausstr.bench import model as m; "
            f"torch.set_num_threads({threads}); "
            f"print(json.dumps(m.{fn}({variant!r}, {device!r}, {reps})))")
    return _python(code, timeout=3600, threads=threads)


# ---------------------------------------------------------------------------- contention


def _busy_processes(n: int) -> list:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            for _ in range(n)]


def _stop(procs) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


def compete_case(n: int, rounds: int = 3, steps: int = 3, threads: int | None = None) -> dict:
    """The demo preset's training step idle and beside ``n`` busy processes (``while True:
    pass``, started and killed here), alternating ``rounds`` times, ``steps`` steps each:
    medians and their ratio."""
    from ..model import build_model

    cfg = load_config("demo")
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = synthetic_batch(cfg)
    _step(model, batch, "cpu", True)  # warm-up
    idle, busy = [], []
    for _ in range(rounds):
        idle += [_step(model, batch, "cpu", True)[0] for _ in range(steps)]
        procs = _busy_processes(n)
        try:
            time.sleep(0.3)
            busy += [_step(model, batch, "cpu", True)[0] for _ in range(steps)]
        finally:
            _stop(procs)
    med = statistics.median
    return {"competitors": n, "threads": torch.get_num_threads(),
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "(unset: spin)"),
            "idle_s": round(med(idle), 3), "compete_s": round(med(busy), 3),
            "ratio": round(med(busy) / med(idle), 2),
            "idle_s_all": [round(t, 3) for t in idle], "compete_s_all": [round(t, 3) for t in busy]}


# ---------------------------------------------------------------------------- entry point


def run(args) -> dict:
    device = getattr(args, "device", None) or "cpu"
    quick = bool(getattr(args, "quick", False))
    reps = getattr(args, "reps", None) or (1 if quick else 3)
    threads = getattr(args, "threads", None) or torch.get_num_threads()
    presets = list(getattr(args, "preset", None) or [])
    compete = int(getattr(args, "compete", 0) or 0)
    switches = bool(getattr(args, "switches", False))
    out: dict = {"load_average": [round(x, 2) for x in os.getloadavg()],
                 "threads": threads}
    if not presets and not compete and not switches:
        cases = [_case("demo", "cpu", reps)]
        if device.startswith("cuda"):
            for name in ("gausstr_talk2dino", "gausstr_featup"):
                cases.append(_case(name, device, reps))
        out.update({"cases": cases, "note": _NOTE})
    variants = []
    for p in presets:
        if p == "gausstr_talk2dino":
            variants += ["gausstr_talk2dino_no_vit"] + ([] if getattr(args, "no_vit", False)
                                                        else ["gausstr_talk2dino"])
        elif p in VARIANTS:
            variants.append(p)
        else:
            from ..errors import GausstrError

            raise GausstrError(f"bench model --preset: unknown preset {p!r} (one of "
                               f"{', '.join(VARIANTS)})")
    if variants:
        out["predict"] = [_child("predict_case", v, device, reps, threads) for v in variants]
        if getattr(args, "train", False):
            out["train"] = [_child("train_case", v, device, 1, threads) for v in variants]
        out["startup"] = {v: startup_case(v) for v in dict.fromkeys(variants)}
    if compete:
        rounds = 1 if quick else 3
        code = ("import json, torch; from gausstr.bench import model as m; "
                f"torch.set_num_threads({threads}); "
                "print(json.dumps(m.compete_case({n}, {r}, {k})))")
        res = {"passive": _python(code.format(n=compete, r=rounds, k=3), threads=threads)}
        if not quick:  # the runtime's default, for comparison (slow when contended)
            res["spin"] = _python(code.format(n=compete, r=1, k=2), threads=threads, spin=True)
        out["compete"] = res
    if switches:
        out["switches"] = _python("import json, torch; from gausstr.bench import model as m; "
                                  f"torch.set_num_threads({threads}); print(json.dumps("
                                  f"m.switches_case({device!r}, {1 if quick else reps})))",
                                  threads=threads)
    out["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    return out


_NOTE = ("seconds per training step (min over repetitions). forward_render_s / "
         "forward_backward_render_s: time inside gausstr.render.rasterize's forward "
         "calls during the step (one per decoder layer); render_forward_s / "
         "render_forward_backward_s: the renderer alone on the step's Gaussians "
         "(same number of calls, pca_dim channels, backward included). CPU threads: "
         "machine.threads (OMP_NUM_THREADS=1 is steadier on a loaded box)")
