"""Pure-PyTorch tile-based rasterizer (CPU and CUDA) with an analytic backward.

Compositing rules, per pixel (centre ``p = (i + 0.5, j + 0.5)``) and Gaussian ``k`` in front-to-back
order of the centres' camera depth: ``d = mean2d - p``,
``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy`` (conic ``(a, b, c)``),
``alpha = min(0.999, opacity * exp(-sigma))``; the pair is skipped when the pixel lies outside
the Gaussian's box ``|dx| <= r, |dy| <= r`` (``r`` its integer radius) or ``alpha < 1/255``;
the pixel stops (exclusive) at the first Gaussian that would bring its transmittance to
<= 1e-4. Outputs: ``F = sum w_k f_k``, ``D = sum w_k z_k``, ``A = 1 - prod (1 - alpha_k)`` with
``w_k = alpha_k prod_{j<k} (1 - alpha_j)``. (For PD conics ``sigma >= 0``, so gsplat's
``sigma < 0`` skip never fires; with opacities <= 1 the box test never fires either, since
``alpha < 1/255`` beyond 3.33 sigma.)

Pipeline:

1. **Binning** (:func:`bin_gaussians`). Each Gaussian is listed in every ``tile_size`` x
   ``tile_size`` tile that its possible footprint touches: the radius box intersected with the
   opacity-aware ellipse bounding box ``|dx| <= sqrt(2 ln(255 o) Sigma_xx)`` (outside it
   ``alpha < 1/255``, so this only removes pairs that are skipped anyway). Intersections are
   sorted by (camera, tile, depth) with a stable sort (ties keep Gaussian order).
2. **Forward.** Tiles are processed in chunks (``chunk_tiles``; tiles ordered by list length so
   the padding is small), each tile's list in steps of ``chunk_gaussians`` with every pixel's
   transmittance carried between steps, features ``chunk_channels`` at a time. ``sigma`` of a
   whole step is one matmul of a fixed per-tile pixel basis ``(x^2, xy, y^2, x, y, 1)`` (tile-
   local coordinates) with per-Gaussian coefficients. Working memory is
   ``O(chunk_tiles * tile_size^2 * (chunk_gaussians + channels))`` elements, independent of
   the number of Gaussians and of the image size (outputs aside).
3. **Backward** (:class:`_RasterizeFn`): re-walks the same tile lists front to back; with the
   forward's output ``F`` and final transmittance ``T_N`` it needs no per-pixel history:
   ``dL/da_i = T_i g.c_i - (g.F - sum_{k<=i} w_k g.c_k) / (1 - a_i) + gA T_N / (1 - a_i)``;
   the gradients of the centres and conics come from the pixel moments
   ``sum_p (1, x, y, x^2, xy, y^2) dL/dsigma`` (one matmul per step).
"""

from __future__ import annotations

import bisect
import math

import torch
from torch import Tensor

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN

__all__ = ["bin_gaussians", "rasterize_projected"]

# default working-set budgets (elements)
_PAIR_BUDGET = 1 << 22  # of one [tiles, pixels, gaussians] step
_CHAN_BUDGET = 1 << 23  # of one [tiles, pixels, channels] block
_DEFAULT_DEPTH = 256  # Gaussians of a tile's list per step
_LN255 = math.log(255.0)
_BAND = 1.5  # a chunk's tiles have lists longer than 1 / _BAND of its longest


def bin_gaussians(means2d: Tensor, radii: Tensor, depths: Tensor, image_size: tuple[int, int],
                  tile_size: int = 16, extent: Tensor | None = None,
                  conics: Tensor | None = None, levels: Tensor | None = None):
    """Bin projected Gaussians into screen tiles.

    Args:
        means2d: ``[S, N, 2]`` pixel centres (``S`` cameras).
        radii: ``[S, N]`` int radii in pixels (0 = culled).
        depths: ``[S, N]`` camera depth (sort key).
        image_size: ``(H, W)``; tile_size: pixels.
        extent: optional ``[S, N, 2]`` half extents (pixels) of the footprint that can reach
            ``alpha >= 1/255`` (negative: none); the box used is ``min(radius, extent)``.
        conics, levels: optional ``[S, N, 3]`` conics and ``[S, N]`` levels ``ln(255 o)``: a
            (Gaussian, tile) pair is dropped when ``sigma > level`` over the whole tile (exact
            minimum of the quadratic over the tile's pixel-centre rectangle), i.e. when no pixel
            of the tile can reach ``alpha >= 1/255``.
    Returns:
        ``(flat_ids [M] int64, tile_start [S*ty*tx] int64, tile_count [S*ty*tx] int64)``:
        ``flat_ids`` holds ``s * N + n`` of every intersection, grouped by tile (tile id
        ``s * ty * tx + row * tx + col``) and depth-sorted within a tile.
    """
    S, N = radii.shape
    H, W = image_size
    dev = means2d.device
    ntx, nty = math.ceil(W / tile_size), math.ceil(H / tile_size)
    n_tiles = S * ntx * nty
    with torch.no_grad():
        m = means2d.detach()
        r = radii.to(m.dtype)
        rx = r if extent is None else torch.minimum(r, extent[..., 0].detach())
        ry = r if extent is None else torch.minimum(r, extent[..., 1].detach())
        valid = (radii > 0) & (rx >= 0) & (ry >= 0)
        # a conservative pixel range (one pixel wider than the exact box test)
        x0 = torch.floor(m[..., 0] - rx - 0.5)
        x1 = torch.ceil(m[..., 0] + rx - 0.5)
        y0 = torch.floor(m[..., 1] - ry - 0.5)
        y1 = torch.ceil(m[..., 1] + ry - 0.5)
        valid = valid & torch.isfinite(x0 + x1 + y0 + y1)
        valid = valid & (x1 >= 0) & (x0 <= W - 1) & (y1 >= 0) & (y0 <= H - 1)
        zero = torch.zeros_like(x0)
        tx0 = torch.where(valid, x0.clamp(0, W - 1), zero).long() // tile_size
        tx1 = torch.where(valid, x1.clamp(0, W - 1), zero).long() // tile_size
        ty0 = torch.where(valid, y0.clamp(0, H - 1), zero).long() // tile_size
        ty1 = torch.where(valid, y1.clamp(0, H - 1), zero).long() // tile_size
        wx = tx1 - tx0 + 1
        cnt = torch.where(valid, wx * (ty1 - ty0 + 1), torch.zeros_like(wx))
        # per-camera depth order (stable), then flatten camera-major
        zd = depths.detach()
        zkey = torch.where(valid, zd, torch.full_like(zd, math.inf))
        order = torch.sort(zkey, dim=-1, stable=True).indices  # [S, N]
        ids = (order + torch.arange(S, device=dev)[:, None] * N).reshape(-1)
        cnt_o = _take(cnt.reshape(-1), ids)
        keep = cnt_o > 0
        ids = ids[keep]
        cnt_o = cnt_o[keep]
        total = int(cnt_o.sum().item()) if ids.numel() else 0
        if total == 0:
            z = torch.zeros(n_tiles, dtype=torch.long, device=dev)
            return torch.zeros(0, dtype=torch.long, device=dev), z, z.clone()
        gid = torch.repeat_interleave(ids, cnt_o)
        first = torch.cumsum(cnt_o, 0) - cnt_o
        local = torch.arange(total, device=dev) - torch.repeat_interleave(first, cnt_o)
        wxg = _take(wx.reshape(-1), gid)
        col = _take(tx0.reshape(-1), gid) + local % wxg
        row = _take(ty0.reshape(-1), gid) + local // wxg
        if conics is not None and levels is not None:
            keep = _tile_reachable(_take(m.reshape(-1, 2), gid),
                                   _take(conics.detach().reshape(-1, 3), gid),
                                   _take(levels.detach().reshape(-1), gid), row, col,
                                   tile_size, H, W)
            gid, row, col = gid[keep], row[keep], col[keep]
            if gid.numel() == 0:
                z = torch.zeros(n_tiles, dtype=torch.long, device=dev)
                return torch.zeros(0, dtype=torch.long, device=dev), z, z.clone()
        key = (gid // N) * (ntx * nty) + row * ntx + col
        key, perm = torch.sort(key, stable=True)
        flat_ids = _take(gid, perm)
        tile_count = torch.bincount(key, minlength=n_tiles)
        tile_start = torch.cumsum(tile_count, 0) - tile_count
    return flat_ids, tile_start, tile_count


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """``x[idx]`` along dim 0 via ``index_select`` (much cheaper than advanced indexing on a
    busy multi-threaded CPU); ``idx`` of any shape."""
    return x.index_select(0, idx.reshape(-1)).view(idx.shape + x.shape[1:])


def _tile_reachable(m: Tensor, con: Tensor, level: Tensor, row: Tensor, col: Tensor,
                    ts: int, H: int, W: int) -> Tensor:
    """Whether ``min sigma`` over each tile's pixel-centre rectangle is ``<= level`` (with a
    small safety margin). ``m [M, 2]``, ``con [M, 3]``, ``level, row, col [M]``."""
    dt = m.dtype
    x0 = (col * ts).to(dt) + 0.5 - m[:, 0]
    x1 = (torch.clamp((col + 1) * ts, max=W)).to(dt) - 0.5 - m[:, 0]
    y0 = (row * ts).to(dt) + 0.5 - m[:, 1]
    y1 = (torch.clamp((row + 1) * ts, max=H)).to(dt) - 0.5 - m[:, 1]
    a, b, c = con.unbind(-1)

    def q(dx, dy):
        return 0.5 * (a * dx * dx + c * dy * dy) + b * dx * dy

    inside = (x0 <= 0) & (x1 >= 0) & (y0 <= 0) & (y1 >= 0)
    best = torch.full_like(a, math.inf)
    for dx in (x0, x1):  # vertical edges: minimise over dy
        dy = torch.minimum(torch.maximum(-b * dx / c, y0), y1)
        best = torch.minimum(best, q(dx, dy))
    for dy in (y0, y1):  # horizontal edges: minimise over dx
        dx = torch.minimum(torch.maximum(-b * dy / a, x0), x1)
        best = torch.minimum(best, q(dx, dy))
    best = torch.where(inside, torch.zeros_like(best), best)
    return ~(best > level * (1 + 1e-4) + 1e-4)  # NaN-safe: NaN keeps the pair


def _plan_chunks(tile_count: Tensor, tile_size: int, n_channels: int, chunk_tiles: int,
                 chunk_gaussians: int) -> list[tuple[Tensor, int, int]]:
    """Group non-empty tiles (longest lists first): ``[(tile_ids, depth_step, max_len)]``."""
    P = tile_size * tile_size
    counts = tile_count.cpu()
    nz = torch.nonzero(counts > 0).squeeze(1)
    if nz.numel() == 0:
        return []
    c_sorted, o = torch.sort(counts[nz], descending=True, stable=True)
    tiles = nz[o]
    c_list = c_sorted.tolist()
    step_cap = chunk_gaussians if chunk_gaussians > 0 else _DEFAULT_DEPTH
    chunks = []
    i, n = 0, len(c_list)
    neg = [-c for c in c_list]  # ascending, for bisect
    while i < n:
        kc = max(1, min(c_list[i], step_cap))
        if chunk_tiles > 0:
            nt = chunk_tiles
        else:
            nt = max(1, _PAIR_BUDGET // (P * kc))
            if n_channels > 0:
                nt = min(nt, max(1, _CHAN_BUDGET // (P * n_channels)))
            # keep the padding small: stop where the lists get _BAND x shorter than the longest
            j = bisect.bisect_left(neg, -int(c_list[i] / _BAND), lo=i)
            nt = max(1, min(nt, j - i))
        chunks.append((tiles[i:i + nt].to(tile_count.device), kc, c_list[i]))
        i += nt
    return chunks


class _Scene:
    """Tile lists and chunk plan of one rasterization (shared by forward and backward)."""

    def __init__(self, S, N, H, W, ts, flat_ids, tile_start, tile_count, chunks,
                 chunk_channels):
        self.S, self.N, self.H, self.W, self.ts = S, N, H, W, ts
        self.flat_ids, self.tile_start, self.tile_count = flat_ids, tile_start, tile_count
        self.chunks = chunks
        self.chunk_channels = chunk_channels
        self.ntx = math.ceil(W / ts)
        self.nty = math.ceil(H / ts)


def _pack_params(m2d, con, opa, rad, z):
    """Per-Gaussian parameter table ``[S*N, 8]``: mx, my, a, b, c, -log(o), r, z."""
    tiny = torch.finfo(m2d.dtype).tiny
    nlo = torch.where(opa > 0, -torch.log(opa.clamp_min(tiny)), torch.full_like(opa, math.inf))
    return torch.cat([m2d, con, nlo[:, None], rad[:, None], z[:, None]], dim=1)


_PENALTY = 1e4  # added to sigma outside a Gaussian's box: exp(-1e4) == 0 in float32 / 64
_EXP_FLOOR = -80.0  # exp(-80) ~ 1.8e-35, far below ALPHA_MIN = 1/255: a skipped pair still


class _Chunk:
    """Pixel geometry of a chunk of tiles (tile-local coordinates about each tile's centre)."""

    def __init__(self, sc: _Scene, tiles: Tensor, dtype):
        ts = sc.ts
        dev = tiles.device
        per_cam = sc.ntx * sc.nty
        cam = tiles // per_cam
        rem = tiles % per_cam
        trow = rem // sc.ntx
        tcol = rem % sc.ntx
        self.T = tiles.numel()
        self.tiles = tiles
        half = 0.5 * ts
        self.ox = (tcol * ts).to(dtype) + half  # [T]
        self.oy = (trow * ts).to(dtype) + half
        li = torch.arange(ts, device=dev)
        self.loc = li.to(dtype) + 0.5 - half  # [ts] pixel-centre offsets
        ix = tcol[:, None] * ts + li[None]  # [T, ts]
        iy = trow[:, None] * ts + li[None]
        self.colv = ix < sc.W
        self.rowv = iy < sc.H
        self.off = torch.stack([~self.colv, ~self.rowv], dim=1)  # [T, 2, ts] off the image
        pv = self.rowv[:, :, None] & self.colv[:, None, :]
        rows = cam[:, None, None] * (sc.H * sc.W) + iy[:, :, None] * sc.W + ix[:, None, :]
        self.dummy = sc.S * sc.H * sc.W  # an extra buffer row takes the pixels off the image
        self.rows = torch.where(pv, rows, self.dummy).reshape(self.T, ts * ts)
        self.pvalid = pv.reshape(self.T, ts * ts)
        yy, xx = torch.meshgrid(self.loc, self.loc, indexing="ij")
        x, y = xx.reshape(-1), yy.reshape(-1)
        eye = torch.eye(ts, dtype=dtype, device=dev)
        # basis [P, 6 + 2 ts]: (x^2, xy, y^2, x, y, 1, onehot(column), onehot(row))
        self.basis = torch.cat([torch.stack([x * x, x * y, y * y, x, y, torch.ones_like(x)], -1),
                                eye.repeat(ts, 1), eye.repeat_interleave(ts, 0)], dim=1)
        self.moment_basis = self.basis[:, :6].transpose(0, 1).contiguous()  # [6, P]


def _step(sc: _Scene, ch: _Chunk, params: Tensor, k0: int, kc: int):
    """Alphas of one ``[T, P, kc]`` step of a chunk's lists.

    Returns ``(gidx [T, kc], g [T, kc, 8] gathered params, mx, my (tile-local) [T, kc],
    raw [T, P, kc] = o exp(-sigma) (0 outside the box), a [T, P, kc] = alpha used (0 where
    skipped))``.
    """
    start = _take(sc.tile_start, ch.tiles)
    count = _take(sc.tile_count, ch.tiles)
    pos = k0 + torch.arange(kc, device=params.device)
    lmask = pos[None] < count[:, None]  # [T, kc]
    M = sc.flat_ids.numel()
    gidx = _take(sc.flat_ids, (start[:, None] + pos[None]).clamp(max=M - 1))
    gidx = torch.where(lmask, gidx, 0)
    g = _take(params, gidx)  # [T, kc, 8]
    mx = g[..., 0] - ch.ox[:, None]
    my = g[..., 1] - ch.oy[:, None]
    ca, cb, cc, nlo, r = g[..., 2], g[..., 3], g[..., 4], g[..., 5], g[..., 6]
    const = 0.5 * ca * mx * mx + cb * mx * my + 0.5 * cc * my * my + nlo
    const = torch.where(lmask & torch.isfinite(const), const, _PENALTY)
    # the box test |dx| <= r, |dy| <= r (and the image border) as separable penalties
    mxy = torch.stack([mx, my], dim=1)  # [T, 2, kc]
    out = ((mxy[:, :, None, :] - ch.loc[:, None]).abs_() > r[:, None, None, :]) | ch.off[..., None]
    # minus (sigma - log(o) + penalties), so that one exp gives o * exp(-sigma)
    coef = torch.cat([torch.stack([-0.5 * ca, -cb, -0.5 * cc, ca * mx + cb * my,
                                   cb * mx + cc * my, -const], dim=1),
                      out.reshape(ch.T, -1, kc).to(params.dtype).mul_(-_PENALTY)], dim=1)
    # [P, 6 + 2 ts] @ [T, ., kc] -> [T, P, kc]; the exponent floored at _EXP_FLOOR first:
    # anything below it ends under 1/255 and is skipped either way, and torch's CPU exp takes
    # a slow path for arguments below about -87 (the box penalties, far pixels)
    raw = torch.matmul(ch.basis, coef).clamp_(min=_EXP_FLOOR).exp_()
    # alpha < 1/255 (compared in the working dtype) is skipped; alpha <= 0.999
    a = torch.nn.functional.threshold(raw, _below(ALPHA_MIN, raw.dtype), 0.0).clamp_(max=ALPHA_MAX)
    return gidx, g, mx, my, raw, a


def _below(x: float, dtype) -> float:
    """The largest value of ``dtype`` below ``x`` (so ``v > result`` iff ``v >= x``)."""
    t = torch.tensor(x, dtype=dtype)
    return float(torch.nextafter(t, torch.zeros_like(t)))


def _composite(a: Tensor, Tc: Tensor, need_inc: bool = True, keep_one_minus: bool = False):
    """Front-to-back compositing of one step; ``Tc [T, P]`` carried transmittance, 0 = done.

    Returns ``(w, inc, T_excl, Tc_new, newly_done, T_at_stop, one_minus_a)``; ``inc`` (which
    pairs are composited) is None unless ``need_inc``; ``one_minus_a`` is None unless
    ``keep_one_minus``. ``w > 0`` exactly for the composited pairs.
    """
    one_m = 1.0 - a
    if keep_one_minus:
        P_incl = torch.cat([one_m[..., :1] * Tc[..., None], one_m[..., 1:]], -1).cumprod_(-1)
    else:
        one_m[..., 0] *= Tc
        P_incl = one_m.cumprod_(dim=-1)  # Tc * prod_{j<=k} (1 - a_j)
    T_excl = torch.cat([Tc[..., None], P_incl[..., :-1]], dim=-1)
    w = a * T_excl  # already 0 for pixels done before this step (Tc = 0)
    newly_done = (Tc > 0) & (P_incl[..., -1] <= T_MIN)
    last = P_incl[..., -1].clone()
    inc = None
    if need_inc:
        inc = P_incl > T_MIN
        w.mul_(inc)
        n_inc = inc.sum(-1, keepdim=True)
        lst = torch.gather(P_incl, -1, (n_inc - 1).clamp_min(0))[..., 0]
        last = torch.where(n_inc[..., 0] > 0, lst, Tc)
    elif bool(newly_done.any()):
        kc = a.shape[-1]
        idx = newly_done.reshape(-1).nonzero().squeeze(1)
        P_s = P_incl.reshape(-1, kc).index_select(0, idx)
        inc_s = P_s > T_MIN  # [n, kc], a prefix of True
        w2 = w.view(-1, kc)
        w2.index_copy_(0, idx, w2.index_select(0, idx) * inc_s)
        n_inc = inc_s.sum(-1, keepdim=True)
        lst = torch.gather(P_s, -1, (n_inc - 1).clamp_min(0))[..., 0]
        lst = torch.where(n_inc[..., 0] > 0, lst, Tc.reshape(-1).index_select(0, idx))
        last.view(-1).index_copy_(0, idx, lst)
    Tc_new = torch.where(newly_done, 0.0, last)
    Tc_new = torch.where(Tc > 0, Tc_new, 0.0)
    return w, inc, T_excl, Tc_new, newly_done, last, (one_m if keep_one_minus else None)


def _forward(sc: _Scene, params, feat, fmap):
    """Render into flat buffers (one extra dummy row each): features ``[S*H*W+1, C]``,
    depth ``[S*H*W+1]``, alpha ``[S*H*W+1]``."""
    dtype, dev = params.dtype, params.device
    C = feat.shape[-1]
    R = sc.S * sc.H * sc.W + 1
    Fb = torch.zeros(R, C, dtype=dtype, device=dev)
    Db = torch.zeros(R, dtype=dtype, device=dev)
    Tb = torch.ones(R, dtype=dtype, device=dev)
    cch = sc.chunk_channels if sc.chunk_channels > 0 else max(C, 1)
    for tiles, kc, kmax in sc.chunks:
        ch = _Chunk(sc, tiles, dtype)
        P = ch.rows.shape[1]
        Tc = torch.ones(ch.T, P, dtype=dtype, device=dev)
        Tfin = torch.ones(ch.T, P, dtype=dtype, device=dev)
        Fl = torch.zeros(ch.T, P, C, dtype=dtype, device=dev)
        Dl = torch.zeros(ch.T, 1, P, dtype=dtype, device=dev)
        for k0 in range(0, kmax, kc):
            gidx, g, _, _, _, a = _step(sc, ch, params, k0, kc)
            w, _, _, Tc, newly, last, _ = _composite(a, Tc, need_inc=False)
            Tfin = torch.where(newly, last, Tfin)
            Dl.baddbmm_(g[..., 7][:, None, :], w.transpose(1, 2))
            fid = _take(fmap, gidx)
            if cch >= C:
                Fl.baddbmm_(w, _take(feat, fid))
            else:
                for c0 in range(0, C, cch):
                    c1 = min(C, c0 + cch)
                    Fl[..., c0:c1].baddbmm_(w, _take(feat, fid)[..., c0:c1])
            if not bool((Tc > 0).any()):
                break
        Tfin = torch.where(Tc > 0, Tc, Tfin)
        rows = ch.rows.reshape(-1)
        Fb.index_copy_(0, rows, Fl.reshape(-1, C))
        Db.index_copy_(0, rows, Dl.reshape(-1))
        Tb.index_copy_(0, rows, Tfin.reshape(-1))
    Fb[-1] = 0
    Db[-1] = 0
    Tb[-1] = 1
    return Fb, Db, 1.0 - Tb


def _rows_of(g: Tensor, rows: Tensor, pvalid: Tensor) -> Tensor:
    """``g[rows]`` with the off-image (dummy) rows read as zeros; ``g`` has no dummy row."""
    r = rows.clamp(max=g.shape[0] - 1)
    x = _take(g, r)
    m = pvalid if x.dim() == 2 else pvalid[..., None]
    return x * m


def _backward(sc: _Scene, params, feat, fmap, Fb, Db, Ab, gF, gD, gA, need_feat: bool):
    """Gradients w.r.t. the packed parameters' sources and the features (``gF, gD, gA`` are
    the output gradients without the dummy row)."""
    dtype, dev = params.dtype, params.device
    C = feat.shape[-1]
    n = params.shape[0]
    g_m2d = torch.zeros(n, 2, dtype=dtype, device=dev)
    g_con = torch.zeros(n, 3, dtype=dtype, device=dev)
    g_opa = torch.zeros(n, dtype=dtype, device=dev)
    g_z = torch.zeros(n, dtype=dtype, device=dev)
    g_feat = torch.zeros_like(feat) if need_feat else None
    cch = sc.chunk_channels if sc.chunk_channels > 0 else max(C, 1)
    opa = torch.exp(-params[:, 5])
    tiny = torch.finfo(dtype).tiny
    for tiles, kc, kmax in sc.chunks:
        ch = _Chunk(sc, tiles, dtype)
        P = ch.rows.shape[1]
        rows = ch.rows  # [T, P]
        gD_r = _rows_of(gD, rows, ch.pvalid)
        gA_r = _rows_of(gA, rows, ch.pvalid)
        gF_r = _rows_of(gF, rows, ch.pvalid)  # [T, P, C]
        Tf_r = 1.0 - _take(Ab, rows)
        total = gD_r * _take(Db, rows) + (gF_r * _take(Fb, rows)).sum(-1)
        tail = gA_r * Tf_r - total  # [T, P]
        Tc = torch.ones(ch.T, P, dtype=dtype, device=dev)
        Sp = torch.zeros(ch.T, P, dtype=dtype, device=dev)
        for k0 in range(0, kmax, kc):
            gidx, g, mx, my, raw, a = _step(sc, ch, params, k0, kc)
            w, _, T_excl, Tc_new, _, _, one_m = _composite(a, Tc, need_inc=False,
                                                           keep_one_minus=True)
            fid = _take(fmap, gidx)
            flat = gidx.reshape(-1)
            # g . c_k for every pixel: [T, P, kc]
            gc = gD_r[..., None] * g[..., 7][:, None, :]
            for c0 in range(0, C, cch):
                c1 = min(C, c0 + cch)
                cols = _take(feat, fid)[..., c0:c1] if cch < C else _take(feat, fid)
                gFc = gF_r[..., c0:c1] if cch < C else gF_r
                gc.baddbmm_(gFc, cols.transpose(1, 2))
                if need_feat:
                    gcol = torch.bmm(w.transpose(1, 2), gFc).reshape(-1, c1 - c0)
                    if cch >= C:
                        g_feat.index_add_(0, fid.reshape(-1), gcol)
                    else:
                        g_feat[:, c0:c1].index_add_(0, fid.reshape(-1), gcol)
            g_z.index_add_(0, flat, torch.bmm(gD_r[:, None, :], w)[:, 0].reshape(-1))
            cum = torch.cumsum(w * gc, dim=-1)
            off = Sp + tail
            Sp = Sp + cum[..., -1]
            # dL/da = T_excl g.c + (gA T_N - (g.F - cum)) / (1 - a)
            ga = cum.add_(off[..., None]).div_(one_m).addcmul_(T_excl, gc)
            # composited (w > 0) and not clamped at 0.999: dL/dsigma = -a dL/da
            a_live = torch.where((w > 0) & (raw <= ALPHA_MAX), a, 0.0)
            mom = torch.matmul(ch.moment_basis, ga.mul_(a_live)).neg_()  # [T, 6, kc]
            s_xx, s_xy, s_yy, s_x, s_y, s_1 = mom.unbind(1)
            ca, cb, cc = g[..., 2], g[..., 3], g[..., 4]
            sdx = mx * s_1 - s_x  # sum_p dx dL/dsigma
            sdy = my * s_1 - s_y
            sdxx = mx * mx * s_1 - 2 * mx * s_x + s_xx
            sdxy = mx * my * s_1 - mx * s_y - my * s_x + s_xy
            sdyy = my * my * s_1 - 2 * my * s_y + s_yy
            g_m2d.index_add_(0, flat, torch.stack([ca * sdx + cb * sdy, cb * sdx + cc * sdy],
                                                  -1).reshape(-1, 2))
            g_con.index_add_(0, flat, torch.stack([0.5 * sdxx, sdxy, 0.5 * sdyy],
                                                  -1).reshape(-1, 3))
            og = _take(opa, gidx)
            go = torch.where(og > 0, -s_1 / og.clamp_min(tiny), 0.0)
            g_opa.index_add_(0, flat, go.reshape(-1))
            Tc = Tc_new
            if not bool((Tc > 0).any()):
                break
    return g_m2d, g_con, g_opa, g_z, g_feat


class _RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, m2d, con, opa, z, feat, rad, fmap, sc):
        with torch.no_grad():
            params = _pack_params(m2d, con, opa, rad, z)
            Fb, Db, Ab = _forward(sc, params, feat, fmap)
        ctx.sc = sc
        ctx.save_for_backward(params, feat, fmap, Fb, Db, Ab)
        return Fb[:-1], Db[:-1], Ab[:-1]

    @staticmethod
    def backward(ctx, gF, gD, gA):
        params, feat, fmap, Fb, Db, Ab = ctx.saved_tensors
        dtype = params.dtype
        gF = torch.zeros_like(Fb[:-1]) if gF is None else gF.to(dtype)
        gD = torch.zeros_like(Db[:-1]) if gD is None else gD.to(dtype)
        gA = torch.zeros_like(Ab[:-1]) if gA is None else gA.to(dtype)
        with torch.no_grad():
            out = _backward(ctx.sc, params, feat, fmap, Fb, Db, Ab, gF, gD, gA,
                            need_feat=ctx.needs_input_grad[4])
        g_m2d, g_con, g_opa, g_z, g_feat = out
        return g_m2d, g_con, g_opa, g_z, g_feat, None, None, None


def footprint_extent(conics: Tensor, opacities: Tensor) -> Tensor:
    """Half extents ``[..., 2]`` (pixels) of the region where ``opacity * exp(-sigma) >= 1/255``
    (``-1`` where not even the centre reaches it), slightly widened against rounding.

    Args: conics ``[..., 3]`` (a, b, c), opacities ``[...]``.
    """
    with torch.no_grad():
        a, b, c = conics.detach().unbind(-1)
        det = (a * c - b * b).clamp_min(torch.finfo(conics.dtype).tiny)
        o = opacities.detach()
        lvl = 2.0 * (torch.log(o.clamp_min(torch.finfo(o.dtype).tiny)) + _LN255)
        ex = torch.sqrt(lvl.clamp_min(0) * (c / det))
        ey = torch.sqrt(lvl.clamp_min(0) * (a / det))
        ext = torch.stack([ex, ey], -1) * (1 + 1e-4) + 1e-2
        return torch.where((lvl >= 0)[..., None], ext, torch.full_like(ext, -1.0))


def rasterize_projected(means2d: Tensor, conics: Tensor, opacities: Tensor, depths: Tensor,
                        radii: Tensor, features: Tensor, image_size: tuple[int, int],
                        tile_size: int = 16, chunk_tiles: int = 0, chunk_channels: int = 0,
                        chunk_gaussians: int = 0):
    """Composite projected Gaussians into ``S = B * V`` cameras.

    Args:
        means2d: ``[B, V, N, 2]`` pixels; conics ``[B, V, N, 3]`` (1/px^2); depths
            ``[B, V, N]`` metres; radii ``[B, V, N]`` int pixels (0 = culled).
        opacities: ``[B, N]`` (or ``[B, V, N]``); features ``[B, N, C]``.
        image_size: ``(H, W)``; tile_size: pixels per tile side.
        chunk_tiles / chunk_channels / chunk_gaussians: working-set sizes (0 = automatic).
    Returns:
        ``(features [B, V, C, H, W] (a channels-last view), depth [B, V, H, W],
        alpha [B, V, H, W])``; depth is the accumulated ``sum w_k z_k``.
    """
    B, V, N = radii.shape
    C = features.shape[-1]
    H, W = int(image_size[0]), int(image_size[1])
    S = B * V
    dtype = means2d.dtype
    dev = means2d.device
    if opacities.dim() == 2:
        opacities = opacities[:, None, :].expand(B, V, N)
    opacities = opacities.to(dtype)
    m2d = means2d.reshape(S * N, 2)
    con = conics.reshape(S * N, 3)
    opa = opacities.reshape(S * N)
    z = depths.reshape(S * N)
    rad = radii.reshape(S * N).to(dtype)
    feat = features.reshape(B * N, C).to(dtype)
    cam = torch.arange(S, device=dev)
    fmap = ((cam // V)[:, None] * N + torch.arange(N, device=dev)[None]).reshape(-1)
    ext = footprint_extent(conics.reshape(S, N, 3), opacities.reshape(S, N))
    with torch.no_grad():
        levels = torch.log(opacities.detach().reshape(S, N).clamp_min(
            torch.finfo(dtype).tiny)) + _LN255
    flat_ids, tile_start, tile_count = bin_gaussians(means2d.reshape(S, N, 2),
                                                     radii.reshape(S, N), depths.reshape(S, N),
                                                     (H, W), tile_size, ext,
                                                     conics.reshape(S, N, 3), levels)
    chunks = _plan_chunks(tile_count, tile_size, C if chunk_channels <= 0 else chunk_channels,
                          chunk_tiles, chunk_gaussians)
    sc = _Scene(S, N, H, W, tile_size, flat_ids, tile_start, tile_count, chunks, chunk_channels)
    Fb, Db, Ab = _RasterizeFn.apply(m2d, con, opa, z, feat, rad, fmap, sc)
    feats = Fb.view(B, V, H, W, C).permute(0, 1, 4, 2, 3)
    return feats, Db.view(B, V, H, W), Ab.view(B, V, H, W)
