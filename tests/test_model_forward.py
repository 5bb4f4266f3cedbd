"""The whole GaussTR model: presets, forward shapes, training signal, checkpoints."""

from __future__ import annotations

import ast
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import gausstr
from gausstr.errors import GausstrError
from gausstr.inference import Inference, Prediction
from gausstr.model import Gaussians, GaussTR, GaussTROutput, build_model, count_parameters
from gausstr.model.criterion import Criterion
from gausstr.render import render_gaussians
from gausstr.testing import synthetic_batch

# the authors' trainable parameter counts (tests/data/official/state_dict_keys_*.tsv, params)
OFFICIAL_PARAMS = {"gausstr_talk2dino": 15_947_605, "gausstr_featup": 13_743_203}

TINY = ["model.feature_dim=64", "model.neck_channels=32", "model.embed_dim=32",
        "model.num_heads=2", "model.ffn_dim=64", "model.pca_dim=16", "model.num_queries=48",
        "data.image_size=[32,64]"]


pytestmark = pytest.mark.usefixtures("single_thread")


def _official_shapes(name: str) -> dict:
    """The authors' trainable parameters (name -> shape), from the vendored key lists."""
    tsv = Path(__file__).resolve().parent / "data" / "official" / \
        f"state_dict_keys_{name.split('_', 1)[1]}.tsv"
    rows = [ln.rstrip("\n").split("\t") for ln in tsv.read_text().splitlines()
            if ln and not ln.startswith("#")]
    return {k: tuple(ast.literal_eval(s)) for k, s, kind in rows if kind == "param"}


@pytest.mark.parametrize("name", ["gausstr_talk2dino", "gausstr_featup"])
def test_presets_build_the_papers_models(name):
    cfg = gausstr.load_config(name)
    if cfg.model.vit.checkpoint:  # the DINOv2 weights load at build time, or it raises
        with pytest.raises(GausstrError, match="DINOv2 checkpoint not found"):
            build_model(cfg)
    model = build_model(cfg, load_backbone=False)
    assert count_parameters(model) == OFFICIAL_PARAMS[name]
    ours = {k: tuple(p.shape) for k, p in model.named_parameters() if p.requires_grad}
    assert ours == _official_shapes(name)  # same names and shapes: their weights map 1:1
    if name == "gausstr_talk2dino":
        vit = model.backbone.vit
        assert count_parameters(model, trainable_only=False) - count_parameters(model) == \
            sum(p.numel() for p in vit.parameters())
        assert vit.pos_embed.shape == (1, 1 + 37 * 37, 768) and len(vit.blocks) == 12
        assert not any(p.requires_grad for p in vit.parameters())
    else:
        assert model.backbone is None
        assert model.gauss_heads[0].segment_head.layers[1].out_features == 26


def _check_forward(model: GaussTR, cfg, batch, layers: int):
    criterion = Criterion(cfg)
    model.train()
    out = model(batch)
    B, V, Q = batch.batch_size, batch.num_views, model.cfg.num_queries
    C = model.cfg.feature_dim
    assert isinstance(out, GaussTROutput) and len(out.gaussians) == layers
    assert len(out.seg_heads) == layers
    assert all((h is None) == (not model.cfg.seg_classes) for h in out.seg_heads)
    h, w = batch.image_size[0] // model.cfg.patch_size, batch.image_size[1] // model.cfg.patch_size
    assert tuple(out.features.shape) == (B * V, C, h, w)
    losses = criterion(out, batch)
    kinds = ["feat", "depth"] + (["seg"] if model.cfg.seg_classes else [])
    # the 3D loss through the voxelizer (train.extensions.lifted_loss_weight, on in the demo
    # preset)
    kinds += ["lift_occ", "lift_feat"] if cfg.train.extensions.lifted_loss_weight > 0 else []
    assert sorted(losses) == sorted(f"{k}_{i}" for k in kinds for i in range(layers))
    for k, v in losses.items():
        assert v.ndim == 0 and v.dtype == torch.float32 and torch.isfinite(v), k
    sum(losses.values()).backward()
    def waits(n):  # model.extensions.feature_lift: a closed (0) gate holds the feature head's
        # gradient
        return (model.cfg.extensions.feature_lift and ".feature_head." in n
                and model.gauss_heads[int(n.split(".")[1])].lift_gate.item() == 0)

    missing = [n for n, p in model.named_parameters() if p.requires_grad and not waits(n) and
               (p.grad is None or p.grad.abs().sum() == 0)]
    assert not missing, missing
    model.eval()
    with torch.no_grad():
        gs = model.gaussians(batch)
    assert len(gs) == layers and all(isinstance(g, Gaussians) for g in gs)
    g = gs[-1]
    shapes = {"means": (B, V * Q, 3), "quats": (B, V * Q, 4), "scales": (B, V * Q, 3),
              "covariances": (B, V * Q, 3, 3), "opacities": (B, V * Q), "features": (B, V * Q, C)}
    for k, s in shapes.items():
        t = getattr(g, k)
        assert tuple(t.shape) == s and t.dtype == torch.float32 and torch.isfinite(t).all(), k
    out = render_gaussians(batch, g, cfg.model.render, features=g.features[..., :5])
    H, W = batch.image_size
    assert tuple(out.features.shape) == (B, V, 5, H, W)
    assert tuple(out.depth.shape) == (B, V, H, W) and tuple(out.alpha.shape) == (B, V, H, W)


def test_forward_talk2dino_reduced():
    # the paper's GaussTR, a 2-block random ViT-B width backbone on 56 x 112 images
    cfg = gausstr.load_config("gausstr_talk2dino", ["data.image_size=[56,112]",
                                                    "model.vit.depth=2", "model.vit.checkpoint="])
    torch.manual_seed(0)
    model = build_model(cfg)
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    assert batch.features is None and batch.images is not None
    _check_forward(model, cfg, batch, 3)


def test_forward_featup_reduced():
    cfg = gausstr.load_config("gausstr_featup", ["data.image_size=[32,64]"])
    torch.manual_seed(0)
    model = build_model(cfg)
    batch = synthetic_batch(cfg, batch_size=2, num_views=2)
    assert batch.seg is not None
    _check_forward(model, cfg, batch, 3)


def test_forward_demo():
    cfg = gausstr.load_config("demo")
    torch.manual_seed(0)
    model = build_model(cfg)
    _check_forward(model, cfg, synthetic_batch(cfg, num_views=6), cfg.model.num_layers)


def test_overfit_one_batch_halves_the_loss():
    cfg = gausstr.load_config("demo", TINY + ["model.seg_classes=5", "model.scale_factor=7.5"])
    torch.manual_seed(0)
    model, criterion, _ = gausstr.build(cfg)
    model.train()
    batch = synthetic_batch(cfg, num_views=2, seed=1, pitch_deg=25.0)
    ref = torch.rand(1, 2, 48, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(20):
        losses = criterion(model(batch, ref_points=ref), batch)
        total = sum(losses.values())
        first = total.item() if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    final = sum(criterion(model(batch, ref_points=ref), batch).values()).item()
    assert final <= 0.5 * first, (first, final)


def test_reference_points_random_or_given_and_self_attention_scope():
    cfg = gausstr.load_config("demo", TINY)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    batch = synthetic_batch(cfg, num_views=2)
    with torch.no_grad():
        a, b = model.gaussians(batch)[-1], model.gaussians(batch)[-1]
        assert not torch.allclose(a.means, b.means)  # fresh random points every call
        ref = torch.rand(1, 2, 48, 2)
        a, b = model.gaussians(batch, ref)[-1], model.gaussians(batch, ref)[-1]
        assert torch.equal(a.means, b.means)
        # per-view self-attention: changing view 1's features leaves view 0's Gaussians alone
        batch2 = synthetic_batch(cfg, num_views=2)
        batch2.features[:, 1] = torch.randn_like(batch2.features[:, 1])
        c = model.gaussians(batch2, ref)[-1]
        assert torch.allclose(a.features[:, :48], c.features[:, :48], atol=1e-5)
        assert not torch.allclose(a.features[:, 48:], c.features[:, 48:], atol=1e-3)
        # global self-attention: every query of the frame sees every view
        model.decoder.global_self_attention = True
        d = model.gaussians(batch, ref)[-1]
        e = model.gaussians(batch2, ref)[-1]
        assert not torch.allclose(d.features[:, :48], e.features[:, :48], atol=1e-4)
    with pytest.raises(GausstrError, match="ref_points"):
        model.gaussians(batch, torch.rand(1, 2, 47, 2))


def test_user_errors_are_gausstr_errors():
    cfg = gausstr.load_config("demo", TINY)
    model = build_model(cfg)
    batch = synthetic_batch(cfg, num_views=2)
    batch.features = batch.features[:, :, :32]
    with pytest.raises(GausstrError, match="feature_dim"):
        model(batch)
    batch = synthetic_batch(cfg, num_views=2)
    batch.features = None
    with pytest.raises(GausstrError, match="batch.features"):
        model(batch)
    with pytest.raises(GausstrError, match="num_levels"):
        build_model(gausstr.load_config("demo", ["model.num_levels=3"]))
    t2d = gausstr.load_config("gausstr_talk2dino", ["model.vit.depth=1", "data.image_size=[28,56]"])
    with pytest.raises(GausstrError, match="DINOv2 checkpoint not found"):
        build_model(t2d)  # the ViT weights load at build time (the preset's file is not here)
    m2 = build_model(t2d, load_backbone=False)
    with pytest.raises(GausstrError, match="images"):
        m2(synthetic_batch(t2d, num_views=1, images=False))
    with pytest.raises(GausstrError, match="patch"):
        build_model(gausstr.load_config("gausstr_talk2dino", ["model.patch_size=16"]))


_CHILD = r"""
import sys, torch
torch.set_num_threads(1)
from gausstr.model.checkpoint import load_checkpoint
from gausstr.data.batch import Batch
from gausstr.inference import Inference
model, cfg, protos, prompts = load_checkpoint(sys.argv[1])
d = torch.load(sys.argv[2], weights_only=True)
batch = Batch(**d["batch"])
g = model.gaussians(batch, d["ref"])[-1]
out = {"means": g.means, "features": g.features, "name": cfg.name, "prompts": prompts,
       "protos": protos}
if d["predict"]:
    p = Inference(cfg).predict(model, batch, protos, ref_points=d["ref"])
    out["semantics"] = p.semantics
    out["density"] = p.density
torch.save(out, sys.argv[3])
"""


def _have_vocab() -> bool:
    try:
        import gausstr.vocab as v  # noqa: F401
        return hasattr(v, "predict_occupancy")
    except ImportError:
        return False


def test_checkpoint_round_trip_in_a_fresh_process(tmp_path):
    from gausstr.model.checkpoint import load_checkpoint, save_checkpoint

    cfg = gausstr.load_config("demo", TINY)
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():  # make the heads produce opaque, well-spread Gaussians
        for h in model.gauss_heads:
            h.opacity_head.layers[1].bias.fill_(2.0)
    protos = torch.randn(21, cfg.model.feature_dim)
    prompts = [f"p{i}" for i in range(21)]
    path = save_checkpoint(tmp_path / "m.pt", model, cfg, protos, prompts, extra={"step": 3})
    raw = torch.load(path, weights_only=True)
    assert raw["format"] == "gausstr-model-v1" and raw["config"]["name"] == "demo"
    batch = synthetic_batch(cfg, num_views=2)
    ref = torch.rand(1, 2, 48, 2)
    fields = ("cam2img", "cam2ego", "img_aug_mat", "depth", "features")
    predict = _have_vocab()
    torch.save({"batch": {k: getattr(batch, k) for k in fields}, "ref": ref, "predict": predict},
               tmp_path / "in.pt")
    subprocess.run([sys.executable, "-c", _CHILD, str(path), str(tmp_path / "in.pt"),
                    str(tmp_path / "out.pt")], check=True, timeout=120)
    out = torch.load(tmp_path / "out.pt", weights_only=True)
    with torch.no_grad():
        g = model.gaussians(batch, ref)[-1]
    assert torch.equal(out["means"], g.means) and torch.equal(out["features"], g.features)
    assert out["name"] == "demo" and out["prompts"] == prompts and torch.equal(out["protos"], protos)
    if predict:
        inference = Inference(cfg)
        p = inference.predict(model, batch, protos, ref_points=ref)
        assert isinstance(p, Prediction)
        assert p.semantics.dtype == torch.uint8 and tuple(p.semantics.shape) == (1, 200, 200, 16)
        assert torch.equal(out["semantics"], p.semantics)
        assert torch.equal(out["density"], p.density)
        act = inference.activations(model, batch, protos, ref_points=ref)
        assert tuple(act.shape) == (1, 200, 200, 16, 21)
    # in-process reload equals too, and a matching cfg is accepted
    m2, cfg2, _, _ = load_checkpoint(path, cfg=cfg)
    assert cfg2 is cfg and torch.equal(m2.gaussians(batch, ref)[-1].means, g.means)


def test_checkpoint_errors(tmp_path):
    from gausstr.model.checkpoint import load_checkpoint, save_checkpoint

    cfg = gausstr.load_config("demo", TINY)
    model = build_model(cfg)
    path = save_checkpoint(tmp_path / "m.pt", model)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(GausstrError, match="corrupt"):
        load_checkpoint(bad)
    with pytest.raises(GausstrError, match="not found"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(GausstrError, match="not a gausstr model checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    with pytest.raises(GausstrError, match="another preset"):
        load_checkpoint(path, cfg=gausstr.load_config("demo"))
    with pytest.raises(GausstrError, match="another preset"):
        load_checkpoint(path, cfg=gausstr.load_config("gausstr_featup"))
    with pytest.raises(GausstrError, match="cannot be stored"):
        save_checkpoint(tmp_path / "x.pt", model, extra={"f": math.sin})
    assert not (tmp_path / "x.pt").exists()


def test_checkpoint_with_dinov2_backbone(tmp_path):
    from gausstr.model.backbone import DinoVisionTransformer
    from gausstr.model.checkpoint import load_checkpoint, save_checkpoint

    over = ["model.vit.depth=1", "model.vit.embed_dim=64", "model.feature_dim=64",
            "model.vit.num_heads=2", "model.vit.pretrained_size=56", "model.num_queries=16",
            "model.pca_dim=16", "data.image_size=[28,56]"]
    vit = DinoVisionTransformer(64, 1, 2, patch_size=14, pretrained_size=56)
    torch.save(vit.state_dict(), tmp_path / "dino.pth")
    cfg = gausstr.load_config("gausstr_talk2dino", over + [f"model.vit.checkpoint={tmp_path}/dino.pth"])
    model = build_model(cfg).eval()
    assert torch.equal(model.backbone.vit.pos_embed, vit.pos_embed)  # loaded from the file
    batch = synthetic_batch(cfg, num_views=1)
    ref = torch.rand(1, 1, 16, 2)
    g = model.gaussians(batch, ref)[-1]
    for inc in (True, False):
        p = save_checkpoint(tmp_path / f"m{inc}.pt", model, include_backbone=inc)
        m2, _, _, _ = load_checkpoint(p)
        assert torch.equal(m2.gaussians(batch, ref)[-1].means, g.means)


@pytest.mark.cuda
def test_forward_backward_cuda_amp():
    cfg = gausstr.load_config("gausstr_featup", ["data.image_size=[64,128]"])
    torch.manual_seed(0)
    model = build_model(cfg).cuda().train()
    batch = synthetic_batch(cfg, num_views=2, device="cuda")
    with torch.autocast("cuda", dtype=torch.float16):
        losses = Criterion(cfg)(model(batch), batch)
    assert all(torch.isfinite(v) and v.dtype == torch.float32 for v in losses.values())
    sum(losses.values()).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
