"""Parts of the GaussTR model checked against independent float64 references: the deformable
attention core, the ViT state-dict layout, the Gaussian head geometry, the losses."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from gausstr.errors import GausstrError
from gausstr.geometry import rigid_inverse, transform_points
from gausstr.model.attention import MSDeformAttn, multi_scale_deformable_attention
from gausstr.model.backbone import DINOv2Backbone, DinoVisionTransformer, load_dinov2_weights
from gausstr.model.decoder import sine_encoding
from gausstr.model.head import GaussianHead
from gausstr.model.losses import depth_loss, feature_loss, pca_basis, seg_loss, silog_loss
from gausstr.model.neck import SimpleFPN
from tests.helpers import random_cameras

pytestmark = pytest.mark.usefixtures("single_thread")


def brute_msda(value, shapes, loc, weights):
    """Loop-free of grid_sample: explicit bilinear interpolation with zero padding."""
    B, S, Hh, D = value.shape
    _, Q, _, L, P, _ = loc.shape
    out = torch.zeros(B, Q, Hh, D, dtype=torch.float64)
    start = 0
    for lvl, (h, w) in enumerate(shapes):
        vmap = value[:, start:start + h * w].double().reshape(B, h, w, Hh, D)
        start += h * w
        x = loc[:, :, :, lvl, :, 0].double() * w - 0.5  # [B, Q, H, P]
        y = loc[:, :, :, lvl, :, 1].double() * h - 0.5
        x0, y0 = torch.floor(x), torch.floor(y)
        acc = torch.zeros(B, Q, Hh, P, D, dtype=torch.float64)
        for dx in (0, 1):
            for dy in (0, 1):
                xi, yi = x0 + dx, y0 + dy
                wgt = (1 - (x - xi).abs()) * (1 - (y - yi).abs())
                inside = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
                xc = xi.clamp(0, w - 1).long()
                yc = yi.clamp(0, h - 1).long()
                bi = torch.arange(B)[:, None, None, None].expand_as(xc)
                hi = torch.arange(Hh)[None, None, :, None].expand_as(xc)
                v = vmap[bi, yc, xc, hi]  # [B, Q, H, P, D]
                acc += (wgt * inside)[..., None] * v
        out += (acc * weights[:, :, :, lvl, :, None].double()).sum(3)
    return out.reshape(B, Q, Hh * D)


def test_msda_core_matches_bruteforce_bilinear():
    g = torch.Generator().manual_seed(0)
    shapes = [(6, 9), (3, 5), (2, 2), (1, 3)]
    B, Q, H, D, L, P = 2, 7, 3, 4, 4, 3
    S = sum(h * w for h, w in shapes)
    value = torch.randn(B, S, H, D, generator=g, dtype=torch.float64)
    loc = torch.rand(B, Q, H, L, P, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2  # some outside
    weights = torch.rand(B, Q, H, L, P, generator=g, dtype=torch.float64)
    out = multi_scale_deformable_attention(value, shapes, loc, weights)
    ref = brute_msda(value, shapes, loc, weights)
    assert out.shape == (B, Q, H * D)
    assert torch.allclose(out, ref, atol=1e-10)
    out32 = multi_scale_deformable_attention(value.float(), shapes, loc.float(), weights.float())
    assert (out32.double() - ref).abs().max() < 1e-5  # float32 rounding only
    # a cell centre returns that cell exactly
    loc_c = torch.full_like(loc, 0.0)
    loc_c[..., 0, :, 0] = (2 + 0.5) / 9
    loc_c[..., 0, :, 1] = (1 + 0.5) / 6
    w_c = torch.zeros_like(weights)
    w_c[..., 0, 0] = 1
    out_c = multi_scale_deformable_attention(value, shapes, loc_c, w_c).view(B, Q, H, D)
    assert torch.allclose(out_c, value[:, 1 * 9 + 2][:, None].expand(B, Q, H, D))


def test_msdeformattn_init_and_normalised_offsets():
    attn = MSDeformAttn(embed_dim=16, num_heads=4, num_levels=2, num_points=3, dropout=0.0)
    b = attn.sampling_offsets.bias.view(4, 2, 3, 2)
    # head 0 points along +x with offsets 1, 2, 3 cells on every level
    assert torch.allclose(b[0, :, :, 0], torch.tensor([1.0, 2.0, 3.0]).expand(2, 3))
    assert torch.allclose(b[0, :, :, 1], torch.zeros(2, 3), atol=1e-6)
    assert attn.attention_weights.weight.abs().sum() == 0
    # with zero value_proj bias and identity projections the output is a plain average
    shapes = [(4, 8), (2, 4)]
    value = torch.randn(1, 40, 16)
    q = torch.randn(1, 5, 16)
    ref = torch.rand(1, 5, 2) * 0.5 + 0.25
    with torch.no_grad():
        attn.value_proj.weight.copy_(torch.eye(16))
        attn.output_proj.weight.copy_(torch.eye(16))
    out = attn(q, value, ref, shapes) - q
    # brute: offsets (in cells) divided by each level's (w, h)
    norm = torch.tensor([[8.0, 4.0], [4.0, 2.0]])
    loc = ref[:, :, None, None, None] + b[None, None] / norm[None, None, None, :, None]
    w = torch.full((1, 5, 4, 2, 3), 1 / 6)
    expect = brute_msda(value.view(1, 40, 4, 4), shapes, loc, w)
    assert torch.allclose(out.double(), expect, atol=1e-5)


def test_sine_encoding_layout():
    pts = torch.tensor([[0.25, 0.75]])
    e = sine_encoding(pts, num_feats=8)
    assert e.shape == (1, 16)
    # first half encodes y, sin/cos interleaved with period 2 pi at dim 0
    assert torch.allclose(e[0, 0], torch.sin(torch.tensor(0.75 * 2 * math.pi)), atol=1e-6)
    assert torch.allclose(e[0, 1], torch.cos(torch.tensor(0.75 * 2 * math.pi)), atol=1e-6)
    assert torch.allclose(e[0, 8], torch.sin(torch.tensor(0.25 * 2 * math.pi)), atol=1e-6)
    t = 10000 ** (2 / 8)
    assert torch.allclose(e[0, 10], torch.sin(torch.tensor(0.25 * 2 * math.pi / t)), atol=1e-6)


def test_simple_fpn_levels():
    fpn = SimpleFPN(32, 16)
    out = fpn(torch.randn(2, 32, 6, 10))
    assert [tuple(o.shape) for o in out] == [(2, 16, 24, 40), (2, 16, 12, 20), (2, 16, 6, 10),
                                             (2, 16, 3, 5)]
    # every level is channel-LayerNormed: zero mean / unit variance before the affine
    assert out[2].mean(1).abs().max() < 1e-4


def _small_vit(**kw):
    args = dict(embed_dim=32, depth=2, num_heads=4, patch_size=7, num_registers=4,
                pretrained_size=28)
    args.update(kw)
    return DinoVisionTransformer(**args)


def test_vit_state_dict_layout_and_round_trip(tmp_path):
    torch.manual_seed(0)
    vit = _small_vit()
    with torch.no_grad():  # non-trivial layer scales / registers
        for p in vit.parameters():
            p.add_(0.05 * torch.randn_like(p))
    keys = set(vit.state_dict())
    for k in ["cls_token", "register_tokens", "pos_embed", "mask_token", "patch_embed.proj.weight",
              "patch_embed.proj.bias", "blocks.1.norm1.weight", "blocks.1.attn.qkv.weight",
              "blocks.1.attn.proj.bias", "blocks.1.ls1.gamma", "blocks.1.norm2.bias",
              "blocks.1.mlp.fc1.weight", "blocks.1.mlp.fc2.bias", "blocks.1.ls2.gamma",
              "norm.weight", "norm.bias"]:
        assert k in keys, k
    assert vit.pos_embed.shape == (1, 1 + 16, 32)
    path = tmp_path / "dinov2.pth"
    torch.save(vit.state_dict(), path)
    other = _small_vit()
    load_dinov2_weights(other, path)
    img = torch.rand(2, 3, 21, 35)
    bb1, bb2 = DINOv2Backbone(vit), DINOv2Backbone(other)
    f1, f2 = bb1(img), bb2(img)
    assert f1.shape == (2, 32, 3, 5)
    assert torch.equal(f1, f2)
    assert torch.allclose(f1.norm(dim=1), torch.ones(2, 3, 5), atol=1e-5)
    assert not any(p.requires_grad for p in bb1.parameters())

    # missing key / wrong shape / unexpected key are errors naming the key
    sd = vit.state_dict()
    bad = {k: v for k, v in sd.items() if k != "blocks.1.ls2.gamma"}
    with pytest.raises(GausstrError, match=r"blocks\.1\.ls2\.gamma"):
        load_dinov2_weights(_small_vit(), bad)
    bad = dict(sd, **{"blocks.0.attn.qkv.weight": torch.zeros(3, 3)})
    with pytest.raises(GausstrError, match=r"blocks\.0\.attn\.qkv\.weight"):
        load_dinov2_weights(_small_vit(), bad)
    bad = dict(sd, **{"head.weight": torch.zeros(3)})
    with pytest.raises(GausstrError, match=r"head\.weight"):
        load_dinov2_weights(_small_vit(), bad)
    with pytest.raises(GausstrError, match="not found"):
        load_dinov2_weights(_small_vit(), tmp_path / "nope.pth")


def test_vit_position_embedding_interpolation():
    vit = _small_vit()
    pos = vit.interpolate_pos_encoding(4, 4)
    assert pos is vit.pos_embed  # native grid: unchanged
    p = vit.interpolate_pos_encoding(3, 6)
    assert p.shape == (1, 1 + 18, 32)
    ref = F.interpolate(vit.pos_embed[:, 1:].reshape(1, 4, 4, 32).permute(0, 3, 1, 2), size=(3, 6),
                        mode="bicubic", antialias=True)
    assert torch.allclose(p[0, 1:], ref.permute(0, 2, 3, 1).reshape(18, 32))
    assert torch.equal(p[:, 0], vit.pos_embed[:, 0])
    # ImageNet normalisation happens inside the backbone
    bb = DINOv2Backbone(vit)
    img = torch.rand(1, 3, 28, 28)
    x = (img - torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)) / \
        torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.allclose(bb(img), F.normalize(vit(x), dim=1), atol=1e-6)


def _plane_setup(B, V, H, W, seed=0):
    g = torch.Generator().manual_seed(seed)
    # original images 1.25 x the input; the augmentation resizes by 0.8 and shifts 3 px left
    K, T = random_cameras((B, V), dtype=torch.float32, generator=g, width=W * 1.25,
                          height=H * 1.25)
    A = torch.eye(4).expand(B, V, 4, 4).clone()
    A[..., 0, 0] = A[..., 1, 1] = 0.8
    A[..., 0, 3] = -3.0
    return g, K, T, A


def test_head_means_lie_on_the_depth_plane():
    """dd = 0, constant depth per view: every mean is at that z-depth in its camera; with a
    ground-plane depth map the means land on the ground plane."""
    B, V, Q, H, W = 2, 3, 64, 48, 80
    g, K, T, A = _plane_setup(B, V, H, W)
    head = GaussianHead(embed_dim=16, feature_dim=8, depth_max=51.2)
    with torch.no_grad():  # dd = 0 and no extra refinement
        head.regress_head.layers[1].weight.zero_()
        head.regress_head.layers[1].bias.zero_()
    hidden = torch.randn(B, V, Q, 16, generator=g)
    pts = torch.rand(B, V, Q, 2, generator=g) * 0.9 + 0.05
    delta = torch.zeros(B, V, Q, 3)
    d0 = torch.tensor([5.0, 12.0, 30.0])[None, :, None, None].expand(B, V, H, W)
    gs, points = head(hidden, pts, delta, d0, K, T, A, (H, W))
    assert torch.allclose(points, pts, atol=1e-6)  # zero regression: sigmoid(logit(p)) = p
    cam = transform_points(rigid_inverse(T).double(), gs.means.view(B, V, Q, 3).double())
    assert torch.allclose(cam[..., 2], d0[..., 0, :1].expand(B, V, Q).double(), atol=1e-4)
    # shapes, ranges, rotation = camera orientation
    M = V * Q
    assert gs.means.shape == (B, M, 3) and gs.covariances.shape == (B, M, 3, 3)
    assert gs.features.shape == (B, M, 8) and gs.opacities.shape == (B, M)
    assert ((gs.opacities > 0) & (gs.opacities < 1)).all()
    fx = K[..., 0, 0][..., None, None]
    unit = (d0[..., 0, :1].expand(B, V, Q)[..., None] * 7.5 / fx)
    s = gs.scales.view(B, V, Q, 3)
    assert (s >= unit * (1 - 1e-5)).all() and (s <= unit * 16 * (1 + 1e-5)).all()
    from gausstr.geometry import quat_to_rotmat
    R = quat_to_rotmat(gs.quats.view(B, V, Q, 4))
    assert torch.allclose(R, T[:, :, None, :3, :3].expand(B, V, Q, 3, 3), atol=1e-5)

    # ground plane z_ego = -1.5 under level forward-looking cameras at the origin
    T2 = torch.eye(4).expand(B, V, 4, 4).clone()
    T2[..., :3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # cam z -> ego x
    rows, cols = torch.meshgrid(torch.arange(H) + 0.5, torch.arange(W) + 0.5, indexing="ij")
    Kaug = torch.tensor([[0.8, 0, -3.0], [0, 0.8, 0], [0, 0, 1]]) @ K[0, 0, :3, :3]
    rays = torch.linalg.inv(Kaug) @ torch.stack([cols, rows, torch.ones_like(rows)]).reshape(3, -1)
    # z-depth of the ground along each pixel's ray: y_cam = 1.5
    depth = torch.where(rays[1] > 1e-3, 1.5 / rays[1].clamp(min=1e-3), torch.full_like(rays[1], 80.0))
    depth = depth.reshape(H, W).expand(B, V, H, W)
    Ks = K[:1, :1].expand(B, V, 4, 4)
    pts2 = torch.rand(B, V, Q, 2, generator=g) * 0.9 + 0.05
    pts2[..., 1] = 0.8 + 0.15 * pts2[..., 1]  # lower part of the image: the ground
    gs2, _ = head(hidden, pts2, delta, depth, Ks, T2, A, (H, W))
    z = gs2.means[..., 2]
    assert (z + 1.5).abs().max() < 0.01 * 1.5  # bilinear interpolation of 1 / ray_y: near-exact


def test_reapply_regression_moves_points_twice():
    head = GaussianHead(embed_dim=8, feature_dim=4)
    with torch.no_grad():
        head.regress_head.layers[1].weight.zero_()
        head.regress_head.layers[1].bias.copy_(torch.tensor([0.5, -0.5, 0.0]))
    K, T = random_cameras((1, 1), dtype=torch.float32, generator=torch.Generator().manual_seed(1))
    pts = torch.full((1, 1, 3, 2), 0.5)
    depth = torch.full((1, 1, 900, 1600), 10.0)
    _, p = head(torch.randn(1, 1, 3, 8), pts, torch.zeros(1, 1, 3, 3), depth, K, T, None,
                (900, 1600))
    assert torch.allclose(p[..., 0], torch.sigmoid(torch.tensor(0.5)).expand(1, 1, 3))
    head.reapply_regression = False
    _, p = head(torch.randn(1, 1, 3, 8), pts, torch.zeros(1, 1, 3, 3), depth, K, T, None,
                (900, 1600))
    assert torch.equal(p, pts)


def test_silog_matches_mmseg_formula_and_is_nan_safe():
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(3, 5, 7, generator=g, dtype=torch.float64) * 20 + 0.1
    target = torch.rand(3, 5, 7, generator=g, dtype=torch.float64) * 20
    target[0, :2] = 0  # invalid pixels
    target[2] = 0  # an empty image
    vals = []
    for i in range(3):
        m = target[i] > 0
        if not m.any():
            vals.append(torch.tensor(0.0, dtype=torch.float64))
            continue
        d = torch.log(target[i][m]) - torch.log(pred[i][m])
        vals.append(torch.sqrt((d ** 2).mean() - 0.5 * d.mean() ** 2))
    ref = torch.stack(vals).mean()
    assert torch.allclose(silog_loss(pred, target).double(), ref, atol=1e-5)
    # 51.2 rule + L1 over target != 0
    depth = target.clone()
    depth[1, 0, 0] = 60.0
    tgt = torch.where(depth < 51.2, depth, torch.full_like(depth, 1e-3))
    l1 = (pred - tgt).abs()[tgt != 0].mean()
    expect = silog_loss(pred, tgt).double() + 0.2 * l1
    assert torch.allclose(depth_loss(pred, depth).double(), expect, atol=1e-5)
    # empty masks everywhere: zero, finite gradients
    p = torch.rand(2, 4, 4, requires_grad=True)
    loss = depth_loss(p, torch.zeros(2, 4, 4)) + seg_loss(torch.randn(2, 3, 4, 4, requires_grad=True),
                                                          torch.zeros(2, 4, 4, dtype=torch.long))
    assert loss.item() == 0
    loss.backward()
    assert torch.isfinite(p.grad).all()
    # perfect prediction: sqrt at 0 must not give NaN gradients
    p = torch.full((1, 3, 3), 4.0, requires_grad=True)
    silog_loss(p, torch.full((1, 3, 3), 4.0)).backward()
    assert torch.isfinite(p.grad).all()


def test_feature_loss_and_pca():
    g = torch.Generator().manual_seed(0)
    basis_true = torch.linalg.qr(torch.randn(32, 4, generator=g, dtype=torch.float64))[0]
    coeff = torch.randn(2, 4, 5, 6, generator=g, dtype=torch.float64) * torch.tensor(
        [5.0, 3, 2, 1], dtype=torch.float64).view(1, 4, 1, 1)
    feats = torch.einsum("ck,nkhw->nchw", basis_true, coeff).float()
    v = pca_basis(feats, q=4)
    assert v.shape == (32, 4)
    assert torch.allclose(v.T.double() @ v.double(), torch.eye(4, dtype=torch.float64), atol=1e-4)
    # the 4 components span the data's subspace
    P = v.double() @ v.double().T
    assert torch.allclose(P @ basis_true, basis_true, atol=1e-4)
    x = torch.randn(2, 8, 3, 3, generator=g)
    assert torch.allclose(feature_loss(x, x), torch.tensor(0.0), atol=1e-5)
    assert torch.allclose(feature_loss(x, -x), torch.tensor(10.0), atol=1e-5)
    cos = F.cosine_similarity(x, x.flip(0), dim=1)
    assert torch.allclose(feature_loss(x, x.flip(0)), 5 * (1 - cos).mean(), atol=1e-6)
