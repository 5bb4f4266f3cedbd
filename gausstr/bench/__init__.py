"""Benchmarks: ``gausstr bench WHAT`` runs ``gausstr.bench.WHAT.run(args) -> dict`` and prints
the dict as JSON on stdout (and writes it to ``--out`` when given). Each module measures wall
time and peak memory of one part of the pipeline; see its docstring for what it sets up.

:func:`add_arguments` adds the options of ``gausstr bench`` to a parser (the CLI's, or the one
of ``python -m gausstr.bench``). This module imports torch only when a benchmark runs, so
``python -m gausstr.bench`` can put the thread defaults of :mod:`gausstr.threads` into the
environment first."""

from __future__ import annotations

import importlib
import json
import os
import pkgutil
import platform
import resource
import sys
import time
from contextlib import contextmanager
from pathlib import Path

from ..errors import GausstrError

__all__ = ["cli_bench", "available", "machine_info", "timed", "peak_rss_mb", "add_arguments"]


def add_arguments(p) -> None:
    """The options of ``gausstr bench`` (``what`` and everything after it)."""
    p.add_argument("what", metavar="BENCH", help="which benchmark: render | voxelize | model | "
                   "synth | ray_iou | prepare")
    p.add_argument("--device", default=None, help="cpu | cuda (default: cuda when available)")
    p.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke test")
    p.add_argument("--out", default=None, help="also write the JSON here")
    p.add_argument("--preset", action="append", default=[], metavar="NAME",
                   help="model: time predict per stage, its FLOPs and the floor FLOPs / matmul "
                        "rate for a paper preset (gausstr_featup, gausstr_talk2dino: with "
                        "and without the ViT; repeatable)")
    p.add_argument("--train", action="store_true",
                   help="model --preset: also the training step, time and peak memory per stage")
    p.add_argument("--no-vit", action="store_true",
                   help="model --preset gausstr_talk2dino: only the variant without the ViT")
    p.add_argument("--threads", type=int, default=None,
                   help="model: torch threads of the measured processes (default: torch's)")
    p.add_argument("--reps", type=int, default=None,
                   help="model: timed repetitions (default 3, --quick 1)")
    p.add_argument("--compete", type=int, default=0, metavar="N",
                   help="model: the demo training step idle and beside N busy processes "
                        "(started and stopped here), and the ratio")
    p.add_argument("--switches", action="store_true",
                   help="model: the demo training step with each beyond-the-paper loss: "
                        "neither, the 3D loss, temporal rendering, both")


def available() -> list[str]:
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def machine_info(device: str = "cpu") -> dict:
    import torch

    info = {"python": platform.python_version(), "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(),
            "threads": torch.get_num_threads(), "device": device,
            "cpus": os.cpu_count(), "load_average": [round(x, 2) for x in os.getloadavg()],
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "(unset)")}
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
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    yield
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    result[key] = time.perf_counter() - t0


def cli_bench(args) -> int:
    import torch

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
