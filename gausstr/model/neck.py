"""ViTDet's simple feature pyramid on the single stride-p VFM feature map.

Parameter names and shapes follow the authors' model (``scale_convs``, ``lateral_convs``,
``fpn_convs``, each conv's norm ``norm_layer``), so their weights map 1:1.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["LayerNorm2d", "ConvNorm", "SimpleFPN", "channel_norm", "deconv2x2", "merge_then"]


# The neck runs channels-last: every map is an NCHW tensor with NHWC memory, so the channel
# LayerNorm is ``F.layer_norm`` on the (contiguous) NHWC view, and every convolution, 1 x 1,
# 3 x 3 and the 2 x 2 / stride-2 transposed ones, runs through oneDNN in channels-last (cuDNN on
# a GPU). Why: on the largest map a hand-written channel-first LayerNorm2d was many times slower
# than ``F.layer_norm`` on the NHWC view (which normalises contiguous rows); and oneDNN runs the
# 1 x 1 and transposed convolutions faster than the same products as matmuls on the NHWC view
# (with a pixel shuffle) only in channels-last -- on channel-first maps it is slower than those
# matmuls. The measurements are in docs/performance.md.


def channel_norm(x: Tensor, weight: Tensor | None, bias: Tensor | None, eps: float) -> Tensor:
    """LayerNorm over dim 1 of ``x [N, C, H, W]`` (biased variance): ``F.layer_norm`` on the
    NHWC view; the result is channels-last (copied to it when ``x`` is not)."""
    y = F.layer_norm(x.permute(0, 2, 3, 1), (x.shape[1],), weight, bias, eps)
    return y.permute(0, 3, 1, 2)


def _channels_last(x: Tensor) -> Tensor:
    return x.contiguous(memory_format=torch.channels_last)


def deconv2x2(x: Tensor, weight: Tensor, bias: Tensor | None = None,
              then: Tensor | None = None) -> Tensor:
    """``ConvTranspose2d(C, C', 2, stride=2)`` of ``x [N, C, h, w]`` (``weight [C, C', 2, 2]``):
    ``out[:, :, 2i + a, 2j + b] = bias + W[:, :, a, b]^T x[:, :, i, j]``; channels-last
    ``[N, C', 2h, 2w]``.

    ``then [C'', C', 1, 1]``: a bias-free 1 x 1 convolution applied after it, merged into the
    taps (``W_a,b -> then @ W_a,b^T``, ``bias -> then @ bias``; both linear with nothing in
    between): one convolution and no ``C'``-wide intermediate map."""
    if then is not None:
        weight, bias = merge_then(weight, bias, then)
    return F.conv_transpose2d(_channels_last(x), weight, bias, stride=2)


def merge_then(weight: Tensor, bias: Tensor | None, then: Tensor) -> tuple[Tensor, Tensor | None]:
    """The taps ``[C, C'', 2, 2]`` and bias ``[C'']`` of ``deconv2x2(weight, bias)`` followed by
    the bias-free 1 x 1 convolution ``then [C'', C', 1, 1]`` (:func:`deconv2x2`'s ``then``)."""
    t = then.flatten(1)  # [C'', C']
    return torch.einsum("icab,kc->ikab", weight, t), None if bias is None else t @ bias


class LayerNorm2d(nn.Module):
    """LayerNorm over the channels of ``[B, C, H, W]``:
    ``weight * (x - mean_C) / sqrt(var_C + eps) + bias`` (biased variance).

    The class default eps is ViTDet's 1e-6; every norm of :class:`SimpleFPN` uses 1e-5, as the
    authors' neck does (it builds its norms through mmcv's ``build_norm_layer``, whose eps 1e-5
    overrides the class default).
    """

    def __init__(self, channels: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        """``[N, C, H, W]`` -> the same shape, channels-last memory (:func:`channel_norm`)."""
        return channel_norm(x, self.weight, self.bias, self.eps)


class ConvNorm(nn.Module):
    """Convolution without bias followed by :class:`LayerNorm2d` (no activation)."""

    def __init__(self, cin: int, cout: int, kernel: int, eps: float = 1e-5):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, padding=kernel // 2, bias=False)
        self.norm_layer = LayerNorm2d(cout, eps)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm_layer(self.conv(_channels_last(x)))


class SimpleFPN(nn.Module):
    """4-level pyramid: ``4x`` (ConvT 2x, LN2d, GELU, ConvT 2x), ``2x`` (ConvT), ``1x``
    (identity), ``1/2x`` (2x2 max-pool); each level -> 1x1 conv + LN2d -> 3x3 conv + LN2d.

    Args:
        in_channels: width ``C`` of the VFM map (must be divisible by 4).
        out_channels: width of every pyramid level.
        norm_eps: eps of every LayerNorm2d (1e-5: the authors' neck).
    """

    NORM_EPS = 1e-5

    def __init__(self, in_channels: int = 768, out_channels: int = 256,
                 norm_eps: float = NORM_EPS):
        super().__init__()
        c = in_channels
        if c % 4:
            raise ValueError(f"SimpleFPN needs in_channels divisible by 4, got {c}")
        self.scale_convs = nn.ModuleList([
            nn.Sequential(nn.ConvTranspose2d(c, c // 2, 2, 2), LayerNorm2d(c // 2, norm_eps), nn.GELU(),
                          nn.ConvTranspose2d(c // 2, c // 4, 2, 2)),
            nn.ConvTranspose2d(c, c // 2, 2, 2),
            nn.Identity(),
            nn.MaxPool2d(kernel_size=2, stride=2),
        ])
        level_in = [c // 4, c // 2, c, c]
        self.lateral_convs = nn.ModuleList([ConvNorm(ci, out_channels, 1, norm_eps)
                                            for ci in level_in])
        self.fpn_convs = nn.ModuleList([ConvNorm(out_channels, out_channels, 3, norm_eps)
                                        for _ in level_in])

    # without autograd the maps go through in groups of this many images (views), the groups'
    # levels concatenated: every image is computed on its own anyway (no op mixes images), so
    # the maps are bit-identical, and the smaller intermediates lower the peak memory without
    # costing time (groups of 1 or 3 were no faster; docs/performance.md has the A/B). Training
    # keeps one pass (the backward holds every intermediate either way).
    inference_group = 2

    def forward(self, x: Tensor) -> list[Tensor]:
        """``x [N, C, h, w]`` -> 4 maps ``[N, out, 4h, 4w]``, ``[N, out, 2h, 2w]``,
        ``[N, out, h, w]``, ``[N, out, h // 2, w // 2]``, each channels-last in memory (NHWC:
        ``level.permute(0, 2, 3, 1)`` is contiguous)."""
        up4, up2 = self.scale_convs[0], self.scale_convs[1]
        lat = self.lateral_convs
        # the 4x and 2x branches end in a transposed convolution and their lateral 1 x 1
        # convolution follows it directly: one merged transposed convolution each
        # (deconv2x2's ``then``), merged once for all groups
        merged = (merge_then(up4[3].weight, up4[3].bias, lat[0].conv.weight),
                  merge_then(up2.weight, up2.bias, lat[1].conv.weight))
        k = self.inference_group
        if k and x.shape[0] > k and not torch.is_grad_enabled():
            groups = [self._levels(x[i:i + k], merged) for i in range(0, x.shape[0], k)]
            return [torch.cat(maps).contiguous(memory_format=torch.channels_last)
                    for maps in zip(*groups)]
        return self._levels(x, merged)

    def _levels(self, x: Tensor, merged) -> list[Tensor]:
        x = _channels_last(x)
        up4, lat = self.scale_convs[0], self.lateral_convs
        (w4, b4), (w2, b2) = merged
        y = up4[2](up4[1](deconv2x2(x, up4[0].weight, up4[0].bias)))
        lv = [deconv2x2(y, w4, b4), deconv2x2(x, w2, b2)]
        lv = [lat[i].norm_layer(t) for i, t in enumerate(lv)]
        lv += [lat[2](x), lat[3](self.scale_convs[3](x))]
        return [fpn(t) for t, fpn in zip(lv, self.fpn_convs)]
