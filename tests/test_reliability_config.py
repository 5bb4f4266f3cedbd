"""Hostile config files and sizes (issue 29, parts 5, 6 and 11): each ends in one short
ConfigError / GausstrError naming the file or key and the fix, fast, before anything is
allocated; never a MemoryError, RecursionError, a hang or a megabyte-long message."""

from __future__ import annotations

import time

import pytest

from gausstr import budget
from gausstr.cli import main
from gausstr.config import load_config, load_yaml_text, preset_names, with_overrides
from gausstr.errors import ConfigError, GausstrError
from gausstr.vocab import Vocabulary

GIB = 2**30
MAX_MESSAGE = 400  # characters of an error line, at most


def _bomb(levels: int) -> str:
    """A "billion laughs" under ``name``: 9 ** (levels + 1) strings once expanded."""
    parts = ['&a0 ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]']
    parts += [f"&a{i} [" + ",".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels + 1)]
    return f"name: [{', '.join(parts)}]\n"


def _write(tmp_path, name: str, content) -> str:
    p = tmp_path / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode())
    return str(p)


# (case, {file name: content} (the first is loaded; a None content makes a directory),
#  words the message must hold)
HOSTILE_FILES = [
    ("alias bomb, 6 levels", {"c.yaml": _bomb(6)}, ["c.yaml", "alias"]),
    ("alias bomb, 9 levels", {"c.yaml": _bomb(9)}, ["c.yaml", "alias"]),
    ("alias bomb in a section", {"c.yaml": "train:\n  lr_steps: " + _bomb(7)[6:]},
     ["c.yaml", "alias"]),
    ("base is a binary file", {"c.yaml": "base: blob.bin\n", "blob.bin": b"\x00\x01\x89PNG" * 64},
     ["blob.bin", "binary", "c.yaml"]),
    ("invalid UTF-8", {"c.yaml": b"name: caf\xe9\xff\n"}, ["c.yaml", "UTF-8"]),
    ("base is invalid UTF-8", {"c.yaml": "base: b.yaml\n", "b.yaml": b"seed: \xff\xfe\n"},
     ["b.yaml", "UTF-8"]),
    ("base is a list", {"c.yaml": "base: [demo, gausstr_featup]\n"}, ["c.yaml", "base", "string"]),
    ("base is a mapping", {"c.yaml": "base: {a: 1}\n"}, ["c.yaml", "base", "string"]),
    ("base is a directory", {"c.yaml": "base: sub\n", "sub": None}, ["c.yaml", "sub", "directory"]),
    ("nested 5000 deep", {"c.yaml": "name: " + "[" * 5000 + "]" * 5000 + "\n"},
     ["c.yaml", "nested"]),
    ("mappings nested 5000 deep", {"c.yaml": "name: " + "{a: " * 5000 + "1" + "}" * 5000 + "\n"},
     ["c.yaml", "nested"]),
    ("duplicate top-level key", {"c.yaml": "seed: 1\nname: x\nseed: 2\n"},
     ["c.yaml", "'seed'", "twice", "line 3"]),
    ("duplicate nested key", {"c.yaml": "base: demo\nmodel:\n  num_layers: 1\n  num_layers: 3\n"},
     ["c.yaml", "'num_layers'", "twice", "line 4"]),
    ("duplicate section", {"c.yaml": "model: {num_layers: 1}\nmodel: {num_heads: 2}\n"},
     ["c.yaml", "'model'", "twice"]),
    ("a 5000-digit integer", {"c.yaml": "seed: " + "7" * 5000 + "\n"}, ["c.yaml"]),
    ("a file of 3 MiB", {"c.yaml": "name: x\n" + "#" * (3 * 2**20) + "\n"}, ["c.yaml", "MiB"]),
    ("a 100,000-character unknown key", {"c.yaml": "model:\n  ? " + "k" * 100_000 + "\n  : 1\n"},
     ["unknown config key", "model."]),
    ("a 20,000-item value", {"c.yaml": "name: [" + ", ".join(["1"] * 20_000) + "]\n"},
     ["'name'", "expected a string"]),
    # vocab.groups that Vocabulary.from_config would not read (train used to accept them)
    ("groups of numbers", {"c.yaml": "vocab:\n  groups: [1, 2]\n"}, ["vocab.groups", "group 0"]),
    ("groups of lists", {"c.yaml": "vocab:\n  groups: [[car, road]]\n"},
     ["vocab.groups", "mapping"]),
    ("group prompts a number", {"c.yaml": "vocab:\n  groups: [{label: 4, prompts: 5}]\n"},
     ["vocab.groups", "prompts must be a list"]),
    ("group without a label", {"c.yaml": "vocab:\n  groups: [{prompts: [car]}]\n"},
     ["vocab.groups", "label"]),
    ("group string without =label", {"c.yaml": "vocab:\n  groups: [car, road]\n"},
     ["vocab.groups", "no label"]),
    ("group of null", {"c.yaml": "vocab:\n  groups: [null]\n"}, ["vocab.groups", "group 0"]),
    ("group label unknown", {"c.yaml": "vocab:\n  groups: ['car=spaceship']\n"},
     ["vocab.groups", "spaceship"]),
    ("prompt in two groups", {"c.yaml": "vocab:\n  groups: ['car=4', 'car|van=5']\n"},
     ["vocab.groups", "one group only"]),
]


@pytest.mark.parametrize("case,files,words", HOSTILE_FILES, ids=[c[0] for c in HOSTILE_FILES])
def test_hostile_config_files_are_one_short_error(tmp_path, case, files, words):
    for name, content in files.items():
        if content is None:
            (tmp_path / name).mkdir()
        else:
            _write(tmp_path, name, content)
    start = time.perf_counter()
    with pytest.raises(ConfigError) as err:
        load_config(tmp_path / next(iter(files)))
    msg = str(err.value)
    assert time.perf_counter() - start < 5, case
    assert "\n" not in msg and len(msg) <= MAX_MESSAGE, (case, len(msg), msg[:500])
    for w in words:
        assert w in msg, (case, msg)


@pytest.mark.parametrize("item,words", [
    ("name=" + _bomb(6)[6:].strip(), ["alias"]),
    ("name=" + "[" * 3000 + "]" * 3000, ["nested"]),
    ("model.num_layers={a: 1, a: 2}", ["twice"]),
], ids=["alias bomb", "deep", "duplicate key"])
def test_hostile_override_values(item, words):
    with pytest.raises(ConfigError) as err:
        load_config("demo", [item])
    msg = str(err.value)
    assert len(msg) <= MAX_MESSAGE and all(w in msg for w in words), msg


def test_bounded_yaml_keeps_what_yaml_allows():
    # merge keys and plain aliases still load; a recursive alias is refused
    data = load_yaml_text("a: &a {x: 1, y: 2}\nb:\n  <<: *a\n  x: 3\nc: *a\n")
    assert data == {"a": {"x": 1, "y": 2}, "b": {"x": 3, "y": 2}, "c": {"x": 1, "y": 2}}
    assert load_yaml_text("") is None
    with pytest.raises(ConfigError, match="refers to the value"):
        load_yaml_text("x: &a [1, *a]\n", "config t.yaml")
    for name in preset_names():  # every preset reads as before
        load_config(name)


def test_prompt_group_file_is_read_within_the_same_bounds(tmp_path):
    for text, word in ((_bomb(8).replace("name: ", "groups: "), "alias"),
                       ("- {label: 4, prompts: [car]}\n- {label: 4, label: 5, prompts: [x]}\n",
                        "twice")):
        p = tmp_path / "g.yaml"
        p.write_text(text)
        with pytest.raises(GausstrError) as err:
            Vocabulary.from_yaml(p)
        assert word in str(err.value) and len(str(err.value)) <= MAX_MESSAGE
    # a path in vocab.groups is named at load; its file is read when the vocabulary is built
    cfg = load_config("demo", [f"vocab.groups=[{tmp_path / 'later.yaml'}]"])
    assert cfg.vocab.groups == [str(tmp_path / "later.yaml")]


def test_hostile_config_through_the_cli_is_one_line_exit_2(tmp_path, capsys):
    path = _write(tmp_path, "bomb.yaml", _bomb(9))
    rc = main(["train", "--config", path, "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("gausstr train: error: ") and "alias" in err
    assert "\n" not in err and len(err) <= MAX_MESSAGE + 30
    assert not (tmp_path / "run").exists()


# ---------------------------------------------------------------- sizes

# overrides refused whatever the machine (the config's own rules), naming the key
CONFIG_SIZES = [
    ("model.num_queries=" + str(10**30), ["model.num_queries", "at most"]),
    ("model.num_queries=" + str(2**62), ["model.num_queries", "torch"]),
    ("seed=" + str(2**63), ["seed", "at most"]),
    ("seed=-1", ["seed", "0 or more"]),
    ("model.test_draws=" + str(2**62), ["inference.draws"]),  # the old key, moved
    ("vocab.voxel_size=1e-300", ["vocab.voxel_size"]),
    ("data.num_workers=1000000", ["data.num_workers", "at most"]),
    ("data.image_size=[" + str(2**40) + ", " + str(2**40) + "]", ["data.image_size"]),
]


@pytest.mark.parametrize("item,words", CONFIG_SIZES, ids=[c[0][:40] for c in CONFIG_SIZES])
def test_sizes_no_machine_holds_are_config_errors(item, words):
    with pytest.raises(ConfigError) as err:
        load_config("demo", [item])
    msg = str(err.value)
    assert len(msg) <= MAX_MESSAGE and all(w in msg for w in words), msg


_PROMPTS_20K = ("vocab.groups", [f"prompt{i}=car" for i in range(20_000)])  # as given, no YAML

# (override, job, the key the message names): refused against an 8 GiB machine
MACHINE_SIZES = [
    ("model.num_queries=1000000", "train", "model.num_queries"),
    ("model.num_queries=1000000", "eval", "model.num_queries"),
    ("inference.draws=1000000000", "eval", "inference.draws"),
    ("inference.draws=1000000000", "predict", "inference.draws"),
    ("vocab.voxel_size=0.001", "eval", "vocab.voxel_size"),
    ("vocab.voxel_size=0.001", "train", "vocab.voxel_size"),  # the demo's lifted 3D loss
    (_PROMPTS_20K, "eval", "vocab.groups"),
    ("data.image_size=[20000, 20000]", "train", "data.image_size"),
    ("data.batch_size=100000", "train", "data.batch_size"),
    ("vocab.memory_cap_mb=100000", "query", "vocab.memory_cap_mb"),
]


@pytest.mark.parametrize("item,job,key", MACHINE_SIZES,
                         ids=[f"{str(c[0])[:30]}-{c[1]}" for c in MACHINE_SIZES])
def test_memory_check_names_the_key_to_lower(item, job, key):
    cfg = with_overrides(load_config("demo"), item)
    with pytest.raises(GausstrError) as err:
        budget.check_memory(cfg, job, available=8 * GIB)
    msg = str(err.value)
    assert msg.startswith(f"{job}: ") and "GiB" in msg and len(msg) <= MAX_MESSAGE, msg
    fix = msg.split("; ", 1)[1]
    assert fix.split(" (")[0].find(key) >= 0, msg  # the first fix named is the key


def test_memory_check_passes_the_presets_and_can_be_skipped(monkeypatch):
    for name in preset_names():
        cfg = load_config(name)
        for job in budget.JOBS:
            budget.check_memory(cfg, job, available=8 * GIB)
    big = load_config("demo", ["vocab.voxel_size=0.001"])
    with pytest.raises(GausstrError, match="vocab.voxel_size"):
        budget.check_memory(big, "eval", device="cpu")  # no machine holds 36 TiB
    monkeypatch.setenv("GAUSSTR_MEMORY_CHECK", "0")
    budget.check_memory(big, "eval", device="cpu")
    # query voxelises the queried prompts only
    many = with_overrides(load_config("demo"), _PROMPTS_20K)
    budget.check_memory(many, "query", available=8 * GIB, grid_prompts=2)


def test_check_bytes_for_other_allocations():
    with pytest.raises(GausstrError, match="--image-size"):
        budget.check_bytes(6 * 20000 * 20000 * 64, "synth", "the 6 camera images of 20000 x "
                           "20000 pixels", "lower --image-size", available=8 * GIB)
    budget.check_bytes(6 * 99 * 176 * 64, "synth", "images", "lower --image-size",
                       available=8 * GIB)


def test_with_overrides_applies_the_same_limits():
    cfg = load_config("demo")
    with pytest.raises(ConfigError, match="model.num_queries"):
        with_overrides(cfg, ("model.num_queries", 10**30))
    with pytest.raises(ConfigError, match="vocab.groups"):
        with_overrides(cfg, ("vocab.groups", [{"label": 4, "prompts": 5}]))
