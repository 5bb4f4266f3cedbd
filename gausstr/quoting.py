"""Values quoted in messages, cut short: :func:`short` (a few hundred characters at most,
whatever the value's size: a YAML alias bomb, a list of 20,000 prompts, an integer of a
million digits)."""

from __future__ import annotations

import reprlib
from typing import Any

__all__ = ["short"]

_SHORT = 160  # characters of a value quoted in a message, at most


class _Repr(reprlib.Repr):
    def repr_int(self, x, level):  # str() of an int past 4300 digits raises (and is slow)
        if x.bit_length() > 128:
            return f"<an integer of {x.bit_length()} bits>"
        return super().repr_int(x, level)


_repr = _Repr()
_repr.maxlevel, _repr.maxlist, _repr.maxtuple, _repr.maxdict, _repr.maxset = 3, 6, 6, 6, 6
_repr.maxstring, _repr.maxother, _repr.maxlong = 60, 60, 40


def short(value: Any, limit: int = _SHORT) -> str:
    """``repr(value)`` cut to ``limit`` characters (nested and long containers elided with
    ``...``): what a message quotes of a value that may be huge (a YAML alias bomb, a list of
    20,000 prompts). Costs a few hundred operations whatever the value's size."""
    try:
        text = _repr.repr(value)
    except Exception:  # noqa: BLE001 - a value whose repr fails is still named
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[:limit - 3] + "..."
