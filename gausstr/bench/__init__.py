"""Benchmarks: ``gausstr bench WHAT`` runs ``gausstr.bench.WHAT.run(args) -> dict`` and prints
the dict as JSON on stdout (and writes it to ``--out`` when given). Each module measures wall
time and peak memory of one part of the pipeline; see its docstring for what it sets up."""

from __future__ import annotations

import importlib
import json
import pkgutil
import platform
import resource
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import torch

from ..errors import GausstrError

__all__ = ["cli_bench", "available", "machine_info", "timed", "peak_rss_mb"]


def available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def machine_info(device: str = "cpu") -> dict:
    info = {"python": platform.python_version(), "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(), "device": device}
    if device.startswith("cuda") and torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name(torch.device(device))
    return info


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far (MiB)."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / 1024 if sys.platform != "darwin" else kb / 2**20


@contextmanager
def timed(result: dict, key: str, device: str = "cpu"):
    """Store the wall time of the block (seconds) in ``result[key]``; syncs CUDA."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    yield
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    result[key] = time.perf_counter() - t0


def cli_bench(args) -> int:
    names = available()
    if args.what not in names:
        raise GausstrError(f"unknown benchmark '{args.what}' (available: {', '.join(names)})")
    mod = importlib.import_module(f"{__name__}.{args.what}")
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise GausstrError("--device cuda given but CUDA is not available; use --device cpu")
    args.device = device
    result = {"benchmark": args.what, "machine": machine_info(device)}
    result.update(mod.run(args))
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        from ..atomic import atomic_write_text

        atomic_write_text(Path(args.out), text + "\n")
    return 0
