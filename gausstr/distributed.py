"""Devices and process groups for ``torchrun`` (DDP: NCCL on GPUs, gloo on CPU).

``torchrun --nproc-per-node K -m gausstr train ...`` sets ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``; :func:`session` (or :func:`setup`) then joins the group once per process.
Without those variables everything runs as a single process (rank 0 of 1) and these helpers are
no-ops. :func:`resolve_device` turns ``--device`` / ``cfg.device`` into this process's device.
"""

from __future__ import annotations

import contextlib
import os
from dataclasses import dataclass
from typing import Iterator

import torch
import torch.distributed as dist

from .errors import GausstrError

__all__ = [
    "DistInfo", "resolve_device", "session", "setup", "info", "is_main", "barrier",
    "all_reduce_sum", "all_reduce_mean", "cleanup",
]


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def _env_int(name: str, default: int) -> int:
    v = os.environ.get(name)
    try:
        return int(v) if v not in (None, "") else default
    except ValueError:
        raise GausstrError(f"environment variable {name}={v!r} is not an integer") from None


def info() -> DistInfo:
    """Rank / world size of the initialised group, else of the torchrun environment."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(),
                        _env_int("LOCAL_RANK", dist.get_rank()))
    return DistInfo(_env_int("RANK", 0), _env_int("WORLD_SIZE", 1), _env_int("LOCAL_RANK", 0))


def resolve_device(name: str | None, cfg=None) -> torch.device:
    """``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"`` (CUDA when available) -> a device;
    ``name`` None: ``cfg.device`` (a :class:`gausstr.config.Config`), else ``"auto"``.
    Under torchrun, ``cuda`` / ``auto`` become ``cuda:LOCAL_RANK``."""
    name = name or (cfg.device if cfg is not None else "auto") or "auto"
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise GausstrError(f"unknown device '{name}' (use cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise GausstrError(f"device '{name}' requested but CUDA is not available; "
                               "use --device cpu")
        if dev.index is None:
            dev = torch.device("cuda", info().local_rank % max(1, torch.cuda.device_count()))
    elif dev.type != "cpu":
        raise GausstrError(f"unsupported device '{name}' (use cpu, cuda or cuda:N)")
    return dev


@contextlib.contextmanager
def session(device: torch.device) -> Iterator[DistInfo]:
    """``with session(device) as d:`` joins the torchrun process group for the block
    (:func:`setup`) and leaves it afterwards (:func:`cleanup`) -- unless the caller had joined
    it already, then it stays. Yields this process's :class:`DistInfo`."""
    joined = dist.is_available() and dist.is_initialized()
    d = setup(device)
    try:
        yield d
    finally:
        if not joined:
            cleanup()


def setup(device: torch.device) -> DistInfo:
    """Join the process group described by the torchrun environment (once), with NCCL for a
    CUDA ``device`` and gloo otherwise. Returns the rank info (a single process: 0 of 1)."""
    d = info()
    if not d.distributed or dist.is_initialized():
        return d
    if not dist.is_available():
        raise GausstrError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    if "MASTER_ADDR" not in os.environ or "MASTER_PORT" not in os.environ:
        raise GausstrError("WORLD_SIZE > 1 but MASTER_ADDR / MASTER_PORT are not set; launch "
                           "with `torchrun --nproc-per-node K -m gausstr train ...`")
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend=backend, rank=d.rank, world_size=d.world_size)
    return info()


def is_main() -> bool:
    return info().is_main


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def _group_active() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def all_reduce_sum(values: torch.Tensor) -> torch.Tensor:
    """Sum of ``values`` (any shape and dtype, e.g. int64 counts) over all ranks, returned on
    ``values``' device with its dtype; ``values`` itself for one process. The reduction runs on
    this rank's GPU under NCCL, on the CPU under gloo."""
    if not _group_active():
        return values
    dev = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" \
        else torch.device("cpu")
    buf = values.detach().to(dev).clone()
    dist.all_reduce(buf)
    return buf.to(values.device)


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` (a float tensor, summed in float64) over all ranks; identity for one
    process."""
    if not _group_active():
        return values
    total = all_reduce_sum(values.detach().to(torch.float64))
    return (total / dist.get_world_size()).to(values.device, values.dtype)


def cleanup() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
