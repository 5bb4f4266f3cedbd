"""Where a training run continues from: the newest readable training state of its run
directory, checked against this launch (:func:`resume_point`: the same model, optimisation
settings and batch), and loaded back into the model, the optimiser and the RNGs
(:func:`restore`)."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

from ..config import Config, config_from_dict, model_config_diff
from ..errors import GausstrError
from ..seeding import set_rng_state
from .optimiser import Optimiser
from .plan import Plan
from .run_checkpoints import final_checkpoint_path
from .train_state import (
    UNREADABLE_SUFFIX,
    list_checkpoints,
    load_trainable,
    newest_valid_checkpoint,
    set_aside,
)

__all__ = ["RESUME_FIXED", "resume_point", "restore"]


def resume_point(run_dir: Path, resume: bool, restart: bool, cfg: Config, plan: Plan,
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


def _check_resume_compat(cfg: Config, state: dict, path: Path, plan: Plan) -> None:
    try:
        saved = config_from_dict(state["config"], f"checkpoint {path}")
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


def restore(state: dict, path: Path, model, opt: Optimiser) -> int:
    """Load a training state into ``model`` / ``opt`` and the RNGs; returns its step."""
    load_trainable(model, state["model"], path)
    opt.load_state_dict(state)
    if "rng" in state:
        set_rng_state(state["rng"])
    return int(state["step"])
