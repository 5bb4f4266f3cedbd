"""Config keys that moved into groups (:data:`MOVED_KEYS`: old flat key -> its key now).
Configs, ``--set`` overrides and checkpoints written before still load: each old key is moved
to its place with one ``note:`` line on stderr naming the new key."""

from __future__ import annotations

import sys

from .errors import ConfigError

__all__ = ["MOVED_KEYS", "moved_key", "migrate_dict"]


# old flat key -> its key now
MOVED_KEYS: dict[str, str] = {
    **{f"model.{k}": f"model.quirks.{k}" for k in
       ("self_attn_heads", "global_self_attention", "reapply_regression", "scale_focal")},
    "model.feature_lift": "model.extensions.feature_lift",
    "model.depth_render": "train.extensions.depth_render",
    "model.alpha_loss_weight": "train.extensions.alpha_loss_weight",
    **{f"train.{k}": f"train.extensions.{k}" for k in
       ("lifted_loss_weight", "lifted_feat_weight", "lifted_free_weight", "lifted_adjacent",
        "lifted_stride", "lifted_free_offsets", "temporal_weight", "aux_layers")},
    "data.adjacent": "data.extensions.adjacent",
    "data.adjacent_maps": "data.extensions.adjacent_maps",
    "model.test_draws": "inference.draws",
    "model.test_depth_refine": "inference.depth_refine",
    "model.test_scale": "inference.scale",
    "model.query_scale": "inference.query_scale",
    "model.test_depth_sample": "inference.depth_sample",
}
_NOTED: set[str] = set()  # moved keys already named on stderr in this process


def _note_moved(keys: list[str], where: str) -> None:
    new = [k for k in keys if k not in _NOTED]
    if not new:
        return
    _NOTED.update(new)
    pairs = ", ".join(f"{k} -> {MOVED_KEYS[k]}" for k in new)
    print(f"note: {where}: config key{'s' if len(new) > 1 else ''} moved: {pairs} (the old "
          "name still loads; write the new one)", file=sys.stderr)


def moved_key(key: str, where: str = "--set") -> str:
    """``key`` under its current name (an old flat key -> its group, with a note on stderr)."""
    if key in MOVED_KEYS:
        _note_moved([key], where)
        return MOVED_KEYS[key]
    return key


def migrate_dict(data: dict, where: str = "config") -> dict:
    """A copy of the nested config ``data`` with every old flat key (:data:`MOVED_KEYS`) moved
    to its group, naming them on stderr once per process; an old key beside its new one with
    another value raises :class:`ConfigError` (which one was meant?)."""
    if not isinstance(data, dict):
        return data
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    moved = []
    for old, new in MOVED_KEYS.items():
        section, name = old.split(".")
        src = out.get(section)
        if not isinstance(src, dict) or name not in src:
            continue
        value = src.pop(name)
        *path, leaf = new.split(".")
        node = out
        for part in path:
            child = node.get(part)
            child = dict(child) if isinstance(child, dict) else ({} if child is None else child)
            if not isinstance(child, dict):
                raise ConfigError(f"{where}: config key '{'.'.join(path)}' must be a mapping "
                                  f"(it receives the moved key {old} -> {new})")
            node[part] = child
            node = child
        if leaf in node and node[leaf] != value:
            from .quoting import short

            raise ConfigError(f"{where}: config key {old}={short(value)} (the old name of {new}) "
                              f"and {new}={short(node[leaf])} disagree; keep only {new}")
        node[leaf] = value
        moved.append(old)
    if moved:
        _note_moved(moved, where)
    return out
