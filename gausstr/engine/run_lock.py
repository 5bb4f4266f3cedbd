"""One owner per run directory: a training run takes ``<run dir>/train.lock`` before it writes
anything there and gives it back on every way out (:func:`owned_run_dir`); a failure to write
into the directory (a file in its place, no permission, a full disk) ends in one line naming it.

The lock file is created with ``O_CREAT | O_EXCL`` (atomic: of two runs that start at once, one
creates it, the other finds it) and holds its owner's pid, host and start time as JSON. A second
run finds it and stops with one line naming the directory and the owner; a lock whose owner no
longer runs (same host, ``os.kill(pid, 0)`` finds no process) is stale and taken over with a
note on stderr. A lock of another host cannot be checked and is refused (the message says which
file to delete if that run is gone). Under ``torchrun`` only rank 0 writes files, so rank 0
alone takes the lock, and every rank learns whether it did (the others stop with it).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import torch

from .. import distributed as D
from ..atomic import temp_path
from ..errors import GausstrError

__all__ = ["LOCK_NAME", "RunLock", "owned_run_dir", "write_errors"]

LOCK_NAME = "train.lock"

# lock files this process holds (resolved paths): a lock naming this pid that is not among them
# was left by an earlier process that had the same pid (a restarted container)
_HELD: set[str] = set()

# a lock file is written right after it is created; an empty or partial one is re-read for this
# long before it counts as left by a writer killed in between
_READ_WAIT_S = 1.0


def lock_path(run_dir: str | os.PathLike) -> Path:
    return Path(run_dir) / LOCK_NAME


class RunLock:
    """The lock of one run directory, held by this process between :meth:`acquire` and
    :meth:`release` (also a context manager)."""

    def __init__(self, run_dir: str | os.PathLike):
        self.run_dir = Path(run_dir)
        self.path = lock_path(run_dir)
        self.text: str | None = None  # what this process wrote into the lock file
        self.made: list[Path] = []  # the folders acquire created (removed again when empty)
        self.key = str(self.path.resolve())  # its entry in _HELD

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def acquire(self) -> RunLock:
        """Make the run directory if needed and take its lock; raises :class:`GausstrError`
        when a live run holds it or the directory cannot be written."""
        try:
            with write_errors(self.run_dir):
                self.made = _make_dirs(self.run_dir)
                for _ in range(5):  # a lost race for a stale lock: look again
                    if self._create():
                        _HELD.add(self.key)
                        return self
                    self._take_over_if_stale()
        except BaseException:
            self._remove_made()
            raise
        self._remove_made()
        raise GausstrError(f"could not take the lock {self.path}: other runs keep taking it; "
                           "start one training run per --out")

    def _take_over_if_stale(self) -> None:
        """Refuse the directory to this run when the lock's owner runs, else remove the lock."""
        seen, owner = _read_owner(self.path)
        if seen is None:
            return  # gone meanwhile (its owner ended)
        refusal = _refusal(self.run_dir, self.path, owner)
        if refusal:
            raise GausstrError(refusal)
        if _take_over(self.path, seen):
            print(f"gausstr train: taking over {self.run_dir}: its lock {LOCK_NAME} was left by "
                  f"{_describe(owner)}, which no longer runs", file=sys.stderr)

    def _create(self) -> bool:
        """Create the lock file with this process as owner; False when one exists."""
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        text = json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                           "started": time.strftime("%Y-%m-%d %H:%M:%S"),
                           "argv": sys.argv[:8]})
        data = text.encode()
        try:
            while data:  # a reader finding it partial meanwhile reads again (_read_owner)
                data = data[os.write(fd, data):]
        except BaseException:
            os.close(fd)
            self.path.unlink(missing_ok=True)
            raise
        os.close(fd)
        self.text = text
        return True

    def release(self) -> None:
        """Delete the lock file if it is still this process's, and the folders :meth:`acquire`
        made if they are empty."""
        if self.text is None:
            return
        _HELD.discard(self.key)
        try:
            if self.path.read_text() == self.text:
                self.path.unlink()
        except FileNotFoundError:
            pass
        except OSError as e:
            print(f"gausstr train: note: could not remove the lock {self.path} ({e}); the next "
                  "run into this directory takes it over", file=sys.stderr)
        self.text = None
        self._remove_made()

    def _remove_made(self) -> None:
        for d in reversed(self.made):  # deepest first
            try:
                d.rmdir()
            except OSError:  # not empty (the run wrote into it) or gone
                break
        self.made = []


def _make_dirs(run_dir: Path) -> list[Path]:
    """``run_dir`` and its missing parents made; returns those created, outermost first."""
    if run_dir.exists() and not run_dir.is_dir():
        raise GausstrError(f"--out {run_dir} is a file, not a folder; a run directory must be a "
                           "folder: choose another --out (or move the file away)")
    missing = [p for p in (run_dir, *run_dir.parents) if not p.exists()][::-1]
    for p in missing:
        if p.parent.exists() and not p.parent.is_dir():
            raise GausstrError(f"cannot make the run directory {run_dir}: {p.parent} is a file, "
                               "not a folder; choose another --out")
    run_dir.mkdir(parents=True, exist_ok=True)
    return missing


def _read_owner(path: Path) -> tuple[str | None, dict]:
    """``(text, owner)`` of a lock file; ``(None, {})`` when it is gone, ``(text, {})`` when it
    stays unreadable (its writer killed between creating and writing it)."""
    deadline = time.monotonic() + _READ_WAIT_S
    while True:
        try:
            text = path.read_text()
        except FileNotFoundError:
            return None, {}
        try:
            owner = json.loads(text)
            if isinstance(owner, dict) and isinstance(owner.get("pid"), int):
                return text, owner
        except ValueError:
            pass
        if time.monotonic() > deadline:
            return text, {}
        time.sleep(0.05)


def _describe(owner: dict) -> str:
    if not owner:
        return "a run killed while it took the lock (the file is empty or unreadable)"
    return f"pid {owner['pid']} on {owner.get('host', '?')} (started {owner.get('started', '?')})"


def _refusal(run_dir: Path, path: Path, owner: dict) -> str | None:
    """The message refusing ``run_dir`` to this run, or None when its lock is stale."""
    if not owner:
        return None
    pid, host = owner["pid"], owner.get("host")
    if host != socket.gethostname():
        return (f"run directory {run_dir} is locked by {_describe(owner)}, another machine, "
                f"whose run cannot be checked from here; wait for it to finish or choose another "
                f"--out (if that run is gone, delete {path})")
    if _alive(pid, path):
        return (f"run directory {run_dir} is in use by another training run, {_describe(owner)}; "
                f"wait for it to finish, or train into another --out (if pid {pid} is no "
                f"training run, delete {path})")
    return None


def _alive(pid: int, path: Path) -> bool:
    if pid == os.getpid():
        return str(path.resolve()) in _HELD  # another train() of this process holds it
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, another user's (or cannot tell): count it as running
        return True
    return True


def _take_over(path: Path, seen: str) -> bool:
    """Remove the stale lock file whose text was ``seen``; False when another run took it over
    first (the lock found then is theirs, and is put back)."""
    private = temp_path(path)  # .train.lock.tmp<pid>: a kill here leaves a file a run removes
    try:
        os.rename(path, private)  # atomic: of two runs taking it over, one moves it
    except FileNotFoundError:
        return False
    if private.read_text() == seen:
        private.unlink()
        return True
    # between the look and the move another run took it over and made a new lock: give it back
    with contextlib.suppress(FileExistsError):
        os.link(private, path)
    private.unlink()
    return False


# errors of writing into the run directory: the folder's permissions, a read-only or full disk
_NO_SPACE = (errno.ENOSPC, errno.EDQUOT)
_NOT_WRITABLE = (errno.EACCES, errno.EPERM, errno.EROFS)


@contextlib.contextmanager
def write_errors(run_dir: Path) -> Iterator[None]:
    """Turn an :class:`OSError` of writing into ``run_dir`` (read-only, no permission, a file
    in the way, a full disk) into one :class:`GausstrError` naming the folder and the fix."""
    try:
        yield
    except OSError as e:
        msg = _write_error_message(run_dir, e)
        if msg is None:
            raise
        raise GausstrError(msg) from None


def _write_error_message(run_dir: Path, e: OSError) -> str | None:
    name = Path(e.filename) if e.filename else None
    inside = name is not None and (name == run_dir or run_dir in name.parents
                                   or name in run_dir.parents)
    what = f" ({name})" if inside and name != run_dir else ""
    if e.errno in _NO_SPACE and (inside or name is None):
        return (f"no space left on the device of run directory {run_dir}{what}: "
                f"{e.strerror}; free some space and continue with --resume (the checkpoints "
                "written so far are kept), or choose another --out")
    if e.errno in _NOT_WRITABLE and inside:
        return (f"cannot write into run directory {run_dir}{what}: {e.strerror}; make it "
                "writable or choose another --out")
    if e.errno in (errno.EEXIST, errno.ENOTDIR) and inside:
        return (f"cannot make the run directory {run_dir}: {e.strerror} ({e.filename}); "
                "choose another --out")
    return None


@contextlib.contextmanager
def owned_run_dir(run_dir: Path, di: D.DistInfo) -> Iterator[None]:
    """The block runs with rank 0 holding ``run_dir``'s lock (released on every way out:
    normal end, error, ``KeyboardInterrupt``), and with write failures into it turned into one
    line (:func:`write_errors`). Every rank learns whether rank 0 got the lock: the others stop
    with it instead of waiting for a rank 0 that has gone."""
    lock, failure = None, None
    if di.is_main:
        try:
            lock = RunLock(run_dir).acquire()
        except Exception as e:  # noqa: BLE001 -- re-raised below, after the other ranks know
            failure = e
    if di.distributed:
        failed = int(D.all_reduce_sum(torch.tensor([int(failure is not None)]))[0])
        if failed and failure is None:
            if lock is not None:
                lock.release()
            raise GausstrError(f"rank 0 could not take the run directory {run_dir} (see its "
                               "message)")
    if failure is not None:
        raise failure
    try:
        with write_errors(run_dir):
            yield
    finally:
        if lock is not None:
            lock.release()
