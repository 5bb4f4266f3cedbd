"""Atomic file writes: a temporary file in the same folder, then a rename, so that a kill at any
moment leaves the old file or the new one under the final name, never a half-written one.

Every file gausstr writes goes through :func:`atomic_write` (or :func:`atomic_write_text` /
:func:`atomic_torch_save`, built on it). The temporary file is ``.<final name>.tmp<pid of the
writer>`` beside the target (:func:`temp_path`). A kill between the write and the rename leaves
it behind; :func:`remove_stale_temp_files` deletes those whose writer is gone (a training run,
``gausstr synth`` and ``gausstr prepare`` do so on start; a temporary file of a writer that
still runs is left alone).
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_write", "atomic_write_text", "atomic_torch_save", "temp_path",
           "remove_stale_temp_files", "writer_alive", "temp_file_writer"]

# ``.<name>.tmp<pid>`` and the older ``.<stem>.tmp<pid><suffix>`` (e.g. ``.model.tmp12.pt``,
# written through atomic_torch_save as ``..model.tmp12.pt.tmp12``)
_TEMP = re.compile(r"^\.(?P<base>.+)\.tmp(?P<pid>\d+)(?:\.[A-Za-z0-9]+)?$")


def temp_path(path: str | os.PathLike, pid: int | None = None) -> Path:
    """The temporary name process ``pid`` (default: this one) writes ``path`` under:
    ``.<name>.tmp<pid>`` beside it."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp{os.getpid() if pid is None else pid}")


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, mode: str = "wb", fsync: bool = False,
                 encoding: str | None = None, unique: bool = False) -> Iterator[IO]:
    """Open a temporary file beside ``path`` for writing; on a clean exit of the ``with``
    block it replaces ``path`` (the folder is made if needed), on an exception it is removed
    and ``path`` is left as it was.

    Args:
        path: the final file.
        mode: ``"wb"`` (bytes) or ``"w"`` (text, ``encoding`` default UTF-8).
        fsync: flush the data to disk before the rename (checkpoints: survive a power cut).
        unique: a random suffix on the temporary name, for several threads of one process
            that may write the same file (pictures).
    Yields:
        the open file object (pass it to ``np.save``, ``torch.save``, ``fig.savefig(f,
        format="png")``, ...; writers given a file object do not add suffixes to the name).
    """
    if mode not in ("wb", "w"):
        raise ValueError(f"atomic_write mode must be 'wb' or 'w', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    if unique:
        import uuid

        tmp = tmp.with_name(f"{tmp.name}.{uuid.uuid4().hex[:8]}")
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


def writer_alive(pid: int) -> bool:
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


_writer_alive = writer_alive  # the older private name


def temp_file_writer(name: str) -> tuple[str, int] | None:
    """``(final name, pid of the writer)`` of a temporary file name ``.<name>.tmp<pid>`` (as
    :func:`temp_path` / :func:`atomic_write` make them), None for any other name."""
    m = _TEMP.match(name)
    return (m.group("base"), int(m.group("pid"))) if m else None


def remove_stale_temp_files(folder: str | os.PathLike, extra: tuple[str, ...] = (),
                            recursive: bool = False,
                            names: Collection[str] | None = None) -> list[Path]:
    """Delete the temporary files of killed writes in ``folder``: names ``.<name>.tmp<pid>``
    whose process ``pid`` no longer runs (or is this process, which has not written them),
    and the names in ``extra`` (temporary files without a pid, e.g. ``config.yaml.tmp``). A
    file whose writer still runs is left alone; so is one whose pid a new, unrelated process
    has taken (rare; removed on a later start).

    Args:
        recursive: also in the sub-folders (not in hidden ones, ``.name``: another writer's
            staging folder).
        names: only the temporary files of these final names (e.g. the outputs of this shard
            of a job whose other shards may run on other machines, where the pid says
            nothing).
    Returns:
        the deleted paths."""
    d = Path(folder)
    if not d.is_dir():
        return []
    removed = []
    for p in sorted(d.iterdir()):
        if recursive and not p.name.startswith(".") and p.is_dir() and not p.is_symlink():
            removed += remove_stale_temp_files(p, extra, recursive, names)
            continue
        w = temp_file_writer(p.name)
        stale = p.name in extra or (w is not None and (names is None or w[0] in names)
                                    and not writer_alive(w[1]))
        if stale and p.is_file():
            try:
                p.unlink()
            except FileNotFoundError:  # its writer renamed or removed it just now
                continue
            removed.append(p)
    return removed
