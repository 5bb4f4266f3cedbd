"""gausstr: GaussTR (CVPR 2025) in pure PyTorch.

Self-supervised, open-vocabulary 3D semantic occupancy from six surround-view cameras.
Pipeline: ``data`` -> ``model`` -> ``render`` (training) / ``voxelize`` + ``vocab`` (inference)
-> ``metrics``.
"""

from .config import Config, load_config
from .errors import ConfigError, GausstrError

__version__ = "0.1.0"

__all__ = ["Config", "load_config", "build", "build_model", "GausstrError", "ConfigError",
           "__version__"]


def build(cfg: Config, load_backbone: bool = True):
    """``(model, criterion, inference)`` for ``cfg``: the network (random weights;
    :class:`gausstr.model.GaussTR`, reads only ``cfg.model``), its losses
    (:class:`gausstr.model.criterion.Criterion`) and its test-time step
    (:class:`gausstr.inference.Inference`, ``cfg.inference`` + ``cfg.vocab``)::

        model, criterion, inference = gausstr.build(cfg)
        losses = criterion(model(batch), batch)       # named scalars; total = their sum
        pred = inference.predict(model, batch, prototypes)
    """
    from .inference import Inference
    from .model import build_model as _build
    from .model.criterion import Criterion

    return _build(cfg, load_backbone=load_backbone), Criterion(cfg), Inference(cfg)


def build_model(cfg: Config):
    """Build the GaussTR network described by ``cfg.model`` (random weights; see
    ``gausstr.model``)."""
    from .model import build_model as _build

    return _build(cfg)
