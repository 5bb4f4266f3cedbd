"""The one strict state-dict check used wherever weights are loaded (GaussTR checkpoints, the
DINOv2 backbone file): every expected key present with its shape, no unexpected key."""

from __future__ import annotations

from collections.abc import Mapping

from torch import Tensor

from ..errors import GausstrError

__all__ = ["check_state_dict"]


def check_state_dict(expected: Mapping[str, Tensor], given: Mapping[str, Tensor], where: str,
                     hint: str, skip_prefix: str | None = None) -> None:
    """Raise :class:`GausstrError` unless ``given`` has exactly ``expected``'s keys and shapes.

    Args:
        expected: the model's own ``state_dict()``.
        given: the weights to load.
        where: what ``given`` came from (a file name), the start of every message.
        hint: what a mismatch usually means and how to fix it (ends every message).
        skip_prefix: expected keys with this prefix may be missing (weights loaded elsewhere,
            e.g. ``"backbone."`` when a checkpoint leaves the frozen DINOv2 out).
    """
    for k, v in expected.items():
        if k not in given:
            if skip_prefix is not None and k.startswith(skip_prefix):
                continue
            raise GausstrError(f"{where} has no weight '{k}': {hint}")
        got = getattr(given[k], "shape", None)
        if got is None or tuple(got) != tuple(v.shape):
            shape = "no tensor" if got is None else f"shape {tuple(got)}"
            raise GausstrError(f"{where}: weight '{k}' has {shape}, the model expects "
                               f"{tuple(v.shape)}: {hint}")
    extra = [k for k in given if k not in expected]
    if extra:
        raise GausstrError(f"{where} has unexpected weight '{extra[0]}' ({len(extra)} in all): "
                           f"{hint}")
