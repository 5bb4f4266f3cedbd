"""Typed configuration: dataclasses filled from YAML presets plus dotted overrides.

``load_config("demo")`` reads ``gausstr/configs/demo.yaml`` (the repository's ``configs/``
folder); ``load_config("path/to/run.yaml")`` reads any file. A YAML file may start from another
with ``base: <preset or path>``. Overrides are ``"section.key=value"`` strings whose values are
parsed as YAML (``model.num_queries=200``, ``train.lr_steps=[16]``, ``data.root=/data``);
:func:`with_overrides` applies the same to a loaded config. :func:`model_config_diff` names the
architecture keys in which two configs differ (is a checkpoint the network a config describes?).

Files and ``--set`` values are read by a bounded YAML reader (:mod:`gausstr.yaml_bounded`:
:func:`load_yaml_file`, :func:`load_yaml_text`, :func:`yaml_value`): an alias bomb, values nested more than 64 deep, a
key given twice, a binary / non-UTF-8 / huge file or a directory is one :class:`ConfigError`
naming the file and line. Every key is checked: an unknown key, a value of the wrong type or a missing file raises
:class:`gausstr.errors.ConfigError` naming the key or the path; then :func:`validate_config`
checks every value against its allowed range (``train.lr > 0``, ``data.image_size`` two positive
integers, a ``vocab.voxel_size`` that divides ``vocab.vol_range``, ...; the rules live in
:mod:`gausstr.config_ranges`), so a config that loads is one the rest of the package can run.

Sections: ``model`` (the paper's network and loss weights; ``model.quirks``: the authors' code
where it departs from the paper's text), ``vocab``, ``data``, ``train``, ``eval``. What goes
beyond the paper lives in the :class:`ExtensionGroup` sections ``model.extensions``,
``train.extensions``, ``data.extensions`` and ``inference``, every default the paper's
behaviour (:func:`extension_keys`, docs/extensions.md). Old flat keys (``model.test_draws``,
``train.lifted_loss_weight``, ...) still load, moved with a note (:mod:`gausstr.config_moves`).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Union

import yaml

from .classes import OCC3D_RANGE
from .config_moves import _NOTED, MOVED_KEYS, migrate_dict, moved_key  # noqa: F401 (re-exported)
from .config_ranges import (  # noqa: F401 (re-exported)
    _RULES,
    _get,
    short,
    validate_config,
    validate_section,
    volume_problem,
)
from .errors import ConfigError
from .yaml_bounded import load_yaml_file, load_yaml_text, yaml_value  # noqa: F401 (re-exported)

__all__ = [
    "Config", "ModelConfig", "RenderConfig", "VocabConfig", "DataConfig", "TrainConfig",
    "EvalConfig", "InferenceConfig", "QuirksConfig", "ModelExtensions", "TrainExtensions",
    "DataExtensions", "LabelSupervision", "ExtensionGroup", "extension_keys", "extension_values", "MOVED_KEYS",
    "migrate_dict", "volume_problem", "load_config", "with_overrides", "model_config_diff",
    "config_from_dict",
    "config_to_dict", "save_config", "preset_names", "validate_config", "PRESET_DIR",
    "load_yaml_file", "load_yaml_text", "yaml_value",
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


class ExtensionGroup:
    """Marker base of the config groups that go beyond the paper (:func:`extension_keys`):
    every field of such a group is an extension, and its default is the paper's behaviour."""


@dataclass
class QuirksConfig:
    """The authors' code where it departs from the paper's text (``model.quirks``). Not
    extensions: every default is the authors' code, which the published numbers came from."""

    self_attn_heads: int = 0  # heads of the decoder's self-attention (0: model.num_heads)
    global_self_attention: bool = False  # False: self-attention within each view (published)
    reapply_regression: bool = True  # regress_head once more on the normed output (model/head.py)
    scale_focal: str = "original"  # f_x of the scale rule: original cam2img (authors) | augmented


@dataclass
class ModelExtensions(ExtensionGroup):
    """Architecture extensions beyond the paper (``model.extensions``; docs/extensions.md)."""

    # a Gaussian's feature = the VFM feature map sampled at its 2D point + a gated residual of
    # feature_head (model/head.py); False: feature_head alone (the paper)
    feature_lift: bool = False


@dataclass
class ModelConfig:
    """The GaussTR network (``gausstr.model``) and the paper's loss weights."""

    feature_source: str = "precomputed"  # precomputed | dinov2
    feature_dim: int = 768  # width C of the VFM features (768 Talk2DINO, 512 FeatUp)
    patch_size: int = 14  # pixels per feature-map cell
    vit: ViTConfig = field(default_factory=ViTConfig)
    embed_dim: int = 256
    neck_channels: int = 256
    num_layers: int = 3
    num_queries: int = 300  # per view
    num_heads: int = 8  # heads of the deformable cross-attention
    num_levels: int = 4
    num_points: int = 4
    ffn_dim: int = 2048
    dropout: float = 0.1
    depth_max: float = 51.2  # metres; depth maps are clamped to this
    # scale = (1 + scale_range * sigmoid) * s * scale_factor / f_x, s = the sampled depth
    scale_range: float = 15.0
    scale_factor: float = 7.5
    pca_dim: int = 128  # 0 disables the PCA reduction of the feature loss
    feat_loss_weight: float = 5.0
    depth_loss_weight: float = 1.0
    l1_loss_weight: float = 0.2
    seg_classes: int = 0  # 0: no auxiliary segmentation head (FeatUp config: 26)
    seg_loss_weight: float = 1.0
    render: RenderConfig = field(default_factory=RenderConfig)
    quirks: QuirksConfig = field(default_factory=QuirksConfig)
    extensions: ModelExtensions = field(default_factory=ModelExtensions)


@dataclass
class InferenceConfig(ExtensionGroup):
    """Test-time options (``inference``), all beyond the paper, shared by ``predict``,
    ``query``, ``eval``, the pictures and the demo (:class:`gausstr.inference.Inference`);
    any trained network takes any value."""

    # the occupancy of N draws of random reference points averaged (their Gaussians together,
    # opacities / N); 1 = the paper's single draw
    draws: int = 1
    # the mean's depth d0 * (1 + depth_refine * dd), and every scale times ``scale``
    depth_refine: float = 1.0
    scale: float = 1.0
    # the factor on the scales of the Gaussians the open-vocabulary queries voxelise (query
    # pictures, `gausstr query`, the query hit rates); null: ``scale``, the occupancy's own
    query_scale: float | None = None
    # how the depth map is sampled at each Gaussian's point: bilinear (the paper) | nearest
    depth_sample: str = "bilinear"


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
class DataExtensions(ExtensionGroup):
    """Data loading beyond the paper (``data.extensions``), for the extension losses."""

    # neighbouring frames to load with each sample, as offsets in the scene (e.g. [-1, 1]);
    # images + poses relative to the key frame land in Batch.meta[i]["adjacent"]
    adjacent: list = field(default_factory=list)
    # also load the adjacent frames' depth and feature maps (train.extensions.temporal_weight,
    # train.extensions.lifted_adjacent need them)
    adjacent_maps: bool = False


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
    batch_size: int = 1  # frames per process
    num_workers: int = 0
    extensions: DataExtensions = field(default_factory=DataExtensions)


@dataclass
class TrainExtensions(ExtensionGroup):
    """Losses beyond the paper (``train.extensions``; gausstr.criterion), all off by default."""

    # the depth the depth loss compares on pixels with a valid target. "accumulated":
    # sum(w_i z_i) (the paper, the authors'); "expected": sum(w_i z_i) / alpha. Sky / invalid
    # pixels keep the accumulated depth (its target 1e-3 is what keeps the sky empty)
    depth_render: str = "accumulated"
    alpha_loss_weight: float = 1.0  # with depth_render "expected": weight of mean |alpha - surface|
    # 3D loss through the voxelizer: the Gaussians' voxelised density / features against the
    # lifted pseudo-occupancy of the frame's own depth + features (no ground truth); 0: off
    lifted_loss_weight: float = 0.0
    lifted_feat_weight: float = 1.0  # its feature (cosine) term, relative to its density term
    lifted_free_weight: float = 1.0  # its free-space part, relative to its occupied part
    lifted_adjacent: bool = False  # accumulate the pseudo-occupancy over data.extensions.adjacent
    lifted_stride: int = 1  # pixel stride of the lifted occupied voxels (free space: 2x)
    # more free-space samples at these distances (metres) in front of each surface, beside
    # the fractions of its depth (gausstr.lifting.pseudo_occupancy's free_offsets); []: none
    lifted_free_offsets: list[float] = field(default_factory=list)
    # temporal rendering: each frame's Gaussians rendered into the data.extensions.adjacent
    # frames' cameras (static scene), the same feature / depth losses there, times this; 0: off
    temporal_weight: float = 0.0
    aux_layers: str = "all"  # decoder layers the 3D and temporal losses apply to: all | last


@dataclass
class LabelSupervision(ExtensionGroup):
    """Occ3D labels in training (``train.labels``; gausstr.model.label_loss), off by default:
    the paper is label-free. Either weight > 0 turns it on: each decoder layer's voxelised
    class probabilities (the inference's voxelizer and vocabulary) against the labels of the
    chosen training scenes; the self-supervised terms stay on every frame."""

    ce_weight: float = 0.0  # cross-entropy of each voxel's label; 0 with lovasz_weight 0: off
    lovasz_weight: float = 0.0  # Lovasz-softmax (the classes present in the frame)
    mask: str = "camera"  # the voxels scored: camera | lidar | both | none (the whole grid)
    # the cross-entropy's class weights: none | frequency (1 / ln(1.02 + the class's share of
    # the labelled voxels of the labelled training frames), mean 1 over the classes seen)
    class_weighting: str = "none"
    fraction: float = 1.0  # share of the training scenes whose labels are used (semi-supervised)
    scenes: list = field(default_factory=list)  # the labelled scenes by name ([]: by fraction)
    subset_seed: int = 0  # seeds which scenes `fraction` picks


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
    # mixed precision: true = on CUDA (bfloat16 where supported, else float16 with the loss
    # scaler; off on CPU) | false | "bfloat16" | "float16" (on any device, CPU included;
    # float16 with the loss scaler)
    amp: bool | str = True
    log_interval: int = 10
    checkpoint_interval: int = 500  # iterations
    keep_checkpoints: int = 2
    extensions: TrainExtensions = field(default_factory=TrainExtensions)
    labels: LabelSupervision = field(default_factory=LabelSupervision)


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
    inference: InferenceConfig = field(default_factory=InferenceConfig)


# ---------------------------------------------------------------------------------------------


def preset_names() -> list[str]:
    return sorted(p.stem for p in PRESET_DIR.glob("*.yaml"))


def _resolve(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if p.is_dir():
            raise ConfigError(f"config {p} is a directory, not a YAML file (give a YAML path or "
                              f"one of the presets: {', '.join(preset_names())})")
        if not p.is_file():
            raise ConfigError(f"config file not found: {p} (give a YAML path or one of the "
                              f"presets: {', '.join(preset_names())})")
        return p
    preset = PRESET_DIR / f"{name_or_path}.yaml"
    if not preset.is_file():
        raise ConfigError(f"unknown config preset '{name_or_path}' (presets: "
                          f"{', '.join(preset_names())}; or give a path to a YAML file)")
    return preset


def _read_yaml(path: Path, seen: tuple = (), via: Path | None = None) -> dict:
    if path.resolve() in seen:
        raise ConfigError(f"config {path}: 'base' chain loops back to itself")
    try:
        data = load_yaml_file(path, "config")
    except ConfigError as e:
        if via is None:
            raise
        raise ConfigError(f"{e} (it is the base of config {via})") from None
    data = {} if data is None else data
    if not isinstance(data, dict):
        raise ConfigError(f"config {path} must be a mapping of sections, got {type(data).__name__}")
    base = data.pop("base", None)
    data = migrate_dict(data, str(path))  # each file's old keys moved before the merge
    if base is None:
        return data
    if not isinstance(base, str) or not base.strip():
        raise ConfigError(f"config {path}: 'base' must be one preset name or YAML path (a "
                          f"string), got {short(base)}")
    local = path.parent / base
    if local.is_dir():
        raise ConfigError(f"config {path}: base '{short(base)[1:-1]}' is a directory ({local}), "
                          "not a YAML file; name the file")
    try:
        base_path = local if local.is_file() else _resolve(base)
    except ConfigError as e:
        raise ConfigError(f"config {path}: base: {e}") from None
    merged = _read_yaml(base_path, seen + (path.resolve(),), path)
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
        raise ConfigError(f"config key '{key}': expected {tp}, got {short(value)}")
    if tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config key '{key}': expected true/false, got {short(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config key '{key}': expected an integer, got {short(value)}")
        return value
    if tp is float:
        if isinstance(value, str):  # PyYAML reads "5e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config key '{key}': expected a number, got {short(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config key '{key}': expected a string, got {short(value)}")
        return value
    if tp is list or origin is list:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"config key '{key}': expected a list, got {short(value)}")
        return list(value)
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"config key '{key}': expected a mapping, got {short(value)}")
        return dict(value)
    return value


def _build(cls: type, data: dict, prefix: str) -> Any:
    if not isinstance(data, dict):
        raise ConfigError(f"config key '{prefix.rstrip('.')}': expected a mapping, got "
                          f"{short(data)}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for k in data:
        if k not in names:
            name = (k if len(k) <= 40 else k[:37] + "...") if isinstance(k, str) else short(k, 40)
            raise ConfigError(f"unknown config key '{prefix}{name}' (known keys of "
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


def config_from_dict(data: dict, where: str = "config") -> Config:
    """Build a :class:`Config` from a nested dict, checking every key, type and value
    (:func:`validate_config`); old flat keys move to their groups (:func:`migrate_dict`,
    ``where`` names the source in its note)."""
    return validate_config(_build(Config, migrate_dict(data, where), ""))


def config_to_dict(cfg: Config) -> dict:
    """Plain nested dict (YAML / JSON / ``torch.save(weights_only=True)`` safe)."""
    return dataclasses.asdict(cfg)


def _extension_keys(cls: type, prefix: str, inside: bool) -> list[str]:
    keys = []
    hints = typing.get_type_hints(cls)
    inside = inside or issubclass(cls, ExtensionGroup)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            keys += _extension_keys(tp, f"{prefix}{f.name}.", inside)
        elif inside:
            keys.append(f"{prefix}{f.name}")
    return keys


def extension_keys() -> list[str]:
    """Every beyond-the-paper key (``"train.extensions.lifted_loss_weight"``, ...): the fields
    of the :class:`ExtensionGroup` sections of :class:`Config`, in declaration order. The one
    list tests, the converter's refusal and docs/extensions.md are checked against."""
    return _extension_keys(Config, "", False)


def extension_values(cfg: Config) -> dict[str, Any]:
    """``{key: value}`` of every extension key of ``cfg`` that is not at its default (the
    paper's behaviour): empty for a config that is the paper's method."""
    default = Config()
    return {k: _get(cfg, k) for k in extension_keys() if _get(cfg, k) != _get(default, k)}


def _parse_override(item: str) -> tuple[str, Any]:
    """``"a.b=value"`` -> ``("a.b", value parsed as YAML)``."""
    if "=" not in item:
        raise ConfigError(f"override {short(item)} must look like section.key=value")
    key, raw = item.split("=", 1)
    key = moved_key(key.strip())
    return key.strip(), yaml_value(raw, f"override {short(key.strip(), 80)}")


def _key_fields(key: str, item: str) -> list[tuple[str, Any]]:
    """``[(field name, field type), ...]`` along the dotted ``key`` from :class:`Config` (the
    last one a value, the others sections); a :class:`ConfigError` naming the key otherwise."""
    parts = key.split(".")
    if not all(parts):
        raise ConfigError(f"override {short(item)}: bad key {short(key, 80)}")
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
        key = moved_key(key)
        fields = _key_fields(key, f"{key}={value}")
        value = _check_type(value, fields[-1][1], key)
        cfg = _replace(cfg, [name for name, _ in fields], value)
    return validate_config(cfg) if overrides else cfg


# model keys that may differ between a checkpoint and the config used to run it
_MODEL_KEYS_FREE = {"render", "dropout", "vit.checkpoint"}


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
    two configs (render settings, dropout and the backbone's file path excluded; the test-time
    options are the ``inference`` section, not ``model``): empty when a checkpoint trained with
    ``a`` is the network ``b`` describes."""
    fa = _flatten(config_to_dict(a)["model"])
    fb = _flatten(config_to_dict(b)["model"])
    diffs = []
    for k in sorted(set(fa) | set(fb)):
        if k.split(".")[0] in _MODEL_KEYS_FREE or k in _MODEL_KEYS_FREE:
            continue
        if fa.get(k) != fb.get(k):
            diffs.append(f"model.{k}: {short(fa.get(k))} vs {short(fb.get(k))}")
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
