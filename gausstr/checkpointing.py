"""Training-state checkpoints: atomic writes, newest-valid lookup, RNG state capture.

A training checkpoint (``<run>/checkpoints/step_00000123.pt``) is one ``torch.save`` dict that
``torch.load(weights_only=True)`` can read back: model and optimizer state dicts, the lr
scheduler's state, the step / epoch / position in the epoch, the RNG states of torch (CPU and
CUDA), numpy and python's ``random`` as plain tensors and lists, and the config as a dict.
It is written to a temporary file in the same folder and renamed into place, so a kill at any
moment leaves either the old set of checkpoints or the new one, never a half-written file under
the final name. The model-only checkpoint used for evaluation is
``gausstr.model.checkpoint.save_checkpoint``'s format, not this one.
"""

from __future__ import annotations

import os
import random
import re
import warnings
from pathlib import Path

import numpy as np
import torch

from .errors import GausstrError

__all__ = [
    "FORMAT", "atomic_torch_save", "rng_state", "set_rng_state", "seed_everything", "derive_seed",
    "checkpoint_path", "list_checkpoints", "load_train_state", "newest_valid_checkpoint",
    "prune_checkpoints",
]

FORMAT = "gausstr-train-state-v1"
_NAME = re.compile(r"^step_(\d{8,})\.pt$")


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` via a temporary file in the same folder + rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def derive_seed(*keys: int) -> int:
    """A 63-bit seed that is a fixed function of the integer ``keys`` (e.g. seed, epoch, index)."""
    return int(np.random.SeedSequence([int(k) & 0xFFFFFFFFFFFF for k in keys])
               .generate_state(2, dtype=np.uint32).astype(np.uint64)
               .dot(np.array([1, 1 << 32], dtype=np.uint64)) & ((1 << 63) - 1))


def seed_everything(seed: int) -> None:
    """Seed python ``random``, numpy's global RNG and torch (CPU and all CUDA devices)."""
    random.seed(seed)
    np.random.seed(seed % (1 << 32))
    torch.manual_seed(seed)


def rng_state() -> dict:
    """The RNG states of torch (CPU, CUDA), numpy and python as weights_only-loadable objects."""
    np_state = np.random.get_state()
    py_state = random.getstate()
    out = {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "gauss": float(np_state[4])},
        "python": {"version": py_state[0], "state": list(py_state[1]),
                   "gauss": py_state[2]},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` captured."""
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["gauss"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        cuda = state["cuda"]
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda)


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}.pt"


def list_checkpoints(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """``(step, path)`` of the training checkpoints in ``run_dir``, newest first."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found, reverse=True)


def load_train_state(path: str | os.PathLike) -> dict:
    """Load and check one training checkpoint; raises :class:`GausstrError` when it is
    unreadable (truncated, corrupt) or not a gausstr training state."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated zip, bad pickle, ...
        from .safe_pickle import load_error_reason

        raise GausstrError(f"checkpoint {path} is corrupt or unreadable "
                           f"({type(e).__name__}: {load_error_reason(e)})") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise GausstrError(f"{path} is not a gausstr training checkpoint (expected format "
                           f"{FORMAT}); for model checkpoints use `gausstr eval --checkpoint`")
    for key in ("model", "optimizer", "scheduler", "step", "epoch", "step_in_epoch", "config"):
        if key not in state:
            raise GausstrError(f"training checkpoint {path} lacks '{key}'")
    return state


def newest_valid_checkpoint(run_dir: str | os.PathLike) -> tuple[Path, dict] | None:
    """The newest training checkpoint of ``run_dir`` that loads, and its state; corrupt ones
    are skipped with a warning. ``None`` when there is none."""
    for _, path in list_checkpoints(run_dir):
        try:
            return path, load_train_state(path)
        except GausstrError as e:
            warnings.warn(f"skipping {e}", stacklevel=2)
    return None


def prune_checkpoints(run_dir: str | os.PathLike, keep: int) -> None:
    """Delete all but the ``keep`` newest training checkpoints (``keep <= 0``: keep all)."""
    if keep <= 0:
        return
    for _, path in list_checkpoints(run_dir)[keep:]:
        try:
            path.unlink()
        except FileNotFoundError:
            pass
