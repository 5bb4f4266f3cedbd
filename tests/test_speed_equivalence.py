"""The fast forward is the model it replaced: each rewritten stage against the straightforward
formulation it stands for (the code before the speed work, kept here as the reference).

Float64 pins the arithmetic (the same function up to rounding, ~1e-12); float32 pins what the
user sees (every float stage within 1e-5 relative of the float64 reference, the occupancy labels
equal on >= 99.99 % of the voxels). No timing here: speed is `gausstr bench model`'s job.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

import gausstr
from gausstr.model.attention import (
    MSDeformAttn,
    inside_weight,
    msda_channel_first,
    msda_gather,
)
from gausstr.model.neck import LayerNorm2d, SimpleFPN, channel_norm, deconv2x2
from gausstr.testing import synthetic_batch

TINY = ["model.feature_dim=32", "model.neck_channels=16", "model.embed_dim=16",
        "model.num_heads=4", "model.ffn_dim=32", "model.pca_dim=8", "model.num_queries=24",
        "data.image_size=[32,64]", "model.patch_size=8"]


pytestmark = pytest.mark.usefixtures("single_thread")


# ----------------------------------------------------------------- the reference formulation


def ref_layernorm2d(x, norm: LayerNorm2d):
    u = x.mean(1, keepdim=True)
    s = (x - u).pow(2).mean(1, keepdim=True)
    x = (x - u) / (s + norm.eps).sqrt()
    return norm.weight[:, None, None] * x + norm.bias[:, None, None]


def ref_neck(fpn: SimpleFPN, x):
    """The neck as convolutions on channel-first maps with the hand-written LayerNorm2d."""
    up4, up2 = fpn.scale_convs[0], fpn.scale_convs[1]
    y = F.conv_transpose2d(x, up4[0].weight, up4[0].bias, stride=2)
    y = F.gelu(ref_layernorm2d(y, up4[1]))
    y = F.conv_transpose2d(y, up4[3].weight, up4[3].bias, stride=2)
    scaled = [y, F.conv_transpose2d(x, up2.weight, up2.bias, stride=2), x, F.max_pool2d(x, 2, 2)]
    out = []
    for s, lat, fp in zip(scaled, fpn.lateral_convs, fpn.fpn_convs):
        s = ref_layernorm2d(F.conv2d(s, lat.conv.weight), lat.norm_layer)
        out.append(ref_layernorm2d(F.conv2d(s, fp.conv.weight, padding=1), fp.norm_layer))
    return out


def ref_msda(value, shapes, loc, weights):
    """Value ``[B, S, H, D]`` split per level and transposed to ``[B*H, D, h, w]``."""
    B, S, H, D = value.shape
    _, Q, _, L, P, _ = loc.shape
    values = value.split([h * w for h, w in shapes], dim=1)
    grids = 2 * loc - 1
    sampled = []
    for lvl, (h, w) in enumerate(shapes):
        v = values[lvl].flatten(2).transpose(1, 2).reshape(B * H, D, h, w)
        g = grids[:, :, :, lvl].transpose(1, 2).flatten(0, 1)
        sampled.append(F.grid_sample(v, g, mode="bilinear", padding_mode="zeros",
                                     align_corners=False))
    wts = weights.transpose(1, 2).reshape(B * H, 1, Q, L * P)
    out = (torch.stack(sampled, dim=-2).flatten(-2) * wts).sum(-1)
    return out.view(B, H * D, Q).transpose(1, 2)


def ref_msdeformattn(attn: MSDeformAttn, query, value, reference_points, shapes, query_pos=None):
    if isinstance(value, (list, tuple)):  # the model hands over the levels
        value = torch.cat(list(value), dim=1)
    identity = query
    if query_pos is not None:
        query = query + query_pos
    B, Q, _ = query.shape
    H, L, P = attn.num_heads, attn.num_levels, attn.num_points
    v = attn.value_proj(value).view(B, value.shape[1], H, -1)
    offsets = attn.sampling_offsets(query).view(B, Q, H, L, P, 2)
    weights = attn.attention_weights(query).view(B, Q, H, L * P).softmax(-1).view(B, Q, H, L, P)
    norm = torch.tensor([[w, h] for h, w in shapes], dtype=offsets.dtype)
    loc = reference_points[:, :, None, None, None, :] + offsets / norm[None, None, None, :, None]
    return identity + attn.dropout(attn.output_proj(ref_msda(v, shapes, loc, weights)))


class _Reference:
    """Swap the neck's and the deformable attention's forward for the reference ones."""

    def __init__(self, monkeypatch):
        self.mp = monkeypatch

    def __enter__(self):
        self.mp.setattr(SimpleFPN, "forward", ref_neck)
        self.mp.setattr(MSDeformAttn, "forward", ref_msdeformattn)
        return self

    def __exit__(self, *exc):
        self.mp.undo()


def _rel(a, b):
    a, b = a.detach().double(), b.detach().double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def _randomise_norms(module, seed=0):
    """Non-trivial norm affines (the init's ones / zeros would hide a transposed weight)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in module.modules():
            if isinstance(m, (LayerNorm2d, torch.nn.LayerNorm)):
                m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=g))
                m.bias.copy_(torch.randn(m.bias.shape, generator=g) * 0.1)


# ----------------------------------------------------------------- the pieces


def test_channels_last_pieces_are_the_convolutions_they_replace():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 12, 5, 7, generator=g, dtype=torch.float64)
    wt = torch.randn(12, 6, 2, 2, generator=g, dtype=torch.float64)
    bt = torch.randn(6, generator=g, dtype=torch.float64)
    nw, nb = torch.rand(12, generator=g, dtype=torch.float64), torch.randn(12, generator=g,
                                                                           dtype=torch.float64)
    up = deconv2x2(x, wt, bt)
    assert up.shape == (2, 6, 10, 14)
    assert torch.allclose(up, F.conv_transpose2d(x, wt, bt, stride=2), rtol=0, atol=1e-12)
    w2 = torch.randn(5, 6, 1, 1, generator=g, dtype=torch.float64)  # merged 1 x 1 after it
    assert torch.allclose(deconv2x2(x, wt, bt, then=w2),
                          F.conv2d(F.conv_transpose2d(x, wt, bt, stride=2), w2), rtol=0, atol=1e-12)
    norm = LayerNorm2d(12, 1e-5).double()
    with torch.no_grad():
        norm.weight.copy_(nw)
        norm.bias.copy_(nb)
    ref = ref_layernorm2d(x, norm)
    for inp in (x, x.contiguous(memory_format=torch.channels_last)):
        out = channel_norm(inp, nw, nb, 1e-5)
        assert torch.allclose(out, ref, rtol=0, atol=1e-12)
        assert out.is_contiguous(memory_format=torch.channels_last)
        assert torch.allclose(norm(inp), ref, rtol=0, atol=1e-12)


def test_neck_matches_the_convolution_reference_and_its_gradients():
    torch.manual_seed(0)
    fpn = SimpleFPN(32, 16).double()
    _randomise_norms(fpn)
    x = torch.randn(2, 32, 6, 10, dtype=torch.float64, requires_grad=True)
    out = fpn(x)
    ref = ref_neck(fpn, x)
    for o, r in zip(out, ref):
        assert o.shape == r.shape
        assert o.is_contiguous(memory_format=torch.channels_last)
        assert _rel(o, r) < 1e-12
    # gradients to the input and every parameter
    cot = [torch.randn_like(r) for r in ref]
    params = [x] + list(fpn.parameters())
    g_new = torch.autograd.grad(sum((o * c).sum() for o, c in zip(out, cot)), params)
    g_ref = torch.autograd.grad(sum((r * c).sum() for r, c in zip(ref, cot)), params)
    for a, b in zip(g_new, g_ref):
        assert _rel(a, b) < 1e-10
    # float32 stays within 1e-5 of the float64 reference
    fpn32 = SimpleFPN(32, 16)
    fpn32.load_state_dict({k: v.float() for k, v in fpn.state_dict().items()})
    with torch.no_grad():
        for o, r in zip(fpn32(x.detach().float()), ref):
            assert _rel(o, r) < 1e-5


@pytest.mark.parametrize("views", [5, 6])
def test_neck_without_autograd_runs_in_groups_of_views_equal_to_the_reference(views, monkeypatch):
    # SimpleFPN.inference_group: under no_grad the views go through in groups (an odd count
    # leaves a short last group); the levels equal the float64 reference, and every group
    # size gives the same maps as one pass
    torch.manual_seed(1)
    fpn = SimpleFPN(32, 16).double()
    _randomise_norms(fpn)
    x = torch.randn(views, 32, 6, 10, dtype=torch.float64)
    ref = ref_neck(fpn, x)
    calls = []
    levels = fpn._levels
    monkeypatch.setattr(fpn, "_levels", lambda t, m: calls.append(t.shape[0]) or levels(t, m))
    with torch.no_grad():
        out = fpn(x)
        assert calls == [2] * (views // 2) + [views % 2] * (views % 2)
        for o, r in zip(out, ref):
            assert o.shape == r.shape and o.is_contiguous(memory_format=torch.channels_last)
            assert _rel(o, r) < 1e-12
        for k in (0, 1, 4, views):
            monkeypatch.setattr(SimpleFPN, "inference_group", k)
            for o, r in zip(fpn(x), out):
                assert _rel(o, r) < 1e-14
    calls.clear()
    monkeypatch.setattr(SimpleFPN, "inference_group", 2)
    fpn(x.requires_grad_())  # with autograd: one pass
    assert calls == [views]


@pytest.mark.parametrize("sampling", ["project", "gather"])
def test_channel_first_deformable_attention_matches_the_reference(sampling, monkeypatch):
    # both paths of MSDeformAttn: project the value then sample (msda_channel_first), or
    # sample the raw value then project per head (msda_gather)
    monkeypatch.setattr(MSDeformAttn, "sampling", sampling)
    torch.manual_seed(0)
    shapes = [(6, 9), (3, 5), (2, 2), (1, 3)]
    attn = MSDeformAttn(embed_dim=16, num_heads=4, num_levels=4, num_points=3,
                        value_dim=12, dropout=0.0).double()
    with torch.no_grad():  # non-trivial offsets / weights (the init zeroes their weights)
        attn.sampling_offsets.weight.normal_(0, 0.3)
        attn.attention_weights.weight.normal_(0, 0.3)
        attn.value_proj.bias.normal_(0, 0.3)
    S = sum(h * w for h, w in shapes)
    q = torch.randn(2, 7, 16, dtype=torch.float64, requires_grad=True)
    pos = torch.randn(2, 7, 16, dtype=torch.float64)
    v = torch.randn(2, S, 12, dtype=torch.float64, requires_grad=True)
    ref_pts = torch.rand(2, 7, 2, dtype=torch.float64) * 1.2 - 0.1  # some samples off the map
    out = attn(q, v, ref_pts, shapes, query_pos=pos)
    ref = ref_msdeformattn(attn, q, v, ref_pts, shapes, query_pos=pos)
    assert _rel(out, ref) < 1e-12
    params = [q, v] + list(attn.parameters())
    cot = torch.randn_like(ref)
    for a, b in zip(torch.autograd.grad((out * cot).sum(), params),
                    torch.autograd.grad((ref * cot).sum(), params)):
        assert _rel(a, b) < 1e-10
    # the core on a strided channel-first view (a column slice of a wider projection)
    vv = torch.randn(2, 4 * 5, S + 3, dtype=torch.float64)[:, :, 2:S + 2]
    loc = torch.rand(2, 7, 4, 4, 3, 2, dtype=torch.float64)
    w = torch.rand(2, 7, 4, 4, 3, dtype=torch.float64)
    core = msda_channel_first(vv.view(2, 4, 5, S).flatten(0, 1), shapes, loc, w)
    assert not vv.is_contiguous()
    expect = ref_msda(vv.view(2, 4, 5, S).permute(0, 3, 1, 2), shapes, loc, w)
    assert _rel(core, expect) < 1e-12


@pytest.mark.parametrize("sampling", ["project", "gather"])
def test_decoder_matches_the_reference_and_its_gradients(sampling, monkeypatch):
    from gausstr.model.decoder import GaussTRDecoder

    monkeypatch.setattr(MSDeformAttn, "sampling", sampling)
    torch.manual_seed(0)
    shapes = [(8, 12), (4, 6), (2, 3), (1, 1)]
    S = sum(h * w for h, w in shapes)
    dec = GaussTRDecoder(num_layers=2, embed_dim=16, num_heads=4, num_points=3, ffn_dim=32,
                         dropout=0.0, value_dim=12).double()
    _randomise_norms(dec)
    with torch.no_grad():
        for m in dec.modules():
            if isinstance(m, MSDeformAttn):
                m.sampling_offsets.weight.normal_(0, 0.3)
                m.attention_weights.weight.normal_(0, 0.3)
    regs = torch.nn.ModuleList(torch.nn.Linear(16, 3) for _ in range(2)).double()
    q = torch.randn(3, 10, 16, dtype=torch.float64, requires_grad=True)
    v = torch.randn(3, S, 12, dtype=torch.float64, requires_grad=True)
    pts = torch.rand(3, 10, 2, dtype=torch.float64)

    def run():
        hidden, refined, deltas = dec(q, v, pts, shapes, regs, num_views=3)
        loss = sum((h * (i + 1)).sum() for i, h in enumerate(hidden)) + \
            sum(d.pow(2).sum() for d in deltas)
        params = [q, v] + list(dec.parameters()) + list(regs.parameters())
        return hidden + refined, torch.autograd.grad(loss, params)

    out, grads = run()
    with _Reference(monkeypatch):
        out_ref, grads_ref = run()
    for a, b in zip(out, out_ref):
        assert _rel(a, b) < 1e-12
    for a, b in zip(grads, grads_ref):
        assert _rel(a, b) < 1e-10


def test_inside_weight_is_grid_sample_of_ones():
    g = torch.Generator().manual_seed(1)
    shapes = [(5, 7), (2, 3)]
    loc = torch.rand(4, 2, 6, 2, generator=g, dtype=torch.float64) * 1.6 - 0.3  # [N, L, P, 2]
    got = inside_weight(loc, shapes)  # [N, L, P]
    for lvl, (h, w) in enumerate(shapes):
        ones = torch.ones(4, 1, h, w, dtype=torch.float64)
        ref = F.grid_sample(ones, 2 * loc[:, lvl, None] - 1, align_corners=False)[:, 0, 0]
        assert torch.allclose(got[:, lvl], ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("as_levels", [True, False])
def test_msda_gather_is_the_sampling_of_the_raw_value(as_levels):
    # msda_gather (one gather-sum per level, or one over the concatenated value) against the
    # grid_sample reference with one "head" per channel block: points inside, across the
    # edges, far outside (large offsets clamp to the map and get weight 0), on exact cell
    # centres and edges; values and gradients (locations, weights, value) in float64
    g = torch.Generator().manual_seed(2)
    shapes = [(6, 9), (3, 5), (2, 2), (1, 3)]
    B, Q, H, L, P, C = 2, 5, 3, 4, 3, 7
    S = sum(h * w for h, w in shapes)
    loc = torch.rand(B, Q, H, L, P, 2, generator=g, dtype=torch.float64) * 1.4 - 0.2
    loc[0, 0, 0, :, 0] = torch.tensor([-1e6, 1e6], dtype=torch.float64)  # far off the map
    loc[0, 1, 0, 0, 0] = torch.tensor([0.5 / 9, 0.5 / 6], dtype=torch.float64)  # a cell centre
    loc[0, 1, 0, 0, 1] = torch.tensor([0.0, 1.0], dtype=torch.float64)  # the map's corner
    loc[1, 2, 1, 1, 2] = torch.tensor([1.0 + 0.5 / 5, 0.5], dtype=torch.float64)  # half off
    loc.requires_grad_(True)
    wts = torch.rand(B, Q, H, L, P, generator=g, dtype=torch.float64, requires_grad=True)
    value = torch.randn(B, S, C, generator=g, dtype=torch.float64, requires_grad=True)
    v_in = list(value.split([h * w for h, w in shapes], dim=1)) if as_levels else value
    out = msda_gather(v_in, shapes, loc, wts)  # [B, Q, H, C]
    # the reference samples every channel for every head: value [B, S, H, C] (heads repeated)
    ref = ref_msda(value[:, :, None].expand(B, S, H, C), shapes, loc, wts).view(B, Q, H, C)
    assert _rel(out, ref) < 1e-12
    cot = torch.randn(B, Q, H, C, generator=g, dtype=torch.float64)
    grads = torch.autograd.grad((out * cot).sum(), [loc, wts, value])
    grads_ref = torch.autograd.grad((ref * cot).sum(), [loc, wts, value])
    # on an exact cell centre the bilinear sample has a kink: either one-sided derivative is
    # right (the reference's normalisation rounds to the other side), so that one is left out
    for a in (grads[0], grads_ref[0]):
        a[0, 1, 0, 0, 0] = 0
    for a, b in zip(grads, grads_ref):
        assert _rel(a, b) < 1e-10


def test_msda_gather_treats_non_finite_points_as_off_the_map():
    # a NaN / infinite location samples nothing (as a point far off the map), never a bad row
    g = torch.Generator().manual_seed(3)
    shapes = [(3, 4), (1, 2)]
    value = [torch.randn(2, 12, 5, generator=g), torch.randn(2, 2, 5, generator=g)]
    loc = torch.rand(2, 3, 2, 2, 2, 2, generator=g)
    wts = torch.rand(2, 3, 2, 2, 2, generator=g)
    bad, far = loc.clone(), loc.clone()
    bad[0, 0, 0, 0, 0, 0], bad[1, 1, 1, 1, 1] = float("nan"), float("inf")
    far[0, 0, 0, 0, 0], far[1, 1, 1, 1, 1] = 5.0, 5.0
    assert torch.equal(msda_gather(value, shapes, bad, wts), msda_gather(value, shapes, far, wts))


def test_ffn_in_place_is_the_plain_ffn():
    from gausstr.model.decoder import FFN

    torch.manual_seed(0)
    ffn = FFN(8, 16).double()
    x = torch.randn(3, 4, 8, dtype=torch.float64, requires_grad=True)
    lin0, lin1 = ffn.layers[0][0], ffn.layers[1]
    ref = x + lin1(torch.relu(lin0(x)))
    out = ffn(x)
    assert torch.equal(out, ref)
    params = [x] + list(ffn.parameters())
    for a, b in zip(torch.autograd.grad(out.sum(), params), torch.autograd.grad(ref.sum(), params)):
        assert torch.equal(a, b)


# ----------------------------------------------------------------- the whole model


def _model_and_batch(extra=()):
    """``(cfg, model, criterion, inference, batch, ref_points)`` of the tiny demo network."""
    cfg = gausstr.load_config("demo", TINY + list(extra))
    torch.manual_seed(0)
    model, criterion, inference = gausstr.build(cfg)
    model.eval()
    _randomise_norms(model)
    batch = synthetic_batch(cfg, batch_size=1, num_views=3, seed=3)
    g = torch.Generator().manual_seed(5)
    ref = torch.rand(1, 3, cfg.model.num_queries, 2, generator=g)
    return cfg, model, criterion, inference, batch, ref


def _gaussian_fields(g):
    return {k: getattr(g, k) for k in ("means", "scales", "covariances", "opacities",
                                       "features")}


@pytest.mark.parametrize("sampling", ["auto", "gather"])
def test_predict_equals_the_reference_forward(sampling, monkeypatch):
    """float32, as the model runs: the Gaussians within 1e-5 (relative to each field's
    largest value; ~1e-6 measured), the labels on >= 99.99 % of the voxels."""
    from gausstr.vocab import Vocabulary

    monkeypatch.setattr(MSDeformAttn, "sampling", sampling)
    cfg, model, _, inference, batch, ref = _model_and_batch()
    protos = torch.randn(len(Vocabulary.default().prompts), cfg.model.feature_dim,
                         generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        fast = inference.predict(model, batch, protos, ref_points=ref)
        with _Reference(monkeypatch):
            slow = inference.predict(model, batch, protos, ref_points=ref)
    for name, t in _gaussian_fields(fast.gaussians).items():
        assert _rel(t, _gaussian_fields(slow.gaussians)[name]) < 1e-5, name
    assert (fast.semantics == slow.semantics).double().mean() >= 0.9999
    # the voxelised density amplifies the Gaussians' float32 rounding ~150x (1e-7 relative
    # noise on means / covariances / opacities moves it by ~1.6e-5 here): 1e-4 apart is that
    assert _rel(fast.density, slow.density) < 5e-4


def test_inference_computes_only_the_last_layers_heads():
    cfg, model, _, _, batch, ref = _model_and_batch()
    calls = []
    for i, h in enumerate(model.gauss_heads):
        h.register_forward_hook(lambda m, a, o, i=i: calls.append(i))
    with torch.no_grad():
        every = model.gaussians(batch, ref)
        calls.clear()
        last = model.gaussians(batch, ref, last_only=True)
    assert calls == [cfg.model.num_layers - 1] and len(last) == 1
    for name, t in _gaussian_fields(last[0]).items():
        assert torch.equal(t, _gaussian_fields(every[-1])[name]), name


@pytest.mark.parametrize("sampling", ["auto", "gather"])
def test_training_losses_and_gradients_equal_the_reference_forward(sampling, monkeypatch):
    monkeypatch.setattr(MSDeformAttn, "sampling", sampling)
    cfg, model, criterion, _, batch, ref = _model_and_batch(["model.seg_classes=0"])
    model.train()

    def grads():
        torch.manual_seed(11)  # the same PCA bases in both runs
        model.zero_grad(set_to_none=True)
        losses = criterion(model(batch, ref_points=ref), batch)
        sum(losses.values()).backward()
        return {k: float(v.detach()) for k, v in losses.items()}, \
            {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    loss_fast, g_fast = grads()
    with _Reference(monkeypatch):
        loss_ref, g_ref = grads()
    assert loss_fast.keys() == loss_ref.keys()
    for k in loss_ref:
        assert abs(loss_fast[k] - loss_ref[k]) <= 1e-5 * max(1.0, abs(loss_ref[k])), k
    assert g_fast.keys() == g_ref.keys()
    for n in g_ref:
        assert _rel(g_fast[n], g_ref[n]) < 1e-4, n


# ----------------------------------------------------------------- chunked losses


@pytest.mark.parametrize("chunk", [37, 1 << 16])
def test_chunked_pixel_losses_equal_the_plain_ones(chunk):
    from gausstr.model import losses as L
    from gausstr.model.decoder import MLP

    g = torch.Generator().manual_seed(0)
    rendered = torch.randn(3, 6, 8, 12, generator=g, dtype=torch.float64)
    rendered[0, :, :2] = 0  # pixels nothing renders to (the cosine's eps branch)
    rendered = rendered.contiguous(memory_format=torch.channels_last).requires_grad_(True)
    target = torch.randn(3, 6, 2, 3, generator=g, dtype=torch.float64)
    labels = torch.randint(0, 5, (3, 8, 12), generator=g)
    head = MLP(6, 24, 5).double()
    params = [rendered] + list(head.parameters())

    def run(feat_fn, seg_fn):
        loss_f, loss_s = feat_fn(), seg_fn()
        return (loss_f, loss_s), torch.autograd.grad(loss_f + 0.7 * loss_s, params)

    fused = lambda: L.pixel_losses(rendered, target, 5.0, seg_head=head, labels=labels,  # noqa: E731
                                   chunk_pixels=chunk)
    new = run(lambda: fused()[0], lambda: fused()[1])
    ref = run(lambda: L.feature_loss(rendered, L.upsample_features(target, (8, 12)), 5.0),
              lambda: L.seg_loss(head(rendered.movedim(1, -1)).movedim(-1, 1), labels))
    # both forms compute the cosine and the cross-entropy in float32 (the losses cast): the
    # sums in another order move the values by an ulp; the per-pixel gradients are the same ops
    for a, b in zip(new[0], ref[0]):
        assert abs(float(a.detach()) - float(b.detach())) < 1e-6 * float(b.detach())
    for a, b in zip(new[1], ref[1]):
        assert _rel(a, b) < 1e-6
    # without a segmentation head: the feature loss alone, its gradient only to the render
    f, s = L.pixel_losses(rendered, target, 5.0, chunk_pixels=chunk)
    assert s is None
    (gr,) = torch.autograd.grad(f, [rendered])
    (gref,) = torch.autograd.grad(L.feature_loss(rendered, L.upsample_features(target, (8, 12))),
                                  [rendered])
    assert _rel(gr, gref) < 1e-6


def test_recomputed_render_and_losses_give_the_same_gradients(monkeypatch):
    """Each layer's render + losses recomputed in the backward (as for full-resolution
    renders) against the plain graph, segmentation head included."""
    from gausstr.model import losses as L

    cfg, model, criterion, _, batch, ref = _model_and_batch(["model.seg_classes=3"])
    model.train()
    g = torch.Generator().manual_seed(2)
    batch.seg = torch.randint(0, 3, (1, 3, *batch.image_size), generator=g)

    def grads():
        torch.manual_seed(11)
        model.zero_grad(set_to_none=True)
        losses = criterion(model(batch, ref_points=ref), batch)
        sum(losses.values()).backward()
        return {k: float(v.detach()) for k, v in losses.items()}, \
            {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    loss_plain, g_plain = grads()
    monkeypatch.setattr(L, "RECOMPUTE_RENDER_BYTES", 0)
    loss_re, g_re = grads()
    assert loss_re.keys() == loss_plain.keys() and "seg_0" in loss_re
    for k in loss_plain:
        assert abs(loss_re[k] - loss_plain[k]) <= 1e-6 * max(1.0, abs(loss_plain[k])), k
    assert g_re.keys() == g_plain.keys()
    assert any(n.startswith("gauss_heads.0.segment_head") for n in g_re)
    for n in g_plain:
        assert _rel(g_re[n], g_plain[n]) < 1e-6, n


# ----------------------------------------------------------------- bench helpers (no timing)


def test_bench_counts_flops_per_stage_and_clocks_stages():
    from gausstr.bench.model import StageClock, count_flops
    from gausstr.vocab import Vocabulary

    cfg, model, criterion, inference, batch, ref = _model_and_batch()
    protos = torch.randn(len(Vocabulary.default().prompts), cfg.model.feature_dim)
    total, stages = count_flops(model, lambda: inference.predict(model, batch, protos,
                                                                 ref_points=ref))
    assert total > 0 and sum(stages.values()) == total
    # the neck's 3 x 3 convolutions alone: 2 * h * w * C * C * 9 per view and level
    levels = model.neck(batch.features.flatten(0, 1))
    c = cfg.model.neck_channels
    conv3 = sum(2 * 3 * x.shape[-2] * x.shape[-1] * c * c * 9 for x in levels)
    assert stages["neck"] > conv3 and stages["decoder"] > 0 and stages["heads"] > 0
    assert all(p.requires_grad for p in model.parameters())  # restored after counting
    with StageClock(model, rss=True, criterion=criterion) as clock:
        assert "render" in criterion.__dict__  # the criterion's renders are timed
        inference.predict(model, batch, protos, ref_points=ref)
    s = clock.summary()
    assert {"neck", "decoder", "heads", "voxelize_vocab"} <= set(s)
    assert abs(sum(clock.seconds.values()) - clock.total) < 1e-3
    assert "render" not in criterion.__dict__  # the instance wrapper is gone


def test_bench_counts_the_cpu_attention_kernel():
    # q k^T and the weighted sum of v, 2 flops per multiply-add: 2 * B * H * Nq * Nk * (D + Dv)
    from gausstr.bench.model import count_flops

    class Attn(torch.nn.Module):
        neck = decoder = torch.nn.Identity()
        gauss_heads = [torch.nn.Identity()]

        def forward(self, q, k, v):
            return F.scaled_dot_product_attention(q, k, v)

    q, k, v = torch.randn(2, 3, 50, 8), torch.randn(2, 3, 40, 8), torch.randn(2, 3, 40, 8)
    total, _ = count_flops(Attn(), lambda: Attn()(q, k, v))
    assert total == 2 * 2 * 3 * 50 * 40 * (8 + 8)


def test_thread_defaults_fill_only_what_is_unset():
    import subprocess
    import sys

    from gausstr.threads import ENV_DEFAULTS, apply_env_defaults

    env = {"OMP_WAIT_POLICY": "ACTIVE"}
    applied = apply_env_defaults(env)
    assert env["OMP_WAIT_POLICY"] == "ACTIVE" and "OMP_WAIT_POLICY" not in applied
    assert all(env[k] == v for k, v in applied.items()) and set(applied) | {"OMP_WAIT_POLICY"} \
        == set(ENV_DEFAULTS)
    # importing the module (and the bench package) does not load torch
    code = "import sys, gausstr.threads, gausstr.bench; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_the_cli_sets_the_thread_defaults_before_torch_loads():
    import os
    import subprocess
    import sys

    # a fresh interpreter without the variables: the entry point fills them in before any
    # subcommand imports torch; a user's own value stays
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "KMP_BLOCKTIME",
                                                            "THP_MEM_ALLOC_ENABLE")}
    env["KMP_BLOCKTIME"] = "7"
    code = ("import os, sys; from gausstr.cli import main; main(['--version']); "
            "print(os.environ.get('OMP_WAIT_POLICY'), os.environ.get('KMP_BLOCKTIME'), "
            "os.environ.get('THP_MEM_ALLOC_ENABLE'), 'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, env=env)
    assert out.stdout.split()[-4:] == ["PASSIVE", "7", "1", "False"]


def test_the_cli_takes_every_bench_option():
    from gausstr.cli import build_parser

    a = build_parser().parse_args(["bench", "model", "--preset", "gausstr_featup", "--preset",
                                   "gausstr_talk2dino", "--no-vit", "--train", "--threads", "2",
                                   "--reps", "2", "--compete", "1", "--switches", "--out",
                                   "x.json"])
    assert (a.what, a.preset, a.no_vit, a.train, a.threads, a.reps, a.compete, a.switches,
            a.out) == ("model", ["gausstr_featup", "gausstr_talk2dino"], True, True, 2, 2, 1,
                       True, "x.json")


def test_switch_bench_neighbours_are_the_key_frame_moved_and_feed_temporal_rendering():
    from gausstr.bench.model import SWITCHES
    from gausstr.testing import synthetic_batch, with_static_neighbours

    tiny = ["model.feature_dim=32", "model.neck_channels=16", "model.embed_dim=16",
            "model.num_heads=4", "model.ffn_dim=32", "model.pca_dim=8", "model.num_queries=8",
            "model.num_layers=1", "data.image_size=[32,64]", "model.patch_size=8",
            "vocab.vol_range=[-8,-8,-1,8,8,2.2]"]
    cfg = gausstr.load_config("demo", tiny + SWITCHES["both"])
    batch = with_static_neighbours(synthetic_batch(cfg, num_views=2), offsets=(-1.0, 2.0))
    adj = batch.meta[0]["adjacent"]
    assert adj["valid"].tolist() == [True, True] and adj["depth"].shape == (2, 2, 32, 64)
    moved = adj["cam2key"][:, :, :3, 3] - batch.cam2ego[0][None, :, :3, 3]  # [T, V, 3]
    assert torch.allclose(moved, torch.tensor([[-1.0, 0, 0], [2.0, 0, 0]])[:, None].expand(
        2, 2, 3))
    assert torch.equal(adj["cam2key"][:, :, :3, :3], batch.cam2ego[0][None, :, :3, :3].expand(
        2, -1, -1, -1))
    torch.manual_seed(0)
    model, criterion, _ = gausstr.build(cfg)
    losses = criterion(model(batch), batch)
    assert {"lift_occ_0", "tfeat_0", "tdepth_0"} <= set(losses)
    assert all(torch.isfinite(v) for v in losses.values())


def test_closed_form_cosine_gradient_equals_autograd_float64():
    """The pixel losses' backward takes the cosine term's gradient in closed form: against
    autograd of ``F.cosine_similarity`` (its per-vector eps clamps), zero and tiny vectors
    included."""
    import torch.nn.functional as F

    from gausstr.model.losses import _cosine_grad

    g = torch.Generator().manual_seed(3)
    r = torch.randn(400, 7, generator=g, dtype=torch.float64)
    t = torch.randn(400, 7, generator=g, dtype=torch.float64)
    r[0], r[1], t[2], t[3] = 0.0, 3e-9, 0.0, 2e-9  # |r| or |t| under eps = 1e-8
    r[4] = 2e-8 * t[4] / t[4].norm()  # just above eps, parallel to t
    r.requires_grad_(True)
    scale = torch.tensor(0.37, dtype=torch.float64)
    (ref,) = torch.autograd.grad((scale * (1 - F.cosine_similarity(r, t, dim=1, eps=1e-8))).sum(),
                                 [r])
    got = _cosine_grad(r.detach(), t, 1e-8, scale)
    assert got.dtype == torch.float64
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-9 * float(ref.abs().max()))
