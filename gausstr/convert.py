"""Convert the authors' released (mmengine / mmdet3d plugin) checkpoints to gausstr and back,
without any ``mm*`` package.

Official checkpoint file: a ``torch.save``d dict ``{"meta", "state_dict", "message_hub",
"optimizer", "param_schedulers"}`` (or a bare state dict). It is read with a *restricted
unpickler* (:func:`read_official`): only tensors, storages, dtypes and plain containers are
rebuilt; every other class (mmengine's ``HistoryBuffer`` / ``MessageHub``, numpy scalars and
arrays, ...) becomes an inert :class:`Opaque` placeholder (or, with ``unknown="refuse"``, a
:class:`GausstrError` naming it). No module named in the file is ever imported, and state
(pickle BUILD, item assignment) is only set on the file's own containers and placeholders, so
a crafted file cannot alter a function or class of torch / gausstr (:mod:`gausstr.safe_pickle`).

Key mapping official -> gausstr (:func:`official_to_ours`; our modules have the official
parameter names and shapes, so most keys map 1:1):

* ``neck.*``, ``decoder.*`` (``layers.N.{cross_attn, self_attn.attn (packed in_proj),
  ffn.layers, norms}``, ``ref_point_head``, ``norm``), ``query_embeds.weight``,
  ``gauss_heads.N.{opacity,feature,scale,regress,segment}_head.layers.*``: same names;
* ``backbone.<dinov2 hub key>`` -> ``backbone.vit.<key>`` (chunked ``blocks.C.I.`` ->
  ``blocks.I.``);
* ``gauss_heads.N.text_proto_embeds`` ``[C, K]`` -> the checkpoint's text prototypes
  ``[K, C]`` (the last head's), with the reference's 21 prompts (``DEFAULT_PROMPTS``);
* ``gauss_heads.N.voxelizer.{grid_coords, vol_range}``: dropped (``cfg.vocab`` holds the grid).

Anything else, a missing key or a shape mismatch is a :class:`GausstrError` listing the keys.
Architecture sizes are read from the shapes (:func:`infer_model_config`); the preset and
``KEY=VALUE`` overrides supply the rest (attention heads vs points, the self-attention's heads
``model.quirks.self_attn_heads``, which no shape stores, image size, vocabulary settings, ...).
"""

from __future__ import annotations

import os
import re
from collections import OrderedDict
from pathlib import Path

import torch
from torch import Tensor

from .atomic import atomic_torch_save
from .classes import DEFAULT_PROMPTS
from .config import Config, config_from_dict, config_to_dict, extension_values, load_config
from .errors import GausstrError
from .safe_pickle import (
    Opaque,
    checkpoint_policy,
    load_error_reason,
    pickle_module,
    torch_file_problem,
)

__all__ = ["Opaque", "read_official", "infer_model_config", "official_to_ours", "ours_to_official",
           "from_official", "convert_official", "to_official", "cli_convert", "OFFICIAL_FORMAT"]

OFFICIAL_FORMAT = "mmengine"  # what ``to_official`` writes: {"meta", "state_dict"}

# ----------------------------------------------------------------------------- restricted pickle


def _make_pickle_module(unknown: str, seen: list[str], what: str = "official checkpoint"):
    """A module object for ``torch.load(pickle_module=...)`` whose Unpickler only rebuilds
    tensors, storages, dtypes and plain containers (:func:`gausstr.safe_pickle.checkpoint_policy`);
    the other classes become :class:`Opaque` subclasses (``unknown="placeholder"``, their
    dotted names appended to ``seen``) or raise (``unknown="refuse"``). State (pickle BUILD) is
    only set on the file's own containers and placeholders."""
    return pickle_module(checkpoint_policy(what, unknown, seen))


def read_official(source, unknown: str = "placeholder") -> tuple[OrderedDict, dict]:
    """Read an official checkpoint safely.

    Args:
        source: a file path, or an already loaded object (dict / state dict).
        unknown: ``"placeholder"`` (default): non-allowed classes become :class:`Opaque`;
            ``"refuse"``: a :class:`GausstrError` naming the first such class.
    Returns:
        ``(state_dict, info)``: the model's ``{key: Tensor}`` (``state_dict`` entry, or the bare
        dict; a DDP ``module.`` prefix is stripped) and ``{"meta": ..., "placeholders": [dotted
        class names replaced], "top_level_keys": [...]}``.
    """
    if unknown not in ("placeholder", "refuse"):
        raise GausstrError(f"unknown={unknown!r}: use 'placeholder' or 'refuse'")
    seen: list[str] = []
    where = "state dict"
    if isinstance(source, (str, os.PathLike)):
        path = Path(source)
        where = str(path)
        if path.is_dir():
            inside = sorted(p.name for p in path.glob("*.pth"))[:3]
            raise GausstrError(f"official checkpoint {path} is a directory, not a checkpoint "
                               "file" + (f" (it holds {', '.join(inside)})" if inside else ""))
        if not path.is_file():
            raise GausstrError(f"official checkpoint not found: {path}")
        problem = torch_file_problem(path)
        if problem:
            raise GausstrError(f"cannot read official checkpoint {path}: {problem}")
        try:
            obj = torch.load(path, map_location="cpu", weights_only=False,
                             pickle_module=_make_pickle_module(unknown, seen,
                                                               f"official checkpoint {path}"))
        except GausstrError:
            raise
        except Exception as e:  # noqa: BLE001 - corrupt / truncated / not a torch file
            raise GausstrError(f"cannot read official checkpoint {path}: "
                               f"{load_error_reason(e)}") from None
    else:
        obj = source
    if not isinstance(obj, dict):
        raise GausstrError(f"{where} holds a {type(obj).__name__}, not a checkpoint dict")
    top = list(obj.keys())
    if "state_dict" in obj:
        sd = obj["state_dict"]
    elif isinstance(obj.get("model"), dict) and "meta" in obj:
        sd = obj["model"]
    else:
        sd = obj  # a bare state dict
    if not isinstance(sd, dict):
        raise GausstrError(f"{where}: 'state_dict' is a {type(sd).__name__}, not a dict")
    bad = [k for k, v in sd.items() if not isinstance(k, str) or not isinstance(v, Tensor)]
    if bad:
        raise GausstrError(f"{where}: the state dict has non-tensor entries {bad[:5]} (is this "
                           "an official GaussTR checkpoint?)")
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module."):]: v for k, v in sd.items()}
    meta = obj.get("meta") if "state_dict" in obj or "meta" in obj else None
    return OrderedDict(sd), {"meta": meta, "placeholders": seen, "top_level_keys": top,
                             "where": where}


# ----------------------------------------------------------------------------- key mapping

_DROPPED = re.compile(r"^gauss_heads\.\d+\.voxelizer\.(grid_coords|vol_range)$")
_PROTOS = re.compile(r"^gauss_heads\.(\d+)\.text_proto_embeds$")
_CHUNKED = re.compile(r"^blocks\.\d+\.(\d+)\.")


def official_to_ours(key: str) -> str | None:
    """Our state-dict name of an official key; None for the dropped / separately handled
    ones (``voxelizer`` buffers, ``text_proto_embeds``)."""
    if _DROPPED.match(key) or _PROTOS.match(key):
        return None
    if key.startswith("backbone."):
        rest = key[len("backbone."):]
        rest = _CHUNKED.sub(r"blocks.\1.", rest)  # dinov2 block_chunks layout
        return "backbone.vit." + rest
    # neck / decoder / query_embeds / gauss_heads.*_head: built with the official names
    return key


def ours_to_official(key: str) -> str:
    """The official name of one of our state-dict keys (inverse of :func:`official_to_ours`)."""
    if key.startswith("backbone.vit."):
        return "backbone." + key[len("backbone.vit."):]
    return key


# ----------------------------------------------------------------------------- architecture


def _shape(sd: dict, key: str):
    v = sd.get(key)
    return tuple(v.shape) if v is not None else None


def _count(sd: dict, pattern: str) -> int:
    rx = re.compile(pattern)
    idx = {int(m.group(1)) for k in sd if (m := rx.match(k))}
    return max(idx) + 1 if idx else 0


def infer_model_config(sd: dict, cfg: Config, input_size=None, patch_size=None) -> list[str]:
    """Set ``cfg.model`` (in place) to the sizes the official state dict's shapes tell.

    Read from shapes: ``feature_dim`` (``neck.scale_convs.1.weight [C, C/2, 2, 2]``),
    ``neck_channels``, ``embed_dim`` and ``num_queries`` (``query_embeds.weight [Q, E]``),
    ``num_layers`` (``decoder.layers.N``), ``ffn_dim``, ``num_points`` given the preset's
    ``num_heads`` and 4 levels (``attention_weights [heads * levels * points, E]``: only the
    product is stored, so the preset's heads are kept when they divide it; the
    self-attention's ``self_attn_heads`` is not in any shape and stays the preset's, pinned to
    its old value when ``num_heads`` has to change), ``seg_classes`` /
    ``pca_dim`` (``segment_head``; none: 0); with ``backbone.*``: ``feature_source=dinov2`` and
    ``vit.{embed_dim, depth, num_registers, patch_size, pretrained_size, mlp_ratio}`` (ViT heads:
    the preset's, else ``embed_dim // 64`` as in DINOv2). A key the rules need but the dict lacks
    keeps the preset's value (the key check then reports it). ``input_size`` ``(H, W)`` sets
    ``data.image_size``; ``patch_size`` sets ``model.patch_size`` (and ``vit.patch_size``).

    Returns notes (one line per value changed from the preset).
    """
    m, notes = cfg.model, []

    def put(obj, name, value, why):
        if value is not None and getattr(obj, name) != value:
            notes.append(f"{name}: {getattr(obj, name)} -> {value} ({why})")
            setattr(obj, name, value)

    _infer_network(sd, m, put)
    bb = {k[len("backbone."):]: v for k, v in sd.items() if k.startswith("backbone.")}
    if bb:
        _infer_backbone(bb, m, put)
    if patch_size is not None:
        put(m, "patch_size", int(patch_size), "patch_size option")
        if m.feature_source == "dinov2" and not bb:
            put(m.vit, "patch_size", int(patch_size), "patch_size option")
    if input_size is not None:
        hw = [int(x) for x in input_size]
        if len(hw) != 2:
            raise GausstrError(f"input_size must be (H, W), got {input_size!r}")
        put(cfg.data, "image_size", hw, "input_size option")
    H, W = cfg.data.image_size
    if H % m.patch_size or W % m.patch_size:
        raise GausstrError(f"input size {H}x{W} is not a multiple of the patch size "
                           f"{m.patch_size}; pass --input-size / --patch-size that fit")
    # the official forward: the head's second regression, self-attention within each view
    put(m.quirks, "reapply_regression", True, "official head")
    put(m.quirks, "global_self_attention", False, "official decoder: per-view self-attention")
    return notes


def _infer_network(sd: dict, m, put) -> None:
    """The neck, decoder and head sizes of :func:`infer_model_config` (``m``: ``cfg.model``;
    ``put(obj, name, value, why)`` sets a value and notes the change)."""
    s = _shape(sd, "neck.scale_convs.1.weight")
    put(m, "feature_dim", s and s[0], "neck.scale_convs.1.weight")
    s = _shape(sd, "neck.lateral_convs.0.conv.weight")
    put(m, "neck_channels", s and s[0], "neck.lateral_convs.0.conv.weight")
    s = _shape(sd, "query_embeds.weight")
    if s:
        put(m, "num_queries", s[0], "query_embeds.weight")
        put(m, "embed_dim", s[1], "query_embeds.weight")
    n = _count(sd, r"^decoder\.layers\.(\d+)\.")
    put(m, "num_layers", n or None, "decoder.layers.N")
    s = _shape(sd, "decoder.layers.0.ffn.layers.0.0.weight")
    put(m, "ffn_dim", s and s[0], "decoder.layers.0.ffn.layers.0.0.weight")
    s = _shape(sd, "decoder.layers.0.cross_attn.attention_weights.weight")
    if s:
        hp = s[0] // m.num_levels if s[0] % m.num_levels == 0 else None
        if hp is None:
            raise GausstrError(f"decoder.layers.0.cross_attn.attention_weights has {s[0]} rows, "
                               f"not a multiple of the {m.num_levels} levels")
        heads = m.num_heads
        if hp % heads or m.embed_dim % heads:
            heads = next((h for h in (8, 4, 2, 1, 16) if hp % h == 0 and m.embed_dim % h == 0), 1)
            if not m.quirks.self_attn_heads and m.embed_dim % m.num_heads == 0:
                # the self-attention's heads are a setting of their own: keep the preset's
                put(m.quirks, "self_attn_heads", m.num_heads,
                    "self-attention keeps the preset's heads")
            put(m, "num_heads", heads, "preset's heads do not divide the attention shapes")
        put(m, "num_points", hp // heads, "attention_weights rows / (heads x levels)")
    s0 = _shape(sd, "gauss_heads.0.segment_head.layers.0.weight")
    s1 = _shape(sd, "gauss_heads.0.segment_head.layers.1.weight")
    if s0 and s1:
        put(m, "seg_classes", s1[0], "segment_head.layers.1.weight")
        seg_in = m.pca_dim if m.pca_dim > 0 else m.feature_dim
        if seg_in != s0[1]:
            put(m, "pca_dim", s0[1], "segment_head.layers.0.weight input width")
    elif not any(".segment_head." in k for k in sd):
        put(m, "seg_classes", 0, "no segment_head in the checkpoint")


def _infer_backbone(bb: dict, m, put) -> None:
    """The DINOv2 sizes of :func:`infer_model_config` from the ``backbone.*`` entries ``bb``
    (their keys without the prefix)."""
    v = m.vit
    put(m, "feature_source", "dinov2", "backbone.* in the checkpoint")
    s = _shape(bb, "cls_token")
    if s:
        if v.embed_dim != s[-1] and s[-1] % 64 == 0:
            put(v, "num_heads", s[-1] // 64, "DINOv2 uses 64-wide heads")
        put(v, "embed_dim", s[-1], "backbone.cls_token")
    put(v, "depth", _count(bb, r"^blocks\.(?:\d+\.)?(\d+)\.norm1\.weight$") or None,
        "backbone.blocks.N")
    s = _shape(bb, "register_tokens")
    put(v, "num_registers", s[1] if s else 0, "backbone.register_tokens")
    s = _shape(bb, "patch_embed.proj.weight")
    if s:
        put(v, "patch_size", s[-1], "backbone.patch_embed.proj.weight")
        put(m, "patch_size", s[-1], "backbone.patch_embed.proj.weight")
    s = _shape(bb, "pos_embed")
    if s:
        g = int(round((s[1] - 1) ** 0.5))
        put(v, "pretrained_size", g * v.patch_size, "backbone.pos_embed")
    fc1 = next((t for k, t in bb.items() if re.match(r"^blocks\.(\d+\.)?0\.mlp\.fc1\.weight$", k)),
               None)
    if fc1 is not None:
        put(v, "mlp_ratio", fc1.shape[0] / fc1.shape[1], "backbone mlp.fc1")


# ----------------------------------------------------------------------------- conversion


def _preset_config(preset, overrides=()) -> Config:
    if isinstance(preset, Config):
        return config_from_dict(config_to_dict(preset))
    return load_config(str(preset), list(overrides))


def _format_keys(keys: list[str], limit: int = 20) -> str:
    more = f" ... ({len(keys)} in all)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def _map_state_dict(off: dict, model, where: str) -> tuple[dict, Tensor | None, list[str]]:
    """Official state dict -> ours, checked against ``model``. Returns ``(ours, prototypes
    [K, C] | None, dropped keys)``."""
    own = model.state_dict()
    ours, protos, dropped, unmapped, mismatch = {}, {}, [], [], []
    for k, v in off.items():
        pm = _PROTOS.match(k)
        if pm:
            protos[int(pm.group(1))] = v
            continue
        if _DROPPED.match(k):
            dropped.append(k)
            continue
        name = official_to_ours(k)
        if name not in own:
            unmapped.append(k)
        elif tuple(own[name].shape) != tuple(v.shape):
            mismatch.append(f"{k} {tuple(v.shape)} (expected {tuple(own[name].shape)})")
        else:
            ours[name] = v
    if unmapped:
        raise GausstrError(f"{where}: unexpected (unmapped) keys: {_format_keys(unmapped)}; "
                           "not a GaussTR checkpoint of this preset, or a newer layout")
    if mismatch:
        raise GausstrError(f"{where}: shape mismatch: {_format_keys(mismatch)}; pass the "
                           "right --preset / --set for what the shapes cannot tell")
    has_bb = any(k.startswith("backbone.vit.") for k in ours)
    missing = [ours_to_official(k) for k in own if k not in ours
               and not (k.startswith("backbone.") and not has_bb)]
    n_heads = len(model.gauss_heads)
    missing += [f"gauss_heads.{i}.text_proto_embeds" for i in range(n_heads) if i not in protos]
    extra_heads = [f"gauss_heads.{i}.text_proto_embeds" for i in protos if i >= n_heads]
    if extra_heads:
        raise GausstrError(f"{where}: unexpected (unmapped) keys: {_format_keys(extra_heads)}")
    if missing:
        raise GausstrError(f"{where}: missing keys: {_format_keys(missing)}")
    C = model.cfg.feature_dim
    last = protos[n_heads - 1]
    if last.ndim != 2 or last.shape[0] != C:
        raise GausstrError(f"{where}: gauss_heads.{n_heads - 1}.text_proto_embeds has shape "
                           f"{tuple(last.shape)}, expected [{C}, K]")
    return ours, last.T.float().contiguous(), dropped


def from_official(path_or_state_dict, preset=None, input_size=None, patch_size=None,
                  overrides=(), unknown: str = "placeholder", return_info: bool = False,
                  load_backbone: bool = True):
    """Build a gausstr model from an official checkpoint.

    Args:
        path_or_state_dict: the official file, or a loaded dict (checkpoint or bare state dict).
        preset: ``"gausstr_featup"`` / ``"gausstr_talk2dino"`` / a YAML path / a
            :class:`Config`: what the shapes cannot tell. None: the config stored by
            :func:`to_official` in ``meta["gausstr_config"]`` (else an error).
        input_size: ``(H, W)`` network input, pixels (default: the preset's).
        patch_size: pixels per feature cell (default: the preset's / the backbone's).
        overrides: ``KEY=VALUE`` config overrides applied to the preset (after
            ``model.extensions.feature_lift=false``: the authors' layout has no feature lift).
        unknown: see :func:`read_official`.
        return_info: also return a dict of notes (changed sizes, dropped keys, placeholders).
        load_backbone: a DINOv2 checkpoint without ``backbone.*`` loads its ViT from
            ``cfg.model.vit.checkpoint`` now (a missing file raises); False leaves the ViT
            random (for converting the weights only, as ``gausstr convert`` does).
    Returns:
        ``(model, cfg, prototypes [K, C] float32, prompts)`` (+ ``info``); the model is in eval
        mode on the CPU.
    """
    from .model import build_model
    from .model.backbone import load_dinov2_weights

    off, info = read_official(path_or_state_dict, unknown)
    meta = info["meta"] if isinstance(info["meta"], dict) else {}
    if preset is None:
        stored = meta.get("gausstr_config")
        if not isinstance(stored, dict):
            raise GausstrError(f"{info['where']}: give the preset (--preset gausstr_featup or "
                               "gausstr_talk2dino): the checkpoint does not say its config")
        from .config import _apply_override

        stored = config_from_dict(stored, info["where"])  # validates
        data = config_to_dict(stored)
        for item in overrides:
            _apply_override(data, item)
        cfg = config_from_dict(data)
    else:
        # the authors' weights have no feature lift (beyond the paper; on in the demo preset)
        cfg = _preset_config(preset, ["model.extensions.feature_lift=false", *overrides])
    has_bb = any(k.startswith("backbone.") for k in off)
    if has_bb and cfg.model.feature_source != "dinov2" and preset is not None:
        raise GausstrError(f"{info['where']} carries a DINOv2 backbone (backbone.*) but preset "
                           f"'{cfg.name}' reads precomputed features: use --preset "
                           "gausstr_talk2dino")
    notes = infer_model_config(off, cfg, input_size, patch_size)
    m = cfg.model
    if m.feature_source == "dinov2" and not has_bb and m.vit.embed_dim != m.feature_dim:
        raise GausstrError(
            f"{info['where']}: its neck reads {m.feature_dim}-channel features but the preset's "
            f"DINOv2 (model.vit.embed_dim) gives {m.vit.embed_dim}: to run it on precomputed "
            "features pass --set model.feature_source=precomputed (Python: "
            "overrides=['model.feature_source=precomputed']), or set model.vit.* to the ViT "
            "the weights were trained with")
    try:
        model = build_model(cfg, load_backbone=False)
    except GausstrError as e:
        raise GausstrError(f"{info['where']}: the sizes read from its shapes do not build a "
                           f"model: {e}") from None
    if load_backbone and not has_bb and model.backbone is not None and m.vit.checkpoint:
        load_dinov2_weights(model.backbone.vit, m.vit.checkpoint)
    ours, protos, dropped = _map_state_dict(off, model, info["where"])
    model.load_state_dict(ours, strict=False)
    model.eval()
    stored_prompts = meta.get("gausstr_prompts")
    if isinstance(stored_prompts, list) and len(stored_prompts) == protos.shape[0]:
        prompts = [str(p) for p in stored_prompts]
    elif protos.shape[0] == len(DEFAULT_PROMPTS):
        prompts = list(DEFAULT_PROMPTS)
    else:
        prompts = None
        notes.append(f"text_proto_embeds has {protos.shape[0]} prompts, not the reference's "
                     f"{len(DEFAULT_PROMPTS)}: prompts unknown")
    info.update(notes=notes, dropped=dropped, includes_backbone=has_bb)
    out = (model, cfg, protos, prompts)
    return (*out, info) if return_info else out


def convert_official(source, preset, out, input_size=None, patch_size=None, overrides=(),
                     unknown: str = "placeholder") -> tuple[Path, dict]:
    """:func:`from_official` then :func:`gausstr.model.checkpoint.save_checkpoint` to ``out``
    (with the DINOv2 weights when the official file carried them). Returns ``(path, info)``."""
    from .model.checkpoint import save_checkpoint

    # the weights only: a ViT left out of the official file stays out (it loads from
    # model.vit.checkpoint when the saved checkpoint is used)
    model, cfg, protos, prompts, info = from_official(source, preset, input_size, patch_size,
                                                      overrides, unknown, return_info=True,
                                                      load_backbone=False)
    src = str(source) if isinstance(source, (str, os.PathLike)) else "<state dict>"
    extra = {"converted_from": src, "conversion_notes": list(info["notes"]),
             "official_placeholders": list(info["placeholders"])}
    path = save_checkpoint(out, model, cfg, protos, prompts, extra=extra,
                           include_backbone=info["includes_backbone"])
    return path, info


def _grid_centres(vol_range, shape) -> Tensor:
    lo = torch.tensor(vol_range[:3], dtype=torch.float32)
    hi = torch.tensor(vol_range[3:], dtype=torch.float32)
    axes = [lo[i] + (torch.arange(n, dtype=torch.float32) + 0.5) * (hi[i] - lo[i]) / n
            for i, n in enumerate(shape)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def to_official(source, out=None, prototypes: Tensor | None = None, prompts=None,
                include_backbone: bool = True, cfg: Config | None = None) -> dict:
    """Export a gausstr model in the official layout (inverse of :func:`from_official`).

    Args:
        source: a gausstr checkpoint path, or a :class:`gausstr.model.GaussTR` (then
            ``prototypes [K, C]`` and their ``prompts`` are given here, and ``cfg``, its whole
            config, for the grid; None: the network's model section with the defaults
            elsewhere).
        out: write the result here (``torch.save``, atomic); None: only return it.
        include_backbone: also write the DINOv2 weights as ``backbone.*`` (when present).
    Returns:
        ``{"meta": {...}, "state_dict": OrderedDict}``: official keys; every head's
        ``text_proto_embeds [C, K]`` = the prototypes transposed, in ``DEFAULT_PROMPTS`` order
        when the prompts name them all; ``voxelizer.vol_range`` = ``cfg.vocab.vol_range`` and
        ``voxelizer.grid_coords [X, Y, Z, 3]`` = the voxel centres (regenerated; not carried by
        gausstr checkpoints). ``meta`` also holds ``gausstr_config`` / ``gausstr_prompts`` so
        :func:`from_official` can convert it back without a preset.
    """
    from .model.checkpoint import load_checkpoint, read_checkpoint

    if isinstance(source, (str, os.PathLike)):
        model, cfg, protos, prm = load_checkpoint(source)
        inc = bool(read_checkpoint(source).get("includes_backbone", True))
        if prototypes is None:  # the checkpoint's own (a training state: its config's)
            from .vocab import resolve_prototypes

            prototypes, prm, _ = resolve_prototypes(checkpoint=(protos, prm), checkpoint_cfg=cfg)
        prompts = prm if prompts is None else prompts
    else:
        model, inc = source, True
        if cfg is None:
            cfg = Config(model=source.cfg)
    arch = [f"{k}={v!r}" for k, v in extension_values(cfg).items()
            if k.startswith("model.extensions.")]
    if arch:
        raise GausstrError(f"{', '.join(arch)} (beyond the paper): the authors' code has no "
                           "such architecture (e.g. the feature lift's gauss_heads.N.lift_gate) "
                           "and would compute other features with these weights; export a "
                           "model trained without it")
    if prototypes is None:
        raise GausstrError("the official layout needs the text prototypes (text_proto_embeds): "
                           "the checkpoint has none (nor has vocab.prototypes / the index's "
                           "prototypes.pt); give prototypes [K, C]")
    prototypes = torch.as_tensor(prototypes).detach().float().cpu()
    if prompts is not None:
        names = [str(p).strip().lower() for p in prompts]
        pos = {p: i for i, p in enumerate(names)}
        if len(names) != prototypes.shape[0]:
            raise GausstrError(f"{len(names)} prompts for {prototypes.shape[0]} prototypes")
        if all(p.lower() in pos for p in DEFAULT_PROMPTS) and names != [p.lower() for p in
                                                                       DEFAULT_PROMPTS]:
            prototypes = prototypes[[pos[p.lower()] for p in DEFAULT_PROMPTS]]
            prompts = list(DEFAULT_PROMPTS)
    sd = OrderedDict()
    own = model.state_dict()
    has_bb = getattr(model, "backbone", None) is not None and inc and include_backbone
    for k, v in own.items():
        if k.startswith("backbone.") and not has_bb:
            continue
        sd[ours_to_official(k)] = v.detach().cpu().clone()
    vr = torch.tensor([float(x) for x in cfg.vocab.vol_range], dtype=torch.float32)
    shape = [int(round((vr[i + 3] - vr[i]).item() / cfg.vocab.voxel_size)) for i in range(3)]
    grid = _grid_centres(vr.tolist(), shape)
    for i in range(len(model.gauss_heads)):
        sd[f"gauss_heads.{i}.text_proto_embeds"] = prototypes.T.contiguous().clone()
        sd[f"gauss_heads.{i}.voxelizer.vol_range"] = vr.clone()
        sd[f"gauss_heads.{i}.voxelizer.grid_coords"] = grid.clone()
    obj = {"meta": {"exported_by": "gausstr", "gausstr_config": config_to_dict(cfg),
                    "gausstr_prompts": list(prompts) if prompts is not None else None},
           "state_dict": sd}
    if out is not None:
        atomic_torch_save(obj, out)
    return obj


# ----------------------------------------------------------------------------- CLI


def cli_convert(args) -> int:
    """``gausstr convert --official CKPT --preset P --out OUT [--input-size H W]
    [--patch-size N] [--set K=V]`` or ``gausstr convert --to-official CKPT --out OUT``."""
    if args.official:
        path, info = convert_official(args.official, args.preset, args.out,
                                      input_size=args.input_size, patch_size=args.patch_size,
                                      overrides=args.overrides or [],
                                      unknown="refuse" if args.strict else "placeholder")
        print(f"converted {args.official} -> {path} (preset {args.preset or 'stored'}; "
              f"{'with' if info['includes_backbone'] else 'without'} DINOv2 backbone)")
        for n in info["notes"]:
            print(f"  {n}")
        if info["placeholders"]:
            print(f"  ignored objects (inert placeholders): {', '.join(info['placeholders'])}")
        if info["dropped"]:
            print(f"  dropped {len(info['dropped'])} voxelizer buffers")
        return 0
    if args.preset or args.input_size or args.patch_size or args.overrides:
        raise GausstrError("--preset / --input-size / --patch-size / --set go with --official "
                           "(--to-official takes the config stored in the gausstr checkpoint)")
    obj = to_official(args.to_official, args.out, include_backbone=not args.no_backbone)
    print(f"exported {args.to_official} -> {args.out} ({len(obj['state_dict'])} official keys)")
    return 0
