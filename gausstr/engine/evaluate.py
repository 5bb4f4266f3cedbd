"""Evaluation and prediction: a checkpoint, an input-only baseline or saved predictions.

- :func:`evaluate` runs a method over a split and returns the Occ3D metric
  (``gausstr.metrics``); under ``torchrun`` every rank takes every K-th frame and the confusion
  matrices are summed.
- :func:`predict` writes ``<token>.npz`` (``semantics`` uint8 ``[200, 200, 16]``) for a split,
  with or without ground truth.
- :func:`score_predictions` scores any method's saved ``<token>.npz`` against Occ3D labels.

With ``ray_iou=True`` (``gausstr eval --ray-iou``) each also reports SparseOcc's RayIoU
(``gausstr.metrics.ray_iou``; origins from the sample index's lidar poses) beside mIoU.

Every file is written atomically (temporary name + rename): an interrupted run leaves complete
prediction files and no metric file.
"""

from __future__ import annotations

import json
import os
import sys
import zipfile
from pathlib import Path

import numpy as np
import torch

from .. import distributed as D
from ..classes import OCC3D_SHAPE
from ..config import Config, load_config, model_config_diff, with_overrides
from ..data import build_dataloader, open_dataset
from ..errors import GausstrError
from ..metrics import OccupancyMetric, format_table, write_json
from ..seeding import derive_seed, seed_everything
from ..vocab import Vocabulary, resolve_prototypes

__all__ = [
    "evaluate", "predict", "score_predictions", "load_model", "save_prediction", "cli_eval",
    "cli_predict",
]


# ---------------------------------------------------------------------------------------------
# loading


def load_model(path: str | os.PathLike, cfg: Config | None = None,
               map_location: str | torch.device = "cpu"):
    """Load a checkpoint for inference: ``(model in eval mode, config, prototypes | None,
    prompts | None)``. Accepts the model-only format of ``gausstr.model.checkpoint`` (``train``'s
    ``model.pt``) and ``train``'s full states (``checkpoints/step_N.pt``).

    When ``cfg`` is given, its model section must describe the same network as the
    checkpoint's; otherwise a :class:`GausstrError` names the differing keys."""
    from ..model.checkpoint import checkpoint_file, load_checkpoint

    path = checkpoint_file(path)  # missing, or a directory: says so
    try:
        model, ckpt_cfg, protos, prompts = load_checkpoint(path, map_location=map_location)
    except GausstrError:
        raise
    except Exception as e:  # anything the loader did not anticipate: still one clear line
        raise GausstrError(f"checkpoint '{path}' cannot be loaded as a gausstr model "
                           f"({type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''})"
                           ) from None
    # a model checkpoint's own prototypes; a training state's: those of its config / dataset
    protos, prompts, _ = resolve_prototypes(checkpoint=(protos, prompts), checkpoint_cfg=ckpt_cfg)
    if cfg is not None:
        diff = model_config_diff(ckpt_cfg, cfg)
        if diff:
            other = (f"config '{ckpt_cfg.name}'" if ckpt_cfg.name != cfg.name
                     else "other settings")
            more = f"; {len(diff) - 3} more" if len(diff) > 3 else ""
            raise GausstrError(f"checkpoint '{path}' is a different network than config "
                               f"'{cfg.name}' (it was trained with {other}: checkpoint vs "
                               f"config {'; '.join(diff[:3])}{more}); leave --config out to "
                               "use the checkpoint's own, or pass the config it was trained "
                               "with")
    model.eval()
    return model, ckpt_cfg, protos, prompts


def save_prediction(out_dir: str | os.PathLike, token: str, semantics) -> Path:
    """Write ``<out_dir>/<token>.npz`` with ``semantics`` (uint8 ``[X, Y, Z]``) atomically."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sem = semantics.cpu().numpy() if isinstance(semantics, torch.Tensor) else np.asarray(semantics)
    path = out_dir / f"{token}.npz"
    tmp = out_dir / f".{token}.npz.tmp{os.getpid()}"
    with open(tmp, "wb") as f:
        np.savez_compressed(f, semantics=sem.astype(np.uint8))
    os.replace(tmp, path)
    return path


def _load_npz(path: Path, keys: tuple[str, ...], what: str) -> dict:
    try:
        with np.load(path) as z:
            missing = [k for k in keys[:1] if k not in z.files]
            if missing:
                raise GausstrError(f"{what} {path} has no '{missing[0]}' array (has: "
                                   f"{', '.join(z.files) or 'nothing'})")
            return {k: z[k] for k in keys if k in z.files}
    except GausstrError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise GausstrError(f"{what} {path} is corrupt or truncated ({type(e).__name__}); "
                           "write it again") from None


# ---------------------------------------------------------------------------------------------
# running a method over a split


def _with_index(cfg: Config, index: str | os.PathLike | None) -> Config:
    """``cfg`` on the sample index ``index`` (None: its own ``data.index``)."""
    return with_overrides(cfg, ("data.index", str(index))) if index is not None else cfg


def _checkpoint_method(checkpoint, cfg: Config | None, index, dev: torch.device):
    """``(run config, method)`` of a checkpoint: the config is ``cfg`` (default: the
    checkpoint's own) on ``index``; the method is the model on ``dev`` predicting Occ3D labels
    ``[B, 200, 200, 16]`` with the text prototypes :func:`gausstr.vocab.resolve_prototypes`
    picks."""
    model, ckpt_cfg, protos, prompts = load_model(checkpoint, cfg)
    cfg = _with_index(cfg or ckpt_cfg, index)
    protos, prompts, _ = resolve_prototypes(cfg, checkpoint=(protos, prompts))
    return cfg, _model_method(model, protos, prompts, cfg, dev)


def _run_split(cfg: Config, split: str, method, dev: torch.device, metric: OccupancyMetric | None,
               save_pred: str | None, progress: bool, desc: str, need_gt: bool,
               ray_metric=None, ray_origins: dict | None = None) -> int:
    """Run ``method(batch) -> [B, X, Y, Z]`` over this rank's share of ``split``; returns the
    number of frames done by this rank. ``ray_metric`` (a ``RayIoU``) is updated too, with the
    origins ``ray_origins[token]``."""
    ds = open_dataset(cfg, split, train=False, require_occ=need_gt)
    di = D.info()
    mine = list(range(di.rank, len(ds), di.world_size))
    bs = max(1, cfg.eval.batch_size)
    batches = [[(i, derive_seed(cfg.seed, 4, i)) for i in mine[j:j + bs]]
               for j in range(0, len(mine), bs)]
    loader = build_dataloader(cfg, dataset=ds, batches=batches)
    from tqdm import tqdm

    done = 0
    bar = tqdm(total=len(ds), desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True,
               disable=not (progress and di.is_main))
    try:
        with torch.no_grad():
            for keys, batch in zip(batches, loader):
                if need_gt and batch.occ is None:
                    raise GausstrError(f"split '{split}' of {cfg.data.index} has no Occ3D ground "
                                       "truth; use `gausstr predict` to only write predictions")
                seed_everything(derive_seed(cfg.seed, 5, keys[0][0]))
                sem = method(batch.to(dev))
                sem = torch.as_tensor(sem).cpu()
                if metric is not None:
                    metric.update(sem, batch.occ, mask_camera=batch.mask_camera,
                                  mask_lidar=batch.mask_lidar)
                if ray_metric is not None:
                    ray_metric.update(sem, batch.occ, [ray_origins[t] for t in batch.tokens])
                if save_pred is not None:
                    for t, s in zip(batch.tokens, sem):
                        save_prediction(save_pred, t, s)
                done += batch.batch_size
                bar.update(batch.batch_size * di.world_size)
    except KeyboardInterrupt:
        kept = (f"; the {done} predictions in {save_pred} are complete files"
                if save_pred is not None and done else "")
        raise GausstrError(f"evaluation interrupted after {done} of {len(mine)} frames: no "
                           f"metric was written{kept}; run the command again") from None
    finally:
        bar.close()
    return done


def _model_method(model, protos, prompts, cfg, dev):
    if protos is None:
        raise GausstrError("no text prototypes: the checkpoint has none, vocab.prototypes is "
                           f"empty and {cfg.data.index}/prototypes.pt does not exist; give "
                           "--set vocab.prototypes=FILE")
    vocab = Vocabulary.from_config(cfg.vocab)
    protos = vocab.select(torch.as_tensor(protos, dtype=torch.float32), prompts).to(dev)
    model.to(dev)

    def run(batch):
        return model.predict(batch, protos, vocab).semantics

    return run


def _baseline_method(name, cfg, dev):
    from ..baselines import free_baseline, unproject_baseline, vocab_prototypes

    if name == "free":
        return lambda batch: free_baseline(batch)
    if name == "unproject":
        protos, prompts, _ = resolve_prototypes(cfg)
        if protos is None:
            raise GausstrError("the 'unproject' baseline needs text prototypes: set "
                               f"vocab.prototypes or put prototypes.pt in {cfg.data.index}")
        protos, labels = vocab_prototypes(protos, prompts, cfg)
        vc = cfg.vocab
        return lambda batch: unproject_baseline(
            batch, protos, labels, vol_range=tuple(vc.vol_range), voxel_size=vc.voxel_size,
            depth_max=cfg.model.depth_max)
    raise GausstrError(f"unknown baseline '{name}' (free, unproject)")


def evaluate(cfg: Config | None = None, checkpoint: str | os.PathLike | None = None, *,
             baseline: str | None = None, pred_dir: str | os.PathLike | None = None,
             gt_root: str | os.PathLike | None = None, index: str | None = None,
             split: str | None = None, save_pred: str | os.PathLike | None = None,
             mask: str | None = None, out: str | os.PathLike | None = None,
             device: str | None = None, progress: bool = True, ray_iou: bool = False) -> dict:
    """Occ3D metric of one method over a split; exactly one of ``checkpoint``, ``baseline``
    (``"free"`` | ``"unproject"``) or ``pred_dir`` (saved ``<token>.npz``).

    Args:
        cfg: config for data / vocab / eval settings (default: the checkpoint's own, else the
            ``demo`` preset). index / split: override ``data.index`` / ``data.val_split``.
        save_pred: also write each frame's prediction ``<token>.npz`` here.
        mask: ``camera`` | ``lidar`` | ``both`` | ``none`` (default ``cfg.eval.mask``).
        out: write the result as JSON here (atomically).
        ray_iou: also compute RayIoU (``gausstr.metrics.RayIoU``; needs the index's poses).
    Returns:
        ``OccupancyMetric.compute()``'s dict (percent) plus ``method``, ``split``, ``index``;
        with ``ray_iou``: ``ray_iou``, ``ray_iou@1``, ``ray_iou@2``, ``ray_iou@4`` (percent)
        and ``ray`` (``RayIoU.compute()``'s full dict, per class included).
    """
    chosen = [x is not None for x in (checkpoint, baseline, pred_dir)]
    if sum(chosen) != 1:
        raise GausstrError("evaluate: give exactly one of --checkpoint, --baseline or --pred-dir")
    if pred_dir is not None:
        c = _with_index(cfg, index) if cfg is not None else None
        res = score_predictions(pred_dir, gt_root=gt_root,
                                index=index or (c.data.index if c is not None and
                                                gt_root is None else None),
                                split=split or (c.data.val_split if c is not None else None),
                                mask=mask or (c.eval.mask if c is not None else "camera"),
                                progress=progress, ray_iou=ray_iou, device=device)
        if out is not None and D.info().is_main:
            write_json(out, res)
        return res

    dev = D.resolve_device(device, cfg)
    with D.session(dev):
        if checkpoint is not None:
            cfg, method = _checkpoint_method(checkpoint, cfg, index, dev)
            name = f"GaussTR ({Path(checkpoint).name})"
        else:
            cfg = _with_index(cfg or load_config("demo"), index)
            method = _baseline_method(baseline, cfg, dev)
            name = f"baseline: {baseline}"
        split = split or cfg.data.val_split
        metric = OccupancyMetric(mask or cfg.eval.mask)
        ray, origins = _ray_setup(cfg.data.index, split, dev) if ray_iou else (None, None)
        _run_split(cfg, split, method, dev, metric,
                   str(save_pred) if save_pred is not None else None, progress,
                   f"eval {name}", need_gt=True, ray_metric=ray, ray_origins=origins)
        res = metric.all_reduce().compute()
        if ray is not None:
            _add_ray(res, ray.all_reduce())
        res.update(method=name, split=split, index=str(cfg.data.index),
                   checkpoint=str(checkpoint) if checkpoint is not None else None)
        if out is not None and D.info().is_main:
            write_json(out, res)
        D.barrier()
        return res


def predict(checkpoint: str | os.PathLike, index: str | os.PathLike, split: str = "val",
            out: str | os.PathLike = "predictions", device: str | None = None,
            cfg: Config | None = None, progress: bool = True) -> Path:
    """Write ``<out>/<token>.npz`` (``semantics`` uint8 ``[200, 200, 16]``) for every frame of
    ``split`` in the sample index ``index`` (ground truth not needed), then
    ``<out>/predictions.json`` listing them. Returns ``out``."""
    if Path(out).exists() and not Path(out).is_dir():
        raise GausstrError(f"--out {out} is an existing file; predictions go into a directory "
                           "(<token>.npz each): choose another --out")
    dev = D.resolve_device(device, cfg)
    with D.session(dev):
        cfg, method = _checkpoint_method(checkpoint, cfg, index, dev)
        out = Path(out)
        _run_split(cfg, split, method, dev, None, str(out), progress, "predict",
                   need_gt=False)
        D.barrier()
        if D.info().is_main:
            tokens = sorted(p.stem for p in out.glob("*.npz") if not p.name.startswith("."))
            tmp = out / f".predictions.json.tmp{os.getpid()}"
            tmp.write_text(json.dumps({"checkpoint": str(checkpoint), "index": str(index),
                                       "split": split, "tokens": tokens}, indent=1))
            os.replace(tmp, out / "predictions.json")
        return out


# ---------------------------------------------------------------------------------------------
# scoring saved predictions


def _ray_setup(index, split: str, dev: torch.device):
    """A ``RayIoU`` casting on ``dev`` and the ray origins of every sample of ``split``."""
    from ..data import load_index
    from ..metrics.ray_iou import RayIoU, split_ray_origins

    return RayIoU(device=dev), split_ray_origins(load_index(index, split))


def _add_ray(res: dict, ray) -> dict:
    r = ray.compute()
    for k in ("ray_iou", "ray_iou@1", "ray_iou@2", "ray_iou@4"):
        res[k] = r[k]
    res["ray"] = r
    return res


def _gt_by_token(gt_root: Path) -> dict[str, Path]:
    return {p.parent.name: p for p in gt_root.glob("*/*/labels.npz")}


def score_predictions(pred_dir: str | os.PathLike, gt_root: str | os.PathLike | None = None,
                      index: str | os.PathLike | None = None, split: str | None = None,
                      mask: str = "camera", progress: bool = True, ray_iou: bool = False,
                      device: str | None = None) -> dict:
    """Score saved predictions ``<pred_dir>/<token>.npz`` (``semantics`` ``[200, 200, 16]``).

    Ground truth: ``<gt_root>/<scene>/<token>/labels.npz`` (Occ3D layout), or the ``occ_path``
    of each sample of ``split`` in the sample ``index`` (relative to it). With an index, every
    frame of the split needs a prediction; with only ``gt_root``, every prediction present is
    scored and needs its ground truth. Returns the metric dict (percent). ``ray_iou`` adds
    RayIoU (needs ``index``: the origins come from its lidar poses; cast on ``device``)."""
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise GausstrError(f"prediction directory '{pred_dir}' not found")
    preds = {p.stem: p for p in pred_dir.glob("*.npz") if not p.name.startswith(".")}
    pairs: list[tuple[str, Path, Path]] = []
    if index is not None:
        from ..data import load_index

        idx = Path(index)
        if not idx.is_dir():
            raise GausstrError(f"sample index '{idx}' not found")
        samples = load_index(idx, split or "val")
        missing = [s["token"] for s in samples if s["token"] not in preds]
        if missing:
            raise GausstrError(f"{len(missing)} of {len(samples)} frames of split "
                               f"'{split or 'val'}' have no prediction in {pred_dir} (e.g. "
                               f"{missing[0]}.npz); was the prediction run interrupted? run "
                               "it again")
        for s in samples:
            gt = (Path(gt_root) / s["scene_name"] / s["token"] / "labels.npz" if gt_root
                  else idx / s["occ_path"])
            pairs.append((s["token"], preds[s["token"]], gt))
    elif gt_root is not None:
        gts = _gt_by_token(Path(gt_root))
        if not gts:
            raise GausstrError(f"no Occ3D labels under '{gt_root}' (expected "
                               "<gt_root>/<scene>/<token>/labels.npz)")
        if not preds:
            raise GausstrError(f"no predictions (<token>.npz) in {pred_dir}")
        for t in sorted(preds):
            if t not in gts:
                raise GausstrError(f"prediction {preds[t]} has no ground truth under {gt_root} "
                                   f"(looked for */{t}/labels.npz)")
            pairs.append((t, preds[t], gts[t]))
    else:
        raise GausstrError("scoring saved predictions needs --gt-root (Occ3D gts/) or "
                           "--index (a sample index with occ paths)")
    metric = OccupancyMetric(mask)
    ray = origins = None
    if ray_iou:
        if index is None:
            raise GausstrError("--ray-iou needs the sample index (--index): the ray origins "
                               "come from its lidar poses")
        from ..metrics.ray_iou import RayIoU, split_ray_origins

        origins = split_ray_origins(samples)
        ray = RayIoU(device=D.resolve_device(device, None))
    from tqdm import tqdm

    try:
        for t, pp, gp in tqdm(pairs, desc="score", unit="frame", file=sys.stderr,
                              disable=not progress, dynamic_ncols=True):
            if not gp.is_file():
                raise GausstrError(f"ground truth {gp} for {t} not found")
            p = _load_npz(pp, ("semantics",), "prediction")["semantics"]
            g = _load_npz(gp, ("semantics", "mask_camera", "mask_lidar"), "ground truth")
            if p.shape != g["semantics"].shape:
                raise GausstrError(f"prediction {pp} is {list(p.shape)}, its ground truth is "
                                   f"{list(g['semantics'].shape)} (expected "
                                   f"{list(OCC3D_SHAPE)})")
            metric.update(p, g["semantics"], mask_camera=g.get("mask_camera"),
                          mask_lidar=g.get("mask_lidar"))
            if ray is not None:
                ray.update(p, g["semantics"], origins[t])
    except KeyboardInterrupt:
        raise GausstrError("scoring interrupted: no metric was written; run it again") from None
    res = metric.compute()
    if ray is not None:
        _add_ray(res, ray)
    res.update(method=f"predictions: {pred_dir}", split=split, index=str(index) if index else None,
               gt_root=str(gt_root) if gt_root else None)
    return res


# ---------------------------------------------------------------------------------------------
# CLI


def cli_eval(args) -> int:
    """``gausstr eval`` (see ``gausstr eval --help``)."""
    out = args.out
    if out is None and args.checkpoint is not None:
        split = args.split or (args.cfg.data.val_split if args.cfg is not None else "val")
        out = Path(args.checkpoint).parent / f"eval_{split}.json"
    res = evaluate(args.cfg, args.checkpoint, baseline=args.baseline, pred_dir=args.pred_dir,
                   gt_root=args.gt_root, index=args.index, split=args.split,
                   save_pred=args.save_pred, mask=args.mask, out=out, device=args.device,
                   ray_iou=getattr(args, "ray_iou", False))
    if D.info().is_main:
        print(format_table([(res["method"], res)],
                           title=f"Occ3D, split '{res.get('split')}', {res['num_samples']} frames"))
        if "ray" in res:
            from ..metrics.ray_iou import format_ray_table

            print(format_ray_table(res["ray"]))
        if out is not None:
            print(f"metric written to {out}")
    return 0


def cli_predict(args) -> int:
    """``gausstr predict --checkpoint K --index I --split S --out DIR``."""
    out = predict(args.checkpoint, args.index, split=args.split, out=args.out,
                  device=args.device)
    if D.info().is_main:
        print(f"predictions written to {out}/<token>.npz")
    return 0

