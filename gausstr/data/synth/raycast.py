"""Vectorised ray casting of a :class:`~gausstr.data.synth.world.Scene`, Occ3D voxel labels
and the Occ3D visibility masks (torch on the CPU, float32 / float64).

* :func:`cast_rays`: rays against the ground plane z = 0 and all (yaw-oriented) boxes with the
  slab method -> ray parameter of the first hit, instance id, surface normal.
* :func:`voxel_labels`: Occ3D semantics ``[200, 200, 16]`` uint8 of the scene seen from an ego
  pose. A box marks every voxel it intersects (a conservative separating-axis test over the box's
  and the grid's face normals), boxes are written largest first so small objects win; the
  ground marks the layer z in [-0.2, 0.2) m (index 2) with the class at the column centre; the
  rest is free (17).
* :func:`visibility`: Occ3D-style masks: each ray walks the grid voxel by voxel (exact
  Amanatides-Woo traversal) from its origin and marks every voxel it passes, up to and including
  the first occupied (non-free) voxel, or until it leaves the grid.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ...classes import FREE, OCC3D_RANGE, OCC3D_SHAPE, VOXEL_SIZE
from .world import Scene

__all__ = ["cast_rays", "cull_boxes", "cull_tiles", "voxel_labels", "visibility", "voxel_centres"]


def cull_boxes(scene: Scene, cam2global: np.ndarray, cam2img: np.ndarray,
               rect: tuple[float, float, float, float], max_depth: float,
               candidates: np.ndarray | None = None) -> np.ndarray:
    """Indices of the boxes whose bounding sphere meets the view frustum of a pixel rectangle.

    Args:
        cam2global: ``[4, 4]`` camera pose in the scene frame; cam2img ``[3, 3]``.
        rect: ``(u0, v0, u1, v1)`` pixel rectangle (the whole image: ``(0, 0, W, H)``).
        max_depth: far limit (m); candidates: box indices to choose from (default all).
    """
    idx = np.arange(len(scene.centre)) if candidates is None else np.asarray(candidates)
    if len(idx) == 0:
        return idx.astype(np.int64)
    u0, v0, u1, v1 = rect
    R, t = cam2global[:3, :3], cam2global[:3, 3]
    c = (scene.centre[idx] - t) @ R  # camera frame
    r = np.linalg.norm(scene.half[idx], axis=1)
    Kinv = np.linalg.inv(cam2img)
    corners = np.array([[u0, v0, 1], [u1, v0, 1], [u1, v1, 1], [u0, v1, 1]],
                       dtype=np.float64) @ Kinv.T
    keep = (c[:, 2] > -r) & (c[:, 2] < max_depth + r)
    for i in range(4):
        n = np.cross(corners[i], corners[(i + 1) % 4])
        n /= np.linalg.norm(n)
        # inside half-space: n . p >= 0 for the image's (clockwise on screen) corner order
        keep &= (c @ n) >= -r
    return idx[keep].astype(np.int64)


def cull_tiles(scene: Scene, cam2global: np.ndarray, cam2img: np.ndarray,
               rects: np.ndarray, max_depth: float,
               candidates: np.ndarray | None = None) -> list[np.ndarray]:
    """:func:`cull_boxes` for many pixel rectangles ``rects [T, 4]`` at once -> T index arrays."""
    idx = np.arange(len(scene.centre)) if candidates is None else np.asarray(candidates)
    rects = np.asarray(rects, np.float64).reshape(-1, 4)
    if len(idx) == 0:
        return [idx.astype(np.int64) for _ in rects]
    R, t = cam2global[:3, :3], cam2global[:3, 3]
    c = (scene.centre[idx] - t) @ R  # [M, 3] camera frame
    r = np.linalg.norm(scene.half[idx], axis=1)
    Kinv = np.linalg.inv(cam2img)
    u0, v0, u1, v1 = rects.T
    one = np.ones_like(u0)
    corners = np.stack([np.stack([u0, v0, one], 1), np.stack([u1, v0, one], 1),
                        np.stack([u1, v1, one], 1), np.stack([u0, v1, one], 1)], 1) @ Kinv.T
    n = np.cross(corners, np.roll(corners, -1, axis=1))  # [T, 4, 3]
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    keep = (np.einsum("tkj,mj->tkm", n, c) >= -r).all(1)  # [T, M]
    keep &= ((c[:, 2] > -r) & (c[:, 2] < max_depth + r))[None]
    return [idx[k].astype(np.int64) for k in keep]


def cast_rays(scene: Scene, origin: np.ndarray, dirs: np.ndarray, max_t: float,
              boxes: np.ndarray | None = None, chunk: int = 8192):
    """First hits of rays ``origin + t * dirs`` sharing one origin (a camera).

    Args:
        scene: the scene (global frame, m).
        origin: ``[3]`` ray origin; dirs: ``[R, 3]`` directions (any length; t is measured in
            units of ``|dirs|``: camera rays with unit camera-z give t = z-depth).
        max_t: hits with ``t > max_t`` count as no hit.
        boxes: indices of the boxes to test (default: all).
    Returns:
        ``t [R]`` float64 (inf: no hit), ``instance [R]`` int64 (0 no hit, -1 the ground plane
        (which ground surface it is, is left to the caller), >= 5 the box's instance),
        ``normal [R, 3]`` float64 unit surface normals (zeros without a hit).
    """
    d_all = torch.as_tensor(np.asarray(dirs, dtype=np.float64)).float()
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    R_ = d_all.shape[0]
    t_out = torch.full((R_,), math.inf, dtype=torch.float32)
    inst = torch.zeros(R_, dtype=torch.int64)
    normal = torch.zeros(R_, 3, dtype=torch.float32)
    dz = d_all[:, 2]
    tg = torch.where(dz < -1e-9, float(-o[2]) / dz.clamp(max=-1e-9),
                     torch.full_like(dz, math.inf))
    hit_g = (tg > 1e-4) & (tg <= max_t)
    t_out = torch.where(hit_g, tg, t_out)
    inst[hit_g] = -1
    normal[hit_g, 2] = 1.0
    idx = np.arange(len(scene.centre)) if boxes is None else np.asarray(boxes, np.int64)
    if len(idx):
        yaw = scene.yaw[idx]
        cs64, sn64 = np.cos(yaw), np.sin(yaw)
        rel = o[None] - scene.centre[idx]  # origin in each box's frame (float64)
        ol = np.stack([cs64 * rel[:, 0] + sn64 * rel[:, 1], -sn64 * rel[:, 0] + cs64 * rel[:, 1],
                       rel[:, 2]], 1)
        olx, oly, olz = (torch.as_tensor(ol[:, i]).float() for i in range(3))
        hx, hy, hz = (torch.as_tensor(scene.half[idx, i]).float() for i in range(3))
        cs, sn = torch.as_tensor(cs64).float(), torch.as_tensor(sn64).float()
        box_inst = torch.as_tensor(scene.instance[idx])

        for a in range(0, R_, chunk):
            d = d_all[a:a + chunk]
            # slabs in each box's frame; a zero direction component gives +-inf (IEEE), which
            # the min / max below handle
            dx = d[:, :1] * cs + d[:, 1:2] * sn  # [r, M]
            dy = d[:, 1:2] * cs - d[:, :1] * sn
            ix, iy, iz = 1.0 / dx, 1.0 / dy, 1.0 / d[:, 2:3]
            ta, tb = (-hx - olx) * ix, (hx - olx) * ix
            tnear, tfar = torch.minimum(ta, tb), torch.maximum(ta, tb)
            ta, tb = (-hy - oly) * iy, (hy - oly) * iy
            tnear = torch.maximum(tnear, torch.minimum(ta, tb))
            tfar = torch.minimum(tfar, torch.maximum(ta, tb))
            ta, tb = (-hz - olz) * iz, (hz - olz) * iz
            tnear = torch.maximum(tnear, torch.minimum(ta, tb))
            tfar = torch.minimum(tfar, torch.maximum(ta, tb))
            tn = torch.where((tfar >= tnear) & (tnear > 1e-4), tnear, math.inf)
            best_t, best = tn.min(-1)
            rows = torch.nonzero(best_t < t_out[a:a + chunk]).squeeze(1)
            if len(rows) == 0:
                continue
            bi = best[rows]
            dsel = torch.stack([dx[rows, bi], dy[rows, bi], d[rows, 2]], -1)
            osel = torch.stack([olx[bi], oly[bi], olz[bi]], -1)
            hsel = torch.stack([hx[bi], hy[bi], hz[bi]], -1)
            cand = (-torch.copysign(hsel, dsel) - osel) / dsel  # entry t per slab
            ax = torch.nan_to_num(cand, nan=-math.inf).argmax(-1)
            sgn = -torch.sign(dsel.gather(1, ax[:, None]).squeeze(1))
            nl = torch.zeros(len(rows), 3)
            nl[torch.arange(len(rows)), ax] = sgn
            cb, sb = cs[bi], sn[bi]
            ng = torch.stack([cb * nl[:, 0] - sb * nl[:, 1], sb * nl[:, 0] + cb * nl[:, 1],
                              nl[:, 2]], -1)
            g = rows + a
            t_out[g] = best_t[rows]
            inst[g] = box_inst[bi]
            normal[g] = ng
    miss = ~torch.isfinite(t_out) | (t_out > max_t)
    t_out[miss] = math.inf
    inst[miss] = 0
    normal[miss] = 0.0
    return t_out.double().numpy(), inst.numpy(), normal.double().numpy()


def voxel_centres() -> np.ndarray:
    """``[200, 200, 16, 3]`` float64 ego-frame voxel centres (m)."""
    lo = np.array(OCC3D_RANGE[:3])
    axes = [lo[i] + VOXEL_SIZE * (np.arange(OCC3D_SHAPE[i]) + 0.5) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1)


def voxel_labels(scene: Scene, ego2global: np.ndarray) -> np.ndarray:
    """Occ3D semantics ``[200, 200, 16]`` uint8 (indexed ``[x, y, z]``, 17 free) of ``scene``
    around the ego pose ``ego2global [4, 4]`` (level: only its yaw is used)."""
    X, Y, Z = OCC3D_SHAPE
    vs = VOXEL_SIZE
    lo = np.array(OCC3D_RANGE[:3])
    sem = np.full(OCC3D_SHAPE, FREE, np.uint8)
    Rg, tg = ego2global[:3, :3], ego2global[:3, 3]
    ego_yaw = math.atan2(Rg[1, 0], Rg[0, 0])
    # ground layer: voxel z index containing z = 0
    kz = int(math.floor((0.0 - lo[2]) / vs))
    cx = lo[0] + vs * (np.arange(X) + 0.5)
    cy = lo[1] + vs * (np.arange(Y) + 0.5)
    gx, gy = np.meshgrid(cx, cy, indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1) @ Rg.T + tg
    ground = scene.ground(pts[:, :2])
    sem[:, :, kz] = scene.instance_label[ground].reshape(X, Y)
    if len(scene.centre) == 0:
        return sem
    c = (scene.centre - tg) @ Rg  # ego frame
    yaw = scene.yaw - ego_yaw
    hx, hy, hz = scene.half[:, 0], scene.half[:, 1], scene.half[:, 2]
    cs, sn = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    ex = cs * hx + sn * hy
    ey = sn * hx + cs * hy
    r = vs / 2
    inside = ((c[:, 0] + ex > lo[0]) & (c[:, 0] - ex < -lo[0]) & (c[:, 1] + ey > lo[1])
              & (c[:, 1] - ey < -lo[1]) & (c[:, 2] + hz > lo[2])
              & (c[:, 2] - hz < OCC3D_RANGE[5]))
    for m in np.nonzero(inside)[0]:  # boxes are stored largest first
        i0 = max(int(math.floor((c[m, 0] - ex[m] - r - lo[0]) / vs)), 0)
        i1 = min(int(math.ceil((c[m, 0] + ex[m] + r - lo[0]) / vs)), X)
        j0 = max(int(math.floor((c[m, 1] - ey[m] - r - lo[1]) / vs)), 0)
        j1 = min(int(math.ceil((c[m, 1] + ey[m] + r - lo[1]) / vs)), Y)
        k0 = max(int(math.floor((c[m, 2] - hz[m] - lo[2]) / vs)), 0)
        k1 = min(int(math.ceil((c[m, 2] + hz[m] - lo[2]) / vs)), Z)
        if i0 >= i1 or j0 >= j1 or k0 >= k1:
            continue
        vx = lo[0] + vs * (np.arange(i0, i1) + 0.5) - c[m, 0]
        vy = lo[1] + vs * (np.arange(j0, j1) + 0.5) - c[m, 1]
        vz = lo[2] + vs * (np.arange(k0, k1) + 0.5) - c[m, 2]
        ca, sa = math.cos(yaw[m]), math.sin(yaw[m])
        px = ca * vx[:, None] + sa * vy[None, :]
        py = -sa * vx[:, None] + ca * vy[None, :]
        rad = r * (abs(ca) + abs(sa))
        xy = ((np.abs(px) < hx[m] + rad) & (np.abs(py) < hy[m] + rad)
              & (np.abs(vx)[:, None] < ex[m] + r) & (np.abs(vy)[None, :] < ey[m] + r))
        zz = np.abs(vz) < hz[m] + r
        sub = sem[i0:i1, j0:j1, k0:k1]
        sub[xy[:, :, None] & zz[None, None, :]] = scene.label[m]
    return sem


_SEQ_CACHE: dict = {}


def ray_voxel_sequences(origins: np.ndarray, dirs: np.ndarray, shape=OCC3D_SHAPE,
                        stop_layer: int | None = None, chunk: int = 8192) -> list:
    """Voxels each ray passes, in order (exact grid traversal, vectorised).

    All voxel-boundary crossings of a ray up to where it leaves the grid (or, with
    ``stop_layer``, reaches the middle of that z layer from above) are sorted; the voxels
    between consecutive crossings are the ray's voxels in order.

    Args:
        origins: ``[R, 3]`` or ``[3]`` ego-frame origins (m), inside the grid; dirs ``[R, 3]``.
        stop_layer: z index of a layer known to be fully occupied (descending rays stop there).
    Returns:
        list of int32 (int64 for grids of 2^31 voxels or more) tensors ``[r, K]`` (chunks of
        rays): linear voxel indices
        (``x * Y * Z + y * Z + z``) in traversal order, padded with ``X * Y * Z`` (a sentinel).
    """
    dims = np.array(shape, np.float64)
    lo = np.array(OCC3D_RANGE[:3])
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    rel = (np.broadcast_to(np.asarray(origins, np.float64), d.shape) - lo) / VOXEL_SIZE
    inb = np.all((rel >= 0) & (rel < dims), 1)
    d, rel = d[inb], rel[inb]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = np.where(d > 0, (dims - rel) / d, np.where(d < 0, -rel / d, np.inf))
    t_end = t_axis.min(1)
    if stop_layer is not None:
        k = stop_layer
        below = (rel[:, 2] > k + 1) & (d[:, 2] < 0)
        t_end = np.where(below, np.minimum(t_end, (k + 0.5 - rel[:, 2]) / np.where(
            below, d[:, 2], -1.0)), t_end)
    end = rel + t_end[:, None] * d
    f0 = np.floor(rel)
    counts = np.abs(np.clip(np.floor(end), 0, dims - 1) - f0).astype(np.int64) + 1  # [R, 3]
    order = np.argsort(counts.sum(1), kind="stable")
    n_vox = int(np.prod(shape))
    strides = torch.tensor([shape[1] * shape[2], shape[2], 1])
    dims_i = torch.as_tensor(np.array(shape))
    out = []
    for a in range(0, len(order), chunk):
        sel = order[a:a + chunk]
        r_, d_, te = (torch.as_tensor(x[sel]) for x in (rel, d, t_end))
        f_ = torch.as_tensor(f0[sel]).long()
        cn = torch.as_tensor(counts[sel])
        ts, labels = [], []
        for ax in range(3):
            K = int(cn[:, ax].max())
            k = torch.arange(K, dtype=torch.float64)[None]
            da = d_[:, ax:ax + 1]
            plane = torch.where(da > 0, f_[:, ax:ax + 1] + 1 + k, f_[:, ax:ax + 1] - k)
            tt = (plane - r_[:, ax:ax + 1]) / torch.where(da == 0, 1.0, da)
            ts.append(torch.where((da == 0) | (tt >= te[:, None]) | (tt < 0), math.inf, tt))
            labels.append(torch.full((K,), ax))
        tsort, order_k = torch.sort(torch.cat(ts, 1), 1)
        valid = torch.isfinite(tsort)
        last = int(valid.sum(1).max()) if valid.numel() else 0
        tsort, order_k, valid = tsort[:, :last], order_k[:, :last], valid[:, :last]
        axis_of = torch.cat(labels)[order_k]  # [r, K] which axis each crossing steps
        cols = []
        for ax in range(3):
            step = torch.where(d_[:, ax:ax + 1] > 0, 1, -1)
            cum = torch.cumsum((valid & (axis_of == ax)).long(), 1)
            cols.append(torch.cat([f_[:, ax:ax + 1], f_[:, ax:ax + 1] + step * cum], 1))
        vox = torch.stack(cols, -1)  # the start voxel, then the voxel after each crossing
        ok = torch.cat([torch.ones(len(sel), 1, dtype=torch.bool), valid], 1)
        ok &= ((vox >= 0) & (vox < dims_i)).all(-1)
        lin = torch.where(ok, (vox.clamp(min=0) * strides).sum(-1), n_vox)
        out.append(lin.to(torch.int32) if n_vox < 2**31 else lin)  # half the memory
    return out


def _mark_seen(seen: np.ndarray, occ: np.ndarray, lin: np.ndarray) -> None:
    """Set ``seen`` (``[n_vox + 1]`` bool, the last the sentinel) at the voxels rays ``lin``
    (``[r, K]`` sequences, :func:`ray_voxel_sequences`) pass up to and including their first
    occupied one (``occ [n_vox + 1]``, the sentinel False); a ray without one: all of it.
    In numpy: its gathers and scatters are several times torch's advanced indexing here."""
    hit = occ[lin]
    # the first occupied voxel's column (argmax: the first maximum), else the last
    first = np.where(hit.any(1), hit.argmax(1), lin.shape[1] - 1)
    seen[lin[np.arange(lin.shape[1])[None] <= first[:, None]]] = True


def visibility(occupied: np.ndarray, origins: np.ndarray, dirs: np.ndarray,
               cache: bool = True) -> np.ndarray:
    """Voxels seen by rays (Occ3D ``mask_camera`` / ``mask_lidar``).

    Args:
        occupied: ``[X, Y, Z]`` bool, True where the voxel is not free.
        origins: ``[R, 3]`` or ``[3]`` ego-frame ray origins (m), inside the grid.
        dirs: ``[R, 3]`` ego-frame directions (any non-zero length).
        cache: keep the rays' voxel sequences (:func:`ray_voxel_sequences`) for the next call
            with the same rays (the rig is fixed in the ego frame, so every frame reuses them).
    Returns:
        ``[X, Y, Z]`` bool: every voxel a ray passes from its origin up to and including the
        first occupied voxel (exact grid traversal; a ray that leaves the grid stops).
    """
    shape = occupied.shape
    n_vox = int(np.prod(shape))
    full = np.nonzero(occupied.reshape(-1, shape[2]).all(0))[0]
    stop = None
    o = np.asarray(origins, np.float64)
    if len(full):
        z_org = (o.reshape(-1, 3)[:, 2].min() - OCC3D_RANGE[2]) / VOXEL_SIZE
        below = full[full + 1 < z_org]
        stop = int(below.max()) if len(below) else None
    d = np.asarray(dirs, np.float64)
    seqs = None
    if cache:
        import hashlib
        key = (hashlib.sha1(np.ascontiguousarray(o).tobytes()
                            + np.ascontiguousarray(d).tobytes()).hexdigest(), shape, stop)
        seqs = _SEQ_CACHE.get(key)
    if seqs is None:
        seqs = ray_voxel_sequences(o, d, shape, stop)
        if cache:
            if len(_SEQ_CACHE) >= 4:
                _SEQ_CACHE.pop(next(iter(_SEQ_CACHE)))
            _SEQ_CACHE[key] = seqs
    occ = np.zeros(n_vox + 1, dtype=bool)
    occ[:n_vox] = np.asarray(occupied).reshape(-1)
    seen = np.zeros(n_vox + 1, dtype=bool)
    for lin in seqs:
        _mark_seen(seen, occ, lin.numpy())
    return seen[:n_vox].reshape(shape)
