"""Prompt groups: the :class:`Vocabulary` (``J`` groups of prompts and the Occ3D label of each
group) and its parser, no prototypes read and no voxels.

User prompt groups: YAML (:meth:`Vocabulary.from_yaml`) -- a list of ``{label: <Occ3D label
int or name>, prompts: [...]}`` (optionally under a top-level ``groups:`` key) -- or strings
``"car|vehicle=4"`` / ``"car|vehicle=car"`` (:meth:`Vocabulary.from_strings`), or the config's
``vocab.groups`` holding either form (:meth:`Vocabulary.from_config`). :func:`groups_problem`
(the rule behind ``vocab.groups`` in :mod:`gausstr.config_ranges`) and :func:`prompt_count`
(:mod:`gausstr.budget`) read ``vocab.groups`` with the same parser. :mod:`gausstr.vocab` (the
occupancy decision) re-exports these names.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Sequence

import torch
from torch import Tensor

from .classes import DEFAULT_GROUP_LABELS, DEFAULT_GROUPS, FREE, OCC3D_CLASSES
from .errors import GausstrError
from .quoting import short

__all__ = ["Vocabulary", "parse_label", "groups_problem", "prompt_count"]

_LABEL_ALIASES = {"sky": FREE, "empty": FREE, "person": 7, "road": 11, "cone": 8}


def parse_label(label) -> int:
    """Occ3D label 0..17 from an int or a class name (``"car"``, ``"driveable surface"``,
    ``"free"``/``"sky"`` -> 17). Raises :class:`GausstrError` for anything else."""
    if isinstance(label, bool):
        raise GausstrError(f"Occ3D label {label!r} is not a label; use 0..17 or a class name")
    if isinstance(label, int) or (isinstance(label, str) and label.strip().isdigit()):
        if isinstance(label, str) and len(label.strip()) > 4:  # int() refuses 4300+ digits
            raise GausstrError(f"Occ3D label {_short(label)} is out of range "
                               f"0..{len(OCC3D_CLASSES) - 1}")
        v = int(label)
        if not 0 <= v < len(OCC3D_CLASSES):
            raise GausstrError(f"Occ3D label {_short(v)} is out of range "
                               f"0..{len(OCC3D_CLASSES) - 1}")
        return v
    if isinstance(label, str):
        key = label.strip().lower().replace(" ", "_").replace("-", "_")
        if key in OCC3D_CLASSES:
            return OCC3D_CLASSES.index(key)
        if key in _LABEL_ALIASES:
            return _LABEL_ALIASES[key]
    raise GausstrError(f"unknown Occ3D label {_short(label)}; use 0..17 or one of: "
                       f"{', '.join(OCC3D_CLASSES)}")


class Vocabulary:
    """Prompt groups and the Occ3D label of each group.

    Args:
        groups: ``J`` non-empty lists of prompts (strings); a prompt may appear in one group only.
        group_labels: ``J`` Occ3D labels (ints 0..17 or class names); 17 (free) for "sky"-like
            groups.
    Attributes:
        groups, group_labels (ints), prompts (the ``K`` prompts flattened in group order),
        prompt_group (``[K]`` int64 group index of each prompt).
    """

    def __init__(self, groups: Sequence[Sequence[str]], group_labels: Sequence):
        clean, labels = _clean_groups(groups, group_labels)
        self.groups = clean
        self.group_labels = labels
        self.prompts = [p for g in clean for p in g]
        self.prompt_group = torch.tensor([j for j, g in enumerate(clean) for _ in g],
                                         dtype=torch.int64)

    # ---------------------------------------------------------------- constructors

    @classmethod
    def default(cls) -> Vocabulary:
        """The authors' 16 prompt groups (21 prompts) and their Occ3D labels."""
        return cls([list(g) for g in DEFAULT_GROUPS], list(DEFAULT_GROUP_LABELS))

    @classmethod
    def from_list(cls, items: Iterable) -> Vocabulary:
        """From ``[{label: L, prompts: [...]}, ...]`` and/or ``"a|b=L"`` strings."""
        return cls(*_parse_items(items))

    @classmethod
    def from_strings(cls, items: Iterable[str]) -> Vocabulary:
        """From command-line strings ``"car|vehicle=4"`` (prompts joined by ``|``, ``=`` then
        the Occ3D label as an int or class name)."""
        return cls.from_list(list(items))

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> Vocabulary:
        """From a YAML file: a list of ``{label, prompts}`` groups (or ``{groups: [...]}``)."""
        from .yaml_bounded import load_yaml_file

        p = Path(path)
        if p.is_dir():
            raise GausstrError(f"prompt-group file {p} is a directory; name a YAML file of groups")
        if not p.is_file():
            raise GausstrError(f"prompt-group file {p} not found")
        # bounded: no alias bomb, duplicate key, binary / non-UTF-8 file or deep nesting
        data = load_yaml_file(p, "prompt-group file")
        if isinstance(data, dict) and "groups" in data:
            data = data["groups"]
        if not isinstance(data, list) or not data:
            raise GausstrError(f"prompt-group file {p} must hold a non-empty list of groups "
                               "{label: <Occ3D label>, prompts: [...]}")
        return cls.from_list(data)

    @classmethod
    def from_config(cls, vocab_cfg) -> Vocabulary:
        """From ``cfg.vocab.groups``: ``[]`` -> :meth:`default`; a list of ``{label, prompts}``
        mappings or ``"a|b=label"`` strings; or one YAML path (``["groups.yaml"]``, or the bare
        string ``"groups.yaml"``)."""
        items = _config_items(getattr(vocab_cfg, "groups", None))
        if items is None:
            return cls.default()
        if isinstance(items, str):
            return cls.from_yaml(items)
        return cls.from_list(items)

    # ---------------------------------------------------------------- helpers

    def __len__(self) -> int:
        return len(self.groups)

    def __repr__(self) -> str:
        body = ", ".join(f"{'|'.join(g)}={lab}" for g, lab in zip(self.groups, self.group_labels))
        return f"Vocabulary({body})"

    def __eq__(self, other) -> bool:
        return (isinstance(other, Vocabulary) and self.groups == other.groups
                and self.group_labels == other.group_labels)

    def to_list(self) -> list[dict]:
        """``[{label, prompts}, ...]`` (YAML / config friendly)."""
        return [{"label": lab, "prompts": list(g)} for g, lab in zip(self.groups, self.group_labels)]

    def select(self, prototypes: Tensor, prompts: Sequence[str] | None) -> Tensor:
        """Rows of ``prototypes [K', C]`` in this vocabulary's prompt order.

        ``prompts`` names the rows (case-insensitive); None means the rows already are this
        vocabulary's prompts in order (then ``K'`` must equal ``K``)."""
        _check_prototypes(prototypes)
        if prompts is None:
            if prototypes.shape[0] != len(self.prompts):
                raise GausstrError(f"the text prototypes have {prototypes.shape[0]} rows but the "
                                   f"vocabulary has {len(self.prompts)} prompts; give the "
                                   "prototypes' prompt list or prototypes made for these prompts")
            return prototypes
        names = [str(p).strip().lower() for p in prompts]
        if len(names) != prototypes.shape[0]:
            raise GausstrError(f"{len(names)} prompts for {prototypes.shape[0]} prototype rows")
        pos = {p: i for i, p in enumerate(names)}
        missing = [p for p in self.prompts if p.lower() not in pos]
        if missing:
            raise GausstrError(f"no text prototype for prompt(s) {missing}; the prototypes hold "
                               f"{list(prompts)} -- embed the missing prompts (`gausstr prepare "
                               "text`) or drop them from the groups")
        idx = torch.tensor([pos[p.lower()] for p in self.prompts], device=prototypes.device)
        return prototypes[idx]


def _config_items(groups):
    """What ``vocab.groups`` names, as :meth:`Vocabulary.from_config` reads it: None (empty:
    the default groups), a YAML path (``str``) or the list of group items."""
    items = groups or []
    if isinstance(items, str):
        items = [items]
    elif isinstance(items, (list, tuple)):
        items = list(items)
    else:
        raise GausstrError(f"vocab.groups must be a list of prompt groups or one YAML path, "
                           f"got {type(items).__name__}")
    if not items:
        return None
    if len(items) == 1 and isinstance(items[0], str) and \
            items[0].lower().endswith((".yaml", ".yml")):
        return items[0]
    return items


def _parse_items(items: Iterable) -> tuple[list, list]:
    """``(groups, labels)`` of ``[{label, prompts}, ...]`` mappings and ``"a|b=L"`` strings
    (:meth:`Vocabulary.from_list`)."""
    groups, labels = [], []
    for i, it in enumerate(items):
        if isinstance(it, str):
            g, lab = _parse_group_string(it)
        elif isinstance(it, dict):
            unknown = set(it) - {"label", "prompts"}
            if unknown or "prompts" not in it or "label" not in it:
                raise GausstrError(f"prompt group {i} must be {{label: <Occ3D label>, "
                                   f"prompts: [...]}}, got {_short(it)}")
            g = it["prompts"]
            if isinstance(g, str):
                g = [g]
            elif not isinstance(g, (list, tuple)) or not all(
                    isinstance(p, (str, int, float)) and not isinstance(p, bool) for p in g):
                raise GausstrError(f"prompt group {i}: prompts must be a list of strings, got "
                                   f"{_short(g)}")
            g = list(g)
            lab = it["label"]
        else:
            raise GausstrError(f"prompt group {i} must be a mapping {{label, prompts}} or a "
                               f"string 'prompt|prompt=label', got {_short(it)}")
        groups.append(g)
        labels.append(lab)
    return groups, labels


def _clean_groups(groups, group_labels) -> tuple[list[list[str]], list[int]]:
    """The checked ``(groups, labels)`` of :class:`Vocabulary` (no torch): every group a list
    of non-empty prompts, each prompt in one group only, one Occ3D label per group."""
    if isinstance(groups, (str, bytes)) or not isinstance(groups, Sequence) or not groups:
        raise GausstrError("the vocabulary needs at least one prompt group (a list of lists "
                           "of prompts)")
    clean: list[list[str]] = []
    seen: dict[str, int] = {}
    for j, g in enumerate(groups):
        if isinstance(g, str):
            g = [g]
        g = [str(p).strip() for p in g]
        if not g or any(not p for p in g):
            raise GausstrError(f"prompt group {j} ({_short(list(g))}) is empty or has an empty "
                               "prompt; every group needs at least one non-empty prompt")
        for p in g:
            if p.lower() in seen:
                raise GausstrError(f"prompt {_short(p)} is in groups {seen[p.lower()]} and {j}; "
                                   "a prompt may belong to one group only")
            seen[p.lower()] = j
        clean.append(g)
    labels = list(group_labels) if group_labels is not None else []
    if len(labels) != len(clean):
        raise GausstrError(f"the label map has {len(labels)} labels for {len(clean)} prompt "
                           "groups; give one Occ3D label per group")
    return clean, [parse_label(v) for v in labels]


def groups_problem(groups) -> str | None:
    """What is wrong with a config's ``vocab.groups`` as :meth:`Vocabulary.from_config` would
    read it, or None. The inline groups are parsed whole (the same parser); a YAML path is
    only named here (its file is read when the vocabulary is built: a checkpoint's relative
    path resolves later). The rule behind ``vocab.groups`` in :mod:`gausstr.config_ranges`."""
    try:
        items = _config_items(groups)
        if isinstance(items, list):
            _clean_groups(*_parse_items(items))
    except GausstrError as e:
        return str(e)
    return None


def prompt_count(groups) -> int | None:
    """The number of prompts ``vocab.groups`` holds inline (the default groups' 21 when empty),
    None for a YAML path (its file not read) or groups that do not parse."""
    try:
        items = _config_items(groups)
        if items is None:
            return sum(len(g) for g in DEFAULT_GROUPS)
        if isinstance(items, str):
            return None
        return sum(len(g) for g in _parse_items(items)[0])
    except GausstrError:
        return None


def _short(value) -> str:
    return short(value)


def _parse_group_string(text: str):
    if "=" not in text:
        raise GausstrError(f"prompt group {_short(text)} has no label: write it as "
                           "'prompt|prompt=<Occ3D label or class name>', e.g. 'car|vehicle=4'")
    prompts, label = text.rsplit("=", 1)
    return [p for p in (s.strip() for s in prompts.split("|"))], label.strip()



def _check_prototypes(t) -> None:
    if not isinstance(t, Tensor) or t.ndim != 2 or t.shape[0] < 1 or t.shape[1] < 1:
        raise GausstrError(f"text prototypes must be a [K, C] tensor, got "
                           f"{tuple(getattr(t, 'shape', ())) or type(t).__name__}")
