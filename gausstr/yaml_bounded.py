"""A bounded YAML reader: config files, prompt-group files and ``--set`` values read by
PyYAML's safe loader within limits (:func:`load_yaml_file`, :func:`load_yaml_text`,
:func:`yaml_value`). An alias bomb, values nested more than 64 deep, a key given twice, a
binary / non-UTF-8 / huge file or a directory is one :class:`gausstr.errors.ConfigError` naming
the file and line. :mod:`gausstr.config` reads its files through it (and re-exports these
names)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from .errors import ConfigError
from .quoting import short

__all__ = ["load_yaml_file", "load_yaml_text", "yaml_value"]

_MAX_FILE_BYTES = 2 * 2**20  # a config (or prompt-group file) is a small text file (PyYAML
# reads ~100 kB/s: 2 MiB is some 20 s)
_MAX_DEPTH = 64  # nesting of values (a config is sections of a few levels)
_MAX_VALUES = 250_000  # values once every alias is expanded (a billion laughs has 10**9)


class _BoundedLoader(yaml.SafeLoader):
    """PyYAML's safe loader that refuses, with a :class:`ConfigError` naming ``where`` (and the
    line), what would blow up later instead of loading it: values nested deeper than
    :data:`_MAX_DEPTH` (RecursionError), aliases that expand to more than :data:`_MAX_VALUES`
    values (alias bombs: the message, the merge and every copy would hold them all), an alias
    inside its own anchor, and a key given twice in one mapping (the last would win without a
    word). The node graph is composed and measured before any value is constructed."""

    def __init__(self, stream: str, where: str):
        super().__init__(stream)
        self.where = where
        self._depth = 0

    def compose_node(self, parent, index):
        self._depth += 1
        try:
            if self._depth > _MAX_DEPTH:
                line = self.peek_event().start_mark.line + 1
                raise ConfigError(f"{self.where} line {line}: values nested more than "
                                  f"{_MAX_DEPTH} levels deep; a config holds sections of a few "
                                  "levels (flatten the value)")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def measure(self, root) -> None:
        """Refuse ``root``'s graph past the limits (expanded size, depth, self-reference,
        duplicate keys): one visit per node, aliases counted as often as they are used."""
        memo: dict[int, tuple[int, int]] = {}  # id(node) -> (expanded values, height)
        open_: set[int] = set()

        def visit(node, depth: int) -> tuple[int, int]:
            key = id(node)
            if key in open_:
                raise ConfigError(f"{self.where} line {node.start_mark.line + 1}: an alias "
                                  "refers to the value it is part of (a recursive value); write "
                                  "the value out")
            if key not in memo:
                open_.add(key)
                size, height = 1, 0
                if isinstance(node, yaml.MappingNode):
                    self._no_duplicates(node)
                    children = [n for pair in node.value for n in pair]
                elif isinstance(node, yaml.SequenceNode):
                    children = node.value
                else:
                    children = []
                for child in children:
                    s, h = visit(child, depth + 1)
                    size, height = size + s, max(height, h + 1)
                    if size > _MAX_VALUES:
                        raise ConfigError(
                            f"{self.where} line {node.start_mark.line + 1}: its aliases (*name) "
                            f"expand to more than {_MAX_VALUES:,} values (an alias bomb?); write "
                            "the values out or use fewer aliases")
                open_.discard(key)
                memo[key] = (size, height)
            size, height = memo[key]
            if depth + height > _MAX_DEPTH:
                raise ConfigError(f"{self.where} line {node.start_mark.line + 1}: values nested "
                                  f"more than {_MAX_DEPTH} levels deep once its aliases are "
                                  "expanded; flatten the value")
            return memo[key]

        visit(root, 0)

    def _no_duplicates(self, node) -> None:
        seen: dict = {}
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or \
                    key_node.tag == "tag:yaml.org,2002:merge":
                continue
            k = self.construct_object(key_node)
            line = key_node.start_mark.line + 1
            try:
                if k in seen:
                    raise ConfigError(f"{self.where} line {line}: key {short(k)} is given twice "
                                      f"(also on line {seen[k]}); the last would win silently: "
                                      "keep one")
                seen[k] = line
            except TypeError:  # an unhashable key: the constructor names it
                continue


def _load_bounded(text: str, where: str) -> Any:
    """``yaml.safe_load(text)`` within the limits of :class:`_BoundedLoader`; a syntax error
    is a ``yaml.YAMLError`` (the callers word it), a value past the limits a ConfigError."""
    loader = _BoundedLoader(text, where)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        loader.measure(node)
        return loader.construct_document(node)
    except ConfigError:
        raise
    except RecursionError:  # a stack already deep when called: still one line
        raise ConfigError(f"{where}: values nested too deeply to read; flatten them") from None
    except ValueError as e:  # int() of a number past 4300 digits, say
        raise ConfigError(f"{where}: a value cannot be read ({short(str(e), 120)}); is it the "
                          "right file?") from None
    finally:
        loader.dispose()


def load_yaml_text(text: str, where: str = "config") -> Any:
    """``text`` parsed as YAML (safe tags only) within bounds: an alias bomb, values nested
    more than 64 deep, a recursive alias or a key given twice raise :class:`ConfigError`
    naming ``where`` and the line, as does a syntax error (its message cut short)."""
    try:
        return _load_bounded(text, where)
    except yaml.YAMLError as e:
        raise ConfigError(f"{where} is not valid YAML: {_yaml_problem(e)}") from None


def _yaml_problem(e: yaml.YAMLError) -> str:
    """One short line of a YAML error: its problem, context and line / column (PyYAML's own
    message spans lines and quotes the offending text)."""
    if isinstance(e, yaml.MarkedYAMLError) and (e.problem or e.context):
        parts = [p for p in (e.context, e.problem) if p]
        mark = e.problem_mark or e.context_mark
        at = f" (line {mark.line + 1}, column {mark.column + 1})" if mark is not None else ""
        text = " ".join(" ".join(parts).split()) + at
    else:
        text = " ".join(str(e).split())
    return text if len(text) <= 200 else text[:197] + "..."


def _read_text(path: Path, what: str) -> str:
    """The UTF-8 text of the file ``path``, or a :class:`ConfigError` saying why not (a
    directory, not a regular file, too large, binary, not UTF-8, unreadable)."""
    if path.is_dir():
        raise ConfigError(f"{what} {path} is a directory, not a YAML file")
    if not path.is_file():
        raise ConfigError(f"{what} {path} is not found (or is not a regular file)")
    try:
        size = path.stat().st_size
        if size > _MAX_FILE_BYTES:
            raise ConfigError(f"{what} {path} is {size / 2**20:.1f} MiB; a YAML config is a "
                              f"small text file (at most {_MAX_FILE_BYTES // 2**20} MiB): is it "
                              "the right file?")
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(f"{what} {path} cannot be read: {e.strerror or e}") from None
    if b"\0" in data[:_MAX_FILE_BYTES]:
        raise ConfigError(f"{what} {path} is a binary file, not YAML text: is it the right file?")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{what} {path} is not UTF-8 text (byte 0x{data[e.start]:02x} at "
                          f"offset {e.start}); save it as UTF-8") from None


def load_yaml_file(path: str | Path, what: str = "config") -> Any:
    """The YAML file ``path`` read within bounds (:func:`load_yaml_text`; a binary, non-UTF-8,
    huge or missing file, or a directory, raises :class:`ConfigError` naming ``what`` and the
    path)."""
    path = Path(path)
    return load_yaml_text(_read_text(path, what), f"{what} {path}")



def yaml_value(raw: str, where: str = "override") -> Any:
    """A ``--set`` value: ``raw`` parsed as YAML within the bounds of :func:`load_yaml_text`
    (an alias bomb, deep nesting or a duplicate key raise :class:`ConfigError` naming
    ``where``), ``raw`` itself when it is not YAML, ``""`` when blank."""
    if not raw.strip():
        return ""
    try:
        return _load_bounded(raw, where)
    except yaml.YAMLError:
        return raw
