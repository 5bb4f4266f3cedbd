"""Training states: the engine's resumable checkpoints (written atomically, read back
newest-valid first).

A training checkpoint (``<run>/checkpoints/step_00000123.pt``) is one ``torch.save`` dict that
``torch.load(weights_only=True)`` can read back: model and optimizer state dicts, the lr
scheduler's state, the step / epoch / position in the epoch, the RNG states of torch (CPU and
CUDA), numpy and python's ``random`` as plain tensors and lists, and the config as a dict.
It is written with :func:`gausstr.atomic.atomic_torch_save` (temporary file + rename), so a kill
at any moment leaves either the old set of checkpoints or the new one, never a half-written file
under the final name. RNG states come from :mod:`gausstr.seeding`. The model-only checkpoint
used for evaluation is ``gausstr.model.checkpoint.save_checkpoint``'s format, not this one; the
file names (:func:`checkpoint_path`, :func:`list_checkpoints`) are set in
:mod:`gausstr.model.checkpoint`, which reads these files too. A state holds the trainable
weights only (:func:`trainable_state`, :func:`load_trainable`).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import torch

from ..atomic import atomic_torch_save
from ..errors import GausstrError
from ..model.checkpoint import checkpoint_path, list_checkpoints

__all__ = [
    "FORMAT", "save_train_state", "checkpoint_path", "list_checkpoints", "load_train_state",
    "newest_valid_checkpoint", "prune_checkpoints", "set_aside", "trainable_state",
    "load_trainable",
]

FORMAT = "gausstr-train-state-v1"


def save_train_state(run_dir: str | os.PathLike, state: dict, keep: int = 0) -> Path:
    """Write ``state`` (a dict with ``step`` and the keys :func:`load_train_state` checks; its
    ``format`` is set here) as ``run_dir``'s checkpoint of that step, atomically, then keep only
    the ``keep`` newest (``keep <= 0``: all). Returns its path."""
    path = atomic_torch_save({"format": FORMAT, **state}, checkpoint_path(run_dir, state["step"]))
    prune_checkpoints(run_dir, keep)
    return path


def load_train_state(path: str | os.PathLike) -> dict:
    """Load and check one training checkpoint; raises :class:`GausstrError` when it is
    unreadable (truncated, corrupt) or not a gausstr training state."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, bad pickle, ...
        from ..safe_pickle import load_error_reason

        raise GausstrError(f"checkpoint {path} is corrupt or unreadable "
                           f"({type(e).__name__}: {load_error_reason(e)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise GausstrError(f"{path} is not a gausstr training checkpoint (expected format "
                           f"{FORMAT}); for model checkpoints use `gausstr eval --checkpoint`")
    for key in ("model", "optimizer", "scheduler", "step", "epoch", "step_in_epoch", "config"):
        if key not in state:
            raise GausstrError(f"training checkpoint {path} lacks '{key}'")
    return state


def newest_valid_checkpoint(run_dir: str | os.PathLike,
                            unreadable: list[tuple[Path, str]] | None = None,
                            warn: bool = True) -> tuple[Path, dict] | None:
    """The newest training checkpoint of ``run_dir`` that loads, and its state; corrupt ones
    are skipped, with a warning if ``warn``, and appended to ``unreadable`` as ``(path, why)``
    when it is given. ``None`` when there is none."""
    for _, path in list_checkpoints(run_dir):
        try:
            return path, load_train_state(path)
        except GausstrError as e:
            if warn:
                warnings.warn(f"skipping {e}", stacklevel=2)
            if unreadable is not None:
                unreadable.append((path, str(e)))
    return None


UNREADABLE_SUFFIX = ".unreadable"


def set_aside(path: str | os.PathLike) -> Path:
    """Rename an unreadable checkpoint to ``<name>.unreadable`` (kept for inspection, no longer
    a checkpoint of the run: :func:`list_checkpoints` does not list it). Returns the new path."""
    path = Path(path)
    new = path.with_name(path.name + UNREADABLE_SUFFIX)
    os.replace(path, new)
    return new


def prune_checkpoints(run_dir: str | os.PathLike, keep: int) -> None:
    """Delete all but the ``keep`` newest training checkpoints (``keep <= 0``: keep all)."""
    if keep <= 0:
        return
    for _, path in list_checkpoints(run_dir)[keep:]:
        try:
            path.unlink()
        except FileNotFoundError:
            pass


def _frozen_prefixes(model) -> tuple[str, ...]:
    """Top-level submodules whose parameters are all frozen (the DINOv2 backbone): training
    states leave them out (they are rebuilt from ``model.vit.checkpoint``)."""
    out = []
    for name, child in model.named_children():
        ps = list(child.parameters())
        if ps and not any(p.requires_grad for p in ps):
            out.append(name + ".")
    return tuple(out)


def trainable_state(model) -> dict:
    """``model.state_dict()`` less the frozen submodules (:func:`_frozen_prefixes`): the
    ``model`` entry of a training state."""
    frozen = _frozen_prefixes(model)
    return {k: v for k, v in model.state_dict().items() if not (frozen and k.startswith(frozen))}


def load_trainable(model, sd: dict, path) -> None:
    """Load a training state's ``model`` entry ``sd`` (from ``path``) into ``model``; a key
    missing (outside the frozen submodules) or unexpected raises :class:`GausstrError`."""
    missing, unexpected = model.load_state_dict(sd, strict=False)
    frozen = _frozen_prefixes(model)
    bad = [k for k in missing if not (frozen and k.startswith(frozen))]
    if bad or unexpected:
        key = (bad or unexpected)[0]
        raise GausstrError(f"cannot resume from {path}: its weights do not fit this model "
                           f"('{key}' {'missing' if bad else 'unexpected'}); another config?")
