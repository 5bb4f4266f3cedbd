"""Reading one data file safely: the one place the dataset opens its images, maps and labels.

* :func:`file_problem` says what a path is when it is not a regular file -- missing, a broken
  symlink, a symlink loop, a directory, a FIFO / device / socket, unreadable -- from
  ``os.stat`` / ``os.lstat`` alone (no open: opening a FIFO blocks, ``/dev/zero`` never ends,
  opening a device can act on it);
* :func:`open_regular` opens a regular file only (``O_NONBLOCK``, then ``fstat`` on the open
  descriptor, so a path swapped for a FIFO after the check cannot block the loader);
* :func:`load_array` reads one numeric ``.npy`` array (``allow_pickle=False``);
* :func:`read_image` opens an image from its bytes and :func:`to_rgb` converts it to 8-bit
  RGB: 16-bit images (PIL modes ``I;16*``, a 16-bit PNG read as ``I``) are scaled
  ``value / 65535`` (to 8 bits: ``round(value / 257)``) with one ``note:`` line on stderr per
  process; 32-bit integer / float images (modes ``I`` / ``F`` outside PNG), whose range is
  unknown, are refused.

Every failure is a :class:`gausstr.errors.GausstrError` that names the file and the fix.
"""

from __future__ import annotations

import errno
import io
import os
import stat
import sys
import zipfile
import zlib
from pathlib import Path

import numpy as np

from ..errors import GausstrError

__all__ = ["file_problem", "something_there", "check_file", "open_regular", "load_array",
           "read_image", "to_rgb", "note_once", "READ_ERRORS"]

READ_ERRORS = (ValueError, OSError, EOFError, zipfile.BadZipFile, zlib.error)
_NOTED: set[str] = set()  # notes already printed in this process


def note_once(key: str, text: str) -> None:
    """Print ``note: text`` on stderr the first time ``key`` is noted in this process."""
    if key in _NOTED:
        return
    _NOTED.add(key)
    print(f"note: {text}", file=sys.stderr)


def _kind_of(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "is a directory, not a file"
    what = ("a FIFO (named pipe)" if stat.S_ISFIFO(mode) else
            "a character device" if stat.S_ISCHR(mode) else
            "a block device" if stat.S_ISBLK(mode) else
            "a socket" if stat.S_ISSOCK(mode) else "a special file")
    return f"is not a regular file ({what})"


def file_problem(path) -> str | None:
    """None when ``path`` is (or links to) a regular file; else what it is, as a phrase that
    follows the path: ``"is missing"``, ``"is a broken symlink (to X)"``, ``"is a symlink loop"``,
    ``"is a directory, not a file"``, ``"is not a regular file (a FIFO (named pipe))"``, ...
    Never opens the path."""
    try:
        st = os.stat(path)
    except OSError as e:
        if e.errno == errno.ELOOP:
            return "is a symlink loop (its links lead back to themselves)"
        if e.errno == errno.ENOENT:
            try:
                if stat.S_ISLNK(os.lstat(path).st_mode):
                    return f"is a broken symlink (to {os.readlink(path)}, which does not exist)"
            except OSError:
                pass
            return "is missing"
        if e.errno == errno.ENOTDIR:
            return "is missing (a folder on its path is a file)"
        if e.errno == errno.EACCES:
            return "cannot be accessed (permission denied on its folder)"
        return f"cannot be examined ({e.strerror or e})"
    if stat.S_ISREG(st.st_mode):
        return None
    return _kind_of(st.st_mode)


def something_there(path) -> bool:
    """True when ``path`` names anything at all (a file, a folder, a dangling symlink, ...)."""
    try:
        os.lstat(path)
    except OSError as e:
        return e.errno not in (errno.ENOENT, errno.ENOTDIR)
    return True


def check_file(path, kind: str, hint: str) -> None:
    """GausstrError ``"<kind> file <path> <what it is>; <hint>"`` unless ``path`` is a regular
    file."""
    problem = file_problem(path)
    if problem is not None:
        raise GausstrError(f"{kind} file {path} {problem}; {hint}")


def open_regular(path, kind: str, hint: str):
    """``path`` opened for binary reading (a file object), a regular file only: checked with
    :func:`check_file` first, then opened non-blocking and checked again on the descriptor."""
    check_file(path, kind, hint)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as e:
        if e.errno == errno.EACCES:
            raise GausstrError(f"{kind} file {path} cannot be read (permission denied); "
                               f"{hint}") from None
        problem = file_problem(path) or f"cannot be opened ({e.strerror or e})"
        raise GausstrError(f"{kind} file {path} {problem}; {hint}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):  # swapped after the check
        os.close(fd)
        raise GausstrError(f"{kind} file {path} {_kind_of(mode)}; {hint}")
    return os.fdopen(fd, "rb")


def why_unreadable(e: Exception) -> str:
    """A short reason for a failed ``np.load``."""
    text = str(e)
    if "Object arrays" in text:
        return ("it holds Python objects (a pickled object array), not plain numbers; refused: "
                "unpickling can run code")
    if "pickle" in text:
        return "it is no .npy / .npz file (no numpy header)"
    first = text.splitlines()[0][:120] if text else "unreadable"
    return f"corrupt or truncated ({type(e).__name__}: {first})"


def load_array(path: Path, kind: str, fix: str) -> np.ndarray:
    """A numeric ``.npy`` array (``allow_pickle=False``) of a regular file; GausstrError naming
    ``path`` (and the ``fix``) when it is no regular file, is corrupt, truncated, pickled or
    holds no numbers."""
    with open_regular(path, kind, fix) as f:
        try:
            arr = np.load(f, allow_pickle=False)
        except READ_ERRORS as e:
            raise GausstrError(f"{kind} file {path} cannot be read: {why_unreadable(e)}; "
                               f"{fix}") from None
        if not isinstance(arr, np.ndarray):  # an .npz archive
            arr.close()
            raise GausstrError(f"{kind} file {path} is an .npz archive, expected one .npy "
                               f"array; {fix}")
    if not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise GausstrError(f"{kind} file {path} holds {arr.dtype} values, expected numbers; "
                           f"{fix}")
    return arr


def read_image(path: Path, kind: str, hint: str):
    """The PIL image in the regular file ``path`` (read into memory, decoded lazily)."""
    from PIL import Image

    with open_regular(path, kind, hint) as f:
        data = f.read()
    try:
        return Image.open(io.BytesIO(data))
    except (OSError, ValueError) as e:
        raise GausstrError(f"{kind} file {path} is not a readable image ({e}); {hint}") from None


_16BIT = ("I;16", "I;16L", "I;16B", "I;16N", "I;16S", "I;16LS", "I;16BS")


def to_rgb(img, path: Path, hint: str):
    """``img`` as an 8-bit RGB PIL image. 16-bit images are scaled (``value / 65535``, i.e.
    ``round(value / 257)`` in 8 bits) with a note; 32-bit integer / float images (no agreed
    range) and modes PIL cannot convert are refused naming ``path``."""
    from PIL import Image

    mode = img.mode
    try:
        if mode in _16BIT or (mode == "I" and img.format == "PNG"):  # PNG: at most 16 bits
            a = np.asarray(img).astype(np.float64)
            lo, hi = (float(a.min()), float(a.max())) if a.size else (0.0, 0.0)
            if lo < 0 or hi > 65535:
                raise GausstrError(f"image file {path} holds 16-bit pixels outside 0..65535 "
                                   f"({lo:g}..{hi:g}, PIL mode {mode}); write it as an 8-bit "
                                   f"RGB image; {hint}")
            note_once("image16", f"image file {path} has 16-bit pixels (PIL mode {mode}); "
                      "16-bit images are read as value / 65535 at 8-bit precision "
                      "(grey copied to R, G, B); said once for all such files")
            grey = np.round(a / 257.0).astype(np.uint8)
            return Image.fromarray(grey).convert("RGB")
        if mode in ("I", "F"):
            what = "32-bit integer" if mode == "I" else "floating-point"
            raise GausstrError(f"image file {path} holds {what} pixels (PIL mode {mode}), whose "
                               "brightness range is unknown; write it as an 8-bit (or 16-bit "
                               f"PNG) RGB or greyscale image; {hint}")
        return img.convert("RGB")
    except OSError as e:
        raise GausstrError(f"image file {path} is corrupt or truncated ({e}); {hint}") from None
    except ValueError as e:  # a mode PIL cannot convert
        raise GausstrError(f"image file {path} has PIL mode {mode}, which cannot be converted "
                           f"to RGB ({e}); write it as an 8-bit RGB image; {hint}") from None
