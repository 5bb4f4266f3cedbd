"""Config groups: the paper's keys, the extensions derived from the dataclasses, old flat keys
still loading (configs and a checkpoint written before the groups), and the network that reads
only ``cfg.model``."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from pathlib import Path

import pytest
import torch

import gausstr
from gausstr.config import (
    MOVED_KEYS,
    Config,
    ConfigError,
    InferenceConfig,
    config_to_dict,
    extension_keys,
    extension_values,
    load_config,
    with_overrides,
)

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
PAPER_PRESETS = ("gausstr_featup", "gausstr_talk2dino")


def _get(cfg, key):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def test_extension_keys_are_the_extension_groups_fields():
    keys = extension_keys()
    # every field of the five groups, nothing else (written out here independently)
    groups = {"model.extensions": gausstr.config.ModelExtensions,
              "train.extensions": gausstr.config.TrainExtensions,
              "train.labels": gausstr.config.LabelSupervision,
              "data.extensions": gausstr.config.DataExtensions,
              "inference": InferenceConfig}
    want = {f"{p}.{f.name}" for p, cls in groups.items() for f in dataclasses.fields(cls)}
    assert set(keys) == want and len(keys) == len(want)
    assert not any(k.startswith("model.quirks.") for k in keys)  # the authors' code, not ours
    assert extension_values(Config()) == {}


@pytest.mark.parametrize("preset", PAPER_PRESETS)
def test_paper_presets_hold_no_extension(preset):
    """A new extension key with a non-paper value in a paper preset fails here."""
    cfg = load_config(preset)
    assert extension_values(cfg) == {}
    # the preset file itself names no extension group
    text = (ROOT / "gausstr" / "configs" / f"{preset}.yaml").read_text()
    assert not re.search(r"^\s*(extensions|inference):", text, re.M)


def test_demo_preset_turns_on_only_extension_keys_it_documents():
    on = extension_values(load_config("demo"))
    assert set(on) <= set(extension_keys()) and on  # the demo uses some, all of them known


def test_docs_extensions_table_lists_exactly_the_extension_keys():
    """docs/extensions.md's table (header ``| key | phase | ...``) has one row per key."""
    lines = (ROOT / "docs" / "extensions.md").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if re.match(r"\|\s*key\s*\|\s*phase", ln))
    rows = []
    for ln in lines[start + 2:]:
        if not ln.startswith("|"):
            break
        rows.append(re.match(r"\|\s*`([^`]+)`", ln).group(1))
    assert rows == extension_keys() or sorted(rows) == sorted(extension_keys()), rows


def test_moved_keys_point_at_existing_keys():
    cfg = Config()
    for old, new in MOVED_KEYS.items():
        _get(cfg, new)  # exists
        with pytest.raises(AttributeError):
            _get(cfg, old)


def _old_flat_yaml(tmp_path) -> Path:
    p = tmp_path / "old.yaml"
    p.write_text("base: demo\nmodel:\n  test_draws: 3\n  feature_lift: false\n"
                 "  self_attn_heads: 2\n  depth_render: expected\n"
                 "train:\n  lifted_loss_weight: 0.25\n  aux_layers: last\n"
                 "data:\n  adjacent: [-1]\n")
    return p


def test_old_flat_keys_load_into_their_groups_with_one_note(tmp_path, capsys):
    gausstr.config._NOTED.clear()
    cfg = load_config(_old_flat_yaml(tmp_path))
    assert cfg.inference.draws == 3
    assert cfg.model.extensions.feature_lift is False
    assert cfg.model.quirks.self_attn_heads == 2
    assert cfg.train.extensions.depth_render == "expected"
    assert cfg.train.extensions.lifted_loss_weight == 0.25
    assert cfg.train.extensions.aux_layers == "last"
    assert cfg.data.extensions.adjacent == [-1]
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("note:")]
    assert len(lines) == 1, err  # one line for the file, every moved key named in it
    for old in ("model.test_draws", "model.self_attn_heads", "train.lifted_loss_weight",
                "data.adjacent"):
        assert f"{old} -> {MOVED_KEYS[old]}" in lines[0]
    load_config(_old_flat_yaml(tmp_path))  # the same keys again: no second note
    assert "note:" not in capsys.readouterr().err


def test_old_keys_in_overrides_and_with_overrides(capsys):
    gausstr.config._NOTED.clear()
    cfg = load_config("demo", ["model.test_scale=0.7"])
    assert cfg.inference.scale == 0.7
    assert "model.test_scale -> inference.scale" in capsys.readouterr().err
    cfg = with_overrides(cfg, "train.temporal_weight=0.5", ("model.query_scale", None))
    assert cfg.train.extensions.temporal_weight == 0.5 and cfg.inference.query_scale is None


def test_old_and_new_key_disagreeing_is_an_error(tmp_path):
    p = tmp_path / "both.yaml"
    p.write_text("base: demo\nmodel:\n  test_draws: 3\ninference:\n  draws: 5\n")
    with pytest.raises(ConfigError, match=r"model\.test_draws=3.*inference\.draws=5"):
        load_config(p)
    p.write_text("base: demo\nmodel:\n  test_draws: 5\ninference:\n  draws: 5\n")
    assert load_config(p).inference.draws == 5  # the same value twice: no doubt


def test_network_reads_only_the_model_section():
    cfg = with_overrides(load_config("demo"), "model.num_queries=8", "model.num_layers=1",
                         "data.image_size=[48, 88]")
    from gausstr.model import GaussTR
    from gausstr.testing import synthetic_batch

    net = GaussTR(cfg.model)  # a ModelConfig alone builds it

    out = net(synthetic_batch(cfg, seed=0))
    assert len(out.gaussians) == 1 and out.gaussians[0].means.shape == (1, 6 * 8, 3)
    assert out.features.shape[:2] == (6, cfg.model.feature_dim)
    src = (ROOT / "gausstr" / "model" / "gausstr.py").read_text()
    assert ".train" not in src.replace(".train(", "") and "cfg.inference" not in src


def test_no_module_of_the_model_sets_torch_threads():
    for p in (ROOT / "gausstr" / "model").glob("*.py"):
        assert "set_num_threads" not in p.read_text(), p


def test_criterion_with_3d_loss_leaves_torch_threads(monkeypatch):
    cfg = with_overrides(load_config("demo"), "model.num_queries=8", "model.num_layers=1",
                         "data.image_size=[48, 88]")
    from gausstr.testing import synthetic_batch

    torch.manual_seed(0)
    model, criterion, _ = gausstr.build(cfg)
    before = torch.get_num_threads()
    losses = criterion(model(synthetic_batch(cfg, seed=0)), synthetic_batch(cfg, seed=0))
    assert {"feat_0", "depth_0", "lift_occ_0", "lift_feat_0"} == set(losses)
    sum(losses.values()).backward()
    assert torch.get_num_threads() == before


# ---------------------------------------------------------------- a checkpoint from before

OLD = DATA / "checkpoint_e052f02"


def test_checkpoint_from_before_the_groups_evaluates_to_its_numbers(tmp_path, capsys):
    """``tests/data/checkpoint_e052f02/model.pt``: the ``gausstr demo --quick`` model written
    by main at e052f02 (flat keys in its config). Evaluated on the quick demo's data (made
    again here, the same generator and seed) it gives the metrics main measured
    (``metrics.json``), and its config loads into the new groups."""
    from gausstr.data.synth import generate_dataset
    from gausstr.demo import QUICK_DATA
    from gausstr.engine.evaluate import checkpoint_config, evaluate

    gausstr.config._NOTED.clear()
    ckpt = OLD / "model.pt"
    cfg = checkpoint_config(ckpt)
    assert "note:" in capsys.readouterr().err  # its flat keys named with their new places
    assert cfg.inference.draws == 32 and cfg.inference.scale == 0.5
    assert cfg.inference.query_scale == 0.85 and cfg.inference.depth_sample == "nearest"
    assert cfg.model.extensions.feature_lift and cfg.train.extensions.lifted_loss_weight == 0.5
    data = tmp_path / "data"
    generate_dataset(data, scenes=QUICK_DATA["scenes"], frames=QUICK_DATA["frames"], seed=0,
                     image_size=(48, 88), patch=8, val_scenes=QUICK_DATA["val_scenes"])
    got = evaluate(checkpoint=ckpt, index=str(data), device="cpu", progress=False)
    want = json.loads((OLD / "metrics.json").read_text())
    assert got["num_voxels"] == want["num_voxels"] and got["num_samples"] == want["num_samples"]
    for key in ("miou", "miou_15", "iou"):
        assert got[key] == pytest.approx(want[key], abs=1e-9), key
    for name, v in want["per_class"].items():
        g = got["per_class"][name]  # a class absent from the frames: NaN (null in JSON)
        assert (g is None or math.isnan(g)) == (v is None), name
        if v is not None:
            assert got["per_class"][name] == pytest.approx(v, abs=1e-9), name


def test_checkpoint_config_round_trips_in_the_new_layout(tmp_path):
    cfg = load_config("demo")
    d = config_to_dict(cfg)
    assert "inference" in d and "extensions" in d["train"] and "quirks" in d["model"]
    assert "test_draws" not in d["model"] and "lifted_loss_weight" not in d["train"]
    assert gausstr.config.config_from_dict(d) == cfg


def test_network_and_inference_check_their_sections_like_a_loaded_config():
    """Built from dataclasses directly (no YAML), the same rules apply: one message, the key."""
    from gausstr.config import ModelConfig
    from gausstr.inference import Inference
    from gausstr.model import GaussTR

    with pytest.raises(ConfigError, match=r"inference\.draws=0"):
        Inference(InferenceConfig(draws=0))
    with pytest.raises(ConfigError, match=r"inference\.depth_sample='cubic'"):
        Inference(InferenceConfig(depth_sample="cubic"))
    with pytest.raises(ConfigError, match=r"model\.num_queries=0"):
        GaussTR(ModelConfig(num_queries=0))
