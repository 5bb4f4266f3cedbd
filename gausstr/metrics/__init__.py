"""Occupancy metrics, both accumulating over samples and summable over ``torch.distributed`` ranks:

- ``occupancy``: the Occ3D voxel metric (:class:`OccupancyMetric`: mIoU over 17 / 15 classes,
  geometric IoU), its text table and JSON writer;
- ``ray_iou``: SparseOcc's ray-based :class:`RayIoU` (RayIoU@1/2/4 m), rays and origins;
- ``labels``: the label-grid checks both share.
"""

from .labels import label_pair
from .occupancy import (
    MASK_MODES,
    PEER_CLASSES,
    SEMANTIC_CLASSES,
    OccupancyMetric,
    format_table,
    metrics_from_confusion,
    write_json,
)
from .ray_iou import RayIoU, format_ray_table

__all__ = [
    "OccupancyMetric", "MASK_MODES", "SEMANTIC_CLASSES", "PEER_CLASSES", "metrics_from_confusion",
    "format_table", "write_json", "RayIoU", "format_ray_table", "label_pair",
]
