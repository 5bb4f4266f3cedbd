"""The allowed value of every config key (:func:`validate_config`), checked when a config
loads: ranges per key (``_RULES``) and the rules across keys (``model.render.far >
model.render.near``, a voxel volume that :func:`volume_problem` accepts, prompt groups that
:mod:`gausstr.prompt_groups` parses, no tensor past what torch can index: :func:`gausstr.budget.
config_overflow`). The one place each rule lives; :mod:`gausstr.config` and the occupancy
decision (:mod:`gausstr.vocab`) ask it. A rule's check returns True (allowed), False (not:
the rule's description says what is) or a string (not: the string says why).

Integer keys have an upper bound too: :data:`INT_MAX` (``2**63 - 1``, the largest count or seed
torch holds in its 64-bit integers; :mod:`gausstr.budget`'s) unless a tighter one is clear.
Values quoted in messages go through :func:`short` (:mod:`gausstr.quoting`: a few hundred
characters at most, whatever the value's size)."""

from __future__ import annotations

import math
from typing import Any

from .budget import INT_MAX
from .classes import OCC3D_RANGE
from .errors import ConfigError
from .quoting import short

__all__ = ["validate_config", "validate_section", "volume_problem", "short", "INT_MAX"]


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _int(lo: int, hi: int = INT_MAX, why: str = "torch's 64-bit integers hold no more"):
    """An integer in ``lo .. hi`` (``why``: the reason of the upper bound, said when it is
    passed)."""
    desc = {1: "positive (an integer >= 1)", 0: "0 or more (an integer)"}.get(lo,
                                                                            f"an integer >= {lo}")

    def ok(v):
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            return False
        return True if v <= hi else f"must be at most {hi} ({why})"
    return ok, desc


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


def _int_list(n: int | None, lo: int, what: str, hi: int = INT_MAX):
    def ok(v):
        return (isinstance(v, list) and (n is None or len(v) == n)
                and all(isinstance(x, int) and not isinstance(x, bool) and lo <= x <= hi
                        for x in v))
    return ok, what


def _groups(v):
    """``vocab.groups``: what :meth:`gausstr.prompt_groups.Vocabulary.from_config` reads (its
    own parser, :func:`gausstr.prompt_groups.groups_problem`; a YAML path is read when used)."""
    if not v:
        return True  # the authors' 16 groups (nothing to parse, torch not imported)
    from .prompt_groups import groups_problem

    problem = groups_problem(v)
    return True if problem is None else problem


# key -> (check, description of the allowed values); every key whose value has a range
_RULES: dict[str, tuple] = {
    "seed": _int(0, INT_MAX, "torch.manual_seed takes a 64-bit seed"),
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
    "inference.draws": _int(1),
    "inference.depth_refine": _num(0),
    "inference.scale": _num(0, lo_open=True),
    "inference.query_scale": ((lambda v: v is None or _num(0, lo_open=True)[0](v)),
                          "null (the occupancy's inference.scale) or a finite number > 0"),
    "inference.depth_sample": _choice("bilinear", "nearest"),
    "model.num_heads": _int(1),
    "model.quirks.self_attn_heads": _int(0),
    "model.num_levels": _int(1),
    "model.num_points": _int(1),
    "model.ffn_dim": _int(1),
    "model.dropout": _num(0, 1, hi_open=True),
    "model.depth_max": _num(0, lo_open=True),
    "model.scale_range": _num(0),
    "model.scale_factor": _num(0, lo_open=True),
    "model.quirks.scale_focal": _choice("original", "augmented"),
    "train.extensions.depth_render": _choice("accumulated", "expected"),
    "train.extensions.alpha_loss_weight": _num(0),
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
    "vocab.groups": (_groups, "[] (the authors' 16 groups), a list of {label: <Occ3D label>, "
                     "prompts: [...]} mappings or 'prompt|prompt=label' strings, or one YAML "
                     "path"),
    "data.image_size": _int_list(2, 1, "two positive integers [H, W] (pixels)"),
    "data.resize": _num(0, lo_open=True),
    "data.extensions.adjacent": _int_list(None, -(2**31), "a list of integer frame offsets, "
                                          "e.g. [-1, 1]", 2**31),
    "data.batch_size": _int(1),
    "data.num_workers": _int(0, 1024, "worker processes; one or two per CPU core is plenty"),
    "train.epochs": _int(1),
    "train.max_iters": _int(0),
    "train.lr": _num(0, lo_open=True),
    "train.weight_decay": _num(0),
    "train.warmup_iters": _int(0),
    "train.warmup_ratio": _num(0, 1),
    "train.lr_steps": _int_list(None, 0, "a list of epochs (integers >= 0), e.g. [16]",
                                2**62),
    "train.grad_clip": _num(),
    "train.amp": ((lambda v: isinstance(v, bool) or v in ("bfloat16", "float16")),
                  "true (CUDA only), false, bfloat16 or float16"),
    "train.accumulate": _int(1),
    "train.forward_batch": _int(0),
    "train.log_interval": _int(0),
    "train.checkpoint_interval": _int(0),
    "train.keep_checkpoints": _int(0),
    "train.extensions.lifted_loss_weight": _num(0),
    "train.extensions.lifted_feat_weight": _num(0),
    "train.extensions.lifted_free_weight": _num(0),
    "train.extensions.lifted_stride": _int(1),
    "train.extensions.lifted_free_offsets": ((lambda v: isinstance(v, list) and all(
        _is_num(x) and math.isfinite(x) and x > 0 for x in v)),
        "a list of distances in metres (> 0), e.g. [1.0, 2.0]"),
    "train.extensions.temporal_weight": _num(0),
    "eval.mask": _choice("camera", "lidar", "both", "none"),
    "eval.batch_size": _int(1),
    "train.extensions.aux_layers": _choice("all", "last"),
    "train.labels.ce_weight": _num(0),
    "train.labels.lovasz_weight": _num(0),
    "train.labels.mask": _choice("camera", "lidar", "both", "none"),
    "train.labels.class_weighting": _choice("none", "frequency"),
    "train.labels.fraction": _num(0, 1, lo_open=True),
    "train.labels.scenes": ((lambda v: isinstance(v, list) and all(
        isinstance(x, str) and x for x in v)), "a list of scene names, e.g. [scene-0061]"),
    "train.labels.subset_seed": _int(0),
}


def _get(cfg, key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        node = getattr(node, part)
    return node


def _bad(key: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(f"config key {key}={short(value)}: must be {allowed}; fix it in the "
                       f"config file or with --set {key}=...")


def _check(key: str, value: Any, ok, allowed: str) -> None:
    """Raise :func:`_bad` unless ``ok(value)`` is True (a string result: the reason)."""
    result = ok(value)
    if result is True:
        return
    if isinstance(result, str) and result:
        raise ConfigError(f"config key {key}={short(value)}: {result}; fix it in the config "
                          f"file or with --set {key}=...")
    raise _bad(key, value, allowed)


def volume_problem(vol_range: Any, voxel_size: Any, where: str = "vocab") -> str | None:
    """What is wrong with a voxel volume, or None: ``vol_range`` must be 6 finite numbers
    ``[x_min, y_min, z_min, x_max, y_max, z_max]`` (metres) with each min below its max, and
    ``voxel_size`` (metres) a finite number > 0 that divides every extent into a whole number
    of voxels. The one place this rule is checked (the config and the occupancy decision both
    ask it); ``where`` names the section in the message."""
    vr = list(vol_range) if isinstance(vol_range, (list, tuple)) else vol_range
    if (not isinstance(vr, list) or len(vr) != 6
            or not all(_is_num(x) and math.isfinite(x) for x in vr)):
        return (f"key {where}.vol_range={short(vol_range)}: must be 6 finite numbers [x_min, y_min, "
                f"z_min, x_max, y_max, z_max] (metres; Occ3D: {list(OCC3D_RANGE)})")
    for a in range(3):
        if not vr[a + 3] > vr[a]:
            return (f"key {where}.vol_range={vr}: must be a range with {'xyz'[a]}_min < "
                    f"{'xyz'[a]}_max ({vr[a]:g} is not below {vr[a + 3]:g})")
    if not (_is_num(voxel_size) and math.isfinite(voxel_size) and voxel_size > 0):
        return (f"key {where}.voxel_size={short(voxel_size)}: must be a finite number of metres "
                "> 0 (Occ3D: 0.4)")
    total = 1
    for a in range(3):
        extent = vr[a + 3] - vr[a]
        n = extent / voxel_size if math.isfinite(extent) else math.inf
        if not n < INT_MAX:  # inf / huge: no whole number of voxels a tensor could hold
            return (f"key {where}.voxel_size={voxel_size!r}: gives {n:.3g} voxels on "
                    f"{'xyz'[a]} over {where}.vol_range, more than a tensor holds; raise "
                    f"{where}.voxel_size or shrink {where}.vol_range (Occ3D: 0.4 m)")
        total *= max(1, round(n))
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            return (f"key {where}.voxel_size={voxel_size!r}: must divide the extent of "
                    f"{where}.vol_range on {'xyz'[a]} ({extent:g} m gives {n:.3f} voxels); "
                    "choose a voxel size that gives a whole number of voxels (Occ3D: 0.4 m)")
    if total > INT_MAX:
        return (f"key {where}.voxel_size={voxel_size!r}: the grid over {where}.vol_range has "
                f"{total:.3g} voxels, more than a tensor holds (2**63 - 1); raise "
                f"{where}.voxel_size or shrink {where}.vol_range (Occ3D: 0.4 m)")
    return None


def validate_section(section: Any, name: str) -> None:
    """Check the keys of one section (``name`` ``"model"``: a :class:`ModelConfig`) against
    the same rules as :func:`validate_config`; raises :class:`ConfigError` naming the key."""
    for key, (ok, allowed) in _RULES.items():
        if key.startswith(name + "."):
            _check(key, _get(section, key[len(name) + 1:]), ok, allowed)


def validate_config(cfg):
    """Check every value of ``cfg`` (a :class:`gausstr.config.Config`) against its allowed
    range; returns ``cfg``.

    Raises:
        ConfigError: naming the first key out of range and the values it allows.
    """
    for key, (ok, allowed) in _RULES.items():
        _check(key, _get(cfg, key), ok, allowed)
    r = cfg.model.render
    if not r.far > r.near:
        raise _bad("model.render.far", r.far, f"> model.render.near ({r.near:g} m)")
    problem = volume_problem(cfg.vocab.vol_range, cfg.vocab.voxel_size)
    if problem:
        raise ConfigError(f"config {problem}; fix it in the config file or with --set")
    from .budget import config_overflow  # the sizes no machine holds (not this machine's memory)

    config_overflow(cfg)
    return cfg


