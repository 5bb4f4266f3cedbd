"""The GaussTR network: backbone (optional frozen DINOv2), simple FPN neck, Gaussian
Transformer decoder, per-layer Gaussian heads; its criterion (the self-supervised losses,
:mod:`gausstr.model.criterion`); checkpoints."""

from .gaussians import Gaussians
from .gausstr import GaussTR, GaussTROutput, build_model, count_parameters
from .head import HeadOptions

__all__ = ["Gaussians", "GaussTR", "GaussTROutput", "HeadOptions", "build_model",
           "count_parameters"]
