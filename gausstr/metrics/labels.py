"""The inputs both metrics take: checking and converting Occ3D label grids."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..classes import NUM_CLASSES
from ..errors import GausstrError

__all__ = ["to_tensor", "label_pair", "check_label_range"]


def to_tensor(x: Any, name: str, who: str = "metric", cpu: bool = True) -> torch.Tensor:
    """``x`` (numpy array or tensor, any shape) as a detached tensor (moved to the CPU when
    ``cpu``); a :class:`GausstrError` starting with ``who`` and naming ``name`` otherwise."""
    if isinstance(x, torch.Tensor):
        return x.detach().cpu() if cpu else x.detach()
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    raise GausstrError(f"{who}: '{name}' must be a numpy array or a torch tensor, "
                       f"got {type(x).__name__}")


def label_pair(pred, gt, who: str = "metric", cpu: bool = True
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Check and convert a prediction / ground-truth pair of Occ3D label grids.

    Args:
        pred, gt: integer class ids 0..17, ``[B, X, Y, Z]`` or ``[X, Y, Z]``, numpy or torch.
        who: the name errors start with; cpu: move tensors to the CPU.
    Returns:
        ``(pred, gt)`` as tensors of the same shape; a :class:`GausstrError` otherwise.
    """
    p = to_tensor(pred, "pred", who, cpu)
    g = to_tensor(gt, "gt", who, cpu)
    if p.shape != g.shape:
        raise GausstrError(f"{who}: prediction shape {list(p.shape)} differs from ground "
                           f"truth shape {list(g.shape)}")
    if p.dim() not in (3, 4):
        raise GausstrError(f"{who}: labels must be [B, X, Y, Z] or [X, Y, Z], got "
                           f"{list(p.shape)}")
    if p.is_floating_point() or g.is_floating_point() or p.dtype == torch.bool:
        raise GausstrError(f"{who}: labels must be integer class ids 0..17 (got "
                           f"{p.dtype} / {g.dtype}); take the argmax first")
    return p, g


def check_label_range(pred: torch.Tensor, gt: torch.Tensor, who: str = "metric") -> None:
    """A :class:`GausstrError` unless every label of the (non-empty) ``pred`` and ``gt`` lies in
    ``0..17``."""
    lo = min(int(pred.min()), int(gt.min()))
    hi = max(int(pred.max()), int(gt.max()))
    if lo < 0 or hi >= NUM_CLASSES:
        raise GausstrError(f"{who}: labels must lie in 0..{NUM_CLASSES - 1}, found values in "
                           f"[{lo}, {hi}]")
