"""Restricted unpicklers for the pickle files gausstr reads but did not write.

Two kinds of foreign pickles are read: the authors' mmengine checkpoints
(:func:`gausstr.convert.read_official`, through ``torch.load(pickle_module=...)``) and mmdet3d
info files (``gausstr prepare nuscenes --from-mmdet3d-infos``, :func:`load_info_pickle`).
Neither may run code or change anything outside the objects it builds:

* **globals**: only a fixed table of ``(module, name)`` pairs resolves, to objects already
  imported (no module named in the file is ever imported). Any other global becomes an inert
  :class:`Opaque` placeholder class (``unknown="placeholder"``) or a :class:`GausstrError`
  naming it (``unknown="refuse"``);
* **state** (the ``BUILD`` opcode, i.e. ``__setstate__`` / ``__dict__`` updates / ``setattr``):
  only on an instance of a known container type (with a plain attribute dict), a placeholder,
  or, for the info files, a numpy array or dtype. A ``BUILD`` on anything else (a function, a
  class, a torch dtype, a tensor, ...) is refused naming it: with the stock unpickler a crafted
  file could, e.g., set ``torch._utils._rebuild_tensor_v2.__defaults__`` and negate every
  tensor loaded afterwards in the process;
* **items** (``SETITEM(S)`` / ``APPEND(S)`` / ``ADDITEMS``): only on dicts, lists, sets and
  placeholders of this file;
* the allowed callables build fresh objects only; the few that could do more are replaced by
  checked versions (``_codecs.encode``: text codecs only; ``copyreg._reconstructor``:
  placeholders only; ``torch._tensor._rebuild_from_type_v2``: drops the foreign type;
  ``torch._utils._rebuild_parameter_with_state``: plain attribute names only; ``numpy.dtype``:
  always a fresh copy, never the shared builtin dtype object).

This is the pure-Python ``pickle._Unpickler`` (the C unpickler has no per-opcode hook); the
files are small (tensor data is outside the pickle in a torch zip file), so the cost is a few
milliseconds per thousand tensors.
"""

from __future__ import annotations

import _compat_pickle
import io
import os
import pickle
import re
import types
from collections import OrderedDict, defaultdict
from pathlib import Path
from typing import Any, Mapping

from .errors import GausstrError

__all__ = ["Opaque", "Policy", "restricted_unpickler", "pickle_module", "checkpoint_policy",
           "info_policy", "load_info_pickle", "load_error_reason", "torch_file_problem"]


class Opaque:
    """Inert stand-in for a class the restricted unpickler does not rebuild.

    ``module`` / ``name`` say what it replaced; ``args`` / ``state`` / ``items`` keep the pickled
    data (plain containers, tensors or other placeholders) for inspection. Never executes
    anything of the original class.
    """

    module = "?"
    name = "?"

    def __new__(cls, *args, **kwargs):
        obj = super().__new__(cls)
        obj.args, obj.state, obj.items = args, None, []
        return obj

    def __init__(self, *args, **kwargs):
        pass

    def __setstate__(self, state):
        self.state = state

    def __setitem__(self, key, value):
        self.items.append((key, value))

    def append(self, value):
        self.items.append(value)

    def extend(self, values):
        self.items.extend(values)

    def __repr__(self) -> str:
        return f"<placeholder for {self.module}.{self.name}>"


def _is_placeholder(obj) -> bool:
    return isinstance(obj, Opaque) and not isinstance(obj, type)


def describe(obj) -> str:
    """``class torch.nn.parameter.Parameter`` / ``function torch._utils._rebuild_tensor_v2`` /
    ``a torch.dtype object (torch.float32)``: what a refused object is, by its full name."""
    if isinstance(obj, type):
        return f"class {obj.__module__}.{obj.__qualname__}"
    if isinstance(obj, (types.FunctionType, types.BuiltinFunctionType, types.MethodType)):
        mod = getattr(obj, "__module__", None) or "?"
        return f"function {mod}.{getattr(obj, '__qualname__', obj.__name__)}"
    t = type(obj)
    text = repr(obj) if t.__module__ == "torch" else ""  # dtypes / devices / sizes: short
    return f"a {t.__module__}.{t.__qualname__} object" + (f" ({text[:60]})" if text else "")


class Policy:
    """What one restricted read may build.

    Args:
        what: how messages name the file (``"official checkpoint a.pth"``).
        allowed: ``{(module, name): object}``, the globals that resolve.
        unknown: ``"placeholder"``: other globals become :class:`Opaque` subclasses (their
            dotted names appended to ``seen``); ``"refuse"``: a :class:`GausstrError`.
        dict_state_types: exact types whose instances may take a ``BUILD`` attribute dict
            (plain, non-dunder string keys; no slot state).
        setstate_types: types whose own ``__setstate__`` is trusted on fresh instances
            (numpy arrays / dtypes).
    """

    def __init__(self, what: str, allowed: Mapping[tuple[str, str], Any],
                 unknown: str = "refuse", seen: list | None = None,
                 dict_state_types: tuple = (OrderedDict, defaultdict),
                 setstate_types: tuple = (), hint: str = ""):
        if unknown not in ("placeholder", "refuse"):
            raise GausstrError(f"unknown={unknown!r}: use 'placeholder' or 'refuse'")
        self.what, self.allowed, self.unknown = what, dict(allowed), unknown
        self.seen = seen if seen is not None else []
        self.dict_state_types, self.setstate_types = tuple(dict_state_types), tuple(setstate_types)
        self.hint = hint
        self.cache: dict[tuple[str, str], type] = {}

    def refuse(self, msg: str) -> GausstrError:
        return GausstrError(f"{self.what}: {msg}")


_DUNDER = re.compile(r"^__.*__$")


def _plain_attrs(state) -> bool:
    return isinstance(state, dict) and all(type(k) is str and not _DUNDER.match(k)
                                           for k in state)


class RestrictedUnpickler(pickle._Unpickler):
    """Pure-Python unpickler enforcing a :class:`Policy` (set as the class attribute
    ``policy`` by :func:`restricted_unpickler`)."""

    policy: Policy
    dispatch = dict(pickle._Unpickler.dispatch)

    def find_class(self, module, name):
        p = self.policy
        if self.proto < 3 and self.fix_imports:  # Python 2 names, as the stock unpickler
            if (module, name) in _compat_pickle.NAME_MAPPING:
                module, name = _compat_pickle.NAME_MAPPING[(module, name)]
            elif module in _compat_pickle.IMPORT_MAPPING:
                module = _compat_pickle.IMPORT_MAPPING[module]
        key = (str(module), str(name))
        if key in p.allowed:
            return p.allowed[key]
        dotted = f"{module}.{name}"
        if p.unknown == "refuse":
            raise p.refuse(f"holds an object of class '{dotted}', which the restricted reader "
                           f"does not rebuild{p.hint}")
        if key not in p.cache:
            p.cache[key] = type(f"Opaque[{dotted}]", (Opaque,), {"module": key[0],
                                                                  "name": key[1]})
            p.seen.append(dotted)
        return p.cache[key]

    def load(self):
        try:
            return super().load()
        except GausstrError as e:  # from a checked callable: say which file
            if str(e).startswith(self.policy.what):
                raise
            raise self.policy.refuse(str(e)) from None

    def persistent_load(self, pid):  # torch.load sets its own on the instance
        raise self.policy.refuse("holds a persistent id (not a plain pickle)")

    # -- opcodes that change an existing object: only the file's own containers

    def load_build(self):
        p = self.policy
        state, inst = self.stack[-1], self.stack[-2]
        if _is_placeholder(inst) or (isinstance(inst, p.setstate_types)
                                     and not isinstance(inst, type)):
            return pickle._Unpickler.load_build(self)
        if type(inst) in p.dict_state_types:
            slots = None
            if isinstance(state, tuple) and len(state) == 2:
                state, slots = state
            if (state is None or _plain_attrs(state)) and not slots:
                return pickle._Unpickler.load_build(self)
            raise p.refuse(f"sets attributes {sorted(map(repr, state or {}))[:3]} / slots of "
                           f"{describe(inst)} (pickle BUILD): only plain attribute names are "
                           "allowed; the file is malformed or crafted")
        raise p.refuse(f"tries to set the state of {describe(inst)} (pickle BUILD), which the "
                       "restricted reader refuses: only the file's own containers and "
                       "placeholders take state; the file is malformed or crafted to alter "
                       "code loaded in this process")

    def _items_target(self, op: str, kinds: tuple):
        target = self.stack[-1]
        if type(target) in kinds or _is_placeholder(target):
            return target
        raise self.policy.refuse(f"tries to add items to {describe(target)} (pickle {op}), "
                                 "which the restricted reader refuses: the file is malformed "
                                 "or crafted")

    def load_setitem(self):
        value, key = self.stack.pop(), self.stack.pop()
        self._items_target("SETITEM", (dict, OrderedDict, defaultdict))[key] = value

    def load_setitems(self):
        items = self.pop_mark()
        target = self._items_target("SETITEMS", (dict, OrderedDict, defaultdict))
        for i in range(0, len(items), 2):
            target[items[i]] = items[i + 1]

    def load_append(self):
        value = self.stack.pop()
        self._items_target("APPEND", (list,)).append(value)

    def load_appends(self):
        items = self.pop_mark()
        self._items_target("APPENDS", (list,)).extend(items)

    def load_additems(self):
        items = self.pop_mark()
        self._items_target("ADDITEMS", (set,)).update(items)

    dispatch[pickle.BUILD[0]] = load_build
    dispatch[pickle.SETITEM[0]] = load_setitem
    dispatch[pickle.SETITEMS[0]] = load_setitems
    dispatch[pickle.APPEND[0]] = load_append
    dispatch[pickle.APPENDS[0]] = load_appends
    dispatch[pickle.ADDITEMS[0]] = load_additems


def restricted_unpickler(policy: Policy) -> type[RestrictedUnpickler]:
    """A :class:`RestrictedUnpickler` subclass bound to ``policy`` (torch instantiates the
    class itself, so the policy travels on the class)."""
    return type("RestrictedUnpickler", (RestrictedUnpickler,), {"policy": policy})


def pickle_module(policy: Policy) -> types.ModuleType:
    """A module object for ``torch.load(pickle_module=...)``: ``Unpickler``, ``load``,
    ``loads`` enforcing ``policy``."""
    cls = restricted_unpickler(policy)

    def load(f, **kwargs):
        return cls(f, **kwargs).load()

    def loads(data, **kwargs):
        return load(io.BytesIO(data), **kwargs)

    mod = types.ModuleType("gausstr_restricted_pickle")
    mod.Unpickler, mod.load, mod.loads = cls, load, loads
    mod.UnpicklingError = pickle.UnpicklingError
    return mod


# ----------------------------------------------------------------------------- checked callables

_TEXT_CODECS = {"latin1", "latin-1", "latin_1", "iso-8859-1", "iso8859-1", "utf-8", "utf8",
                "utf_8", "ascii"}


def _encode(obj, encoding="utf-8", errors="strict"):
    """``_codecs.encode`` (protocol-2 ``bytes``) limited to str through a text codec: no codec
    search, so no ``encodings.*`` import driven by the file."""
    if type(obj) is not str or not isinstance(encoding, str) or \
            encoding.lower() not in _TEXT_CODECS or errors not in ("strict", "surrogateescape"):
        raise GausstrError(f"_codecs.encode({type(obj).__name__}, {encoding!r}) refused: only "
                           "str through a text codec")
    return obj.encode(encoding, errors)


def _builtin_globals() -> dict:
    import builtins

    out = {("collections", "OrderedDict"): OrderedDict,
           ("collections", "defaultdict"): defaultdict, ("_codecs", "encode"): _encode}
    for name in ("set", "frozenset", "slice", "complex", "bytearray", "list", "dict", "tuple",
                 "int", "float", "str", "bool", "bytes"):
        out[("builtins", name)] = getattr(builtins, name)
    return out


def _reconstructor(cls, base, state=None):
    """Safe ``copyreg._reconstructor`` (protocol 0/1 objects): placeholders only."""
    if isinstance(cls, type) and issubclass(cls, Opaque):
        obj = cls()
        obj.state = state
        return obj
    raise GausstrError(f"copyreg._reconstructor of {describe(cls)} refused")


def _rebuild_from_type_v2(func, new_type, args, state):
    """Safe ``torch._tensor._rebuild_from_type_v2``: rebuilds with an allowed ``func`` and
    keeps plain tensors / parameters (a foreign tensor subclass becomes a plain tensor; its
    pickled ``state`` is dropped)."""
    import torch

    if not callable(func) or (isinstance(func, type) and issubclass(func, Opaque)):
        return func(*args) if callable(func) else func
    ret = func(*args)
    if new_type is torch.nn.Parameter and isinstance(ret, torch.Tensor):
        return torch.nn.Parameter(ret, requires_grad=ret.requires_grad)
    return ret


def _rebuild_parameter_with_state(data, requires_grad, backward_hooks, state):
    """``torch._utils._rebuild_parameter_with_state`` whose state may only name plain
    attributes of the new parameter."""
    import torch

    parts = state if isinstance(state, tuple) else (state,)
    if not all(part is None or _plain_attrs(part) for part in parts):
        raise GausstrError("a parameter's pickled state names non-plain attributes: refused")
    return torch._utils._rebuild_parameter_with_state(data, requires_grad, backward_hooks,
                                                      state)


def checkpoint_policy(what: str, unknown: str = "placeholder", seen: list | None = None
                      ) -> Policy:
    """What a torch checkpoint written by someone else may build: tensors, parameters,
    storages, dtypes, sizes, devices and plain containers."""
    import torch

    allowed = _builtin_globals()
    for name in ("_rebuild_tensor", "_rebuild_tensor_v2", "_rebuild_tensor_v3",
                 "_rebuild_parameter"):
        if hasattr(torch._utils, name):  # v3: torch >= 2.0
            allowed[("torch._utils", name)] = getattr(torch._utils, name)
    allowed[("torch._utils", "_rebuild_parameter_with_state")] = _rebuild_parameter_with_state
    allowed[("torch", "Size")] = torch.Size
    allowed[("torch", "device")] = torch.device
    allowed[("torch.nn.parameter", "Parameter")] = torch.nn.Parameter
    allowed[("copyreg", "_reconstructor")] = _reconstructor
    allowed[("torch._tensor", "_rebuild_from_type_v2")] = _rebuild_from_type_v2
    for name in dir(torch):
        obj = getattr(torch, name, None)
        if isinstance(obj, torch.dtype):
            allowed[("torch", name)] = obj
    return Policy(what, allowed, unknown, seen,
                  hint=" (use unknown='placeholder' to read it as an inert placeholder)"
                  if unknown == "refuse" else "")


def _numpy_globals() -> dict:
    import numpy as np

    reconstruct = np.arange(1).__reduce__()[0]  # whatever this numpy calls them
    scalar = np.float64(0).__reduce__()[0]
    frombuffer = np.arange(1).__reduce_ex__(5)[0]

    def dtype(obj, align=False, copy=False):
        # numpy's pickles pass copy=True; a crafted copy=False would hand the shared builtin
        # dtype object to the BUILD that follows
        return np.dtype(obj, align=bool(align), copy=True)

    out = {("numpy", "ndarray"): np.ndarray, ("numpy", "dtype"): dtype}
    for core in ("numpy.core", "numpy._core"):
        out[(f"{core}.multiarray", "_reconstruct")] = reconstruct
        out[(f"{core}.multiarray", "scalar")] = scalar
        out[(f"{core}.numeric", "_frombuffer")] = frombuffer
    return out


def info_policy(what: str) -> Policy:
    """What an mmdet3d info file may build: plain containers, numbers, strings, numpy arrays,
    dtypes and scalars; any other global is refused by name."""
    import numpy as np

    allowed = _builtin_globals()
    allowed.update(_numpy_globals())
    return Policy(what, allowed, "refuse", setstate_types=(np.ndarray, np.dtype),
                  hint=" (info files hold dicts, lists, numbers, strings and numpy arrays)")


def load_info_pickle(path: str | os.PathLike, what: str | None = None):
    """Read a pickle of plain data + numpy (an mmdet3d info ``.pkl``) with the restricted
    unpickler. A missing, unreadable or hostile file raises :class:`GausstrError`."""
    path = Path(path)
    what = what or f"info file {path}"
    cls = restricted_unpickler(info_policy(what))
    try:
        with open(path, "rb") as f:
            return cls(f).load()
    except GausstrError:
        raise
    except RecursionError:
        raise GausstrError(f"{what}: nested too deeply to read") from None
    except Exception as e:  # noqa: BLE001 - truncated / corrupt / not a pickle
        raise GausstrError(f"cannot read {what}: {type(e).__name__}: {_first_line(e)}"
                           ) from None


# ----------------------------------------------------------------------------- messages

def _first_line(e: BaseException, limit: int = 300) -> str:
    text = next((ln.strip() for ln in str(e).splitlines() if ln.strip()), "")
    return text[:limit] if text else type(e).__name__


_GLOBAL_RX = (re.compile(r"GLOBAL ([\w.]+) was not an allowed global"),
              re.compile(r"unsupported GLOBAL ([\w.]+)"),
              re.compile(r"Unsupported global: GLOBAL ([\w.]+)"))


def _opcode_name(code: int) -> str:
    import pickletools

    return next((op.name for op in pickletools.opcodes if op.code == chr(code)), "?")


# errors the unpickler itself raises on bytes that are not a well-formed pickle
_MALFORMED = (IndexError, KeyError, pickle.UnpicklingError, UnicodeDecodeError, OverflowError)


def load_error_reason(e: BaseException) -> str:
    """One line saying why ``torch.load`` failed, never torch's advice to retry with
    ``weights_only=False``. For a ``weights_only`` refusal, torch's (long, multi-line) message
    is reduced to the offending global's full name, e.g. ``it holds 'posix.system', which
    weights-only loading refuses (a pickled Python object, not tensors / numbers / strings /
    containers)``, or to the refused pickle instruction; a malformed pickle says so (``pop from
    empty list`` alone means nothing to a user); a C format left unfilled by torch (``expected
    %ld got %ld``) is cut off; otherwise the first non-empty line of the error."""
    text = str(e)
    for rx in _GLOBAL_RX:
        m = rx.search(text)
        if m:
            return (f"it holds '{m.group(1)}', which weights-only loading refuses (a pickled "
                    "Python object, not tensors / numbers / strings / containers)")
    m = re.search(r"WeightsUnpickler error:\s*(\S[^\n]*)", text)
    if m:
        why = m.group(1).strip()
        op = re.fullmatch(r"Unsupported operand (\d+)", why)
        if op:
            why = (f"pickle instruction {_opcode_name(int(op.group(1)))} (opcode "
                   f"{op.group(1)}) is not allowed")
        return (f"weights-only loading refuses it: {why[:300]} (the file holds more than "
                "tensors / numbers / strings / containers, or is malformed)")
    if "Weights only load failed" in text:  # torch's advice without a reason we can read
        return ("weights-only loading refuses it (the file holds more than tensors / numbers "
                "/ strings / containers, or is malformed)")
    line = _first_line(e)
    fmt = re.search(r"%l?[dus]", line)
    if fmt:  # torch left a printf format unfilled: the numbers glued after it mean nothing
        line = re.sub(r"[\s:,]*(expected|got)?[\s:,]*$", "", line[:fmt.start()]) or \
            type(e).__name__
        return (f"{line}: a tensor's size does not match the data stored for it (the file is "
                "truncated or corrupt)")
    if isinstance(e, _MALFORMED):
        return (f"its pickled data is malformed or truncated ({type(e).__name__}: {line}); "
                "not a checkpoint gausstr or torch.save wrote, or a damaged copy")
    return line


# a legacy (non-zip) torch file begins with torch's magic number, pickled (protocol 2: LONG1;
# protocols 0 / 1: a text LONG)
_LEGACY_MAGIC = (b"\x80", b"L119547037146038801333356")


def torch_file_problem(path: str | os.PathLike) -> str | None:
    """Why the file ``path`` cannot be a ``torch.save`` file, judged from its first bytes: an
    empty file, a text file, or anything that is neither a torch zip archive nor a legacy
    torch pickle. None when it may be one (``torch.load`` then decides). Without this, the
    pickle machine's own error on such bytes (``pop from empty list``, ``109``) is all a user
    reads."""
    with open(path, "rb") as f:
        head = f.read(64)
    if not head:
        return "the file is empty (0 bytes); not a PyTorch checkpoint"
    if head.startswith(b"PK\x03\x04") or head.startswith(_LEGACY_MAGIC):
        return None
    text = head.decode("utf-8", "ignore")  # (64 bytes may end inside a character)
    printable = len(text) >= len(head) // 2 and all(c.isprintable() or c in "\t\r\n"
                                                    for c in text)
    first = text.strip().splitlines()[0][:40] if text.strip() else ""
    begins = (f"it is text beginning {first!r}" if printable and first
              else f"it begins with the bytes {head[:8]!r}")
    return ("not a PyTorch checkpoint: neither a torch zip archive nor a legacy torch file "
            f"({begins})")

