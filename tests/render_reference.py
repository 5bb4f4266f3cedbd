"""Dense brute-force reference renderer for the tests (independent of gausstr.render).

Every pixel against every Gaussian, Gaussians visited one at a time in front-to-back order of
their centre's camera depth, composited by gsplat's classic 3DGS rules (a literal transcription
of its per-pixel loop). Plain autograd gives its gradients. Slow: only for tiny scenes.
"""

from __future__ import annotations

import torch


def _quat_rot(q):
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
    ], -2)


def covars_from(quats, scales):
    """``[..., 4]``, ``[..., 3]`` -> ``[..., 3, 3]`` = R diag(s^2) R^T."""
    R = _quat_rot(quats)
    return R @ torch.diag_embed(scales * scales) @ R.transpose(-1, -2)


def reference_render(means, covars, opacities, features, K, cam2ego, image_size,
                     near=0.1, far=100.0, eps2d=0.3):
    """Brute-force render.

    Args:
        means ``[B, N, 3]``, covars ``[B, N, 3, 3]``, opacities ``[B, N]``, features ``[B, N, C]``;
        K ``[B, V, 3, 3]`` intrinsics of the rendered image (augmentation already applied);
        cam2ego ``[B, V, 4, 4]``; image_size ``(H, W)``.
    Returns:
        features ``[B, V, C, H, W]``, depth ``[B, V, H, W]`` (sum w z), alpha ``[B, V, H, W]``.
    """
    H, W = image_size
    B, N, _ = means.shape
    V = K.shape[1]
    C = features.shape[-1]
    dt = means.dtype
    jj, ii = torch.meshgrid(torch.arange(H, dtype=dt), torch.arange(W, dtype=dt), indexing="ij")
    pix = torch.stack([ii.reshape(-1) + 0.5, jj.reshape(-1) + 0.5], -1)  # [HW, 2]
    out_f, out_d, out_a = [], [], []
    for b in range(B):
        fb, db, ab = [], [], []
        for v in range(V):
            Kv = K[b, v]
            w2c = torch.linalg.inv(cam2ego[b, v])
            Rw = w2c[:3, :3]
            pc = means[b] @ Rw.T + w2c[:3, 3]
            z = pc[:, 2]
            ok = (z > near) & (z < far)
            zs = torch.where(ok, z, torch.ones_like(z))
            hom = torch.stack([pc[:, 0] / zs, pc[:, 1] / zs, torch.ones_like(zs)], -1)
            uv = (hom @ Kv.T)[:, :2]
            # FOV limits: image corners back-projected, widened by 0.3 of the half extent
            corners = torch.tensor([[0, 0, 1], [W, 0, 1], [0, H, 1], [W, H, 1]], dtype=dt)
            nc = corners @ torch.linalg.inv(Kv).T
            lo = nc[:, :2].min(0).values
            hi = nc[:, :2].max(0).values
            half = (hi - lo) / 2
            lo, hi = (lo - 0.3 * half).detach(), (hi + 0.3 * half).detach()
            xn = torch.clamp(pc[:, 0] / zs, min=lo[0], max=hi[0])
            yn = torch.clamp(pc[:, 1] / zs, min=lo[1], max=hi[1])
            Jn = torch.zeros(N, 2, 3, dtype=dt)
            Jn = Jn + torch.stack([
                torch.stack([1 / zs, torch.zeros_like(zs), -xn / zs], -1),
                torch.stack([torch.zeros_like(zs), 1 / zs, -yn / zs], -1)], -2)
            J = Kv[:2, :2] @ Jn
            cov_c = Rw @ covars[b] @ Rw.T
            cov2 = J @ cov_c @ J.transpose(-1, -2) + eps2d * torch.eye(2, dtype=dt)
            conic = torch.linalg.inv(cov2)  # [N, 2, 2]
            with torch.no_grad():
                det = torch.linalg.det(cov2)
                bb = 0.5 * (cov2[:, 0, 0] + cov2[:, 1, 1])
                lam = bb + torch.sqrt(torch.clamp(bb * bb - det, min=0.01))
                rad = torch.ceil(3.33 * torch.sqrt(lam))
                inside = ((uv[:, 0] + rad > 0) & (uv[:, 0] - rad < W) & (uv[:, 1] + rad > 0)
                          & (uv[:, 1] - rad < H))
                keep = ok & inside
            d = uv[None, :, :] - pix[:, None, :]  # [HW, N, 2]
            sig = 0.5 * torch.einsum("pni,nij,pnj->pn", d, conic, d)
            alpha = torch.clamp(opacities[b][None] * torch.exp(-sig), max=0.999)
            box = (d[..., 0].abs() <= rad) & (d[..., 1].abs() <= rad)
            cover = keep[None] & box & (sig >= 0) & (alpha >= 1.0 / 255.0)
            order = torch.sort(torch.where(keep, z, torch.full_like(z, float("inf"))),
                               stable=True).indices
            T = torch.ones(H * W, dtype=dt)
            done = torch.zeros(H * W, dtype=torch.bool)
            F = torch.zeros(H * W, C, dtype=dt)
            D = torch.zeros(H * W, dtype=dt)
            for k in order.tolist():
                if not bool(keep[k]):
                    continue
                a = torch.where(cover[:, k] & ~done, alpha[:, k], torch.zeros_like(alpha[:, k]))
                nxt = T * (1 - a)
                stop = (a > 0) & (nxt <= 1e-4)
                done = done | stop
                a = torch.where(stop, torch.zeros_like(a), a)
                wgt = a * T
                F = F + wgt[:, None] * features[b, k][None]
                D = D + wgt * z[k]
                T = T * (1 - a)
            fb.append(F.T.reshape(C, H, W))
            db.append(D.reshape(H, W))
            ab.append((1 - T).reshape(H, W))
        out_f.append(torch.stack(fb))
        out_d.append(torch.stack(db))
        out_a.append(torch.stack(ab))
    return torch.stack(out_f), torch.stack(out_d), torch.stack(out_a)
