"""Pure-PyTorch tile-based rasterizer (CPU and CUDA) with an analytic backward.

Pipeline, for projected Gaussians (see :mod:`gausstr.render.projection`):

1. **Binning.** Every Gaussian with ``radius > 0`` is assigned to each ``tile_size`` x
   ``tile_size`` screen tile its pixel box ``|u - px| <= r, |v - py| <= r`` touches (one
   intersection per (Gaussian, tile)); intersections are sorted by (camera, tile, centre depth)
   with a stable sort, so ties keep Gaussian order.
2. **Forward.** Tiles are processed in chunks (``chunk_tiles`` tiles; tiles are ordered by
   list length so a chunk's padding is small) and each tile's depth-sorted list in steps of
   ``chunk_gaussians``, carrying every pixel's transmittance between steps; channels are
   composited ``chunk_channels`` at a time. Peak working memory is
   ``O(chunk_tiles * tile_size^2 * (chunk_gaussians + chunk_channels))`` elements, independent
   of the number of Gaussians and of the image size (outputs aside).
3. **Backward** (:class:`_RasterizeFn`): re-walks the same tile lists front to back. With the
   forward's final transmittance ``T_N`` and output ``F`` it needs no per-pixel history:
   ``dL/da_i = T_i g.c_i - (g.F - sum_{k<=i} w_k g.c_k) / (1 - a_i) + gA T_N / (1 - a_i)``.

Per pixel (centre ``p = (i + 0.5, j + 0.5)``) and Gaussian ``k`` in front-to-back order:
``d = mean2d - p``, ``sigma = 0.5 (a dx^2 + c dy^2) + b dx dy``,
``alpha = min(0.999, opacity * exp(-sigma))``; the pair is skipped when the pixel is outside the
Gaussian's radius box, ``sigma < 0`` or ``alpha < 1/255``; the pixel stops (exclusive) at the
first Gaussian that would bring its transmittance to <= 1e-4. Outputs: ``F = sum w_k f_k``,
``D = sum w_k z_k``, ``A = 1 - prod (1 - alpha_k)`` with ``w_k = alpha_k prod_{j<k} (1 - alpha_j)``.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .projection import ALPHA_MAX, ALPHA_MIN, T_MIN

__all__ = ["bin_gaussians", "rasterize_projected"]

# default working-set budget: elements of one [tiles, pixels, gaussians] step
_PAIR_BUDGET = 1 << 20
# default working-set budget: elements of one [tiles, pixels, channels] block
_CHAN_BUDGET = 1 << 22
_DEFAULT_DEPTH = 256


def bin_gaussians(means2d: Tensor, radii: Tensor, depths: Tensor, image_size: tuple[int, int],
                  tile_size: int = 16):
    """Bin projected Gaussians into screen tiles.

    Args:
        means2d: ``[S, N, 2]`` pixel centres (``S`` cameras).
        radii: ``[S, N]`` int radii in pixels (0 = culled).
        depths: ``[S, N]`` camera depth (sort key).
        image_size: ``(H, W)``; tile_size: pixels.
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
        r = radii.to(means2d.dtype)
        m = means2d.detach()
        valid = radii > 0
        # a conservative pixel range (one pixel wider than the exact box test)
        x0 = torch.floor(m[..., 0] - r - 0.5).clamp(0, W - 1)
        x1 = torch.ceil(m[..., 0] + r - 0.5).clamp(0, W - 1)
        y0 = torch.floor(m[..., 1] - r - 0.5).clamp(0, H - 1)
        y1 = torch.ceil(m[..., 1] + r - 0.5).clamp(0, H - 1)
        bad = ~(torch.isfinite(x0) & torch.isfinite(x1) & torch.isfinite(y0) & torch.isfinite(y1))
        valid = valid & ~bad
        zero = torch.zeros_like(x0)
        tx0 = (torch.where(valid, x0, zero).long() // tile_size)
        tx1 = (torch.where(valid, x1, zero).long() // tile_size)
        ty0 = (torch.where(valid, y0, zero).long() // tile_size)
        ty1 = (torch.where(valid, y1, zero).long() // tile_size)
        wx = tx1 - tx0 + 1
        cnt = torch.where(valid, wx * (ty1 - ty0 + 1), torch.zeros_like(wx))
        # per-camera depth order (stable), then flatten camera-major
        zkey = torch.where(valid, depths.detach(), torch.full_like(depths.detach(), math.inf))
        order = torch.sort(zkey, dim=-1, stable=True).indices  # [S, N]
        ids = (order + torch.arange(S, device=dev)[:, None] * N).reshape(-1)
        cnt_o = cnt.reshape(-1)[ids]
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
        wxg = wx.reshape(-1)[gid]
        col = tx0.reshape(-1)[gid] + local % wxg
        row = ty0.reshape(-1)[gid] + local // wxg
        cam = gid // N
        key = cam * (ntx * nty) + row * ntx + col
        key, perm = torch.sort(key, stable=True)
        flat_ids = gid[perm]
        tile_count = torch.bincount(key, minlength=n_tiles)
        tile_start = torch.cumsum(tile_count, 0) - tile_count
    return flat_ids, tile_start, tile_count


def _plan_chunks(tile_count: Tensor, tile_size: int, n_channels: int, chunk_tiles: int,
                 chunk_gaussians: int) -> list[tuple[Tensor, int]]:
    """Group non-empty tiles (longest lists first) into chunks: ``[(tile_ids, depth_step)]``."""
    P = tile_size * tile_size
    counts = tile_count.cpu()
    nz = torch.nonzero(counts > 0).squeeze(1)
    if nz.numel() == 0:
        return []
    c = counts[nz]
    c_sorted, o = torch.sort(c, descending=True, stable=True)
    tiles = nz[o]
    c_list = c_sorted.tolist()
    step_cap = chunk_gaussians if chunk_gaussians > 0 else _DEFAULT_DEPTH
    chunks = []
    i = 0
    n = len(c_list)
    while i < n:
        kc = max(1, min(c_list[i], step_cap))
        if chunk_tiles > 0:
            nt = chunk_tiles
        else:
            nt = max(1, _PAIR_BUDGET // (P * kc))
            if n_channels > 0:
                nt = min(nt, max(1, _CHAN_BUDGET // (P * n_channels)))
        chunks.append((tiles[i:i + nt].to(tile_count.device), kc))
        i += nt
    return chunks


class _Scene:
    """Flattened inputs and the tile lists of one rasterization (shared by fwd and bwd)."""

    def __init__(self, S, N, V, H, W, ts, flat_ids, tile_start, tile_count, chunks,
                 chunk_channels):
        self.S, self.N, self.V, self.H, self.W, self.ts = S, N, V, H, W, ts
        self.flat_ids, self.tile_start, self.tile_count = flat_ids, tile_start, tile_count
        self.chunks = chunks
        self.chunk_channels = chunk_channels
        self.ntx = math.ceil(W / ts)
        self.nty = math.ceil(H / ts)


def _chunk_pixels(sc: _Scene, tiles: Tensor, dtype):
    """Pixel centres ``[T, P]`` x2, validity ``[T, P]`` and output rows ``[T, P]``."""
    ts = sc.ts
    dev = tiles.device
    per_cam = sc.ntx * sc.nty
    cam = tiles // per_cam
    rem = tiles % per_cam
    trow = rem // sc.ntx
    tcol = rem % sc.ntx
    lp = torch.arange(ts * ts, device=dev)
    ix = tcol[:, None] * ts + lp[None] % ts
    iy = trow[:, None] * ts + lp[None] // ts
    pvalid = (ix < sc.W) & (iy < sc.H)
    rows = cam[:, None] * (sc.H * sc.W) + iy * sc.W + ix
    rows = torch.where(pvalid, rows, torch.zeros_like(rows))
    return (ix.to(dtype) + 0.5, iy.to(dtype) + 0.5, pvalid, rows)


def _alpha_step(sc, tiles, k0, kc, m2d, con, opa, rad, px, py, pvalid):
    """Alphas of one ``[T, P, kc]`` step. Returns gidx, valid list mask, dx, dy, e, raw, a, cover."""
    start = sc.tile_start[tiles]
    count = sc.tile_count[tiles]
    pos = k0 + torch.arange(kc, device=tiles.device)
    lmask = pos[None] < count[:, None]  # [T, kc]
    M = sc.flat_ids.numel()
    gidx = sc.flat_ids[(start[:, None] + pos[None]).clamp(max=M - 1)]
    gidx = torch.where(lmask, gidx, torch.zeros_like(gidx))
    mx = m2d[gidx, 0][:, None, :]
    my = m2d[gidx, 1][:, None, :]
    dx = mx - px[:, :, None]
    dy = my - py[:, :, None]
    ca = con[gidx, 0][:, None, :]
    cb = con[gidx, 1][:, None, :]
    cc = con[gidx, 2][:, None, :]
    sigma = 0.5 * (ca * dx * dx + cc * dy * dy) + cb * dx * dy
    e = torch.exp(-sigma)
    raw = opa[gidx][:, None, :] * e
    alpha = torch.clamp(raw, max=ALPHA_MAX)
    r = rad[gidx][:, None, :]
    cover = (lmask[:, None, :] & pvalid[:, :, None] & (dx.abs() <= r) & (dy.abs() <= r)
             & (sigma >= 0) & (alpha >= ALPHA_MIN))
    a = torch.where(cover, alpha, torch.zeros_like(alpha))
    return gidx, dx, dy, ca, cb, cc, e, raw, a, cover


def _composite_step(a, Tc, done):
    """Front-to-back compositing of one step given the carried transmittance ``Tc [T, P]``."""
    one_m = 1.0 - a
    Pl = torch.cumprod(one_m, dim=-1)
    P_incl = Tc[..., None] * Pl
    T_excl = torch.cat([Tc[..., None], P_incl[..., :-1]], dim=-1)
    inc = (P_incl > T_MIN) & ~done[..., None]
    w = torch.where(inc, a * T_excl, torch.zeros_like(a))
    done_new = done | (P_incl[..., -1] <= T_MIN)
    Tc_new = torch.where(inc, P_incl, Tc[..., None]).amin(dim=-1)
    Tc_new = torch.where(done, Tc, Tc_new)
    return w, inc, T_excl, Tc_new, done_new


def _forward(sc: _Scene, m2d, con, opa, rad, z, feat, fmap):
    """Render into flat buffers: features ``[S*H*W, C]``, depth ``[S*H*W]``, alpha ``[S*H*W]``."""
    dtype, dev = m2d.dtype, m2d.device
    C = feat.shape[-1]
    HW = sc.H * sc.W
    Fb = torch.zeros(sc.S * HW, C, dtype=dtype, device=dev)
    Db = torch.zeros(sc.S * HW, dtype=dtype, device=dev)
    Tb = torch.ones(sc.S * HW, dtype=dtype, device=dev)
    cch = sc.chunk_channels if sc.chunk_channels > 0 else max(C, 1)
    for tiles, kc in sc.chunks:
        px, py, pvalid, rows = _chunk_pixels(sc, tiles, dtype)
        T_, P_ = rows.shape
        Tc = torch.ones(T_, P_, dtype=dtype, device=dev)
        done = torch.zeros(T_, P_, dtype=torch.bool, device=dev)
        kmax = int(sc.tile_count[tiles].max().item())
        rflat = rows.reshape(-1)
        for k0 in range(0, kmax, kc):
            gidx, _, _, _, _, _, _, _, a, _ = _alpha_step(sc, tiles, k0, kc, m2d, con, opa, rad,
                                                          px, py, pvalid)
            w, _, _, Tc, done = _composite_step(a, Tc, done)
            Db.index_add_(0, rflat, (w * z[gidx][:, None, :]).sum(-1).reshape(-1))
            fid = fmap[gidx]
            for c0 in range(0, C, cch):
                c1 = min(C, c0 + cch)
                cols = feat[fid, c0:c1]  # [T, kc, cc]
                contrib = torch.bmm(w, cols).reshape(-1, c1 - c0)
                if c0 == 0 and c1 == C:
                    Fb.index_add_(0, rflat, contrib)
                else:
                    Fb[:, c0:c1].index_add_(0, rflat, contrib)
            if bool(done.all()):
                break
        sel = pvalid.reshape(-1)
        Tb[rflat[sel]] = Tc.reshape(-1)[sel]
    return Fb, Db, 1.0 - Tb


def _backward(sc: _Scene, m2d, con, opa, rad, z, feat, fmap, Fb, Db, Ab, gF, gD, gA,
              need_feat: bool):
    dtype, dev = m2d.dtype, m2d.device
    C = feat.shape[-1]
    g_m2d = torch.zeros_like(m2d)
    g_con = torch.zeros_like(con)
    g_opa = torch.zeros_like(opa)
    g_z = torch.zeros_like(z)
    g_feat = torch.zeros_like(feat) if need_feat else None
    cch = sc.chunk_channels if sc.chunk_channels > 0 else max(C, 1)
    Tfin = 1.0 - Ab
    for tiles, kc in sc.chunks:
        px, py, pvalid, rows = _chunk_pixels(sc, tiles, dtype)
        T_, P_ = rows.shape
        gD_r = torch.where(pvalid, gD[rows], torch.zeros((), dtype=dtype, device=dev))
        gA_r = torch.where(pvalid, gA[rows], torch.zeros((), dtype=dtype, device=dev))
        Tf_r = Tfin[rows]
        total = gD_r * Db[rows]
        for c0 in range(0, C, cch):
            c1 = min(C, c0 + cch)
            total = total + (gF[rows, c0:c1] * Fb[rows, c0:c1]).sum(-1) * pvalid
        Tc = torch.ones(T_, P_, dtype=dtype, device=dev)
        done = torch.zeros(T_, P_, dtype=torch.bool, device=dev)
        Sp = torch.zeros(T_, P_, dtype=dtype, device=dev)
        kmax = int(sc.tile_count[tiles].max().item())
        for k0 in range(0, kmax, kc):
            gidx, dx, dy, ca, cb, cc, e, raw, a, cover = _alpha_step(
                sc, tiles, k0, kc, m2d, con, opa, rad, px, py, pvalid)
            w, inc, T_excl, Tc, done_new = _composite_step(a, Tc, done)
            fid = fmap[gidx]
            zg = z[gidx]
            gc = gD_r[..., None] * zg[:, None, :]
            for c0 in range(0, C, cch):
                c1 = min(C, c0 + cch)
                gF_r = gF[rows, c0:c1] * pvalid[..., None]  # [T, P, cc]
                cols = feat[fid, c0:c1]  # [T, kc, cc]
                gc = gc + torch.bmm(gF_r, cols.transpose(1, 2))
                if need_feat:
                    gcol = torch.bmm(w.transpose(1, 2), gF_r).reshape(-1, c1 - c0)
                    if c0 == 0 and c1 == C:
                        g_feat.index_add_(0, fid.reshape(-1), gcol)
                    else:
                        g_feat[:, c0:c1].index_add_(0, fid.reshape(-1), gcol)
            g_z.index_add_(0, gidx.reshape(-1), (w * gD_r[..., None]).sum(1).reshape(-1))
            v = w * gc
            cum = Sp[..., None] + torch.cumsum(v, dim=-1)
            after = total[..., None] - cum
            ga = T_excl * gc + (gA_r * Tf_r)[..., None] / (1.0 - a) - after / (1.0 - a)
            live = inc & cover & (raw <= ALPHA_MAX)
            gsig = torch.where(live, -ga * a, torch.zeros_like(a))
            go = torch.where(live, ga * e, torch.zeros_like(a))
            flat = gidx.reshape(-1)
            g_opa.index_add_(0, flat, go.sum(1).reshape(-1))
            gmx = ((ca * dx + cb * dy) * gsig).sum(1)
            gmy = ((cb * dx + cc * dy) * gsig).sum(1)
            g_m2d.index_add_(0, flat, torch.stack([gmx, gmy], -1).reshape(-1, 2))
            gca = (0.5 * dx * dx * gsig).sum(1)
            gcb = (dx * dy * gsig).sum(1)
            gcc = (0.5 * dy * dy * gsig).sum(1)
            g_con.index_add_(0, flat, torch.stack([gca, gcb, gcc], -1).reshape(-1, 3))
            Sp = cum[..., -1]
            done = done_new
            if bool(done.all()):
                break
    return g_m2d, g_con, g_opa, g_z, g_feat


class _RasterizeFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, m2d, con, opa, z, feat, rad, fmap, sc):
        with torch.no_grad():
            Fb, Db, Ab = _forward(sc, m2d, con, opa, rad, z, feat, fmap)
        ctx.sc = sc
        ctx.save_for_backward(m2d, con, opa, z, feat, rad, fmap, Fb, Db, Ab)
        return Fb, Db, Ab

    @staticmethod
    def backward(ctx, gF, gD, gA):
        m2d, con, opa, z, feat, rad, fmap, Fb, Db, Ab = ctx.saved_tensors
        sc = ctx.sc
        dtype = m2d.dtype
        if gF is None:
            gF = torch.zeros_like(Fb)
        if gD is None:
            gD = torch.zeros_like(Db)
        if gA is None:
            gA = torch.zeros_like(Ab)
        with torch.no_grad():
            g = _backward(sc, m2d, con, opa, rad, z, feat, fmap, Fb, Db, Ab,
                          gF.to(dtype), gD.to(dtype), gA.to(dtype),
                          need_feat=ctx.needs_input_grad[4])
        g_m2d, g_con, g_opa, g_z, g_feat = g
        return g_m2d, g_con, g_opa, g_z, g_feat, None, None, None


def rasterize_projected(means2d: Tensor, conics: Tensor, opacities: Tensor, depths: Tensor,
                        radii: Tensor, features: Tensor, image_size: tuple[int, int],
                        tile_size: int = 16, chunk_tiles: int = 0, chunk_channels: int = 0,
                        chunk_gaussians: int = 0, analytic_backward: bool = True):
    """Composite projected Gaussians into ``S = B * V`` cameras.

    Args:
        means2d: ``[B, V, N, 2]`` pixels; conics ``[B, V, N, 3]``; depths ``[B, V, N]`` metres;
        radii: ``[B, V, N]`` int pixels (0 = culled).
        opacities: ``[B, N]`` (or ``[B, V, N]``); features ``[B, N, C]``.
        image_size: ``(H, W)``; tile_size: pixels per tile side.
        chunk_tiles / chunk_channels / chunk_gaussians: working-set sizes (0 = automatic).
        analytic_backward: use the custom autograd Function (else plain autograd, memory-hungry;
            for testing).
    Returns:
        ``(features [B, V, C, H, W] (channels-last memory), depth [B, V, H, W],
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
    m2d = means2d.reshape(S * N, 2)
    con = conics.reshape(S * N, 3)
    opa = opacities.reshape(S * N).to(dtype)
    z = depths.reshape(S * N)
    rad = radii.reshape(S * N).to(dtype)
    feat = features.reshape(B * N, C).to(dtype)
    cam = torch.arange(S, device=dev)
    fmap = ((cam // V)[:, None] * N + torch.arange(N, device=dev)[None]).reshape(-1)
    flat_ids, tile_start, tile_count = bin_gaussians(means2d.reshape(S, N, 2),
                                                     radii.reshape(S, N), depths.reshape(S, N),
                                                     (H, W), tile_size)
    chunks = _plan_chunks(tile_count, tile_size, C if chunk_channels <= 0 else chunk_channels,
                          chunk_tiles, chunk_gaussians)
    sc = _Scene(S, N, V, H, W, tile_size, flat_ids, tile_start, tile_count, chunks,
                chunk_channels)
    if analytic_backward:
        Fb, Db, Ab = _RasterizeFn.apply(m2d, con, opa, z, feat, rad, fmap, sc)
    else:
        Fb, Db, Ab = _forward(sc, m2d, con, opa, rad, z, feat, fmap)
    feats = Fb.view(B, V, H, W, C).permute(0, 1, 4, 2, 3)
    return feats, Db.view(B, V, H, W), Ab.view(B, V, H, W)
