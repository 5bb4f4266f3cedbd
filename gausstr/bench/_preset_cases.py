"""The paper presets' cases of ``gausstr bench model --preset``: ``inference.predict`` per stage
against its FLOPs floor (:func:`predict_case`), the training step per stage
(:func:`train_case`) and the start-up time (:func:`startup_case`)."""

from __future__ import annotations

import torch

from ..config import load_config
from ..testing import synthetic_batch
from ._measure import StageClock, count_flops, matmul_rate, rss_mb
from ._processes import run_python

__all__ = ["VARIANTS", "predict_case", "train_case", "startup_case"]

# variant -> (preset, overrides): the paper's presets; Talk2DINO also on precomputed features
# (its neck / decoder / heads without the ViT)
VARIANTS = {
    "gausstr_featup": ("gausstr_featup", []),
    "gausstr_talk2dino": ("gausstr_talk2dino", []),
    "gausstr_talk2dino_no_vit": ("gausstr_talk2dino", ["model.feature_source=precomputed"]),
}


# what `--labels` adds to a preset's training step: the label terms, weight 1 each
LABEL_OVERRIDES = ["train.labels.ce_weight=1", "train.labels.lovasz_weight=1"]


def _preset_model(variant: str, device: str, train: bool, labels: bool = False):
    from ..model import build_model
    from ..vocab import Vocabulary

    name, overrides = VARIANTS[variant]
    cfg = load_config(name, overrides + ["model.vit.checkpoint="]
                      + (LABEL_OVERRIDES if labels else []))
    torch.manual_seed(0)
    model = build_model(cfg).to(device).train(train)
    batch = synthetic_batch(cfg, device=device, labels=labels)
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
    """``inference.predict`` of one synthetic frame: time per stage (min over ``reps``), the FLOPs
    of one predict, the fp32 matmul rate measured before each repetition, the floor
    ``FLOPs / rate`` and the ratio of the time to it, the peak resident memory."""
    cfg, model, batch, ref, protos = _preset_model(variant, device, train=False)

    from ..inference import Inference

    inference = Inference(cfg)

    def predict():
        return inference.predict(model, batch, protos, ref_points=ref)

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


def train_case(variant: str, device: str = "cpu", reps: int = 1, labels: bool = False) -> dict:
    """One training step (forward + backward of the summed losses) of the preset at its own
    resolution: time and peak resident memory per stage (``losses``: the losses after the
    renders; ``backward``: the whole backward pass). ``reps`` steps; the fastest is reported,
    the peaks are the maxima over all steps. ``labels``: with the label terms on
    (``LABEL_OVERRIDES``) against the synthetic frame's plane labels
    (:func:`gausstr.testing.synthetic_batch`), random text prototypes."""
    from ..model.criterion import Criterion

    cfg, model, batch, ref, protos = _preset_model(variant, device, train=True, labels=labels)
    criterion = Criterion(cfg, prototypes=(protos, None))
    steps = []
    peaks: dict[str, float] = {}
    base = rss_mb()
    for _ in range(reps):
        with StageClock(model, device, rss=True, criterion=criterion) as clock:
            losses = criterion(model(batch, ref_points=ref), batch)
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
                "labels": labels,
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
    return run_python(code, timeout=300, threads=torch.get_num_threads())
