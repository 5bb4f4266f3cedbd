"""Model checkpoints: one file with the weights, the full config and the prompt vocabulary.

Format (``torch.save`` of a plain dict, readable with ``torch.load(weights_only=True)``)::

    {"format": "gausstr-model-v1",
     "config": config_to_dict(cfg),          # the whole Config, nested plain dict
     "state_dict": {name: Tensor},           # model.state_dict() on CPU
     "includes_backbone": bool,              # DINOv2 weights inside (``backbone.vit.*``)?
     "prototypes": Tensor [K, C] | None,     # text prototypes (float32)
     "prompts": list[str] | None,            # one per prototype row
     "extra": dict}                          # anything else weights_only-safe (step, metrics)

A checkpoint alone rebuilds the model (:func:`load_checkpoint`); without the backbone weights
the DINOv2 file named by ``model.vit.checkpoint`` is loaded instead. ``load_checkpoint`` also
reads the engine's training-state files (``gausstr-train-state-v1``: ``model`` + ``config``);
their names in a run directory (:func:`checkpoint_path`, :func:`list_checkpoints`) are set here,
below the engine (:mod:`gausstr.engine.train_state` writes and reads them).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import torch
from torch import Tensor

from ..atomic import atomic_torch_save
from ..config import Config, config_from_dict, config_to_dict
from ..errors import GausstrError
from ..safe_pickle import load_error_reason, torch_file_problem
from .weights import check_state_dict

__all__ = ["FORMAT", "save_checkpoint", "load_checkpoint", "load_weights", "read_checkpoint",
           "checkpoint_file", "checkpoint_path", "list_checkpoints"]

FORMAT = "gausstr-model-v1"
_TRAIN_FORMAT = "gausstr-train-state-v1"
_SAFE_SCALARS = (str, int, float, bool, type(None))
_TRAIN_STATE_NAME = re.compile(r"^step_(\d{8,})\.pt$")


def _check_safe(obj, where: str) -> None:
    if isinstance(obj, _SAFE_SCALARS) or isinstance(obj, Tensor):
        return
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, (str, int)):
                raise GausstrError(f"checkpoint {where}: key {k!r} is not a str / int")
            _check_safe(v, f"{where}.{k}")
        return
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _check_safe(v, f"{where}[{i}]")
        return
    raise GausstrError(f"checkpoint {where}: a {type(obj).__name__} cannot be stored (only "
                       "tensors, numbers, strings, lists and dicts load with weights_only=True)")


def save_checkpoint(path: str | os.PathLike, model, cfg: Config | None = None,
                    prototypes: Tensor | None = None, prompts: list[str] | None = None,
                    extra: dict | None = None, include_backbone: bool = True) -> Path:
    """Write ``model``'s weights, ``cfg`` (default: a :class:`Config` holding ``model.cfg``, the
    network's own section, and defaults elsewhere) and the vocabulary to
    ``path`` atomically (temporary file + rename). Returns the path.

    Args:
        prototypes: ``[K, C]`` text prototypes (stored float32 on CPU), or None.
        prompts: ``K`` prompt strings, or None.
        extra: more weights_only-safe data (dicts / lists / numbers / strings / tensors).
        include_backbone: store the frozen DINOv2 weights too (~330 MB for ViT-B); False
            keeps the file small and reloads them from ``model.vit.checkpoint``.
    """
    if cfg is None:
        cfg = model.cfg if isinstance(model.cfg, Config) else Config(model=model.cfg)
    sd = {k: v.detach().cpu() for k, v in model.state_dict().items()
          if include_backbone or not k.startswith("backbone.")}
    has_backbone = getattr(model, "backbone", None) is not None
    if prototypes is not None:
        prototypes = torch.as_tensor(prototypes).detach().float().cpu()
        if prototypes.ndim != 2:
            raise GausstrError(f"prototypes must be [K, C], got {tuple(prototypes.shape)}")
        if prompts is not None and len(prompts) != prototypes.shape[0]:
            raise GausstrError(f"{len(prompts)} prompts for {prototypes.shape[0]} prototypes")
    if prompts is not None:
        prompts = [str(p) for p in prompts]
    extra = dict(extra or {})
    _check_safe(extra, "extra")
    obj = {"format": FORMAT, "config": config_to_dict(cfg), "state_dict": sd,
           "includes_backbone": bool(include_backbone and has_backbone),
           "prototypes": prototypes, "prompts": prompts, "extra": extra}
    return atomic_torch_save(obj, path)


def checkpoint_path(run_dir: str | os.PathLike, step: int) -> Path:
    """``<run_dir>/checkpoints/step_<step, 8 digits>.pt``: the training state of ``step``."""
    return Path(run_dir) / "checkpoints" / f"step_{step:08d}.pt"


def list_checkpoints(run_dir: str | os.PathLike) -> list[tuple[int, Path]]:
    """``(step, path)`` of the training checkpoints in ``run_dir``, newest first."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _TRAIN_STATE_NAME.match(p.name)
        if m:
            found.append((int(m.group(1)), p))
    return sorted(found, reverse=True)


def checkpoint_file(path: str | os.PathLike) -> Path:
    """``path`` if it is a file; a missing path raises :class:`GausstrError`, and so does a
    directory, naming the checkpoint inside it to pass instead (a training run's ``model.pt``,
    else its newest ``checkpoints/step_N.pt``)."""
    path = Path(path)
    if path.is_dir():
        found = ([(0, path / "model.pt")] if (path / "model.pt").is_file() else
                 list_checkpoints(path) or
                 (list_checkpoints(path.parent) if path.name == "checkpoints" else []))
        hint = f"; did you mean {found[0][1]}?" if found else ""
        raise GausstrError(f"checkpoint {path} is a directory, not a checkpoint file{hint}")
    if not path.is_file():
        raise GausstrError(f"checkpoint not found: {path}")
    return path


def read_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    """The checkpoint's dict (model or training-state format, normalised to the model format's
    keys). A missing, corrupt or foreign file (or a directory) raises :class:`GausstrError`."""
    path = checkpoint_file(path)
    problem = torch_file_problem(path)  # an empty, text or foreign file: say so first
    if problem:
        raise GausstrError(f"cannot read checkpoint {path}: {problem}")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - truncated / corrupt / not a torch file
        raise GausstrError(f"cannot read checkpoint {path} (corrupt or not a gausstr "
                           f"checkpoint): {load_error_reason(e)}") from None
    if not isinstance(obj, dict) or obj.get("format") not in (FORMAT, _TRAIN_FORMAT):
        fmt = obj.get("format") if isinstance(obj, dict) else type(obj).__name__
        raise GausstrError(f"{path} is not a gausstr model checkpoint (format {fmt!r}, expected "
                           f"{FORMAT!r})")
    if obj["format"] == _TRAIN_FORMAT:
        obj = {"format": FORMAT, "config": obj.get("config"), "state_dict": obj.get("model"),
               "includes_backbone": any(k.startswith("backbone.") for k in obj.get("model", {})),
               "prototypes": None, "prompts": None, "extra": {"step": obj.get("step")}}
    for k in ("config", "state_dict"):
        if not isinstance(obj.get(k), dict):
            raise GausstrError(f"checkpoint {path} has no '{k}' dict (corrupt file?)")
    return obj


def load_weights(model, state_dict: dict, where: str = "checkpoint",
                 allow_missing_backbone: bool = False) -> None:
    """Load ``state_dict`` into ``model`` strictly; a missing / unexpected key or a shape
    mismatch raises :class:`GausstrError` naming the key (a checkpoint made with another
    config / preset)."""
    check_state_dict(model.state_dict(), state_dict, where,
                     "it was made with a different model config (another preset?)",
                     skip_prefix="backbone." if allow_missing_backbone else None)
    model.load_state_dict({k: v for k, v in state_dict.items()}, strict=False)


def load_checkpoint(path: str | os.PathLike, map_location="cpu", cfg: Config | None = None):
    """Rebuild the model from a checkpoint file.

    Args:
        path: a file written by :func:`save_checkpoint` (or an engine training state).
        map_location: device for the tensors.
        cfg: if given, the run's config: the model is built from it instead of the stored
            config and must match the stored weights, else :class:`GausstrError` (e.g. a
            checkpoint of another preset). None: the stored config.
    Returns:
        ``(model, cfg, prototypes [K, C] | None, prompts | None)``; the model is in eval mode
        on ``map_location``.
    """
    from .gausstr import build_model

    obj = read_checkpoint(path, map_location)
    try:
        stored = config_from_dict(obj["config"], f"checkpoint {path}")
    except GausstrError as e:
        raise GausstrError(f"checkpoint {path}: its config does not load: {e}") from None
    use = cfg if cfg is not None else stored
    where = f"checkpoint {path} (config '{stored.name}')"
    if cfg is not None and cfg.model.feature_source != stored.model.feature_source:
        raise GausstrError(f"{where} uses model.feature_source={stored.model.feature_source}, "
                           f"this run ('{cfg.name}') {cfg.model.feature_source}: another preset")
    inc = bool(obj.get("includes_backbone", True))
    model = build_model(use, load_backbone=not inc)
    load_weights(model, obj["state_dict"], where, allow_missing_backbone=not inc)
    model = model.to(map_location).eval()
    protos = obj.get("prototypes")
    return model, use, protos, obj.get("prompts")
