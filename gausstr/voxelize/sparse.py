"""The voxelizer's outputs at chosen voxels only (:func:`voxelize_at`).

A loss that reads a few of the grid's voxels (the 3D loss reads the lifted occupied and free
voxels of a frame, a few per cent of an Occ3D grid) needs the density and features there, not
the whole grid. :func:`voxelize_at` gives exactly what :func:`gausstr.voxelize.voxelize` gives
at those voxels -- the same 3-sigma boxes (:func:`gausstr.voxelize.gaussian_boxes`), the same
``Sigma^-1 = W^T W`` (:func:`gausstr.voxelize.inverse_cholesky`, float64), the same
``eps`` -- from every Gaussian-voxel pair of the chosen voxels, so its cost grows with the
chosen voxels' pairs, not the grid's.

Pairs are found per grid column ``(x, y)``: each Gaussian meets the columns of its box, and in
each column the chosen voxels inside its z-range are one run of the sorted voxel ids (their
ends from a table of each id's rank among the chosen ones, or binary searches on a huge
grid), so nothing is enumerated per box voxel. The per-pair weights are plain torch ops; the
sums over pairs (per voxel in the forward, per Gaussian in the backward) are sparse matrix
products with hand-written gradients (:class:`_PairSums`), so no ``[pairs, C]`` tensor is
made.
"""

from __future__ import annotations

import warnings
from typing import Sequence

import torch
from torch import Tensor

from ..classes import OCC3D_RANGE
from ..errors import GausstrError
from . import DENSITY_EPS, _check_inputs, gaussian_boxes, grid_shape, inverse_cholesky

__all__ = ["voxelize_at"]

_PAIR_CHUNK = 1 << 22  # Gaussian-column pairs expanded at a time (bounds the index memory)
_RANK_TABLE_MAX = 1 << 24  # voxels of the largest grid whose id -> rank table is built


def voxelize_at(means: Tensor, covariances: Tensor, opacities: Tensor,
                features: Tensor | None, voxels: Tensor,
                vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
                eps: float = DENSITY_EPS) -> tuple[Tensor, Tensor | None]:
    """Density and density-weighted mean features of one frame's Gaussians at ``voxels``.

    Args:
        means: ``[N, 3]`` centres (metres, the frame of ``vol_range``).
        covariances: ``[N, 3, 3]`` symmetric positive definite (metres^2; symmetrised).
        opacities: ``[N]``.
        features: ``[N, C]`` or None.
        voxels: ``[K]`` int64 flat voxel ids ``(x * Y + y) * Z + z`` of the grid
            ``grid_shape(vol_range, voxel_size)`` (any order; a repeated id gets the same
            values at each of its positions).
        vol_range, voxel_size, eps: as :func:`gausstr.voxelize.voxelize`.
    Returns:
        ``density [K]`` and ``features [K, C]`` (None without features), in the dtype of
        ``means``: ``voxelize(...)[0].reshape(-1)[voxels]`` and the same rows of its features,
        up to float rounding (the pairs are summed in another order). Differentiable w.r.t.
        means, covariances, opacities and features.
    """
    _check_inputs(means[None], covariances[None], opacities[None],
                  None if features is None else features[None])
    X, Y, Z = grid_shape(vol_range, voxel_size)
    dev = means.device
    dt = means.dtype if means.dtype in (torch.float32, torch.float64) else torch.float32
    voxels = voxels.to(dev, torch.int64).reshape(-1)
    K, N = voxels.numel(), means.shape[0]
    C = 0 if features is None else features.shape[-1]
    if K and (int(voxels.min()) < 0 or int(voxels.max()) >= X * Y * Z):
        raise GausstrError(f"voxelize_at: voxel ids must be in [0, {X * Y * Z}) for the grid "
                           f"{X}x{Y}x{Z}, got [{int(voxels.min())}, {int(voxels.max())}]")
    i_lo, i_hi, valid = gaussian_boxes(means, covariances, vol_range, voxel_size)
    idx = valid.nonzero().squeeze(1)
    pair_v, pair_g, offset = _pairs(voxels, i_lo[idx], i_hi[idx], (X, Y, Z))
    if pair_v.numel() == 0:
        return (means.new_zeros(K, dtype=dt),
                None if features is None else means.new_zeros(K, C, dtype=dt))
    # the Gaussians that meet a chosen voxel: their set-up only (pair_g stays sorted)
    used, pair_g = torch.unique_consecutive(pair_g, return_inverse=True)
    g = idx[used]
    cov = _take(covariances, g).to(torch.float64)
    W = inverse_cholesky(0.5 * (cov + cov.transpose(-1, -2)), g, N).to(dt)  # [G, 3, 3]
    lo = torch.tensor([float(v) for v in vol_range[:3]], dtype=torch.float64, device=dev)
    # offsets from each Gaussian's first box voxel centre (float32 keeps its precision far
    # from the origin), then the voxel's whole-voxel steps from it
    first = (lo + (i_lo[g].to(torch.float64) + 0.5) * float(voxel_size))
    c = (first - _take(means, g).to(torch.float64)).to(dt)  # [G, 3]
    step = offset.to(dt) * float(voxel_size)  # [P, 3] metres
    o = _take(opacities, g).to(dt)
    f = None if features is None else _take(features, g).to(dt)
    with torch.autocast(dev.type, enabled=False):  # (no sparse bfloat16 / float16 products)
        density, num = _PairSums.apply(W, c, o, f, pair_v, pair_g, step, K)
        if features is None:
            return density, None
        ok = density >= eps
        fout = torch.where(ok[:, None], num / density.clamp_min(eps)[:, None], 0.0)
    return density, fout


class _PairSums(torch.autograd.Function):
    """``density [K] = sum_p w_p`` and ``num [K, C] = sum_p w_p f_g`` over the pairs ``p =
    (voxel v, Gaussian g)`` at each voxel, ``w_p = o_g exp(-0.5 |W_g d_p|^2)``, ``d_p = c_g +
    step_p`` (the voxel centre minus the mean, metres), with hand-written gradients to ``W
    [G, 3, 3]`` (lower triangular), ``c [G, 3]``, ``o [G]`` and ``f [G, C]``.

    The sums over pairs are sparse matrix products: ``S [K, G]`` (rows by voxel, the pairs
    sorted by voxel) times ``f`` in the forward, ``S^T`` (the pairs in Gaussian order, as
    :func:`_pairs` lists them) times the output gradient for ``f``'s, and the per-pair
    ``<f_g, dL/dnum_v>`` the backward needs as one sampled product on ``S^T``'s pattern; none
    of them materialises a ``[pairs, C]`` tensor."""

    @staticmethod
    def forward(ctx, W, c, o, f, pair_v, pair_g, step, K):
        G, P = W.shape[0], pair_v.numel()
        q, e = _pair_exponent(W, c, pair_g, step)
        w = _take(o, pair_g) * e  # [P]
        density = w.new_zeros(K).index_add_(0, pair_v, w)
        num = None
        St = _csr(pair_g, pair_v, w, G, K)  # [G, K], the pairs as listed (Gaussian order)
        if f is not None:
            order = torch.argsort(pair_v, stable=True)
            S = _csr(pair_v[order], pair_g[order], w[order], K, G)  # [K, G]
            num = torch.sparse.mm(S, f)
        ctx.save_for_backward(W, c, o, f, pair_v, pair_g, step, q, e, w)
        ctx.St, ctx.P = St, P
        return density, num

    @staticmethod
    def backward(ctx, g_density, g_num):
        W, c, o, f, pair_v, pair_g, step, q, e, w = ctx.saved_tensors
        G = W.shape[0]
        with torch.autocast(W.device.type, enabled=False):
            gw = (w.new_zeros(ctx.P) if g_density is None
                  else _take(g_density.to(w.dtype), pair_v))  # dL/dw_p [P]
            g_f = None
            if f is not None and g_num is not None:
                g_num = g_num.to(w.dtype).contiguous()
                pattern = _csr(pair_g, pair_v, torch.zeros_like(w), G, ctx.St.shape[1])
                fg = torch.sparse.sampled_addmm(pattern, f, g_num.t(), beta=0.0)
                gw = gw + fg.values()  # + <f_g, dL/dnum_v>
                g_f = torch.sparse.mm(ctx.St, g_num) if ctx.needs_input_grad[3] else None
            # sums over each Gaussian's pairs (consecutive): one sparse [G, P] product each
            R = _csr(pair_g, torch.arange(ctx.P, device=w.device), torch.ones_like(w), G,
                     ctx.P)
            g_o = torch.sparse.mm(R, (gw * e)[:, None])[:, 0]
            gq = (-gw * w)[:, None] * q  # dL/dq_p [P, 3]
            d = _take(c, pair_g) + step
            # dL/dW_ij = sum_p gq_i d_j (j <= i); dL/dc_g = W_g^T sum_p gq_p
            outer = (gq[:, :, None] * d[:, None, :]).view(-1, 9)
            g_W = torch.sparse.mm(R, outer).view(G, 3, 3).tril()
            g_q = torch.sparse.mm(R, gq)
            g_c = (W.transpose(1, 2) @ g_q[:, :, None])[:, :, 0]
        return g_W, g_c, g_o, g_f, None, None, None, None


def _pair_exponent(W: Tensor, c: Tensor, pair_g: Tensor, step: Tensor) -> tuple[Tensor, Tensor]:
    """``(q [P, 3] = W_g d_p, e [P] = exp(-0.5 |q|^2))`` with ``d_p = c_g + step_p``; ``W``
    lower triangular, used entry by entry (no per-pair 3x3 product)."""
    d = _take(c, pair_g) + step
    r, cc = torch.tril_indices(3, 3, device=W.device)
    wl = _take(W[:, r, cc], pair_g)  # [P, 6]: w00, w10, w11, w20, w21, w22
    q0 = wl[:, 0] * d[:, 0]
    q1 = wl[:, 1] * d[:, 0] + wl[:, 2] * d[:, 1]
    q2 = wl[:, 3] * d[:, 0] + wl[:, 4] * d[:, 1] + wl[:, 5] * d[:, 2]
    q = torch.stack([q0, q1, q2], 1)
    e = torch.exp(-0.5 * (q0 * q0 + q1 * q1 + q2 * q2))
    return q, e


def _csr(rows: Tensor, cols: Tensor, values: Tensor, n_rows: int, n_cols: int) -> Tensor:
    """A ``[n_rows, n_cols]`` sparse CSR matrix of entries ``values`` at ``(rows, cols)``,
    ``rows`` sorted (repeated entries kept: a product sums them)."""
    crow = torch.zeros(n_rows + 1, dtype=torch.int64, device=rows.device)
    crow[1:] = torch.bincount(rows, minlength=n_rows).cumsum(0)
    with warnings.catch_warnings():  # (torch warns that sparse CSR support is in beta)
        warnings.simplefilter("ignore")
        return torch.sparse_csr_tensor(crow, cols, values, (n_rows, n_cols))


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """``x[idx]`` along dim 0 by ``index_select``, whose backward (``index_add_``) adds in a
    fixed order; advanced indexing's backward (``index_put_`` accumulating) adds in an order
    that depends on thread scheduling on CPU, so gradients would not repeat bit for bit."""
    return x.index_select(0, idx)


def _pairs(voxels: Tensor, i_lo: Tensor, i_hi: Tensor, shape
           ) -> tuple[Tensor, Tensor, Tensor]:
    """``(pair_v [P], pair_g [P], offset [P, 3])`` int64: every (chosen voxel, Gaussian) pair
    with the voxel inside the Gaussian's box ``i_lo..i_hi [G, 3]`` (inclusive voxel indices),
    listed by Gaussian (``pair_g`` non-decreasing); ``pair_v`` indexes ``voxels``, ``offset``
    is the voxel's index minus the box's first (``i_lo``) on each axis."""
    X, Y, Z = shape
    dev = voxels.device
    e = torch.zeros(0, dtype=torch.int64, device=dev)
    if voxels.numel() == 0 or i_lo.shape[0] == 0:
        return e, e, e.view(0, 3)
    # rank(id): how many chosen voxels have a smaller id (a table over the grid when it is
    # not huge, else binary searches in the sorted ids)
    sv, order = torch.sort(voxels)  # by column, then z
    if X * Y * Z <= _RANK_TABLE_MAX:
        table = torch.zeros(X * Y * Z + 1, dtype=torch.int64, device=dev)
        table[1:] = torch.bincount(sv, minlength=X * Y * Z).cumsum(0)

        def rank(ids):
            return table.index_select(0, ids)
    else:
        def rank(ids):
            return torch.searchsorted(sv, ids)
    nx = i_hi[:, 0] - i_lo[:, 0] + 1
    ny = i_hi[:, 1] - i_lo[:, 1] + 1
    nz = i_hi[:, 2] - i_lo[:, 2] + 1
    base = (i_lo[:, 0] * Y + i_lo[:, 1]) * Z + i_lo[:, 2]  # [G] the box's first voxel id
    ncol = nx * ny  # [G] columns of each box
    ends = ncol.cumsum(0)
    per = torch.stack([base, ny, nz, ends - ncol], 1)  # [G, 4] what a column needs
    out_v, out_g, out_o = [], [], []
    # Gaussians in chunks of at most _PAIR_CHUNK Gaussian-column pairs
    g0, G = 0, i_lo.shape[0]
    while g0 < G:
        start = int(ends[g0 - 1]) if g0 else 0
        g1 = max(g0 + 1, int(torch.searchsorted(ends, start + _PAIR_CHUNK, right=True)))
        g1 = min(g1, G)
        gc = torch.repeat_interleave(torch.arange(g0, g1, device=dev), ncol[g0:g1])
        pc = per.index_select(0, gc)  # [Q, 4] per column of a box
        r = torch.arange(start, start + gc.numel(), device=dev) - pc[:, 3]  # column in the box
        ox = torch.div(r, pc[:, 1], rounding_mode="floor")
        oy = r - ox * pc[:, 1]
        first = pc[:, 0] + ox * (Y * Z) + oy * Z  # the column's first voxel id in the box
        # the chosen voxels of the column inside the box's z-range: sorted positions [a, a + n)
        a = rank(first)
        n = rank(first + pc[:, 2]) - a
        src = torch.repeat_interleave(n)  # [P] the column of each pair
        if src.numel():
            pos = (a - (n.cumsum(0) - n)).index_select(0, src) + torch.arange(
                src.numel(), device=dev)  # each pair's position in the sorted ids
            out_v.append(order.index_select(0, pos))
            out_g.append(gc.index_select(0, src))
            out_o.append(torch.stack([ox.index_select(0, src), oy.index_select(0, src),
                                      sv.index_select(0, pos) - first.index_select(0, src)], 1))
        g0 = g1
    if not out_v:
        return e, e, e.view(0, 3)
    return torch.cat(out_v), torch.cat(out_g), torch.cat(out_o)
