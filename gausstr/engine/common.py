"""Shared pieces of training and evaluation: devices, seeded data access, config checks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import torch
from torch.utils.data import Dataset

from ..config import Config, config_to_dict
from ..errors import GausstrError
from ..seeding import seed_everything

__all__ = [
    "data_api", "open_dataset", "resolve_device", "SeededDataset", "list_items", "model_config_diff", "check_index",
    "find_prototypes",
]

# model keys that may differ between a checkpoint and the config used to run it
_MODEL_KEYS_FREE = {"render", "dropout", "vit.checkpoint"}


def data_api():
    """``(OccDataset, collate)`` of ``gausstr.data``."""
    try:
        from ..data import OccDataset, collate
    except ImportError:  # older package layout
        from ..data.dataset import OccDataset, collate
    return OccDataset, collate


def open_dataset(cfg: Config, split: str, train: bool, require_occ: bool | None = None):
    """``OccDataset`` of ``split`` (images only loaded when a backbone needs them)."""
    OccDataset, _ = data_api()
    return OccDataset(cfg, split, train=train, require_occ=require_occ,
                      load_images=cfg.model.feature_source == "dinov2")


def resolve_device(name: str | None, cfg: Config | None = None) -> torch.device:
    """``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``"auto"`` (CUDA when available) -> a device.
    Under torchrun, ``cuda`` / ``auto`` become ``cuda:LOCAL_RANK``."""
    from ..distributed import info

    name = name or (cfg.device if cfg is not None else "auto") or "auto"
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(name)
    except RuntimeError:
        raise GausstrError(f"unknown device '{name}' (use cpu, cuda or cuda:N)") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise GausstrError(f"device '{name}' requested but CUDA is not available; "
                               "use --device cpu")
        if dev.index is None:
            dev = torch.device("cuda", info().local_rank % max(1, torch.cuda.device_count()))
    elif dev.type != "cpu":
        raise GausstrError(f"unsupported device '{name}' (use cpu, cuda or cuda:N)")
    return dev


class SeededDataset(Dataset):
    """Wraps a map-style dataset; item ``(index, seed)`` seeds python / numpy / torch RNGs with
    ``seed`` and then loads ``dataset[index]``. Random augmentation thus depends only on the
    seed the sampler attaches, not on the worker, the rank or a resumed run's history."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        index, seed = key
        seed_everything(int(seed))
        return self.dataset[int(index)]


def list_items(items: list) -> list:
    """``collate_fn`` that keeps the items as a list (collation happens per forward pass)."""
    return list(items)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def model_config_diff(a: Config, b: Config) -> list[str]:
    """``"key: a -> b"`` for every architecture key of ``model`` that differs (render
    settings, dropout and the backbone's file path excluded)."""
    fa = _flatten(config_to_dict(a)["model"])
    fb = _flatten(config_to_dict(b)["model"])
    diffs = []
    for k in sorted(set(fa) | set(fb)):
        if k.split(".")[0] in _MODEL_KEYS_FREE or k in _MODEL_KEYS_FREE:
            continue
        if fa.get(k) != fb.get(k):
            diffs.append(f"model.{k}: {fa.get(k)!r} vs {fb.get(k)!r}")
    return diffs


def check_index(cfg: Config, index: str | None = None) -> Path:
    """The sample index directory (``index`` or ``cfg.data.index``); a clear error when it is
    missing, naming the config key and how to make one."""
    path = Path(index or cfg.data.index)
    if not path.is_dir():
        how = ("create a synthetic one with `gausstr synth --out " + str(path) + "`"
               if cfg.data.index.startswith("data/demo") or "synth" in str(path) else
               "prepare one with `gausstr prepare nuscenes` or `gausstr synth`")
        raise GausstrError(f"dataset index '{path}' not found (config data.index of "
                           f"'{cfg.name}'); {how}, or point to it with --set data.index=PATH")
    return path


def find_prototypes(cfg: Config, index: str | Path | None = None):
    """``(prototypes [K, C] float32, prompts | None, source path)`` from ``cfg.vocab.prototypes``
    or else the index directory's ``prototypes.pt``; ``(None, None, None)`` when neither
    exists."""
    candidates = []
    if cfg.vocab.prototypes:
        p = Path(cfg.vocab.prototypes)
        if not p.is_file():
            raise GausstrError(f"text prototypes '{p}' not found (config vocab.prototypes); "
                               "make them with `gausstr prepare text` or leave the key empty "
                               "to use the dataset's prototypes.pt")
        candidates.append(p)
    idx = Path(index or cfg.data.index)
    candidates.append(idx / "prototypes.pt")
    for p in candidates:
        if p.is_file():
            protos, prompts = _load_prototypes(p)
            return torch.as_tensor(protos, dtype=torch.float32), prompts, p
    return None, None, None


def _load_prototypes(path: Path):
    try:
        from ..vocab import load_prototypes
    except ImportError:  # gausstr.vocab not available: read the agreed file format directly
        import numpy as np

        try:
            obj = (np.load(path) if path.suffix == ".npy"
                   else torch.load(path, map_location="cpu", weights_only=True))
        except Exception as e:
            raise GausstrError(f"text prototypes {path} cannot be read ({type(e).__name__})"
                               ) from None
        if isinstance(obj, dict):
            return torch.as_tensor(obj["prototypes"]), obj.get("prompts")
        return torch.as_tensor(obj), None
    return load_prototypes(path)


def replace_section(cfg: Config, section: str, **changes) -> Config:
    return dataclasses.replace(cfg, **{section: dataclasses.replace(getattr(cfg, section),
                                                                    **changes)})
