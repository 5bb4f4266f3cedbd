"""``gausstr demo``: the whole method in one command, on the built-in synthetic world.

1. generate the synthetic surround-view dataset (``gausstr synth``) into ``OUT/data``;
2. train the ``demo`` preset self-supervised (rendered features + depth vs. the simulated VFM
   features and depth estimates; no 3D labels) into ``OUT/run``;
3. evaluate it on the held-out scenes next to two input-only baselines (``free``: everything
   empty; ``unproject``: every pixel's depth estimate and nearest-prompt class lifted straight
   into the grid);
4. draw the pictures (inputs, renders, bird's-eye and 3D occupancy, Gaussians), the
   interactive 3D viewer of the same frame (``OUT/viewer.html``, with plotly installed) and an
   open-vocabulary query for categories Occ3D lacks ("traffic light");
5. write ``OUT/report.md`` (metric table, where the files are) and print what to run next.

Re-running with the same ``--out`` reuses the data and resumes training.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from .atomic import atomic_write_text
from .config import Config, load_config, save_config, with_overrides
from .errors import GausstrError

__all__ = ["run_demo", "cli_demo", "parse_labels", "labelled_config", "DEMO_DATA",
           "QUICK_DATA"]

# The synthetic dataset the demo trains on (and the smaller one of --quick).
DEMO_DATA = dict(scenes=10, frames=5, val_scenes=2)
QUICK_DATA = dict(scenes=2, frames=2, val_scenes=1)
QUICK_OVERRIDES = ["train.epochs=1", "train.max_iters=4", "train.warmup_iters=2",
                   "train.checkpoint_interval=2", "train.log_interval=1",
                   "data.image_size=[48, 88]", "model.num_queries=16", "model.num_layers=1"]
# open-vocabulary queries: three categories Occ3D lacks (the synthetic world has them), and a car
QUERY_PROMPTS = ["traffic light", "fire hydrant", "street sign", "car"]
SMALL_CLASSES = ("car", "pedestrian", "barrier", "bicycle")


def _log(msg: str) -> None:
    print(f"[demo] {msg}", file=sys.stderr, flush=True)


def _synth_image_size(cfg: Config) -> tuple[int, int]:
    """The written image size whose resize + bottom crop gives ``cfg.data.image_size``."""
    H, W = cfg.data.image_size
    r = cfg.data.resize
    return (int(round(H / r + 0.49)), int(round(W / r)))


def _data_matches(data_dir: Path, spec: dict, image_size, patch: int, seed: int) -> bool:
    meta = data_dir / "demo_data.json"
    if not (data_dir / "index.json").is_file() or not meta.is_file():
        return False
    try:
        want = dict(spec, image_size=list(image_size), patch=patch, seed=seed)
        return json.loads(meta.read_text()) == want
    except (OSError, ValueError):
        return False


def parse_labels(value: str) -> float | None:
    """``--labels``: ``none`` -> None (self-supervised only), ``all`` -> 1.0, a number in
    ``(0, 1]`` -> that share of the training scenes (``0.25``, ``25%``)."""
    v = str(value).strip().lower()
    if v == "none":
        return None
    if v == "all":
        return 1.0
    try:
        f = float(v[:-1]) / 100 if v.endswith("%") else float(v)
    except ValueError:
        f = float("nan")
    if not 0 < f <= 1:
        raise GausstrError(f"--labels {value}: give all, none or the share of the training "
                           "scenes to label, a number in (0, 1] (e.g. 0.25 or 25%)")
    return f


def labelled_config(cfg: Config, fraction: float) -> Config:
    """The demo's config with label supervision on ``fraction`` of the training scenes (the
    cross-entropy and the Lovasz term, weight 1 each; docs/extensions.md)."""
    return with_overrides(cfg, ("train.labels.ce_weight", 1.0),
                          ("train.labels.lovasz_weight", 1.0),
                          ("train.labels.fraction", float(fraction)))


def labels_tag(fraction: float) -> tuple[str, str]:
    """``(method name, run-directory suffix)`` of the labelled demo model."""
    if fraction >= 1.0:
        return "GaussTR (demo, labels: all)", "all"
    pct = f"{100 * fraction:g}"
    return f"GaussTR (demo, labels: {pct} % of scenes)", f"{pct}pct"


def run_demo(cfg: Config, out: str | Path = "gausstr_demo", quick: bool = False,
             labels: float | None = None) -> dict:
    """Run the demo into ``out``; returns the metric results ``{method: metric dict}``.
    ``labels``: also train the model with Occ3D labels on this share of the training scenes
    (``OUT/run_labels_<share>``) and report it beside the self-supervised one."""
    from .metrics import format_table

    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    spec = QUICK_DATA if quick else DEMO_DATA
    t0 = time.perf_counter()
    data_dir, image_size = _make_data(cfg, out, spec)
    timings["data_s"] = time.perf_counter() - t0
    cfg = with_overrides(cfg, ("data.index", str(data_dir)))
    save_config(cfg, out / "config.yaml")
    t0 = time.perf_counter()
    ckpt = _train(cfg, out)
    timings["train_s"] = time.perf_counter() - t0
    labelled = None  # (method name, checkpoint)
    if labels is not None:
        name, tag = labels_tag(labels)
        t0 = time.perf_counter()
        labelled = (name, _train(labelled_config(cfg, labels), out, out / f"run_labels_{tag}"))
        timings["train_labels_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = _evaluate(cfg, out, ckpt, labelled)
    timings["eval_s"] = time.perf_counter() - t0
    table = format_table(list(results.items()), title="Occ3D metric on the synthetic val scenes "
                         "(camera mask)")
    print(table)
    t0 = time.perf_counter()
    hits = _query_hits(cfg, out, ckpt, labelled)
    timings["query_hits_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pics, qdir, query_frames = _pictures(cfg, out, ckpt)
    timings["pictures_s"] = time.perf_counter() - t0
    timings["total_s"] = time.perf_counter() - t_start

    # report ------------------------------------------------------------------------------
    model_r = results["GaussTR (demo)"]
    verdict = compare_sentence(model_r, results["baseline: unproject"], results["baseline: free"])
    if labelled is not None:
        verdict += " " + labelled_sentence(labelled[0], results[labelled[0]], model_r,
                                           results["baseline: unproject"])
    lines = _report_lines(out, spec, image_size, cfg, ckpt, table, verdict, hits, query_frames,
                          data_dir, timings, labelled)
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n")
    print(f"\nDemo finished in {timings['total_s']:.0f} s. {verdict}\nReport: "
          f"{out / 'report.md'}; pictures: {pics}, {qdir}.")
    print("Next: " + lines[-3][2:].strip("`"))
    return results


def _make_data(cfg: Config, out: Path, spec: dict) -> tuple[Path, tuple[int, int]]:
    """Step 1: the synthetic dataset ``spec`` in ``out/data`` (reused when it matches);
    returns ``(its directory, its image size)``."""
    from .data.synth import generate_dataset

    data_dir = out / "data"
    image_size = _synth_image_size(cfg)
    if _data_matches(data_dir, spec, image_size, cfg.model.patch_size, cfg.seed):
        _log(f"1/4 synthetic data: reusing {data_dir}")
    else:
        _log(f"1/4 synthetic data: {spec['scenes']} scenes x {spec['frames']} frames at "
             f"{image_size[0]}x{image_size[1]} -> {data_dir}")
        generate_dataset(data_dir, scenes=spec["scenes"], frames=spec["frames"], seed=cfg.seed,
                         image_size=image_size, patch=cfg.model.patch_size,
                         val_scenes=spec["val_scenes"])
        atomic_write_text(data_dir / "demo_data.json",
                          json.dumps(dict(spec, image_size=list(image_size),
                                          patch=cfg.model.patch_size, seed=cfg.seed)))
    return data_dir, image_size


def _train(cfg: Config, out: Path, run: Path | None = None) -> Path:
    """Step 2: train (or resume) into ``run`` (default ``out/run``); returns the final
    checkpoint."""
    from .engine import train

    run = out / "run" if run is None else run
    lc = cfg.train.labels
    how = ("self-supervised" if not (lc.ce_weight > 0 or lc.lovasz_weight > 0) else
           "with labels on all training scenes" if lc.fraction >= 1 and not lc.scenes else
           f"with labels on {100 * lc.fraction:g} % of the training scenes")
    _log(f"2/4 training the '{cfg.name}' preset ({how}) -> {run}")
    if not (run / "model.pt").is_file():
        est = estimate_training(cfg)
        _log(f"    {est['steps']} steps; one step takes {est['step_s']:.2f} s on this machine "
             f"now: training ~{est['train_s'] / 60:.1f} min (a busy machine is slower)")
    return train(cfg, run, resume=True, device="cpu")


def _evaluate(cfg: Config, out: Path, ckpt: Path, labelled: tuple | None = None) -> dict:
    """Step 3: the model (and the ``labelled = (name, checkpoint)`` one) and both baselines
    on the held-out scenes (one JSON each in ``out/metrics``); returns ``{method: metric
    dict}``."""
    from .engine import evaluate

    _log("3/4 evaluating on the held-out scenes, next to the input-only baselines")
    runs = [("baseline: free", "free", dict(baseline="free")),
            ("baseline: unproject", "unproject", dict(baseline="unproject")),
            ("GaussTR (demo)", "demo", dict(checkpoint=ckpt))]
    if labelled is not None:
        runs.append((labelled[0], f"demo_{labelled[1].parent.name}",
                     dict(checkpoint=labelled[1])))
    results = {}
    for name, stem, kw in runs:
        results[name] = evaluate(cfg, device="cpu", out=out / "metrics" / f"{stem}.json", **kw)
    return results


def _query_hits(cfg: Config, out: Path, ckpt: Path, labelled: tuple | None = None) -> dict:
    """The query hit rates of the unproject baseline and the model(s) (``out/metrics/
    query_hits.json``); ``{}`` when they cannot be computed (a bonus)."""
    hits = {}
    try:
        from .query_hits import query_hit_rates

        # frames per scene from the data's own index (a reused data dir may predate this run)
        hits["baseline: unproject"] = query_hit_rates(cfg, QUERY_PROMPTS, None)
        hits["GaussTR (demo)"] = query_hit_rates(cfg, QUERY_PROMPTS, ckpt)
        if labelled is not None:
            hits[labelled[0]] = query_hit_rates(cfg, QUERY_PROMPTS, labelled[1])
        atomic_write_text(out / "metrics" / "query_hits.json", json.dumps(hits, indent=1))
    except GausstrError as e:  # a bonus, like the pictures' query
        _log(f"query hit rates skipped: {e}")
    return hits


def _pictures(cfg: Config, out: Path, ckpt: Path) -> tuple[Path, Path, dict]:
    """Step 4: the pictures of val sample 0 (``out/pictures``) and the open-vocabulary queries
    (``out/query``); returns ``(pictures dir, query dir, {prompt: val frame | None})``."""
    _log("4/4 pictures and an open-vocabulary query")
    from .viz import draw_sample, query

    pics = out / "pictures"
    html = _has_plotly()
    for path in draw_sample(pics, checkpoint=ckpt, cfg=cfg, sample=0, split=cfg.data.val_split,
                            device="cpu", html=html):
        if Path(path).suffix == ".html":  # the viewer goes to DIR/viewer.html
            path = Path(path).replace(out / "viewer.html")
        print(path)
    if not html:
        _log("viewer.html skipped: the 3D viewer needs plotly (pip install 'gausstr[viewer]')")
    qdir = out / "query"
    try:
        from .query_hits import prompt_frames

        # each prompt on the val frame that shows the most of its objects (chosen from the
        # synthetic world, not from the model; sample 0 when no frame has one)
        query_frames = prompt_frames(cfg, QUERY_PROMPTS)
        by_frame: dict[int, list[str]] = {}  # one query call per frame (prompts sharing one)
        for prompt in QUERY_PROMPTS:
            by_frame.setdefault(query_frames[prompt] or 0, []).append(prompt)
        for sample, prompts in by_frame.items():
            for path in query(prompts, qdir, checkpoint=ckpt, cfg=cfg, sample=sample,
                              split=cfg.data.val_split, device="cpu"):
                print(path)
    except GausstrError as e:  # the query is a bonus; the demo's result stands without it
        query_frames = {}
        _log(f"query skipped: {e}")
    return pics, qdir, query_frames


def _has_plotly() -> bool:
    import importlib.util

    return importlib.util.find_spec("plotly") is not None


def _report_lines(out: Path, spec: dict, image_size, cfg: Config, ckpt: Path, table: str,
                  verdict: str, hits: dict, query_frames: dict, data_dir: Path,
                  timings: dict, labelled: tuple | None = None) -> list[str]:
    """The lines of ``out/report.md`` (its last three: what to run next)."""
    pngs = sorted(str(p.relative_to(out)) for p in out.rglob("*.png") if "data" not in p.parts)
    return [
        "# gausstr demo report", "",
        f"Synthetic world: {spec['scenes']} scenes x {spec['frames']} frames "
        f"({spec['val_scenes']} held-out scenes), images {image_size[0]}x{image_size[1]}.",
        f"Model: preset '{cfg.name}', trained without 3D labels; checkpoint `{ckpt}`.",
        *([f"{labelled[0]}: the same preset trained with Occ3D labels "
           f"(train.labels; the scenes in `{labelled[1].parent / 'config.yaml'}`); "
           f"checkpoint `{labelled[1]}`."] if labelled else []), "",
        "```", table, "```", "",
        verdict, "",
        *hit_lines(hits, query_frames),
        "## Files", "",
        f"- data: `{data_dir}` (index.json, images, depth, features, gts)",
        f"- training run: `{out / 'run'}` (log.jsonl, checkpoints)",
        *([f"- labelled training run: `{labelled[1].parent}`"] if labelled else []),
        f"- metrics: `{out / 'metrics'}` (one JSON per method)",
        *([f"- 3D viewer of the pictured frame (open it in a browser, offline): "
           f"[viewer.html]({out / 'viewer.html'})"] if (out / "viewer.html").is_file() else []),
        *[f"- picture: `{p}`" for p in pngs], "",
        "## Timings (s)", "",
        *[f"- {k}: {v:.1f}" for k, v in timings.items()], "",
        "## Next", "",
        f"- `gausstr query --checkpoint {ckpt} --index {data_dir} --split val --sample 1 "
        "--prompt 'fire hydrant'`",
        f"- `gausstr eval --config {out / 'config.yaml'} --checkpoint {ckpt}`",
        "- real data: `gausstr prepare nuscenes ...` then `gausstr train --config "
        "gausstr_talk2dino` (see README)",
    ]


def _points(a: float, b: float) -> str:
    d = a - b
    return (f"above by {d:.2f} points" if d > 0.005 else
            f"below by {-d:.2f} points" if d < -0.005 else "level with")


def compare_sentence(model_r: dict, unproject_r: dict, free_r: dict) -> str:
    """The report's verdict in words: the model against both baselines, IoU, mIoU15 and the
    small classes (metric dicts of :func:`gausstr.engine.evaluate`, values in %)."""
    pc = model_r.get("per_class") or {}
    upc = unproject_r.get("per_class") or {}
    small = ", ".join(f"{c} {pc.get(c) or 0:.2f} (unproject {upc.get(c) or 0:.2f})"
                      for c in SMALL_CLASSES)
    above_free = model_r["iou"] > free_r["iou"] and model_r["miou_15"] > free_r["miou_15"]
    wins = [f"{c} {pc[c]:.2f} (unproject {upc[c]:.2f})" for c in pc
            if pc.get(c) is not None and upc.get(c) is not None and pc[c] > upc[c] + 0.005]
    where = (f" Classes above `unproject`: {', '.join(wins)}." if wins else
             " No class is above `unproject`.")
    return (f"GaussTR (demo) has IoU {model_r['iou']:.2f} and mIoU15 {model_r['miou_15']:.2f}: "
            f"{_points(model_r['iou'], unproject_r['iou'])} (IoU) and "
            f"{_points(model_r['miou_15'], unproject_r['miou_15'])} (mIoU15) the `unproject` "
            f"baseline (depth + nearest prompt lifted, no learning: IoU {unproject_r['iou']:.2f}, "
            f"mIoU15 {unproject_r['miou_15']:.2f}), and "
            f"{'above' if above_free else 'NOT above'} the `free` baseline (0). "
            f"Small classes (IoU %): {small}.{where}")


def labelled_sentence(name: str, lab_r: dict, self_r: dict, unproject_r: dict) -> str:
    """The labelled model against the self-supervised one and ``unproject``, in words (IoU,
    mIoU15 and the small classes)."""
    pc, spc = lab_r.get("per_class") or {}, self_r.get("per_class") or {}
    upc = unproject_r.get("per_class") or {}
    small = ", ".join(f"{c} {pc.get(c) or 0:.2f} (self-supervised {spc.get(c) or 0:.2f}, "
                      f"unproject {upc.get(c) or 0:.2f})" for c in SMALL_CLASSES)
    return (f"{name} has IoU {lab_r['iou']:.2f} and mIoU15 {lab_r['miou_15']:.2f}: "
            f"{_points(lab_r['iou'], self_r['iou'])} (IoU) and "
            f"{_points(lab_r['miou_15'], self_r['miou_15'])} (mIoU15) the self-supervised "
            f"model, {_points(lab_r['iou'], unproject_r['iou'])} (IoU) and "
            f"{_points(lab_r['miou_15'], unproject_r['miou_15'])} (mIoU15) `unproject`. "
            f"Small classes (IoU %): {small}.")


def hit_lines(hits: dict, frames: dict | None = None) -> list[str]:
    """Markdown lines of the query hit rates (:func:`gausstr.query_hits.query_hit_rates`) and,
    with ``frames`` (``{prompt: val position | None}``, :func:`gausstr.query_hits.prompt_frames`),
    which frame each query picture shows."""
    lines = []
    if hits:
        prompts = list(next(iter(hits.values())))
        lines += ["Open-vocabulary queries on the val frames: share of the 100 most activated "
                  "voxels within 1 m of an object of the prompt (chance: share of the occupied "
                  "voxels within 1 m).", "",
                  "| method | " + " | ".join(prompts) + " |",
                  "|---|" + "---|" * len(prompts)]
        for name, h in hits.items():
            lines.append(f"| {name} | "
                         + " | ".join(f"{100 * h[p]['hit']:.1f} %" for p in prompts) + " |")
        first = next(iter(hits.values()))
        lines += ["| chance | " + " | ".join(f"{100 * first[p]['chance']:.2f} %"
                                             for p in prompts) + " |", ""]
    if frames:
        where = ", ".join(f"{p}: val sample {i}" if i is not None else f"{p}: val sample 0 "
                          "(no val frame has one)" for p, i in frames.items())
        lines += ["Query pictures (`query/`): each prompt on the val frame that shows the most of "
                  "its objects (the most ground-truth voxels within 1 m of them; chosen from the "
                  f"synthetic world, not from the model): {where}.", ""]
    return lines


def estimate_training(cfg: Config) -> dict:
    """``{"steps", "step_s", "train_s"}``: the run's optimizer steps and one measured training
    step (forward + backward of one training sample on the CPU, seconds, the second of two)
    times them."""
    import torch

    from .data.dataset import collate
    from .data.loader import open_dataset
    from .model import build_model
    from .model.criterion import Criterion

    lc = cfg.train.labels
    supervised = lc.ce_weight > 0 or lc.lovasz_weight > 0
    # a labelled frame when the run reads labels (the label terms' time counted)
    ds = open_dataset(cfg, cfg.data.train_split, train=True, labels=supervised)
    tc = cfg.train
    per_epoch = max(1, len(ds) // max(1, cfg.data.batch_size * tc.accumulate))
    steps = per_epoch * tc.epochs
    if tc.max_iters > 0:
        steps = min(steps, tc.max_iters)
    state = torch.random.get_rng_state()
    try:
        torch.manual_seed(cfg.seed)
        model = build_model(cfg).train()
        criterion = Criterion(cfg)
        batch = collate([ds[0]])
        for _ in range(2):  # the first step pays the warm-up (allocator, oneDNN primitives)
            t0 = time.perf_counter()
            sum(criterion(model(batch), batch).values()).backward()
            step_s = (time.perf_counter() - t0) * cfg.data.batch_size * tc.accumulate
    finally:
        torch.random.set_rng_state(state)
    return {"steps": steps, "step_s": step_s, "train_s": steps * step_s}


def cli_demo(args) -> int:
    """``gausstr demo [--out DIR] [--quick] [--labels all|FRACTION|none]``."""
    cfg = args.cfg if args.cfg is not None else load_config("demo")
    if args.quick:
        cfg = load_config(args.config or "demo", list(args.overrides) + QUICK_OVERRIDES)
    run_demo(cfg, args.out, quick=args.quick, labels=parse_labels(args.labels))
    return 0
