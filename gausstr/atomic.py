"""Atomic file writes: a temporary file in the same folder, then a rename, so that a kill at any
moment leaves the old file or the new one under the final name, never a half-written one.

Every file gausstr writes goes through :func:`atomic_write` (or :func:`atomic_torch_save`,
:func:`atomic_write_text` built on it). The temporary file is ``.<name>.tmp<pid>`` beside the
target: hidden, and recognisable as a leftover of a killed process by :func:`temp_name`.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_write", "atomic_write_text", "atomic_torch_save", "temp_name"]


def temp_name(path: str | os.PathLike, pid: int | None = None) -> Path:
    """The temporary file :func:`atomic_write` uses for ``path`` in process ``pid``
    (default: this one): ``<folder>/.<name>.tmp<pid>``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{os.getpid() if pid is None else pid}")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", fsync: bool = False,
                 encoding: str | None = None) -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on a clean exit of the ``with``
    block it replaces ``path`` (the folder is made if needed), on an exception it is removed
    and ``path`` is left as it was.

    Args:
        path: the final file.
        mode: ``"wb"`` (bytes) or ``"w"`` (text, ``encoding`` default UTF-8).
        fsync: flush the data to disk before the rename (checkpoints: survive a power cut).
    Yields:
        the open file object (pass it to ``np.save``, ``torch.save``, ``fig.savefig(f,
        format="png")``, ...; writers given a file object do not add suffixes to the name).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        kw = {"encoding": encoding or "utf-8"} if mode == "w" else {}
        with open(tmp, mode, **kw) as f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically. Returns the path."""
    with atomic_write(path, "w") as f:
        f.write(text)
    return Path(path)


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` atomically, flushed to disk. Returns the path."""
    import torch

    with atomic_write(path, "wb", fsync=True) as f:
        torch.save(obj, f)
    return Path(path)
