"""A frozen DINOv2 ViT (with registers), implemented here so no torch.hub code runs.

The module's state dict has exactly the key layout of facebookresearch/dinov2's
``dinov2_vitb14_reg4`` (``cls_token``, ``register_tokens``, ``pos_embed``, ``mask_token``,
``patch_embed.proj.*``, ``blocks.N.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1,
mlp.fc2, ls2.gamma}``, ``norm.*``), so the official checkpoint
``dinov2_vitb14_reg4_pretrain.pth`` loads with :func:`load_dinov2_weights`. The position
embedding (made for ``pretrained_size`` pixels) is interpolated bicubically to the input's
patch grid, as the reg4 hub models do (antialiased, no offset).

:class:`DINOv2Backbone` wraps it for GaussTR: ImageNet normalisation, no gradients, eval mode,
output = the L2-normalised patch tokens ``[N, C, h, w]``.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import GausstrError
from .weights import check_state_dict

__all__ = ["DinoVisionTransformer", "DINOv2Backbone", "load_dinov2_weights",
           "IMAGENET_MEAN", "IMAGENET_STD"]

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PatchEmbed(nn.Module):
    def __init__(self, patch_size: int, embed_dim: int):
        super().__init__()
        self.proj = nn.Conv2d(3, embed_dim, patch_size, patch_size)

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # [N, h*w, C]


class Attention(nn.Module):
    def __init__(self, dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor) -> Tensor:
        N, T, C = x.shape
        q, k, v = self.qkv(x).reshape(N, T, 3, self.num_heads, C // self.num_heads) \
            .permute(2, 0, 3, 1, 4).unbind(0)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(N, T, C))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float = 1.0):
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Block(nn.Module):
    def __init__(self, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoVisionTransformer(nn.Module):
    """DINOv2 ViT (pre-norm blocks with LayerScale, ``num_registers`` register tokens).

    Args:
        embed_dim, depth, num_heads, mlp_ratio, patch_size: the architecture (ViT-B/14: 768,
            12, 12, 4, 14).
        num_registers: register tokens (4 for the ``_reg4`` models).
        pretrained_size: the square image size (pixels) the position embedding was made for
            (518 for the official checkpoints: 37 x 37 patches).
        interpolate_antialias, interpolate_offset: the position-embedding interpolation of the
            hub models (``_reg`` models: True, 0.0; the older ones: False, 0.1).
    """

    def __init__(self, embed_dim: int = 768, depth: int = 12, num_heads: int = 12,
                 mlp_ratio: float = 4.0, patch_size: int = 14, num_registers: int = 4,
                 pretrained_size: int = 518, interpolate_antialias: bool = True,
                 interpolate_offset: float = 0.0):
        super().__init__()
        self.embed_dim, self.patch_size, self.num_registers = embed_dim, patch_size, num_registers
        self.interpolate_antialias = interpolate_antialias
        self.interpolate_offset = interpolate_offset
        n = pretrained_size // patch_size
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, n * n + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_registers, embed_dim)) \
            if num_registers else None
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim))  # unused; in the checkpoint
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, mlp_ratio) for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Random initialisation (tests; real use loads the checkpoint)."""
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def interpolate_pos_encoding(self, h: int, w: int) -> Tensor:
        """Position embedding for an ``h x w`` patch grid: ``[1, 1 + h*w, C]`` (bicubic)."""
        pos = self.pos_embed
        N = pos.shape[1] - 1
        M = int(math.sqrt(N))
        if M * M != N:
            raise GausstrError(f"pos_embed has {N} patch positions, not a square grid")
        if h == M and w == M:
            return pos
        patch = pos[:, 1:].float().reshape(1, M, M, -1).permute(0, 3, 1, 2)
        if self.interpolate_offset:
            sf = ((h + self.interpolate_offset) / M, (w + self.interpolate_offset) / M)
            patch = F.interpolate(patch, scale_factor=sf, mode="bicubic",
                                  antialias=self.interpolate_antialias)
        else:
            patch = F.interpolate(patch, size=(h, w), mode="bicubic",
                                  antialias=self.interpolate_antialias)
        patch = patch.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([pos[:, :1].float(), patch], dim=1).to(pos.dtype)

    def forward_features(self, x: Tensor) -> Tensor:
        """``x [N, 3, H, W]`` (normalised images, ``H, W`` multiples of the patch) ->
        normed tokens ``[N, 1 + registers + h*w, C]``."""
        N, _, H, W = x.shape
        p = self.patch_size
        if H % p or W % p:
            raise GausstrError(f"image size {H}x{W} is not a multiple of the ViT patch size {p}; "
                               "set data.image_size to multiples of it")
        h, w = H // p, W // p
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(N, -1, -1), t], dim=1)
        t = t + self.interpolate_pos_encoding(h, w)
        if self.register_tokens is not None:
            t = torch.cat([t[:, :1], self.register_tokens.expand(N, -1, -1), t[:, 1:]], dim=1)
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)

    def forward(self, x: Tensor) -> Tensor:
        """``x [N, 3, H, W]`` normalised images -> patch tokens ``[N, C, H/p, W/p]`` (normed by
        the final LayerNorm, not L2-normalised)."""
        N, _, H, W = x.shape
        t = self.forward_features(x)[:, 1 + self.num_registers:]
        return t.transpose(1, 2).reshape(N, self.embed_dim, H // self.patch_size,
                                         W // self.patch_size)


def _unwrap_state_dict(obj) -> dict:
    if isinstance(obj, dict):
        for k in ("model", "state_dict", "teacher"):
            if k in obj and isinstance(obj[k], dict) and "pos_embed" not in obj:
                return _unwrap_state_dict(obj[k])
        return obj
    raise GausstrError(f"DINOv2 checkpoint holds a {type(obj).__name__}, not a state dict")


def load_dinov2_weights(vit: DinoVisionTransformer, source: str | Path | dict) -> None:
    """Load a facebookresearch/dinov2 state dict (a file path or a dict) into ``vit``, strictly.

    Accepts a bare state dict or one wrapped under ``model`` / ``state_dict`` / ``teacher``;
    a ``backbone.`` prefix on every key is stripped. A missing key, an unexpected key or a
    shape mismatch raises :class:`GausstrError` naming the key.
    """
    if isinstance(source, dict):
        sd, where = source, "state dict"
    else:
        path = Path(source)
        if not path.is_file():
            raise GausstrError(f"DINOv2 checkpoint not found: {path} (download "
                               "dinov2_vitb14_reg4_pretrain.pth from facebookresearch/dinov2 and "
                               "set model.vit.checkpoint to its path; model.vit.checkpoint= "
                               "(empty) builds a random ViT)")
        try:
            sd = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # noqa: BLE001 - any unreadable file is the user's to fix
            raise GausstrError(f"cannot read DINOv2 checkpoint {path}: {e}") from None
        where = str(path)
    sd = _unwrap_state_dict(sd)
    if sd and all(k.startswith("backbone.") for k in sd):
        sd = {k[len("backbone."):]: v for k, v in sd.items()}
    check_state_dict(vit.state_dict(), sd, f"DINOv2 checkpoint {where}",
                     "expected facebookresearch/dinov2's dinov2_vitb14_reg4 key layout; check "
                     "that model.vit.* matches the checkpoint")
    vit.load_state_dict(sd, strict=True)


class DINOv2Backbone(nn.Module):
    """Frozen DINOv2 feature extractor: images in [0, 1] -> L2-normalised patch tokens.

    The ViT is in eval mode and without gradients whatever the parent's mode; its parameters
    have ``requires_grad = False`` (not trainable, excluded from optimisers).
    """

    def __init__(self, vit: DinoVisionTransformer):
        super().__init__()
        self.vit = vit
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        for p in self.vit.parameters():
            p.requires_grad_(False)
        self.vit.eval()

    def train(self, mode: bool = True):
        super().train(mode)
        self.vit.eval()
        return self

    @property
    def patch_size(self) -> int:
        return self.vit.patch_size

    @torch.no_grad()
    def forward(self, images: Tensor) -> Tensor:
        """``images [N, 3, H, W]`` RGB in [0, 1] -> ``[N, C, H/p, W/p]`` unit-norm features."""
        x = (images.to(self.mean.dtype) - self.mean) / self.std
        return F.normalize(self.vit(x), dim=1)
