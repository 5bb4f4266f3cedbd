"""Data: the batch structure, sample indices, datasets (synthetic world and nuScenes), loaders."""

from .batch import Batch
from .dataset import OccDataset, augmentation_matrix, collate
from .index import load_index, read_index_meta, resolve
from .loader import SeededDataset, build_dataloader, check_index, open_dataset

__all__ = ["Batch", "load_index", "read_index_meta", "resolve", "OccDataset", "collate",
           "build_dataloader", "augmentation_matrix", "check_index", "open_dataset",
           "SeededDataset"]
