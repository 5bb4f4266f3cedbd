"""Atomic file writes: a temporary file in the same folder, then a rename, so that a kill at any
moment leaves the old file or the new one under the final name, never a half-written one."""

from __future__ import annotations

import os
from pathlib import Path

import torch

__all__ = ["atomic_torch_save"]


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
