"""Data: the batch structure, sample indices, datasets (synthetic world and nuScenes), loaders.

``Batch`` is imported with the package; the rest on first use (``from gausstr.data import
OccDataset`` works as before): building or running a model needs the batch structure only.
"""

from importlib import import_module

from .batch import Batch

__all__ = ["Batch", "load_index", "read_index_meta", "resolve", "OccDataset", "collate",
           "build_dataloader", "augmentation_matrix", "check_index", "open_dataset",
           "SeededDataset"]

_LAZY = {"OccDataset": "dataset", "augmentation_matrix": "dataset", "collate": "dataset",
         "load_index": "index", "read_index_meta": "index", "resolve": "index",
         "SeededDataset": "loader", "build_dataloader": "loader", "check_index": "loader",
         "open_dataset": "loader"}


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(import_module(f".{_LAZY[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
