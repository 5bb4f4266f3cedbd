"""Differentiable splatting of feature Gaussians into the cameras.

``rasterize`` renders ``B`` samples' Gaussians into their ``V`` cameras with gsplat's classic 3DGS
semantics in "RGB+D" mode (see :mod:`gausstr.render.projection` for the projection and
:mod:`gausstr.render.torch_backend` for the compositing rules). Backends:

* ``"torch"``: pure PyTorch, CPU and CUDA, tile-based, analytic backward;
* ``"gsplat"``: gsplat's CUDA tile intersection and rasterization kernels on our projection
  (CUDA tensors only; gsplat is imported lazily, never at module load);
* ``"auto"``: ``"gsplat"`` for CUDA tensors when gsplat imports, else ``"torch"``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ..errors import GausstrError
from .projection import gaussian_covariances, project_gaussians

__all__ = ["rasterize", "render_gaussians", "RenderOutput", "project_gaussians", "no_autocast"]


class RenderOutput(NamedTuple):
    """Rendered images of ``B`` samples in ``V`` views.

    features ``[B, V, C, H, W]`` (composited Gaussian features; the torch backend returns a
    channels-last view), depth ``[B, V, H, W]`` metres (``sum w_i z_i``, or divided by alpha
    when ``expected_depth``), alpha ``[B, V, H, W]`` in [0, 1] (accumulated opacity).
    """

    features: Tensor
    depth: Tensor
    alpha: Tensor


def _gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:
        return False
    return True


def _check(name: str, t: Tensor | None, shape: tuple, hint: str = ""):
    if t is None:
        raise GausstrError(f"rasterize: {name} is required{hint}")
    if not isinstance(t, Tensor):
        raise GausstrError(f"rasterize: {name} must be a torch.Tensor, got {type(t).__name__}")
    ok = t.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, t.shape))
    if not ok:
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise GausstrError(f"rasterize: {name} must have shape {want}, got {list(t.shape)}{hint}")


# the largest standard deviation rendered (metres): larger Gaussians are clamped to it, so the
# 2D covariances, their determinants and gradients stay finite in float32 (1e3 m covers every
# scene many times over; a 1e10 m scale would overflow det(Sigma2D))
MAX_SCALE = 1e3


def _check_finite(**tensors) -> None:
    """One cheap entry check: a NaN / inf in any input is an error naming it (not dropped)."""
    for name, t in tensors.items():
        if t is not None and t.is_floating_point() and not bool(torch.isfinite(t).all()):
            n = int((~torch.isfinite(t)).sum())
            raise GausstrError(f"rasterize: {name} has {n} non-finite values (NaN / inf); the "
                               "Gaussians must be finite (a diverged model or NaN inputs?)")


def rasterize(means: Tensor, quats: Tensor | None, scales: Tensor | None, opacities: Tensor,
              features: Tensor, cam2img: Tensor, cam2ego: Tensor, image_size: tuple[int, int],
              img_aug_mat: Tensor | None = None, near: float = 0.1, far: float = 100.0,
              backend: str = "auto", covars: Tensor | None = None, tile_size: int = 16,
              chunk_tiles: int = 0, chunk_channels: int = 0, chunk_gaussians: int = 0,
              expected_depth: bool = False, eps2d: float = 0.3) -> RenderOutput:
    """Render feature Gaussians into every camera of their sample.

    Args:
        means: ``[B, N, 3]`` centres in the ego frame (metres).
        quats: ``[B, N, 4]`` rotations (w, x, y, z; normalised here), or None with ``covars``.
        scales: ``[B, N, 3]`` standard deviations (metres), or None with ``covars``.
        opacities: ``[B, N]`` in [0, 1].
        features: ``[B, N, C]`` (any ``C >= 0``).
        cam2img: ``[B, V, 3|4, 3|4]`` intrinsics of the original image (pixels).
        cam2ego: ``[B, V, 4, 4]`` camera-to-ego poses.
        image_size: ``(H, W)`` of the rendered (augmented) image, pixels.
        img_aug_mat: ``[B, V, 4, 4]`` original -> rendered pixel map, or None (identity).
        near, far: Gaussians whose centre's camera depth is outside ``(near, far)`` metres are
            dropped.
        backend: ``"auto"`` | ``"torch"`` | ``"gsplat"``.
        covars: ``[B, N, 3, 3]`` ego-frame covariances (metres^2), used instead of
            quats / scales when given.
        tile_size: tile side in pixels.
        chunk_tiles, chunk_channels, chunk_gaussians: torch backend working-set sizes: tiles per
            chunk, channels composited at once, Gaussians of a tile's list per step
            (0 = automatic: steps of at most 256 Gaussians, about 2^22 pixel-Gaussian pairs
            and 2^23 pixel-channel values per chunk, i.e. tens of MB in float32).
        expected_depth: divide the depth by alpha (clamped to >= 1e-10).
        eps2d: 2D covariance dilation (px^2).
    Returns:
        :class:`RenderOutput` with features ``[B, V, C, H, W]``, depth ``[B, V, H, W]`` (metres)
        and alpha ``[B, V, H, W]``, in the dtype of ``means``; differentiable w.r.t. means,
        quats, scales (or covars), opacities and features.
    """
    if not isinstance(means, Tensor) or means.dim() != 3 or means.shape[-1] != 3:
        raise GausstrError("rasterize: means must be a [B, N, 3] tensor, got "
                           f"{list(means.shape) if isinstance(means, Tensor) else type(means)}")
    B, N = means.shape[:2]
    if covars is None:
        hint = " (or pass covars [B, N, 3, 3])"
        _check("quats", quats, (B, N, 4), hint)
        _check("scales", scales, (B, N, 3), hint)
    else:
        _check("covars", covars, (B, N, 3, 3))
    _check("opacities", opacities, (B, N))
    _check("features", features, (B, N, None))
    if (not isinstance(cam2img, Tensor) or cam2img.dim() != 4 or cam2img.shape[0] != B
            or tuple(cam2img.shape[-2:]) not in ((3, 3), (4, 4))):
        raise GausstrError("rasterize: cam2img must be [B, V, 3, 3] or [B, V, 4, 4] with B = "
                           f"{B}, got {list(cam2img.shape) if isinstance(cam2img, Tensor) else cam2img}")
    V = cam2img.shape[1]
    _check("cam2ego", cam2ego, (B, V, 4, 4))
    if img_aug_mat is not None:
        _check("img_aug_mat", img_aug_mat, (B, V, 4, 4))
    try:
        H, W = (int(image_size[0]), int(image_size[1]))
    except Exception as e:
        raise GausstrError(f"rasterize: image_size must be (H, W), got {image_size!r}") from e
    if H <= 0 or W <= 0:
        raise GausstrError(f"rasterize: image_size must be positive, got {(H, W)}")
    if not means.is_floating_point():
        raise GausstrError(f"rasterize: means must be floating point, got {means.dtype}")
    if tile_size <= 0:
        raise GausstrError(f"rasterize: tile_size must be positive, got {tile_size}")
    if backend not in ("auto", "torch", "gsplat"):
        raise GausstrError(f"rasterize: unknown backend '{backend}' (auto | torch | gsplat)")
    if backend == "auto":
        backend = "gsplat" if means.is_cuda and _gsplat_available() else "torch"
    if backend == "gsplat" and not means.is_cuda:
        raise GausstrError("rasterize: backend 'gsplat' needs CUDA tensors; use backend='torch' "
                           "(or 'auto') for CPU tensors")

    _check_finite(means=means, quats=quats, scales=scales, covars=covars, opacities=opacities,
                  features=features)
    dtype = means.dtype
    if covars is None:  # a standard deviation above MAX_SCALE metres renders as MAX_SCALE
        scales = scales.clamp(max=MAX_SCALE)
    else:  # likewise, scaled down as a whole (the shape and positive definiteness stay)
        big = covars.diagonal(dim1=-2, dim2=-1).amax(-1).clamp(min=MAX_SCALE ** 2)
        covars = covars * (MAX_SCALE ** 2 / big)[..., None, None]
    cov3 = gaussian_covariances(quats, scales, covars).to(dtype)
    proj = project_gaussians(means, cov3, cam2img, cam2ego, (H, W), img_aug_mat, near, far,
                             eps2d)
    feats = features.to(dtype)
    opac = opacities.to(dtype)
    if backend == "torch":
        from .torch_backend import rasterize_projected

        f, d, a = rasterize_projected(proj.means2d, proj.conics, opac, proj.depths, proj.radii,
                                      feats, (H, W), tile_size, chunk_tiles, chunk_channels,
                                      chunk_gaussians)
    else:
        from .gsplat_backend import rasterize_projected_gsplat

        f, d, a = rasterize_projected_gsplat(proj.means2d, proj.conics, opac, proj.depths,
                                             proj.radii, feats, (H, W), tile_size)
    if expected_depth:
        d = d / a.clamp_min(1e-10)
    return RenderOutput(f, d, a)


class no_autocast:
    """Autocast off on ``device`` inside the block: the geometry, the splatting and the losses
    run in float32 under mixed-precision training."""

    def __init__(self, device):
        self.ctx = torch.autocast(device_type=torch.device(device).type, enabled=False)

    def __enter__(self):
        self.ctx.__enter__()

    def __exit__(self, *exc):
        return self.ctx.__exit__(*exc)


def render_gaussians(batch, gaussians, render, features: Tensor | None = None) -> RenderOutput:
    """Splat ``gaussians`` into the views of ``batch`` (a :class:`gausstr.data.Batch`) at the
    input size, with the settings ``render`` (a :class:`gausstr.config.RenderConfig`).

    Args:
        gaussians: :class:`gausstr.model.Gaussians` ``[B, M, ...]`` in the ego frame (metres).
        features: ``[B, M, C']`` to render instead of ``gaussians.features``.
    Returns:
        ``RenderOutput(features [B, V, C', H, W], depth [B, V, H, W] (metres, accumulated
        ``sum w_i z_i``), alpha [B, V, H, W])``.
    """
    feats = gaussians.features if features is None else features
    with no_autocast(gaussians.means.device):
        return rasterize(gaussians.means, gaussians.quats, gaussians.scales,
                         gaussians.opacities, feats.float(), batch.cam2img, batch.cam2ego,
                         image_size=batch.image_size, img_aug_mat=batch.img_aug_mat,
                         near=render.near, far=render.far, backend=render.backend,
                         covars=gaussians.covariances, tile_size=render.tile_size,
                         chunk_tiles=render.chunk_tiles, chunk_channels=render.chunk_channels)
