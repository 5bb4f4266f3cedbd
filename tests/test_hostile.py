"""Hostile and malformed files end in one clear error, and nothing in them gets to
run or alter code:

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
import os
import pickle
import struct
import zipfile
from collections import OrderedDict, defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

from gausstr.cli import main
from gausstr.config import load_config
from gausstr.convert import Opaque, read_official
from gausstr.errors import GausstrError
from gausstr.model import build_model
from gausstr.model.attention import MSDeformAttn
from gausstr.model.checkpoint import read_checkpoint
from gausstr.safe_pickle import load_error_reason, load_info_pickle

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


# ----------------------------------------------------------------------------- mmdet3d infos


def _info(n: int = 2) -> dict:
    rng = np.random.default_rng(0)
    return {"metainfo": OrderedDict(version="v1.0-mini", classes=("car", "bus")),
            "data_list": [{"token": f"t{i}", "sample_idx": i, "timestamp": np.float64(1.5 + i),
                           "ego2global": rng.normal(size=(4, 4)),
                           "num": np.int64(3), "valid": np.array([True, False]),
                           "names": np.array(["car", "bus"]), "f32": np.ones(3, np.float32),
                           "fortran": np.asfortranarray(rng.normal(size=(2, 3))),
                           "images": {"CAM_FRONT": {"cam2img": [[1.0, 0, 0], [0, 1, 0]]}}}
                          for i in range(n)]}


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return type(a) is type(b) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    return type(a) is type(b) and a == b


@pytest.mark.parametrize("protocol", [0, 1, 2, 3, 4, 5])
def test_info_files_read_like_pickle(tmp_path, protocol):
    data = _info()
    path = tmp_path / "nuscenes_infos_train.pkl"
    path.write_bytes(pickle.dumps(data, protocol=protocol))
    got = load_info_pickle(path)
    assert _same(data, got)
    assert np.dtype("f8").byteorder == "="


class _Shell:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


class _Attr:
    pass


INFO_HOSTILE = {
    "os.system": lambda m: pickle.dumps({"data_list": [_Shell(m)]}),
    "builtins.eval": lambda m: pickle.dumps({"data_list": [eval]}),  # noqa: S307 - the global
    "a foreign class": lambda m: pickle.dumps({"data_list": [_Attr()]}),
    "numpy.load": lambda m: pickle.dumps({"data_list": [np.load]}),
    "torch tensor": lambda m: pickle.dumps({"data_list": [torch.ones(1)]}),
    "BUILD on numpy.ndarray": lambda m: (
        pickle.PROTO + b"\x02" + _global("numpy", "ndarray") + _dict(x=TRUE) + pickle.BUILD
        + pickle.STOP),
    # numpy.dtype("f8", copy=False) would be the shared dtype object; give it big-endian state
    "dtype singleton": lambda m: (
        pickle.PROTO + b"\x02" + _global("numpy", "dtype") + _str("f8") + pickle.NEWFALSE
        + pickle.NEWFALSE + pickle.TUPLE3 + pickle.REDUCE
        + pickle.dumps((3, ">", None, None, None, -1, -1, 0), protocol=2)[2:-1] + pickle.BUILD
        + pickle.STOP),
}
INFO_NAMES = {"os.system": os.system.__module__ + ".system", "builtins.eval": "builtins.eval",
              "a foreign class": f"{__name__}._Attr", "numpy.load": f"{np.load.__module__}.load",
              "torch tensor": "'torch.",
              "BUILD on numpy.ndarray": "class numpy.ndarray", "dtype singleton": None}


@pytest.mark.parametrize("case", list(INFO_HOSTILE))
def test_hostile_info_file_is_refused_by_name(tmp_path, case):
    marker = tmp_path / "pwned"
    path = tmp_path / "nuscenes_infos_train.pkl"
    path.write_bytes(INFO_HOSTILE[case](marker))
    name = INFO_NAMES[case]
    if name is None:  # numpy's own BUILD on a dtype: on a fresh copy, the shared one untouched
        got = load_info_pickle(path)
        assert isinstance(got, np.dtype) and got.kind == "f"
        assert np.dtype("f8").byteorder == "=" and np.zeros(1).dtype.str == "<f8"
        return
    with pytest.raises(GausstrError, match="info file") as err:
        load_info_pickle(path)
    assert name in str(err.value) and str(path) in str(err.value)
    assert not marker.exists()


def _prepare(tmp_path, data, capsys, raw: bytes | None = None):
    root = tmp_path / "root"
    root.mkdir(exist_ok=True)
    pkl = tmp_path / "nuscenes_infos_train.pkl"
    pkl.write_bytes(raw if raw is not None else pickle.dumps(data))
    rc = main(["prepare", "nuscenes", "--dataroot", str(root), "--out", str(tmp_path / "idx"),
               "--from-mmdet3d-infos", str(pkl)])
    return rc, capsys.readouterr().err, pkl


@pytest.mark.parametrize("data,message", [
    ({"metainfo": {}, "data_list": []}, "holds no samples"),
    ({"metainfo": {}, "data_list": [1]}, "not in the mmdet3d v2 layout"),
    ({"data_list": [{"token": "t", "scene_idx": "s"}]}, "key 'ego2global'"),
    ({"data_list": [{"token": "t", "scene_idx": "s", "ego2global": [[1, 2], [3]]}]},
     "not in the mmdet3d v2 layout"),
    ([1, 2], "is not an mmdet3d v2 info file"),
])
def test_unusable_info_file_exits_2_naming_it(tmp_path, capsys, data, message):
    rc, err, pkl = _prepare(tmp_path, data, capsys)
    assert rc == 2 and message in err and str(pkl) in err and err.count("\n") == 1
    assert err.startswith("gausstr prepare: error: ")
    assert not (tmp_path / "idx" / "index.json").exists()


def test_skip_missing_that_leaves_nothing_is_an_error(tmp_path, capsys):
    eye = np.eye(4).tolist()
    cams = {c: {"img_path": f"{c}.jpg", "cam2img": eye, "cam2ego": eye, "lidar2cam": eye}
            for c in ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK",
                      "CAM_BACK_LEFT", "CAM_BACK_RIGHT")}
    data = {"data_list": [{"token": "t0", "scene_idx": "scene-1", "timestamp": 1.0,
                           "ego2global": eye, "images": cams}]}
    root = tmp_path / "root"
    root.mkdir()
    pkl = tmp_path / "nuscenes_infos_train.pkl"
    pkl.write_bytes(pickle.dumps(data))
    rc = main(["prepare", "nuscenes", "--dataroot", str(root), "--out", str(tmp_path / "idx"),
               "--from-mmdet3d-infos", str(pkl), "--skip-missing"])
    err = capsys.readouterr().err
    assert rc == 2 and "the index would be empty" in err
    assert not (tmp_path / "idx" / "index.json").exists()


def test_info_file_cli_runs_no_code(tmp_path, capsys):
    marker = tmp_path / "pwned"
    rc, err, pkl = _prepare(tmp_path, None, capsys, raw=pickle.dumps({"data_list": [
        _Shell(marker)]}))
    assert rc == 2 and not marker.exists() and "system" in err and str(pkl) in err
    rc, err, _ = _prepare(tmp_path, None, capsys, raw=b"\x80\x04truncated")
    assert rc == 2 and "cannot read mmdet3d info file" in err
    from gausstr.prepare.nuscenes import _parser

    text = " ".join(_parser().format_help().split())
    assert "arbitrary code" not in text and "restricted unpickler" in text


# ----------------------------------------------------------------------------- messages


class _Deque:
    pass


WEIGHTS_ONLY = {
    "os.system": (lambda: _Shell("x"), os.system.__module__ + ".system"),
    "collections.deque": (lambda: __import__("collections").deque([1]), "collections.deque"),
    "a numpy scalar": (lambda: np.float64(1.0), np.float64(0).__reduce__()[0].__module__
                       + ".scalar"),
    "a test class": (_Deque, f"{__name__}._Deque"),
}


@pytest.mark.parametrize("case", list(WEIGHTS_ONLY))
def test_weights_only_refusal_names_the_global(tmp_path, capsys, case):
    make, name = WEIGHTS_ONLY[case]
    path = tmp_path / "model.pt"
    torch.save({"format": "gausstr-model-v1", "config": {}, "state_dict": {},
                "extra": {"x": make()}}, path)
    with pytest.raises(GausstrError) as err:
        read_checkpoint(path)
    assert f"'{name}'" in str(err.value) and "weights-only" in str(err.value)
    assert main(["eval", "--checkpoint", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"'{name}'" in err and err.count("\n") == 1
    from gausstr.engine.train_state import load_train_state

    with pytest.raises(GausstrError, match="corrupt or unreadable") as err:
        load_train_state(path)
    assert f"'{name}'" in str(err.value)


def test_load_error_reason_keeps_other_errors_short():
    assert load_error_reason(RuntimeError("\n\nPytorchStreamReader failed\nmore")) == \
        "PytorchStreamReader failed"
    assert load_error_reason(EOFError()) == "EOFError"


@pytest.mark.parametrize("patch", [0, -3])
def test_synth_patch_must_be_positive(tmp_path, capsys, patch):
    assert main(["synth", "--out", str(tmp_path / "d"), "--patch", str(patch)]) == 2
    err = capsys.readouterr().err
    assert f"--patch {patch}: the patch must be a positive number of pixels" in err
    assert "at least" not in err


@pytest.mark.parametrize("override,message", [
    ("model.embed_dim=-1", "model.embed_dim=-1: must be positive"),
    ("model.embed_dim=0", "model.embed_dim=0: must be positive"),
    ("model.num_heads=0", "model.num_heads=0: must be positive"),
    ("model.num_heads=-2", "model.num_heads=-2: must be positive"),
    ("model.num_queries=-1", "model.num_queries=-1: must be positive"),
    ("model.pca_dim=-1", "model.pca_dim=-1: must be 0 or more"),
    ("model.embed_dim=100", "not divisible by model.num_heads=8"),
])
def test_model_sizes_must_be_positive(override, message):
    with pytest.raises(GausstrError) as err:
        build_model(load_config("gausstr_featup", [override]))
    assert message in str(err.value)


@pytest.mark.parametrize("kwargs,message", [
    ({"embed_dim": -1}, "embed_dim must be positive, got -1"),
    ({"num_heads": 0}, "num_heads must be positive, got 0"),
    ({"embed_dim": 30}, "not divisible"),
])
def test_attention_sizes_must_be_positive(kwargs, message):
    with pytest.raises(ValueError, match=message):
        MSDeformAttn(**kwargs)


@pytest.mark.parametrize("layout,give,suggest", [
    (["model.pt", "checkpoints/step_00000010.pt"], "run", "run/model.pt"),
    (["checkpoints/step_00000010.pt", "checkpoints/step_00000020.pt"], "run",
     "run/checkpoints/step_00000020.pt"),
    (["model.pt", "checkpoints/step_00000010.pt"], "run/checkpoints",
     "run/checkpoints/step_00000010.pt"),
    (["notes.txt"], "run", None),
    ([], "run/checkpoints", None),
])
def test_directory_given_as_checkpoint(tmp_path, capsys, layout, give, suggest):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    for rel in layout:
        (run / rel).write_bytes(b"x")
    target = tmp_path / give
    assert main(["eval", "--checkpoint", str(target)]) == 2
    err = capsys.readouterr().err
    assert f"checkpoint {target} is a directory, not a checkpoint file" in err
    assert "not found" not in err and err.count("\n") == 1
    if suggest:
        assert f"did you mean {tmp_path / suggest}?" in err
    else:
        assert "did you mean" not in err
    with pytest.raises(GausstrError, match="is a directory"):
        read_checkpoint(target)


def test_directory_given_as_official_checkpoint(tmp_path, capsys):
    (tmp_path / "ckpts").mkdir()
    (tmp_path / "ckpts" / "epoch_24.pth").write_bytes(b"x")
    assert main(["convert", "--official", str(tmp_path / "ckpts"), "--preset",
                 "gausstr_featup", "--out", str(tmp_path / "o.pt")]) == 2
    err = capsys.readouterr().err
    assert "is a directory, not a checkpoint file (it holds epoch_24.pth)" in err
