"""gausstr prepare depth | features | text | masks, end to end on a tiny index with stand-in
models served from a local torch.hub directory."""

from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from gausstr.errors import GausstrError
from gausstr.prepare import common, depth, features, masks, text

CAMS = ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
        "CAM_BACK_RIGHT"]
H0, W0 = 30, 40

HUBCONF = textwrap.dedent('''
    import torch
    from torch import nn

    class _Metric3D(nn.Module):
        """Canonical depth `canonical` where the input is not padding (exactly 0), else 1e3."""
        def __init__(self, canonical):
            super().__init__()
            self.canonical = canonical
            self.w = nn.Parameter(torch.zeros(1))
            self.seen = []
        def inference(self, data):
            x = data["input"]
            self.seen.append(tuple(x.shape))
            pad = (x == 0).all(dim=1, keepdim=True)
            d = torch.where(pad, torch.full_like(x[:, :1], 1e3),
                            torch.full_like(x[:, :1], self.canonical)) + self.w
            return d, torch.ones_like(d), {"prediction_normal": None}

    def metric3d_vit_large(pretrain=True, canonical=5.0):
        return _Metric3D(canonical)

    class _Feat(nn.Module):
        def __init__(self, dim, patch):
            super().__init__()
            torch.manual_seed(0)
            self.conv = nn.Conv2d(3, dim, patch, patch)
        def forward(self, x):
            return self.conv(x)

    def tiny_features(dim=8, patch=4):
        return _Feat(dim, patch)

    def tiny_masks():
        return lambda img: torch.as_tensor(img[..., 0] // 64, dtype=torch.int64)
''')


def _write_index(root: Path, samples=2):
    rng = np.random.default_rng(0)
    (root / "images").mkdir(parents=True)
    splits = {}
    for s in range(samples):
        cams = []
        for v, name in enumerate(CAMS):
            img = rng.integers(0, 256, (H0, W0, 3), dtype=np.uint8)
            rel = f"images/s{s}_{name}.png"
            Image.fromarray(img).save(root / rel)
            K = [[20.0 + v, 0, W0 / 2], [0, 20.0 + v, H0 / 2], [0, 0, 1]]
            cams.append({"name": name, "image_path": rel, "depth_path": f"depth/s{s}_{name}.npy",
                         "feature_path": f"feat/s{s}_{name}.npy", "cam2img": K,
                         "cam2ego": np.eye(4).tolist(), "ego2global": np.eye(4).tolist()})
        sample = {"token": f"tok{s}", "scene_token": "sc", "scene_name": "scene-0",
                  "timestamp": s, "frame": s, "occ_path": f"gts/tok{s}/labels.npz",
                  "ego2global": np.eye(4).tolist(), "lidar2ego": np.eye(4).tolist(),
                  "cams": cams}
        splits.setdefault("train" if s == 0 else "val", []).append(sample)
    (root / "index.json").write_text(json.dumps(
        {"format": "gausstr-index", "version": 1, "camera_names": CAMS,
         "image_size": [H0, W0], "splits": splits}))
    return root


@pytest.fixture(scope="module")
def index(tmp_path_factory):
    return _write_index(tmp_path_factory.mktemp("index"))


@pytest.fixture(scope="module")
def hub(tmp_path_factory):
    d = tmp_path_factory.mktemp("hub")
    (d / "hubconf.py").write_text(HUBCONF)
    return d


def _stems(d: Path, ext=".npy"):
    return sorted(p.stem for p in Path(d).glob(f"*{ext}") if not p.name.startswith("."))


ALL = sorted(f"s{s}_{c}" for s in range(2) for c in CAMS)


# ----------------------------------------------------------------------------------- depth

def test_metric3d_geometry_matches_hand_computed():
    # nuScenes 900 x 1600: scale = 1064/1600, resized 598 x 1064, 18 rows of padding
    scale, (nh, nw), pad = depth.metric3d_geometry(900, 1600)
    assert scale == pytest.approx(0.665) and (nh, nw) == (598, 1064) and pad == (9, 9, 0, 0)
    scale, (nh, nw), pad = depth.metric3d_geometry(30, 40)
    assert scale == pytest.approx(616 / 30) and (nh, nw) == (616, 821)
    assert pad == (0, 0, 121, 122)


def test_depth_end_to_end_metric_scale(index, hub, tmp_path, capsys):
    out = tmp_path / "depth"
    rc = depth.main(["--index", str(index), "--out", str(out), "--hub", str(hub),
                     "--batch-size", "4", "--no-progress"])
    assert rc == 0
    assert _stems(out) == ALL
    samples = json.loads((index / "index.json").read_text())["splits"]
    for s in samples["train"] + samples["val"]:
        for c in s["cams"]:
            d = np.load(out / f"{Path(c['image_path']).stem}.npy")
            assert d.dtype == np.float16 and d.shape == (H0, W0)
            fx = c["cam2img"][0][0]
            expect = 5.0 * fx * min(616 / H0, 1064 / W0) / 1000.0  # canonical focal 1000
            # no padding leaks in (the stand-in answers 1e3 there, clamped to 300)
            np.testing.assert_allclose(d.astype(np.float64), expect, rtol=2e-3)
    assert "12 written" in capsys.readouterr().err


def test_depth_split_resume_and_partial_files(index, hub, tmp_path, capsys):
    out = tmp_path / "depth"
    args = ["--index", str(index), "--out", str(out), "--hub", str(hub), "--split", "train",
            "--no-progress"]
    assert depth.main(args) == 0
    train = sorted(f"s0_{c}" for c in CAMS)
    assert _stems(out) == train
    capsys.readouterr()
    # a truncated output (a copy killed half-way) and a stray temporary file are not "done"
    victim = out / f"{train[0]}.npy"
    victim.write_bytes(victim.read_bytes()[:100])
    (out / f".{train[1]}.npy.999.tmp").write_bytes(b"junk")
    (out / f"{train[1]}.npy").unlink()
    assert not common.npy_complete(victim)
    assert depth.main(args) == 0
    err = capsys.readouterr().err
    assert "2 written, 4 already complete" in err
    assert common.npy_complete(victim) and _stems(out) == train
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp") and "999" not in p.name]


# ----------------------------------------------------------------------------------- sharding

def test_shards_are_disjoint_and_cover(index, hub, tmp_path):
    outs = []
    for i in range(2):
        out = tmp_path / f"shard{i}"
        assert features.main(["--index", str(index), "--out", str(out), "--hub", str(hub),
                              "--model", "tiny_features", "--shard", f"{i}/2", "--no-progress",
                              "--set", "data.image_size=[24,32]", "--set",
                              "data.resize=0.8"]) == 0
        outs.append(set(_stems(out)))
    assert not outs[0] & outs[1]
    assert sorted(outs[0] | outs[1]) == ALL
    assert abs(len(outs[0]) - len(outs[1])) <= 1


def test_effective_shard_with_torchrun_env():
    items = list(range(23))
    got = []
    for i in range(2):
        for r in range(3):
            sh = common.effective_shard(f"{i}/2", {"RANK": str(r), "WORLD_SIZE": "3"})
            got.append(common.shard_items(items, sh))
    flat = sorted(x for g in got for x in g)
    assert flat == items
    assert common.effective_shard(None, {}) == (0, 1)
    assert common.pick_device("cpu", {"LOCAL_RANK": "1"}) == "cpu"
    with pytest.raises(GausstrError):
        common.parse_shard("2/2")


# ----------------------------------------------------------------------------------- features

def test_features_hub_model_shapes_and_values(index, hub, tmp_path):
    out = tmp_path / "feat"
    assert features.main(["--index", str(index), "--out", str(out), "--hub", str(hub),
                          "--model", "tiny_features", "--model-arg", "dim=8", "--no-progress",
                          "--set", "data.image_size=[20,32]", "--set", "data.resize=0.8",
                          "--norm", "none", "--batch-size", "5"]) == 0
    assert _stems(out) == ALL
    f = np.load(out / "s0_CAM_BACK.npy")
    assert f.dtype == np.float16 and f.shape == (8, 5, 8)
    # independent: PIL resize to 32 x 24, bottom 20 rows, then the same conv
    img = Image.open(index / "images/s0_CAM_BACK.png").convert("RGB").resize((32, 24),
                                                                             Image.BILINEAR)
    x = torch.tensor(np.asarray(img)[4:], dtype=torch.float32).permute(2, 0, 1)[None] / 255
    ref = torch.hub.load(str(hub), "tiny_features", source="local", dim=8)(x)[0]
    np.testing.assert_allclose(f.astype(np.float32), ref.detach().numpy(), atol=2e-3, rtol=2e-3)
    meta = json.loads((out / "features.json").read_text())
    g = meta["grids"][f"{H0}x{W0}"]
    assert g["grid"] == [5, 8]
    np.testing.assert_allclose(g["feature_stride"], [4 / 0.8, 4 / 0.8])
    np.testing.assert_allclose(g["feature_origin"], [0.0, 4 / 0.8])


def test_features_dinov2_own_vit(index, tmp_path):
    from gausstr.model.backbone import DINOv2Backbone, DinoVisionTransformer

    torch.manual_seed(0)
    vit = DinoVisionTransformer(16, 1, 2, 2.0, 14, 4, 28)
    wpath = tmp_path / "dino.pth"
    torch.save(vit.state_dict(), wpath)
    out = tmp_path / "dino"
    sets = ["model.vit.embed_dim=16", "model.vit.depth=1", "model.vit.num_heads=2",
            "model.vit.mlp_ratio=2.0", "model.vit.pretrained_size=28", "data.image_size=[28,28]",
            "data.resize=1.0"]
    argv = ["--index", str(index), "--out", str(out), "--model", "dinov2_vitb14_reg",
            "--weights", str(wpath), "--split", "val", "--no-progress"]
    for s in sets:
        argv += ["--set", s]
    assert features.main(argv) == 0
    assert _stems(out) == sorted(f"s1_{c}" for c in CAMS)
    f = np.load(out / "s1_CAM_FRONT.npy")
    assert f.dtype == np.float16 and f.shape == (16, 2, 2)
    img = np.asarray(Image.open(index / "images/s1_CAM_FRONT.png").convert("RGB"))
    x = torch.tensor(img[2:30, 6:34], dtype=torch.float32).permute(2, 0, 1)[None] / 255
    ref = DINOv2Backbone(vit)(x)[0]
    np.testing.assert_allclose(f.astype(np.float32), ref.numpy(), atol=3e-3)
    np.testing.assert_allclose(np.linalg.norm(f.astype(np.float32), axis=0), 1.0, atol=3e-3)


def test_corrupt_image_named_and_skipped(index, hub, tmp_path, capsys):
    bad = tmp_path / "index"
    shutil.copytree(index, bad)
    (bad / "images/s0_CAM_BACK.png").write_bytes(b"\x89PNG not really")
    (bad / "images/s1_CAM_FRONT.png").unlink()
    out = tmp_path / "d"
    rc = depth.main(["--index", str(bad), "--out", str(out), "--hub", str(hub),
                     "--no-progress"])
    assert rc == 1
    err = capsys.readouterr().err
    assert "s0_CAM_BACK.png" in err and "s1_CAM_FRONT.png" in err and "2 failed" in err
    assert _stems(out) == sorted(set(ALL) - {"s0_CAM_BACK", "s1_CAM_FRONT"})


def test_missing_model_errors(index, tmp_path):
    with pytest.raises(GausstrError, match="hubconf.py"):
        depth.main(["--index", str(index), "--out", str(tmp_path), "--hub", str(tmp_path)])
    with pytest.raises(GausstrError, match="cannot import"):
        masks.main(["--index", str(index), "--out", str(tmp_path), "--model", "no_such_mod:f"])
    with pytest.raises(GausstrError, match="--weights"):
        features.main(["--index", str(index), "--out", str(tmp_path), "--model", "dinov2_x",
                       "--set", "model.vit.checkpoint="])


def test_oom_message_names_smaller_batch(index, tmp_path):
    def process(items, images):
        raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2 GiB")

    items = common.collect_images(index)
    with pytest.raises(GausstrError, match="try --batch-size 4"):
        common.run_images(items, tmp_path, ".npy", process, batch_size=8, progress=False)


# ----------------------------------------------------------------------------------- masks

def test_masks_uint8_png(index, hub, tmp_path):
    out = tmp_path / "m"
    assert masks.main(["--index", str(index), "--out", str(out), "--no-progress", "--hub",
                       str(hub), "tiny_masks"]) == 0
    assert _stems(out, ".png") == ALL
    m = np.asarray(Image.open(out / "s1_CAM_BACK_LEFT.png"))
    img = np.asarray(Image.open(index / "images/s1_CAM_BACK_LEFT.png").convert("RGB"))
    assert m.dtype == np.uint8 and m.shape == (H0, W0)
    np.testing.assert_array_equal(m, img[..., 0] // 64)


def test_mask_label_checks():
    with pytest.raises(GausstrError, match="0..255"):
        masks.to_uint8_labels(np.full((2, 2), 300), (2, 2))
    with pytest.raises(GausstrError, match="shape"):
        masks.to_uint8_labels(np.zeros((2, 3)), (2, 2))


# ----------------------------------------------------------------------------------- text

def _bytes_to_unicode():
    bs = (list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1))
          + list(range(ord("®"), ord("ÿ") + 1)))
    cs, n = bs[:], 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return [chr(c) for c in cs]


@pytest.fixture(scope="module")
def clip_dir(tmp_path_factory):
    transformers = pytest.importorskip("transformers")
    chars = _bytes_to_unicode()
    vocab = {c: i for i, c in enumerate(chars)}
    for c in chars:
        vocab[c + "</w>"] = len(vocab)
    merges = [("c", "a"), ("ca", "r</w>"), ("b", "u"), ("bu", "s</w>")]
    for a, b in merges:
        vocab[a + b] = len(vocab)
    vocab["<|startoftext|>"] = len(vocab)
    vocab["<|endoftext|>"] = len(vocab)
    d = tmp_path_factory.mktemp("clip")
    tok = transformers.CLIPTokenizer(vocab=vocab, merges=merges)
    tok.save_pretrained(d)
    eos, bos = vocab["<|endoftext|>"], vocab["<|startoftext|>"]
    cfg = transformers.CLIPConfig(
        text_config=dict(vocab_size=len(vocab), hidden_size=16, intermediate_size=32,
                         num_hidden_layers=1, num_attention_heads=2, max_position_embeddings=40,
                         eos_token_id=eos, bos_token_id=bos, pad_token_id=eos),
        vision_config=dict(hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                           num_attention_heads=2, image_size=8, patch_size=4),
        projection_dim=12)
    torch.manual_seed(0)
    transformers.CLIPModel(cfg).save_pretrained(d)
    return d


def _clip_one(clip_dir, s):
    from transformers import CLIPModel, CLIPTokenizer

    m = CLIPModel.from_pretrained(str(clip_dir)).eval()
    tok = CLIPTokenizer.from_pretrained(str(clip_dir))
    enc = tok([s], return_tensors="pt")  # alone: no padding
    with torch.no_grad():
        f = m.get_text_features(**enc)
    f = f if torch.is_tensor(f) else f.pooler_output
    return f[0].double()


def test_text_clip_prototypes(clip_dir, tmp_path):
    from gausstr.vocab import load_prototypes

    prompts = tmp_path / "p.yaml"
    prompts.write_text("- car\n- bus\n- traffic cone\n")
    out = tmp_path / "clip.pt"
    assert text.main(["--prompts", str(prompts), "--model", "clip", "--model-dir",
                      str(clip_dir), "--out", str(out)]) == 0
    P, names = load_prototypes(out)
    assert names == ["car", "bus", "traffic cone"] and P.shape == (3, 12)
    assert torch.load(out, weights_only=True)["model"].startswith("clip")
    for k, s in enumerate(names):
        ref = _clip_one(clip_dir, s)
        np.testing.assert_allclose(P[k].double().numpy(), (ref / ref.norm()).numpy(), atol=1e-5)
    # templates average the (unnormalised) embeddings over the filled-in templates
    out2 = tmp_path / "clip2.pt"
    assert text.main(["--prompts", str(prompts), "--model", "clip", "--model-dir",
                      str(clip_dir), "--out", str(out2), "--template", "a {}",
                      "--template", "{} here"]) == 0
    P2, _ = load_prototypes(out2)
    ref = (_clip_one(clip_dir, "a bus") + _clip_one(clip_dir, "bus here")) / 2
    np.testing.assert_allclose(P2[1].double().numpy(), (ref / ref.norm()).numpy(), atol=1e-5)


def test_text_talk2dino_projection(clip_dir, tmp_path):
    from gausstr.vocab import load_prototypes

    g = torch.Generator().manual_seed(1)
    sd = {"linear_layer.weight": torch.randn(24, 12, generator=g),
          "linear_layer.bias": torch.randn(24, generator=g),
          "linear_layer2.weight": torch.randn(24, 24, generator=g),  # old key layout
          "linear_layer2.bias": torch.randn(24, generator=g)}
    wpath = tmp_path / "t2d.pth"
    torch.save(sd, wpath)
    out = tmp_path / "t2d.pt"
    assert text.main(["--model", "talk2dino", "--model-dir", str(clip_dir), "--proj-weights",
                      str(wpath), "--out", str(out)]) == 0
    P, names = load_prototypes(out)
    from gausstr.classes import DEFAULT_PROMPTS

    assert names == list(DEFAULT_PROMPTS) and P.shape == (len(DEFAULT_PROMPTS), 24)
    x = _clip_one(clip_dir, names[3])
    sd64 = {k: v.double() for k, v in sd.items()}
    h = torch.tanh(sd64["linear_layer.weight"] @ x + sd64["linear_layer.bias"])
    y = sd64["linear_layer2.weight"] @ h + sd64["linear_layer2.bias"]
    np.testing.assert_allclose(P[3].double().numpy(), (y / y.norm()).numpy(), atol=1e-5)


def test_text_errors(tmp_path):
    with pytest.raises(GausstrError, match="model-dir"):
        text.main(["--model", "clip", "--out", str(tmp_path / "x.pt")])
    with pytest.raises(GausstrError, match="proj-weights"):
        text.main(["--model", "talk2dino", "--out", str(tmp_path / "x.pt")])


def test_dataset_reads_prepared_depth_and_features(index, hub, tmp_path):
    """The dataset's test-time view of `prepare features` output (crop rows 4..24 of the 0.8
    resize: the grid does not span the original image) is the stored grid itself."""
    from gausstr.config import load_config
    from gausstr.data import OccDataset

    fdir, ddir = tmp_path / "f", tmp_path / "d"
    sets = ["data.image_size=[20,32]", "data.resize=0.8"]
    argv = ["--index", str(index), "--hub", str(hub), "--split", "train", "--no-progress"]
    assert depth.main(argv + ["--out", str(ddir)]) == 0
    assert features.main(argv + ["--out", str(fdir), "--model", "tiny_features",
                                 "--set", sets[0], "--set", sets[1]]) == 0
    cfg = load_config("demo", sets + [f"data.index={index}", f"data.depth_dir={ddir}",
                                      f"data.feature_dir={fdir}", "data.dataroot=",
                                      "model.feature_source=precomputed",
                                      "model.patch_size=4", "model.feature_dim=8"])
    item = OccDataset(cfg, "train", train=False, require_occ=False)[0]
    assert item["features"].shape == (6, 8, 5, 8) and item["depth"].shape == (6, 20, 32)
    for v, name in enumerate(CAMS):
        stored = np.load(fdir / f"s0_{name}.npy").astype(np.float32)
        np.testing.assert_array_equal(item["features"][v].numpy(), stored)
        assert float(item["depth"][v].min()) > 0
    # without the recorded geometry the dataset would assume the grid spans the whole image
    (fdir / "features.json").unlink()
    item2 = OccDataset(cfg, "train", train=False, require_occ=False)[0]
    assert not torch.equal(item2["features"], item["features"])


def test_cli_dispatch_and_feature_pooling(index, hub, tmp_path):
    from gausstr.cli import main as cli_main

    out = tmp_path / "pooled"
    assert cli_main(["prepare", "features", "--index", str(index), "--out", str(out), "--hub",
                     str(hub), "--model", "tiny_features", "--model-arg", "patch=2",
                     "--feature-stride", "4", "--split", "val", "--no-progress", "--set",
                     "data.image_size=[20,32]", "--set", "data.resize=0.8"]) == 0
    f = np.load(out / "s1_CAM_FRONT.npy").astype(np.float32)
    assert f.shape == (8, 5, 8)
    img = Image.open(index / "images/s1_CAM_FRONT.png").convert("RGB").resize((32, 24),
                                                                              Image.BILINEAR)
    x = torch.tensor(np.asarray(img)[4:], dtype=torch.float32).permute(2, 0, 1)[None] / 255
    x = (x - torch.tensor(features.NORMS["imagenet"][0]).view(1, 3, 1, 1)) \
        / torch.tensor(features.NORMS["imagenet"][1]).view(1, 3, 1, 1)
    full = torch.hub.load(str(hub), "tiny_features", source="local", patch=2)(x)[0]
    ref = full.detach().double().reshape(8, 5, 2, 8, 2).mean((2, 4))
    np.testing.assert_allclose(f, ref.numpy(), atol=3e-3, rtol=3e-3)
    meta = json.loads((out / "features.json").read_text())
    np.testing.assert_allclose(meta["grids"][f"{H0}x{W0}"]["feature_stride"], [5.0, 5.0])


def test_hub_repo_name_uses_torch_hub_cache(hub, tmp_path, monkeypatch):
    cache = tmp_path / "hubcache"
    shutil.copytree(hub, cache / "someone_models_main")
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(cache))
    m = common.load_model("tiny_features", "someone/models", dim=3)
    assert m(torch.zeros(1, 3, 8, 8)).shape == (1, 3, 2, 2)


def test_offline_hub_repo_says_how_to_get_a_copy(index, tmp_path, monkeypatch):
    def offline(*a, **k):
        raise RuntimeError("It looks like there is no internet connection and the repo could "
                           "not be found in the cache")

    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path))
    monkeypatch.setattr(torch.hub, "load", offline)
    with pytest.raises(GausstrError, match="git clone https://github.com/YvanYin/Metric3D"):
        depth.main(["--index", str(index), "--out", str(tmp_path / "o"), "--no-progress"])
