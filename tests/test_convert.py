"""gausstr.convert: official (mmengine) checkpoints -> gausstr and back, without mm* packages."""

from __future__ import annotations

import ast
import importlib
import os
import pickle
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

import gausstr
from gausstr.classes import DEFAULT_PROMPTS
from gausstr.cli import main
from gausstr.config import config_to_dict
from gausstr.convert import Opaque, from_official, read_official, to_official
from gausstr.errors import GausstrError
from gausstr.inference import Inference
from gausstr.model import build_model
from gausstr.model.backbone import DinoVisionTransformer
from gausstr.model.checkpoint import load_checkpoint, read_checkpoint, save_checkpoint
from gausstr.testing import synthetic_batch

# the authors' state-dict layouts (key, shape, param / buffer), vendored from their model
OFFICIAL = Path(__file__).resolve().parent / "data" / "official"


pytestmark = pytest.mark.usefixtures("single_thread")


def _tsv(name: str) -> OrderedDict:
    out = OrderedDict()
    for line in (OFFICIAL / f"state_dict_keys_{name}.tsv").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape, kind = line.split("\t")
        assert kind in ("param", "buffer")
        out[key] = tuple(ast.literal_eval(shape))
    return out


def _random_state_dict(shapes: dict, seed: int = 0) -> OrderedDict:
    g = torch.Generator().manual_seed(seed)
    return OrderedDict((k, torch.randn(s, generator=g) * 0.05) for k, s in shapes.items())


_FAKE_MM = '''
class HistoryBuffer:
    def __init__(self, values):
        self._log_history = list(values)
        self._count_history = [1] * len(values)

class MessageHub:
    def __init__(self):
        self.log_scalars = {"train/loss": HistoryBuffer([1.0, 0.5])}
        self.runtime_info = {"epoch": 24, "iter": 4221}
'''


def _save_official(tmp_path: Path, state_dict: dict, name: str = "official.pth") -> tuple[Path, str]:
    """Save ``state_dict`` wrapped as mmengine does; ``message_hub`` is an instance of a class
    from a throwaway module that is gone (from disk and sys.modules) after saving."""
    mod_name = f"fake_mmengine_{os.getpid()}_{abs(hash(str(tmp_path))) % 10**8}"
    mod_dir = tmp_path / "mods"
    mod_dir.mkdir(exist_ok=True)
    (mod_dir / f"{mod_name}.py").write_text(_FAKE_MM)
    sys.path.insert(0, str(mod_dir))
    try:
        mod = importlib.import_module(mod_name)
        obj = {"meta": {"epoch": 24, "iter": 4221, "seed": np.int64(0),
                        "mmengine_version": "0.10.4", "dataset_meta": {"classes": ["car"]},
                        "stats": np.arange(3, dtype=np.float32)},
               "state_dict": OrderedDict(state_dict),
               "message_hub": mod.MessageHub(),
               "optimizer": {"state": {0: {"step": torch.tensor(5.0),
                                           "exp_avg": torch.zeros(3)}},
                             "param_groups": [{"lr": 2e-5, "params": [0]}]},
               "param_schedulers": [{"by_epoch": True, "milestones": {16: 1}}]}
        path = tmp_path / name
        torch.save(obj, path)
    finally:
        sys.path.remove(str(mod_dir))
        sys.modules.pop(mod_name, None)
        (mod_dir / f"{mod_name}.py").unlink()
        importlib.invalidate_caches()
    return path, mod_name


def test_restricted_reader_never_imports_or_runs_foreign_code(tmp_path):
    path, mod_name = _save_official(tmp_path, _random_state_dict({"a": (2, 3)}))
    sd, info = read_official(path)
    assert list(sd) == ["a"] and sd["a"].shape == (2, 3)
    assert f"{mod_name}.MessageHub" in info["placeholders"]
    assert f"{mod_name}.HistoryBuffer" in info["placeholders"]
    assert any(p.startswith("numpy") for p in info["placeholders"])
    assert mod_name not in sys.modules
    assert info["meta"]["epoch"] == 24 and isinstance(info["meta"]["seed"], Opaque)
    with pytest.raises(GausstrError, match=r"class '(numpy|fake_mmengine)[\w.]+'"):
        read_official(path, unknown="refuse")
    assert mod_name not in sys.modules

    # a pickle that would run a shell command on load only makes a placeholder
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    evil = tmp_path / "evil.pth"
    torch.save({"state_dict": {"a": torch.ones(1)}, "meta": {"x": Evil()}}, evil)
    sd, info = read_official(evil)
    assert not marker.exists() and isinstance(info["meta"]["x"], Opaque)
    assert info["meta"]["x"].args == (f"touch {marker}",)
    # the legacy (non-zip) torch format reads the same way
    legacy = tmp_path / "legacy.pth"
    torch.save({"meta": {"s": np.float64(1.0)}, "state_dict": {"a": torch.nn.Parameter(
        torch.ones(2))}}, legacy, _use_new_zipfile_serialization=False)
    sd, info = read_official(legacy)
    assert torch.equal(sd["a"], torch.ones(2)) and isinstance(info["meta"]["s"], Opaque)
    # and a plain pickle (not a torch file) is refused cleanly
    bad = tmp_path / "bad.pth"
    bad.write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(GausstrError, match="cannot read official checkpoint"):
        read_official(bad)


def test_featup_official_checkpoint_converts_loads_predicts(tmp_path):
    shapes = _tsv("featup")
    off = _random_state_dict(shapes)
    path, mod_name = _save_official(tmp_path, off)
    out = tmp_path / "gausstr.pt"
    assert main(["convert", "--official", str(path), "--preset", "gausstr_featup",
                 "--input-size", "32", "64", "--out", str(out)]) == 0
    assert mod_name not in sys.modules
    model, cfg, protos, prompts = load_checkpoint(out)
    m = cfg.model
    assert (m.feature_dim, m.embed_dim, m.num_layers, m.num_queries, m.seg_classes,
            m.pca_dim, m.ffn_dim) == (512, 256, 3, 300, 26, 128, 2048)
    assert cfg.data.image_size == [32, 64] and m.quirks.reapply_regression
    assert not m.quirks.global_self_attention
    # every official key landed on our weight, value for value
    sd = model.state_dict()
    for k, v in off.items():
        if ".voxelizer." in k or k.endswith("text_proto_embeds"):
            continue
        assert torch.equal(sd[k], v), k
    assert torch.equal(protos, off["gauss_heads.2.text_proto_embeds"].T)
    assert prompts == list(DEFAULT_PROMPTS)
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    ref = torch.rand(1, 2, 300, 2, generator=torch.Generator().manual_seed(1))
    pred = Inference(cfg).predict(model, batch, protos, prompts=prompts, ref_points=ref)
    assert pred.semantics.shape == (1, 200, 200, 16) and pred.semantics.dtype == torch.uint8
    assert torch.isfinite(pred.gaussians.means).all()


def test_talk2dino_with_and_without_its_dinov2_backbone(tmp_path):
    shapes = _tsv("talk2dino")
    off = _random_state_dict(shapes)
    # without the backbone: converts; the ViT then comes from model.vit.checkpoint
    with pytest.raises(GausstrError, match="DINOv2 checkpoint not found"):
        from_official(off, "gausstr_talk2dino")  # the preset's ViT file is not here
    model, cfg, protos, prompts = from_official(off, "gausstr_talk2dino", load_backbone=False)
    assert cfg.model.feature_source == "dinov2" and protos.shape == (21, 768)
    out = tmp_path / "t2d.pt"
    main(["convert", "--official", str(_save_official(tmp_path, off)[0]), "--preset",
          "gausstr_talk2dino", "--out", str(out)])
    assert read_checkpoint(out)["includes_backbone"] is False

    # with a (1-block, hub layout) DINOv2 under backbone.*: mapped to backbone.vit, depth read
    vit = DinoVisionTransformer(768, 1, 12)
    full = OrderedDict(off)
    full.update((f"backbone.{k}", v) for k, v in vit.state_dict().items())
    model, cfg, protos, prompts = from_official(full, "gausstr_talk2dino", input_size=(28, 56))
    assert cfg.model.vit.depth == 1 and cfg.model.vit.num_registers == 4
    assert cfg.model.vit.pretrained_size == 518
    assert torch.equal(model.backbone.vit.blocks[0].attn.qkv.weight,
                       vit.blocks[0].attn.qkv.weight)
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    pred = Inference(cfg).predict(model, batch, protos, prompts=prompts)
    assert pred.semantics.shape == (1, 200, 200, 16)
    # and back: the official layout (backbone.* hub keys) round-trips exactly
    obj = to_official(model, prototypes=protos, prompts=prompts, cfg=cfg)
    assert set(obj["state_dict"]) == set(full)
    back, _, bprotos, _ = from_official(obj, "gausstr_talk2dino", input_size=(28, 56))
    assert all(torch.equal(v, back.state_dict()[k]) for k, v in model.state_dict().items())
    assert torch.equal(bprotos, protos)
    # --strict refuses the foreign classes
    strict = main(["convert", "--official", str(tmp_path / "official.pth"), "--preset",
                   "gausstr_talk2dino", "--strict", "--out", str(tmp_path / "x.pt")])
    assert strict == 2 and not (tmp_path / "x.pt").exists()
    # a backbone in a FeatUp preset is a user error
    with pytest.raises(GausstrError, match="gausstr_talk2dino"):
        from_official(full, "gausstr_featup")


def test_missing_extra_and_misshapen_keys_are_named():
    off = _random_state_dict(_tsv("featup"))
    for drop in ("decoder.layers.1.norms.2.bias", "query_embeds.weight",
                 "gauss_heads.0.text_proto_embeds"):
        sd = OrderedDict((k, v) for k, v in off.items() if k != drop)
        with pytest.raises(GausstrError, match=rf"missing keys: .*{drop}"):
            from_official(sd, "gausstr_featup")
    sd = OrderedDict(off)
    sd["decoder.layers.0.cross_attn.extra_proj.weight"] = torch.zeros(2, 2)
    with pytest.raises(GausstrError,
                       match=r"unexpected .*decoder\.layers\.0\.cross_attn\.extra_proj\.weight"):
        from_official(sd, "gausstr_featup")
    sd = OrderedDict(off)
    sd["gauss_heads.1.scale_head.layers.1.weight"] = torch.zeros(4, 1024)
    with pytest.raises(GausstrError, match=r"shape mismatch: gauss_heads\.1\.scale_head"):
        from_official(sd, "gausstr_featup")
    # both known-dropped buffers are not required
    sd = OrderedDict((k, v) for k, v in off.items() if ".voxelizer." not in k)
    from_official(sd, "gausstr_featup")


SMALL = ["data.image_size=[32,64]", "model.embed_dim=64", "model.num_queries=20",
         "model.ffn_dim=96", "model.feature_dim=64", "model.pca_dim=16", "model.seg_classes=5",
         "model.num_points=2", "model.neck_channels=32"]


def test_round_trip_through_the_official_layout(tmp_path):
    cfg = gausstr.load_config("gausstr_featup", SMALL)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    g = torch.Generator().manual_seed(3)
    protos = torch.randn(21, 64, generator=g)
    prompts = list(reversed(DEFAULT_PROMPTS))  # stored in another order: reordered on export
    src = save_checkpoint(tmp_path / "ours.pt", model, cfg, protos, prompts)
    off_path = tmp_path / "official.pth"
    back_path = tmp_path / "back.pt"
    assert main(["convert", "--to-official", str(src), "--out", str(off_path)]) == 0
    off = torch.load(off_path, weights_only=True)
    assert set(off["state_dict"]) == set(_tsv("featup"))  # the official key names exactly
    assert main(["convert", "--official", str(off_path), "--preset", "gausstr_featup",
                 "--input-size", "32", "64", "--out", str(back_path)]) == 0
    back, bcfg, bprotos, bprompts = load_checkpoint(back_path)
    assert config_to_dict(bcfg)["model"] == config_to_dict(cfg)["model"]  # sizes from shapes
    a, b = model.state_dict(), back.state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
    assert bprompts == list(DEFAULT_PROMPTS)
    assert torch.equal(bprotos, protos.flip(0))
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    ref = torch.rand(1, 2, 20, 2, generator=g)
    p1 = Inference(cfg).predict(model, batch, protos, prompts=prompts, ref_points=ref)
    p2 = Inference(bcfg).predict(back, batch, bprotos, prompts=bprompts, ref_points=ref)
    assert torch.equal(p1.semantics, p2.semantics) and torch.equal(p1.density, p2.density)
    assert torch.equal(p1.gaussians.features, p2.gaussians.features)
    # without a preset the config stored by --to-official is used (settings shapes can't tell)
    cfg2 = gausstr.load_config("gausstr_featup", SMALL + ["model.num_heads=4"])
    m2 = build_model(cfg2).eval()
    obj = to_official(m2, prototypes=protos, prompts=list(DEFAULT_PROMPTS), cfg=cfg2)
    m3, cfg3, _, _ = from_official(obj)
    assert cfg3.model.num_heads == 4 and cfg3.model.num_points == 2
    assert all(torch.equal(v, m3.state_dict()[k]) for k, v in m2.state_dict().items())
    with pytest.raises(GausstrError, match="preset"):
        from_official(obj["state_dict"])
    with pytest.raises(GausstrError, match="multiple of the patch size"):
        from_official(obj, input_size=(30, 64))
