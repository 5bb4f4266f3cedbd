"""Seeds and RNG state: every random draw of a run is a fixed function of ``cfg.seed``.

:func:`derive_seed` makes the seed of one unit of work (an epoch's order, a frame's loading, a
forward pass) from integer keys; :func:`seed_everything` seeds python's ``random``, numpy's
global RNG and torch with it. :func:`rng_state` / :func:`set_rng_state` capture and restore all
of them (a training state holds them, so a resumed run continues the same draws).
"""

from __future__ import annotations

import random

import numpy as np
import torch

__all__ = ["derive_seed", "seed_everything", "rng_state", "set_rng_state"]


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
