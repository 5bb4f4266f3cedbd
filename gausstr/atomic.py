"""Atomic file writes: a temporary file in the same folder, then a rename, so that a kill at any
moment leaves the old file or the new one under the final name, never a half-written one.

A temporary file is named ``.<final name>.tmp<pid of the writer>``. A kill between the write and
the rename leaves it behind; :func:`remove_stale_temp_files` deletes those whose writer is gone
(a run does so on start).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch

__all__ = ["atomic_torch_save", "temp_path", "remove_stale_temp_files"]

# ``.<name>.tmp<pid>`` and the older ``.<stem>.tmp<pid><suffix>`` (e.g. ``.model.tmp12.pt``,
# written through atomic_torch_save as ``..model.tmp12.pt.tmp12``)
_TEMP = re.compile(r"^\.(?P<base>.+)\.tmp(?P<pid>\d+)(?:\.[A-Za-z0-9]+)?$")


def temp_path(path: str | os.PathLike) -> Path:
    """The temporary name this process writes ``path`` under: ``.<name>.tmp<pid>`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{os.getpid()}")


def atomic_torch_save(obj, path: str | os.PathLike) -> Path:
    """``torch.save(obj)`` to ``path`` via a temporary file in the same folder + rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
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


def _writer_alive(pid: int) -> bool:
    """Whether process ``pid`` (another one than this) still runs on this machine."""
    if pid <= 0 or pid == os.getpid():
        return False  # this process has not written it: left by an earlier one with our pid
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True  # exists (another user's) or cannot tell: leave it
    return True


def remove_stale_temp_files(folder: str | os.PathLike, extra: tuple[str, ...] = ()) -> list[Path]:
    """Delete the temporary files of killed writes in ``folder`` (not recursive): names
    ``.<name>.tmp<pid>`` whose process ``pid`` no longer runs (or is this process, which has
    not written them), and the names in ``extra`` (temporary files without a pid, e.g.
    ``config.yaml.tmp``). A file whose writer still runs is left alone; so is one whose pid a
    new, unrelated process has taken (rare; removed on a later start). Returns the deleted
    paths."""
    d = Path(folder)
    if not d.is_dir():
        return []
    removed = []
    for p in sorted(d.iterdir()):
        m = _TEMP.match(p.name)
        stale = p.name in extra or (m is not None and not _writer_alive(int(m.group("pid"))))
        if stale and p.is_file():
            try:
                p.unlink()
            except FileNotFoundError:  # its writer renamed or removed it just now
                continue
            removed.append(p)
    return removed
