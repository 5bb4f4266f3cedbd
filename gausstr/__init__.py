"""gausstr: GaussTR (CVPR 2025) in pure PyTorch.

Self-supervised, open-vocabulary 3D semantic occupancy from six surround-view cameras.
Pipeline: ``data`` -> ``model`` -> ``render`` (training) / ``voxelize`` + ``vocab`` (inference)
-> ``metrics``.
"""

from .config import Config, load_config
from .errors import ConfigError, GausstrError

__version__ = "0.1.0"

__all__ = ["Config", "load_config", "build_model", "GausstrError", "ConfigError", "__version__"]


def build_model(cfg: Config):
    """Build the GaussTR model described by ``cfg`` (random weights; see ``gausstr.model``)."""
    from .model import build_model as _build

    return _build(cfg)
