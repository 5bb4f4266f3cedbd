"""Data: the batch structure, sample indices, datasets (synthetic world and nuScenes)."""

from .batch import Batch
from .dataset import OccDataset, augmentation_matrix, build_dataloader, collate
from .index import load_index, read_index_meta, resolve

__all__ = ["Batch", "load_index", "read_index_meta", "resolve", "OccDataset", "collate",
           "build_dataloader", "augmentation_matrix"]
