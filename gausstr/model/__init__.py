"""The GaussTR network (issue 5 builds it here)."""

from .gaussians import Gaussians

__all__ = ["Gaussians"]
