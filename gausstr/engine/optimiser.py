"""The optimiser of a training run: AdamW over the trainable parameters, the lr schedule
(:func:`lr_factor` per step), mixed precision (the autocast dtype and the float16 loss scaler),
gradient clipping and the step itself (applied or skipped; the schedule advances either way)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch

from ..errors import GausstrError

__all__ = ["lr_factor", "Optimiser", "clip_gradients", "optimiser_step", "amp_dtype"]


def lr_factor(step: int, tcfg, steps_per_epoch: int) -> float:
    """Multiplier of ``train.lr`` for optimizer step ``step`` (0-based): linear warm-up from
    ``warmup_ratio`` to 1 over ``warmup_iters`` steps, times 0.1 per epoch milestone in
    ``lr_steps`` already reached (epoch = step // steps_per_epoch)."""
    f = 1.0
    if tcfg.warmup_iters > 0 and step < tcfg.warmup_iters:
        f = tcfg.warmup_ratio + (1.0 - tcfg.warmup_ratio) * step / tcfg.warmup_iters
    epoch = step // max(1, steps_per_epoch)
    return f * 0.1 ** sum(1 for m in tcfg.lr_steps if epoch >= int(m))


def amp_dtype(device: torch.device, amp: bool | str) -> torch.dtype | None:
    """The autocast dtype of ``train.amp`` on ``device`` (None: full precision): ``True`` on
    CUDA bfloat16 where the GPU supports it, else float16, and off on other devices;
    ``"bfloat16"`` / ``"float16"`` on any device (the CPU included: the same code path)."""
    if amp is False:
        return None
    if amp in ("bfloat16", "float16"):
        return getattr(torch, amp)
    if device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def _loss_scaler(device: torch.device, dtype: torch.dtype | None) -> torch.amp.GradScaler:
    """The float16 loss scaler on ``device`` (disabled for other dtypes)."""
    try:
        return torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    except Exception as e:  # noqa: BLE001 - a torch without a loss scaler for this device
        raise GausstrError(f"train.amp=float16 on {device.type}: this torch has no float16 "
                           f"loss scaler there ({e}); use train.amp=bfloat16 (no scaler "
                           "needed) or false") from None


@dataclass
class Optimiser:
    """AdamW over the trainable parameters, its lr schedule (:func:`lr_factor` per step) and
    the mixed-precision loss scaler (active for float16 only)."""

    params: list
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    scaler: torch.amp.GradScaler
    amp_dtype: torch.dtype | None  # autocast dtype; None: full precision
    grad_clip: float  # max gradient norm; <= 0: no clipping

    @classmethod
    def build(cls, model, tc, steps_per_epoch: int, dev: torch.device) -> Optimiser:
        params = [p for p in model.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, tc, steps_per_epoch))
        dtype = amp_dtype(dev, tc.amp)
        return cls(params, opt, sched, _loss_scaler(dev, dtype), dtype, tc.grad_clip)

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                "scaler": self.scaler.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])


def clip_gradients(opt: Optimiser) -> float:
    """Unscale (float16) and clip the gradients to ``train.grad_clip``; returns their norm
    before clipping (``inf`` / ``nan`` when some gradient is not finite)."""
    opt.scaler.unscale_(opt.optimizer)
    norm = torch.nn.utils.clip_grad_norm_(
        opt.params, opt.grad_clip if opt.grad_clip > 0 else float("inf"))
    return float(norm)


def optimiser_step(opt: Optimiser, apply: bool) -> None:
    """Apply the step's gradients (``apply``) or skip them; the loss scaler and the lr schedule
    advance either way (lr stays a function of the step)."""
    if apply:
        opt.scaler.step(opt.optimizer)
    opt.scaler.update()
    with warnings.catch_warnings():  # "lr_scheduler.step() before optimizer.step()"
        warnings.simplefilter("ignore", UserWarning)
        opt.scheduler.step()
