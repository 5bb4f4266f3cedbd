"""The checkpoints a training run writes into its directory: the training state
(:func:`save_state`, ``checkpoints/step_N.pt``, the newest ``train.keep_checkpoints`` kept) and
the final model-only ``model.pt`` (:func:`final_checkpoint_path`, :func:`save_final`); on start,
the clean-up of what killed writes left (:func:`remove_stale_run_files`)."""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path

from .. import distributed as D
from ..atomic import remove_stale_temp_files
from ..config import Config, config_to_dict
from ..seeding import rng_state
from ..vocab import resolve_prototypes
from .health import Health
from .optimiser import Optimiser
from .plan import Plan
from .train_state import checkpoint_path, save_train_state, trainable_state

__all__ = ["FINAL_NAME", "final_checkpoint_path", "save_state", "save_final", "finish_run",
           "remove_stale_run_files"]

FINAL_NAME = "model.pt"


def final_checkpoint_path(run_dir: str | os.PathLike) -> Path:
    """Where :func:`gausstr.engine.train.train` writes the model-only checkpoint for
    evaluation."""
    return Path(run_dir) / FINAL_NAME


def save_state(run_dir: Path, step: int, model, opt: Optimiser, plan: Plan, cfg: Config,
               di: D.DistInfo, health: Health) -> None:
    """Rank 0 writes the training state after ``step`` (keeping ``train.keep_checkpoints``);
    every rank waits for it."""
    if di.is_main:
        spe = plan.steps_per_epoch
        save_train_state(run_dir, {
            "model": trainable_state(model), **opt.state_dict(),
            "step": step, "epoch": step // spe, "step_in_epoch": step % spe,
            "steps_per_epoch": spe, "global_batch": plan.global_batch,
            "world_size": di.world_size, "rng": rng_state(), "config": config_to_dict(cfg),
            "health": health.state_dict(),
        }, keep=cfg.train.keep_checkpoints)
    D.barrier()


def save_final(path: Path, model, cfg: Config, step: int) -> None:
    """The model-only checkpoint (``gausstr.model.checkpoint`` format) with the run's text
    prototypes, written atomically."""
    from ..model.checkpoint import save_checkpoint

    protos, prompts, src = resolve_prototypes(cfg)
    if protos is None:
        warnings.warn("no text prototypes found (vocab.prototypes empty and no prototypes.pt in "
                      "the index); the checkpoint is saved without them", stacklevel=2)
    save_checkpoint(path, model, cfg, prototypes=protos, prompts=prompts,  # atomic itself
                    extra={"step": step, "prototypes_from": src or ""})


def finish_run(run_dir: Path, step: int, model, cfg: Config, di: D.DistInfo,
               final_checkpoint: bool = True) -> Path:
    """The path :func:`gausstr.engine.train.train` returns after its last step ``step``: with
    ``final_checkpoint``, the final ``model.pt`` (rank 0 writes it, every rank waits), else the
    last training state's."""
    if not final_checkpoint:
        return checkpoint_path(run_dir, step)
    final = final_checkpoint_path(run_dir)
    if di.is_main:
        save_final(final, model, cfg, step)
    D.barrier()
    return final


def remove_stale_run_files(run_dir: Path) -> None:
    """Rank 0, on start: delete what killed writes of this run left (``.step_N.pt.tmpPID``,
    ``.model.pt.tmpPID``, ``.log.jsonl.tmpPID``, ``config.yaml.tmp``, ``.train.lock.tmpPID``;
    see :func:`gausstr.atomic.remove_stale_temp_files`). Call it only while holding the run
    directory's lock (:mod:`.run_lock`): no other run writes there then, so the pid-less
    ``config.yaml.tmp`` is stale too, and a live writer's ``.tmpPID`` is kept all the same."""
    gone = (remove_stale_temp_files(run_dir, extra=("config.yaml.tmp",))
            + remove_stale_temp_files(run_dir / "checkpoints"))
    if gone:
        print(f"gausstr train: removed {len(gone)} temporary file(s) of interrupted writes in "
              f"{run_dir} ({', '.join(p.name for p in gone[:3])}{', ...' if len(gone) > 3 else ''})",
              file=sys.stderr)
