"""ViTDet's simple feature pyramid on the single stride-p VFM feature map.

Parameter names and shapes follow the authors' model (``scale_convs``, ``lateral_convs``,
``fpn_convs``, each conv's norm ``norm_layer``), so their weights map 1:1.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

__all__ = ["LayerNorm2d", "ConvNorm", "SimpleFPN"]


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
        u = x.mean(1, keepdim=True)
        s = (x - u).pow(2).mean(1, keepdim=True)
        x = (x - u) / (s + self.eps).sqrt()
        return self.weight[:, None, None] * x + self.bias[:, None, None]


class ConvNorm(nn.Module):
    """Convolution without bias followed by :class:`LayerNorm2d` (no activation)."""

    def __init__(self, cin: int, cout: int, kernel: int, eps: float = 1e-5):
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, padding=kernel // 2, bias=False)
        self.norm_layer = LayerNorm2d(cout, eps)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm_layer(self.conv(x))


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

    def forward(self, x: Tensor) -> list[Tensor]:
        """``x [N, C, h, w]`` -> 4 maps ``[N, out, 4h, 4w]``, ``[N, out, 2h, 2w]``,
        ``[N, out, h, w]``, ``[N, out, h // 2, w // 2]``."""
        return [fpn(lat(scale(x))) for scale, lat, fpn in
                zip(self.scale_convs, self.lateral_convs, self.fpn_convs)]
