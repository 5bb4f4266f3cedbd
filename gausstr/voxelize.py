"""Exact, chunked, differentiable voxelization of 3D Gaussians into a dense grid.

Every Gaussian ``g`` (centre ``mu``, covariance ``Sigma``, opacity ``o``) adds

    o * exp(-0.5 * (x - mu)^T Sigma^-1 (x - mu))

to the centres ``x = lo + (i + 0.5) * s`` of the voxels inside its 3-sigma box, and the voxel's
feature is the density-weighted mean of the Gaussians' features. The box is, per axis
(``sigma = sqrt(diag Sigma)``, ``clamp`` to ``[lo, hi]`` of the volume, ``n`` voxels on the axis)::

    i_lo = floor((clamp(mu - 3 sigma) - lo) / s)
    i_hi = min(floor((clamp(mu + 3 sigma) - lo) / s), n - 1)

both inclusive. The upper index is clipped to ``n - 1`` because a bound clamped to the max face
``hi`` lands on ``floor((hi - lo) / s) = n``, one past the last voxel (this is what the reference's
Python slice ``i_lo:i_hi + 1`` does implicitly). A Gaussian whose box misses the half-open volume
``[lo, hi)`` on any axis (``mu + 3 sigma < lo`` or ``mu - 3 sigma >= hi``) contributes nothing.
Each Gaussian covers its *whole* box with the full anisotropic Gaussian (no fixed neighbourhood).

Implementation. Forward (details above ``_Blocks``): the grid is cut into blocks of 8 y-rows
x all Z of one (b, x); each Gaussian meets ``nx * ntiles`` blocks ("pieces"); pieces are
sorted by block (a sort over ~P = 1/16 of the pairs), blocks batched by piece count, and
each batch evaluates the exact exponent densely over its blocks' voxels, ``[TY * Z, n]``, and
multiplies it with the pieces' ``[n, C + 1]`` of (opacity * feature, opacity): one batched
matmul gives feature numerators and densities together, each block is normalised and
written once. Backward (details above ``_Plan``): a Gaussian's box is enumerated as
``nx * ny`` z-columns, along which the exponent is a quadratic in the z offset, cut into
chunks whose working memory stays under ``memory_cap_mb`` (:func:`plan_chunks`; a huge
Gaussian simply spans several chunks), and recomputed chunk by chunk (analytic gradients),
so gradients to means, covariances, opacities and features cost no stored per-pair memory.
Both respect ``memory_cap_mb`` (a block with more pieces than fit is split). Plain torch
ops, the same code on CPU and CUDA (the CUDA path is covered by a ``cuda``-marked test that
could not run where this was written).
Per-Gaussian set-up (box, Cholesky factor of ``Sigma``) runs in float64; the per-pair work runs
in the input's dtype, with offsets taken relative to each box's first voxel so that float32
keeps its precision far from the origin.
"""

from __future__ import annotations

import bisect
import math
from typing import Sequence

import torch
from torch import Tensor

from .classes import OCC3D_RANGE
from .errors import GausstrError

__all__ = [
    "voxelize", "filter_gaussians", "grid_shape", "voxel_centers", "gaussian_boxes",
    "plan_chunks", "column_bytes", "DENSITY_EPS",
]

DENSITY_EPS = 1e-6  # voxels with a density below this get feature 0
_SIGMAS = 3.0  # half-width of the box in standard deviations


def grid_shape(vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4
               ) -> tuple[int, int, int]:
    """Number of voxels ``(X, Y, Z)`` of ``vol_range = (x0, y0, z0, x1, y1, z1)`` (metres) at
    ``voxel_size`` (metres); ``(200, 200, 16)`` for Occ3D."""
    if len(vol_range) != 6:
        raise GausstrError(f"vol_range must be 6 numbers (x_min, y_min, z_min, x_max, y_max, "
                           f"z_max), got {list(vol_range)}")
    if not voxel_size > 0:
        raise GausstrError(f"voxel_size must be > 0 metres, got {voxel_size}")
    shape = []
    for a in range(3):
        n = (float(vol_range[a + 3]) - float(vol_range[a])) / float(voxel_size)
        if n < 0.5:
            raise GausstrError(f"vol_range {list(vol_range)} is empty on axis {'xyz'[a]}")
        shape.append(int(round(n)))
    return tuple(shape)


def voxel_centers(vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
                  device=None, dtype=torch.float32) -> Tensor:
    """``[X, Y, Z, 3]`` voxel centres ``lo + (i + 0.5) * voxel_size`` (metres)."""
    shape = grid_shape(vol_range, voxel_size)
    axes = [float(vol_range[a]) + (torch.arange(shape[a], device=device, dtype=torch.float64)
                                   + 0.5) * float(voxel_size) for a in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).to(dtype)


def gaussian_boxes(means: Tensor, covariances: Tensor, vol_range: Sequence[float] = OCC3D_RANGE,
                   voxel_size: float = 0.4) -> tuple[Tensor, Tensor, Tensor]:
    """3-sigma voxel boxes of Gaussians (see the module docstring for the exact rule).

    Args:
        means: ``[..., 3]`` centres (metres).
        covariances: ``[..., 3, 3]`` (metres^2); only the diagonal is used.
    Returns:
        ``(i_lo [..., 3] int64, i_hi [..., 3] int64, valid [...] bool)``: inclusive voxel index
        ranges per axis, and whether the box meets the volume at all.
    """
    shape = grid_shape(vol_range, voxel_size)
    m = means.detach().double()
    sigma = covariances.detach().double().diagonal(dim1=-2, dim2=-1).clamp_min(0).sqrt()
    lo = torch.tensor([float(v) for v in vol_range[:3]], dtype=torch.float64, device=m.device)
    hi = torch.tensor([float(v) for v in vol_range[3:]], dtype=torch.float64, device=m.device)
    n = torch.tensor(shape, dtype=torch.int64, device=m.device)
    a = m - _SIGMAS * sigma
    b = m + _SIGMAS * sigma
    valid = ((b >= lo) & (a < hi)).all(-1)
    a = torch.maximum(torch.minimum(a, hi), lo)
    b = torch.maximum(torch.minimum(b, hi), lo)
    i_lo = torch.floor((a - lo) / float(voxel_size)).long()
    i_hi = torch.floor((b - lo) / float(voxel_size)).long()
    i_lo = torch.minimum(i_lo, n - 1)
    i_hi = torch.minimum(i_hi, n - 1)
    return i_lo, i_hi, valid


def filter_gaussians(means: Tensor, covariances: Tensor, opacities: Tensor,
                     vol_range: Sequence[float] = OCC3D_RANGE, min_opacity: float = 0.6,
                     min_scale: float = 1.5e-2) -> Tensor:
    """The Talk2DINO config's pre-filter: keep Gaussians with ``opacity > min_opacity``, centre
    inside the volume (``lo <= mu <= hi`` on every axis) and ``6 * min(diag Sigma) > min_scale``.

    Args:
        means ``[B, N, 3]`` (metres), covariances ``[B, N, 3, 3]`` (metres^2), opacities ``[B, N]``.
    Returns:
        ``[B, N]`` bool, True for the Gaussians kept.
    """
    lo = means.new_tensor([float(v) for v in vol_range[:3]])
    hi = means.new_tensor([float(v) for v in vol_range[3:]])
    m = means.detach()
    inside = ((m >= lo) & (m <= hi)).all(-1)
    diag_min = covariances.detach().diagonal(dim1=-2, dim2=-1).amin(-1)
    return (opacities.detach() > min_opacity) & inside & (6.0 * diag_min > min_scale)


# ------------------------------------------------------------------------------ chunk planning


def column_bytes(Z: int, num_channels: int, element_size: int = 4, backward: bool = False) -> int:
    """Upper bound of the working memory (bytes) one z-column (one Gaussian at one (x, y) of
    its box, padded to the grid's ``Z`` voxels) needs in a chunk: index temporaries, the
    gathered parameters, ``[Z]`` exponents / densities / masks, the padded per-row blocks of
    the batched products (at most 2x the columns, ``[Z]`` + ``[C]`` each) and, at worst one
    grid row per column, the ``[Z, C]`` product block. The backward pass adds the gathered
    gradient blocks and the per-column gradient terms."""
    e, C = element_size, num_channels
    b = 8 * 14 + e * (24 + 6 * Z + 2 * (Z + C) + Z * C)
    if backward:
        b += 8 * 2 + e * (24 + 5 * Z + 2 * Z * C + 2 * (Z + C))
    return int(b)


def plan_chunks(counts: Tensor, bytes_per_unit: int, memory_cap_bytes: int
                ) -> list[tuple[int, int]]:
    """Cut the work units of all Gaussians (``counts [M]`` units each -- here z-columns --
    enumerated one Gaussian after the other) into consecutive ranges ``[start, end)`` of at most
    ``memory_cap_bytes // bytes_per_unit`` units; a Gaussian with more units than that spans
    several ranges. Returns ``[]`` when there is nothing to do.

    Raises :class:`GausstrError` when the cap cannot hold a single unit.
    """
    per_chunk = int(memory_cap_bytes) // int(bytes_per_unit)
    if per_chunk < 1:
        raise GausstrError(f"memory_cap_mb={memory_cap_bytes / 2**20:g} is too small: one unit "
                           f"of work needs {bytes_per_unit} bytes; raise the cap")
    total = int(counts.sum()) if counts.numel() else 0
    return [(s, min(s + per_chunk, total)) for s in range(0, total, per_chunk)]


# ------------------------------------------------------------------------------ the kernel
#
# A Gaussian's box is nx x ny x nz voxels; with Sigma^-1 = W^T W (W lower triangular, the
# inverse Cholesky factor) and delta = x - mu, the exponent is |W delta|^2. Along a z-column
# (fixed x, y) only the last component of W delta changes, linearly in the voxel's z offset k:
#     |W delta|^2 = A + (a + b k)^2,  A = u0^2 + u1^2,  u0 = w00 dx,  u1 = w10 dx + w11 dy,
#     a = w20 dx + w21 dy + w22 cz,  b = w22 s,
# with dx, dy, cz the offsets of the box's first voxel centre (in x, y: the column's) from the
# mean. The work is organised in columns: a Gaussian has nx * ny of them, each evaluated over
# the grid's whole Z and masked to the box's [z0, z0 + nz). The columns are cut into chunks;
# in a chunk the density is scattered row-wise ([Z] values per index), and the features of
# each grid row (b, x, y) are gathered as a batched product: the row's columns' densities
# [Z, n] times their features [n, C] (rows bucketed by n, padded to a power of two), added
# with one index_add_ of [Z, C] blocks. This writes each row once instead of materialising a
# [pairs, C] product.


class _Plan:
    def __init__(self, starts: Tensor, ncols: Tensor, ny: Tensor, rowbase: Tensor, z0: Tensor,
                 nz: Tensor, chunks: list, voxel_size: float, rows: int, Y: int, Z: int):
        self.starts = starts  # [M] first column of each Gaussian
        self.ends = starts + ncols  # [M]
        self.ny = ny  # [M]
        self.rowbase = rowbase  # [M] grid row (b, x, y) of the box's first column
        self.z0, self.nz = z0, nz  # [M] first z index and height of the box
        # the per-Gaussian integers every column needs, packed for one gather per chunk
        self.ints = torch.stack([starts, ny, rowbase], 1)  # [M, 3]
        self.chunks = chunks
        self.voxel_size = voxel_size
        self.rows = rows  # B * X * Y
        self.Y, self.Z = Y, Z


def _enumerate(plan: _Plan, start: int, end: int):
    """Columns ``[start, end)``: (Gaussian [Q], jx [Q], jy [Q], grid row [Q])."""
    dev = plan.ends.device
    g0 = int(torch.searchsorted(plan.ends, torch.tensor(start, device=dev), right=True))
    g1 = int(torch.searchsorted(plan.ends, torch.tensor(end - 1, device=dev), right=True))
    cnt = plan.ends[g0:g1 + 1].clamp_max(end) - plan.starts[g0:g1 + 1].clamp_min(start)
    g = torch.repeat_interleave(torch.arange(g0, g1 + 1, device=dev), cnt,
                                output_size=end - start)
    ints = plan.ints[g]
    local = torch.arange(start, end, device=dev) - ints[:, 0]
    ny = ints[:, 1]
    jx = local // ny
    jy = local - jx * ny
    row = ints[:, 2] + jx * plan.Y + jy
    return g, jx, jy, row


def _columns(plan: _Plan, params: Tensor, g: Tensor, jx: Tensor, jy: Tensor):
    """Per-column terms from params ``[M, 12]`` (w00, w10, w11, w20, w21, w22, cx, cy, cz,
    opacity, z0, nz): p [Q, 12], dx, dy, u0, u1 [Q], t, k [Q, Z], exp(-0.5 |W delta|^2)
    [Q, Z] (0 outside the box)."""
    p = params[g]
    dt, s = p.dtype, plan.voxel_size
    dx = torch.addcmul(p[:, 6], jx.to(dt), p.new_tensor(s))
    dy = torch.addcmul(p[:, 7], jy.to(dt), p.new_tensor(s))
    u0 = p[:, 0] * dx
    u1 = torch.addcmul(p[:, 1] * dx, p[:, 2], dy)
    a = torch.addcmul(torch.addcmul(p[:, 3] * dx, p[:, 4], dy), p[:, 5], p[:, 8])
    b = p[:, 5] * s
    k = torch.arange(plan.Z, device=p.device, dtype=dt) - p[:, 10:11]  # z offset in the box
    t = torch.addcmul(a[:, None], b[:, None], k)
    q = torch.addcmul((u0 * u0 + u1 * u1)[:, None], t, t)
    ez = q.mul_(-0.5).exp_()
    ez.masked_fill_((k < 0) | (k >= p[:, 11:12]), 0.0)
    return p, dx, dy, u0, u1, t, k, ez


def _row_buckets(row: Tensor):
    """Group the chunk's columns by grid row: for each bucket of rows with ``n`` columns in
    ``(m / 2, m]`` (``m`` a power of two): (m, the rows [U], column ids [Qb], the column's row
    slot in the bucket [Qb], its rank in its row [Qb])."""
    Q = row.numel()
    dev = row.device
    order = torch.argsort(row)
    uniq, counts = torch.unique_consecutive(row[order], return_counts=True)
    U = uniq.numel()
    ur = torch.repeat_interleave(torch.arange(U, device=dev), counts, output_size=Q)
    rank = torch.arange(Q, device=dev) - (torch.cumsum(counts, 0) - counts)[ur]
    width = torch.exp2(torch.ceil(torch.log2(counts.double()))).long().clamp_min(1)
    width = torch.maximum(width, counts)
    out = []
    for m in torch.unique(width).tolist():
        usel = (width == m).nonzero().squeeze(1)
        slot_of = torch.full((U,), -1, dtype=torch.long, device=dev)
        slot_of[usel] = torch.arange(usel.numel(), device=dev)
        csel = (width[ur] == m).nonzero().squeeze(1)
        out.append((int(m), uniq[usel], order[csel], slot_of[ur[csel]], rank[csel]))
    return out


def _padded(vals: Tensor, n_rows: int, m: int, slot: Tensor, rank: Tensor) -> Tensor:
    """Scatter per-column vectors ``vals [Qb, K]`` into a zero ``[n_rows, m, K]`` block."""
    out = vals.new_zeros(n_rows, m, vals.shape[1])
    out[slot, rank] = vals
    return out


# ------------------------------------------------------------------------------ forward: blocks
#
# The forward pass works on grid *blocks*: ``TY`` consecutive y of one (b, x), all Z, i.e. the
# ``TY * Z`` voxels ``[b, x, t*TY:(t+1)*TY, :]`` (contiguous in the output). A Gaussian's box
# meets ``nx * nt`` blocks (its "pieces"; nt tiles of y). Per piece and y the exponent along z is
#     -0.5 |W delta|^2 = h(y) - (a'(y) + b' k)^2,   h = -0.5 (u0^2 + u1^2),
#     a' = a / sqrt(2), b' = b / sqrt(2)
# (u0, u1, a, b as in the column kernel above), and the box is applied by h = -inf for y
# outside it and b' k = +inf for z outside it (exp gives exactly 0 there). The opacity goes
# into the right-hand side of the product: a block's voxels get, for all its n pieces at once,
#     [TY*Z, n] weights @ [n, C + 1] of (o * f, o)   ->   (features numerator, density),
# a dense batched matmul (blocks batched by piece count, padded to the largest in the batch).
# Each block is written once; nothing of size [pairs, C] is materialised. The pieces are put in
# block order by a sort of ~ (pieces) keys, 1/16 of the pairs for Occ3D-sized Gaussians.

_TY = 8  # y extent of a block


class _Blocks:
    """Per-piece terms of all pieces, in block order, plus one padding piece at index P:
    gp [P+1] Gaussian (M = padding), ptab [P+1, 2 * TY] = (a' [TY], h [TY]); per Gaussian
    gtab [M+1, Z + C + 1] = (b' k [Z], o f [C], o); per non-empty block (sorted by piece count, descending): ids [U] (block
    index), first [U] (its first piece), count [U]; and the output block count."""


def _parallel(n: int, fn, workers: int) -> None:
    """``fn(i, state)`` for ``i`` in ``range(n)``, on ``workers`` Python threads pulling ``i``
    from a shared counter (``workers <= 1``: in this thread); ``state`` is per thread, made by
    ``fn(None, None)``. Used with torch single-threaded (see :class:`_one_thread`): torch ops
    release the GIL, so the threads run in parallel without intra-op barriers."""
    if workers <= 1 or n < 2:
        state = fn(None, None)
        for i in range(n):
            fn(i, state)
        return
    import threading

    lock, nxt, errors = threading.Lock(), [0], []

    def worker():
        try:
            torch.set_num_threads(1)
            state = fn(None, None)
            while True:
                with lock:
                    i = nxt[0]
                    nxt[0] += 1
                if i >= n or errors:
                    return
                fn(i, state)
        except BaseException as exc:  # re-raised in the calling thread
            errors.append(exc)

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(min(workers, n))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


def _block_plan(params: Tensor, feats: Tensor, i_lo: Tensor, dims: Tensor, bidx: Tensor,
                X: int, Y: int, Z: int, voxel_size: float, workers: int = 1) -> _Blocks:
    """Build :class:`_Blocks` from params ``[M, 12]`` (see ``_columns``), feats ``[M, C]``,
    boxes ``i_lo, dims [M, 3]`` and frame index ``bidx [M]``; the per-piece terms are computed
    in slices on ``workers`` threads (:func:`_parallel`)."""
    dev, dt = params.device, params.dtype
    TY, s = _TY, float(voxel_size)
    T = -(-Y // TY)  # y tiles per (b, x)
    M = params.shape[0]
    x0, y0, z0 = i_lo.unbind(1)
    nx, ny, nz = dims.unbind(1)
    t0 = torch.div(y0, TY, rounding_mode="floor")
    nt = torch.div(y0 + ny - 1, TY, rounding_mode="floor") - t0 + 1
    npc = nx * nt  # [M] pieces per Gaussian
    P = int(npc.sum()) if M else 0
    gp = torch.repeat_interleave(torch.arange(M, device=dev), npc, output_size=P)
    # per Gaussian ints, one row gather: first piece, tiles, first block, tile row 0 - y0, ny
    ints = torch.stack([torch.cumsum(npc, 0) - npc, nt, (bidx * X + x0) * T + t0,
                        t0 * TY - y0, ny], 1)
    start, nt_p, base, e0, ny_p = torch.index_select(ints, 0, gp).unbind(1)  # [P] each
    local = torch.arange(P, device=dev) - start
    jx = torch.div(local, nt_p, rounding_mode="floor")
    jt = local - jx * nt_p
    block, order = torch.sort(base + jx * T + jt, stable=True)  # [P] pieces in block order
    ids, count = torch.unique_consecutive(block, return_counts=True)
    first = torch.cumsum(count, 0) - count
    count, by = torch.sort(count, descending=True, stable=True)
    ids, first = ids[by], first[by]
    gp, jx, jt, jy0, ny_p = torch.index_select(  # jy0: y - y0 of the tile's first row
        torch.stack([gp, jx, jt, e0 + jt * TY, ny_p], 1), 0, order).unbind(1)

    # per piece the values on its tile's first row are linear in (jx, jt): float64 per-Gaussian
    # coefficients (offsets from the box's first voxel centre, so no cancellation), one gather;
    # along the tile's rows they grow linearly (slopes), built as [P, TY] outer products
    # (broadcasting two [P, 1] operands over a short inner axis is ~10x slower in torch)
    p = params.double()
    w00, w10, w11, w20, w21, w22, cx, cy, cz = p[:, :9].unbind(1)
    cy0 = cy + s * (t0 * TY - y0).double()  # dy of the first tile's first row
    zero = torch.zeros_like(w00)
    coef = torch.stack([w00 * cx, w00 * s, zero,  # u0 = . + . jx + . jt
                        w10 * cx + w11 * cy0, w10 * s, w11 * (s * TY),  # u1 on row 0
                        w20 * cx + w21 * cy0 + w22 * cz, w20 * s, w21 * (s * TY),  # a on row 0
                        w11 * s, w21 * s], 1)  # slopes of u1, a per row
    iy = torch.arange(TY, device=dev, dtype=torch.float64)
    iyl = iy.long()
    ptab = torch.empty(P + 1, 2, TY, dtype=dt, device=dev)  # last row: the padding piece
    def piece_terms(q, _):  # in slices: small temporaries, no page faults
        if q is None:
            return None
        q0 = q * _PLAN_PIECES
        sl = slice(q0, min(P, q0 + _PLAN_PIECES))
        c = torch.index_select(coef, 0, gp[sl])  # [n, 11]
        jxs, jts = jx[sl].to(torch.float64), jt[sl].to(torch.float64)
        u0, u1r, ar = (torch.addcmul(torch.addcmul(c[:, k], c[:, k + 1], jxs), c[:, k + 2], jts)
                       for k in (0, 3, 6))  # [n] each
        u1 = torch.outer(c[:, 9], iy).add_(u1r[:, None])  # [n, TY]
        a = torch.outer(c[:, 10], iy).add_(ar[:, None]).mul_(_RSQRT2)
        h = torch.addcmul((u0 * u0)[:, None], u1, u1).mul_(-0.5)
        lo_y = (-jy0[sl]).clamp_min(0)  # the tile rows inside the box: [lo_y, hi_y)
        hi_y = (ny_p[sl] - jy0[sl]).clamp_max(TY)
        h.masked_fill_((iyl < lo_y[:, None]) | (iyl >= hi_y[:, None]), -math.inf)
        ptab[sl, 0] = a
        ptab[sl, 1] = h

    _parallel(-(-P // _PLAN_PIECES), piece_terms, workers)
    ptab[P, 0], ptab[P, 1] = 0.0, -math.inf
    # per Gaussian: b' k over the grid's z (+inf outside the box), rhs (o f, o)
    k = torch.arange(Z, device=dev)[None] - z0[:, None]  # [M, Z]
    kb = (params[:, 5:6].double() * (s * _RSQRT2)) * k.double()
    kb = kb.masked_fill((k < 0) | (k >= nz[:, None]), math.inf)
    o = params[:, 9:10]
    gtab = torch.zeros(M + 1, Z + feats.shape[1] + 1, dtype=dt, device=dev)  # last: padding
    gtab[:M, :Z] = kb
    gtab[M, :Z] = math.inf
    gtab[:M, Z:-1] = feats * o
    gtab[:M, -1:] = o

    b = _Blocks()
    b.gp = torch.cat([gp, gp.new_full((1,), M)])
    b.ptab, b.gtab = ptab.view(P + 1, 2 * TY), gtab
    b.ids, b.first, b.count = ids, first, count
    b.P, b.TY, b.T = P, TY, T
    b.workers = 1  # threads for the batches (set by voxelize)
    return b


_RSQRT2 = 0.5 ** 0.5
_FILL = 0.75  # a batch's blocks have at least this fraction of its first's pieces
_PLAN_PIECES = 8192  # pieces per slice of the per-piece set-up
_BATCH_BYTES = 8 << 20  # working set per batch (cache-sized), unless memory_cap_mb is lower


def _zeros(shape: tuple, like: Tensor, empty: bool = False) -> Tensor:
    """``torch.zeros(shape)`` (``empty``: ``torch.empty``) like ``like``. A large CPU buffer is
    allocated by numpy, which asks the kernel for transparent huge pages (madvise): on Linux
    the first touch of the ~54 MB Occ3D feature grid then costs ~6 ms instead of ~25 ms of
    4 KiB page faults."""
    n = math.prod(shape) * like.element_size()
    if like.device.type == "cpu" and n >= 4 << 20 and like.dtype in (torch.float32,
                                                                     torch.float64):
        try:
            import numpy as np
        except ImportError:  # optional: plain torch.zeros without it
            pass
        else:
            dt = np.float32 if like.dtype == torch.float32 else np.float64
            return torch.from_numpy((np.empty if empty else np.zeros)(shape, dt))
    return like.new_empty(shape) if empty else like.new_zeros(shape)


class _one_thread:
    """On CPU, torch single-threaded inside the block (restored on exit); ``.workers`` is the
    thread count there was. The forward's ops are small (~0.1-1 ms): torch's intra-op
    parallelism barely pays on them, and each parallel op is a barrier that stalls for a whole
    scheduler time slice (~5 ms) whenever another process holds one of the cores (that made
    the forward ~10x slower with 2 threads on a shared 2-core machine). The block batches are
    spread over ``workers`` Python threads instead (:func:`_forward_blocks`), which need no
    barrier but the final join."""

    def __init__(self, device: torch.device):
        self.cpu = device.type == "cpu"
        self.workers = torch.get_num_threads() if self.cpu else 1

    def __enter__(self):
        if self.cpu and self.workers > 1:
            torch.set_num_threads(1)
        return self

    def __exit__(self, *exc):
        if self.cpu and self.workers > 1:
            torch.set_num_threads(self.workers)
        return False


def _empty(shape, like: Tensor) -> Tensor:
    return _zeros(tuple(shape), like, empty=True)


def _forward_blocks(bl: _Blocks, n_blocks: int, Z: int, cap_bytes: int, eps: float | None
                    ) -> tuple[Tensor, Tensor]:
    """``(density [n_blocks, TY * Z], features [n_blocks, TY * Z, C])`` per block: the feature
    numerator, or with ``eps`` set the normalised features (0 where density < eps), written
    block by block as each is completed (no pass over the whole grid afterwards).
    Blocks are processed in batches of similar piece count whose working memory (weights,
    gathered terms, product) stays under ``cap_bytes``; a block with more pieces than fit is
    split over several batches (partial products added)."""
    TY, C1 = bl.TY, bl.gtab.shape[1] - Z
    e = bl.gtab.element_size()
    V = TY * Z
    density = bl.gtab.new_zeros(n_blocks, V)
    feats = _zeros((n_blocks, V, C1 - 1), bl.gtab)

    per_piece = e * (2 * V + 2 * TY + Z + C1) + 8 * 2  # weights (+ transient), terms, indices
    per_block = e * 2 * V * C1 + 8 * 3
    cap_bytes = min(cap_bytes, _BATCH_BYTES)
    lim = -87.0 if bl.gtab.dtype == torch.float32 else -708.0  # exp(lim): smallest normal
    floor = math.exp(lim)
    counts = bl.count.tolist()
    neg = [-c for c in counts]  # ascending, for bisect
    U, i, batches = len(counts), 0, []
    while i < U:
        m = counts[i]
        if per_piece * m + per_block <= cap_bytes:
            # blocks with at least _FILL * m pieces, as many as the budget holds
            n_fit = max(1, (cap_bytes - per_block) // (per_piece * m + per_block))
            j = bisect.bisect_right(neg, -math.ceil(_FILL * m), i)
            batches.append([(i, min(j, i + n_fit), 0, m)])
        else:  # one block, its pieces over several batches
            mc = max(1, (cap_bytes - per_block) // per_piece)
            batches.append([(i, i + 1, j, min(m, j + mc)) for j in range(0, m, mc)])
        i = batches[-1][-1][1]
    # scratch buffers reused by every batch: fresh multi-MB temporaries would each be
    # page-faulted in again (that cost ~30% of the time)
    n_pc = max((u1 - u0) * (j1 - j0) for sp in batches for u0, u1, j0, j1 in sp) if U else 0
    n_bl = max((u1 - u0) for sp in batches for u0, u1, _, _ in sp) if U else 0
    like = bl.gtab

    def scratch():
        return (like.new_empty(n_pc * 2 * TY), like.new_empty(n_pc * (Z + C1)),
                like.new_empty(n_pc * V), like.new_empty(n_bl * V * C1),
                like.new_empty(n_bl * V * (C1 - 1)), bl.gp.new_empty(n_pc))

    def finish(ids: Tensor, prod: Tensor, s_f: Tensor):  # prod [Ub, V, C+1], complete blocks
        d = prod[..., -1]
        density.index_copy_(0, ids, d)
        if C1 == 1:
            return
        f = s_f[:prod.shape[0] * V * (C1 - 1)].view(prod.shape[0], V, C1 - 1)
        if eps is not None:  # (no gradient through here: 1 / 0 = inf is masked harmlessly)
            inv = torch.where(d >= eps, d.reciprocal(), 0.0)
            torch.mul(prod[..., :-1], inv[..., None], out=f)
        else:
            f.copy_(prod[..., :-1])
        feats.index_copy_(0, ids, f)

    def do_batch(spans, buf):
        s_pt, s_gt, s_w, s_prod, s_f, s_g = buf
        acc = None
        for u0, u1, j0, j1 in spans:
            r = torch.arange(j0, j1, device=density.device)
            idx = bl.first[u0:u1, None] + r  # [Ub, m] piece (padding: P)
            idx = torch.where(r < bl.count[u0:u1, None], idx, bl.P).view(-1)
            Ub, mb, n = u1 - u0, j1 - j0, idx.numel()
            # row gathers (index_select is ~4x faster than advanced indexing here)
            pt = torch.index_select(bl.ptab, 0, idx, out=s_pt[:n * 2 * TY].view(n, 2 * TY))
            pt = pt.view(Ub, mb, 2, TY, 1)
            g = torch.index_select(bl.gp, 0, idx, out=s_g[:n])
            gt = torch.index_select(bl.gtab, 0, g, out=s_gt[:n * (Z + C1)].view(n, Z + C1))
            gt = gt.view(Ub, mb, Z + C1)
            # w [Ub, m, TY, Z] = exp(h - (a + kb)^2), in place in one buffer
            w = torch.add(pt[:, :, 0], gt[:, :, None, :Z],
                          out=s_w[:n * V].view(Ub, mb, TY, Z))
            w.square_()
            torch.sub(pt[:, :, 1], w, out=w)
            # exp is ~10x slower on arguments below its underflow limit, so clamp there and
            # subtract the floor: exactly 0 outside the box, elsewhere off by < 2e-38
            w.clamp_min_(lim).exp_().sub_(floor)
            prod = torch.bmm(w.view(Ub, mb, V).transpose(1, 2), gt[:, :, Z:],
                             out=s_prod[:Ub * V * C1].view(Ub, V, C1))  # [Ub, TY*Z, C+1]
            if len(spans) > 1:  # a split block: add up its partial products
                acc = prod.clone() if acc is None else acc.add_(prod)
            else:
                acc = prod
        finish(bl.ids[spans[0][0]:spans[-1][1]], acc, s_f)

    def batch(i, buf):
        if i is None:
            return scratch()
        do_batch(batches[i], buf)

    # CPU with several threads: the batches on worker threads, each single-threaded
    _parallel(len(batches), batch, bl.workers if len(batches) >= 4 else 1)
    return density, feats


class _VoxelizeFn(torch.autograd.Function):
    """(params [M, 12], feats [M, C]) -> (density [B, X, Y, Z], feature numerator
    [B, X, Y, Z, C]); forward by blocks (:func:`_forward_blocks`), backward by recomputing the
    z-columns chunk by chunk (``plan``)."""

    @staticmethod
    def forward(ctx, params: Tensor, feats: Tensor, plan: _Plan, blocks: _Blocks | None,
                shape: tuple, cap_bytes: int, eps: float | None):
        B, X, Y, Z = shape
        C = feats.shape[1]
        if blocks is None:  # nothing in the volume
            density, fnum = params.new_zeros(B, X, Y, Z), params.new_zeros(B, X, Y, Z, C)
        else:
            density, fnum = _forward_blocks(blocks, B * X * blocks.T, Z, cap_bytes, eps)
            Yp = blocks.T * blocks.TY  # Y padded to whole tiles: crop (no copy when Yp == Y)
            density = density.view(B, X, Yp, Z)[:, :, :Y].contiguous()
            fnum = fnum.view(B, X, Yp, Z, C)[:, :, :Y].contiguous()
        ctx.plan = plan
        ctx.save_for_backward(params, feats)
        return density, fnum

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_density: Tensor, g_fnum: Tensor):
        params, feats = ctx.saved_tensors
        plan: _Plan = ctx.plan
        s = plan.voxel_size
        C = feats.shape[1]
        need_p, need_f = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        g_params = torch.zeros_like(params) if need_p else None
        g_feats = torch.zeros_like(feats) if need_f else None
        use_f = C and g_fnum is not None
        if g_density is not None:
            g_density = g_density.reshape(plan.rows, plan.Z)
        if use_f:
            g_fnum = g_fnum.reshape(plan.rows, plan.Z, C)
        for start, end in plan.chunks:
            g, jx, jy, row = _enumerate(plan, start, end)
            p, dx, dy, u0, u1, t, k, ez = _columns(plan, params, g, jx, jy)
            dens = ez * p[:, 9:10]
            if g_density is not None:
                gd = g_density[row]
            else:
                gd = torch.zeros_like(dens)
            if use_f and (need_p or need_f):
                for m, urows, cols, slot, rank in _row_buckets(row):
                    n = urows.numel()
                    gf = g_fnum[urows]  # [U, Z, C]
                    if need_p:  # d dens: sum_c g_fnum[v, c] * feats[g, c]
                        fp = _padded(feats[g[cols]], n, m, slot, rank)  # [U, m, C]
                        gdf = torch.einsum("umc,uzc->umz", fp, gf)
                        gd.index_add_(0, cols, gdf[slot, rank])
                    if need_f:  # d feats[g]: sum_z dens[z] * g_fnum[v, z]
                        dp = _padded(dens[cols], n, m, slot, rank)  # [U, m, Z]
                        gfe = torch.einsum("umz,uzc->umc", dp, gf)
                        g_feats.index_add_(0, g[cols], gfe[slot, rank])
            if not need_p:
                continue
            # dens = o * exp(-0.5 (A + t^2)), t = a + b k  ->  per-column sums
            gq = gd * dens
            g_o = (gd * ez).sum(1)
            g_A = -0.5 * gq.sum(1)
            gt = -(gq * t)
            g_a = gt.sum(1)
            g_b = (gt * k).sum(1)
            gu0, gu1 = 2 * u0 * g_A, 2 * u1 * g_A
            vals = torch.stack([
                gu0 * dx, gu1 * dx, gu1 * dy, g_a * dx, g_a * dy, g_a * p[:, 8] + g_b * s,
                gu0 * p[:, 0] + gu1 * p[:, 1] + g_a * p[:, 3],
                gu1 * p[:, 2] + g_a * p[:, 4],
                g_a * p[:, 5], g_o], 1)
            g_params[:, :10].index_add_(0, g, vals)  # z0, nz: no gradient
        return g_params, g_feats, None, None, None, None, None


# ------------------------------------------------------------------------------ public API


def _check_inputs(means, covariances, opacities, features):
    if not isinstance(means, Tensor) or means.dim() != 3 or means.shape[-1] != 3:
        raise GausstrError(f"voxelize: means must be [B, N, 3], got "
                           f"{tuple(getattr(means, 'shape', ()))}")
    B, N = means.shape[:2]
    if covariances.shape != (B, N, 3, 3):
        raise GausstrError(f"voxelize: covariances must be [B, N, 3, 3] = {[B, N, 3, 3]}, got "
                           f"{list(covariances.shape)}")
    if opacities.shape != (B, N):
        raise GausstrError(f"voxelize: opacities must be [B, N] = {[B, N]}, got "
                           f"{list(opacities.shape)}")
    if features is not None and (features.dim() != 3 or features.shape[:2] != (B, N)):
        raise GausstrError(f"voxelize: features must be [B, N, C] with B, N = {B}, {N}, got "
                           f"{list(features.shape)}")
    if not means.is_floating_point():
        raise GausstrError(f"voxelize: means must be floating point, got {means.dtype}")


def voxelize(means: Tensor, covariances: Tensor, opacities: Tensor, features: Tensor | None = None,
             vol_range: Sequence[float] = OCC3D_RANGE, voxel_size: float = 0.4,
             memory_cap_mb: float = 512, *, mask: Tensor | None = None, filter: bool = False,
             filter_opacity: float = 0.6, filter_scale: float = 1.5e-2,
             eps: float = DENSITY_EPS) -> tuple[Tensor, Tensor | None]:
    """Splat Gaussians into a dense voxel grid: density and density-weighted mean features.

    Args:
        means: ``[B, N, 3]`` centres (metres, same frame as ``vol_range``).
        covariances: ``[B, N, 3, 3]`` symmetric positive-definite (metres^2); symmetrised as
            ``(S + S^T) / 2`` before use.
        opacities: ``[B, N]`` (unitless, usually in [0, 1]).
        features: ``[B, N, C]`` or None.
        vol_range: ``(x_min, y_min, z_min, x_max, y_max, z_max)`` metres.
        voxel_size: metres.
        memory_cap_mb: cap (MiB) on the per-chunk working memory (the pair temporaries), on top
            of the outputs and the O(N) per-Gaussian tensors. Applies to forward and backward.
        mask: optional ``[B, N]`` bool; False Gaussians are left out.
        filter: also apply :func:`filter_gaussians` with ``filter_opacity`` / ``filter_scale``.
        eps: voxels with density below this get feature 0.

    Returns:
        ``density [B, X, Y, Z]`` and ``features [B, X, Y, Z, C]`` (None when ``features`` is
        None), in the dtype of ``means`` (float32 or float64). Differentiable w.r.t. means,
        covariances, opacities and features (first order; the boxes are piecewise constant).
    """
    _check_inputs(means, covariances, opacities, features)
    with _one_thread(means.device) as ot:
        return _voxelize(means, covariances, opacities, features, vol_range, voxel_size,
                         memory_cap_mb, mask, filter, filter_opacity, filter_scale, eps,
                         ot.workers)


def _voxelize(means, covariances, opacities, features, vol_range, voxel_size, memory_cap_mb,
              mask, filter, filter_opacity, filter_scale, eps, workers):
    B, N = means.shape[:2]
    X, Y, Z = grid_shape(vol_range, voxel_size)
    dev, dt = means.device, means.dtype
    if dt not in (torch.float32, torch.float64):
        dt = torch.float32
    C = 0 if features is None else features.shape[-1]

    if mask is not None and tuple(mask.shape) != (B, N):
        raise GausstrError(f"voxelize: mask must be [B, N] = {[B, N]}, got {list(mask.shape)}")
    keep_mask = (torch.ones(B, N, dtype=torch.bool, device=dev) if mask is None
                 else mask.to(dev, torch.bool))
    if filter:
        keep_mask = keep_mask & filter_gaussians(means, covariances, opacities, vol_range,
                                                 filter_opacity, filter_scale)

    i_lo, i_hi, valid = gaussian_boxes(means, covariances, vol_range, voxel_size)
    keep = (valid & keep_mask).reshape(-1)
    idx = keep.nonzero().squeeze(1)  # kept Gaussians, in (b, n) order
    M = idx.numel()

    mu = means.reshape(-1, 3)[idx]
    cov = covariances.reshape(-1, 3, 3)[idx].to(torch.float64)
    cov = 0.5 * (cov + cov.transpose(-1, -2))
    i_lo, i_hi = i_lo.reshape(-1, 3)[idx], i_hi.reshape(-1, 3)[idx]
    dims = i_hi - i_lo + 1
    bidx = idx // N
    rowbase = bidx * (X * Y) + i_lo[:, 0] * Y + i_lo[:, 1]

    chol, info = torch.linalg.cholesky_ex(cov)
    if M and bool((info != 0).any()):
        bad = int(idx[(info != 0).nonzero()[0, 0]])
        raise GausstrError(f"voxelize: covariance of Gaussian {bad % N} in frame {bad // N} is "
                           f"not positive definite: {cov[(info != 0).nonzero()[0, 0]].tolist()}")
    eye = torch.eye(3, dtype=torch.float64, device=dev).expand(M, 3, 3)
    W = torch.linalg.solve_triangular(chol, eye, upper=False)  # Sigma^-1 = W^T W
    lo = torch.tensor([float(v) for v in vol_range[:3]], dtype=torch.float64, device=dev)
    first_centre = lo + (i_lo.to(torch.float64) + 0.5) * float(voxel_size)
    c = first_centre - mu.to(torch.float64)
    o = opacities.reshape(-1)[idx].to(torch.float64)
    zbox = torch.stack([i_lo[:, 2], dims[:, 2]], 1).to(torch.float64)  # z0, nz (no gradient)
    params = torch.cat([W[:, 0, :1], W[:, 1, :2], W[:, 2, :3], c, o[:, None], zbox], 1).to(dt)
    if C:
        feats = features.reshape(-1, C)[idx].to(dt)
    else:
        feats = torch.zeros(M, 0, dtype=dt, device=dev)

    needs_grad = torch.is_grad_enabled() and (params.requires_grad or feats.requires_grad)
    ncols = dims[:, 0] * dims[:, 1]
    chunks = plan_chunks(ncols, column_bytes(Z, C, torch.finfo(dt).bits // 8, needs_grad),
                         int(memory_cap_mb * 2**20))
    plan = _Plan(torch.cumsum(ncols, 0) - ncols, ncols, dims[:, 1], rowbase, i_lo[:, 2],
                 dims[:, 2], chunks, float(voxel_size), B * X * Y, Y, Z)

    blocks = (_block_plan(params.detach(), feats.detach(), i_lo, dims, bidx, X, Y, Z,
                          float(voxel_size), workers) if M else None)
    if blocks is not None:
        blocks.workers = workers
    # without gradients the forward also normalises (block by block); with them the
    # normalisation is left to autograd
    density, fnum = _VoxelizeFn.apply(params, feats, plan, blocks, (B, X, Y, Z),
                                      int(memory_cap_mb * 2**20), None if needs_grad else eps)
    if not C:
        return density, None
    if not needs_grad:
        return density, fnum
    ok = density >= eps
    inv = torch.where(ok, 1.0 / torch.where(ok, density, 1.0), torch.zeros((), dtype=dt,
                                                                             device=dev))
    return density, fnum * inv[..., None]
