"""gsplat backend: gsplat's CUDA tile intersection and rasterization on our projection.

The projection (:func:`gausstr.render.projection.project_gaussians`) is shared with the torch
backend, so camera conventions, augmentation, the Jacobian clamp and culling are identical;
gsplat only bins the Gaussians to tiles and composites (``isect_tiles``,
``isect_offset_encode``, ``rasterize_to_pixels``), in "RGB+D" mode: the camera depth is an
extra colour channel. gsplat's kernels run in float32: other dtypes are cast and the outputs
cast back. Channels are rendered at most ``channel_chunk`` at a time (gsplat supports <= 513).

gsplat is imported inside the function, never at module load, and only ever with CUDA tensors:
on a CPU-only machine with nvcc, gsplat compiles its kernels on first use, fails, and leaves a
broken build in the torch extensions cache. ``ops`` replaces gsplat's three kernels by other
implementations with the same signatures (:class:`GsplatOps`): the tests drive this module on
the CPU with gsplat's pure-PyTorch tile binning and a compositor that follows
``rasterize_to_pixels``' rules (tests/gsplat_reference.py), so the plumbing (tile grid, channel
chunks, the depth channel) is checked without a GPU.

Difference to the torch backend: gsplat evaluates every pixel of the tiles a Gaussian's box
touches (no per-pixel box test). For opacities <= 1 this changes nothing: beyond 3.33 sigma
alpha is below 1/255 and skipped anyway.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import torch
from torch import Tensor

from ..errors import GausstrError

__all__ = ["rasterize_projected_gsplat", "GsplatOps"]


class GsplatOps(NamedTuple):
    """gsplat's tile kernels (or stand-ins with the same signatures and semantics):
    ``isect_tiles(means2d [S, N, 2], radii [S, N, 2] int32, depths [S, N], tile_size,
    tile_width, tile_height) -> (tiles_per_gauss, isect_ids, flatten_ids)``,
    ``isect_offset_encode(isect_ids, S, tile_width, tile_height) -> offsets``, and
    ``rasterize_to_pixels(means2d, conics, colors [S, N, c], opacities [S, N], W, H,
    tile_size, offsets [S, th, tw], flatten_ids) -> (colors [S, H, W, c], alphas [S, H, W, 1])``
    (pixels in pixel units, centres at +0.5)."""

    isect_tiles: Callable
    isect_offset_encode: Callable
    rasterize_to_pixels: Callable


def rasterize_projected_gsplat(means2d: Tensor, conics: Tensor, opacities: Tensor,
                               depths: Tensor, radii: Tensor, features: Tensor,
                               image_size: tuple[int, int], tile_size: int = 16,
                               channel_chunk: int = 256, ops: GsplatOps | None = None):
    """Composite projected Gaussians with gsplat (CUDA tensors only, unless ``ops`` gives
    kernels for the tensors' device).

    Args: as :func:`gausstr.render.torch_backend.rasterize_projected` (means2d ``[B, V, N, 2]``,
        conics ``[B, V, N, 3]``, opacities ``[B, N]``, depths ``[B, V, N]``, radii
        ``[B, V, N]``, features ``[B, N, C]``, image_size ``(H, W)``).
        ops: the three kernels (:class:`GsplatOps`); None: gsplat's CUDA ones.
    Returns:
        ``(features [B, V, C, H, W], depth [B, V, H, W], alpha [B, V, H, W])`` in the input dtype.
    """
    if ops is None:
        if not means2d.is_cuda:
            raise GausstrError("gsplat backend called with CPU tensors; use backend='torch'")
        try:
            from gsplat import isect_offset_encode, isect_tiles, rasterize_to_pixels
        except Exception as e:  # pragma: no cover - depends on the install
            raise GausstrError(f"backend 'gsplat' needs gsplat (pip install gsplat): {e}") from e
        ops = GsplatOps(isect_tiles, isect_offset_encode, rasterize_to_pixels)
    B, V, N = radii.shape
    C = features.shape[-1]
    H, W = int(image_size[0]), int(image_size[1])
    if N == 0 or not bool((radii > 0).any()):  # nothing to draw: gsplat's kernels need work
        from .torch_backend import rasterize_projected

        return rasterize_projected(means2d, conics, opacities, depths, radii, features,
                                   image_size, tile_size)
    S = B * V
    dtype = means2d.dtype
    f32 = torch.float32
    m = means2d.reshape(S, N, 2).to(f32).contiguous()
    con = conics.reshape(S, N, 3).to(f32).contiguous()
    z = depths.reshape(S, N).to(f32).contiguous()
    r = radii.reshape(S, N).to(torch.int32)
    opa = opacities.to(f32)
    if opa.dim() == 2:
        opa = opa[:, None, :].expand(B, V, N)
    opa = opa.reshape(S, N).contiguous()
    tw, th = math.ceil(W / tile_size), math.ceil(H / tile_size)
    try:
        _, isect_ids, flatten_ids = ops.isect_tiles(m.detach(), torch.stack([r, r], -1),
                                                    z.detach(), tile_size, tw, th)
    except AssertionError:  # gsplat < 1.5: radii [..., N]
        _, isect_ids, flatten_ids = ops.isect_tiles(m.detach(), r, z.detach(), tile_size, tw,
                                                    th)
    offsets = ops.isect_offset_encode(isect_ids, S, tw, th).reshape(S, th, tw)
    feat = features.to(f32)[:, None].expand(B, V, N, C).reshape(S, N, C)
    colors = torch.cat([feat, z[..., None]], dim=-1)  # [S, N, C + 1]
    outs = []
    alpha = None
    for c0 in range(0, C + 1, channel_chunk):
        c1 = min(C + 1, c0 + channel_chunk)
        img, a = ops.rasterize_to_pixels(m, con, colors[..., c0:c1].contiguous(), opa, W, H,
                                         tile_size, offsets, flatten_ids)
        outs.append(img)
        if alpha is None:
            alpha = a[..., 0]
    img = torch.cat(outs, dim=-1) if len(outs) > 1 else outs[0]  # [S, H, W, C + 1]
    feats = img[..., :C].reshape(B, V, H, W, C).permute(0, 1, 4, 2, 3).to(dtype)
    depth = img[..., C].reshape(B, V, H, W).to(dtype)
    return feats, depth, alpha.reshape(B, V, H, W).to(dtype)
