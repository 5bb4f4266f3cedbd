"""Open-vocabulary semantics: prompt groups, text prototypes and the occupancy decision.

Pipeline of :func:`predict_occupancy` (the authors' open-vocabulary inference), per frame:

1. every Gaussian's prompt probabilities ``softmax(f_G . T^T)`` over the ``K`` prompts;
2. optional Talk2DINO pre-filter (``cfg.filter_gaussians``: opacity > ``filter_opacity``,
   centre inside the volume, ``6 * min(diag Sigma) > filter_scale``);
3. :func:`gausstr.voxelize.voxelize`: density and density-weighted mean probabilities ``P``;
4. prompt denoising (``cfg.denoise``): prompt ``k`` is zeroed in the whole frame when
   ``max over voxels of softmax(denoise_temperature * P)_k < denoise_threshold`` (100, 0.1). The
   reference applies one more softmax to ``P`` before zeroing; it changes no decision (softmax
   is monotonic per voxel), so it is left out;
5. groups merge by max over their prompts, argmax over groups (ties: the first group);
6. group -> Occ3D label via ``group_labels`` (default: 1..11, 13..16, sky -> 17 free);
7. voxels with ``density <= density_threshold`` (0.04) are free (17).

Text prototype files (agreed format): a ``.pt`` holding ``{"prototypes": float32 [K, C],
"prompts": list[str], "model": str}`` (``torch.load(weights_only=True)``), or a bare ``[K, C]``
tensor in a ``.pt`` / ``.npy`` (then the prompts are given separately). Which prototypes a run
uses (its config's file, a checkpoint's, the dataset's) is decided by :func:`resolve_prototypes`.

User prompt groups: YAML (:meth:`Vocabulary.from_yaml`) -- a list of ``{label: <Occ3D label
int or name>, prompts: [...]}`` (optionally under a top-level ``groups:`` key) -- or strings
``"car|vehicle=4"`` / ``"car|vehicle=car"`` (:meth:`Vocabulary.from_strings`), or the config's
``vocab.groups`` holding either form (:meth:`Vocabulary.from_config`); the groups and their
parser live in :mod:`gausstr.prompt_groups` (re-exported here).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

import torch
from torch import Tensor

from .atomic import atomic_write
from .classes import FREE
from .errors import GausstrError
from .prompt_groups import (  # noqa: F401 (re-exported)
    _LABEL_ALIASES,
    Vocabulary,
    _check_prototypes,
    _clean_groups,
    _config_items,
    _parse_group_string,
    _parse_items,
    _short,
    groups_problem,
    parse_label,
    prompt_count,
)

__all__ = [
    "Vocabulary", "load_prototypes", "save_prototypes", "resolve_prototypes",
    "prompt_probabilities", "denoise_prompts", "merge_groups", "labels_from_probabilities",
    "predict_occupancy", "prompt_activations", "parse_label", "check_vocab_config",
    "groups_problem", "prompt_count",
]


# ------------------------------------------------------------------------------ prototype files


def load_prototypes(path: str | os.PathLike) -> tuple[Tensor, list[str] | None]:
    """Read a text-prototype file: ``(prototypes [K, C] float32 CPU, prompts | None)``.

    Accepts the dict ``.pt`` format (``prototypes``, ``prompts``, ``model``) and a bare
    ``[K, C]`` tensor / array in ``.pt`` / ``.pth`` / ``.npy``."""
    p = Path(path)
    if not p.is_file():
        raise GausstrError(f"text prototypes file {p} not found (make one with `gausstr prepare "
                           "text`, or set vocab.prototypes)")
    try:
        if p.suffix == ".npy":
            import numpy as np

            obj = np.load(p, allow_pickle=False)
        else:
            obj = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # unreadable / not our format
        from .safe_pickle import load_error_reason

        raise GausstrError(f"text prototypes file {p} cannot be read ({load_error_reason(e)}); "
                           "expected a .pt dict {prototypes, prompts, model} or a bare [K, C] "
                           "tensor (.pt / .npy)") from None
    prompts = None
    if isinstance(obj, dict):
        if "prototypes" not in obj:
            raise GausstrError(f"text prototypes file {p} has no 'prototypes' entry (keys: "
                               f"{sorted(obj)})")
        prompts = obj.get("prompts")
        obj = obj["prototypes"]
    t = torch.as_tensor(obj).detach().to("cpu", torch.float32)
    if t.ndim != 2:
        raise GausstrError(f"text prototypes in {p} must be [K, C], got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise GausstrError(f"text prototypes in {p} contain NaN or infinite values")
    if prompts is not None:
        prompts = [str(s) for s in prompts]
        if len(prompts) != t.shape[0]:
            raise GausstrError(f"text prototypes file {p}: {len(prompts)} prompts for "
                               f"{t.shape[0]} rows")
    return t, prompts


def save_prototypes(path: str | os.PathLike, prototypes: Tensor, prompts: Sequence[str] | None,
                    model: str = "") -> None:
    """Write ``{"prototypes": float32 [K, C], "prompts": [...], "model": model}`` atomically
    (temporary file, then rename). A ``.npy`` path gets the bare array (prompts dropped)."""
    t = torch.as_tensor(prototypes).detach().to("cpu", torch.float32).contiguous()
    _check_prototypes(t)
    if prompts is not None:
        prompts = [str(s) for s in prompts]
        if len(prompts) != t.shape[0]:
            raise GausstrError(f"save_prototypes: {len(prompts)} prompts for {t.shape[0]} rows")
    p = Path(path)
    with atomic_write(p) as f:
        if p.suffix == ".npy":
            import numpy as np

            np.save(f, t.numpy())
        else:
            torch.save({"prototypes": t, "prompts": prompts, "model": str(model)}, f)


def resolve_prototypes(cfg=None, checkpoint: tuple | None = None, checkpoint_cfg=None
                       ) -> tuple[Tensor | None, list[str] | None, str | None]:
    """The text prototypes a run uses: the package's one precedence rule, first found wins.

    1. the run config's file ``cfg.vocab.prototypes``, when that key is set (a missing file is
       an error, never a silent fallback);
    2. the prototypes a model checkpoint carries, ``checkpoint = (prototypes, prompts)``;
    3. for a training state, which carries none: those of its own config ``checkpoint_cfg``
       (its ``vocab.prototypes``, else its dataset's ``prototypes.pt``);
    4. the run dataset's ``<cfg.data.index>/prototypes.pt``, when it exists.

    Args:
        cfg: the run's :class:`gausstr.config.Config` (None: rules 1 and 4 do not apply).
        checkpoint: ``(prototypes [K, C] | None, prompts | None)`` of a checkpoint, or None.
        checkpoint_cfg: the config of that checkpoint.
    Returns:
        ``(prototypes [K, C] float32, prompts | None, source)``, source being the file read or
        ``"checkpoint"``; ``(None, None, None)`` when no rule finds any.
    """
    if cfg is not None and cfg.vocab.prototypes:
        return _prototypes_file(Path(cfg.vocab.prototypes), configured=True)
    if checkpoint is not None and checkpoint[0] is not None:
        protos, prompts = checkpoint
        return torch.as_tensor(protos, dtype=torch.float32), prompts, "checkpoint"
    if checkpoint_cfg is not None:
        found = resolve_prototypes(checkpoint_cfg)
        if found[0] is not None:
            return found
    if cfg is not None:
        return _prototypes_file(Path(cfg.data.index) / "prototypes.pt", configured=False)
    return None, None, None


def _prototypes_file(path: Path, configured: bool):
    if not path.is_file():
        if configured:
            raise GausstrError(f"text prototypes '{path}' not found (config vocab.prototypes); "
                               "make them with `gausstr prepare text` or leave the key empty "
                               "to use the dataset's prototypes.pt")
        return None, None, None
    protos, prompts = load_prototypes(path)
    return protos, prompts, str(path)


# ------------------------------------------------------------------------------ decision steps


def _check_widths(features: Tensor, prototypes: Tensor) -> None:
    _check_prototypes(prototypes)
    if prototypes.shape[1] != features.shape[-1]:
        raise GausstrError(f"text prototypes are {prototypes.shape[1]}-d but the Gaussian "
                           f"features are {features.shape[-1]}-d; use prototypes made for this "
                           "VFM's feature space")


def prompt_probabilities(features: Tensor, prototypes: Tensor) -> Tensor:
    """``softmax(f . T^T)`` over prompts: features ``[..., C]``, prototypes ``[K, C]`` ->
    ``[..., K]`` (float32 at least)."""
    _check_widths(features, prototypes)
    dt = torch.promote_types(features.dtype, torch.float32)
    logits = features.to(dt) @ prototypes.to(features.device, dt).T
    return logits.softmax(-1)


def _column_max(x: Tensor) -> Tensor:
    """``x [n, K]`` -> ``[K]``: the maximum of every column (``x.amax(0)``, the same values).

    A max over the long first dimension of a narrow map is much slower than over the rows of
    a wide view of it (docs/performance.md): the first ``64 * (n // 64)`` rows are read as ``[n // 64, 64 * K]``
    (a free view of contiguous memory), reduced over its rows, then over the 64 row groups; the
    tail rows apart (max is exact, so the order does not change the values)."""
    n, K = x.shape
    x = x.contiguous()
    m = 64 * (n // 64)
    best = x[m:].amax(0) if m < n else None
    if m:
        head = x[:m].view(-1, 64 * K).amax(0).view(64, K).amax(0)
        best = head if best is None else torch.maximum(head, best)
    return best


def _prompt_keep(probs: Tensor, threshold: float, temperature: float) -> Tensor:
    """``[B, K]`` bool: which prompts :func:`denoise_prompts` keeps in each frame of ``probs
    [B, ..., K]`` (``max over voxels of softmax(temperature * probs[b])_k >= threshold``)."""
    B, K = probs.shape[0], probs.shape[-1]
    flat = probs.reshape(B, -1, K)
    keep = torch.empty(B, K, dtype=torch.bool, device=probs.device)
    # the softmax of an all-zero voxel (empty space) is exactly the uniform softmax(0): when
    # most voxels are empty the max over voxels needs the others only (same values, a fraction
    # of the work); when most are not (judged on every 61st voxel), filtering them out is a copy of
    # nearly the whole grid for nothing, and the softmax runs on every voxel, the empty ones
    # giving exactly that uniform row
    uniform = torch.softmax(torch.zeros(K, dtype=probs.dtype, device=probs.device), -1)
    for b in range(B):
        x = flat[b]  # [voxels, K]
        if x.shape[0] and bool(x[::61].ne(0).any(-1).float().mean() > 0.5):
            sharp = torch.mul(x, temperature)
            sharp = torch.softmax(sharp, -1, out=sharp)  # in place: the rows are independent
            keep[b] = _column_max(sharp) >= threshold
            continue
        nz = x.ne(0).any(-1)  # [voxels]
        sharp = torch.softmax(temperature * x[nz], dim=-1)  # [n, K]
        best = _column_max(sharp) if sharp.shape[0] else torch.full_like(uniform, -math.inf)
        if bool((~nz).any()):
            best = torch.maximum(best, uniform)
        keep[b] = best >= threshold
    return keep


def _dense_decision(probs: Tensor, density: Tensor, vocab: Vocabulary, cfg) -> Tensor | None:
    """Steps 4-7 of :func:`predict_occupancy` (denoising, group merge, labels) on a grid that is
    mostly occupied, without the softmax of every voxel: ``probs [B, X, Y, Z, K]``, ``density
    [B, X, Y, Z]`` -> labels ``[B, X, Y, Z]`` uint8, the same as :func:`denoise_prompts` then
    :func:`labels_from_probabilities`; None when the grid is not mostly occupied (the caller
    then runs those).

    Denoising: a prompt kept on a sample of the voxels (every 61st) is kept (its max over all
    voxels is at least that). For each other prompt ``k`` the softmax can reach the threshold
    only where ``y_k - max(y) >= log(threshold)`` (``y = temperature * p``, the values the
    softmax exponentiates; its denominator is at least 1): the softmax runs on those voxels
    alone (a safety margin of 1e-3 in ``y`` keeps every voxel float rounding could matter
    for), each row exactly as on the whole grid. Labels: the argmax over the prompts (the group argmax,
    see :func:`labels_from_probabilities`) of the raw probabilities is that of the denoised
    ones wherever its prompt is kept (zeroing other prompts cannot make them win, and an
    earlier zeroed one cannot tie); the other voxels are recomputed with the zeroed prompts."""
    B, K = probs.shape[0], probs.shape[-1]
    if K != len(vocab.prompts) or probs.shape[:-1] != density.shape or not probs.numel():
        return None
    occupied = ~(density <= cfg.density_threshold)
    if not 3 * int(occupied.sum()) > occupied.numel():
        return None
    T, thr = float(cfg.denoise_temperature), float(cfg.denoise_threshold)
    if not (T > 0 and math.isfinite(T)):
        return None
    dev = probs.device
    lut = torch.tensor(vocab.group_labels, dtype=torch.uint8, device=dev)
    lut = lut[vocab.prompt_group.to(dev)]  # [K]: the label of each prompt's group
    flat = probs.reshape(B, -1, K)
    args = []
    for b in range(B):
        x = flat[b]  # [voxels, K]
        vals, arg = x.max(-1)  # [voxels]: the largest probability and its (first) prompt
        if not bool(torch.isfinite(vals).all()):  # (a NaN / inf anywhere shows in its row's max)
            return None
        sample = torch.softmax(torch.mul(x[::61], T), -1)
        keep = _column_max(sample) >= thr  # [K]
        open_ = (~keep).nonzero().squeeze(1)
        if open_.numel():
            if thr > 0:
                # p_k >= max(p) + (log(threshold) - 1e-3) / temperature; the margin (1e-5 for
                # the defaults) is far above the float rounding of p (~1e-7)
                bound = vals + (math.log(thr) - 1e-3) / T
                rows = (x.index_select(1, open_) >= bound[:, None]).any(-1)
                rows = rows.nonzero().squeeze(1)
            else:
                rows = torch.arange(x.shape[0], device=dev)
            if rows.numel():
                sharp = torch.softmax(torch.mul(x[rows], T), -1)
                keep[open_] = _column_max(sharp)[open_] >= thr
        if not bool(keep.all()):
            fix = (~keep[arg]).nonzero().squeeze(1)  # voxels whose largest prompt is zeroed
            if fix.numel():
                arg[fix] = (x[fix] * keep.to(x.dtype)).max(-1).indices
        args.append(arg)
    arg = torch.stack(args).view(density.shape)
    return torch.where(occupied, lut[arg], torch.full((), FREE, dtype=torch.uint8, device=dev))


def denoise_prompts(probs: Tensor, threshold: float = 0.1, temperature: float = 100.0) -> Tensor:
    """Prompt denoising per frame: ``probs [B, X, Y, Z, K]`` with prompt ``k`` set to 0 in frame
    ``b`` when ``max over voxels of softmax(temperature * probs[b])_k < threshold``. Returns a
    new tensor of the same shape."""
    B, K = probs.shape[0], probs.shape[-1]
    keep = _prompt_keep(probs, threshold, temperature)
    return probs * keep.to(probs.dtype).view(B, *([1] * (probs.dim() - 2)), K)


def merge_groups(probs: Tensor, vocab: Vocabulary) -> Tensor:
    """Max over each group's prompts: ``[..., K]`` -> ``[..., J]``."""
    K = probs.shape[-1]
    if K != len(vocab.prompts):
        raise GausstrError(f"{K} prompt channels for a vocabulary of {len(vocab.prompts)} prompts")
    # the groups are consecutive runs of prompts: start from each group's first prompt and
    # take the maximum with its 2nd, 3rd, ... prompt, all groups that long at once (the same
    # values as one max per group, without a reduction per group)
    sizes = [len(g) for g in vocab.groups]
    starts = [sum(sizes[:j]) for j in range(len(sizes))]
    dev = probs.device
    out = probs[..., torch.tensor(starts, device=dev)]
    for i in range(1, max(sizes, default=1)):
        js = [j for j, n in enumerate(sizes) if n > i]
        cols = torch.tensor([starts[j] + i for j in js], device=dev)
        jt = torch.tensor(js, device=dev)
        out[..., jt] = torch.maximum(out[..., jt], probs[..., cols])
    return out


def labels_from_probabilities(probs: Tensor, density: Tensor, vocab: Vocabulary,
                              density_threshold: float = 0.04) -> Tensor:
    """Occ3D labels ``[...]`` uint8 from prompt probabilities ``[..., K]`` and density ``[...]``:
    group merge by max, argmax over groups, ``group_labels``, ``density <= threshold`` -> 17.

    The groups are consecutive runs of prompts, so the first group holding the largest merged
    value is the group of the first prompt holding the largest probability: the label is that
    of the argmax over the prompts (no merged copy; ties and NaN pick as the group argmax
    does)."""
    if probs.shape[:-1] != density.shape:
        raise GausstrError(f"prompt probabilities {tuple(probs.shape)} and density "
                           f"{tuple(density.shape)} do not share the voxel grid")
    K = probs.shape[-1]
    if K != len(vocab.prompts):
        raise GausstrError(f"{K} prompt channels for a vocabulary of {len(vocab.prompts)} prompts")
    dev = probs.device
    lut = torch.tensor(vocab.group_labels, dtype=torch.uint8, device=dev)
    lut = lut[vocab.prompt_group.to(dev)]  # [K]: the label of each prompt's group
    occupied = ~(density <= density_threshold)
    free = torch.full((), FREE, dtype=torch.uint8, device=dev)
    if probs.numel() and 3 * int(occupied.sum()) > occupied.numel():
        # most voxels get a class: the argmax on the whole grid, no filtered copy
        # (max(-1).indices: the first maximal index, as argmax, at half its time on a CPU)
        return torch.where(occupied, lut[probs.max(-1).indices], free)
    # only the voxels above the threshold get a class (the rest, most of the grid, are free):
    # the argmax runs on those alone
    labels = torch.full(density.shape, FREE, dtype=torch.uint8, device=dev)
    labels[occupied] = lut[probs[occupied].argmax(-1)]
    return labels


def _finite(v) -> bool:
    try:
        return math.isfinite(float(v))
    except (TypeError, ValueError):
        return False


def check_vocab_config(cfg, where: str = "vocab") -> None:
    """Check the numbers of a :class:`gausstr.config.VocabConfig` the occupancy decision uses.

    The volume (``vol_range``, ``voxel_size``) by :func:`gausstr.config_ranges.volume_problem`, the
    one place that rule lives; the thresholds, the temperature and the filter
    values finite (``denoise_temperature`` and ``memory_cap_mb`` > 0). Raises
    :class:`GausstrError` naming the key (``<where>.<key>``) and the fix. Cheap (a few float
    operations)."""
    from .config_ranges import volume_problem

    problem = volume_problem(getattr(cfg, "vol_range", None), getattr(cfg, "voxel_size", None),
                             where)
    if problem:
        raise GausstrError(f"config {problem}")
    for key, positive in (("density_threshold", False), ("denoise_threshold", False),
                          ("denoise_temperature", True), ("filter_opacity", False),
                          ("filter_scale", False), ("memory_cap_mb", True)):
        if not hasattr(cfg, key):
            continue
        v = getattr(cfg, key)
        if not _finite(v) or (positive and not float(v) > 0):
            need = "a finite number > 0" if positive else "a finite number"
            raise GausstrError(f"{where}.{key} must be {need}, got {_short(v)}")


def _cfg(cfg):
    if cfg is None:
        from .config import VocabConfig

        return VocabConfig()
    check_vocab_config(cfg)
    return cfg


def _voxelize_channels(gaussians, channels: Tensor, cfg):
    from .voxelize import voxelize

    return voxelize(gaussians.means, gaussians.covariances, gaussians.opacities, channels,
                    vol_range=tuple(cfg.vol_range), voxel_size=cfg.voxel_size,
                    memory_cap_mb=cfg.memory_cap_mb, filter=cfg.filter_gaussians,
                    filter_opacity=cfg.filter_opacity, filter_scale=cfg.filter_scale)


def predict_occupancy(gaussians, prototypes: Tensor, vocab: Vocabulary | None = None,
                      cfg=None, *, prompts: Sequence[str] | None = None
                      ) -> tuple[Tensor, Tensor]:
    """The open-vocabulary occupancy decision (module docstring, steps 1-7).

    Args:
        gaussians: :class:`gausstr.model.gaussians.Gaussians` (means ``[B, N, 3]`` metres,
            covariances ``[B, N, 3, 3]``, opacities ``[B, N]``, features ``[B, N, C]``).
        prototypes: ``[K, C]`` text prototypes, one per prompt of ``vocab`` in order (or named
            by ``prompts``, then picked by name).
        vocab: :class:`Vocabulary` (None: :meth:`Vocabulary.from_config` of ``cfg``).
        cfg: :class:`gausstr.config.VocabConfig` (None: defaults).
    Returns:
        ``(labels [B, X, Y, Z] uint8, density [B, X, Y, Z])``; ``[B, 200, 200, 16]`` on the
        Occ3D grid.
    """
    cfg = _cfg(cfg)
    vocab = vocab if vocab is not None else Vocabulary.from_config(cfg)
    feats = gaussians.features
    _check_widths(feats, prototypes)
    protos = vocab.select(prototypes, prompts)
    probs = prompt_probabilities(feats, protos)  # [B, N, K]
    density, grid = _voxelize_channels(gaussians, probs, cfg)
    if cfg.denoise and not grid.requires_grad:
        labels = _dense_decision(grid, density, vocab, cfg)
        if labels is not None:
            return labels, density
    if cfg.denoise:
        # denoise_prompts in place: the grid is this call's own
        keep = _prompt_keep(grid, cfg.denoise_threshold, cfg.denoise_temperature)
        if not bool(keep.all()):
            k = keep.to(grid.dtype).view(keep.shape[0], *([1] * (grid.dim() - 2)), -1)
            grid = grid * k if grid.requires_grad else grid.mul_(k)
    labels = labels_from_probabilities(grid, density, vocab, cfg.density_threshold)
    return labels, density


def prompt_activations(gaussians, prototypes: Tensor, cfg=None,
                       prompts: Sequence[int] | None = None, mode: str = "softmax") -> Tensor:
    """Per-prompt activation grid, the basis of ``gausstr query``.

    ``mode="softmax"`` (default): the density-weighted mean over Gaussians of their softmax
    probability over all ``K`` prototypes (as in inference; in [0, 1], 0 where the density is
    below 1e-6). ``mode="cosine"``: the density-weighted mean of the cosine similarity between
    each Gaussian's feature and each prototype (in [-1, 1]). No denoising, no density threshold
    (multiply by ``density > cfg.density_threshold`` for occupied voxels only).

    Args:
        gaussians: as in :func:`predict_occupancy`; prototypes ``[K, C]``; cfg ``VocabConfig``.
        prompts: optional row indices of ``prototypes`` to return (the softmax still runs over
            all ``K``).
    Returns:
        ``[B, X, Y, Z, K]`` (``K = len(prompts)`` when given).
    """
    cfg = _cfg(cfg)
    feats = gaussians.features
    _check_widths(feats, prototypes)
    if mode == "softmax":
        chan = prompt_probabilities(feats, prototypes)
    elif mode == "cosine":
        dt = torch.promote_types(feats.dtype, torch.float32)
        f = torch.nn.functional.normalize(feats.to(dt), dim=-1)
        t = torch.nn.functional.normalize(prototypes.to(feats.device, dt), dim=-1)
        chan = f @ t.T
    else:
        raise GausstrError(f"prompt_activations: mode must be 'softmax' or 'cosine', got '{mode}'")
    if prompts is not None:
        idx = torch.as_tensor(list(prompts), dtype=torch.int64, device=chan.device)
        if idx.numel() == 0 or int(idx.min()) < 0 or int(idx.max()) >= chan.shape[-1]:
            raise GausstrError(f"prompt_activations: prompt indices {list(prompts)} out of range "
                               f"for {chan.shape[-1]} prototypes")
        chan = chan[..., idx]
    return _voxelize_channels(gaussians, chan, cfg)[1]

