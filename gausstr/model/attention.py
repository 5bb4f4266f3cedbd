"""Multi-scale deformable attention (Deformable DETR), pure PyTorch.

:func:`multi_scale_deformable_attention` is the sampling core with the signature shared by the
common implementations (mmcv's ``multi_scale_deformable_attn_pytorch``, the CUDA kernels), so it
can be checked against them. :class:`MSDeformAttn` is the attention module with the standard
parameterisation and initialisation; its parameter names and shapes are those of mmcv's
``MultiScaleDeformableAttention`` (``sampling_offsets``, ``attention_weights``, ``value_proj``,
``output_proj``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["multi_scale_deformable_attention", "msda_channel_first", "msda_gather",
           "inside_weight", "MSDeformAttn"]


def multi_scale_deformable_attention(value: Tensor, spatial_shapes: Sequence[tuple[int, int]],
                                     sampling_locations: Tensor,
                                     attention_weights: Tensor) -> Tensor:
    """Bilinearly sample every level at the given locations and sum with the given weights.

    Args:
        value: ``[B, S, heads, D]``: the levels' feature maps flattened row-major (``y`` major,
            ``x`` minor) and concatenated, ``S = sum(h_l * w_l)``.
        spatial_shapes: ``[(h_l, w_l), ...]`` of the ``L`` levels (cells), a sequence of int
            pairs or an int tensor ``[L, 2]``.
        sampling_locations: ``[B, Q, heads, L, P, 2]`` normalised ``(x, y)`` in ``[0, 1]`` of
            each level's map (0 and 1 are the map's outer edges, cell centres sit at
            ``(i + 0.5) / w``: ``align_corners=False``); outside the map the value is zero.
        attention_weights: ``[B, Q, heads, L, P]`` weights of the samples.
    Returns:
        ``[B, Q, heads * D]``: per head, the weighted sum of the sampled values (heads major).
    """
    B, S, H, D = value.shape
    return msda_channel_first(value.permute(0, 2, 3, 1).reshape(B * H, D, S), spatial_shapes,
                              sampling_locations, attention_weights)


def msda_channel_first(value: Tensor | Sequence[Tensor],
                       spatial_shapes: Sequence[tuple[int, int]], sampling_locations: Tensor,
                       attention_weights: Tensor, bias: Tensor | None = None) -> Tensor:
    """:func:`multi_scale_deformable_attention` on channel-first values: ``value [B * heads, D,
    S]`` (batch major, heads minor) or one ``[B * heads, D, h_l * w_l]`` per level; any
    strides with a unit step along the cells. Each level is a view ``[B * heads, D, h, w]``
    that ``grid_sample`` reads in place (the ``[B, S, heads, D]`` layout needs a transposed
    copy of the whole value per call).

    ``bias [heads * D]``: the result for ``value + bias`` (a value projection's bias) without
    adding it to every cell: sampling is linear, so the bias enters once per query and head,
    times the attention-weighted share of the bilinear corners that fall inside the maps
    (:func:`inside_weight`; outside cells are zero padding, the bias does not reach them).
    Returns ``[B, Q, heads * D]``."""
    B, Q, H, L, P, _ = sampling_locations.shape
    shapes = [(int(h), int(w)) for h, w in spatial_shapes]
    if len(shapes) != L:
        raise ValueError(f"{len(shapes)} spatial shapes for {L} levels of sampling locations")
    if isinstance(value, Tensor):
        BH, D, S = value.shape
        if sum(h * w for h, w in shapes) != S:
            raise ValueError(f"value has {S} cells but the spatial shapes {shapes} make "
                             f"{sum(h * w for h, w in shapes)}")
        value = value.split([h * w for h, w in shapes], dim=2)
    else:
        if len(value) != L:
            raise ValueError(f"{len(value)} value levels for {L} levels of sampling locations")
        BH, D, _ = value[0].shape
        for v, (h, w) in zip(value, shapes):
            if v.shape != (BH, D, h * w):
                raise ValueError(f"value level {tuple(v.shape)} is not [{BH}, {D}, {h * w}]")
    if BH != B * H:
        raise ValueError(f"value has {BH} (batch x head) rows, the sampling locations "
                         f"{B} x {H}")
    # [B, Q, H, L, P, *] -> [L, B * H, Q, P, *]: one small copy, then a plain view per level
    grids = (2 * sampling_locations - 1).permute(3, 0, 2, 1, 4, 5).reshape(L, BH, Q, P, 2)
    weights = attention_weights.permute(3, 0, 2, 1, 4).reshape(L, BH, 1, Q, P)
    out = None
    for lvl, (h, w) in enumerate(shapes):
        sampled = F.grid_sample(value[lvl].unflatten(2, (h, w)), grids[lvl], mode="bilinear",
                                padding_mode="zeros", align_corners=False)  # [B*H, D, Q, P]
        # the weighted sum over the P points as P - 1 adds of [B*H, D, Q] slices: a reduction
        # over a last dimension this short is much slower than the adds
        weighted = sampled * weights[lvl]
        for p in range(P):
            term = weighted[..., p]
            out = term if out is None else out + term
    out = out.view(B, H * D, Q).transpose(1, 2)
    if bias is not None:
        share = (inside_weight(sampling_locations, shapes) * attention_weights).sum((-2, -1))
        out = (out.view(B, Q, H, D) + share[..., None] * bias.view(H, D)).view(B, Q, H * D)
    return out.contiguous()


def msda_gather(value: Tensor | Sequence[Tensor], spatial_shapes: Sequence[tuple[int, int]],
                sampling_locations: Tensor, attention_weights: Tensor) -> Tensor:
    """The attention-weighted bilinear samples of the *unprojected* value, every head's points
    read from all ``C`` channels: ``[B, Q, heads, C]``.

    Sampling is linear, so ``MSDA(value @ W^T) = (per-head weighted samples of value) @ W_h^T``
    (:meth:`MSDeformAttn.forward` applies each head's rows of ``value_proj`` afterwards). The
    four bilinear corners of every point become rows of a weighted gather-sum
    (``F.embedding_bag`` with per-sample weights = bilinear weight x attention weight; corners
    outside the map get weight 0, the zero padding): no projected copy of the whole value and
    no per-channel gather. On a CPU that is much faster than projecting first for GaussTR's
    sizes, where the maps have far more cells than the queries have sampled corners (FeatUp:
    27.6k cells per view against 300 queries x 8 heads x 16 points).

    Args:
        value: one ``[B, h_l * w_l, C]`` per level (row-major cells; e.g. the NHWC view of a
            channels-last map), or the levels concatenated, ``[B, S, C]``.
        spatial_shapes: ``[(h_l, w_l), ...]``.
        sampling_locations: ``[B, Q, heads, L, P, 2]`` normalised ``(x, y)`` (as
            :func:`multi_scale_deformable_attention`).
        attention_weights: ``[B, Q, heads, L, P]``.
    Returns:
        ``[B, Q, heads, C]``.
    """
    B, Q, H, L, P, _ = sampling_locations.shape
    shapes = [(int(h), int(w)) for h, w in spatial_shapes]
    if len(shapes) != L:
        raise ValueError(f"{len(shapes)} shapes for {L} levels")
    size = torch.tensor([[w, h] for h, w in shapes], dtype=sampling_locations.dtype,
                        device=sampling_locations.device)
    # level-major pixel coordinates [L, 2, B, Q * H, P] (cell i's centre at i)
    pix = (sampling_locations.permute(3, 5, 0, 1, 2, 4) * size.view(L, 2, 1, 1, 1, 1)
           - 0.5).reshape(L, 2, B, Q * H, P)
    a = attention_weights.permute(3, 0, 1, 2, 4).reshape(L, B, Q * H, P)
    return _gather_pixels(value, shapes, pix[:, 0], pix[:, 1], a)[0].view(B, Q, H, -1)


def _gather_pixels(value: Tensor | Sequence[Tensor], shapes: list[tuple[int, int]], px: Tensor,
                   py: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
    """The core of :func:`msda_gather` on level-major pixel coordinates.

    Args:
        value: as :func:`msda_gather` (levels ``[B, h_l * w_l, C]`` or ``[B, S, C]``).
        shapes: ``[(h_l, w_l), ...]`` ints.
        px, py: ``[L, B, N, P]`` pixel coordinates of the points on their level (cells; cell
            ``i``'s centre at ``i``, so ``x = loc_x * w - 0.5``), ``N`` bags per frame (queries x
            heads).
        a: ``[L, B, N, P]`` the points' attention weights.
    Returns:
        ``(out [B * N, C], share [B, N])``: the weighted sums, and the attention-weighted share
        of the bilinear corners inside the maps (:func:`inside_weight` times the weights,
        summed over levels and points: what a constant added to every cell contributes).
    """
    L, B, N, P = px.shape
    dev, dt = px.device, px.dtype
    cat = isinstance(value, Tensor)
    cells = [h * w for h, w in shapes]
    if cat:
        if value.shape[:2] != (B, sum(cells)):
            raise ValueError(f"value {tuple(value.shape)} is not [{B}, {sum(cells)}, C] for the "
                             f"shapes {shapes}")
    else:
        if len(value) != L:
            raise ValueError(f"{len(value)} value levels for {L} levels")
        for v, (h, w) in zip(value, shapes):
            if v.shape[:2] != (B, h * w) or v.shape[-1] != value[0].shape[-1]:
                raise ValueError(f"value level {tuple(v.shape)} is not [{B}, {h * w}, "
                                 f"{value[0].shape[-1]}]")
    wl = torch.tensor([w for _, w in shapes], dtype=dt, device=dev).view(L, 1, 1, 1)
    hl = torch.tensor([h for h, _ in shapes], dtype=dt, device=dev).view(L, 1, 1, 1)
    x0, y0 = px.floor(), py.floor()
    fx, fy = px - x0, py - y0
    x1, y1 = x0 + 1, y0 + 1
    # each tap's cell clamped into the map (fmax / fmin: a NaN coordinate lands on cell 0,
    # never on an invalid row; float integers, exact) and its bilinear weight, zero where the
    # tap is off the map (the zero padding; also for an infinite or NaN coordinate)
    zero = px.new_zeros(())
    cx0, cx1 = (torch.fmin(torch.fmax(t, zero), wl - 1) for t in (x0, x1))
    cy0, cy1 = (torch.fmin(torch.fmax(t, zero), hl - 1) for t in (y0, y1))
    wx0 = torch.where(cx0 == x0, 1 - fx, zero)
    wx1 = torch.where(cx1 == x1, fx, zero)
    wy0 = torch.where(cy0 == y0, (1 - fy) * a, zero)
    wy1 = torch.where(cy1 == y1, fy * a, zero)
    # the 4 corners (y, x) = (0, 0), (0, 1), (1, 0), (1, 1) of every point: [L, B, N, P, 4]
    wts = torch.stack([wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1], -1)
    share = wts.sum((0, 3, 4))
    itype = torch.int32 if B * sum(cells) < 2**31 else torch.int64
    # the first row of each frame's level: b * h * w in the level's matrix, or b * S + start
    # in the concatenated one
    starts = [sum(cells[:i]) for i in range(L)] if cat else [0] * L
    per_b = [sum(cells)] * L if cat else cells
    row0 = (torch.tensor(starts, dtype=itype, device=dev).view(L, 1, 1, 1)
            + torch.arange(B, dtype=itype, device=dev).view(1, B, 1, 1)
            * torch.tensor(per_b, dtype=itype, device=dev).view(L, 1, 1, 1))
    wi = wl.to(itype)
    ra, rb = cy0.to(itype) * wi + row0, cy1.to(itype) * wi + row0
    xa, xb = cx0.to(itype), cx1.to(itype)
    idx = torch.stack([ra + xa, ra + xb, rb + xa, rb + xb], -1)  # [L, B, N, P, 4]
    if cat:  # one gather-sum over every level's corners, each bag's samples together
        C = value.shape[-1]
        idx = idx.permute(1, 2, 0, 3, 4).reshape(B * N, L * P * 4)
        wts = wts.permute(1, 2, 0, 3, 4).reshape(B * N, L * P * 4).to(value.dtype)
        out = F.embedding_bag(idx, value.reshape(-1, C), mode="sum", per_sample_weights=wts)
        return out, share
    out = None
    for lvl, (h, w) in enumerate(shapes):
        v = value[lvl]
        term = F.embedding_bag(idx[lvl].view(B * N, P * 4), v.reshape(B * h * w, v.shape[-1]),
                               mode="sum", per_sample_weights=wts[lvl].view(B * N, P * 4)
                               .to(v.dtype))  # [B * N, C]
        out = term if out is None else out.add_(term)
    return out, share


def inside_weight(sampling_locations: Tensor, spatial_shapes: Sequence[tuple[int, int]]) -> Tensor:
    """Bilinear weight of the corners inside the map of each sample, ``[..., L, P]`` from
    locations ``[..., L, P, 2]`` (normalised, ``align_corners=False``): 1 inside, falling to 0
    across the outer half cell; what ``grid_sample`` of a map of ones returns."""
    size = torch.tensor([[w, h] for h, w in spatial_shapes], dtype=sampling_locations.dtype,
                        device=sampling_locations.device)[:, None]  # [L, 1, 2]
    pix = sampling_locations * size - 0.5
    lo = torch.floor(pix)
    frac = pix - lo
    inside = lambda i: ((i >= 0) & (i <= size - 1)).to(pix.dtype)  # noqa: E731
    per_axis = inside(lo) * (1 - frac) + inside(lo + 1) * frac
    return per_axis[..., 0] * per_axis[..., 1]


class MSDeformAttn(nn.Module):
    """Multi-scale deformable attention with a residual connection.

    ``out = query + dropout(output_proj(MSDA(value_proj(value), ...)))`` where the sampling
    offsets and the attention weights (softmax over levels x points) are predicted from
    ``query + query_pos``; every level is sampled around the same reference point, offsets are
    in cells of each level (divided by the level's ``(w, h)``).

    Args:
        embed_dim: query width ``E``.
        num_heads, num_levels, num_points: ``heads``, ``L``, ``P``.
        value_dim: width of the value maps (default ``embed_dim``).
        dropout: dropout on the output in training.
    """

    def __init__(self, embed_dim: int = 256, num_heads: int = 8, num_levels: int = 4,
                 num_points: int = 4, value_dim: int | None = None, dropout: float = 0.1):
        super().__init__()
        for name, value in (("embed_dim", embed_dim), ("num_heads", num_heads),
                            ("num_levels", num_levels), ("num_points", num_points)):
            if value < 1:
                raise ValueError(f"{name} must be positive, got {value}")
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim {embed_dim} is not divisible by num_heads {num_heads}")
        self.embed_dim, self.num_heads = embed_dim, num_heads
        self.num_levels, self.num_points = num_levels, num_points
        self.sampling_offsets = nn.Linear(embed_dim, num_heads * num_levels * num_points * 2)
        self.attention_weights = nn.Linear(embed_dim, num_heads * num_levels * num_points)
        self.value_proj = nn.Linear(value_dim or embed_dim, embed_dim)
        self.output_proj = nn.Linear(embed_dim, embed_dim)
        self.dropout = nn.Dropout(dropout)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Deformable DETR's initialisation: zero offset weights, offset biases on a ring of
        ``num_heads`` directions growing with the point index, zero attention weights,
        Xavier-uniform value / output projections."""
        nn.init.zeros_(self.sampling_offsets.weight)
        thetas = torch.arange(self.num_heads, dtype=torch.float32) * (2.0 * math.pi / self.num_heads)
        grid = torch.stack([thetas.cos(), thetas.sin()], -1)
        grid = (grid / grid.abs().max(-1, keepdim=True)[0]).view(self.num_heads, 1, 1, 2)
        grid = grid.repeat(1, self.num_levels, self.num_points, 1)
        for i in range(self.num_points):
            grid[:, :, i, :] *= i + 1
        with torch.no_grad():
            self.sampling_offsets.bias.copy_(grid.view(-1))
        nn.init.zeros_(self.attention_weights.weight)
        nn.init.zeros_(self.attention_weights.bias)
        for lin in (self.value_proj, self.output_proj):
            nn.init.xavier_uniform_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, query: Tensor, value: Tensor, reference_points: Tensor,
                spatial_shapes: Sequence[tuple[int, int]], query_pos: Tensor | None = None) -> Tensor:
        """
        Args:
            query: ``[B, Q, E]``.
            value: ``[B, S, value_dim]``, the flattened levels (see
                :func:`multi_scale_deformable_attention`), or one ``[B, h_l * w_l,
                value_dim]`` per level (e.g. views of channels-last maps: no concatenation).
            reference_points: ``[B, Q, 2]`` normalised ``(x, y)`` in ``[0, 1]`` (same on every
                level).
            spatial_shapes: ``[(h_l, w_l), ...]``.
            query_pos: ``[B, Q, E]`` position embedding added to the query for the offsets and
                weights (not to the residual).
        Returns:
            ``[B, Q, E]``.
        """
        identity = query
        if query_pos is not None:
            query = query + query_pos
        B, Q, _ = query.shape
        H, L, P = self.num_heads, self.num_levels, self.num_points
        offsets = self.sampling_offsets(query).view(B, Q, H, L, P, 2)
        weights = self.attention_weights(query).view(B, Q, H, L * P).softmax(-1)
        weights = weights.view(B, Q, H, L, P)
        if self._sample_first(value, spatial_shapes, Q):
            shapes = [(int(h), int(w)) for h, w in spatial_shapes]
            # level-major pixel coordinates [L, B, Q * H, P] straight from the offsets (which
            # are in cells): x = ref_x * w + dx - 0.5 (cell i's centre at i)
            size = offsets.new_tensor([[w, h] for h, w in shapes]).view(L, 2, 1, 1, 1, 1)
            ref = reference_points.permute(2, 0, 1).to(offsets.dtype)[None, :, :, :, None, None]
            pix = (offsets.permute(3, 5, 0, 1, 2, 4) + (ref * size - 0.5))  # [L, 2, B, Q, H, P]
            pix = pix.reshape(L, 2, B, Q * H, P)
            a = weights.permute(3, 0, 1, 2, 4).reshape(L, B, Q * H, P)
            v0 = value if isinstance(value, Tensor) else value[0]
            dt = v0.dtype
            acc, share = _gather_pixels(value, shapes, pix[:, 0].to(dt), pix[:, 1].to(dt),
                                        a.to(dt))  # [B * Q * H, C], [B, Q * H]
            w = self.value_proj.weight.view(H, -1, acc.shape[-1])  # [H, D, C]: head h's rows
            out = torch.bmm(acc.view(B * Q, H, -1).transpose(0, 1), w.mT.to(dt))  # [H, BQ, D]
            out = out.transpose(0, 1).view(B, Q, H, -1)
            out = out + share.view(B, Q, H, 1) * self.value_proj.bias.view(H, -1).to(dt)
            return identity + self.dropout(self.output_proj(out.reshape(B, Q, -1)))
        shapes = torch.as_tensor([[int(h), int(w)] for h, w in spatial_shapes],
                                 dtype=offsets.dtype, device=offsets.device)
        normalizer = shapes.flip(-1)  # (w, h) per level
        loc = reference_points[:, :, None, None, None, :] + \
            offsets / normalizer[None, None, None, :, None, :]
        v = self.project_value(value)  # per level [B, E, h*w], without the bias
        v = [x.view(B * H, -1, x.shape[-1]) for x in v]
        dt = v[0].dtype
        out = msda_channel_first(v[0] if len(v) == 1 else v, spatial_shapes, loc.to(dt),
                                 weights.to(dt), bias=self.value_proj.bias.to(dt))
        return identity + self.dropout(self.output_proj(out))

    # "auto": sample first (msda_gather) on a CPU when the gathered rows cost less than the
    # projection of every cell (a gathered multiply-add counted as 7 matmul multiply-adds, the
    # cost ratio of the two as measured on a CPU); "gather" / "project": always that path
    sampling = "auto"

    def _sample_first(self, value, spatial_shapes, Q: int) -> bool:
        if self.sampling != "auto":
            return self.sampling == "gather"
        v0 = value if isinstance(value, Tensor) else value[0]
        if v0.device.type != "cpu":
            return False
        cells = sum(int(h) * int(w) for h, w in spatial_shapes)
        gathered = Q * self.num_heads * self.num_levels * self.num_points * 4
        return 7 * gathered < cells * self.embed_dim

    def project_value(self, value: Tensor | Sequence[Tensor]) -> list[Tensor]:
        """``value_proj``'s matrix applied to each level, written channel-first: one batched
        matmul ``W @ level^T`` per level (the transposed operand costs no copy), ``[B, E,
        h_l * w_l]`` (one ``[B, E, S]`` for a ``[B, S, value_dim]`` value). The bias is left
        out; :func:`msda_channel_first` adds it per query."""
        w = self.value_proj.weight
        if isinstance(value, Tensor):
            value = [value]
        return [torch.bmm(w.expand(x.shape[0], -1, -1), x.mT) for x in value]
