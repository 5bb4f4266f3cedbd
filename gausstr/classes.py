"""Occ3D-nuScenes label space, colours and the default prompt vocabulary (the authors' 16
prompt groups, 21 prompts, and the Occ3D label each group maps to)."""

from __future__ import annotations

__all__ = [
    "OCC3D_CLASSES", "NUM_CLASSES", "FREE", "OTHERS", "OTHER_FLAT", "OCC3D_COLORS",
    "DEFAULT_GROUPS", "DEFAULT_GROUP_LABELS", "DEFAULT_PROMPTS", "PAPER_COLUMNS",
    "OCC3D_RANGE", "OCC3D_SHAPE", "VOXEL_SIZE",
]

OCC3D_CLASSES = [
    "others", "barrier", "bicycle", "bus", "car", "construction_vehicle", "motorcycle",
    "pedestrian", "traffic_cone", "trailer", "truck", "driveable_surface", "other_flat",
    "sidewalk", "terrain", "manmade", "vegetation", "free",
]
NUM_CLASSES = 18  # 0..16 semantic + 17 free
OTHERS, OTHER_FLAT, FREE = 0, 12, 17

# x_min, y_min, z_min, x_max, y_max, z_max (metres); grid [X, Y, Z] = [200, 200, 16], 0.4 m.
OCC3D_RANGE = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
OCC3D_SHAPE = (200, 200, 16)
VOXEL_SIZE = 0.4

# RGB 0-255, the paper's table colours; "free" white.
OCC3D_COLORS = [
    (0, 0, 0), (112, 128, 144), (220, 20, 60), (255, 127, 80), (255, 158, 0), (233, 150, 70),
    (255, 61, 99), (0, 0, 230), (47, 79, 79), (255, 140, 0), (255, 98, 70), (0, 207, 191),
    (175, 0, 75), (75, 0, 75), (112, 180, 60), (222, 184, 135), (0, 175, 0), (255, 255, 255),
]

# The reference's 16 prompt groups in order, and the Occ3D label each group maps to
# (0 "others" and 12 "other flat" are never predicted; "sky" is free).
DEFAULT_GROUPS = [
    ["barrier"], ["bicycle"], ["bus"], ["car"], ["construction vehicle"], ["motorcycle"],
    ["person"], ["cone"], ["trailer"], ["truck"], ["road"], ["sidewalk"], ["terrain", "grass"],
    ["building", "wall", "fence", "pole", "sign"], ["vegetation"], ["sky"],
]
DEFAULT_GROUP_LABELS = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14, 15, 16, FREE]
DEFAULT_PROMPTS = [p for g in DEFAULT_GROUPS for p in g]  # the 21 prompts, in order

# The paper's table column order (classes shown; "others" and "other flat" omitted there).
PAPER_COLUMNS = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 13, 14, 15, 16]
