"""The voxelizer's kernels: the block plan, its batches, forward, backward, autograd function.

The grid is worked on in *blocks*: ``TY`` consecutive y of one (b, x), all Z, i.e. the
``TY * Z`` voxels ``[b, x, t*TY:(t+1)*TY, :]`` (contiguous in the output). A Gaussian's box
meets ``nx * nt`` blocks (its "pieces"; nt tiles of y). With Sigma^-1 = W^T W (W lower
triangular, the inverse Cholesky factor) and delta = x - mu, along a z-column (fixed x, y)
only the last component of W delta changes, linearly in the voxel's z offset k in the box::

    |W delta|^2 = u0^2 + u1^2 + (a + b k)^2,  u0 = w00 dx,  u1 = w10 dx + w11 dy,
    a = w20 dx + w21 dy + w22 cz,  b = w22 s

(dx, dy, cz: offsets of the column's first voxel centre from the mean), so per piece and row
y the exponent is::

    -0.5 |W delta|^2 = h(y) - (a'(y) + b' k)^2,   h = -0.5 (u0^2 + u1^2),
    a' = a / sqrt(2), b' = b / sqrt(2),

and the box is applied by h = -1e30 for y outside it and b' k = +inf for z outside it (exp
gives exactly 0 there). A block's voxels get, for all its n pieces at once::

    density [1, TY*Z] = [1, n] opacities @ [n, TY*Z] weights,
    features [TY*Z, C] = ([n, TY*Z] weights / density)^T @ [n, C] of o * f

(dense batched matmuls, blocks batched by piece count, padded to the largest in the batch;
the division scales the weights, which is cheaper than scaling the [TY*Z, C] result). Each
block is written once; nothing of size [pairs, C] is materialised.

The set-up (:func:`_block_plan`) is small: the pieces are listed in block order by one sort of
~P keys (P ~ pairs / 80 for Occ3D-sized Gaussians); each piece's rows (a', h over the tile's
TY rows) come from per-Gaussian float64 coefficients written in absolute grid indices
(dx = DX0 + s x etc.) through one [n, 5 + TY] @ [5 + TY, 2 TY] matmul per slice of pieces (a'
and h are polynomials of degree 1 and 2 in the row, plus the y-range penalty), exact to float64
before one rounding to the working dtype. :func:`_batches` groups the blocks under the memory
cap, :func:`_forward_blocks` and :func:`_backward_blocks` evaluate them (the backward with the
weights recomputed), :class:`_VoxelizeFn` ties them to autograd. Set-up slices and batches run
on worker threads on CPU (:mod:`._cpu`).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import GausstrError
from ._cpu import (
    _bmm,
    _exp_,
    _one_thread,
    _parallel,
    _scatter_rows,
    _Workspace,
    _workspace,
    _zeros,
)

_TY = 8  # y extent of a block
_RSQRT2 = 0.5 ** 0.5
_FILL = 0.75  # a batch's blocks have at least this fraction of its first's pieces
_BATCH_BYTES = 8 << 20  # working set per batch (cache-sized), unless memory_cap_mb is lower
_PLAN_PIECES = 16384  # pieces per slice of the set-up's row terms
_FAR = -1e30  # exponent of the tile rows outside a box: exp gives exactly 0 (finite, unlike
# -inf, so that it can go through the rows' matmul)


@dataclass(frozen=True, eq=False)
class _Blocks:
    """The pieces in block order and what the batches need to evaluate them (built by
    :func:`_block_plan`). M Gaussians, P pieces, U non-empty blocks; block index
    ``(b * X + x) * T + t``."""

    pg: Tensor  # [P + 1] Gaussian of each piece; the last (index P) is padding: Gaussian M
    ptab: Tensor  # [P + 1, 2 TY] each piece's rows: a' [TY], h [TY] (padding: 0, -inf)
    gtab: Tensor  # [M + 1, Z + C + 1] per Gaussian: b' k [Z] (+inf outside its z-range), o f
    # [C], o (padding: +inf, 0, 0)
    pterm: Tensor | None  # [P + 1, 4] float64 u0, u1, dx, dy of each piece's first tile row
    # (for the backward; else None)
    ids: Tensor  # [U] the non-empty blocks, sorted by piece count (descending)
    first: Tensor  # [U] each one's first piece
    count: Tensor  # [U] each one's number of pieces
    P: int  # pieces
    TY: int  # y rows per block
    T: int  # y tiles per (b, x)
    C: int  # feature channels
    s: float  # voxel size (metres)
    workers: int  # threads for the batches (:func:`_parallel`)
    ws: _Workspace  # holds ptab, pterm, the index arrays and the batches' scratch


def _block_plan(params: Tensor, feats: Tensor, i_lo: Tensor, dims: Tensor, bidx: Tensor,
                B: int, X: int, Y: int, Z: int, voxel_size: float, workers: int = 1,
                ws: _Workspace | None = None, terms: bool = False) -> _Blocks:
    """Build :class:`_Blocks` from params ``[M, 12]`` (w00, w10, w11, w20, w21, w22, the
    offsets cx, cy, cz of the box's first voxel centre from the mean, opacity, z0, nz; built
    by ``gausstr.voxelize._voxelize``), feats ``[M, C]``, boxes ``i_lo, dims [M, 3]`` (voxel
    indices) and frame index ``bidx [M]``, for a grid of ``B x X x Y x Z`` voxels of
    ``voxel_size`` metres; the pieces' row terms are computed in slices on ``workers``
    threads (:func:`_parallel`), which also run the batches. ``terms``: also
    keep each piece's float64 (u0, u1, dx, dy) of its tile's first row (for the backward)."""
    dev, dt = params.device, params.dtype
    TY, s = _TY, float(voxel_size)
    T = -(-Y // TY)  # y tiles per (b, x)
    M = params.shape[0]
    ws = ws if ws is not None else _Workspace()
    block, pg, ids, first, count = _piece_order(i_lo, dims, bidx, B, X, T, M, ws)
    P = block.shape[0]
    coef_t, gtab = _gaussian_tables(params, feats, i_lo, dims, Z, s)
    basis, penalty = _row_basis(TY, dev)
    # ptab [P + 1, 2 TY]: every piece's rows (a' [TY], h [TY]); the last is the padding piece
    ptab = ws.get("ptab", (P + 1) * 2 * TY, dt, dev).view(P + 1, 2 * TY)
    ptab[P, :TY], ptab[P, TY:] = 0.0, -math.inf
    pterm = None
    if terms:  # [P + 1, 4] (u0, u1, dx, dy); the padding piece's are 0
        pterm = ws.get("pterm", (P + 1) * 4, torch.float64, dev).view(P + 1, 4)
        pterm[P] = 0.0
    rows = _PieceRows(block=block, pg=pg, coef_t=coef_t, basis=basis, penalty=penalty,
                      ptab=ptab, pterm=pterm, X=X, T=T, s=s, ws=ws)
    _parallel(-(-P // _PLAN_PIECES), rows, workers)

    return _Blocks(pg=pg, ptab=ptab, gtab=gtab, pterm=pterm, ids=ids, first=first[ids],
                   count=count, P=P, TY=TY, T=T, C=feats.shape[1], s=s, workers=workers,
                   ws=ws)


def _piece_order(i_lo: Tensor, dims: Tensor, bidx: Tensor, B: int, X: int, T: int, M: int,
                 ws: _Workspace) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """The pieces of the ``M`` Gaussians' boxes ``i_lo, dims`` (frames ``bidx``) in block
    order, by one stable sort of their block indices ``(b * X + x) * T + t``:
    ``(block [P], pg [P + 1], ids [U], first [B X T], count [U])``: each piece's block and
    Gaussian (the last of ``pg``, index P, is the padding piece: Gaussian M), the non-empty
    blocks sorted by piece count (descending), every block's first piece and the non-empty
    ones' piece counts. The [P] integer arrays live in the workspace ``ws`` (no page
    faults), int32 when they fit."""
    dev = i_lo.device
    TY = _TY
    x0, y0, _ = i_lo.unbind(1)
    nx, ny, _ = dims.unbind(1)
    t0 = torch.div(y0, TY, rounding_mode="floor")
    nt = torch.div(y0 + ny - 1, TY, rounding_mode="floor") - t0 + 1
    npc = nx * nt  # [M] pieces per Gaussian
    P = int(npc.sum())
    # piece q of Gaussian g: local index l = jx * nt + jt -> block base_g + jx * T + jt
    idt = torch.int32 if max(B * X * T, P + 1, M + 1) < 2**31 else torch.int64
    startg = torch.cumsum(npc, 0) - npc
    gp = ws.get("gp", P, idt, dev)  # Gaussian of each piece: cumsum of its start marks
    marks = ws.get("marks", P, idt, dev).zero_()
    marks.index_fill_(0, startg[1:], 1)
    torch.cumsum(marks, 0, out=gp)
    ints = torch.stack([startg, nt, (bidx * X + x0) * T + t0]).to(idt)  # [3, M]
    pint = ws.get("pint", 3 * P, idt, dev).view(3, P)
    for r in range(3):
        torch.index_select(ints[r], 0, gp, out=pint[r])
    start, nt_p, key = pint  # key starts as the Gaussian's first block, base
    local = torch.arange(P, device=dev, dtype=idt, out=ws.get("local", P, idt, dev))
    local -= start
    jx = torch.div(local, nt_p, rounding_mode="floor", out=marks)
    key += local
    key += jx.mul_(nt_p.neg_().add_(T))  # + jx * (T - nt)
    block = ws.get("block", P, idt, dev)
    order = ws.get("order", P, torch.int64, dev)
    torch.sort(key, stable=True, out=(block, order))
    pg = ws.get("pg", P + 1, idt, dev)  # [P + 1] Gaussian of each piece in block order; padding
    torch.index_select(gp, 0, order, out=pg[:P])
    pg[P] = M
    count = torch.bincount(key, minlength=B * X * T)
    first = torch.cumsum(count, 0) - count
    count, ids = torch.sort(count, descending=True, stable=True)
    U = int((count > 0).sum())
    return block, pg, ids[:U], first, count[:U]


def _gaussian_tables(params: Tensor, feats: Tensor, i_lo: Tensor, dims: Tensor, Z: int,
                     s: float) -> tuple[Tensor, Tensor]:
    """Per Gaussian: ``coef_t [11, M]`` float64, the coefficients of its pieces' row terms
    (:class:`_PieceRows`), and ``gtab [M + 1, Z + C + 1]`` (:attr:`_Blocks.gtab`)."""
    dev, dt = params.device, params.dtype
    M = params.shape[0]
    x0, y0, z0 = i_lo.unbind(1)
    _, ny, nz = dims.unbind(1)
    # per Gaussian, float64: the row terms of a piece in block (x, t) are, with the absolute
    # offsets dx = DX0 + s x and dy = DY0 + s TY t of the block's first row from the mean,
    #   u0 = w00 dx,  u1 = w10 dx + w11 dy,  a' = w20' dx + w21' dy + w22' cz   (' = / sqrt 2)
    # and along the tile's rows i: a'(i) = a' + w21' s i, h(i) = -0.5 (u0^2 + (u1 + w11 s i)^2)
    p = params.double()
    w00, w10, w11, w20, w21, w22, cx, cy, cz = p[:, :9].unbind(1)
    coef = torch.stack([w00, w10, w11, w20 * _RSQRT2, w21 * _RSQRT2, w22 * cz * _RSQRT2,
                        cx - s * x0.double(), cy - s * y0.double(), w11 * s,
                        y0.double(), (y0 + ny).double()], 1)  # [M, 11]
    # per Gaussian: b' k over the grid's z (+inf outside the box), rhs (o f, o)
    k = torch.arange(Z, device=dev)[None] - z0[:, None]  # [M, Z]
    kb = (w22 * (s * _RSQRT2))[:, None] * k.double()
    kb = kb.masked_fill((k < 0) | (k >= nz[:, None]), math.inf)
    o = params[:, 9:10]
    C = feats.shape[1]
    gtab = torch.zeros(M + 1, Z + C + 1, dtype=dt, device=dev)  # last: padding
    gtab[:M, :Z] = kb
    gtab[M, :Z] = math.inf
    gtab[:M, Z:Z + C] = feats * o
    gtab[:M, Z + C] = o[:, 0]
    return coef.T.contiguous(), gtab  # coef_t: gathered columns are contiguous rows


def _row_basis(TY: int, dev) -> tuple[Tensor, Tensor]:
    """``(basis [5 + TY, 2 TY], penalty [TY, (TY + 1)^2])`` float64: a tile's rows
    ``[a'(i) | h(i)] = [a', w21' s, h0, h1, h2, pen_0..pen_TY-1] @ basis``, i = 0..TY-1,
    and the row penalties pen by code ``first * (TY + 1) + end`` of the rows [first, end)
    inside the box (0 there, else _FAR: exp -> 0)."""
    i = torch.arange(TY, device=dev, dtype=torch.float64)
    basis = torch.zeros(5 + TY, 2 * TY, dtype=torch.float64, device=dev)
    basis[0, :TY], basis[1, :TY] = 1.0, i
    basis[2, TY:], basis[3, TY:], basis[4, TY:] = 1.0, i, i * i
    basis[5:, TY:] = torch.eye(TY, dtype=torch.float64, device=dev)
    W1 = TY + 1
    lo_hi = torch.arange(W1 * W1, device=dev)
    lo, hi = lo_hi // W1, lo_hi % W1
    penalty = torch.where((i[:, None] >= lo) & (i[:, None] < hi), 0.0,
                          _FAR).to(torch.float64)  # [TY, W1^2]
    return basis, penalty


@dataclass(frozen=True, eq=False)
class _PieceRows:
    """``rows(q, state)``: the rows of the pieces of slice ``q`` (``_PLAN_PIECES`` pieces)
    into ``ptab`` (and their terms into ``pterm``), for :func:`_parallel`; ``rows(None, k)``
    is worker ``k``'s slice buffers (in the workspace)."""

    block: Tensor  # [P] each piece's block
    pg: Tensor  # [P + 1] each piece's Gaussian
    coef_t: Tensor  # [11, M] float64 per-Gaussian coefficients (:func:`_gaussian_tables`)
    basis: Tensor  # [5 + TY, 2 TY] (:func:`_row_basis`)
    penalty: Tensor  # [TY, (TY + 1)^2]
    ptab: Tensor  # [P + 1, 2 TY] out: a' [TY], h [TY]
    pterm: Tensor | None  # [P + 1, 4] out: u0, u1, dx, dy (or None)
    X: int
    T: int
    s: float
    ws: _Workspace

    def __call__(self, q, state):
        TY, T, X, s, dev = _TY, self.T, self.X, self.s, self.block.device
        P = self.block.shape[0]
        W1 = TY + 1
        if q is None:  # state = the worker's index: its buffers
            n = min(P, _PLAN_PIECES)
            return (self.ws.get((state, "c"), 11 * n, torch.float64, dev),
                    self.ws.get((state, "cm"), (5 + TY) * n, torch.float64, dev),
                    self.ws.get((state, "rows"), 2 * TY * n, torch.float64, dev))
        b_c, b_cm, b_rows = state
        sl = slice(q * _PLAN_PIECES, min(P, (q + 1) * _PLAN_PIECES))
        blk = self.block[sl]
        xt = torch.div(blk, T, rounding_mode="floor")
        t = (blk - xt * T).double()  # the piece's tile and x
        x = (xt % X).double()
        g = self.pg[sl]
        n = g.shape[0]
        c = b_c[:11 * n].view(11, n)  # [11, n]: row by row (faster than a dim-1 gather)
        for r in range(11):
            torch.index_select(self.coef_t[r], 0, g, out=c[r])
        w00, w10, w11, w20, w21, w22cz, dx0, dy0, sl1, y0_, y1_ = c
        dx = torch.addcmul(dx0, x, dx0.new_tensor(s))
        dy = torch.addcmul(dy0, t, dy0.new_tensor(s * TY))
        u0, u1 = w00 * dx, torch.addcmul(w10 * dx, w11, dy)
        cm = b_cm[:(5 + TY) * n].view(5 + TY, n)
        torch.addcmul(torch.addcmul(w22cz, w20, dx), w21, dy, out=cm[0])  # a' on row 0
        torch.mul(w21, s, out=cm[1])  # its slope per row
        torch.addcmul(u0 * u0, u1, u1, out=cm[2]).mul_(-0.5)  # h = h0 + h1 i + h2 i^2
        torch.mul(u1, sl1, out=cm[3]).neg_()
        torch.mul(sl1, sl1, out=cm[4]).mul_(-0.5)
        ty0 = t * TY  # rows of the tile inside the box: [lo, hi)
        code = torch.addcmul((y1_ - ty0).clamp_(0, TY), (y0_ - ty0).clamp_(0, TY),
                             ty0.new_tensor(W1)).long()
        for r in range(TY):
            torch.index_select(self.penalty[r], 0, code, out=cm[5 + r])
        # float64 -> working dtype: one rounding
        self.ptab[sl] = _bmm(cm.T, self.basis, b_rows[:n * 2 * TY].view(n, 2 * TY))
        if self.pterm is not None:
            for r, v in enumerate((u0, u1, dx, dy)):
                self.pterm[sl, r] = v


@dataclass(frozen=True, eq=False)
class _Batches:
    """Blocks in batches of similar piece count whose working memory stays under a cap (built
    by :func:`_batches`); a block with more pieces than fit is split over several batches
    ("spans")."""

    spans: list  # per batch: list of (u0, u1, j0, j1): blocks u0:u1, their pieces j0:j1
    split: list  # per batch: whether it is one block split over several spans
    batch_of: dict  # block u0 of a batch's first span -> that batch's index
    slots: Tensor | None  # [S] the piece of every slot of the whole-block batches, block u's
    # at off[u]:off[u] + width (padding: piece P); None without blocks
    off: list  # [U] each block's first slot
    n_pc: int  # the most piece slots of any span
    n_bl: int  # the most blocks of any span


def _batches(bl: _Blocks, cap_bytes: int, per_piece: int, per_block: int) -> _Batches:
    """:class:`_Batches` of ``bl``'s blocks whose working memory (``per_piece`` bytes per
    piece slot, ``per_block`` per block) stays under ``cap_bytes`` (and ``_BATCH_BYTES``)."""
    dev = bl.gtab.device
    if cap_bytes < per_piece + per_block:
        raise GausstrError(f"memory_cap_mb={cap_bytes / 2**20:g} is too small: one block "
                           f"of work needs {(per_piece + per_block) / 2**20:.3g} MiB; "
                           f"raise the cap")
    cap_bytes = min(cap_bytes, _BATCH_BYTES)
    counts = bl.count.tolist()
    neg = [-c for c in counts]  # ascending, for bisect
    U, i = len(counts), 0
    spans, split, width = [], [], []  # width: (slots per block or 0, blocks)
    while i < U:
        m = counts[i]
        if per_piece * m + per_block <= cap_bytes:
            # blocks with at least _FILL * m pieces, as many as the budget holds
            n_fit = max(1, (cap_bytes - per_block) // (per_piece * m + per_block))
            j = min(bisect.bisect_right(neg, -math.ceil(_FILL * m), i), i + n_fit)
            spans.append([(i, j, 0, m)])
            width.append((m, j - i))
            split.append(False)
        else:  # one block, its pieces over several batches
            mc = max(1, (cap_bytes - per_block) // per_piece)
            spans.append([(i, i + 1, j, min(m, j + mc)) for j in range(0, m, mc)])
            width.append((0, 1))
            split.append(True)
            j = i + 1
        i = j
    n_pc = max((u1 - u0) * (j1 - j0) for sp in spans for u0, u1, j0, j1 in sp) if U else 0
    n_bl = max((u1 - u0) for sp in spans for u0, u1, _, _ in sp) if U else 0
    batch_of = {sp[0][0]: i for i, sp in enumerate(spans)}
    slots, off = None, []
    if U:
        # the pieces of every block padded to its batch's width, one index tensor: block u's
        # slots are [off_u, off_u + width_u) (the [S] arrays in the workspace: no page faults)
        ws = bl.ws
        w_u = torch.repeat_interleave(torch.tensor([w for w, _ in width], device=dev),
                                      torch.tensor([n for _, n in width], device=dev))
        off = torch.cumsum(w_u, 0) - w_u
        S = int(w_u.sum())
        ru = ws.get("ru", S, torch.int64, dev)  # the block of each slot
        marks = ws.get("smarks", S, torch.int64, dev).zero_()
        starts = off[w_u > 0]
        marks.index_fill_(0, starts[1:], 1)
        torch.cumsum(marks, 0, out=ru)
        ru = torch.index_select((w_u > 0).nonzero().squeeze(1), 0, ru, out=marks)
        rank = torch.arange(S, device=dev, out=ws.get("rank", S, torch.int64, dev))
        rank -= torch.index_select(off, 0, ru, out=ws.get("tmp", S, torch.int64, dev))
        cnt = torch.index_select(bl.count, 0, ru, out=ws.get("tmp", S, torch.int64, dev))
        keep = torch.lt(rank, cnt, out=ws.get("keep", S, torch.bool, dev))
        slots = torch.index_select(bl.first, 0, ru, out=ws.get("slots", S, torch.int64, dev))
        slots += rank
        slots.masked_fill_(~keep, bl.P)
        off = off.tolist()
    return _Batches(spans=spans, split=split, batch_of=batch_of, slots=slots, off=off,
                    n_pc=n_pc, n_bl=n_bl)


def _piece_weights(bl: _Blocks, Z: int, idx: Tensor, Ub: int, buf, t_out: Tensor | None = None):
    """``(w [Ub, m, TY * Z], gt [Ub, m, Z + C + 1], g [Ub * m])`` of the pieces ``idx
    [Ub * m]`` of ``Ub`` blocks: the weights w = exp(h - (a' + b' k)^2) (in place in one
    buffer), the gathered Gaussian rows and the Gaussians. With ``t_out`` (``[Ub * m, TY, Z]``)
    also t = a' + b' k there (+inf outside the z-range)."""
    TY = bl.TY
    V = TY * Z
    C1 = bl.gtab.shape[1] - Z
    s_pt, s_gt, s_w = buf[:3]
    n = idx.numel()
    pt = torch.index_select(bl.ptab, 0, idx, out=s_pt[:n * 2 * TY].view(n, 2 * TY))
    g = torch.index_select(bl.pg, 0, idx, out=buf[-1][:n])  # [n] Gaussians
    gt = torch.index_select(bl.gtab, 0, g, out=s_gt[:n * (Z + C1)].view(n, Z + C1))
    w = torch.add(pt[:, :TY, None], gt[:, None, :Z], out=s_w[:n * V].view(n, TY, Z))
    if t_out is not None:
        t_out.copy_(w)
    torch.addcmul(pt[:, TY:, None], w, w, value=-1.0, out=w)
    _exp_(w)
    return w.view(Ub, n // Ub, V), gt.view(Ub, n // Ub, Z + C1), g


def _scratch(bl: _Blocks, k, sizes) -> tuple:
    """Worker ``k``'s scratch buffers of ``sizes`` (numel, dtype) from the workspace."""
    return tuple(bl.ws.get((k, i), n, t, bl.gtab.device) for i, (n, t) in enumerate(sizes))


def _forward_blocks(bl: _Blocks, n_blocks: int, Z: int, cap_bytes: int, eps: float | None
                    ) -> tuple[Tensor, Tensor]:
    """``(density [n_blocks, TY * Z], features [n_blocks, TY * Z, C])`` per block: the feature
    numerator, or with ``eps`` set the normalised features (0 where density < eps), written
    block by block as each is completed (no pass over the whole grid afterwards), in batches
    (:class:`_Batches`); a split block's partial sums are added up."""
    TY, C, C1 = bl.TY, bl.C, bl.gtab.shape[1] - Z
    dev, dt = bl.gtab.device, bl.gtab.dtype
    e = bl.gtab.element_size()
    V = TY * Z
    density = bl.gtab.new_zeros(n_blocks, V)
    feats = _zeros((n_blocks, V, C), bl.gtab)
    # working memory: weights, gathered piece / Gaussian rows and index per piece; product
    # and normalised features per block
    bt = _batches(bl, cap_bytes, e * (V + Z + C1 + 2 * TY + 1) + 8 * 3, e * V * (C + 2) + 8 * 3)
    n_pc, n_bl = bt.n_pc, bt.n_bl

    def do_batch(i, buf):
        s_o, s_d, s_f = buf[3:6]
        spans = bt.spans[i]
        if not bt.split[i]:  # whole blocks: density, then features from the normalised weights
            (u0, u1, j0, j1), = spans
            Ub, mb = u1 - u0, j1 - j0
            w, gt, _ = _piece_weights(bl, Z, bt.slots[bt.off[u0]:bt.off[u0] + Ub * mb], Ub, buf)
            o = s_o[:Ub * mb].view(Ub, 1, mb)
            o.copy_(gt[:, None, :, Z + C])
            d = _bmm(o, w, s_d[:Ub * V].view(Ub, 1, V)).view(Ub, V)  # density [Ub, V]
            ids = bl.ids[u0:u1]
            _scatter_rows(density, ids, d)
            if C:
                if eps is not None:  # (no gradient through here)
                    w.mul_(torch.where(d >= eps, d.reciprocal(), 0.0)[:, None, :])
                f = _bmm(w.transpose(1, 2), gt[:, :, Z:Z + C], s_f[:Ub * V * C].view(Ub, V, C))
                _scatter_rows(feats, ids, f)
            return
        # one block, its pieces over several batches: partial sums added, normalised at the end
        u0 = spans[0][0]
        d_acc, f_acc = density.new_zeros(1, V), density.new_zeros(1, V, C)
        for _, _, j0, j1 in spans:
            idx = torch.arange(j0, j1, device=dev) + bl.first[u0]
            w, gt, _ = _piece_weights(bl, Z, idx, 1, buf)
            d_acc += torch.bmm(gt[:, None, :, Z + C], w)[:, 0]
            if C:
                f_acc += torch.bmm(w.transpose(1, 2), gt[:, :, Z:Z + C])
        ids = bl.ids[u0:u0 + 1]
        _scatter_rows(density, ids, d_acc)
        if C:
            if eps is not None:
                f_acc *= torch.where(d_acc >= eps, d_acc.reciprocal(), 0.0)[..., None]
            _scatter_rows(feats, ids, f_acc)

    def batch(i, buf):
        if i is None:  # worker buf's (piece rows, Gaussian rows, weights, opacities, density,
            # features, Gaussian ids)
            return _scratch(bl, buf, [
                (n_pc * 2 * TY, dt), (n_pc * (Z + C1), dt), (n_pc * V, dt), (n_pc, dt),
                (n_bl * V, dt), (n_bl * V * C, dt), (n_pc, bl.pg.dtype)])
        do_batch(i, buf)

    # CPU with several threads: the batches on worker threads, each single-threaded
    _parallel(len(bt.spans), batch, bl.workers if len(bt.spans) >= 4 else 1)
    return density, feats


def _backward_blocks(bl: _Blocks, params: Tensor, feats: Tensor, g_d: Tensor | None,
                     g_f: Tensor | None, Z: int, cap_bytes: int, need_p: bool, need_f: bool,
                     norm: tuple | None = None) -> tuple[Tensor | None, Tensor | None]:
    """Gradients ``(g_params [M, 12], g_feats [M, C])`` (None where not needed) of the block
    forward's outputs ``density [NB, V]`` and feature numerator ``[NB, V, C]`` from their
    gradients ``g_d [NB, V]`` / ``g_f [NB, V, C]`` (either may be None), in the forward's
    batches (weights recomputed, nothing per pair stored). With ``norm = (inv [NB, V],
    features [NB, V, C])`` the features output was normalised, f = numerator * inv (inv =
    1 / density, 0 below eps), and ``g_f`` is its gradient: per block it becomes
    g_numerator = g_f * inv and g_density - inv * sum_c g_f f.

    Per piece j and voxel v = (row i, z k) of its block, with w = exp(E) and the numerator
    sum_j w o_j f_j: dL/d(o f)_j = sum_v w g_f[v]; dL/do_j (density part) = sum_v w g_d[v];
    dL/dE[j, v] = G = w (o_j g_d[v] + o_j f_j . g_f[v]). With E = h_i - t_ik^2, t = a'_i +
    b' k, h_i = -0.5 (u0^2 + (u1 + sl1 i)^2), a'_i = a' + sla i: dL/dh_i = sum_k G,
    dL/da'_i = -2 sum_k G t, dL/db' = -2 sum_ik G t k, then the chain to (W, c) through
    u0 = w00 dx, u1 = w10 dx + w11 dy, a' = (w20 dx + w21 dy + w22 cz) / sqrt 2,
    sl1 = w11 s, sla = w21 s / sqrt 2, b' = w22 s / sqrt 2 (dx, dy: the tile's offsets)."""
    TY, C, C1 = bl.TY, bl.C, bl.gtab.shape[1] - Z
    dev, dt = bl.gtab.device, bl.gtab.dtype
    e = bl.gtab.element_size()
    V = TY * Z
    M = params.shape[0]
    bt = _batches(bl, cap_bytes, e * (3 * V + Z + C1 + 4 * TY + 2 * C + 16) + 8 * 8,
                  e * V * (2 * C + 2) + 8 * 3)
    n_pc, n_bl = bt.n_pc, bt.n_bl
    pad_p = torch.cat([params.detach(), params.new_zeros(1, params.shape[1])])  # [M + 1, 12]
    pad_f = torch.cat([feats.detach(), feats.new_zeros(1, C)])  # [M + 1, C]
    # z offsets in each Gaussian's box, finite everywhere (t, not w, needs them)
    krel = torch.arange(Z, device=dev, dtype=dt)[None] - pad_p[:, 10:11]  # [M + 1, Z]
    i = torch.arange(TY, device=dev, dtype=dt)
    mom = torch.stack([torch.ones_like(i), i, i * i], 1)  # [TY, 3]: sums of i^0, i^1, i^2
    spans = _BackwardSpans(bl=bl, bt=bt, pad_p=pad_p, pad_f=pad_f, krel=krel, mom=mom, g_d=g_d,
                           g_f=g_f, norm=norm, Z=Z, need_p=need_p, need_f=need_f)
    acc = {}  # per worker: (g_params [M + 1, 10], g_feats [M + 1, C])

    def batch(i, buf):
        if i is None:  # worker buf's scratch and gradient accumulators
            acc[buf] = (params.new_zeros(M + 1, 10), feats.new_zeros(M + 1, C))
            return _scratch(bl, buf, [
                (n_pc * 2 * TY, dt), (n_pc * (Z + C1), dt), (n_pc * V, dt), (1, dt), (1, dt),
                (1, dt), (n_pc * V, dt), (n_bl * V, dt), (n_bl * V * C, dt), (n_pc * C, dt),
                (n_pc * V, dt), (n_bl * V * C if norm is not None else 1, dt),
                (n_pc, bl.pg.dtype)]) + (buf,)
        *bufs, k = buf
        for span in bt.spans[i]:
            spans(span, bufs, acc[k])

    _parallel(len(bt.spans), batch, bl.workers if len(bt.spans) >= 4 else 1)
    g_params = g_feats = None
    if need_p:
        g_params = params.new_zeros(params.shape)
        g_params[:, :10] = sum(a[0] for a in acc.values())[:M]  # z0, nz: no gradient
    if need_f:
        g_feats = sum(a[1] for a in acc.values())[:M]
    return g_params, g_feats


@dataclass(frozen=True, eq=False)
class _BackwardSpans:
    """``spans(span, buf, acc)``: one span's gradients (:func:`_backward_blocks`, which has
    the equations) added into a worker's accumulators ``acc = (g_params [M + 1, 10],
    g_feats [M + 1, C])``, with its scratch buffers ``buf``."""

    bl: _Blocks
    bt: _Batches
    pad_p: Tensor  # [M + 1, 12] params, the padding Gaussian's 0
    pad_f: Tensor  # [M + 1, C] feats, likewise
    krel: Tensor  # [M + 1, Z] z offsets in each Gaussian's box
    mom: Tensor  # [TY, 3] i^0, i^1, i^2
    g_d: Tensor | None  # [NB, V]
    g_f: Tensor | None  # [NB, V, C]
    norm: tuple | None  # (inv [NB, V], features [NB, V, C])
    Z: int
    need_p: bool
    need_f: bool

    def __call__(self, span, buf, acc):
        bl, bt, Z, need_p = self.bl, self.bt, self.Z, self.need_p
        TY, C, V = bl.TY, bl.C, bl.TY * Z
        s_t, s_a, s_g = buf[6], buf[9], buf[10]
        gp_acc, gf_acc = acc
        u0, u1, j0, j1 = span
        Ub, mb = u1 - u0, j1 - j0
        n = Ub * mb
        idx = (bt.slots[bt.off[u0]:bt.off[u0] + n] if not bt.split[bt.batch_of[u0]]
               else torch.arange(j0, j1, device=bl.gtab.device) + bl.first[u0])
        t = s_t[:n * V].view(n, TY, Z)
        w, gt, g = _piece_weights(bl, Z, idx, Ub, buf, t_out=t if need_p else None)
        o = gt[..., Z + C]  # [Ub, m]
        G = None
        gdb, gfb = self._output_grads(bl.ids[u0:u1], buf)
        if gfb is not None:
            A = torch.bmm(w, gfb, out=s_a[:n * C].view(Ub, mb, C))  # sum_v w g_f [Ub, m, C]
            f_g = self.pad_f[g].view(Ub, mb, C)
            if self.need_f:
                gf_acc.index_add_(0, g, (A * o[..., None]).view(n, C))
            if need_p:
                go = (A * f_g).sum(-1)  # [Ub, m]
                # o f . g_f[v] for every voxel: [Ub, m, C] @ [Ub, C, V]
                G = torch.bmm(gt[..., Z:Z + C], gfb.transpose(1, 2),
                              out=s_g[:n * V].view(Ub, mb, V))
        if not need_p:
            return
        if gdb is not None:
            go_d = torch.bmm(w, gdb[..., None])[..., 0]  # sum_v w g_d [Ub, m]
            go = go_d if G is None else go + go_d
            od = o[..., None] * gdb[:, None, :]
            G = od if G is None else G.add_(od)
        elif G is None:  # nothing flows back
            return
        G.mul_(w)  # dL/dE [Ub, m, V]
        gp_acc.index_add_(0, g, self._param_grads(G.view(n, TY, Z), t, idx, g, go.reshape(n)))

    def _output_grads(self, ids: Tensor, buf) -> tuple[Tensor | None, Tensor | None]:
        """``(g_density [Ub, V], g_numerator [Ub, V, C])`` (None where none flows) of the
        blocks ``ids``, gathered into ``buf``; through the normalisation with ``norm``."""
        Ub, V, C = ids.shape[0], self.bl.TY * self.Z, self.bl.C
        s_gd, s_gf, s_fo = buf[7], buf[8], buf[11]
        gfb = gdb = None
        if C and self.g_f is not None:
            gfb = torch.index_select(self.g_f, 0, ids, out=s_gf[:Ub * V * C].view(Ub, V, C))
        if self.g_d is not None:
            gdb = torch.index_select(self.g_d, 0, ids, out=s_gd[:Ub * V].view(Ub, V))
        if self.norm is not None and gfb is not None:  # through f = numerator * inv
            inv_b = self.norm[0][ids]  # [Ub, V]
            f_b = torch.index_select(self.norm[1], 0, ids,
                                     out=s_fo[:Ub * V * C].view(Ub, V, C))
            corr = (gfb * f_b).sum(-1).mul_(inv_b)
            gdb = corr.neg_() if gdb is None else gdb.sub_(corr)
            gfb.mul_(inv_b[..., None])
        return gdb, gfb

    def _param_grads(self, G3: Tensor, t: Tensor, idx: Tensor, g: Tensor, go: Tensor
                     ) -> Tensor:
        """``[n, 10]`` gradients of the ``n`` pieces ``idx`` (Gaussians ``g``) w.r.t. params
        0..9 from dL/dE ``G3 [n, TY, Z]``, t ``[n, TY, Z]`` (overwritten) and dL/do ``go [n]``:
        the chain through the rows' terms."""
        s, r2, dt = self.bl.s, _RSQRT2, G3.dtype
        Gh = G3.sum(2)  # [n, TY]
        # (t = +inf outside the z-range, where G = 0: the NaN of inf * 0 is set to 0)
        Gt = torch.nan_to_num_(t.mul_(G3), nan=0.0)
        Ga = Gt.sum(2).mul_(-2.0)  # dL/da'_i [n, TY]
        Gb = (Gt.sum(1) * self.krel[g]).sum(1).mul_(-2.0)  # dL/db' [n]
        S = Gh @ self.mom  # [n, 3]: sum_i G_h i^0, i^1, i^2
        Aa = Ga @ self.mom[:, :2]  # [n, 2]
        pt = self.bl.pterm.index_select(0, idx).to(dt)  # [n, 4] u0, u1, dx, dy
        pu0, pu1, dx, dy = pt.unbind(1)
        p = self.pad_p[g]
        w00, w10, w11, w20, w21, w22, cz = p[:, 0], p[:, 1], p[:, 2], p[:, 3], p[:, 4], \
            p[:, 5], p[:, 8]
        sl1 = w11 * s
        gu0 = -pu0 * S[:, 0]
        gu1 = -(pu1 * S[:, 0] + sl1 * S[:, 1])
        gsl1 = -(pu1 * S[:, 1] + sl1 * S[:, 2])
        ga, gsla = Aa[:, 0], Aa[:, 1]
        return torch.stack([
            gu0 * dx, gu1 * dx, gu1 * dy + gsl1 * s,
            ga * dx * r2, ga * dy * r2 + gsla * (s * r2), ga * cz * r2 + Gb * (s * r2),
            gu0 * w00 + gu1 * w10 + ga * w20 * r2, gu1 * w11 + ga * w21 * r2, ga * w22 * r2,
            go], 1)


class _VoxelizeFn(torch.autograd.Function):
    """(params [M, 12], feats [M, C]) -> (density [B, X, Y, Z], features [B, X, Y, Z, C],
    normalised: 0 where density < eps); forward by blocks (:func:`_forward_blocks`),
    backward by the same blocks with the weights recomputed (:func:`_backward_blocks`; the
    plan rebuilt from ``geo``: boxes, frames and voxel size)."""

    @staticmethod
    def forward(ctx, params: Tensor, feats: Tensor, geo: tuple, blocks: _Blocks | None,
                shape: tuple, cap_bytes: int, eps: float, workers: int):
        B, X, Y, Z = shape
        C = feats.shape[1]
        if blocks is None:  # nothing in the volume
            density, fout = params.new_zeros(B, X, Y, Z), params.new_zeros(B, X, Y, Z, C)
        else:
            density, fout = _forward_blocks(blocks, B * X * blocks.T, Z, cap_bytes, eps)
            Yp = blocks.T * blocks.TY  # Y padded to whole tiles: crop (no copy when Yp == Y)
            density = density.view(B, X, Yp, Z)[:, :, :Y].contiguous()
            fout = fout.view(B, X, Yp, Z, C)[:, :, :Y].contiguous()
        ctx.geo, ctx.shape, ctx.cap_bytes, ctx.eps = geo, shape, cap_bytes, eps
        ctx.workers = workers  # the backward spreads its batches over as many threads
        # (the outputs are recomputed in the backward, not saved: no 54 MB kept per call, and
        # callers may modify them in place)
        ctx.save_for_backward(params, feats)
        return density, fout

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g_density: Tensor | None, g_fout: Tensor | None):
        params, feats = (t.detach() for t in ctx.saved_tensors)
        i_lo, dims, bidx, voxel_size = ctx.geo
        B, X, Y, Z = ctx.shape
        need_p, need_f = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        M, C = params.shape[0], feats.shape[1]
        none = (None,) * 6
        if not M:
            return (torch.zeros_like(params) if need_p else None,
                    torch.zeros_like(feats) if need_f else None) + none
        with _one_thread(params.device, ctx.workers) as ot, _workspace() as ws:
            bl = _block_plan(params.detach(), feats.detach(), i_lo, dims, bidx, B, X, Y, Z,
                             voxel_size, ot.workers, ws, terms=True)
            Yp, NB, V = bl.T * bl.TY, B * X * bl.T, bl.TY * Z

            def blocks(x, tail):  # [B, X, Y, Z, *tail] -> [NB, V, *tail], padded to tiles
                if Yp != Y:
                    x = torch.nn.functional.pad(x, (0, 0) * (len(tail) + 1) + (0, Yp - Y))
                return x.reshape(NB, V, *tail)

            g_d = None if g_density is None else blocks(g_density, ())
            g_f = norm = None
            if C and g_fout is not None:
                g_f = blocks(g_fout, (C,))
                d, f = _forward_blocks(bl, NB, Z, ctx.cap_bytes, ctx.eps)  # the outputs again
                norm = (torch.where(d >= ctx.eps, d.reciprocal(), 0.0), f)
            g_params, g_feats = _backward_blocks(bl, params, feats, g_d, g_f, Z,
                                                 ctx.cap_bytes, need_p, need_f, norm)
        if need_f and g_feats is None:
            g_feats = torch.zeros_like(feats)
        return (g_params, g_feats) + none

