"""Hostile and malformed files end in one clear error (issue 17, entries 2, 12, 13).

* crafted official checkpoints: the restricted unpickler refuses pickle BUILD / SETITEM /
  APPEND on anything but the file's own containers and placeholders, so an allowed global (a
  torch function, a class, a dtype) cannot be altered: the streams are built opcode by opcode;
* mmdet3d info files go through the same restricted reader (plain data + numpy only), and an
  info file with nothing usable is an error;
* messages say the true thing: the weights-only refusal names the offending global, ``--patch
  0`` / ``embed_dim=-1`` say "positive", a directory given as a checkpoint says so.
"""

from __future__ import annotations

import io
import pickle
import struct
import zipfile
from collections import OrderedDict, defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from gausstr.cli import main
from gausstr.convert import Opaque, read_official
from gausstr.errors import GausstrError

from .test_convert import _save_official

# ----------------------------------------------------------------------------- stream builders


def _str(text: str) -> bytes:
    raw = text.encode()
    return pickle.BINUNICODE + struct.pack("<I", len(raw)) + raw


def _global(module: str, name: str) -> bytes:
    return pickle.GLOBAL + f"{module}\n{name}\n".encode()


def _dict(**items) -> bytes:
    """A dict of str keys -> raw opcode values."""
    out = pickle.EMPTY_DICT
    for k, v in items.items():
        out += _str(k) + v + pickle.SETITEM
    return out


def _stream(payload: bytes) -> bytes:
    """``payload`` (leaves one object, discarded) then ``{"state_dict": {}}``."""
    return (pickle.PROTO + b"\x02" + payload + pickle.POP
            + _dict(state_dict=pickle.EMPTY_DICT) + pickle.STOP)


def _torch_file(path: Path, stream: bytes) -> Path:
    """A torch zip checkpoint whose ``data.pkl`` is ``stream``."""
    buf = io.BytesIO()
    torch.save({}, buf)
    src = zipfile.ZipFile(io.BytesIO(buf.getvalue()))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as out:
        for info in src.infolist():
            out.writestr(info.filename, stream if info.filename.endswith("/data.pkl")
                         else src.read(info.filename))
    return path


NEG = _dict(neg=pickle.NEWTRUE)  # torch tensor metadata: the negative bit
TRUE = pickle.NEWTRUE
F_V2 = torch._utils._rebuild_tensor_v2
F_PARAM = torch._utils._rebuild_parameter


def _slot_build(target: bytes, slots: bytes) -> bytes:
    return target + pickle.NONE + slots + pickle.TUPLE2 + pickle.BUILD


# id -> (payload, message part, (object, attribute) that must stay untouched)
CRAFTED = {
    # every later tensor (even weights_only loads) would come back negated
    "defaults of _rebuild_tensor_v2": (
        _slot_build(_global("torch._utils", "_rebuild_tensor_v2"),
                    _dict(__defaults__=NEG + pickle.TUPLE1)),
        "function torch._utils._rebuild_tensor_v2", (F_V2, "__defaults__")),
    "dict state on a function": (
        _global("torch._utils", "_rebuild_parameter") + _dict(pwned=TRUE) + pickle.BUILD,
        "function torch._utils._rebuild_parameter", (F_PARAM, "pwned")),
    "class attribute of Parameter": (
        _slot_build(_global("torch.nn.parameter", "Parameter"), _dict(gausstr_pwned=TRUE)),
        "class torch.nn.parameter.Parameter", (torch.nn.Parameter, "gausstr_pwned")),
    "setstate of a torch dtype": (
        _global("torch", "float32") + _dict(x=TRUE) + pickle.BUILD, "torch.dtype object",
        (torch.float32, "x")),
    "slots of the OrderedDict class": (
        _slot_build(_global("collections", "OrderedDict"), _dict(x=TRUE)),
        "class collections.OrderedDict", (OrderedDict, "x")),
    "dunder slot of an OrderedDict": (
        _global("collections", "OrderedDict") + pickle.EMPTY_TUPLE + pickle.REDUCE
        + pickle.NONE + _dict(__class__=_global("collections", "defaultdict")) + pickle.TUPLE2
        + pickle.BUILD, "only plain attribute names", None),
    "SETITEM on a function": (
        _global("torch._utils", "_rebuild_tensor_v2") + _str("k") + TRUE + pickle.SETITEM,
        "SETITEM", None),
    "APPEND on a class": (
        _global("builtins", "list") + TRUE + pickle.APPEND, "class builtins.list", None),
    "APPENDS on a placeholder class": (
        _global("evil_module", "Thing") + pickle.MARK + TRUE + pickle.APPENDS,
        "evil_module.Thing", None),
    "a codec search driven by the file": (
        _global("_codecs", "encode") + _str("x") + _str("rot13") + pickle.TUPLE2 + pickle.REDUCE,
        "_codecs.encode", None),
}
# _rebuild_parameter_with_state(None, False, OrderedDict(), {'__torch_function__': str})
CRAFTED["dunder state of a parameter"] = (
    _global("torch._utils", "_rebuild_parameter_with_state") + pickle.MARK + pickle.NONE
    + pickle.NEWFALSE + _global("collections", "OrderedDict") + pickle.EMPTY_TUPLE
    + pickle.REDUCE + _dict(__torch_function__=_global("builtins", "str")) + pickle.TUPLE
    + pickle.REDUCE, "non-plain attributes", (torch.nn.Parameter, "__torch_function__"))


def _snapshot(target):
    if target is None:
        return None
    obj, attr = target
    return getattr(obj, attr, "<absent>")


def _restore(target, before):
    if target is None:
        return
    obj, attr = target
    try:
        if before == "<absent>":
            if attr in getattr(obj, "__dict__", {}):
                delattr(obj, attr)
        elif getattr(obj, attr, None) is not before:
            setattr(obj, attr, before)
    except (AttributeError, TypeError):
        pass


@pytest.mark.parametrize("unknown", ["placeholder", "refuse"])
@pytest.mark.parametrize("case", list(CRAFTED))
def test_crafted_checkpoint_cannot_alter_allowed_globals(tmp_path, case, unknown):
    payload, message, target = CRAFTED[case]
    path = _torch_file(tmp_path / "crafted.pth", _stream(payload))
    before = _snapshot(target)
    try:
        with pytest.raises(GausstrError) as err:
            read_official(path, unknown=unknown)
        assert message in str(err.value) and str(path) in str(err.value)
        assert _snapshot(target) is before or _snapshot(target) == before
    finally:
        _restore(target, before)
    # tensors loaded afterwards are intact
    good = tmp_path / "good.pt"
    torch.save({"a": torch.ones(2)}, good)
    assert torch.equal(torch.load(good, weights_only=True)["a"], torch.ones(2))


def test_crafted_checkpoint_cli_strict_exits_2_and_leaves_torch_alone(tmp_path, capsys):
    path = _torch_file(tmp_path / "crafted.pth", _stream(CRAFTED["defaults of "
                                                                 "_rebuild_tensor_v2"][0]))
    before = F_V2.__defaults__
    try:
        for strict in ([], ["--strict"]):
            rc = main(["convert", "--official", str(path), "--preset", "gausstr_featup",
                       "--out", str(tmp_path / "x.pt"), *strict])
            err = capsys.readouterr().err
            assert rc == 2 and not (tmp_path / "x.pt").exists()
            assert err.startswith("gausstr convert: error: ") and err.count("\n") == 1
            assert "torch._utils._rebuild_tensor_v2" in err and "BUILD" in err
            assert F_V2.__defaults__ == before == (None,)
    finally:
        F_V2.__defaults__ = before


class _Tagged(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(2, 3)
        self.register_buffer("count", torch.tensor(3))


@pytest.mark.parametrize("protocol", [1, 2, 3, 4, 5])  # torch itself cannot load protocol 0
def test_legitimate_checkpoints_still_load(tmp_path, protocol):
    sd = _Tagged().state_dict()  # an OrderedDict with _metadata: BUILD on an OrderedDict
    param = torch.nn.Parameter(torch.arange(4.0))
    param.note = "kept"  # _rebuild_parameter_with_state
    obj = {"meta": {"epoch": 3, "seed": np.int64(7), "arr": np.arange(3.0), "tags": {"a", "b"},
                    "counts": defaultdict(int, {"x": 2}), "raw": b"\x00\x01", "c": 1 + 2j,
                    "sl": slice(1, 5), "dev": torch.device("cpu"), "dt": torch.float16,
                    "size": torch.Size([2, 3]), "param": param},
           "state_dict": sd}
    path = tmp_path / "official.pth"
    torch.save(obj, path, pickle_protocol=protocol)
    got, info = read_official(path)
    assert list(got) == list(sd) and all(torch.equal(got[k], sd[k]) for k in sd)
    meta = info["meta"]
    assert meta["tags"] == {"a", "b"} and meta["counts"] == {"x": 2}
    assert meta["raw"] == b"\x00\x01" and meta["c"] == 1 + 2j and meta["sl"] == slice(1, 5)
    assert meta["dt"] is torch.float16 and meta["size"] == (2, 3)
    assert torch.equal(meta["param"], param) and meta["param"].note == "kept"
    assert isinstance(meta["seed"], Opaque) and isinstance(meta["arr"], Opaque)
    # the mmengine layout (with a foreign class gone from disk) too
    sd2 = OrderedDict(w=torch.randn(2, 3))
    path2, mod_name = _save_official(tmp_path, sd2, "mm.pth")
    got, info = read_official(path2)
    assert torch.equal(got["w"], sd2["w"]) and f"{mod_name}.MessageHub" in info["placeholders"]
    assert torch._utils._rebuild_tensor_v2.__defaults__ == (None,)
