"""The GaussTR network: backbone (optional frozen DINOv2), simple FPN neck, Gaussian
Transformer decoder, per-layer Gaussian heads, self-supervised losses, checkpoints."""

from .gaussians import Gaussians
from .gausstr import GaussTR, Prediction, build_model, count_parameters

__all__ = ["Gaussians", "GaussTR", "Prediction", "build_model", "count_parameters"]
