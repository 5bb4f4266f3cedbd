"""The model's input: one typed batch of surround-view frames."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import torch
from torch import Tensor

__all__ = ["Batch"]


@dataclass
class Batch:
    """``B`` frames of ``V`` cameras. Images are network-input (augmented) size ``H x W``.

    Attributes:
        cam2img: ``[B, V, 4, 4]`` intrinsics of the *original* images (pixels).
        cam2ego: ``[B, V, 4, 4]`` camera-to-ego poses (metres).
        img_aug_mat: ``[B, V, 4, 4]`` original -> augmented pixel map (see ``gausstr.geometry``).
        depth: ``[B, V, H, W]`` metric z-depth targets (metres; 0 = no value; values at or
            beyond ``model.depth_max`` (51.2 m) are sky, which the model learns to leave empty).
        features: ``[B, V, C, h, w]`` VFM patch features (``h = H / patch``), or None when a
            backbone computes them from ``images``.
        images: ``[B, V, 3, H, W]`` RGB in [0, 1], float32, or None.
        seg: ``[B, V, H, W]`` int64 auxiliary segmentation labels (0 = ignore), or None.
        occ: ``[B, X, Y, Z]`` uint8 Occ3D semantics (evaluation only), or None.
        mask_camera, mask_lidar: ``[B, X, Y, Z]`` bool visibility masks, or None.
        tokens: the ``B`` sample tokens.
        meta: per-sample extras (scene name, ``ego2global`` ``[4, 4]`` arrays, ...).
    """

    cam2img: Tensor
    cam2ego: Tensor
    img_aug_mat: Tensor
    depth: Tensor | None = None
    features: Tensor | None = None
    images: Tensor | None = None
    seg: Tensor | None = None
    occ: Tensor | None = None
    mask_camera: Tensor | None = None
    mask_lidar: Tensor | None = None
    tokens: list = field(default_factory=list)
    meta: list = field(default_factory=list)

    @property
    def batch_size(self) -> int:
        return self.cam2ego.shape[0]

    @property
    def num_views(self) -> int:
        return self.cam2ego.shape[1]

    @property
    def image_size(self) -> tuple[int, int]:
        """``(H, W)`` of the network input, from the depth maps or images."""
        for t in (self.depth, self.images, self.seg):
            if t is not None:
                return int(t.shape[-2]), int(t.shape[-1])
        raise ValueError("Batch has neither depth, images nor seg: its image size is unknown")

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> Batch:
        """Move every tensor to ``device``; floating tensors also to ``dtype`` when given."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, Tensor):
                v = v.to(device)
                if dtype is not None and v.is_floating_point():
                    v = v.to(dtype)
            out[f.name] = v
        return replace(self, **out)
