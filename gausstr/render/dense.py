"""Dense (untiled) rasterizer: every pixel against every Gaussian of the camera.

Same compositing rules as :mod:`gausstr.render.torch_backend`, vectorised over a block of
pixels and *all* depth-sorted Gaussians at once (``[pixels, N]`` tensors), with plain autograd
and gradient checkpointing per pixel block so memory stays bounded. It is the baseline the
benchmark compares the tiled backend against; cost grows as ``H * W * N``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor
from torch.utils.checkpoint import checkpoint

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN

__all__ = ["rasterize_dense"]


def _block(px, py, m, con, o, z, r, f):
    if m.shape[0] == 0:
        zero = px * 0
        return zero[:, None] * f.sum(0)[None], zero + z.sum(), zero
    dx = m[None, :, 0] - px[:, None]
    dy = m[None, :, 1] - py[:, None]
    sigma = 0.5 * (con[None, :, 0] * dx * dx + con[None, :, 2] * dy * dy) + con[None, :, 1] * dx * dy
    alpha = torch.clamp(o[None] * torch.exp(-sigma), max=ALPHA_MAX)
    cover = (dx.abs() <= r[None]) & (dy.abs() <= r[None]) & (sigma >= 0) & (alpha >= ALPHA_MIN)
    a = torch.where(cover, alpha, torch.zeros_like(alpha))
    P_incl = torch.cumprod(1.0 - a, dim=-1)
    inc = P_incl > T_MIN
    T_excl = torch.cat([torch.ones_like(P_incl[:, :1]), P_incl[:, :-1]], dim=-1)
    w = torch.where(inc, a * T_excl, torch.zeros_like(a))
    Tfin = torch.where(inc, P_incl, torch.ones_like(P_incl)).amin(dim=-1)
    return w @ f, w @ z, 1.0 - Tfin


def rasterize_dense(means2d: Tensor, conics: Tensor, opacities: Tensor, depths: Tensor,
                    radii: Tensor, features: Tensor, image_size: tuple[int, int],
                    pixel_chunk: int = 2048, use_checkpoint: bool = True):
    """Dense composite of projected Gaussians (inputs as
    :func:`gausstr.render.torch_backend.rasterize_projected`).

    Returns:
        ``(features [B, V, C, H, W], depth [B, V, H, W], alpha [B, V, H, W])``.
    """
    B, V, N = radii.shape
    C = features.shape[-1]
    H, W = int(image_size[0]), int(image_size[1])
    dtype, dev = means2d.dtype, means2d.device
    if opacities.dim() == 2:
        opacities = opacities[:, None, :].expand(B, V, N)
    jj, ii = torch.meshgrid(torch.arange(H, device=dev), torch.arange(W, device=dev),
                            indexing="ij")
    px_all = ii.reshape(-1).to(dtype) + 0.5
    py_all = jj.reshape(-1).to(dtype) + 0.5
    fs, ds, as_ = [], [], []
    for b in range(B):
        for v in range(V):
            # every Gaussian (culled ones get radius -1, so no pixel passes their box test)
            valid = radii[b, v] > 0
            zk = torch.where(valid, depths[b, v].detach(),
                             torch.full_like(depths[b, v].detach(), math.inf))
            order = torch.sort(zk, stable=True).indices
            m = means2d[b, v][order]
            con = conics[b, v][order]
            o = opacities[b, v][order]
            z = depths[b, v][order]
            r = torch.where(valid, radii[b, v], -1)[order].to(dtype)
            f = features[b][order]
            outs = []
            for p0 in range(0, H * W, pixel_chunk):
                px = px_all[p0:p0 + pixel_chunk]
                py = py_all[p0:p0 + pixel_chunk]
                args = (px, py, m, con, o, z, r, f)
                if use_checkpoint and torch.is_grad_enabled():
                    outs.append(checkpoint(_block, *args, use_reentrant=False))
                else:
                    outs.append(_block(*args))
            fs.append(torch.cat([x[0] for x in outs]).T.reshape(C, H, W))
            ds.append(torch.cat([x[1] for x in outs]).reshape(H, W))
            as_.append(torch.cat([x[2] for x in outs]).reshape(H, W))
    F = torch.stack(fs).reshape(B, V, C, H, W)
    return F, torch.stack(ds).reshape(B, V, H, W), torch.stack(as_).reshape(B, V, H, W)
