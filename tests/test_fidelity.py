"""The authors' rules, pinned one by one with independently computed values.

Each test names the rule of the authors' GaussTR that it holds gausstr to: the neck's norm eps,
the self-attention's own head count, the scale rule's sampled depth, one PCA basis per decoder
layer, detached points in the heads, and the loss rules (depth target, SILog, L1, cosine,
upsampling, projection, cross-entropy, the plain sum over layers).
"""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

import gausstr
from gausstr.cli import main
from gausstr.convert import from_official, to_official
from gausstr.errors import GausstrError
from gausstr.model import build_model
from gausstr.model import losses as L
from gausstr.model.checkpoint import load_checkpoint, save_checkpoint
from gausstr.model.decoder import GaussTRDecoder
from gausstr.model.head import GaussianHead
from gausstr.model.neck import LayerNorm2d, SimpleFPN
from gausstr.testing import synthetic_batch

SMALL = ["model.feature_dim=32", "model.neck_channels=16", "model.embed_dim=16",
         "model.num_heads=4", "model.ffn_dim=32", "model.pca_dim=8", "model.num_queries=12",
         "model.num_layers=2", "data.image_size=[16,32]", "model.patch_size=8",
         # the paper's method: the demo preset's beyond-the-paper feature lift and 3D loss off
         "model.extensions.feature_lift=false", "train.extensions.lifted_loss_weight=0"]


def _cfg(*extra):
    return gausstr.load_config("demo", SMALL + list(extra))


# --------------------------------------------------------------------------- 1. neck eps


def test_every_neck_norm_has_eps_1e5_and_matches_the_hand_formula():
    fpn = SimpleFPN(32, 16)
    norms = [m for m in fpn.modules() if isinstance(m, LayerNorm2d)]
    assert len(norms) == 1 + 4 + 4  # the 4x branch's inner norm, 4 lateral, 4 fpn
    assert all(n.eps == 1e-5 for n in norms)
    # a map whose channel variance (~1e-5) is of the order of eps: 1e-5 and 1e-6 differ by ~40%
    g = torch.Generator().manual_seed(0)
    x = 1.0 + 3e-3 * torch.randn(2, 16, 3, 5, generator=g, dtype=torch.float64)
    norm = fpn.lateral_convs[0].norm_layer.double()
    with torch.no_grad():
        norm.weight.copy_(torch.linspace(0.5, 2.0, 16))
        norm.bias.copy_(torch.linspace(-1.0, 1.0, 16))
    expect = torch.empty_like(x)
    wts, bias = norm.weight.detach(), norm.bias.detach()
    for b in range(2):
        for i in range(3):
            for j in range(5):
                v = [float(x[b, c, i, j]) for c in range(16)]
                mu = sum(v) / 16
                var = sum((t - mu) ** 2 for t in v) / 16
                for c in range(16):
                    expect[b, c, i, j] = (v[c] - mu) / math.sqrt(var + 1e-5) * \
                        float(wts[c]) + float(bias[c])
    with torch.no_grad():
        assert torch.allclose(norm(x), expect, rtol=0, atol=1e-10)
        wrong = (x - x.mean(1, keepdim=True)) / (x.var(1, unbiased=False, keepdim=True)
                                                 + 1e-6).sqrt()
        assert not torch.allclose(norm(x), wrong * wts[:, None, None] + bias[:, None, None],
                                  atol=1e-2)
    # the model's neck is built this way
    model = build_model(_cfg())
    assert all(m.eps == 1e-5 for m in model.neck.modules() if isinstance(m, LayerNorm2d))


# --------------------------------------------------------------------------- 2. self-attn heads


def _mha_reference(x, pos, in_w, in_b, out_w, out_b, heads):
    """Multi-head attention written out in float64: q = k = x + pos, v = x."""
    N, Q, E = x.shape
    d = E // heads
    qk = x + pos
    q = qk @ in_w[:E].T + in_b[:E]
    k = qk @ in_w[E:2 * E].T + in_b[E:2 * E]
    v = x @ in_w[2 * E:].T + in_b[2 * E:]
    out = torch.zeros(N, Q, E, dtype=torch.float64)
    for h in range(heads):
        sl = slice(h * d, (h + 1) * d)
        a = torch.softmax(q[..., sl] @ k[..., sl].transpose(1, 2) / math.sqrt(d), dim=-1)
        out[..., sl] = a @ v[..., sl]
    return x + out @ out_w.T + out_b


def test_self_attention_has_its_own_head_count():
    cfg = _cfg("model.quirks.self_attn_heads=2")
    model = build_model(cfg)
    for layer in model.decoder.layers:
        assert layer.self_attn.attn.num_heads == 2 and layer.cross_attn.num_heads == 4
        # packed in_proj layout [3E, E] whatever the heads (shapes cannot tell the count)
        assert layer.self_attn.attn.in_proj_weight.shape == (48, 16)
    sa = model.decoder.layers[0].self_attn.double()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 7, 16, generator=g, dtype=torch.float64)
    pos = torch.randn(3, 7, 16, generator=g, dtype=torch.float64)
    a = sa.attn
    ref = _mha_reference(x, pos, a.in_proj_weight, a.in_proj_bias, a.out_proj.weight,
                         a.out_proj.bias, heads=2)
    with torch.no_grad():
        assert torch.allclose(sa(x, pos), ref, atol=1e-10)
        mha = torch.nn.MultiheadAttention(16, 2, batch_first=True).double()
        mha.load_state_dict(a.state_dict())
        assert torch.allclose(x + mha(x + pos, x + pos, x, need_weights=False)[0], ref,
                              atol=1e-10)
        other = _mha_reference(x, pos, a.in_proj_weight, a.in_proj_bias, a.out_proj.weight,
                               a.out_proj.bias, heads=4)
        assert not torch.allclose(other, ref, atol=1e-3)  # the count matters
    # default: the cross-attention's count
    assert build_model(_cfg()).decoder.layers[0].self_attn.attn.num_heads == 4
    with pytest.raises(GausstrError, match="self_attn_heads"):
        build_model(_cfg("model.quirks.self_attn_heads=3"))
    # explicit decoder construction
    dec = GaussTRDecoder(num_layers=1, embed_dim=16, num_heads=4, self_attn_heads=8)
    assert dec.layers[0].self_attn.attn.num_heads == 8


def test_self_attn_heads_travel_through_checkpoints_and_the_converter(tmp_path):
    cfg = _cfg("model.quirks.self_attn_heads=2")
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    protos = torch.randn(21, 32)
    path = save_checkpoint(tmp_path / "m.pt", model, prototypes=protos)
    back, bcfg, _, _ = load_checkpoint(path)
    assert bcfg.model.quirks.self_attn_heads == 2
    assert back.decoder.layers[1].self_attn.attn.num_heads == 2
    # to the authors' layout and back through the converter, the count given by --set
    obj = to_official(model, prototypes=protos)
    off = tmp_path / "official.pth"
    torch.save(obj, off)
    out = tmp_path / "conv.pt"
    assert main(["convert", "--official", str(off), "--preset", "demo", "--input-size", "16",
                 "32", "--patch-size", "8", "--set", "model.quirks.self_attn_heads=2",
                 "--set", "model.num_heads=4", "--out", str(out)]) == 0
    conv, ccfg, cprotos, prompts = load_checkpoint(out)
    assert ccfg.model.quirks.self_attn_heads == 2
    assert conv.decoder.layers[0].self_attn.attn.num_heads == 2
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    ref = torch.rand(1, 2, 12, 2, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        a = model.gaussians(batch, ref)[-1].means
        b = conv.gaussians(batch, ref)[-1].means
    assert torch.equal(a, b)
    # without it the preset's (4) heads give another model
    conv4, *_ = from_official(obj, "demo", input_size=(16, 32), patch_size=8,
                              overrides=["model.num_heads=4"])
    with torch.no_grad():
        c = conv4.gaussians(batch, ref)[-1].means
    assert not torch.allclose(a, c)


def test_converter_names_the_precomputed_switch_for_dinov2_weights_without_a_vit():
    cfg = _cfg()  # 32-wide precomputed features, no backbone.* in the official file
    obj = to_official(build_model(cfg), prototypes=torch.randn(21, 32))
    with pytest.raises(GausstrError, match=r"--set model\.feature_source=precomputed"):
        from_official(obj, "gausstr_talk2dino")
    model, cfg2, _, _ = from_official(obj, "gausstr_talk2dino",
                                      overrides=["model.feature_source=precomputed"])
    assert cfg2.model.feature_source == "precomputed" and model.backbone is None


# --------------------------------------------------------------------------- 3. scale rule


def test_scale_uses_the_sampled_depth_not_the_refined_one():
    B, V, Q, H, W, E = 1, 2, 5, 20, 40, 8
    head = GaussianHead(embed_dim=E, feature_dim=4, scale_factor=7.5, scale_range=15.0)
    dd = 0.5
    with torch.no_grad():  # (du, dv, dd) = (0, 0, 0.5) for every query
        head.regress_head.layers[1].weight.zero_()
        head.regress_head.layers[1].bias.copy_(torch.tensor([0.0, 0.0, dd]))
    g = torch.Generator().manual_seed(0)
    hidden = torch.randn(B, V, Q, E, generator=g)
    pts = torch.rand(B, V, Q, 2, generator=g) * 0.8 + 0.1
    s = torch.tensor([8.0, 60.0])  # the second beyond 51.2: sampled depth clamps to 51.2
    depth = s[None, :, None, None].expand(B, V, H, W).contiguous()
    fx = torch.tensor([[400.0, 900.0]])
    K = torch.eye(4).expand(B, V, 4, 4).clone()
    K[..., 0, 0] = fx
    K[..., 1, 1] = fx
    K[..., 0, 2], K[..., 1, 2] = W / 2, H / 2
    T = torch.eye(4).expand(B, V, 4, 4).clone()
    gs, _ = head(hidden, pts, torch.zeros(B, V, Q, 3), depth, K, T, None, (H, W))
    s_clamped = torch.tensor([8.0, 51.2], dtype=torch.float64)
    # hand values: the MLP by its weights, float64
    l0, l1 = head.scale_head.layers
    hid = hidden.double()
    raw = torch.relu(hid @ l0.weight.double().T + l0.bias.double()) @ l1.weight.double().T \
        + l1.bias.double()
    expect = (1 + 15 / (1 + torch.exp(-raw))) * (s_clamped * 7.5 / fx.double()[0])[None, :, None,
                                                                                  None]
    assert torch.allclose(gs.scales.view(B, V, Q, 3).double(), expect, rtol=1e-5)
    # the means sit at the refined depth s * (1 + dd) (identity pose: camera z)
    assert torch.allclose(gs.means.view(B, V, Q, 3)[..., 2].double(),
                          (s_clamped * (1 + dd))[None, :, None].expand(B, V, Q), rtol=1e-5)


# --------------------------------------------------------------------------- 4. PCA per layer


def test_every_decoder_layer_draws_its_own_pca_basis(monkeypatch):
    cfg = _cfg("model.seg_classes=3")
    torch.manual_seed(0)
    model, criterion, _ = gausstr.build(cfg)
    model.train()
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    calls, bases = [], []
    real = L.pca_basis

    def spy(features, q=128, niter=4):
        calls.append(features)
        v = real(features, q, niter)
        bases.append(v)
        return v

    monkeypatch.setattr(L, "pca_basis", spy)
    ref = torch.rand(1, 2, 12, 2, generator=torch.Generator().manual_seed(1))
    torch.manual_seed(5)
    losses = criterion(model(batch, ref_points=ref), batch)
    assert len(calls) == cfg.model.num_layers == 2
    assert torch.equal(calls[0], calls[1])  # the same targets
    assert not torch.allclose(bases[0], bases[1], atol=1e-4)  # two random draws (signs differ)
    # each layer's feature loss and seg input come from its own basis, recomputed by hand
    feats = model.extract_features(batch)
    with torch.no_grad():
        gs = model.gaussians(batch, ref)
        H, W = batch.image_size
        for i, (g, v) in enumerate(zip(gs, bases)):
            tgt = torch.einsum("nchw,cq->nqhw", feats.double(), v.double())
            tgt = F.interpolate(tgt, size=(H, W), mode="bilinear", align_corners=False)
            out = criterion.render(batch, g, (g.features.double() @ v.double()).float())
            r = out.features.flatten(0, 1).double()
            cos = (r * tgt).sum(1) / (r.norm(dim=1).clamp(min=1e-8) *
                                      tgt.norm(dim=1).clamp(min=1e-8))
            assert abs(float(5 * (1 - cos).mean()) - float(losses[f"feat_{i}"])) < 1e-4


# --------------------------------------------------------------------------- 5. detached points


def test_no_gradient_reaches_the_decoder_through_the_heads_points():
    cfg = _cfg()
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    feats = model.extract_features(batch)
    levels = model.neck(feats)
    shapes = [tuple(x.shape[-2:]) for x in levels]
    value = torch.cat([x.flatten(2) for x in levels], dim=2).transpose(1, 2)
    query = model.query_embeds.weight[None].expand(2, -1, -1)
    ref = torch.rand(2, 12, 2, generator=torch.Generator().manual_seed(2))
    hidden, refined, deltas = model.decoder(query, value, ref, shapes,
                                            [h.regress_head for h in model.gauss_heads], 2)
    assert all(not r.requires_grad for r in refined)  # handed on detached
    # a loss through the head's points only (hidden and dd cut off): nothing reaches the decoder
    pts = refined[0].view(1, 2, 12, 2).clone().requires_grad_(True)
    head = model.gauss_heads[0]
    g, _ = head(hidden[0].detach().view(1, 2, 12, -1), pts, deltas[0].detach().view(1, 2, 12, 3),
                batch.depth, batch.cam2img, batch.cam2ego, batch.img_aug_mat, batch.image_size)
    g.means.sum().backward()
    assert pts.grad is None  # the head detaches whatever it is given
    assert all(p.grad is None for p in model.decoder.parameters())
    assert all(p.grad is None for p in model.neck.parameters())


# --------------------------------------------------------------------------- losses


def test_depth_target_silog_and_l1_rules():
    depth = torch.tensor([[[10.0, 51.2, 51.19, 80.0, 0.0]]])
    assert torch.equal(L.depth_target(depth),
                       torch.tensor([[[10.0, 1e-3, 51.19, 1e-3, 0.0]]]))
    pred = torch.tensor([[[5.0, 0.0, 40.0, 2.0, 7.0]]], dtype=torch.float64)
    target = L.depth_target(depth).double()
    # SILog: valid = target > 0, log of eps-clamped values (pred 0 -> log 1e-6), sqrt, lambda 0.5
    d = [math.log(t) - math.log(max(p, 1e-6)) for p, t in zip(pred.flatten().tolist(),
                                                               target.flatten().tolist()) if t > 0]
    silog = math.sqrt(sum(x * x for x in d) / len(d) - 0.5 * (sum(d) / len(d)) ** 2)
    assert abs(float(L.silog_loss(pred, target)) - silog) < 1e-5
    # L1 over target != 0 (4 pixels), weight 0.2
    l1 = sum(abs(p - t) for p, t in zip(pred.flatten().tolist(), target.flatten().tolist())
             if t != 0) / 4
    assert abs(float(L.l1_loss(pred, target)) - l1) < 1e-5
    assert abs(float(L.depth_loss(pred, depth)) - (silog + 0.2 * l1)) < 1e-5


def test_feature_loss_upsampling_projection_and_seg_rules():
    # cosine over every pixel (also zero-target ones), x 5
    r = torch.tensor([[[[1.0, 0.0]], [[0.0, 1.0]]]])  # [1, 2, 1, 2]
    t = torch.tensor([[[[1.0, 1.0]], [[1.0, 0.0]]]])
    cos0, cos1 = 1 / math.sqrt(2), 0.0
    assert abs(float(L.feature_loss(r, t)) - 5 * (2 - cos0 - cos1) / 2) < 1e-6
    # bilinear upsampling by the patch size without align_corners: half-pixel centres
    x = torch.tensor([[[[0.0, 4.0]]]])  # 1 x 2 -> 1 x 4: centres at -0.25, 0.25, 0.75, 1.25
    up = L.upsample_features(x, (1, 4))
    assert torch.allclose(up, torch.tensor([[[[0.0, 1.0, 3.0, 4.0]]]]))
    # projection on the basis without centring
    g = torch.Generator().manual_seed(0)
    f = torch.randn(3, 6, generator=g) + 5.0
    basis = torch.linalg.qr(torch.randn(6, 2, generator=g))[0]
    assert torch.allclose(L.project_features(f, basis), f @ basis)
    assert not torch.allclose(L.project_features(f, basis), (f - f.mean(0)) @ basis)
    # cross-entropy with label 0 ignored, mean over the other pixels
    logits = torch.tensor([[[[2.0, 0.0, 1.0]], [[0.0, 1.0, 1.0]], [[0.0, 3.0, -1.0]]]])
    labels = torch.tensor([[[0, 1, 2]]])
    ce = []
    for px, lab in ((1, 1), (2, 2)):
        z = [float(logits[0, c, 0, px]) for c in range(3)]
        ce.append(math.log(sum(math.exp(v) for v in z)) - z[lab])
    assert abs(float(L.seg_loss(logits, labels)) - sum(ce) / 2) < 1e-6


def test_the_objective_is_the_plain_sum_over_layers():
    """Every layer's head contributes its own named terms (weights inside each term); the
    training objective is their plain sum (``engine.train`` sums ``losses.values()``)."""
    cfg = _cfg("model.seg_classes=3", "model.seg_loss_weight=1.0")
    torch.manual_seed(0)
    model, criterion, _ = gausstr.build(cfg)
    model.train()
    batch = synthetic_batch(cfg, batch_size=1, num_views=2)
    losses = criterion(model(batch), batch)
    assert sorted(losses) == sorted(f"{k}_{i}" for k in ("feat", "depth", "seg")
                                    for i in range(2))
    assert all(v.ndim == 0 and torch.isfinite(v) for v in losses.values())
