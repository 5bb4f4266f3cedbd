"""Typed configuration: dataclasses filled from YAML presets plus dotted overrides.

``load_config("demo")`` reads ``gausstr/configs/demo.yaml`` (the repository's ``configs/``
folder); ``load_config("path/to/run.yaml")`` reads any file. A YAML file may start from another
with ``base: <preset or path>``. Overrides are ``"section.key=value"`` strings whose values are
parsed as YAML (``model.num_queries=200``, ``train.lr_steps=[16]``, ``data.root=/data``);
:func:`with_overrides` applies the same to a loaded config. :func:`model_config_diff` names the
architecture keys in which two configs differ (is a checkpoint the network a config describes?).

Every key is checked: an unknown key, a value of the wrong type or a missing file raises
:class:`gausstr.errors.ConfigError` naming the key or the path; then :func:`validate_config`
checks every value against its allowed range (``train.lr > 0``, ``data.image_size`` two positive
integers, a ``vocab.voxel_size`` that divides ``vocab.vol_range``, ...), so a config that loads
is one the rest of the package can run.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import yaml

from .classes import OCC3D_RANGE
from .errors import ConfigError

__all__ = [
    "Config", "ModelConfig", "RenderConfig", "VocabConfig", "DataConfig", "TrainConfig",
    "EvalConfig", "load_config", "with_overrides", "model_config_diff", "config_from_dict",
    "config_to_dict", "save_config", "preset_names", "validate_config", "PRESET_DIR",
]

PRESET_DIR = Path(__file__).resolve().parent / "configs"



@dataclass
class ViTConfig:
    """The DINOv2 ViT used as a frozen backbone (``model.feature_source: dinov2``)."""

    embed_dim: int = 768
    depth: int = 12
    num_heads: int = 12
    mlp_ratio: float = 4.0
    patch_size: int = 14
    num_registers: int = 4
    pretrained_size: int = 518  # the image size the checkpoint's position embedding was made for
    checkpoint: str = ""  # local state-dict file in facebookresearch/dinov2's key layout
    interpolate_antialias: bool = True  # pos-embed interpolation of the _reg hub models
    interpolate_offset: float = 0.0  # (older non-register models: False, 0.1)


@dataclass
class RenderConfig:
    """Splatting of Gaussians into the cameras (``gausstr.render``)."""

    backend: str = "auto"  # auto | torch | gsplat
    near: float = 0.1  # metres
    far: float = 100.0  # metres
    tile_size: int = 16  # pixels
    chunk_tiles: int = 0  # 0: the backend chooses
    chunk_channels: int = 0  # 0: all channels at once


@dataclass
class ModelConfig:
    """The GaussTR network (``gausstr.model``)."""

    feature_source: str = "precomputed"  # precomputed | dinov2
    feature_dim: int = 768  # width C of the VFM features (768 Talk2DINO, 512 FeatUp)
    patch_size: int = 14  # pixels per feature-map cell
    vit: ViTConfig = field(default_factory=ViTConfig)
    embed_dim: int = 256
    neck_channels: int = 256
    num_layers: int = 3
    num_queries: int = 300  # per view
    num_heads: int = 8  # heads of the deformable cross-attention
    self_attn_heads: int = 0  # heads of the decoder's self-attention (0: same as num_heads)
    num_levels: int = 4
    num_points: int = 4
    ffn_dim: int = 2048
    dropout: float = 0.1
    global_self_attention: bool = False  # False: self-attention within each view (published)
    reapply_regression: bool = True  # the authors' quirk: regress_head once more on the normed output (model/head.py)
    depth_max: float = 51.2  # metres; depth maps are clamped to this
    # scale = (1 + scale_range * sigmoid) * s * scale_factor / f_x, s = the sampled depth
    scale_range: float = 15.0
    scale_factor: float = 7.5
    scale_focal: str = "original"  # f_x of the scale rule: original cam2img (authors) | augmented
    pca_dim: int = 128  # 0 disables the PCA reduction of the feature loss
    feat_loss_weight: float = 5.0
    depth_loss_weight: float = 1.0
    l1_loss_weight: float = 0.2
    seg_classes: int = 0  # 0: no auxiliary segmentation head (FeatUp config: 26)
    seg_loss_weight: float = 1.0
    # beyond the paper, inference only: the occupancy of N draws of random reference points
    # averaged (their Gaussians together, opacities / N); 1 = the paper's single draw
    test_draws: int = 1
    # beyond the paper, inference only (1 = the paper): the mean's depth d0 * (1 + k * dd) with
    # k = test_depth_refine, and every scale times test_scale
    test_depth_refine: float = 1.0
    test_scale: float = 1.0
    # beyond the paper, inference only: the factor on the scales of the Gaussians that the
    # open-vocabulary queries voxelise (query pictures, `gausstr query`, the query hit rates);
    # null: the occupancy's own (test_scale). A shrink that sharpens the occupancy can push a
    # thin object's few Gaussians below the density threshold, so its query finds nothing
    query_scale: float | None = None
    # beyond the paper, inference only: how the depth map is sampled at each Gaussian's point,
    # bilinear (the paper) | nearest (the pixel's own depth: no point lands between a thin
    # object and the background behind it)
    test_depth_sample: str = "bilinear"
    render: RenderConfig = field(default_factory=RenderConfig)
    # beyond the paper (off in the paper presets): a Gaussian's feature = the VFM feature map
    # sampled at its 2D point + a gated residual of feature_head (model/head.py)
    feature_lift: bool = False
    # beyond the paper (the paper: "accumulated"): the depth the depth loss compares on pixels
    # with a valid target. "accumulated": sum(w_i z_i) (the authors'; below the surface's depth
    # wherever alpha < 1, so the learned dd pushes Gaussians behind surfaces to make up for it);
    # "expected": sum(w_i z_i) / alpha. Sky / invalid pixels keep the accumulated depth
    # (its target 1e-3 is what keeps the sky empty)
    depth_render: str = "accumulated"
    alpha_loss_weight: float = 1.0  # with depth_render "expected": weight of mean |alpha - surface|


@dataclass
class VocabConfig:
    """Open-vocabulary inference: prompts, text prototypes and the occupancy decision."""

    prototypes: str = ""  # file of text prototypes [K, C] (.pt / .npy); "" -> the dataset's
    # [] -> the authors' 16 groups (gausstr.classes.DEFAULT_GROUPS); else a list of {label, prompts} mappings or "a|b=label"
    # strings, or one YAML path (see gausstr.vocab.Vocabulary.from_config)
    groups: list = field(default_factory=list)
    vol_range: list = field(default_factory=lambda: list(OCC3D_RANGE))
    voxel_size: float = 0.4  # metres
    density_threshold: float = 0.04
    denoise: bool = True
    denoise_threshold: float = 0.1
    denoise_temperature: float = 100.0
    filter_gaussians: bool = False  # Talk2DINO config: True
    filter_opacity: float = 0.6
    filter_scale: float = 1.5e-2
    memory_cap_mb: int = 512


@dataclass
class DataConfig:
    """Where the data lives and how images are augmented (``gausstr.data``)."""

    index: str = "data/demo"  # index directory written by `gausstr synth` / `gausstr prepare`
    dataroot: str = ""  # base of the index's relative paths ("" -> the index's own dataroot)
    occ_root: str = ""  # Occ3D gts/ ("" -> paths as written in the index)
    depth_dir: str = ""  # per-image depth .npy ("" -> the index's own)
    feature_dir: str = ""  # per-image feature .npy ("" -> the index's own)
    seg_dir: str = ""  # per-image auxiliary masks ("" -> none)
    train_split: str = "train"
    val_split: str = "val"
    image_size: list = field(default_factory=lambda: [504, 896])  # network input (H, W), pixels
    resize: float = 0.56  # resize factor of the original image before the crop
    random_crop: bool = True  # random horizontal crop offset in training (centred at test)
    flip: bool = False
    # neighbouring frames to load with each sample, as offsets in the scene (e.g. [-1, 1]);
    # images + poses relative to the key frame land in Batch.meta[i]["adjacent"]
    adjacent: list = field(default_factory=list)
    # also load the adjacent frames' depth and feature maps (train.temporal_weight,
    # train.lifted_adjacent need them)
    adjacent_maps: bool = False
    batch_size: int = 1  # frames per process
    num_workers: int = 0


@dataclass
class TrainConfig:
    """Optimisation (``gausstr.engine``)."""

    epochs: int = 24
    max_iters: int = 0  # > 0 stops after this many optimizer steps
    lr: float = 2e-4
    weight_decay: float = 5e-3
    warmup_iters: int = 200
    warmup_ratio: float = 1e-3
    lr_steps: list = field(default_factory=lambda: [16])  # epochs where lr is multiplied by 0.1
    grad_clip: float = 35.0
    accumulate: int = 1
    # frames per forward pass: 1 gives per-frame losses (the reference ran 1 frame per GPU) and
    # makes results independent of how the global batch is split over processes; 0: whole batch
    forward_batch: int = 1
    amp: bool = True  # mixed precision on CUDA (ignored on CPU)
    log_interval: int = 10
    checkpoint_interval: int = 500  # iterations
    keep_checkpoints: int = 2
    # --- beyond the paper (all off in the paper presets; gausstr.model.lifted_loss / temporal)
    # 3D loss through the voxelizer: the Gaussians' voxelised density / features against the
    # lifted pseudo-occupancy of the frame's own depth + features (no ground truth); 0: off
    lifted_loss_weight: float = 0.0
    lifted_feat_weight: float = 1.0  # its feature (cosine) term, relative to its density term
    lifted_free_weight: float = 1.0  # its free-space part, relative to its occupied part
    lifted_adjacent: bool = False  # accumulate the pseudo-occupancy over data.adjacent frames
    lifted_stride: int = 1  # pixel stride of the lifted occupied voxels (free space: 2x)
    # more free-space samples at these distances (metres) in front of each surface, beside
    # the fractions of its depth (gausstr.lifting.pseudo_occupancy's free_offsets); []: none
    lifted_free_offsets: list[float] = field(default_factory=list)
    # temporal rendering: each frame's Gaussians rendered into the data.adjacent frames'
    # cameras (static scene), the same feature / depth losses there, times this; 0: off
    temporal_weight: float = 0.0
    aux_layers: str = "all"  # decoder layers the two losses above apply to: all | last


@dataclass
class EvalConfig:
    """Evaluation (``gausstr.metrics``)."""

    mask: str = "camera"  # camera | lidar | both | none
    batch_size: int = 1


@dataclass
class Config:
    name: str = "custom"
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    model: ModelConfig = field(default_factory=ModelConfig)
    vocab: VocabConfig = field(default_factory=VocabConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# ---------------------------------------------------------------------------------------------


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _resolve(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise ConfigError(f"config file not found: {p} (give a YAML path or one of the "
                              f"presets: {', '.join(preset_names())})")
        return p
    preset = PRESET_DIR / f"{name_or_path}.yaml"
    if not preset.is_file():
        raise ConfigError(f"unknown config preset '{name_or_path}' (presets: "
                          f"{', '.join(preset_names())}; or give a path to a YAML file)")
    return preset


def _read_yaml(path: Path, seen: tuple = ()) -> dict:
    if path.resolve() in seen:
        raise ConfigError(f"config {path}: 'base' chain loops back to itself")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config {path} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be a mapping of sections, got {type(data).__name__}")
    base = data.pop("base", None)
    if base is None:
        return data
    local = path.parent / str(base)
    base_path = local if local.is_file() else _resolve(base)
    merged = _read_yaml(base_path, seen + (path.resolve(),))
    return _deep_merge(merged, data)


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = v
    return out


def _check_type(value: Any, tp: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    if origin in (Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _check_type(value, a, key)
            except ConfigError:
                pass
        raise ConfigError(f"config key '{key}': expected {tp}, got {value!r}")
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{key}': expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}': expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # PyYAML reads "5e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key '{key}': expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}': expected a string, got {value!r}")
        return value
    if tp is list or origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}': expected a list, got {value!r}")
        return list(value)
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}': expected a mapping, got {value!r}")
        return dict(value)
    return value


def _build(cls: type, data: dict, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.')}': expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            raise ConfigError(f"unknown config key '{prefix}{k}' (known keys of "
                              f"'{prefix.rstrip('.') or 'config'}': {', '.join(sorted(names))})")
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        tp = hints[f.name]
        v = data[f.name]
        if dataclasses.is_dataclass(tp):
            kwargs[f.name] = _build(tp, v, f"{prefix}{f.name}.")
        else:
            kwargs[f.name] = _check_type(v, tp, f"{prefix}{f.name}")
    return cls(**kwargs)


def config_from_dict(data: dict) -> Config:
    """Build a :class:`Config` from a nested dict, checking every key, type and value
    (:func:`validate_config`)."""
    return validate_config(_build(Config, data, ""))


# ---------------------------------------------------------------------------------------------
# value ranges


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _int(lo: int):
    """An integer >= ``lo``."""
    desc = {1: "positive (an integer >= 1)", 0: "0 or more (an integer)"}.get(lo,
                                                                            f"an integer >= {lo}")
    return (lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= lo), desc


def _num(lo: float | None = None, hi: float | None = None, lo_open: bool = False,
         hi_open: bool = False):
    """A finite number in the interval ``lo .. hi`` (open ends where asked)."""
    def ok(v):
        if not _is_num(v) or not math.isfinite(v):
            return False
        if lo is not None and (v <= lo if lo_open else v < lo):
            return False
        return not (hi is not None and (v >= hi if hi_open else v > hi))
    if lo is not None and hi is not None:
        desc = (f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}")
    elif lo is not None:
        desc = f"a finite number {'>' if lo_open else '>='} {lo:g}"
    else:
        desc = "a finite number"
    return ok, desc


def _choice(*options: str):
    return (lambda v: v in options), "one of " + ", ".join(options)


def _int_list(n: int | None, lo: int, what: str):
    def ok(v):
        return (isinstance(v, list) and (n is None or len(v) == n)
                and all(isinstance(x, int) and not isinstance(x, bool) and x >= lo for x in v))
    return ok, what


# key -> (check, description of the allowed values); every key whose value has a range
_RULES: dict[str, tuple] = {
    "model.feature_source": _choice("precomputed", "dinov2"),
    "model.feature_dim": _int(1),
    "model.patch_size": _int(1),
    "model.vit.embed_dim": _int(1),
    "model.vit.depth": _int(1),
    "model.vit.num_heads": _int(1),
    "model.vit.mlp_ratio": _num(0, lo_open=True),
    "model.vit.patch_size": _int(1),
    "model.vit.num_registers": _int(0),
    "model.vit.pretrained_size": _int(1),
    "model.vit.interpolate_offset": _num(),
    "model.embed_dim": _int(1),
    "model.neck_channels": _int(1),
    "model.num_layers": _int(1),
    "model.num_queries": _int(1),
    "model.test_draws": _int(1),
    "model.test_depth_refine": _num(0),
    "model.test_scale": _num(0, lo_open=True),
    "model.query_scale": ((lambda v: v is None or _num(0, lo_open=True)[0](v)),
                          "null (the occupancy's model.test_scale) or a finite number > 0"),
    "model.test_depth_sample": _choice("bilinear", "nearest"),
    "model.num_heads": _int(1),
    "model.self_attn_heads": _int(0),
    "model.num_levels": _int(1),
    "model.num_points": _int(1),
    "model.ffn_dim": _int(1),
    "model.dropout": _num(0, 1, hi_open=True),
    "model.depth_max": _num(0, lo_open=True),
    "model.scale_range": _num(0),
    "model.scale_factor": _num(0, lo_open=True),
    "model.scale_focal": _choice("original", "augmented"),
    "model.depth_render": _choice("accumulated", "expected"),
    "model.alpha_loss_weight": _num(0),
    "model.pca_dim": _int(0),
    "model.feat_loss_weight": _num(0),
    "model.depth_loss_weight": _num(0),
    "model.l1_loss_weight": _num(0),
    "model.seg_classes": _int(0),
    "model.seg_loss_weight": _num(0),
    "model.render.backend": _choice("auto", "torch", "gsplat"),
    "model.render.near": _num(0, lo_open=True),
    "model.render.far": _num(0, lo_open=True),
    "model.render.tile_size": _int(1),
    "model.render.chunk_tiles": _int(0),
    "model.render.chunk_channels": _int(0),
    "vocab.voxel_size": _num(0, lo_open=True),
    "vocab.density_threshold": _num(0),
    "vocab.denoise_threshold": _num(0),
    "vocab.denoise_temperature": _num(0, lo_open=True),
    "vocab.filter_opacity": _num(0, 1),
    "vocab.filter_scale": _num(0),
    "vocab.memory_cap_mb": _int(1),
    "data.image_size": _int_list(2, 1, "two positive integers [H, W] (pixels)"),
    "data.resize": _num(0, lo_open=True),
    "data.adjacent": _int_list(None, -(2**31), "a list of integer frame offsets, e.g. [-1, 1]"),
    "data.batch_size": _int(1),
    "data.num_workers": _int(0),
    "train.epochs": _int(1),
    "train.max_iters": _int(0),
    "train.lr": _num(0, lo_open=True),
    "train.weight_decay": _num(0),
    "train.warmup_iters": _int(0),
    "train.warmup_ratio": _num(0, 1),
    "train.lr_steps": _int_list(None, 0, "a list of epochs (integers >= 0), e.g. [16]"),
    "train.grad_clip": _num(),
    "train.accumulate": _int(1),
    "train.forward_batch": _int(0),
    "train.log_interval": _int(0),
    "train.checkpoint_interval": _int(0),
    "train.keep_checkpoints": _int(0),
    "train.lifted_loss_weight": _num(0),
    "train.lifted_feat_weight": _num(0),
    "train.lifted_free_weight": _num(0),
    "train.lifted_stride": _int(1),
    "train.lifted_free_offsets": ((lambda v: isinstance(v, list) and all(
        _is_num(x) and math.isfinite(x) and x > 0 for x in v)),
        "a list of distances in metres (> 0), e.g. [1.0, 2.0]"),
    "train.temporal_weight": _num(0),
    "eval.mask": _choice("camera", "lidar", "both", "none"),
    "eval.batch_size": _int(1),
}


def _get(cfg: Config, key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def _bad(key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(f"config key {key}={value!r}: must be {allowed}; fix it in the config "
                       f"file or with --set {key}=...")


def validate_config(cfg: Config) -> Config:
    """Check every value of ``cfg`` against its allowed range; returns ``cfg``.

    Raises:
        ConfigError: naming the first key out of range and the values it allows.
    """
    for key, (ok, allowed) in _RULES.items():
        value = _get(cfg, key)
        if not ok(value):
            raise _bad(key, value, allowed)
    r = cfg.model.render
    if not r.far > r.near:
        raise _bad("model.render.far", r.far, f"> model.render.near ({r.near:g} m)")
    v = cfg.vocab
    vr = v.vol_range
    if (not isinstance(vr, list) or len(vr) != 6
            or not all(_is_num(x) and math.isfinite(x) for x in vr)):
        raise _bad("vocab.vol_range", vr, "6 finite numbers [x_min, y_min, z_min, x_max, "
                                          "y_max, z_max] (metres)")
    for a in range(3):
        lo, hi = vr[a], vr[a + 3]
        if not hi > lo:
            raise _bad("vocab.vol_range", vr, f"a range with {'xyz'[a]}_min < {'xyz'[a]}_max")
        n = (hi - lo) / v.voxel_size
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ConfigError(f"config key vocab.voxel_size={v.voxel_size!r}: must divide the "
                              f"extent of vocab.vol_range on {'xyz'[a]} ({hi - lo:g} m gives "
                              f"{n:.3f} voxels); choose a voxel size that gives a whole number "
                              "of voxels")
    return cfg


def config_to_dict(cfg: Config) -> dict:
    """Plain nested dict (YAML / JSON / ``torch.save(weights_only=True)`` safe)."""
    return dataclasses.asdict(cfg)


def _parse_override(item: str) -> tuple[str, Any]:
    """``"a.b=value"`` -> ``("a.b", value parsed as YAML)``."""
    if "=" not in item:
        raise ConfigError(f"override '{item}' must look like section.key=value")
    key, raw = item.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw.strip() != "" else ""
    except yaml.YAMLError:
        value = raw
    return key.strip(), value


def _key_fields(key: str, item: str) -> list[tuple[str, Any]]:
    """``[(field name, field type), ...]`` along the dotted ``key`` from :class:`Config` (the
    last one a value, the others sections); a :class:`ConfigError` naming the key otherwise."""
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"override '{item}': bad key '{key}'")
    fields = []
    cls: Any = Config
    for i, p in enumerate(parts):
        names = {f.name for f in dataclasses.fields(cls)}
        if p not in names:
            raise ConfigError(f"unknown config key '{key}' (no '{p}' in "
                              f"'{'.'.join(parts[:i]) or 'config'}'; known: "
                              f"{', '.join(sorted(names)) or 'none'})")
        tp = typing.get_type_hints(cls)[p]
        if i == len(parts) - 1 and dataclasses.is_dataclass(tp):
            raise ConfigError(f"override '{key}' names a whole section; set its keys instead")
        if i < len(parts) - 1 and not dataclasses.is_dataclass(tp):
            raise ConfigError(f"unknown config key '{key}' ('{'.'.join(parts[:i + 1])}' is "
                              "not a section)")
        fields.append((p, tp))
        cls = tp
    return fields


def _apply_override(data: dict, item: str) -> None:
    key, value = _parse_override(item)
    *sections, (name, _) = _key_fields(key, item)
    node = data
    for section, _ in sections:
        node = node.setdefault(section, {})
    node[name] = value


def _replace(node: Any, names: list[str], value: Any) -> Any:
    first, rest = names[0], names[1:]
    return dataclasses.replace(node, **{first: _replace(getattr(node, first), rest, value)
                                        if rest else value})


def with_overrides(cfg: Config, *overrides: str | tuple[str, Any]) -> Config:
    """A copy of ``cfg`` with ``overrides`` applied (``cfg`` itself is left as it is).

    Each override is a ``"section.key=value"`` string as for :func:`load_config` (the value
    parsed as YAML), or a ``("section.key", value)`` pair whose value is used as given (a path,
    say, that YAML would read otherwise). Values are checked like a config file's: an unknown key,
    a wrong type or a value out of range (:func:`validate_config`) raises :class:`ConfigError`
    naming the key.
    ``with_overrides(cfg, ("data.index", "data/other"))`` is ``cfg`` on another dataset."""
    for item in overrides:
        key, value = item if isinstance(item, tuple) else _parse_override(item)
        fields = _key_fields(key, f"{key}={value}")
        value = _check_type(value, fields[-1][1], key)
        cfg = _replace(cfg, [name for name, _ in fields], value)
    return validate_config(cfg) if overrides else cfg


# model keys that may differ between a checkpoint and the config used to run it
# (test_draws, test_depth_refine, test_scale, query_scale, test_depth_sample: inference only,
# any trained network takes any value)
_MODEL_KEYS_FREE = {"render", "dropout", "vit.checkpoint", "test_draws", "test_depth_refine",
                    "test_scale", "query_scale", "test_depth_sample"}


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def model_config_diff(a: Config, b: Config) -> list[str]:
    """``"model.key: a vs b"`` for every architecture key of ``model`` that differs between
    two configs (render settings, dropout, test_draws and the backbone's file path excluded):
    empty when a checkpoint trained with ``a`` is the network ``b`` describes."""
    fa = _flatten(config_to_dict(a)["model"])
    fb = _flatten(config_to_dict(b)["model"])
    diffs = []
    for k in sorted(set(fa) | set(fb)):
        if k.split(".")[0] in _MODEL_KEYS_FREE or k in _MODEL_KEYS_FREE:
            continue
        if fa.get(k) != fb.get(k):
            diffs.append(f"model.{k}: {fa.get(k)!r} vs {fb.get(k)!r}")
    return diffs


def load_config(name_or_path: str | Path = "demo", overrides: typing.Iterable[str] = ()) -> Config:
    """Load a preset (``"demo"``, ``"gausstr_talk2dino"``, ``"gausstr_featup"``) or a YAML file,
    then apply ``"a.b=value"`` overrides. Raises :class:`ConfigError` naming any bad key, type
    or value (:func:`validate_config`)."""
    data = _read_yaml(_resolve(name_or_path))
    for item in overrides:
        _apply_override(data, item)
    return config_from_dict(data)


def save_config(cfg: Config, path: str | Path) -> None:
    """Write ``cfg`` as YAML atomically (temporary file, then rename)."""
    from .atomic import atomic_write_text

    atomic_write_text(path, yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
