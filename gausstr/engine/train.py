"""Self-supervised training: one CPU, one GPU or ``torchrun`` with DDP.

Reproducibility contract: every random draw of step ``s`` is a fixed function of
``(cfg.seed, epoch, position of the frame in the epoch)``. The epoch's frame order is a
permutation seeded by ``(seed, epoch)``; each frame's loading (random crop, ...) is seeded by its
position, and so is the forward pass that consumes it (random reference points, dropout). A run
resumed from any checkpoint therefore takes exactly the steps the uninterrupted run took, and a
global batch gives the same result whether one process or K processes split it (with
``train.forward_batch = 1``: the loss is per frame, averaged over the global batch).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch

from .. import distributed as D
from ..atomic import atomic_write_text, remove_stale_temp_files
from ..config import Config, config_from_dict, config_to_dict, model_config_diff, save_config
from ..data import build_dataloader, collate, open_dataset
from ..errors import GausstrError
from ..seeding import derive_seed, rng_state, seed_everything, set_rng_state
from ..vocab import resolve_prototypes
from .train_state import (
    UNREADABLE_SUFFIX,
    checkpoint_path,
    list_checkpoints,
    newest_valid_checkpoint,
    save_train_state,
    set_aside,
)

__all__ = ["train", "cli_train", "lr_factor", "EpochSampler", "final_checkpoint_path"]

FINAL_NAME = "model.pt"


def final_checkpoint_path(run_dir: str | os.PathLike) -> Path:
    """Where :func:`train` writes the model-only checkpoint for evaluation."""
    return Path(run_dir) / FINAL_NAME


# ---------------------------------------------------------------------------------------------
# the run


def train(cfg: Config, out_dir: str | os.PathLike | None = None, resume: bool = False,
          device: str | None = None, *, restart: bool = False, model: torch.nn.Module | None = None,
          dataset=None, collate_fn=None, progress: bool = True,
          final_checkpoint: bool = True) -> Path:
    """Train ``cfg`` into the run directory ``out_dir`` (default ``runs/<cfg.name>``).

    Writes ``config.yaml``, ``log.jsonl`` (one JSON record per logged step: step, epoch, lr,
    losses, grad norm, it/s), ``tb/`` (TensorBoard, when installed), ``checkpoints/step_N.pt``
    (full training state, atomically, every ``train.checkpoint_interval`` steps and at each
    epoch end) and finally ``model.pt`` (model-only, ``gausstr.model.checkpoint`` format, with
    the text prototypes). ``resume=True`` continues from the newest readable checkpoint; it
    refuses a run directory whose checkpoints are all unreadable (or that holds only a final
    ``model.pt``) unless ``restart=True``, which starts again from step 0 there (unreadable
    checkpoints are kept as ``*.unreadable``). Resuming keeps the run's optimisation settings
    (``seed``, ``train.lr`` / ``weight_decay`` / ``warmup_*`` / ``lr_steps`` / ``grad_clip``):
    a launch that changes one is refused. Under ``torchrun`` each process trains its share
    with DDP; rank 0 writes the files.

    Guards (see :func:`_check_gradients`, :class:`_Health`): a step whose loss or gradients
    are not finite is skipped (no optimizer update), ``MAX_BAD_STEPS`` of them in a row stop
    the run with :class:`GausstrError`; a gradient norm of 0 or an unchanged loss for
    ``COLLAPSE_STEPS`` steps in a row is reported (stderr and the step's ``log.jsonl`` record)
    as a collapsed run. Stale temporary files of killed writes are removed on start.

    ``model`` / ``dataset`` / ``collate_fn`` replace ``build_model(cfg)`` /
    ``OccDataset(cfg, train_split)`` / ``gausstr.data.collate`` (tests, custom data).
    Returns the path of the final model checkpoint (``final_checkpoint=False``: no ``model.pt``
    is written and the last training checkpoint's path is returned).
    """
    from .evaluate import absolute_paths

    cfg = absolute_paths(cfg)  # the checkpoint then evaluates from any directory
    out = Path(out_dir) if out_dir is not None else Path("runs") / cfg.name
    tc = cfg.train
    dev = D.resolve_device(device, cfg)
    with D.session(dev) as di:
        _check_batch_settings(cfg)
        if restart and not resume:
            raise GausstrError("--restart only applies with --resume (it starts a run directory "
                               "whose checkpoints cannot be read again from step 0)")
        if dataset is None:
            dataset = open_dataset(cfg, cfg.data.train_split, train=True)
        collate_fn = collate_fn or collate
        plan = _plan(cfg, len(dataset), di.world_size)
        state, state_path = _resume_point(out, resume, restart, cfg, plan, di.is_main)
        if di.is_main:
            _remove_stale_temp_files(out)

        seed_everything(cfg.seed)
        if model is None:
            from ..model import build_model

            model = build_model(cfg)
        model.to(dev)
        opt = _Optimiser.build(model, tc, plan.steps_per_epoch, dev)
        start = _restore(state, state_path, model, opt) if state is not None else 0
        health = _Health.from_state(state)
        net = model
        if di.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            net = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None)

        log = _RunLog(out, cfg, start, plan.total, state_path, di.is_main, progress)
        fb = tc.forward_batch or cfg.data.batch_size
        model.train()
        step = start
        try:
            while step < plan.total:  # one pass per epoch (a resumed one from its middle)
                epoch, first = divmod(step, plan.steps_per_epoch)
                stop = min(plan.steps_per_epoch, first + (plan.total - step))
                sampler = EpochSampler(plan.frames, epoch, cfg.seed, di.rank, di.world_size,
                                       cfg.data.batch_size, tc.accumulate, first, stop)
                items = iter(build_dataloader(cfg, dataset=dataset, batches=sampler,
                                              collate_fn=list))  # collated per forward pass
                for s in range(first, stop):
                    passes = _forward_passes(items, sampler, s, fb, cfg.seed)
                    losses = _forward_backward(net, opt, passes, collate_fn, dev, plan.per_rank,
                                               di.distributed)
                    grad_norm = _clip_gradients(opt)
                    lr = opt.optimizer.param_groups[0]["lr"]
                    applied, loss = _check_gradients(losses, grad_norm, step + 1, health, opt, di,
                                                     log, out)
                    _optimiser_step(opt, applied)
                    step += 1
                    warning = health.watch(step, loss, grad_norm, applied, lr)
                    if warning:
                        log.warn(warning)
                    log.step(step, epoch, losses, grad_norm, lr,
                             record=step % max(1, tc.log_interval) == 0 or step == plan.total
                             or step == start + 1 or not applied or warning is not None,
                             extra={**({} if applied else {"skipped": True}),
                                    **({"warning": warning} if warning else {})})
                    if (step % max(1, tc.checkpoint_interval) == 0 or s + 1 == plan.steps_per_epoch
                            or step == plan.total):
                        _save_state(out, step, model, opt, plan, cfg, di, health)
                del items
            for line in health.summary(step):
                log.warn(line)
        finally:
            log.close()

        if not final_checkpoint:
            return checkpoint_path(out, step)
        final = final_checkpoint_path(out)
        if di.is_main:
            _save_final(final, model, cfg, step)
        D.barrier()
        return final


# ---------------------------------------------------------------------------------------------
# the steps of a run, in order


def _check_batch_settings(cfg: Config) -> None:
    if cfg.train.accumulate < 1 or cfg.data.batch_size < 1 or cfg.train.forward_batch < 0:
        raise GausstrError("train.accumulate and data.batch_size must be >= 1 and "
                           "train.forward_batch >= 0")


@dataclass(frozen=True)
class _Plan:
    """How the training split divides into optimizer steps."""

    frames: int  # in the training split
    per_rank: int  # frames per process and step: data.batch_size x train.accumulate
    global_batch: int  # frames per step over all processes
    steps_per_epoch: int  # the incomplete tail of an epoch is dropped
    total: int  # steps of the run: train.epochs x steps_per_epoch, at most train.max_iters


def _plan(cfg: Config, frames: int, world_size: int) -> _Plan:
    tc = cfg.train
    per_rank = cfg.data.batch_size * tc.accumulate
    global_batch = world_size * per_rank
    spe = frames // global_batch
    if spe == 0:
        raise GausstrError(f"the training split has {frames} frames, fewer than one global "
                           f"batch of {global_batch} (processes x data.batch_size x "
                           "train.accumulate); use more data or a smaller batch")
    total = tc.epochs * spe
    if tc.max_iters > 0:
        total = min(total, tc.max_iters)
    return _Plan(frames, per_rank, global_batch, spe, total)


def _resume_point(run_dir: Path, resume: bool, restart: bool, cfg: Config, plan: _Plan,
                  is_main: bool) -> tuple[dict | None, Path | None]:
    """``(training state, its path)`` to continue from -- with ``resume`` the newest readable
    one in ``run_dir`` -- or ``(None, None)`` to start afresh. Refuses a fresh run into a used
    directory, a state that does not fit this launch, and (unless ``restart``) a run directory
    with nothing readable to continue from but a run in it."""
    existing = list_checkpoints(run_dir)
    final = final_checkpoint_path(run_dir)
    if not resume:
        if existing or final.exists():
            raise GausstrError(f"run directory {run_dir} already holds a run; pass --resume to "
                               "continue it or choose another --out")
        return None, None
    unreadable: list[tuple[Path, str]] = []
    found = newest_valid_checkpoint(run_dir, unreadable, warn=False)
    if found is not None:
        path, state = found
        for _, why in unreadable:
            warnings.warn(f"skipping {why}", stacklevel=3)
        _check_resume_compat(cfg, state, path, plan)
        return state, path
    if unreadable and not restart:
        names = ", ".join(p.name for p, _ in unreadable[:4])
        more = f" and {len(unreadable) - 4} more" if len(unreadable) > 4 else ""
        why = unreadable[0][1].replace(str(unreadable[0][0]), unreadable[0][0].name)
        why = why if len(why) <= 200 else why[:197] + "..."
        raise GausstrError(
            f"cannot resume: none of the {len(unreadable)} checkpoints in {run_dir / 'checkpoints'}"
            f" can be read ({names}{more}; {why}); restore a good copy, train into another "
            "--out, or pass --restart to start this run again from step 0 (the unreadable "
            f"files are kept as *{UNREADABLE_SUFFIX})")
    if final.exists() and not restart:
        raise GausstrError(
            f"cannot resume: {run_dir} holds a final {final.name} but no training checkpoint "
            f"(checkpoints/step_*.pt) to continue from; train into another --out, or pass "
            f"--restart to train this run again from step 0 ({final.name} is replaced at the end)")
    if is_main and (unreadable or final.exists()):
        for p, _ in unreadable:
            set_aside(p)
        kept = f"; the unreadable checkpoints are kept as *{UNREADABLE_SUFFIX}" if unreadable \
            else ""
        print(f"gausstr train: --restart: starting {run_dir} again from step 0{kept}",
              file=sys.stderr)
    return None, None


# optimisation settings a resumed run must keep: the checkpoint's optimizer / scheduler state
# holds the old lr and weight decay, the seed fixed the steps already taken, the schedule keys
# shape lr of the steps already taken
RESUME_FIXED = ("seed", "train.lr", "train.weight_decay", "train.warmup_iters",
                "train.warmup_ratio", "train.lr_steps", "train.grad_clip")


def _changed_on_resume(saved: Config, cfg: Config) -> list[str]:
    """``"key: checkpoint value -> this launch's"`` for each :data:`RESUME_FIXED` key that
    differs."""
    out = []
    for key in RESUME_FIXED:
        a, b = saved, cfg
        for part in key.split("."):
            a, b = getattr(a, part), getattr(b, part)
        if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
            same = [float(x) for x in a] == [float(x) for x in b]
        else:
            same = a == b
        if not same:
            out.append(f"{key}: {a!r} in the checkpoint, {b!r} now")
    return out


def _check_resume_compat(cfg: Config, state: dict, path: Path, plan: _Plan) -> None:
    try:
        saved = config_from_dict(state["config"])
    except GausstrError as e:
        raise GausstrError(f"checkpoint {path} holds an unreadable config ({e})") from None
    diff = model_config_diff(saved, cfg)
    if diff:
        raise GausstrError(f"cannot resume: {path} was trained with config '{saved.name}', "
                           f"whose model differs from '{cfg.name}' ({'; '.join(diff[:3])}); "
                           "resume with the same config or choose a new --out")
    changed = _changed_on_resume(saved, cfg)
    if changed:
        raise GausstrError(
            f"cannot resume {path}: this launch changes the run's optimisation settings "
            f"({'; '.join(changed)}); a resumed run keeps them, so that config.yaml tells how "
            "the whole run was trained (the checkpoint's optimizer state would bring the old lr "
            "back, the steps taken used the old values): resume without changing them, or start "
            "a new run with another --out")
    if int(state.get("global_batch", plan.global_batch)) != plan.global_batch:
        raise GausstrError(f"cannot resume: {path} used a global batch of "
                           f"{state['global_batch']} frames, this launch has {plan.global_batch} "
                           "(processes x data.batch_size x train.accumulate); keep it equal")
    if int(state.get("steps_per_epoch", plan.steps_per_epoch)) != plan.steps_per_epoch:
        raise GausstrError(f"cannot resume: {path} had {state['steps_per_epoch']} steps per "
                           f"epoch, the data now gives {plan.steps_per_epoch}; use the same "
                           "dataset and batch")


@dataclass
class _Optimiser:
    """AdamW over the trainable parameters, its lr schedule (:func:`lr_factor` per step) and
    the mixed-precision loss scaler (active for float16 only)."""

    params: list
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    amp_dtype: torch.dtype | None  # autocast dtype; None: full precision
    grad_clip: float  # max gradient norm; <= 0: no clipping

    @classmethod
    def build(cls, model, tc, steps_per_epoch: int, dev: torch.device) -> _Optimiser:
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, tc, steps_per_epoch))
        amp_dtype = _amp_dtype(dev, tc.amp)
        scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
        return cls(params, opt, sched, scaler, amp_dtype, tc.grad_clip)

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])


def _restore(state: dict, path: Path, model, opt: _Optimiser) -> int:
    """Load a training state into ``model`` / ``opt`` and the RNGs; returns its step."""
    _load_trainable(model, state["model"], path)
    opt.load_state_dict(state)
    if "rng" in state:
        set_rng_state(state["rng"])
    return int(state["step"])


def _forward_passes(items, sampler: EpochSampler, step_in_epoch: int, forward_batch: int,
                    seed: int) -> list[tuple[list, int]]:
    """This process's frames of one optimizer step, drawn from the loader iterator ``items``
    (``train.accumulate`` batches), cut into forward passes of ``forward_batch`` frames:
    ``[(items, seed of the pass)]``, a pass seeded by the epoch position of its first frame."""
    passes = []
    for a in range(sampler.acc):
        got, pos = next(items), sampler.positions(step_in_epoch, a)
        passes += [(got[c:c + forward_batch], derive_seed(seed, 3, sampler.epoch, pos[c]))
                   for c in range(0, len(got), forward_batch)]
    return passes


def _forward_backward(net, opt: _Optimiser, passes: list, collate_fn, dev: torch.device,
                      per_rank: int, distributed: bool) -> dict[str, float]:
    """The forward and backward passes of one optimizer step on this process's frames.

    ``passes``: ``[(items, seed)]`` (:func:`_forward_passes`), one forward pass each; the
    gradients accumulate over the passes (DDP synchronises on the last), each pass's loss
    weighted by its share of the ``per_rank`` frames. Returns the losses ``{name: weighted sum
    over the passes}``; the gradients are left in the parameters' ``.grad`` (loss-scaled under
    float16).
    """
    opt.optimizer.zero_grad(set_to_none=True)
    sums: dict[str, float] = {}
    for i, (items, seed) in enumerate(passes):
        b = collate_fn(items)
        b = b.to(dev) if hasattr(b, "to") else b
        seed_everything(seed)
        sync = net.no_sync() if distributed and i < len(passes) - 1 else contextlib.nullcontext()
        with sync:
            amp = torch.autocast(dev.type, dtype=opt.amp_dtype) if opt.amp_dtype \
                else contextlib.nullcontext()
            with amp:
                losses = net(b)
                loss = sum(losses.values())
            w = len(items) / per_rank
            opt.scaler.scale(loss.float() * w).backward()
        for name, v in losses.items():
            sums[name] = sums.get(name, 0.0) + float(v.detach()) * w
    return sums


def _clip_gradients(opt: _Optimiser) -> float:
    """Unscale (float16) and clip the gradients to ``train.grad_clip``; returns their norm
    before clipping (``inf`` / ``nan`` when some gradient is not finite)."""
    opt.scaler.unscale_(opt.optimizer)
    norm = torch.nn.utils.clip_grad_norm_(
        opt.params, opt.grad_clip if opt.grad_clip > 0 else float("inf"))
    return float(norm)


MAX_BAD_STEPS = 5  # steps in a row with a non-finite loss or gradient stop the run
# under float16 the loss scaler's own overflow skips come first (it halves its scale, from
# 2**16, at each), so more are allowed
MAX_BAD_STEPS_FP16 = 24
COLLAPSE_STEPS = 10  # steps in a row with gradient norm 0 / an unchanged loss: reported


def _check_gradients(losses: dict[str, float], grad_norm: float, step: int, health: _Health,
                     opt: _Optimiser, di: D.DistInfo, log: _RunLog, run_dir: Path
                     ) -> tuple[bool, float]:
    """Before optimizer step ``step`` (1-based): ``(whether to apply it, the step's total loss
    averaged over the processes)``. A step whose loss or gradient norm is not finite (on any
    process) is skipped -- its gradients would turn every weight into NaN -- and reported;
    ``MAX_BAD_STEPS`` (float16: ``MAX_BAD_STEPS_FP16``) in a row raise :class:`GausstrError`.
    The decision is the same on every process (one all-reduce of two numbers under DDP: a
    non-finite loss with finite gradients is seen by its own process only)."""
    loss = sum(losses.values())
    bad = not (math.isfinite(loss) and math.isfinite(grad_norm))
    if di.distributed:
        t = D.all_reduce_sum(torch.tensor([float(bad), loss], dtype=torch.float64))
        bad, loss = bool(t[0].item() > 0), float(t[1]) / di.world_size
    if not bad:
        health.bad_in_a_row = 0
        return True, loss
    if health.bad_in_a_row == 0:
        health.first_bad = step
    health.bad_in_a_row += 1
    health.skipped += 1
    fp16 = opt.amp_dtype == torch.float16
    limit = MAX_BAD_STEPS_FP16 if fp16 else MAX_BAD_STEPS
    what = ", ".join(f"{k}={v:.4g}" for k, v in losses.items() if not math.isfinite(v))
    what = f"loss {what}" if what else f"gradient norm {grad_norm}"
    if health.bad_in_a_row >= limit:
        ckpts = list_checkpoints(run_dir)
        newest = f"the newest checkpoint is {ckpts[0][1]}" if ckpts else "no checkpoint was saved"
        raise GausstrError(
            f"training diverged: {health.bad_in_a_row} steps in a row ({health.first_bad}-{step})"
            f" had a non-finite loss or gradients (step {step}: {what}), so they were skipped and "
            f"the run stops; {newest}. Check the data for NaN/inf (depth or feature maps) or "
            f"lower train.lr (now {opt.optimizer.defaults['lr']:g})")
    if not fp16:  # (the loss scaler's overflow skips are routine)
        log.warn(f"step {step}: {what} is not finite; the step is skipped, no weight changes "
                 f"({health.bad_in_a_row} in a row, {health.skipped} in all; the run stops "
                 f"after {limit} in a row)")
    return False, loss


def _optimiser_step(opt: _Optimiser, apply: bool) -> None:
    """Apply the step's gradients (``apply``) or skip them; the loss scaler and the lr schedule
    advance either way (lr stays a function of the step)."""
    if apply:
        opt.scaler.step(opt.optimizer)
    opt.scaler.update()
    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()"
        warnings.simplefilter("ignore", UserWarning)
        opt.scheduler.step()


@dataclass
class _Health:
    """What a run watches across steps: skipped (non-finite) steps and signs of a collapsed
    run (gradient norm exactly 0, or the same loss, for ``COLLAPSE_STEPS`` steps in a row). Saved
    in the training state, so a resumed run reacts as the uninterrupted one would."""

    skipped: int = 0  # steps skipped in all
    bad_in_a_row: int = 0  # the latest steps skipped in a row
    first_bad: int = 0  # first step of that streak
    zero_grad: int = 0  # the latest applied steps in a row with gradient norm 0
    same_loss: int = 0  # the latest applied steps in a row with the same loss
    last_loss: float = math.nan  # loss (mean over the processes) of the latest applied step
    lr: float = math.nan  # lr of the latest applied step

    @classmethod
    def from_state(cls, state: dict | None) -> _Health:
        saved = (state or {}).get("health") or {}
        return cls(**{k: type(getattr(cls, k))(saved[k]) for k in cls.__dataclass_fields__
                      if k in saved})

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}

    def watch(self, step: int, loss: float, grad_norm: float, applied: bool,
              lr: float) -> str | None:
        """After step ``step`` (``loss``: its total, the same on every process): the warning to
        give when a collapse streak reaches ``COLLAPSE_STEPS`` (once per streak), else None."""
        if not applied:
            return None
        before = max(self.zero_grad, self.same_loss)
        self.zero_grad = self.zero_grad + 1 if grad_norm == 0 else 0
        same = abs(loss - self.last_loss) <= 1e-6 * max(abs(loss), 1e-12)
        self.same_loss = self.same_loss + 1 if same else 1
        self.last_loss, self.lr = loss, lr
        if before < COLLAPSE_STEPS <= max(self.zero_grad, self.same_loss):
            return self._message(step)
        return None

    def _message(self, step: int) -> str:
        if self.zero_grad >= COLLAPSE_STEPS:
            what = f"the gradient norm has been exactly 0 for {self.zero_grad} steps"
        else:
            what = f"the loss has stayed at {self.last_loss:.6g} for {self.same_loss} steps"
        return (f"the run looks collapsed at step {step}: {what}, so the model no longer learns "
                f"(dead outputs); lower train.lr (lr {self.lr:g} at this step) or check the data")

    def summary(self, step: int) -> list[str]:
        """Warnings for the end of a run (after its last step ``step``)."""
        out = []
        if self.skipped:
            out.append(f"{self.skipped} step(s) of this run were skipped for a non-finite loss or "
                       "gradients; see 'skipped' in log.jsonl")
        if max(self.zero_grad, self.same_loss) >= COLLAPSE_STEPS:
            out.append("the final model is likely useless: " + self._message(step))
        return out


class _RunLog:
    """What a run reports: the progress bar, and on rank 0 ``config.yaml``, ``log.jsonl`` and
    TensorBoard (when installed). Resumed (``resumed_from`` a state), the log keeps its records
    up to ``start``."""

    def __init__(self, run_dir: Path, cfg: Config, start: int, total: int,
                 resumed_from: Path | None, is_main: bool, progress: bool):
        self.jsonl = self.tb = None
        if is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, run_dir / "config.yaml")
            self.jsonl = _JsonlLog(run_dir / "log.jsonl",
                                   keep_upto=start if resumed_from is not None else None)
            self.tb = _tensorboard(run_dir, start)
            if resumed_from is not None:
                print(f"gausstr train: resuming {resumed_from} at step {start}/{total}",
                      file=sys.stderr)
        from tqdm import tqdm

        # not a terminal (a log file, a pipe): plain lines at every logged step, no tqdm bar
        self.plain = bool(progress and is_main and not sys.stderr.isatty())
        self.bar = tqdm(total=total, initial=start, desc=f"train {cfg.name}", unit="it",
                        disable=not (progress and is_main) or self.plain, dynamic_ncols=True,
                        file=sys.stderr)
        self.t_last, self.steps_since = time.perf_counter(), 0
        self.name, self.total, self.start, self.t0 = cfg.name, total, start, self.t_last

    def warn(self, message: str) -> None:
        """A warning of the run on the console (rank 0's stderr, above the progress bar)."""
        if self.jsonl is None:
            return
        from tqdm import tqdm

        tqdm.write(f"gausstr train: warning: {message}", file=sys.stderr)

    def step(self, step: int, epoch: int, losses: dict[str, float], grad_norm: float, lr: float,
             record: bool, extra: dict | None = None) -> None:
        """After optimizer step ``step`` (``losses`` of this process). With ``record`` (on all
        ranks at once: the losses are averaged over them) one record goes to the logs, with
        the ``extra`` keys (e.g. ``skipped``, ``warning``)."""
        self.steps_since += 1
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{sum(losses.values()):.4f}", lr=f"{lr:.2e}")
        if not record:
            return
        names = sorted(losses)
        mean = D.all_reduce_mean(torch.tensor([losses[x] for x in names], dtype=torch.float64))
        now = time.perf_counter()
        rec = {"step": step, "epoch": epoch, "lr": lr, "loss": float(mean.sum()),
               **{x: float(v) for x, v in zip(names, mean)}, "grad_norm": grad_norm,
               "it_s": self.steps_since / max(now - self.t_last, 1e-9), "time": time.time(),
               **(extra or {})}
        self.t_last, self.steps_since = now, 0
        if self.plain:
            per = (now - self.t0) / max(step - self.start, 1)
            print(f"train {self.name}: step {step}/{self.total}, loss {rec['loss']:.4f}, "
                  f"lr {lr:.2e}, {per:.2f} s/step, ~{per * (self.total - step):.0f} s left",
                  file=sys.stderr, flush=True)
        if self.jsonl is not None:
            self.jsonl.write(rec)
        if self.tb is not None:
            for key, v in rec.items():
                if key not in ("step", "time", "epoch") and type(v) in (int, float):
                    self.tb.add_scalar(f"train/{key}", v, step)

    def close(self) -> None:
        self.bar.close()
        if self.jsonl is not None:
            self.jsonl.close()
        if self.tb is not None:
            self.tb.close()


def _save_state(run_dir: Path, step: int, model, opt: _Optimiser, plan: _Plan, cfg: Config,
                di: D.DistInfo, health: _Health) -> None:
    """Rank 0 writes the training state after ``step`` (keeping ``train.keep_checkpoints``);
    every rank waits for it."""
    if di.is_main:
        spe = plan.steps_per_epoch
        save_train_state(run_dir, {
            "model": _trainable_state(model), **opt.state_dict(),
            "step": step, "epoch": step // spe, "step_in_epoch": step % spe,
            "steps_per_epoch": spe, "global_batch": plan.global_batch,
            "world_size": di.world_size, "rng": rng_state(), "config": config_to_dict(cfg),
            "health": health.state_dict(),
        }, keep=cfg.train.keep_checkpoints)
    D.barrier()


def _save_final(path: Path, model, cfg: Config, step: int) -> None:
    """The model-only checkpoint (``gausstr.model.checkpoint`` format) with the run's text
    prototypes, written atomically."""
    from ..model.checkpoint import save_checkpoint

    protos, prompts, src = resolve_prototypes(cfg)
    if protos is None:
        warnings.warn("no text prototypes found (vocab.prototypes empty and no prototypes.pt in "
                      "the index); the checkpoint is saved without them", stacklevel=2)
    save_checkpoint(path, model, cfg, prototypes=protos, prompts=prompts,  # atomic itself
                    extra={"step": step, "prototypes_from": src or ""})


def _remove_stale_temp_files(run_dir: Path) -> None:
    """Rank 0, on start: delete what killed writes of this run left (``.step_N.pt.tmpPID``,
    ``.model.pt.tmpPID``, ``.log.jsonl.tmpPID``, ``config.yaml.tmp``; see
    :func:`gausstr.atomic.remove_stale_temp_files`)."""
    gone = (remove_stale_temp_files(run_dir, extra=("config.yaml.tmp",))
            + remove_stale_temp_files(run_dir / "checkpoints"))
    if gone:
        print(f"gausstr train: removed {len(gone)} temporary file(s) of interrupted writes in "
              f"{run_dir} ({', '.join(p.name for p in gone[:3])}{', ...' if len(gone) > 3 else ''})",
              file=sys.stderr)


# ---------------------------------------------------------------------------------------------
# pieces


def lr_factor(step: int, tcfg, steps_per_epoch: int) -> float:
    """Multiplier of ``train.lr`` for optimizer step ``step`` (0-based): linear warm-up from
    ``warmup_ratio`` to 1 over ``warmup_iters`` steps, times 0.1 per epoch milestone in
    ``lr_steps`` already reached (epoch = step // steps_per_epoch)."""
    f = 1.0
    if tcfg.warmup_iters > 0 and step < tcfg.warmup_iters:
        f = tcfg.warmup_ratio + (1.0 - tcfg.warmup_ratio) * step / tcfg.warmup_iters
    epoch = step // max(1, steps_per_epoch)
    return f * 0.1 ** sum(1 for m in tcfg.lr_steps if epoch >= int(m))


class EpochSampler:
    """Batch sampler of one rank for optimizer steps ``[start, stop)`` of ``epoch``.

    The epoch's order is ``randperm(n)`` seeded by ``(seed, epoch)``; step ``s`` uses the
    positions ``[s * G, (s + 1) * G)`` (``G = world * batch_size * accumulate``; the incomplete
    tail is dropped), of which rank ``r`` takes its contiguous share. Yields lists of
    ``(dataset index, load seed)`` keys for :class:`SeededDataset`, ``batch_size`` per list.
    """

    def __init__(self, n: int, epoch: int, seed: int, rank: int, world: int, batch_size: int,
                 accumulate: int, start: int, stop: int):
        self.n, self.epoch, self.seed = n, epoch, seed
        self.rank, self.world, self.bs, self.acc = rank, world, batch_size, accumulate
        self.start, self.stop = start, stop

    def positions(self, step: int, a: int) -> list[int]:
        per_rank = self.bs * self.acc
        base = step * self.world * per_rank + self.rank * per_rank + a * self.bs
        return list(range(base, base + self.bs))

    def __len__(self) -> int:
        return (self.stop - self.start) * self.acc

    def __iter__(self):
        g = torch.Generator().manual_seed(derive_seed(self.seed, 1, self.epoch))
        perm = torch.randperm(self.n, generator=g).tolist()
        for s in range(self.start, self.stop):
            for a in range(self.acc):
                yield [(perm[p], derive_seed(self.seed, 2, self.epoch, p))
                       for p in self.positions(s, a)]


class _JsonlLog:
    def __init__(self, path: Path, keep_upto: int | None):
        self.path = path
        if keep_upto is None:
            lines = []
        else:  # resumed: keep whole records up to the resumed step, drop the rest
            lines = []
            if path.exists():
                for line in path.read_text().splitlines():
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        continue
                    if isinstance(rec, dict) and rec.get("step", 0) <= keep_upto:
                        lines.append(line)
        atomic_write_text(path, "".join(line + "\n" for line in lines))
        self.f = open(path, "a")

    def write(self, rec: dict) -> None:
        self.f.write(json.dumps(rec) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _tensorboard(run_dir: Path, start_step: int):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed
        return None
    try:
        return SummaryWriter(str(run_dir / "tb"), purge_step=start_step or None)
    except Exception as e:  # pragma: no cover
        warnings.warn(f"TensorBoard disabled: {e}", stacklevel=2)
        return None


def _amp_dtype(device: torch.device, enabled: bool):
    if not enabled or device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def _frozen_prefixes(model) -> tuple[str, ...]:
    """Top-level submodules whose parameters are all frozen (the DINOv2 backbone): training
    states leave them out (they are rebuilt from ``model.vit.checkpoint``)."""
    out = []
    for name, child in model.named_children():
        ps = list(child.parameters())
        if ps and not any(p.requires_grad for p in ps):
            out.append(name + ".")
    return tuple(out)


def _trainable_state(model) -> dict:
    frozen = _frozen_prefixes(model)
    return {k: v for k, v in model.state_dict().items() if not (frozen and k.startswith(frozen))}


def _load_trainable(model, sd: dict, path) -> None:
    missing, unexpected = model.load_state_dict(sd, strict=False)
    frozen = _frozen_prefixes(model)
    bad = [k for k in missing if not (frozen and k.startswith(frozen))]
    if bad or unexpected:
        key = (bad or unexpected)[0]
        raise GausstrError(f"cannot resume from {path}: its weights do not fit this model "
                           f"('{key}' {'missing' if bad else 'unexpected'}); another config?")


def cli_train(args) -> int:
    """``gausstr train --config C [--set k=v] [--out RUN_DIR] [--resume [--restart]]
    [--device D]``."""
    path = train(args.cfg, out_dir=args.out, resume=args.resume, device=args.device,
                 restart=getattr(args, "restart", False))
    if D.info().is_main:
        print(f"gausstr train: final checkpoint {path}")
        print(f"  next: gausstr eval --checkpoint {path}")
    return 0
