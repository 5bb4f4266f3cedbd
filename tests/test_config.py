import pytest

import gausstr
from gausstr.config import (
    config_from_dict,
    config_to_dict,
    load_config,
    model_config_diff,
    preset_names,
    with_overrides,
)
from gausstr.errors import ConfigError


def test_presets_load():
    assert {"demo", "gausstr_talk2dino", "gausstr_featup"} <= set(preset_names())
    t = load_config("gausstr_talk2dino")
    assert t.model.feature_source == "dinov2" and t.model.feature_dim == 768
    assert t.model.num_queries == 300 and t.model.num_layers == 3 and t.model.embed_dim == 256
    assert t.data.image_size == [504, 896] and t.vocab.filter_gaussians
    f = gausstr.load_config("gausstr_featup")
    assert f.model.feature_dim == 512 and f.model.patch_size == 16 and f.model.seg_classes == 26
    assert f.data.image_size == [432, 768]
    for cfg in (t, f):
        assert cfg.train.lr == 2e-4 and cfg.train.weight_decay == 5e-3
        assert cfg.train.grad_clip == 35 and cfg.train.lr_steps == [16]


def test_overrides_are_typed():
    cfg = load_config("demo", ["model.num_queries=200", "train.lr_steps=[1, 2]",
                               "data.index=/tmp/x", "model.render.near=0.5"])
    assert cfg.model.num_queries == 200
    assert cfg.train.lr_steps == [1, 2]
    assert cfg.data.index == "/tmp/x"
    assert cfg.model.render.near == 0.5
    assert load_config("demo", ["train.lr=1"]).train.lr == 1.0
    assert load_config("demo", ["train.lr=5e-4"]).train.lr == 5e-4  # YAML 1.1 reads a string


def test_with_overrides_copies_and_checks():
    cfg = load_config("demo")
    new = with_overrides(cfg, "model.num_queries=7", ("data.index", "runs/x: #1"),
                         "model.render.near=0.5")
    assert (new.model.num_queries, new.data.index, new.model.render.near) == (7, "runs/x: #1", 0.5)
    assert cfg.model.num_queries != 7 and cfg.data.index != "runs/x: #1"  # cfg left as it was
    assert new.train == cfg.train and new.model.vit == cfg.model.vit
    assert with_overrides(cfg) == cfg
    with pytest.raises(ConfigError, match=r"model\.no_such_key"):
        with_overrides(cfg, "model.no_such_key=1")
    with pytest.raises(ConfigError, match=r"model\.num_queries"):
        with_overrides(cfg, ("model.num_queries", "many"))
    with pytest.raises(ConfigError, match="whole section"):
        with_overrides(cfg, "model.render=1")


def test_model_config_diff_names_architecture_keys_only():
    cfg = load_config("demo")
    assert model_config_diff(cfg, with_overrides(cfg, "model.dropout=0.5",
                                                 "model.render.backend=torch",
                                                 "data.index=elsewhere")) == []
    assert model_config_diff(cfg, with_overrides(cfg, "model.num_layers=1")) == [
        f"model.num_layers: {cfg.model.num_layers!r} vs 1"]


@pytest.mark.parametrize("bad,name", [
    ("model.no_such_key=1", "model.no_such_key"),
    ("nosection.x=1", "nosection.x"),
    ("model.render.foo=2", "model.render.foo"),
])
def test_unknown_key_is_named(bad, name):
    with pytest.raises(ConfigError, match=name.replace(".", r"\.")):
        load_config("demo", overrides=[bad])


def test_wrong_type_is_named():
    with pytest.raises(ConfigError, match=r"model\.num_queries"):
        load_config("demo", ["model.num_queries=many"])
    with pytest.raises(ConfigError, match=r"model\.quirks\.global_self_attention"):
        load_config("demo", ["model.quirks.global_self_attention=3"])


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.yaml"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(ConfigError, match="no_such_preset"):
        load_config("no_such_preset")


def test_yaml_file_with_base_and_unknown_key(tmp_path):
    p = tmp_path / "run.yaml"
    p.write_text("base: demo\nmodel:\n  num_layers: 1\n")
    cfg = load_config(p)
    assert cfg.model.num_layers == 1 and cfg.name == "demo"
    p.write_text("base: demo\ndata:\n  wrong: 1\n")
    with pytest.raises(ConfigError, match=r"data\.wrong"):
        load_config(p)


def test_dict_round_trip():
    cfg = load_config("gausstr_featup")
    assert config_from_dict(config_to_dict(cfg)) == cfg
