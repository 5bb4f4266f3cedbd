"""From a config to batches: the checked dataset of a run and the one DataLoader builder.

:func:`build_dataloader` has two orders:

- its own sampler (default): training shuffles, seeded by ``cfg.seed``, and evaluation keeps the
  index order; ``distributed`` splits the samples with a ``DistributedSampler``;
- given ``batches`` (lists of ``(dataset index, seed)`` keys, e.g. the engine's
  ``EpochSampler``): every item is loaded under its own seed (:class:`SeededDataset`), so its
  random augmentation does not depend on the worker, the rank or a resumed run's history.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ..errors import GausstrError
from ..seeding import seed_everything
from .dataset import OccDataset, collate
from .files import file_problem

__all__ = ["check_index", "open_dataset", "SeededDataset", "build_dataloader"]


def check_index(cfg, index: str | None = None) -> Path:
    """The sample index directory (``index`` or ``cfg.data.index``); a clear error when it is
    missing, naming the config key and how to make one."""
    path = Path(index or cfg.data.index)
    if not path.is_dir():
        problem = file_problem(path)
        if problem is None:
            problem = "is a file, not a directory"
        if problem != "is missing":  # something is there: say what
            raise GausstrError(f"dataset index '{path}' (config data.index of '{cfg.name}') "
                               f"{problem}; data.index names the folder that holds index.json "
                               "(or <split>.json): fix it with --set data.index=PATH")
        how = ("create a synthetic one with `gausstr synth --out " + str(path) + "`"
               if cfg.data.index.startswith("data/demo") or "synth" in str(path) else
               "prepare one with `gausstr prepare nuscenes` or `gausstr synth`")
        raise GausstrError(f"dataset index '{path}' not found (config data.index of "
                           f"'{cfg.name}'); {how}, or point to it with --set data.index=PATH")
    return path


def open_dataset(cfg, split: str, train: bool, require_occ: bool | None = None,
                 labels=None) -> OccDataset:
    """The :class:`OccDataset` of ``split`` of ``cfg.data.index`` (checked with
    :func:`check_index`) as a run needs it: images are loaded only when the model's backbone
    runs on them (``model.feature_source: dinov2``); ``labels``: as :class:`OccDataset`'s
    (default: none in training, all otherwise)."""
    check_index(cfg)
    return OccDataset(cfg, split, train=train, require_occ=require_occ,
                      load_images=cfg.model.feature_source == "dinov2", labels=labels)


class SeededDataset(Dataset):
    """Wraps a map-style dataset; item ``(index, seed)`` seeds python / numpy / torch RNGs with
    ``seed`` and then loads ``dataset[index]``. Random augmentation thus depends only on the
    seed the sampler attaches, not on the worker, the rank or a resumed run's history."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        index, seed = key
        seed_everything(int(seed))
        return self.dataset[int(index)]


def _worker_init(worker_id: int) -> None:
    seed = torch.initial_seed() % 2**32  # differs per worker and epoch, derived from the loader
    np.random.seed(seed)
    random.seed(seed)


def build_dataloader(cfg, split: str | None = None, train: bool = False,
                     distributed: bool = False, batch_size: int | None = None, *,
                     dataset=None, batches: Iterable[list[tuple[int, int]]] | None = None,
                     collate_fn: Callable = collate, **dataset_kw) -> DataLoader:
    """DataLoader of ``dataset`` (default ``OccDataset(cfg, split, train, **dataset_kw)``),
    batches made by ``collate_fn`` (default :func:`collate` -> :class:`Batch`; ``list`` keeps
    the items), ``cfg.data.num_workers`` worker processes.

    Without ``batches``: training shuffles (seeded by ``cfg.seed``); evaluation keeps the index
    order. With ``distributed`` a :class:`torch.utils.data.DistributedSampler` (seed
    ``cfg.seed``) splits the samples over the processes; call ``loader.sampler.set_epoch(epoch)``
    every epoch. The random augmentation draws from torch's RNG, which the DataLoader seeds per
    worker from its own generator (seeded by ``cfg.seed``), so runs are reproducible for a fixed
    worker count. Batch size: ``batch_size`` or ``cfg.data.batch_size`` (training) /
    ``cfg.eval.batch_size``.

    With ``batches`` (a batch sampler: lists of ``(dataset index, seed)`` keys) the loader
    yields exactly those batches, each item loaded under its own seed (:class:`SeededDataset`);
    ``distributed`` and ``batch_size`` do not apply then.
    """
    if dataset is None:
        dataset = OccDataset(cfg, split, train, **dataset_kw)
    workers = int(cfg.data.num_workers)
    if batches is not None:
        if distributed or batch_size is not None:
            raise GausstrError("build_dataloader: `batches` fixes the batches; leave "
                               "`distributed` and `batch_size` out")
        return DataLoader(SeededDataset(dataset), batch_sampler=batches, collate_fn=collate_fn,
                          num_workers=workers)
    bs = batch_size or (cfg.data.batch_size if train else cfg.eval.batch_size)
    sampler = None
    if distributed:
        import torch.distributed as dist

        if not (dist.is_available() and dist.is_initialized()):
            raise GausstrError("build_dataloader(distributed=True) needs an initialised "
                               "torch.distributed process group (launch with torchrun)")
        sampler = torch.utils.data.DistributedSampler(dataset, shuffle=train, seed=cfg.seed)
    gen = torch.Generator()
    gen.manual_seed(int(cfg.seed) + (0 if train else 1))
    return DataLoader(
        dataset, batch_size=bs, shuffle=(train and sampler is None), sampler=sampler,
        num_workers=workers, collate_fn=collate_fn, worker_init_fn=_worker_init,
        generator=gen, drop_last=False, persistent_workers=False)
