"""gsplat's tile kernels on the CPU, for driving gausstr/render/gsplat_backend.py without a GPU.

Binning: gsplat's own pure-PyTorch ``_isect_tiles`` / ``_isect_offset_encode``
(``gsplat.cuda._torch_impl``). Compositing: :func:`rasterize_to_pixels`, a plain (slow,
autograd) compositor written from the rules of gsplat's ``rasterize_to_pixels`` kernel: per
tile, the Gaussians in the order the binning sorted them (front to back); pixel centres at
``(x + 0.5, y + 0.5)``; ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`` with ``(a, b, c)`` the
conic and ``d = mean - pixel``; ``alpha = min(0.999, o exp(-sigma))``, skipped when ``sigma <
0`` or ``alpha < 1/255``; a pixel stops before the Gaussian that would take its transmittance
to ``<= 1e-4``; colour ``sum alpha_i T_i c_i``, alpha ``1 - T``.
"""

from __future__ import annotations

import torch

from gausstr.render.gsplat_backend import GsplatOps


def rasterize_to_pixels(means2d, conics, colors, opacities, width, height, tile_size,
                        isect_offsets, flatten_ids):
    """``(colors [S, H, W, c], alphas [S, H, W, 1])`` as gsplat's kernel composites them
    (module docstring). ``flatten_ids`` index the ``S * N`` Gaussians of all images."""
    S, N = means2d.shape[:2]
    c = colors.shape[-1]
    th, tw = isect_offsets.shape[-2:]
    m, con = means2d.reshape(S * N, 2), conics.reshape(S * N, 3)
    col, opa = colors.reshape(S * N, c), opacities.reshape(S * N)
    offsets = isect_offsets.reshape(-1).tolist() + [len(flatten_ids)]
    out_c = torch.zeros(S, height, width, c, dtype=colors.dtype)
    out_a = torch.zeros(S, height, width, 1, dtype=colors.dtype)
    for s in range(S):
        for ty in range(th):
            for tx in range(tw):
                t = (s * th + ty) * tw + tx
                ids = flatten_ids[offsets[t]:offsets[t + 1]].long()
                y0, x0 = ty * tile_size, tx * tile_size
                y1, x1 = min(y0 + tile_size, height), min(x0 + tile_size, width)
                if len(ids) == 0 or y0 >= y1 or x0 >= x1:
                    continue
                ys, xs = torch.meshgrid(torch.arange(y0, y1), torch.arange(x0, x1),
                                        indexing="ij")
                px = torch.stack([xs, ys], -1).reshape(-1, 2).to(m.dtype) + 0.5  # [P, 2]
                d = m[ids][None] - px[:, None]  # [P, K, 2]
                a, b, cc = con[ids].unbind(-1)
                sigma = 0.5 * (a * d[..., 0] ** 2 + cc * d[..., 1] ** 2) + b * d[..., 0] * d[..., 1]
                alpha = torch.clamp(opa[ids] * torch.exp(-sigma), max=0.999)
                alpha = torch.where((sigma < 0) | (alpha < 1 / 255), 0.0, alpha)
                T = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha], 1), 1)
                before, after = T[:, :-1], T[:, 1:]  # transmittance before / after each one
                # stop before the first Gaussian that would take T to <= 1e-4 (a skipped one
                # leaves T as it was, so it never stops a pixel that was not already stopped)
                stop = torch.cumsum((after <= 1e-4).int(), 1) > 0
                w = torch.where(stop, 0.0, alpha * before)  # [P, K]
                out_c[s, y0:y1, x0:x1] = (w @ col[ids]).reshape(y1 - y0, x1 - x0, c)
                out_a[s, y0:y1, x0:x1, 0] = w.sum(1).reshape(y1 - y0, x1 - x0)
    return out_c, out_a


def cpu_ops() -> GsplatOps:
    """gsplat's CPU binning with :func:`rasterize_to_pixels`."""
    from gsplat.cuda._torch_impl import _isect_offset_encode, _isect_tiles

    return GsplatOps(_isect_tiles, _isect_offset_encode, rasterize_to_pixels)
