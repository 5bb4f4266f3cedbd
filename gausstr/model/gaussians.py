"""The scene representation GaussTR predicts: a set of 3D feature Gaussians per frame."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from torch import Tensor

__all__ = ["Gaussians"]


@dataclass
class Gaussians:
    """``M`` Gaussians per frame (``M = V * num_queries``), in the ego frame.

    Attributes:
        means: ``[B, M, 3]`` centres (metres).
        quats: ``[B, M, 4]`` rotations (w, x, y, z).
        scales: ``[B, M, 3]`` standard deviations along the Gaussian's axes (metres).
        covariances: ``[B, M, 3, 3]`` ``R S S^T R^T`` (metres^2).
        opacities: ``[B, M]`` in [0, 1].
        features: ``[B, M, C]`` in the VFM's feature space.
    """

    means: Tensor
    quats: Tensor
    scales: Tensor
    covariances: Tensor
    opacities: Tensor
    features: Tensor

    def detach(self) -> Gaussians:
        return replace(self, **{f.name: getattr(self, f.name).detach() for f in fields(self)})

    def to(self, device) -> Gaussians:
        return replace(self, **{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def __getitem__(self, b: int) -> Gaussians:
        """Frame ``b`` as a batch of one."""
        return replace(self, **{f.name: getattr(self, f.name)[b:b + 1] for f in fields(self)})
