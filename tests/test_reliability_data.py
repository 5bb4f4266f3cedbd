"""Data files that are wrong in a way numpy / PIL accept (issue 29): each ends in one
GausstrError naming the file, a warning naming it, or a documented conversion with one note --
never a silently wrong sample and never a misleading "missing":

* depth of integer / bool / complex dtype (uint16 millimetres: no agreed unit) is refused;
  complex / integer / bool features are refused; features beyond float32 say so;
* a depth or feature map without content (all zero, 1e30 everywhere = all sky) warns in
  training, is refused in evaluation;
* 16-bit PNG images are scaled (value / 65535) with one note; 32-bit float images refused;
* a directory, FIFO, ``/dev/zero``, symlink loop or broken symlink in a data file's place is
  named as what it is (a FIFO is never opened: it would block);
* a non-numeric timestamp (adjacent frames) and a cam2img beyond float32 are named.

Each case replaces one file of a copy of the session's tiny synthetic dataset
(``tests.test_synth.make_tiny``) and loads the sample through ``OccDataset``.
"""

from __future__ import annotations

import importlib
import json
import os
import signal
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from gausstr.cli import main
from gausstr.config import load_config
from gausstr.data import OccDataset, check_index
from gausstr.errors import GausstrError

pytestmark = pytest.mark.usefixtures("single_thread")

DATA = ["model.patch_size=5", "data.image_size=[40, 80]", "data.resize=1.0"]


@pytest.fixture(autouse=True)
def no_hang():
    """A FIFO opened for reading would block: fail instead of hanging."""
    def stop(*_):
        raise TimeoutError("blocked reading a data file")
    old = signal.signal(signal.SIGALRM, stop)
    signal.alarm(120)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def _cfg(root, *over):
    return load_config("demo", [f"data.index={root}", *DATA, *over])


def _index(root) -> dict:
    return json.loads((Path(root) / "index.json").read_text())


def _cam0(root) -> dict:
    return _index(root)["splits"]["val"][0]["cams"][0]


def _file(key):
    def where(root):
        return root / (_index(root)["splits"]["val"][0]["occ_path"] if key == "occ_path"
                       else _cam0(root)[key])
    return where


def _seg(root):
    return root / _cam0(root)["semantic_path"]


def _array(fn):
    def edit(path):
        np.save(path, fn(np.load(path)))
    return edit


def _millimetres(a):
    return np.clip(a.astype(np.float32) * 1000, 0, 65535).astype(np.uint16)


def _replace(make):
    def edit(path):
        path.unlink()
        make(path)
    return edit


def _image_f32(path):
    a = np.asarray(Image.open(path).convert("L"), dtype=np.float32) / 255
    Image.fromarray(a, mode="F").save(path, format="TIFF")


def _set_cam(key, value):
    def edit(root):
        index = _index(root)
        index["splits"]["val"][0]["cams"][0][key] = value
        (root / "index.json").write_text(json.dumps(index))
        return root / "index.json"
    return edit


def _timestamp(root):
    index = _index(root)
    index["splits"]["val"][1]["timestamp"] = "soon"
    (root / "index.json").write_text(json.dumps(index))
    return root / "index.json"


def _load(root, *over, train=False):
    ds = OccDataset(_cfg(root, *over), "val", train=train, load_images=True)
    return ds[0]


# (which file, how it is spoiled, config overrides, words of the error)
REFUSED = [
    ("depth_path", _array(_millimetres), (),
     "holds uint16 values; depth must be floating-point z-depth in metres"),
    ("depth_path", _array(lambda a: a.astype(np.int32)), (), "holds int32 values"),
    ("depth_path", _array(lambda a: a > 10), (), "holds bool values"),
    ("depth_path", _array(lambda a: a.astype(np.complex64)), (), "holds complex64 values"),
    ("depth_path", _array(np.zeros_like), (), "has no valid depth: every pixel is 0"),
    ("depth_path", _array(lambda a: np.full(a.shape, 1e30, np.float32)), (),
     "no pixel lies between 0 and model.depth_max=51.2 m"),
    ("feature_path", _array(lambda a: a.astype(np.complex64)), (), "holds complex64 values"),
    ("feature_path", _array(lambda a: (a * 100).astype(np.int8)), (), "holds int8 values"),
    ("feature_path", _array(np.zeros_like), (), "is all zeros"),
    ("feature_path", _array(lambda a: np.full(a.shape, 1e300)), (),
     "values beyond float32's range"),
    ("image_path", _image_f32, (), "holds floating-point pixels (PIL mode F)"),
    ("image_path", _replace(os.mkdir), (), "is a directory, not a file"),
    ("depth_path", _replace(lambda p: os.symlink("/dev/zero", p)), (),
     "is not a regular file (a character device)"),
    ("feature_path", _replace(os.mkfifo), (), "is not a regular file (a FIFO"),
    ("occ_path", _replace(lambda p: os.symlink(p.name, p)), (), "is a symlink loop"),
    ("depth_path", _replace(lambda p: os.symlink(p.parent / "gone.npy", p)), (),
     "is a broken symlink"),
    (_seg, _replace(os.mkfifo), ("SEG",), "segmentation file"),
    (_timestamp, None, ("data.extensions.adjacent=[-1, 1]",), "timestamp 'soon', which is not a number"),
    (_set_cam("cam2img", [[1e308, 0, 40], [0, 1e308, 22], [0, 0, 1]]), None, (),
     "'cam2img' holds 1e+308, beyond float32's range"),
]


@pytest.mark.parametrize("which,spoil,over,words", REFUSED)
def test_hostile_file_is_refused_by_name(data, which, spoil, over, words):
    path = which(data) if callable(which) else _file(which)(data)
    if spoil is not None:
        spoil(path)
    over = [f"data.seg_dir={data / 'semantic'}" if o == "SEG" else o for o in over]
    with pytest.raises(GausstrError) as err:
        _load(data, *over)
    msg = str(err.value)
    assert words in msg and str(path) in msg, msg
    if which == _seg:
        assert "(a FIFO" in msg, msg


def test_directory_in_place_of_labels_is_named_in_training(data):
    """Training with labels (train.labels) names a folder where labels.npz should be;
    label-free training never looks there."""
    path = _file("occ_path")(data)
    _replace(os.mkdir)(path)
    with pytest.raises(GausstrError, match="is a directory, not a file") as err:
        OccDataset(_cfg(data), "val", train=True, labels=True)[0]
    assert str(path) in str(err.value)
    assert _load(data, train=True)["occ"] is None


@pytest.mark.parametrize("key,spoil,words", [
    ("depth_path", _array(np.zeros_like), "has no valid depth: every pixel is 0"),
    ("depth_path", _array(lambda a: np.full(a.shape, 1e30, np.float32)),
     "(all are 0 or at / beyond it, up to 1e+30"),
    ("feature_path", _array(np.zeros_like), "is all zeros"),
])
def test_empty_map_warns_by_name_in_training(data, key, spoil, words):
    path = _file(key)(data)
    spoil(path)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        _load(data, train=True)
    msgs = [str(x.message) for x in w if str(path) in str(x.message)]
    assert len(msgs) == 1 and words in msgs[0] and "CAM_FRONT" in msgs[0], msgs


@pytest.mark.parametrize("where,words", [
    (lambda d: d / "index.json", "is a file, not a directory"),
    (lambda d: (os.mkfifo(d / "fifo"), d / "fifo")[1], "is not a regular file (a FIFO"),
])
def test_data_index_that_is_no_folder_says_what_it_is(data, where, words):
    path = where(data)
    with pytest.raises(GausstrError) as err:
        check_index(_cfg(path))
    assert words in str(err.value) and str(path) in str(err.value), str(err.value)


def test_16bit_png_image_is_scaled_with_one_note(data, capsys):
    try:  # the note is said once per process
        importlib.import_module("gausstr.data.files")._NOTED.clear()
    except ImportError:
        pass
    path = _file("image_path")(data)
    grey = np.asarray(Image.open(path).convert("L"), dtype=np.uint16) * 257  # full 16 bits
    Image.fromarray(grey).save(path)
    assert Image.open(path).mode.startswith("I")
    img = _load(data)["images"][0].numpy()
    want = grey[5:].astype(np.float32) / 65535  # the bottom-aligned crop of 40 rows
    for ch in img:
        np.testing.assert_allclose(ch, want, atol=1 / 255)
    _load(data)
    err = capsys.readouterr().err
    notes = [x for x in err.splitlines() if x.startswith("note: ")]
    assert len(notes) == 1 and str(path) in notes[0] and "16-bit" in notes[0], err


def test_cli_names_a_fifo_depth_in_one_line(data, capsys):
    path = _file("depth_path")(data)
    _replace(os.mkfifo)(path)
    argv = ["eval", "--config", "demo", "--set", f"data.index={data}",
            *[a for o in DATA for a in ("--set", o)], "--baseline", "free",
            "--out", str(data / "metric.json"), "--device", "cpu"]
    assert main(argv) == 2
    lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert lines[-1].startswith("gausstr eval: error: ") and str(path) in lines[-1]
    assert "is not a regular file (a FIFO" in lines[-1], lines


# -- the sample index itself (gausstr.data.index.load_index / read_index_meta) --------------

def _edit_index(root, fn) -> Path:
    """Apply ``fn`` to the parsed ``root/index.json`` (in place) and write it back."""
    index = _index(root)
    fn(index)
    path = root / "index.json"
    path.write_text(json.dumps(index))
    return path


def _sample1(fn):
    """``fn(val sample 1)``: the edit of one sample, named by its token."""
    return lambda index: fn(index["splits"]["val"][1])


def _put(key, value, cam=False):
    def edit(s):
        (s["cams"][0] if cam else s)[key] = value
    return edit


def _translate(key, value, cam=False):
    """Sets the x translation of the 4x4 ``key`` of val sample 1 (or its first camera)."""
    def edit(s):
        (s["cams"][0] if cam else s)[key][0][3] = value
    return edit


def _focal(value):
    def edit(s):
        s["cams"][0]["cam2img"][0][0] = value
    return edit


# (the edit of val sample 1, the key named, on a camera?, words of the error)
BAD_SAMPLE = [
    (_put("timestamp", "soon"), "'timestamp'", False, "timestamp 'soon', which is not a number"),
    (_put("timestamp", "1533151700500000"), "'timestamp'", False,
     "timestamp '1533151700500000', which is not a number"),
    (_put("timestamp", True), "'timestamp'", False, "timestamp True, which is not a number"),
    (_put("timestamp", None), "'timestamp'", False, "timestamp None, which is not a number"),
    (_put("timestamp", [1]), "'timestamp'", False, "timestamp [1], which is not a number"),
    (_put("timestamp", float("nan")), "'timestamp'", False, "timestamp nan"),
    (_put("timestamp", float("inf")), "'timestamp'", False, "timestamp inf"),
    (_put("frame", "1"), "'frame'", False, "frame '1', which is not an integer"),
    (_put("frame", True), "'frame'", False, "frame True, which is not an integer"),
    (_put("frame", 1.5), "'frame'", False, "frame 1.5, which is not an integer"),
    (_put("frame", None), "'frame'", False, "frame None, which is not an integer"),
    (_put("timestamp", "later", cam=True), "'timestamp'", True,
     "timestamp 'later', which is not a number"),
    (_put("timestamp", False, cam=True), "'timestamp'", True, "timestamp False"),
    (_put("frame", "0", cam=True), "'frame'", True, "frame '0', which is not an integer"),
    (_focal(1e308), "'cam2img' holds 1e+308", True, "beyond float32's range"),
    (_focal(1e39), "'cam2img' holds 1e+39", True, "beyond float32's range"),
    (_translate("cam2ego", -1e39, cam=True), "'cam2ego' holds 1e+39", True,
     "beyond float32's range"),
    (_translate("ego2global", 1e300, cam=True), "'ego2global' holds 1e+300", True,
     "beyond float32's range"),
    (_translate("ego2global", 1e300), "'ego2global' holds 1e+300", False,
     "beyond float32's range"),
    (_translate("lidar2ego", 5e38), "'lidar2ego' holds 5e+38", False, "beyond float32's range"),
    (_translate("lidar_ego2global", -1e100), "'lidar_ego2global' holds 1e+100", False,
     "beyond float32's range"),
]


@pytest.mark.parametrize("edit,key,on_cam,words", BAD_SAMPLE)
def test_bad_sample_field_is_refused_by_the_index(data, edit, key, on_cam, words):
    """load_index (also what RayIoU's origins and evaluation read, without the dataset) refuses
    a timestamp / frame that is no number and a matrix beyond float32, naming the index file,
    the sample (and camera) and the key."""
    from gausstr.data import load_index
    s = _index(data)["splits"]["val"][1]
    path = _edit_index(data, _sample1(edit))
    with pytest.raises(GausstrError) as err:
        load_index(data, "val")
    msg = str(err.value)
    assert words in msg and key in msg and str(path) in msg and s["token"] in msg, msg
    assert ("camera 'CAM_FRONT'" in msg) == on_cam, msg
    assert "\n" not in msg, msg


@pytest.mark.parametrize("edit", [
    _put("timestamp", 1533151700500000.5), _put("timestamp", -3), _put("frame", 7),
    _put("timestamp", 12.25, cam=True), _focal(3.0e38),
    _translate("ego2global", 1e30),
])
def test_good_sample_field_is_accepted_by_the_index(data, edit):
    from gausstr.data import load_index
    _edit_index(data, _sample1(edit))
    assert len(load_index(data, "val")) == 2


def _fifo(p):
    os.mkfifo(p)


def _folder(p):
    os.mkdir(p)


def _dangling(p):
    os.symlink(p.parent / "gone.json", p)


def _loop(p):
    os.symlink(p.name, p)


def _as_file(p):
    p.write_text("{}")


def _per_split(root):
    """The index as one file per split (val.json), no index.json."""
    index = _index(root)
    (root / "val.json").write_text(json.dumps({"samples": index["splits"]["val"]}))
    (root / "index.json").unlink()
    return root / "val.json"


# (what is spoiled: the data.index folder / its index.json / its val.json, how, words)
BAD_PLACE = [
    ("dir", _as_file, "is a file, not a directory"),
    ("dir", _fifo, "is not a regular file (a FIFO"),
    ("dir", _dangling, "is a broken symlink"),
    ("dir", None, "does not exist"),
    ("index.json", _fifo, "is not a regular file (a FIFO"),
    ("index.json", _folder, "is a directory, not a file"),
    ("index.json", _dangling, "is a broken symlink"),
    ("index.json", _loop, "is a symlink loop"),
    ("val.json", _fifo, "is not a regular file (a FIFO"),
    ("val.json", _folder, "is a directory, not a file"),
]


@pytest.mark.parametrize("reader,which,spoil,words", [
    (reader, *case) for reader in ("load_index", "read_index_meta") for case in BAD_PLACE
    if not (reader == "read_index_meta" and case[0] == "val.json")])  # it only lists them
def test_index_that_is_no_file_says_what_it_is(data, reader, which, spoil, words):
    """An index.json (or <split>.json) that is a FIFO (never opened: it would block), a folder
    or a broken link, or a data.index that is a file, is named as what it is -- not read as
    "does not exist" or as a directory without the file."""
    from gausstr.data import load_index, read_index_meta
    if which == "val.json":
        _per_split(data)
    if which == "dir":
        path = data.parent / "index_here"
    else:
        path = data / which
        if path.exists():
            path.unlink()
    if spoil is not None:
        spoil(path)
    with pytest.raises(GausstrError) as err:
        load_index(path if which == "dir" else data, "val") if reader == "load_index" \
            else read_index_meta(path if which == "dir" else data)
    msg = str(err.value)
    assert words in msg and str(path) in msg and "\n" not in msg, msg
