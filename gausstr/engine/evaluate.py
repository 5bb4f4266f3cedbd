"""Evaluation and prediction: a checkpoint, an input-only baseline or saved predictions.

- :func:`evaluate` runs a method over a split and returns the Occ3D metric
  (``gausstr.metrics``); under ``torchrun`` every rank takes every K-th frame and the confusion
  matrices are summed.
- :func:`predict` writes ``<token>.npz`` (``semantics`` uint8 ``[200, 200, 16]``) for a split,
  with or without ground truth.
- :func:`score_predictions` (:mod:`gausstr.engine.scoring`) scores any method's saved
  ``<token>.npz`` against Occ3D labels.

With ``ray_iou=True`` (``gausstr eval --ray-iou``) each also reports SparseOcc's RayIoU
(``gausstr.metrics.ray_iou``; origins from the sample index's lidar poses) beside mIoU.

Every file is written atomically (temporary name + rename): an interrupted run leaves complete
prediction files and no metric file. A prediction's file name is its sample token, which must be
a plain file name (:func:`gausstr.data.index.file_name_problem`; the index loader refuses other
tokens, :func:`save_prediction` refuses any name that would leave its folder). The output
folders (``predict --out``, ``eval --save-pred``) are checked before anything runs (an existing
file, a folder that cannot be made or is not writable) and a write that fails (disk full,
read-only file system) is one :class:`GausstrError` naming the folder.

Saved predictions (``eval --pred-dir``) are scored by :mod:`gausstr.engine.scoring`, their
``.npz`` headers checked before anything is read.

No plausible numbers from broken inputs: a checkpoint runs with the run's config (its ``vocab``
grid and thresholds checked by :func:`gausstr.vocab.check_vocab_config`), weights holding NaN
are refused, every batch's inputs are checked for NaN / inf (the error names sample, camera and
file), a prediction grid unlike the labels' is an error, and so is a metric over no voxel (or,
with RayIoU, no ray); frames whose visibility mask selects nothing are named in a warning.
"""

from __future__ import annotations

import errno
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

from .. import distributed as D
from ..atomic import atomic_write, atomic_write_text
from ..classes import OCC3D_RANGE, VOXEL_SIZE
from ..config import Config, load_config, model_config_diff, with_overrides
from ..data import build_dataloader, open_dataset
from ..data.index import file_name_problem
from ..errors import GausstrError
from ..metrics import OccupancyMetric, format_table, write_json
from ..seeding import derive_seed, seed_everything
from ..vocab import Vocabulary, check_vocab_config, resolve_prototypes
from .scoring import (  # noqa: F401 (re-exported: the scoring used to live here)
    _NPZ_ERRORS,
    MAX_LABEL_VOXELS,
    _add_ray,
    _check_counted,
    _check_labels,
    _check_rays,
    _gt_by_token,
    _load_npz,
    _npz_header,
    _ray_setup,
    score_predictions,
)

__all__ = [
    "evaluate", "predict", "score_predictions", "load_model", "save_prediction", "cli_eval",
    "cli_predict", "checkpoint_config", "absolute_paths", "PATH_KEYS", "writable_dir_problem",
]


# ---------------------------------------------------------------------------------------------
# loading


# config keys holding file paths: a checkpoint stores them as its training run gave them
PATH_KEYS = ("data.index", "data.dataroot", "data.occ_root", "data.depth_dir",
             "data.feature_dir", "data.seg_dir", "vocab.prototypes", "model.vit.checkpoint")


def _get(cfg: Config, key: str):
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def absolute_paths(cfg: Config, base: str | os.PathLike | None = None) -> Config:
    """``cfg`` with every relative path of :data:`PATH_KEYS` made absolute against ``base``
    (default: the working directory): what a checkpoint should store, so that it evaluates from
    any directory."""
    base = Path(base) if base is not None else Path.cwd()
    sets = [(k, str((base / v).resolve())) for k in PATH_KEYS
            if (v := _get(cfg, k)) and not Path(v).is_absolute()]
    return with_overrides(cfg, *sets) if sets else cfg


def _resolve_stored_paths(cfg: Config, path: Path, quiet: bool = False,
                          skip: tuple[str, ...] = ()) -> Config:
    """A checkpoint's config with each relative path of :data:`PATH_KEYS` that does not exist
    from the working directory looked up relative to the checkpoint's folder and its parents
    (the training run's working directory is usually one of them); a note on stderr says which
    was used (unless ``quiet``). Paths found nowhere stay as stored (the error that names them
    comes later); the keys in ``skip`` (overridden by the run) are left alone."""
    sets = []
    for key in PATH_KEYS:
        if key in skip:
            continue
        v = _get(cfg, key)
        if not v or Path(v).is_absolute() or Path(v).exists():
            continue
        for anc in path.resolve().parents:
            if (anc / v).exists():
                sets.append((key, str(anc / v)))
                if not quiet and D.info().is_main:
                    print(f"note: checkpoint {path} stores the relative {key} '{v}', which is not "
                          f"in {Path.cwd()}; using {anc / v}", file=sys.stderr)
                break
    return with_overrides(cfg, *sets) if sets else cfg


def checkpoint_config(path: str | os.PathLike, quiet: bool = False,
                      skip: tuple[str, ...] = ()) -> Config:
    """The config stored in the checkpoint ``path`` (model or training-state format), its
    relative paths resolved as :func:`load_model` does. Reads the config only (the weights are
    memory-mapped, not loaded) when the file allows; a missing, corrupt or foreign file raises
    :class:`GausstrError` naming it. ``quiet``: no note on stderr; ``skip``: path keys to leave
    as stored (the run overrides them)."""
    from ..config import config_from_dict
    from ..model.checkpoint import read_checkpoint

    path = Path(path)
    raw = None
    if path.is_file():
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            raw = obj.get("config") if isinstance(obj, dict) and obj.get("format") in (
                "gausstr-model-v1", "gausstr-train-state-v1") else None
        except Exception:  # noqa: BLE001 - legacy / corrupt file: read_checkpoint names it
            raw = None
    if not isinstance(raw, dict):
        raw = read_checkpoint(path)["config"]
    try:
        stored = config_from_dict(raw, f"checkpoint {path}")
    except GausstrError as e:
        raise GausstrError(f"checkpoint {path}: its config does not load: {e}") from None
    return _resolve_stored_paths(stored, path, quiet, skip)


def _check_weights(model, path: Path) -> None:
    for k, v in model.state_dict().items():
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            raise GausstrError(f"checkpoint {path}: weight '{k}' holds NaN or infinite values "
                               "(the training run diverged?); evaluate an earlier checkpoint")


def load_model(path: str | os.PathLike, cfg: Config | None = None,
               map_location: str | torch.device = "cpu"):
    """Load a checkpoint for inference: ``(model in eval mode, config, prototypes | None,
    prompts | None)``. Accepts the model-only format of ``gausstr.model.checkpoint`` (``train``'s
    ``model.pt``) and ``train``'s full states (``checkpoints/step_N.pt``).

    The returned config is the checkpoint's own (relative paths that do not exist from the
    working directory looked up next to the checkpoint, see :func:`checkpoint_config`). The
    model runs with ``cfg`` when given (its ``inference``, ``vocab``, render and data settings
    apply), else with that config. ``cfg``'s model section must describe the same
    network as the checkpoint's; otherwise a :class:`GausstrError` names the differing keys.
    Weights holding NaN / inf are refused."""
    from ..model.checkpoint import checkpoint_file, load_checkpoint

    path = checkpoint_file(path)
    ckpt_cfg = checkpoint_config(path, quiet=cfg is not None)  # with cfg: its paths are used
    if cfg is not None:
        diff = model_config_diff(ckpt_cfg, cfg)
        if diff:
            other = (f"config '{ckpt_cfg.name}'" if ckpt_cfg.name != cfg.name
                     else "other settings")
            more = f"; {len(diff) - 3} more" if len(diff) > 3 else ""
            raise GausstrError(f"checkpoint '{path}' is a different network than config "
                               f"'{cfg.name}' (it was trained with {other}: checkpoint vs "
                               f"config {'; '.join(diff[:3])}{more}); model.* keys describe the "
                               "trained network: leave --config and --set model.* out to use "
                               "the checkpoint's own, or pass the config it was trained with")
    try:
        model, _, protos, prompts = load_checkpoint(path, map_location=map_location,
                                                    cfg=cfg if cfg is not None else ckpt_cfg)
    except GausstrError:
        raise
    except Exception as e:  # anything the loader did not anticipate: still one clear line
        raise GausstrError(f"checkpoint '{path}' cannot be loaded as a gausstr model "
                           f"({type(e).__name__}: {str(e).splitlines()[0][:160] if str(e) else ''})"
                           ) from None
    _check_weights(model, path)
    # a model checkpoint's own prototypes; a training state's: those of its config / dataset
    protos, prompts, _ = resolve_prototypes(checkpoint=(protos, prompts), checkpoint_cfg=ckpt_cfg)
    model.eval()
    return model, ckpt_cfg, protos, prompts


def _oserror_reason(e: OSError) -> str:
    """A short reason for a failed write, with what usually fixes it."""
    why = {errno.ENOSPC: "no space left on the device (free some space or choose another "
                         "folder)",
           errno.EDQUOT: "the disk quota is exceeded (free some space or choose another "
                         "folder)",
           errno.EROFS: "the file system is read-only (choose a writable folder)",
           errno.EACCES: "permission denied (choose a folder you may write)",
           errno.EPERM: "permission denied (choose a folder you may write)",
           errno.ENOTDIR: "a part of the path is a file, not a folder (choose another folder)",
           errno.EEXIST: "a part of the path is a file, not a folder (choose another folder)",
           errno.ENAMETOOLONG: "the file name is too long"}.get(e.errno)
    return why or f"{e.strerror or type(e).__name__} (errno {e.errno})"


def writable_dir_problem(folder: str | os.PathLike) -> str | None:
    """Why files cannot be written into ``folder`` (made when missing), or None when they
    can: it is an existing file, a part of its path is a file, or the nearest existing folder
    is not writable (a read-only file system, no permission). Nothing is created."""
    folder = Path(folder)
    try:
        if folder.exists() and not folder.is_dir():
            return "is an existing file, not a folder"
        anc = folder
        while not anc.exists() and anc.parent != anc:
            anc = anc.parent
        if not anc.is_dir():
            return f"cannot be made: {anc} is a file, not a folder"
        if not os.access(anc, os.W_OK | os.X_OK):
            ro = False
            try:
                ro = bool(os.statvfs(anc).f_flag & os.ST_RDONLY)
            except (OSError, AttributeError):
                pass
            what = "is on a read-only file system" if ro else "is not writable (permission)"
            return what if anc == folder else f"cannot be made: {anc} {what}"
    except OSError as e:
        return f"cannot be checked: {_oserror_reason(e)}"
    return None


def _check_out_dir(folder, option: str, what: str = "predictions (<token>.npz each)") -> None:
    """A :class:`GausstrError` naming ``option`` and ``folder`` when :func:`writable_dir_problem`
    finds one (before anything runs)."""
    why = writable_dir_problem(folder)
    if why is not None:
        raise GausstrError(f"{option} {folder} {why}; {what} go into a writable folder: "
                           f"choose another {option}")


def save_prediction(out_dir: str | os.PathLike, token: str, semantics) -> Path:
    """Write ``<out_dir>/<token>.npz`` with ``semantics`` (uint8 ``[X, Y, Z]``) atomically.

    Raises:
        GausstrError: ``token`` is no plain file name (a path separator, ``..``, a control
            character, ...; the file would land outside ``out_dir``), or the write fails (disk
            full, read-only, no permission), naming the folder; nothing half-written is left.
    """
    folder = Path(out_dir)
    why = file_name_problem(token)
    path = folder / f"{token}.npz"
    if why is None and (Path(os.path.normpath(os.path.abspath(path))).parent
                        != Path(os.path.normpath(os.path.abspath(folder)))):
        why = "it would leave the folder"
    if why is not None:
        raise GausstrError(f"prediction of sample {token!r}: the token cannot be a file name in "
                           f"{folder} ({why}); fix the sample index's tokens")
    sem = semantics.cpu().numpy() if isinstance(semantics, torch.Tensor) else np.asarray(semantics)
    try:
        with atomic_write(path) as f:
            np.savez_compressed(f, semantics=sem.astype(np.uint8))
    except OSError as e:
        raise GausstrError(f"cannot write the prediction {path.name} into {folder}: "
                           f"{_oserror_reason(e)}; the predictions written before it are "
                           "complete files") from None
    return path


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


# batch inputs checked for NaN / inf before the method runs: (attribute, what, which file)
_INPUTS = (("features", "feature map", "_feature_path"), ("depth", "depth map", "_depth_path"),
           ("images", "image", "_image_path"), ("cam2img", "intrinsics cam2img", None),
           ("cam2ego", "extrinsics cam2ego", None), ("img_aug_mat", "image size", None))


def _input_file(ds, i: int, v: int, finder: str | None) -> str:
    """The file the view ``v`` of sample ``i`` of ``ds`` read its input from (for messages)."""
    try:
        s = ds.samples[i]
        if finder is None:
            return f"the sample index {Path(ds.index_dir) / 'index.json'}"
        return str(getattr(ds, finder)(s["cams"][v], ds._root(s)))
    except Exception:  # noqa: BLE001 - a message helper: never the cause of another error
        return f"the sample index {getattr(ds, 'index_dir', '?')}"


def _check_inputs(batch, ds, keys, split: str) -> None:
    """A :class:`GausstrError` naming the sample, the camera and the file when an input of
    ``batch`` holds NaN or infinite values (depth: NaN; an infinite depth is clamped to
    ``model.depth_max``)."""
    for name, what, finder in _INPUTS:
        t = getattr(batch, name, None)
        if not isinstance(t, torch.Tensor) or not t.is_floating_point() or t.dim() < 2:
            continue
        ok = ~torch.isnan(t) if name == "depth" else torch.isfinite(t)
        if bool(ok.all()):
            continue
        bad = (~ok).reshape(t.shape[0], t.shape[1], -1).any(-1).nonzero()[0].tolist()
        b, v = bad
        token = batch.tokens[b] if b < len(batch.tokens) else "?"
        cams = (batch.meta[b].get("cam_names") if b < len(batch.meta) else None) or []
        cam = cams[v] if v < len(cams) and cams[v] else f"view {v}"
        bad_vals = "NaN" if name == "depth" else "NaN or infinite"
        fix = ("regenerate that file (or leave the sample out of the index)" if finder else
               "fix the sample's entry (or re-create the index)")
        raise GausstrError(f"sample '{token}' (split '{split}'), camera {cam}: the {what} "
                           f"{'in' if finder is None else 'read from'} "
                           f"{_input_file(ds, keys[b][0], v, finder)} holds {bad_vals} values; "
                           f"{fix}; nothing was scored")


def _run_split(cfg: Config, split: str, method, dev: torch.device, metric: OccupancyMetric | None,
               save_pred: str | None, progress: bool, desc: str, need_gt: bool,
               ray_metric=None, ray_origins: dict | None = None) -> dict:
    """Run ``method(batch) -> [B, X, Y, Z]`` over this rank's share of ``split``; returns
    ``{"frames": frames done by this rank, "empty": tokens whose visibility mask selected no
    voxel}``. ``ray_metric`` (a ``RayIoU``) is updated too, with the origins
    ``ray_origins[token]``. Every batch's inputs are checked for NaN / inf first."""
    ds = open_dataset(cfg, split, train=False, require_occ=need_gt)
    di = D.info()
    mine = list(range(di.rank, len(ds), di.world_size))
    bs = max(1, cfg.eval.batch_size)
    batches = [[(i, derive_seed(cfg.seed, 4, i)) for i in mine[j:j + bs]]
               for j in range(0, len(mine), bs)]
    loader = build_dataloader(cfg, dataset=ds, batches=batches)
    from tqdm import tqdm

    done = 0
    empty: list[str] = []
    bar = tqdm(total=len(ds), desc=desc, unit="frame", file=sys.stderr, dynamic_ncols=True,
               disable=not (progress and di.is_main))
    try:
        with torch.no_grad():
            for keys, batch in zip(batches, loader):
                if need_gt and batch.occ is None:
                    raise GausstrError(f"split '{split}' of {cfg.data.index} has no Occ3D ground "
                                       "truth; use `gausstr predict` to only write predictions")
                _check_inputs(batch, ds, keys, split)
                seed_everything(derive_seed(cfg.seed, 5, keys[0][0]))
                sem = method(batch.to(dev))
                sem = torch.as_tensor(sem).cpu()
                if batch.occ is not None and need_gt and sem.shape != batch.occ.shape:
                    vc = cfg.vocab
                    raise GausstrError(
                        f"the predicted grid is {'x'.join(map(str, sem.shape[1:]))} voxels "
                        f"(vocab.vol_range {list(vc.vol_range)}, vocab.voxel_size {vc.voxel_size:g}"
                        f") but the ground truth of sample '{batch.tokens[0]}' is "
                        f"{'x'.join(map(str, batch.occ.shape[1:]))}; the metric compares voxel "
                        "by voxel: keep vocab.vol_range / vocab.voxel_size at the labels' grid "
                        f"(Occ3D: {list(OCC3D_RANGE)} at {VOXEL_SIZE} m), or use `gausstr "
                        "predict` to only write predictions")
                if metric is not None:
                    counted = metric.update(sem, batch.occ, mask_camera=batch.mask_camera,
                                            mask_lidar=batch.mask_lidar)
                    empty += [t for t, n in zip(batch.tokens, counted.tolist()) if n == 0]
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
    return {"frames": done, "empty": empty}


def _model_method(model, protos, prompts, cfg, dev):
    """The model on ``dev`` predicting Occ3D labels with ``cfg.vocab`` (the run's vocabulary,
    grid and thresholds, not necessarily the checkpoint's)."""
    from ..inference import Inference

    check_vocab_config(cfg.vocab)
    inference = Inference(cfg.inference, cfg.vocab)
    if protos is None:
        raise GausstrError("no text prototypes: the checkpoint has none, vocab.prototypes is "
                           f"empty and {cfg.data.index}/prototypes.pt does not exist; give "
                           "--set vocab.prototypes=FILE")
    vocab = Vocabulary.from_config(cfg.vocab)
    protos = vocab.select(torch.as_tensor(protos, dtype=torch.float32), prompts).to(dev)
    model.to(dev)

    def run(batch):
        return inference.predict(model, batch, protos, vocab).semantics

    return run


def _baseline_method(name, cfg, dev):
    from ..baselines import free_baseline, unproject_baseline, vocab_prototypes

    if name == "free":
        return lambda batch: free_baseline(batch)
    if name == "unproject":
        check_vocab_config(cfg.vocab)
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
    if save_pred is not None and pred_dir is None:
        _check_out_dir(save_pred, "--save-pred")
    if pred_dir is not None:
        c = _with_index(cfg, index) if cfg is not None else None
        res = score_predictions(pred_dir, gt_root=gt_root,
                                index=index or (c.data.index if c is not None and
                                                gt_root is None else None),
                                split=split or (c.data.val_split if c is not None else None),
                                mask=mask or (c.eval.mask if c is not None else "camera"),
                                progress=progress, ray_iou=ray_iou, device=device)
        if out is not None and D.info().is_main:
            _write_metric(out, res)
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
        run = _run_split(cfg, split, method, dev, metric,
                         str(save_pred) if save_pred is not None else None, progress,
                         f"eval {name}", need_gt=True, ray_metric=ray, ray_origins=origins)
        res = metric.all_reduce().compute()
        where = f"split '{split}' of {cfg.data.index}"
        _check_counted(res, metric.mask, run["empty"], where)
        if ray is not None:
            _check_rays(ray.all_reduce(), where)
            _add_ray(res, ray)
        res.update(method=name, split=split, index=str(cfg.data.index),
                   checkpoint=str(checkpoint) if checkpoint is not None else None)
        if out is not None and D.info().is_main:
            _write_metric(out, res)
        D.barrier()
        return res


def _write_metric(out, res: dict) -> None:
    """``write_json(out, res)``; a failed write is one :class:`GausstrError` naming ``out``."""
    try:
        write_json(out, res)
    except OSError as e:
        raise GausstrError(f"cannot write the metric to {out}: {_oserror_reason(e)}; choose "
                           "another --out") from None


def predict(checkpoint: str | os.PathLike, index: str | os.PathLike, split: str = "val",
            out: str | os.PathLike = "predictions", device: str | None = None,
            cfg: Config | None = None, progress: bool = True) -> Path:
    """Write ``<out>/<token>.npz`` (``semantics`` uint8 ``[200, 200, 16]``) for every frame of
    ``split`` in the sample index ``index`` (ground truth not needed), then
    ``<out>/predictions.json`` listing them. Returns ``out``.

    Raises:
        GausstrError: ``out`` is an existing file or cannot be written (checked before the
            model runs), a write fails (disk full, read-only), naming the folder."""
    _check_out_dir(out, "--out")
    dev = D.resolve_device(device, cfg)
    with D.session(dev):
        cfg, method = _checkpoint_method(checkpoint, cfg, index, dev)
        out = Path(out)
        _run_split(cfg, split, method, dev, None, str(out), progress, "predict",
                   need_gt=False)
        D.barrier()
        if D.info().is_main:
            tokens = sorted(p.stem for p in out.glob("*.npz") if not p.name.startswith("."))
            try:
                atomic_write_text(out / "predictions.json",
                                  json.dumps({"checkpoint": str(checkpoint), "index": str(index),
                                              "split": split, "tokens": tokens}, indent=1))
            except OSError as e:
                raise GausstrError(f"cannot write predictions.json into {out}: "
                                   f"{_oserror_reason(e)}; the {len(tokens)} predictions there "
                                   "are complete files") from None
        return out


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
        where = res.get("index") or res.get("gt_root")
        print(format_table([(res["method"], res)],
                           title=f"Occ3D, split '{res.get('split')}'"
                                 + (f" of {where}" if where else "")
                                 + f", {res['num_samples']} frames"))
        if "ray" in res:
            from ..metrics.ray_iou import format_ray_table

            print(format_ray_table(res["ray"]))
        if out is not None:
            print(f"metric written to {out}")
    return 0


def cli_predict(args) -> int:
    """``gausstr predict --checkpoint K --index I --split S --out DIR``."""
    out = predict(args.checkpoint, args.index, split=args.split, out=args.out,
                  device=args.device, cfg=getattr(args, "cfg", None))
    if D.info().is_main:
        print(f"predictions written to {out}/<token>.npz")
    return 0
