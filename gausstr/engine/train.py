"""Self-supervised training: one CPU, one GPU or ``torchrun`` with DDP.

Reproducibility contract: every random draw of step ``s`` is a fixed function of
``(cfg.seed, epoch, position of the frame in the epoch)``. The epoch's frame order is a
permutation seeded by ``(seed, epoch)``; each frame's loading (random crop, ...) is seeded by its
position, and so is the forward pass that consumes it (random reference points, dropout). A run
resumed from any checkpoint therefore takes exactly the steps the uninterrupted run took, and a
global batch gives the same result whether one process or K processes split it (with
``train.forward_batch = 1``: the loss is per frame, averaged over the global batch).

The parts of a run, each in its module: the plan of steps and the frame sampler
(:mod:`.plan`), the resume point (:mod:`.resume`), the optimiser and lr schedule
(:mod:`.optimiser`), the guards against non-finite and collapsed runs (:mod:`.health`), the
logs (:mod:`.run_log`), the checkpoints written (:mod:`.run_checkpoints`) and the run
directory's single owner (:mod:`.run_lock`); this module runs the steps (:func:`train`) and
does the forward and backward passes of each.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import torch

from .. import distributed as D
from ..config import Config
from ..data import build_dataloader, collate, open_dataset
from ..errors import GausstrError
from ..seeding import derive_seed, seed_everything
from .health import (  # noqa: F401
    COLLAPSE_STEPS,
    MAX_BAD_STEPS,
    MAX_BAD_STEPS_FP16,
    Health,
    check_gradients,
)
from .optimiser import Optimiser, clip_gradients, lr_factor, optimiser_step
from .plan import EpochSampler, Plan, check_batch_settings, plan_run
from .resume import RESUME_FIXED, restore, resume_point  # noqa: F401
from .run_checkpoints import (  # noqa: F401
    FINAL_NAME,
    final_checkpoint_path,
    finish_run,
    remove_stale_run_files,
    save_state,
)
from .run_lock import owned_run_dir
from .run_log import RunLog

__all__ = ["train", "cli_train", "lr_factor", "EpochSampler", "final_checkpoint_path"]


# ---------------------------------------------------------------------------------------------
# the run


def train(cfg: Config, out_dir: str | os.PathLike | None = None, resume: bool = False,
          device: str | None = None, *, restart: bool = False, model: torch.nn.Module | None = None,
          criterion=None, dataset=None, collate_fn=None, progress: bool = True,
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

    One run at a time per run directory: rank 0 holds ``out/train.lock`` (:mod:`.run_lock`)
    for the whole run; a second run into it stops with :class:`GausstrError` naming the owner's
    pid before it writes anything, a lock left by a process that no longer runs is taken over.
    A run directory that cannot be written (a file, read-only, a full disk) ends in one
    :class:`GausstrError` naming it.

    Guards (see :func:`.health.check_gradients`, :class:`.health.Health`): a step whose loss
    or gradients are not finite is skipped (no optimizer update), ``MAX_BAD_STEPS`` of them in
    a row stop the run with :class:`GausstrError`; a gradient norm of 0 or an unchanged loss for
    ``COLLAPSE_STEPS`` steps in a row is reported (stderr and the step's ``log.jsonl`` record)
    as a collapsed run. Stale temporary files of killed writes are removed on start.

    ``model`` / ``criterion`` / ``dataset`` / ``collate_fn`` replace ``build_model(cfg)`` /
    ``Criterion(cfg)`` / ``OccDataset(cfg, train_split)`` / ``gausstr.data.collate`` (tests,
    custom data): each step's losses are ``criterion(model(batch), batch)``, a dict of named
    scalars whose sum is minimised.
    Returns the path of the final model checkpoint (``final_checkpoint=False``: no ``model.pt``
    is written and the last training checkpoint's path is returned).
    """
    from .evaluate import absolute_paths

    cfg = absolute_paths(cfg)  # the checkpoint then evaluates from any directory
    out = Path(out_dir) if out_dir is not None else Path("runs") / cfg.name
    tc = cfg.train
    dev = D.resolve_device(device, cfg)
    with D.session(dev) as di:
        check_batch_settings(cfg)
        if restart and not resume:
            raise GausstrError("--restart only applies with --resume (it starts a run directory "
                               "whose checkpoints cannot be read again from step 0)")
        # rank 0 owns `out` from here on, before anything reads or writes there
        with owned_run_dir(out, di):
            labels = None  # (labelled scenes, of how many) with train.labels on
            if dataset is None:
                cfg, dataset, labels = _training_data(cfg)
            collate_fn = collate_fn or collate
            plan = plan_run(cfg, len(dataset), di.world_size)
            state, state_path = resume_point(out, resume, restart, cfg, plan, di.is_main)
            if di.is_main:
                remove_stale_run_files(out)  # the owner's: no live writer's temporaries there

            seed_everything(cfg.seed)
            if model is None:
                from ..model import build_model

                model = build_model(cfg)
            if criterion is None:
                from ..model.criterion import Criterion

                criterion = Criterion(cfg, class_weights=_class_weights(cfg, dataset, labels))
            model.to(dev)
            opt = Optimiser.build(model, tc, plan.steps_per_epoch, dev)
            start = restore(state, state_path, model, opt) if state is not None else 0
            health = Health.from_state(state)
            net = _distributed(model, dev) if di.distributed else model

            log = RunLog(out, cfg, start, plan.total, state_path, di.is_main, progress)
            if labels is not None:
                lc = cfg.train.labels
                log.note(f"labels of {len(labels[0])} of {labels[1]} training scenes "
                         f"(train.labels.scenes: {', '.join(labels[0])})",
                         {"labelled_scenes": labels[0], "training_scenes": labels[1],
                          "fraction": lc.fraction, "subset_seed": lc.subset_seed})
            model.train()
            try:
                step = _run_steps(net, criterion, model, opt, health, log, dataset, collate_fn,
                                  cfg, plan, dev, di, out, start)
                for line in health.summary(step):
                    log.warn(line)
            finally:
                log.close()
            return finish_run(out, step, model, cfg, di, final_checkpoint)


def _training_data(cfg: Config):
    """``(cfg, dataset, labels)``: the training split, which reads Occ3D labels only with
    ``train.labels`` on and then only the labelled scenes' (:func:`.label_subset.label_scenes`,
    written into the returned config's ``train.labels.scenes`` so the run records them);
    ``labels``: ``(labelled scene names, number of training scenes)`` or None."""
    lc = cfg.train.labels
    if not (lc.ce_weight > 0 or lc.lovasz_weight > 0):
        return cfg, open_dataset(cfg, cfg.data.train_split, train=True), None
    from ..config import with_overrides
    from .label_subset import label_scenes

    dataset = open_dataset(cfg, cfg.data.train_split, train=True, labels=False)
    all_scenes = dataset.scene_names()
    scenes = label_scenes(cfg, all_scenes)
    cfg = with_overrides(cfg, ("train.labels.scenes", scenes))
    dataset = open_dataset(cfg, cfg.data.train_split, train=True, labels=scenes)
    return cfg, dataset, (scenes, len(all_scenes))


def _class_weights(cfg: Config, dataset, labels) -> torch.Tensor | None:
    """The label cross-entropy's class weights (``train.labels.class_weighting``), or None."""
    if labels is None or cfg.train.labels.class_weighting == "none":
        return None
    from ..model.label_loss import NUM_LABELS
    from .label_subset import class_weights

    chosen = set(labels[0])
    idx = [i for i, s in enumerate(dataset.samples) if s["scene_name"] in chosen]
    return class_weights(dataset, idx, NUM_LABELS, cfg.train.labels.mask)


def _distributed(model, dev: torch.device):
    """``model`` wrapped in DDP (under ``torchrun``)."""
    from torch.nn.parallel import DistributedDataParallel as DDP

    return DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None)


def _run_steps(net, criterion, model, opt: Optimiser, health: Health, log: RunLog, dataset,
               collate_fn, cfg: Config, plan: Plan, dev: torch.device, di: D.DistInfo,
               out: Path, start: int) -> int:
    """The optimizer steps after step ``start`` up to ``plan.total``: one pass of the loader per
    epoch (a resumed one from its middle), the training state saved every
    ``train.checkpoint_interval`` steps and at each epoch end. Returns the last step."""
    tc = cfg.train
    fb = tc.forward_batch or cfg.data.batch_size
    step = start
    while step < plan.total:  # one pass per epoch (a resumed one from its middle)
        epoch, first = divmod(step, plan.steps_per_epoch)
        stop = min(plan.steps_per_epoch, first + (plan.total - step))
        sampler = EpochSampler(plan.frames, epoch, cfg.seed, di.rank, di.world_size,
                               cfg.data.batch_size, tc.accumulate, first, stop)
        items = iter(build_dataloader(cfg, dataset=dataset, batches=sampler,
                                      collate_fn=list))  # collated per forward pass
        for s in range(first, stop):
            passes = _forward_passes(items, sampler, s, fb, cfg.seed)
            losses = _forward_backward(net, criterion, opt, passes, collate_fn, dev,
                                       plan.per_rank, di.distributed)
            grad_norm = clip_gradients(opt)
            lr = opt.optimizer.param_groups[0]["lr"]
            applied, loss = check_gradients(losses, grad_norm, step + 1, health, opt, di,
                                             log, out)
            optimiser_step(opt, applied)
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
                save_state(out, step, model, opt, plan, cfg, di, health)
        del items
    return step


# ---------------------------------------------------------------------------------------------
# one optimizer step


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


def _forward_backward(net, criterion, opt: Optimiser, passes: list, collate_fn, dev: torch.device,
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
                losses = criterion(net(b), b)
                loss = sum(losses.values())
            w = len(items) / per_rank
            opt.scaler.scale(loss.float() * w).backward()
        for name, v in losses.items():
            sums[name] = sums.get(name, 0.0) + float(v.detach()) * w
    return sums


def cli_train(args) -> int:
    """``gausstr train --config C [--set k=v] [--out RUN_DIR] [--resume [--restart]]
    [--device D]``."""
    path = train(args.cfg, out_dir=args.out, resume=args.resume, device=args.device,
                 restart=getattr(args, "restart", False))
    if D.info().is_main:
        print(f"gausstr train: final checkpoint {path}")
        print(f"  next: gausstr eval --checkpoint {path}")
    return 0
