"""The plan of a training run: how the training split divides into optimizer steps
(:class:`Plan`), and which frames each process takes at each step (:class:`EpochSampler`: the
epoch's order is a permutation seeded by ``(seed, epoch)``, each frame's load seeded by its
position in the epoch)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..config import Config
from ..errors import GausstrError
from ..seeding import derive_seed

__all__ = ["check_batch_settings", "Plan", "plan_run", "EpochSampler"]


def check_batch_settings(cfg: Config) -> None:
    """Refuse batch settings that give no frames (:class:`GausstrError`)."""
    if cfg.train.accumulate < 1 or cfg.data.batch_size < 1 or cfg.train.forward_batch < 0:
        raise GausstrError("train.accumulate and data.batch_size must be >= 1 and "
                           "train.forward_batch >= 0")


@dataclass(frozen=True)
class Plan:
    """How the training split divides into optimizer steps."""

    frames: int  # in the training split
    per_rank: int  # frames per process and step: data.batch_size x train.accumulate
    global_batch: int  # frames per step over all processes
    steps_per_epoch: int  # the incomplete tail of an epoch is dropped
    total: int  # steps of the run: train.epochs x steps_per_epoch, at most train.max_iters


def plan_run(cfg: Config, frames: int, world_size: int) -> Plan:
    """The :class:`Plan` of ``cfg`` on a training split of ``frames`` frames and
    ``world_size`` processes; refuses a split smaller than one global batch."""
    tc = cfg.train
    per_rank = cfg.data.batch_size * tc.accumulate
    global_batch = world_size * per_rank
    spe = frames // global_batch
    if spe == 0:
        raise GausstrError(f"the training split has {frames} frames, fewer than one global "
                           f"batch of {global_batch} (processes x data.batch_size x "
                           "train.accumulate); use more data or a smaller batch")
    total = tc.epochs * spe
    if tc.max_iters > 0:
        total = min(total, tc.max_iters)
    return Plan(frames, per_rank, global_batch, spe, total)


class EpochSampler:
    """Batch sampler of one rank for optimizer steps ``[start, stop)`` of ``epoch``.

    The epoch's order is ``randperm(n)`` seeded by ``(seed, epoch)``; step ``s`` uses the
    positions ``[s * G, (s + 1) * G)`` (``G = world * batch_size * accumulate``; the incomplete
    tail is dropped), of which rank ``r`` takes its contiguous share. Yields lists of
    ``(dataset index, load seed)`` keys for :class:`SeededDataset`, ``batch_size`` per list.
    """

    def __init__(self, n: int, epoch: int, seed: int, rank: int, world: int, batch_size: int,
                 accumulate: int, start: int, stop: int):
        self.n, self.epoch, self.seed = n, epoch, seed
        self.rank, self.world, self.bs, self.acc = rank, world, batch_size, accumulate
        self.start, self.stop = start, stop

    def positions(self, step: int, a: int) -> list[int]:
        per_rank = self.bs * self.acc
        base = step * self.world * per_rank + self.rank * per_rank + a * self.bs
        return list(range(base, base + self.bs))

    def __len__(self) -> int:
        return (self.stop - self.start) * self.acc

    def __iter__(self):
        g = torch.Generator().manual_seed(derive_seed(self.seed, 1, self.epoch))
        perm = torch.randperm(self.n, generator=g).tolist()
        for s in range(self.start, self.stop):
            for a in range(self.acc):
                yield [(perm[p], derive_seed(self.seed, 2, self.epoch, p))
                       for p in self.positions(s, a)]
