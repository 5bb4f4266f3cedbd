"""Self-supervised losses of GaussTR, as the authors train it: PCA-reduced cosine feature loss,
mmseg SILog + L1 depth loss, optional auxiliary segmentation cross-entropy. Every loss is
NaN-safe: an empty valid mask contributes 0.

:func:`pixel_losses` is the model's form of the feature and segmentation losses for
full-resolution renders: the values and gradients of :func:`feature_loss` on the upsampled
target and :func:`seg_loss` on the segmentation head's logits, computed view by view in chunks of
pixels, the backward recomputing each chunk and writing its gradient into one buffer. Neither
the full-resolution targets nor the head's 4x-wide hidden layer over every pixel of every view
is ever held (FeatUp at 432 x 768: ~1 GB and ~4 GB per decoder layer), and no per-chunk slice
of the render gets a full-size gradient of its own."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["alpha_loss", "expected_depth", "pca_basis", "project_features", "upsample_features",
           "feature_loss", "pixel_losses", "recompute_in_backward", "depth_target", "silog_loss", "l1_loss", "depth_loss", "seg_loss"]

# pixels per chunk of pixel_losses (the segmentation head's hidden layer of a chunk: 65536 x
# 4 x 128 float32 = 128 MiB)
CHUNK_PIXELS = 1 << 16
# a decoder layer's render + losses are recomputed in the backward (recompute_in_backward)
# when the render's output is larger than this
RECOMPUTE_RENDER_BYTES = 256 << 20


def pca_basis(features: Tensor, q: int = 128, niter: int = 4) -> Tensor:
    """Principal directions of the target features of a whole batch.

    Args:
        features: ``[N, C, h, w]`` VFM patch features (every patch of every view is a sample).
        q: number of components (clipped to ``min(C, N*h*w)``).
        niter: subspace iterations of ``torch.pca_lowrank`` (which centres the data).
    Returns:
        ``[C, q]`` orthonormal columns, in ``features``' dtype (computed in float64). With
        fewer than ``q`` samples or channels the missing columns are zero (the projected width
        stays ``q``; zero channels do not change cosines).
    """
    C = features.shape[1]
    x = features.detach().transpose(0, 1).reshape(C, -1).T.double()
    k = min(q, C, x.shape[0])
    _, _, v = torch.pca_lowrank(x, q=k, niter=niter)
    if k < q:
        v = torch.cat([v, v.new_zeros(C, q - k)], dim=1)
    return v.to(features.dtype)


def project_features(x: Tensor, basis: Tensor | None, dim: int = -1) -> Tensor:
    """Project features on ``basis [C, q]`` along ``dim`` *without centring*; None: identity."""
    if basis is None:
        return x
    x = x.movedim(dim, -1)
    return (x @ basis.to(x.dtype)).movedim(-1, dim)


def upsample_features(features: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Bilinear upsampling ``[N, C, h, w] -> [N, C, H, W]`` (``align_corners=False``; with
    ``H = h * p`` this is upsampling by the patch size ``p``)."""
    return F.interpolate(features, size=tuple(image_size), mode="bilinear", align_corners=False)


def feature_loss(rendered: Tensor, target: Tensor, weight: float = 5.0, eps: float = 1e-8) -> Tensor:
    """``weight * mean over pixels of (1 - cos(rendered, target))``.

    Args:
        rendered, target: ``[N, C, H, W]`` (channels compared per pixel).
    Returns:
        scalar.
    """
    cos = F.cosine_similarity(rendered.float(), target.float(), dim=1, eps=eps)
    return weight * (1 - cos).mean()


def _cosine_terms(r: Tensor, t: Tensor, eps: float) -> Tensor:
    """``1 - cos`` per row of ``r, t [P, C]`` (:func:`feature_loss`'s per-pixel term)."""
    return 1 - F.cosine_similarity(r.float(), t.float(), dim=1, eps=eps)


def _cosine_grad(r: Tensor, t: Tensor, eps: float, scale) -> Tensor:
    """``d/dr sum_p scale * (1 - cos(r_p, t_p))`` for ``r, t [P, C]`` (``scale``: a scalar
    tensor) in closed form, as autograd differentiates ``F.cosine_similarity``: there
    ``cos = (r / c_r) . (t / c_t)`` with ``c = max(|x|, eps)``, the clamp applied without
    gradient, so the norm's own gradient ``r / |r|`` still flows where it is clamped:
    ``-scale (t - (r.t / (c_r |r|)) r) / (c_r c_t)`` (the second term 0 where ``r = 0``)."""
    dt = torch.promote_types(r.dtype, torch.float32)  # float32 at least, as the values
    r32, t32 = r.to(dt), t.to(dt)
    n_r = r32.norm(dim=1, keepdim=True)
    c_t = t32.norm(dim=1, keepdim=True).clamp_min_(eps)
    c_r = n_r.clamp_min(eps)
    inv = (c_r * c_t).reciprocal_()  # 1 / (c_r c_t)
    k = torch.where(n_r > 0, (r32 * t32).sum(1, keepdim=True) / (c_r * n_r), 0.0)
    g = torch.addcmul(t32, r32, k, value=-1.0).mul_(inv)
    return g.mul_(-scale).to(r.dtype)


def _ce_terms(head, x: Tensor, labels: Tensor, ignore_index: int) -> Tensor:
    """Masked cross-entropy per row of ``head(x)`` (:func:`seg_loss`'s per-pixel term)."""
    valid = labels != ignore_index
    ce = F.cross_entropy(head(x).float(), torch.where(valid, labels, 0), reduction="none")
    return ce * valid


class _PixelLosses(torch.autograd.Function):
    """(feature loss, segmentation loss) of a render, chunk by chunk; see :func:`pixel_losses`."""

    @staticmethod
    def forward(ctx, rendered, target, labels, weight, eps, ignore_index, chunk, values, head,
                *params):
        N, C, H, W = rendered.shape
        ctx.args = (weight, eps, ignore_index, chunk, head)
        ctx.save_for_backward(rendered, target, labels, *params)
        feat = seg = 0.0
        for xc, tc, lc, _ in (_chunks(rendered, target, labels, chunk) if values else ()):
            feat += float(_cosine_terms(xc, tc, eps).sum(dtype=torch.float64))
            if head is not None:
                seg += float(_ce_terms(head, xc, lc, ignore_index).sum(dtype=torch.float64))
        count = 1 if labels is None else max(1, int((labels != ignore_index).sum()))
        ctx.count = count
        out = rendered.new_tensor(weight * feat / (N * H * W), dtype=torch.float32)
        return out, rendered.new_tensor(seg / count, dtype=torch.float32)

    @staticmethod
    def backward(ctx, g_feat, g_seg):
        rendered, target, labels, *params = ctx.saved_tensors
        weight, eps, ignore_index, chunk, head = ctx.args
        N, C, H, W = rendered.shape
        want_x = ctx.needs_input_grad[0]
        live = [p for p, need in zip(params, ctx.needs_input_grad[9:]) if need]
        grad = torch.empty((N, H, W, C), dtype=rendered.dtype, device=rendered.device) \
            if want_x else None
        pgrads = [torch.zeros_like(p) for p in live]
        cf = (weight * g_feat / (N * H * W)) if g_feat is not None else None
        cs = (g_seg / ctx.count) if (g_seg is not None and head is not None) else None
        for xc, tc, lc, (n, i) in _chunks(rendered, target, labels, chunk):
            if cf is None and cs is None:
                break
            gx = _cosine_grad(xc, tc, eps, cf) if (cf is not None and want_x) else None
            if cs is not None:
                xg = xc.detach().requires_grad_(want_x)
                with torch.enable_grad():
                    inputs = ([xg] if want_x else []) + live
                    gs = torch.autograd.grad((cs * _ce_terms(head, xg, lc, ignore_index)).sum(),
                                             inputs, allow_unused=True)
                if want_x:
                    gx = gs[0] if gx is None else gx.add_(gs[0])
                    gs = gs[1:]
                for acc, gp in zip(pgrads, gs):
                    if gp is not None:
                        acc += gp
            if want_x:
                grad[n].view(-1, C)[i:i + xc.shape[0]] = gx
        if want_x and cf is None and cs is None:
            grad.zero_()
        it = iter(pgrads)
        pg = [next(it) if need else None for need in ctx.needs_input_grad[9:]]
        gx = grad.permute(0, 3, 1, 2) if want_x else None
        return (gx, None, None, None, None, None, None, None, None, *pg)


def _chunks(rendered: Tensor, target: Tensor | None, labels: Tensor | None, chunk: int):
    """``(render rows, target rows, label rows, (view, first pixel))`` of ``chunk`` pixels,
    view by view; each view's target upsampled once, channels-last."""
    N, C, H, W = rendered.shape
    for n in range(N):
        x = rendered[n].permute(1, 2, 0).reshape(H * W, C)  # a view of a channels-last render
        t = None
        if target is not None:
            t = upsample_features(target[n:n + 1].contiguous(memory_format=torch.channels_last),
                                  (H, W))[0].permute(1, 2, 0).reshape(H * W, -1)
        lab = None if labels is None else labels[n].reshape(H * W).long()
        for i in range(0, H * W, chunk):
            yield (x[i:i + chunk], None if t is None else t[i:i + chunk],
                   None if lab is None else lab[i:i + chunk], (n, i))


def pixel_losses(rendered: Tensor, target: Tensor, weight: float = 5.0, eps: float = 1e-8,
                 seg_head=None, labels: Tensor | None = None, ignore_index: int = 0,
                 chunk_pixels: int | None = None, values: bool = True
                 ) -> tuple[Tensor, Tensor | None]:
    """``(feature_loss(rendered, upsample_features(target, (H, W)), weight, eps),
    seg_loss(seg_head(rendered per pixel), labels, ignore_index))`` without the
    full-resolution intermediates (module docstring).

    Args:
        rendered: ``[N, C, H, W]`` rendered features (channels-last memory is the fast case:
            the renderer's output).
        target: ``[N, C, h, w]`` target features at the feature map's size.
        seg_head: per-pixel module ``[P, C] -> [P, K]`` (None: no segmentation loss).
        labels: ``[N, H, W]`` int labels for ``seg_head``.
        chunk_pixels: pixels per chunk (default :data:`CHUNK_PIXELS`).
        values: False: skip computing the values (zeros are returned; the gradients are
            those of the losses): for a recomputation that only needs the backward
            (:func:`recompute_in_backward`).
    Returns:
        ``(feature loss, segmentation loss or None)``, scalars.
    """
    params = list(seg_head.parameters()) if seg_head is not None else []
    if seg_head is not None and labels is None:
        raise ValueError("pixel_losses: a segmentation head needs labels")
    feat, seg = _PixelLosses.apply(rendered, target.detach(), labels, float(weight), float(eps),
                                   int(ignore_index), int(chunk_pixels or CHUNK_PIXELS),
                                   bool(values), seg_head, *params)
    return feat, (seg if seg_head is not None else None)


class _Recompute(torch.autograd.Function):
    @staticmethod
    def forward(ctx, fn, *inputs):
        ctx.fn = fn
        ctx.save_for_backward(*inputs)
        with torch.no_grad():
            return tuple(fn(True, *inputs))

    @staticmethod
    def backward(ctx, *grads):
        needs = ctx.needs_input_grad[1:]
        # intermediate tensors start a new graph here; leaves (parameters that fn also uses
        # through its modules) stay themselves, so the gradient is taken where fn reads them
        ins = [t.detach().requires_grad_(n) if n and not t.is_leaf else t
               for t, n in zip(ctx.saved_tensors, needs)]
        with torch.enable_grad():
            outs = ctx.fn(False, *ins)
        pairs = [(o, g) for o, g in zip(outs, grads) if o.requires_grad and g is not None]
        wanted = [t for t, n in zip(ins, needs) if n]
        got = iter(torch.autograd.grad([o for o, _ in pairs], wanted, [g for _, g in pairs],
                                       allow_unused=True) if pairs and wanted else
                   [None] * len(wanted))
        return (None, *[next(got) if n else None for n in needs])


def recompute_in_backward(fn, *inputs: Tensor) -> tuple[Tensor, ...]:
    """``fn(True, *inputs)`` (a tuple of loss scalars) computed without keeping its graph; the
    backward runs ``fn(False, *inputs)`` again with autograd on and backpropagates through it.

    Gradient checkpointing that knows the recomputation only serves the backward: ``fn``
    gets ``values=False`` then and may skip work that only produces the values
    (:func:`pixel_losses`' ``values``). ``inputs`` must hold every tensor whose gradient is
    wanted (parameters used inside ``fn`` too); ``fn`` must be deterministic. The model uses it
    per decoder layer for "render + losses" of full-resolution renders, so one layer's render
    (FeatUp: 1 GB, Talk2DINO: 1.4 GB) is alive at a time instead of three."""
    return _Recompute.apply(fn, *inputs)


def depth_target(depth: Tensor, depth_max: float = 51.2) -> Tensor:
    """Depths ``>= depth_max`` (sky, beyond range) become ``1e-3``: such pixels learn to
    render (almost) nothing. Same shape as ``depth`` (metres)."""
    return torch.where(depth < depth_max, depth, torch.full_like(depth, 1e-3))


def silog_loss(pred: Tensor, target: Tensor, lambd: float = 0.5, eps: float = 1e-6) -> Tensor:
    """mmseg's SILog: per image ``sqrt(mean(delta^2) - lambd * mean(delta)^2)`` with
    ``delta = log(target) - log(pred)`` over the pixels with ``target > 0`` (both clamped to
    ``eps`` before the log), averaged over images; an image without valid pixels gives 0.

    Args:
        pred, target: ``[N, H, W]`` (or ``[N, ...]``) depths in metres.
    Returns:
        scalar.
    """
    pred, target = pred.float().flatten(1), target.float().flatten(1)
    valid = target > 0
    delta = torch.log(target.clamp(min=eps)) - torch.log(pred.clamp(min=eps))
    valid = valid & ~torch.isnan(delta)
    delta = torch.where(valid, delta, torch.zeros_like(delta))
    n = valid.sum(1).clamp(min=1).to(delta.dtype)
    mean_sq = delta.pow(2).sum(1) / n
    mean = delta.sum(1) / n
    var = (mean_sq - lambd * mean.pow(2)).clamp(min=1e-12)
    per_image = torch.where(valid.any(1), var.sqrt(), torch.zeros_like(var))
    return per_image.mean()


def l1_loss(pred: Tensor, target: Tensor) -> Tensor:
    """Mean ``|pred - target|`` over pixels with ``target != 0`` (0 when there are none)."""
    mask = target != 0
    diff = (pred.float() - target.float()).abs()
    return (diff * mask).sum() / mask.sum().clamp(min=1)


def expected_depth(accumulated: Tensor, alpha: Tensor, depth: Tensor, depth_max: float = 51.2,
                   min_alpha: float = 0.05) -> Tensor:
    """Beyond the paper (``train.extensions.depth_render = "expected"``): the rendered depth divided by
    the rendered alpha, ``sum(w_i z_i) / max(alpha, min_alpha)``, on the pixels whose depth
    map is valid (``0 < depth < depth_max``); elsewhere (sky) the accumulated depth itself.

    Args:
        accumulated: ``[N, H, W]`` rendered ``sum(w_i z_i)`` (metres); alpha: ``[N, H, W]``
            ``sum(w_i)``; depth: ``[N, H, W]`` the depth maps (metres).
    Returns:
        ``[N, H, W]`` metres.
    """
    valid = (depth > 0) & (depth < depth_max)
    return torch.where(valid, accumulated / alpha.clamp(min=min_alpha), accumulated)


def alpha_loss(alpha: Tensor, depth: Tensor, depth_max: float = 51.2) -> Tensor:
    """Beyond the paper (with ``train.extensions.depth_render = "expected"``): mean ``|alpha - valid|``
    with ``valid = 1`` where the depth map has a surface (``0 < depth < depth_max``) and 0 on
    the sky: the expected depth does not see alpha, so this keeps surfaces opaque. ``alpha,
    depth: [N, H, W]``. Scalar."""
    valid = ((depth > 0) & (depth < depth_max)).to(alpha.dtype)
    return (alpha - valid).abs().mean()


def depth_loss(pred: Tensor, depth: Tensor, depth_max: float = 51.2, silog_weight: float = 1.0,
               l1_weight: float = 0.2) -> Tensor:
    """``silog_weight * SILog + l1_weight * L1`` of rendered depth ``pred [N, H, W]`` against
    the depth maps ``depth [N, H, W]`` after :func:`depth_target`. Scalar."""
    target = depth_target(depth, depth_max)
    return silog_weight * silog_loss(pred, target) + l1_weight * l1_loss(pred, target)


def seg_loss(logits: Tensor, labels: Tensor, ignore_index: int = 0) -> Tensor:
    """Cross-entropy of ``logits [N, K, H, W]`` against ``labels [N, H, W]`` (int), ignoring
    ``ignore_index``; 0 when every pixel is ignored."""
    labels = labels.long()
    valid = labels != ignore_index
    ce = F.cross_entropy(logits.float(), torch.where(valid, labels, 0), reduction="none")
    return (ce * valid).sum() / valid.sum().clamp(min=1)
