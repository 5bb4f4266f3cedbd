"""Checked command-line values: argparse ``type=`` helpers shared by every command (``gausstr
CMD``, ``gausstr prepare STEP``, ``gausstr bench``). A bad value ends in ``gausstr CMD: error:
argument --OPT: ...`` (exit 2) before anything runs; every option of a kind uses the same
helper (integers with a floor, finite positive floats, sample positions, output folders and
files)."""

from __future__ import annotations

import argparse
import math
import os
import re
from pathlib import Path

__all__ = ["int_at_least", "positive_int", "non_negative_int", "positive_float", "sample_arg",
           "output_dir", "output_file"]


def int_at_least(low: int):
    """``type=`` for an integer option ``>= low`` (``int_at_least(1)``: a count,
    ``int_at_least(0)``: a seed)."""
    def parse(text: str) -> int:
        try:
            value = int(str(text).strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number; give an "
                                             f"integer >= {low}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} is below {low}; give an integer "
                                             f">= {low}")
        return value

    parse.__name__ = f"int_at_least_{low}"
    return parse


positive_int = int_at_least(1)
non_negative_int = int_at_least(0)


def positive_float(text: str) -> float:
    """``type=`` for a finite float ``> 0`` (NaN, inf, 0 and negatives refused)."""
    try:
        value = float(str(text).strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number; give a finite number "
                                         "> 0") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"{text} is not allowed; give a finite number > 0")
    return value


def sample_arg(text: str) -> str:
    """``type=`` of ``--sample``: a sample token or a position counted from 0 (negative
    positions refused: the allowed range is 0..N-1 for a split of N samples)."""
    s = str(text).strip()
    if re.fullmatch(r"-\d+", s):
        raise argparse.ArgumentTypeError(
            f"{s} is a negative position; positions count from 0 (0: the first sample, "
            "N-1: the last of a split of N), or give a sample token")
    return s


def _nearest_existing(path: Path) -> Path:
    """``path`` or its closest ancestor that exists."""
    p = Path(os.path.abspath(path))
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def _check_writable_under(text: str, path: Path) -> None:
    """The closest existing ancestor of ``path`` must be a folder this process may write."""
    anc = _nearest_existing(path)
    if not anc.is_dir():
        raise argparse.ArgumentTypeError(
            f"'{text}': {anc} is a file, not a folder; give a path under a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(
            f"'{text}': the folder {anc} is not writable (read-only or no permission); give "
            "a path in a folder you can write to")


def output_dir(text: str) -> str:
    """``type=`` of an ``--out`` folder: new, or an existing folder; never an existing file;
    under a writable folder."""
    p = Path(text)
    if p.exists() and not p.is_dir():
        raise argparse.ArgumentTypeError(
            f"'{text}' is an existing file, not a folder; give a folder (new or existing) or "
            "remove the file")
    _check_writable_under(text, p)
    return text


def output_file(example: str = "result.json"):
    """``type=`` of an output file (``bench --out``, ``convert --out``, ``eval --out``): not
    an existing folder; its folder writable. ``example``: the file name the message
    suggests inside a folder given instead."""
    def parse(text: str) -> str:
        p = Path(text)
        if p.is_dir():
            raise argparse.ArgumentTypeError(
                f"'{text}' is a folder; give a file path, e.g. {p / example}")
        _check_writable_under(text, p.parent)
        return text

    parse.__name__ = "output_file"
    return parse
