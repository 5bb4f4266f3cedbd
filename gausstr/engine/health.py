"""The guards of a training run: a step whose loss or gradients are not finite is skipped,
too many in a row stop the run (:func:`check_gradients`); a run whose gradient norm is 0, or
whose loss stays the same, for ``COLLAPSE_STEPS`` steps in a row is reported as collapsed
(:class:`Health`, saved in the training state)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from .. import distributed as D
from ..errors import GausstrError
from .optimiser import Optimiser
from .run_log import RunLog
from .train_state import list_checkpoints

__all__ = ["MAX_BAD_STEPS", "MAX_BAD_STEPS_FP16", "COLLAPSE_STEPS", "check_gradients", "Health"]


MAX_BAD_STEPS = 5  # steps in a row with a non-finite loss or gradient stop the run
# under float16 the loss scaler's own overflow skips come first (it halves its scale, from
# 2**16, at each), so more are allowed
MAX_BAD_STEPS_FP16 = 24
COLLAPSE_STEPS = 10  # steps in a row with gradient norm 0 / an unchanged loss: reported


def check_gradients(losses: dict[str, float], grad_norm: float, step: int, health: Health,
                    opt: Optimiser, di: D.DistInfo, log: RunLog, run_dir: Path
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


@dataclass
class Health:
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
    def from_state(cls, state: dict | None) -> Health:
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
