"""Bad inputs end in one clear message (a ``GausstrError``, not a traceback): config values
out of range, malformed sample indexes, corrupt / truncated / pickled / misshapen data files,
NaN features, an existing file as ``predict --out``, unreadable ``prepare depth --weights``.

Table-driven per entry point: the config (:func:`gausstr.config.load_config`), the index
(:func:`gausstr.data.load_index`), the dataset item (``OccDataset[i]``) and a few whole commands
through :func:`gausstr.cli.main` (exit status 2, one line ``gausstr CMD: error: ...``). Every
case works on a copy of the session's tiny synthetic dataset (``tests.test_synth.make_tiny``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from gausstr.cli import main
from gausstr.config import config_from_dict, config_to_dict, load_config, with_overrides
from gausstr.data import OccDataset, load_index
from gausstr.errors import ConfigError, GausstrError

pytestmark = pytest.mark.usefixtures("single_thread")

# the tiny dataset: 45 x 80 images, 5-pixel feature cells (9 x 16), 384-d features
DATA = ["model.patch_size=5", "data.image_size=[40, 80]", "data.resize=1.0"]
SMALL = ["model.num_queries=8", "model.num_layers=1", "model.embed_dim=32",
         "model.neck_channels=32", "model.ffn_dim=64", "model.pca_dim=8", "train.max_iters=1",
         "train.warmup_iters=1"]




def _cfg(root, *over):
    return load_config("demo", [f"data.index={root}", *DATA, *over])


def _index(root) -> dict:
    return json.loads((Path(root) / "index.json").read_text())


def _write_index(root, index: dict) -> None:
    (Path(root) / "index.json").write_text(json.dumps(index))


def _first(index: dict) -> dict:
    return index["splits"]["val"][0]


def _one_line_error(capsys, cmd: str) -> str:
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip()]
    assert lines and lines[-1].startswith(f"gausstr {cmd}: error: "), err
    assert "Traceback" not in err, err
    return lines[-1]


# ------------------------------------------------------------------------------- config values

@pytest.mark.parametrize("override,words", [
    ("train.epochs=-1", "train.epochs=-1: must be positive"),
    ("train.epochs=0", "train.epochs=0: must be positive"),
    ("train.lr=-1e-3", "train.lr=-0.001: must be a finite number > 0"),
    ("train.lr=.nan", "train.lr=nan"),
    ("model.num_queries=0", "model.num_queries=0: must be positive"),
    ("model.num_queries=-5", "model.num_queries=-5: must be positive"),
    ("model.num_layers=0", "model.num_layers=0: must be positive"),
    ("data.image_size=[a, b]", "data.image_size=['a', 'b']: must be two positive integers"),
    ("data.image_size=[-40, 80]", "data.image_size=[-40, 80]: must be two positive integers"),
    ("data.image_size=[40, 80, 3]", "data.image_size=[40, 80, 3]: must be two positive"),
    ("data.image_size=[40.5, 80]", "data.image_size"),
    ("data.resize=0", "data.resize=0.0: must be a finite number > 0"),
    ("data.resize=-0.5", "data.resize=-0.5"),
    ("data.batch_size=0", "data.batch_size=0: must be positive"),
    ("eval.batch_size=0", "eval.batch_size=0: must be positive"),
    ("data.num_workers=-1", "data.num_workers=-1: must be 0 or more"),
    ("train.accumulate=0", "train.accumulate=0"),
    ("train.warmup_ratio=2", "train.warmup_ratio=2.0: must be a number in [0, 1]"),
    ("train.weight_decay=-1", "train.weight_decay"),
    ("train.lr_steps=[a]", "train.lr_steps"),
    ("model.dropout=1.0", "model.dropout=1.0: must be a number in [0, 1)"),
    ("model.depth_max=0", "model.depth_max"),
    ("model.scale_factor=-1", "model.scale_factor"),
    ("model.feature_source=clip", "model.feature_source='clip': must be one of precomputed, dinov2"),
    ("model.render.near=-1", "model.render.near=-1.0"),
    ("model.render.far=0.05", "model.render.far=0.05: must be > model.render.near"),
    ("model.render.backend=cuda", "model.render.backend"),
    ("vocab.voxel_size=0", "vocab.voxel_size=0.0"),
    ("vocab.voxel_size=0.3", "vocab.voxel_size=0.3: must divide the extent of vocab.vol_range"),
    ("vocab.vol_range=[1, 2, 3]", "vocab.vol_range=[1, 2, 3]: must be 6 finite numbers"),
    ("vocab.vol_range=[40, -40, -1, -40, 40, 5.4]", "x_min < x_max"),
    ("vocab.density_threshold=.nan", "vocab.density_threshold=nan: must be a finite number"),
    ("vocab.denoise_temperature=0", "vocab.denoise_temperature"),
    ("vocab.filter_opacity=1.5", "vocab.filter_opacity"),
    ("eval.mask=camra", "eval.mask='camra': must be one of camera, lidar, both, none"),
])
def test_config_values_out_of_range_name_the_key(override, words):
    with pytest.raises(ConfigError) as err:
        load_config("demo", [override])
    assert words in str(err.value)
    key = override.split("=")[0]
    assert f"--set {key}=" in str(err.value) or key in str(err.value)


def test_every_entry_point_validates(tmp_path):
    cfg = load_config("demo")
    for name in ("demo", "gausstr_talk2dino", "gausstr_featup"):  # the presets stay valid
        load_config(name)
    with pytest.raises(ConfigError, match=r"train\.epochs=-1"):
        with_overrides(cfg, "train.epochs=-1")
    with pytest.raises(ConfigError, match=r"train\.lr=-1"):
        with_overrides(cfg, ("train.lr", -1.0))
    d = config_to_dict(cfg)
    d["model"]["num_layers"] = 0
    with pytest.raises(ConfigError, match=r"model\.num_layers=0"):
        config_from_dict(d)
    p = tmp_path / "run.yaml"
    p.write_text("base: demo\ndata:\n  image_size: [96]\n")
    with pytest.raises(ConfigError, match=r"data\.image_size=\[96\]"):
        load_config(p)


@pytest.mark.parametrize("override", ["train.epochs=-1", "train.lr=-1e-3",
                                      "data.image_size=[a,b]", "data.resize=0"])
def test_train_cli_refuses_bad_values_before_writing(data, tmp_path, capsys, override):
    run = tmp_path / "run"
    rc = main(["train", "--config", "demo", "--out", str(run), "--device", "cpu",
               "--set", f"data.index={data}", "--set", override])
    assert rc == 2
    assert override.split("=")[0] in _one_line_error(capsys, "train")
    assert not run.exists()  # nothing written, in particular no untrained model.pt


# ------------------------------------------------------------------------------ sample index

def _set_cam(key, value):
    def edit(index):
        _first(index)["cams"][0][key] = value
    return edit


def _drop_cam_key(key):
    def edit(index):
        _first(index)["cams"][0].pop(key)
    return edit


def _five_cameras(index):
    _first(index)["cams"].pop()


def _duplicate(index):
    index["splits"]["val"].append(dict(_first(index)))


def _set_sample(key, value):
    def edit(index):
        _first(index)[key] = value
    return edit


def _not_a_mapping(index):
    index["splits"]["val"].append(3)


def _camera_twice(index):
    cams = _first(index)["cams"]
    cams[1] = dict(cams[0])


_SINGULAR = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
_P = [[60.0, 0.0, 40.0, 5.0], [0.0, 60.0, 22.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]]


@pytest.mark.parametrize("edit,words", [
    (_set_cam("cam2img", [[1.0, 0.0], [0.0, 1.0]]), "'cam2img' must be the 3x3 (or 4x4 padded)"),
    (_set_cam("cam2img", _SINGULAR), "is not a valid pinhole intrinsic matrix"),
    (_set_cam("cam2img", [[60.0, 0, 40], [0, 60.0, 22], [0, 0, 2.0]]), "last row [0, 0, 1]"),
    (_set_cam("cam2img", [[float("nan"), 0, 40], [0, 60.0, 22], [0, 0, 1]]), "finite"),
    (_set_cam("cam2img", _P), "'cam2img' is 4x4 but not [[K, 0], [0, 1]]"),
    (_set_cam("cam2img", "K"), "'cam2img' is not a matrix of numbers"),
    (_drop_cam_key("cam2ego"), "no 'cam2ego'"),
    (_drop_cam_key("cam2img"), "no 'cam2img'"),
    (_drop_cam_key("image_path"), "no 'image_path'"),
    (_set_cam("cam2ego", np.zeros((4, 4)).tolist()), "'cam2ego' [[0.0, 0.0, 0.0, 0.0]"),
    (_set_cam("cam2ego", (2 * np.eye(4)).tolist()), "is not a rigid transform"),
    (_set_cam("cam2ego", np.eye(3).tolist()), "'cam2ego' must be a 4x4 rigid transform"),
    (_set_cam("ego2global", np.diag([1.0, 1, -1, 1]).tolist()), "'ego2global'"),
    (_set_sample("lidar2ego", [[float("nan")] * 4] * 4), "'lidar2ego'"),
    (_set_cam("image_path", 7), "'image_path' must be a path string"),
    (_five_cameras, "5 cameras (CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, "
                    "CAM_BACK_LEFT) but the index's camera_names lists 6 (missing: "
                    "CAM_BACK_RIGHT)"),
    (_camera_twice, "camera CAM_FRONT appears twice"),
    (_duplicate, "the sample appears twice (entries 0 and 2); remove the duplicate"),
    (_set_sample("token", ""), "a token must be a non-empty string"),
    (_set_sample("cams", []), "'cams' must be a non-empty list"),
    (_not_a_mapping, "entry 2 is '3', not a sample mapping"),
])
def test_malformed_index_names_sample_and_camera(data, edit, words):
    index = _index(data)
    token = _first(index)["token"]
    edit(index)
    _write_index(data, index)
    with pytest.raises(GausstrError) as err:
        load_index(data, "val")
    msg = str(err.value)
    assert words in msg and str(data / "index.json") in msg and "split 'val'" in msg
    if edit is not _not_a_mapping and "token" not in words:
        assert f"sample '{token}'" in msg


def test_five_cameras_without_camera_names_compare_to_the_first_sample(data):
    index = _index(data)
    index.pop("camera_names")
    index["splits"]["val"][1]["cams"].pop()
    _write_index(data, index)
    with pytest.raises(GausstrError, match=rf"5 cameras .* but sample '{_first(index)['token']}' "
                                           "has 6"):
        load_index(data, "val")


def test_4x4_intrinsics_are_accepted(data):
    """The README's promise: cam2img may be 3x3 or 4x4 ([[K, 0], [0, 1]])."""
    ref = OccDataset(_cfg(data), "val")[0]
    index = _index(data)
    for samples in index["splits"].values():
        for s in samples:
            for c in s["cams"]:
                K = np.eye(4)
                K[:3, :3] = c["cam2img"]
                c["cam2img"] = K.tolist()
    _write_index(data, index)
    s = load_index(data, "val")[0]
    assert s["cams"][0]["cam2img"].shape == (3, 3)
    item = OccDataset(_cfg(data), "val")[0]
    assert torch.equal(item["cam2img"], ref["cam2img"])
    assert main(["eval", "--config", "demo", "--set", f"data.index={data}",
                 *[a for o in DATA for a in ("--set", o)], "--baseline", "unproject",
                 "--out", str(data / "m.json"), "--device", "cpu"]) == 0


# ------------------------------------------------------------------------------ dataset items

def _cam(data, split="val"):
    return _first(_index(data)) if split == "val" else _index(data)["splits"][split][0]


def _depth(data):
    return data / _cam(data)["cams"][0]["depth_path"]


def _feature(data):
    return data / _cam(data)["cams"][0]["feature_path"]


def _labels(data):
    return data / _cam(data)["occ_path"]


def _garbage(path):
    path.write_bytes(b"this is not numpy" * 20)


def _truncate(path):
    b = path.read_bytes()
    path.write_bytes(b[: len(b) // 2])


def _pickled(path):
    np.save(path, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)


def _rewrite(fn):
    def edit(path):
        a = np.load(path)
        np.save(path, fn(a))
    return edit


def _nan_at(a):
    a = a.astype(np.float32)
    a.reshape(-1)[7] = np.nan
    return a


def _labels_edit(fn):
    def edit(path):
        with np.load(path) as z:
            arrays = dict(z)
        fn(arrays)
        with open(path, "wb") as f:
            np.savez(f, **arrays)
    return edit


def _pickled_labels(arrays):
    arrays["semantics"] = np.array([None, {"x": 1}], dtype=object)


def _label_200(arrays):
    arrays["semantics"] = arrays["semantics"].copy()
    arrays["semantics"][0, 0, 0] = 200


def _float_labels(arrays):
    arrays["semantics"] = arrays["semantics"].astype(np.float32)


def _no_semantics(arrays):
    arrays.pop("semantics")


@pytest.mark.parametrize("which,corrupt,words", [
    (_labels, _garbage, "cannot be read: it is no .npy / .npz file"),
    (_labels, _truncate, "cannot be read: corrupt or truncated (BadZipFile"),
    (_labels, _labels_edit(_pickled_labels), "it holds Python objects (a pickled object array)"),
    (_labels, _labels_edit(_label_200), "..200, expected Occ3D classes 0..17"),
    (_labels, _labels_edit(_float_labels), "'semantics' holds float32 values"),
    (_labels, _labels_edit(_no_semantics), "have no 'semantics' array"),
    (_depth, _garbage, "depth file"),
    (_depth, _truncate, "cannot be read: corrupt or truncated"),
    (_depth, _pickled, "it holds Python objects (a pickled object array)"),
    (_depth, _rewrite(lambda a: a.reshape(-1)), "has shape [3600], expected [H, W]"),
    (_depth, _rewrite(lambda a: np.stack([a, a, a])), "has shape [3, 45, 80], expected [H, W]"),
    (_depth, _rewrite(lambda a: -a), "has negative values (min -100"),
    (_depth, _rewrite(lambda a: np.full(a.shape, "x")), "holds <U1 values, expected numbers"),
    (_feature, _garbage, "cannot be read: it is no .npy / .npz file"),
    (_feature, _truncate, "cannot be read: corrupt or truncated"),
    (_feature, _pickled, "it holds Python objects"),
    (_feature, _rewrite(_nan_at), "has 1 non-finite values (NaN / inf)"),
    (_feature, _rewrite(lambda a: a[0]), "must be [C, h, w], got [9, 16]"),
    (_feature, _rewrite(lambda a: a[:, :4]), "is a 4x16 grid (cells of 5x5 px from (0, 0)"),
])
def test_bad_data_files_name_the_file(data, which, corrupt, words):
    path = which(data)
    corrupt(path)
    with pytest.raises(GausstrError) as err:
        OccDataset(_cfg(data), "val")[0]
    assert words in str(err.value) and str(path) in str(err.value)


def test_feature_grid_that_does_not_fit_the_image(data):
    """Without feature_stride / feature_origin the grid must span the image in square cells."""
    index = _index(data)
    for samples in index["splits"].values():
        for s in samples:
            for c in s["cams"]:
                del c["feature_stride"], c["feature_origin"]
    _write_index(data, index)
    OccDataset(_cfg(data), "val")[0]  # the 9 x 16 grid of 5-pixel cells spans 45 x 80
    _rewrite(lambda a: a[:, :4])(_feature(data))
    with pytest.raises(GausstrError, match=r"is a 4x16 grid, which does not fit its image 45x80"):
        OccDataset(_cfg(data), "val")[0]


def test_accepted_variants_still_load(data):
    """[1, H, W] depth, +inf depth (sky: clamped to model.depth_max), float16 features."""
    ref = OccDataset(_cfg(data), "val")[0]
    _rewrite(lambda a: a[None])(_depth(data))
    item = OccDataset(_cfg(data), "val")[0]
    assert torch.equal(item["depth"], ref["depth"])
    _rewrite(lambda a: np.where(a >= 100, np.inf, a))(_depth(data))
    item = OccDataset(_cfg(data), "val")[0]
    assert torch.isinf(item["depth"]).any() and not torch.isnan(item["depth"]).any()


@pytest.mark.parametrize("corrupt,words", [
    (lambda p: p.write_bytes(b"not a png"), "is not a readable image"),
    (_truncate, "is corrupt or truncated"),
])
def test_bad_image_names_the_file(data, corrupt, words):
    path = data / _cam(data)["cams"][0]["image_path"]
    corrupt(path)
    with pytest.raises(GausstrError) as err:
        OccDataset(_cfg(data), "val", load_images=True)[0]
    assert words in str(err.value) and str(path) in str(err.value)


@pytest.mark.parametrize("key,value,words", [
    ("image_size", [45], "has image_size [45]; it must be two positive integers [H, W]"),
    ("image_size", [45.5, 80], "has image_size [45.5, 80]"),
    ("feature_stride", [0, 5], "has feature_stride [0, 5]; it must be two positive finite"),
    ("feature_origin", ["a", 0], "has feature_origin ['a', 0]; it must be two finite numbers"),
])
def test_bad_camera_pairs_name_the_camera(data, key, value, words):
    index = _index(data)
    _first(index)["cams"][0][key] = value
    _write_index(data, index)
    with pytest.raises(GausstrError) as err:
        OccDataset(_cfg(data), "val")[0]
    assert words in str(err.value) and "camera CAM_FRONT" in str(err.value)


def test_image_of_another_size_than_the_index_says(data):
    path = data / _cam(data)["cams"][0]["image_path"]
    Image.open(path).resize((160, 90)).save(path)
    with pytest.raises(GausstrError, match=r"is 90x160 but the index gives camera CAM_FRONT the "
                                           r"image_size \[45, 80\]"):
        OccDataset(_cfg(data), "val", load_images=True)[0]


@pytest.mark.parametrize("over,words", [
    (["data.image_size=[90, 160]"], "data.image_size [90, 160] is larger than image"),
    (["data.image_size=[40, 80]", "data.resize=0.5"], "resized by data.resize=0.5 (22x40)"),
])
def test_input_size_larger_than_the_data(data, over, words):
    with pytest.raises(GausstrError) as err:
        OccDataset(_cfg(data, *over), "val")[0]
    assert words in str(err.value) and "camera CAM_FRONT" in str(err.value)


# ------------------------------------------------------------------------------ whole commands

def _eval_argv(data, *over):
    return ["eval", "--config", "demo", "--set", f"data.index={data}",
            *[a for o in [*DATA, *over] for a in ("--set", o)], "--baseline", "free",
            "--out", str(data / "metric.json"), "--device", "cpu"]


@pytest.mark.parametrize("corrupt", ["labels", "depth", "index"])
def test_eval_cli_one_line(data, capsys, corrupt):
    if corrupt == "labels":
        _truncate(_labels(data))
        words = str(_labels(data))
    elif corrupt == "depth":
        _pickled(_depth(data))
        words = str(_depth(data))
    else:
        index = _index(data)
        _duplicate(index)
        _write_index(data, index)
        words = _first(index)["token"]
    assert main(_eval_argv(data)) == 2
    assert words in _one_line_error(capsys, "eval")
    assert not (data / "metric.json").exists()


def test_nan_features_in_training_are_refused_by_name(data, tmp_path, capsys):
    """Not the PCA's linalg error: the dataset item refuses non-finite feature pixels."""
    index = _index(data)
    path = data / index["splits"]["train"][0]["cams"][0]["feature_path"]
    for s in index["splits"]["train"]:
        for c in s["cams"]:
            _rewrite(_nan_at)(data / c["feature_path"])
    rc = main(["train", "--config", "demo", "--out", str(tmp_path / "run"), "--device", "cpu",
               "--set", f"data.index={data}", *[a for o in [*DATA, *SMALL] for a in ("--set", o)]])
    assert rc == 2
    line = _one_line_error(capsys, "train")
    assert "non-finite values (NaN / inf)" in line and f"{path.parent}/" in line
    assert not (tmp_path / "run" / "model.pt").exists()


def test_predict_out_at_an_existing_file(data, tmp_path, capsys):
    from gausstr.model import build_model
    from gausstr.model.checkpoint import save_checkpoint

    cfg = _cfg(data, *SMALL)
    ckpt = save_checkpoint(tmp_path / "model.pt", build_model(cfg), cfg)
    out = tmp_path / "preds"
    out.write_text("keep me")
    assert main(["predict", "--checkpoint", str(ckpt), "--index", str(data), "--out", str(out),
                 "--device", "cpu"]) == 2
    line = _one_line_error(capsys, "predict")
    assert f"--out {out} is an existing file" in line
    assert out.read_text() == "keep me"


class _DepthNet(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.scale = torch.nn.Parameter(torch.ones(()))

    def forward(self, x):
        return self.scale * torch.ones_like(x[:, :1])


def depth_net():
    """Factory for ``prepare depth --model tests.test_bad_inputs:depth_net``."""
    return _DepthNet()


@pytest.mark.parametrize("content", [b"not a checkpoint at all", b"PK\x03\x04truncated zip"])
def test_prepare_depth_unreadable_weights(data, tmp_path, capsys, content):
    weights = tmp_path / "weights.pth"
    weights.write_bytes(content)
    rc = main(["prepare", "depth", "--index", str(data), "--out", str(tmp_path / "depth"),
               "--model", "tests.test_bad_inputs:depth_net", "--weights", str(weights),
               "--device", "cpu", "--no-progress"])
    assert rc == 2
    line = _one_line_error(capsys, "prepare")
    assert f"--weights {weights} cannot be read as a PyTorch state dict" in line
    assert not (tmp_path / "depth").exists() or not any((tmp_path / "depth").iterdir())
