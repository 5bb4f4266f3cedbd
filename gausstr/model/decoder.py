"""The Gaussian Transformer decoder: deformable cross-attention into the query's own view,
self-attention, FFN, each residual + post-norm; iterative reference-point refinement.

Parameter names and shapes follow the authors' model (``layers.N.{cross_attn, self_attn.attn,
ffn.layers, norms}``, ``ref_point_head.layers``, ``norm``), so their weights map 1:1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .attention import MSDeformAttn

__all__ = ["MLP", "sine_encoding", "inverse_sigmoid", "SelfAttention", "FFN", "DecoderLayer",
           "GaussTRDecoder"]


class MLP(nn.Module):
    """``num_layers`` linear layers with ReLU between: ``layers.0 .. layers.{n-1}``.

    Default hidden width is ``4 x in_dim``, default output width ``in_dim``.
    """

    def __init__(self, in_dim: int, hidden_dim: int | None = None, out_dim: int | None = None,
                 num_layers: int = 2):
        super().__init__()
        hidden_dim = hidden_dim or 4 * in_dim
        out_dim = out_dim or in_dim
        dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))

    def forward(self, x: Tensor) -> Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x)
            if i < len(self.layers) - 1:
                x = torch.relu(x)
        return x


def inverse_sigmoid(x: Tensor, eps: float = 1e-5) -> Tensor:
    """``log(x / (1 - x))`` with ``x`` clamped to ``[eps, 1 - eps]`` (mmdet's form)."""
    x = x.clamp(0, 1)
    return torch.log(x.clamp(min=eps) / (1 - x).clamp(min=eps))


def sine_encoding(coords: Tensor, num_feats: int = 128, temperature: float = 10000.0,
                  scale: float = 2 * math.pi) -> Tensor:
    """Sine position encoding of normalised 2D points (DINO's ``coordinate_to_encoding``).

    Args:
        coords: ``[..., 2]`` normalised ``(x, y)`` in [0, 1].
    Returns:
        ``[..., 2 * num_feats]``: ``(enc(y), enc(x))``, each interleaving sin / cos of
        ``coord * scale / temperature^(2 floor(i / 2) / num_feats)``.
    """
    dim_t = torch.arange(num_feats, dtype=torch.float32, device=coords.device)
    dim_t = temperature ** (2 * torch.div(dim_t, 2, rounding_mode="floor") / num_feats)
    out = []
    for c in (coords[..., 1], coords[..., 0]):
        pos = (c.float() * scale)[..., None] / dim_t
        out.append(torch.stack((pos[..., 0::2].sin(), pos[..., 1::2].cos()), dim=-1).flatten(-2))
    return torch.cat(out, dim=-1).to(coords.dtype)


class SelfAttention(nn.Module):
    """Multi-head self-attention with residual; the position embedding is added to the queries
    and keys, not the values. ``attn`` is an ``nn.MultiheadAttention`` (packed ``in_proj``)."""

    def __init__(self, embed_dim: int, num_heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(embed_dim, num_heads, dropout=0.0, batch_first=True)

    def forward(self, x: Tensor, pos: Tensor | None = None) -> Tensor:
        """``x, pos [N, Q, E]`` -> ``[N, Q, E]``."""
        qk = x if pos is None else x + pos
        return x + self.attn(qk, qk, x, need_weights=False)[0]


class FFN(nn.Module):
    """``x + Linear(ReLU(Linear(x)))`` (``layers.0.0`` and ``layers.1``, as mmcv's FFN)."""

    def __init__(self, embed_dim: int, hidden_dim: int):
        super().__init__()
        self.layers = nn.Sequential(nn.Sequential(nn.Linear(embed_dim, hidden_dim), nn.ReLU()),
                                    nn.Linear(hidden_dim, embed_dim))

    def forward(self, x: Tensor) -> Tensor:
        """``x [..., E]`` -> ``[..., E]``. The ReLU and the residual add run in place on the
        linear layers' fresh outputs (neither's backward needs what they overwrite; the add
        out of place when it would promote, e.g. a half output under autocast)."""
        h = torch.relu_(self.layers[0][0](x))
        y = self.layers[1](h)
        return y.add_(x) if y.dtype == torch.promote_types(y.dtype, x.dtype) else x + y


class DecoderLayer(nn.Module):
    """cross-attn -> LN -> self-attn -> LN -> FFN -> LN (each sub-layer residual).

    ``num_heads`` is the deformable cross-attention's head count, ``self_attn_heads`` the
    self-attention's (the authors configure the two separately; None: ``num_heads``).
    """

    def __init__(self, embed_dim: int, num_heads: int, num_levels: int, num_points: int,
                 ffn_dim: int, dropout: float, value_dim: int | None = None,
                 self_attn_heads: int | None = None):
        super().__init__()
        self.cross_attn = MSDeformAttn(embed_dim, num_heads, num_levels, num_points,
                                       value_dim=value_dim, dropout=dropout)
        self.self_attn = SelfAttention(embed_dim, self_attn_heads or num_heads)
        self.ffn = FFN(embed_dim, ffn_dim)
        self.norms = nn.ModuleList(nn.LayerNorm(embed_dim) for _ in range(3))

    def forward(self, query: Tensor, query_pos: Tensor, value, reference_points: Tensor,
                spatial_shapes: Sequence[tuple[int, int]], num_views: int,
                global_self_attention: bool = False) -> Tensor:
        """
        Args:
            query, query_pos: ``[B*V, Q, E]``.
            value: ``[B*V, S, value_dim]`` the view's flattened pyramid (or its levels).
            reference_points: ``[B*V, Q, 2]`` in [0, 1].
            num_views: ``V`` (for the frame-wide self-attention).
            global_self_attention: self-attention over all ``V*Q`` queries of a frame instead
                of the ``Q`` queries of each view.
        """
        q = self.norms[0](self.cross_attn(query, value, reference_points, spatial_shapes,
                                          query_pos=query_pos))
        if global_self_attention:
            N, Q, E = q.shape
            q = self.self_attn(q.reshape(N // num_views, num_views * Q, E),
                               query_pos.reshape(N // num_views, num_views * Q, E)).reshape(N, Q, E)
        else:
            q = self.self_attn(q, query_pos)
        q = self.norms[1](q)
        return self.norms[2](self.ffn(q))


class GaussTRDecoder(nn.Module):
    """Stack of :class:`DecoderLayer` with iterative reference-point refinement.

    Layer ``i`` attends around ``ref_i``; ``delta = reg_branches[i](query)`` (on the layer's
    un-normed output) refines it to ``sigmoid(delta[..., :2] + inverse_sigmoid(ref_i))``, passed
    on *detached* as ``ref_{i+1}``. The query position of every layer is
    ``ref_point_head(sine_encoding(ref_i))``. Every layer's output goes through the shared
    final LayerNorm ``norm``.

    ``num_heads``: heads of the deformable cross-attention; ``self_attn_heads``: heads of the
    self-attention (None: ``num_heads``).
    """

    def __init__(self, num_layers: int = 3, embed_dim: int = 256, num_heads: int = 8,
                 num_levels: int = 4, num_points: int = 4, ffn_dim: int = 2048,
                 dropout: float = 0.1, value_dim: int | None = None,
                 global_self_attention: bool = False, self_attn_heads: int | None = None):
        super().__init__()
        self.layers = nn.ModuleList(
            DecoderLayer(embed_dim, num_heads, num_levels, num_points, ffn_dim, dropout,
                         value_dim, self_attn_heads)
            for _ in range(num_layers))
        self.pos_feats = embed_dim // 2  # 128 per axis for the paper's 256
        self.ref_point_head = MLP(2 * self.pos_feats, embed_dim, embed_dim, 2)
        self.norm = nn.LayerNorm(embed_dim)
        self.global_self_attention = global_self_attention
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable DETR's initialisation: Xavier-uniform for every weight matrix of the
        decoder, then the deformable attentions' own scheme."""
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)
        for m in self.modules():
            if isinstance(m, MSDeformAttn):
                m.reset_parameters()

    def forward(self, query: Tensor, value, reference_points: Tensor,
                spatial_shapes: Sequence[tuple[int, int]], reg_branches: Sequence[nn.Module],
                num_views: int) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
        """
        Args:
            query: ``[B*V, Q, E]`` initial queries.
            value: ``[B*V, S, value_dim]`` flattened pyramid of each view, or its levels
                ``[B*V, h_l * w_l, value_dim]`` (see :class:`MSDeformAttn`).
            reference_points: ``[B*V, Q, 2]`` initial points in [0, 1].
            reg_branches: one regression MLP per layer (``E -> 3``: du, dv, dd).
        Returns:
            ``(hidden, refined, deltas)``, one entry per layer: ``hidden [B*V, Q, E]`` the normed
            outputs, ``refined [B*V, Q, 2]`` the refined points, *detached* as the authors'
            decoder hands them on (no gradient reaches the decoder's regression through the
            points), ``deltas [B*V, Q, 3]`` the regression outputs on the un-normed outputs
            (with their graph: ``dd`` is used when the head does not regress again).
        """
        hidden, refined, deltas = [], [], []
        ref = reference_points
        for layer, reg in zip(self.layers, reg_branches):
            pos = self.ref_point_head(sine_encoding(ref, self.pos_feats))
            query = layer(query, pos, value, ref, spatial_shapes, num_views,
                          self.global_self_attention)
            delta = reg(query)
            new_ref = (delta[..., :2] + inverse_sigmoid(ref)).sigmoid()
            ref = new_ref.detach()
            hidden.append(self.norm(query))
            refined.append(ref)
            deltas.append(delta)
        return hidden, refined, deltas
