"""Process-group helpers for ``torchrun`` (DDP: NCCL on GPUs, gloo on CPU).

``torchrun --nproc-per-node K -m gausstr train ...`` sets ``RANK``, ``WORLD_SIZE`` and
``LOCAL_RANK``; :func:`setup` then joins the group once per process. Without those variables
everything runs as a single process (rank 0 of 1) and these helpers are no-ops.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from .errors import GausstrError

__all__ = ["DistInfo", "setup", "info", "is_main", "barrier", "all_reduce_mean", "cleanup"]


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


def all_reduce_mean(values: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` (a float tensor) over all ranks; identity for one process."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return values
    dev = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" \
        else torch.device("cpu")
    buf = values.detach().to(dev, torch.float64).clone()
    dist.all_reduce(buf)
    return (buf / dist.get_world_size()).to(values.device, values.dtype)


def cleanup() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
