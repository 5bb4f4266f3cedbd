"""``gausstr bench render``: wall time and peak memory of ``gausstr.render.rasterize``.

Scene (a GaussTR-like frame): 6 nuScenes-like cameras (f = 1266 px at 1600 x 900, the usual
rig yaws, 1.5 m around the ego origin), resized to the rendered size by ``img_aug_mat``; 300
Gaussians per view placed by unprojecting uniformly random pixels at uniformly random depths
2-50 m; scales by the head's rule ``(1 + 15 sigmoid(x)) * d * 7.5 / f_x`` per axis with
``x ~ N(0, 1)`` and ``f_x`` the original intrinsics' focal (about 3.6-58 px sigma at 432 x 768);
rotations = the view's camera orientation; opacity sigmoid(N(0, 1)); C = 128 feature
channels (+ the depth channel), float32.

Cases: the torch backend on all 6 views at 112 x 200 and at 432 x 768, and the dense baseline
(:func:`gausstr.render.dense.rasterize_dense`, every pixel against every Gaussian, autograd with
checkpointing per pixel block) on one view at 112 x 200. "fwd" renders; "fwd_bwd" renders and
backpropagates ``loss = mean(F * G) + mean(|D - Dt|)`` with dense random ``G`` and ``Dt``
(a full-size gradient like the training losses'). Each case runs in its own subprocess; memory
is that process's peak RSS (``ru_maxrss``), reported with the RSS after building the scene
(torch + inputs + the loss targets) so the renderer's share is about
``peak_rss_mb - base_rss_mb``. On CUDA the peak of ``torch.cuda.max_memory_allocated`` is
reported too. Cases are repeated (``repeats`` per subprocess, ``rounds`` interleaved
subprocesses) and the minimum wall / CPU time is kept: on a shared machine single timings are
noisy. On a multi-core CPU the small comparison also runs at one thread (``*_1t``): multi-
threaded small ops stall when other processes hold the cores.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import torch

__all__ = ["run", "make_frame"]

_YAWS = (0.0, -55.0, 55.0, 180.0, 110.0, -110.0)  # front, front-right, front-left, back, ...


def make_frame(H: int, W: int, C: int = 128, per_view: int = 300, seed: int = 0,
               dtype=torch.float32, device="cpu"):
    """A GaussTR-like frame: returns the keyword arguments of ``rasterize`` (B = 1, V = 6)."""
    from ..geometry import quat_to_rotmat, rotmat_to_quat, unproject

    g = torch.Generator().manual_seed(seed)
    V = len(_YAWS)
    K = torch.zeros(1, V, 4, 4, dtype=torch.float64)
    K[..., 0, 0] = K[..., 1, 1] = 1266.0
    K[..., 0, 2], K[..., 1, 2] = 800.0, 450.0
    K[..., 2, 2] = K[..., 3, 3] = 1.0
    R0 = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=torch.float64)
    T = torch.zeros(1, V, 4, 4, dtype=torch.float64)
    for i, yaw in enumerate(_YAWS):
        a = math.radians(yaw)
        Rz = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0],
                           [0.0, 0.0, 1.0]], dtype=torch.float64)
        T[0, i, :3, :3] = Rz @ R0
        T[0, i, :3, 3] = torch.tensor([1.0 * math.cos(a) + 0.5, 1.0 * math.sin(a), 1.6])
        T[0, i, 3, 3] = 1.0
    A = torch.zeros(1, V, 4, 4, dtype=torch.float64)
    A[..., 0, 0], A[..., 1, 1] = W / 1600.0, H / 900.0
    A[..., 2, 2] = A[..., 3, 3] = 1.0
    n = per_view
    uvd = torch.stack([torch.rand(1, V, n, generator=g, dtype=torch.float64) * W,
                       torch.rand(1, V, n, generator=g, dtype=torch.float64) * H,
                       2 + 48 * torch.rand(1, V, n, generator=g, dtype=torch.float64)], -1)
    means = unproject(uvd, K, T, A).reshape(1, V * n, 3)
    x = torch.randn(1, V, n, 3, generator=g, dtype=torch.float64)
    scales = ((1 + 15 * torch.sigmoid(x)) * uvd[..., 2:] * 7.5 / K[..., None, 0, 0, None])
    q = rotmat_to_quat(T[..., :3, :3])[:, :, None].expand(1, V, n, 4)
    assert torch.allclose(quat_to_rotmat(q[0, :, 0]), T[0, :, :3, :3], atol=1e-9)
    opac = torch.sigmoid(torch.randn(1, V * n, generator=g, dtype=torch.float64))
    feats = torch.randn(1, V * n, C, generator=g, dtype=torch.float64)
    cast = lambda t: t.to(dtype=dtype, device=device)  # noqa: E731
    return dict(means=cast(means), quats=cast(q.reshape(1, V * n, 4)),
                scales=cast(scales.reshape(1, V * n, 3)), opacities=cast(opac),
                features=cast(feats), cam2img=cast(K), cam2ego=cast(T), img_aug_mat=cast(A),
                image_size=(H, W))


def _rss_mb() -> float:
    from . import peak_rss_mb

    return peak_rss_mb()


def _current_rss_mb() -> float:
    try:
        with open("/proc/self/statm") as f:
            import os

            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def _case(spec: dict) -> dict:
    """Run one case in this process (called in a fresh subprocess)."""
    from ..render import project_gaussians, rasterize
    from ..render.dense import rasterize_dense
    from ..render.projection import gaussian_covariances

    torch.set_num_threads(spec.get("threads", torch.get_num_threads()))
    dev = spec["device"]
    cuda = dev.startswith("cuda")
    H, W = spec["size"]
    fr = make_frame(H, W, C=spec["channels"], per_view=spec["per_view"], device=dev)
    if spec["views"] < 6:
        for k in ("cam2img", "cam2ego", "img_aug_mat"):
            fr[k] = fr[k][:, : spec["views"]]
    mode = spec["mode"]
    names = ("means", "quats", "scales", "opacities", "features")
    g = torch.Generator(device=dev).manual_seed(1)
    out_shape = (1, spec["views"], spec["channels"], H, W)
    G = torch.randn(out_shape, generator=g, device=dev) if mode == "fwd_bwd" else None
    Dt = (torch.rand(out_shape[:2] + (H, W), generator=g, device=dev) * 50
          if mode == "fwd_bwd" else None)

    def render(x):
        if spec["impl"] == "dense":
            cov = gaussian_covariances(x["quats"], x["scales"], None)
            p = project_gaussians(x["means"], cov, fr["cam2img"], fr["cam2ego"], (H, W),
                                  fr["img_aug_mat"])
            return rasterize_dense(p.means2d, p.conics, x["opacities"], p.depths, p.radii,
                                   x["features"], (H, W))
        return rasterize(x["means"], x["quats"], x["scales"], x["opacities"], x["features"],
                         fr["cam2img"], fr["cam2ego"], (H, W), fr["img_aug_mat"],
                         backend=spec["impl"])

    def once():
        x = {k: fr[k].clone().requires_grad_(mode == "fwd_bwd") for k in names}
        if cuda:
            torch.cuda.synchronize()
        t0, c0 = time.perf_counter(), time.process_time()
        if mode == "fwd":
            with torch.no_grad():
                out = render(x)
        else:
            out = render(x)
            loss = (out[0] * G).mean() + (out[1] - Dt).abs().mean()
            loss.backward()
        if cuda:
            torch.cuda.synchronize()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        cov = float(out[2].detach().mean())
        return dt, dc, cov

    base = _current_rss_mb()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
        base_cuda = torch.cuda.memory_allocated() / 2**20
    times, cpus = [], []
    for _ in range(spec["repeats"]):
        dt, dc, cov = once()
        times.append(dt)
        cpus.append(dc)
    res = {"time_s": min(times), "times_s": [round(t, 4) for t in times],
           "cpu_s": min(cpus), "mean_alpha": round(cov, 4), "base_rss_mb": round(base, 1),
           "peak_rss_mb": round(_rss_mb(), 1)}
    if cuda:
        res["base_cuda_mb"] = round(base_cuda, 1)
        res["peak_cuda_mb"] = round(torch.cuda.max_memory_allocated() / 2**20, 1)
    return res


def _run_case(spec: dict) -> dict:
    cmd = [sys.executable, "-c",
           "import json, sys; from gausstr.bench.render import _case; "
           "print('@@' + json.dumps(_case(json.loads(sys.argv[1]))))", json.dumps(spec)]
    p = subprocess.run(cmd, capture_output=True, text=True)
    for line in p.stdout.splitlines():
        if line.startswith("@@"):
            return json.loads(line[2:])
    return {"error": (p.stderr or p.stdout)[-2000:]}


def _merge(old: dict | None, new: dict) -> dict:
    if old is None or "error" in old:
        return new
    if "error" in new:
        return old
    out = dict(old)
    out["time_s"] = min(old["time_s"], new["time_s"])
    out["cpu_s"] = min(old["cpu_s"], new["cpu_s"])
    out["times_s"] = old["times_s"] + new["times_s"]
    out["peak_rss_mb"] = max(old["peak_rss_mb"], new["peak_rss_mb"])
    return out


def run(args) -> dict:
    """Benchmark cases (see the module docstring); ``args.quick`` runs small sizes.

    Every case runs ``rounds`` times, interleaved (the machine may be shared: the minimum over
    rounds and repeats is reported, with every wall time in ``times_s``; ``cpu_s`` is the
    process CPU time, less sensitive to other load than wall time).
    """
    dev = getattr(args, "device", None) or "cpu"
    quick = bool(getattr(args, "quick", False))
    threads = torch.get_num_threads()
    if quick:
        sizes = {"small": (56, 100), "large": (112, 200)}
        per_view, C, rounds, rep = 60, 32, 1, 2
    else:
        sizes = {"small": (112, 200), "large": (432, 768)}
        per_view, C, rounds, rep = 300, 128, 2, 2
    plan = [("torch_small_6v", "torch", sizes["small"], 6, threads),
            ("dense_small_1v", "dense", sizes["small"], 1, threads),
            ("torch_large_6v", "torch", sizes["large"], 6, threads)]
    if not dev.startswith("cuda") and threads > 1:
        # a shared CPU stalls multi-threaded small ops: the comparison at one thread too
        plan += [("torch_small_6v_1t", "torch", sizes["small"], 6, 1),
                 ("dense_small_1v_1t", "dense", sizes["small"], 1, 1)]
    if dev.startswith("cuda"):
        plan.append(("gsplat_large_6v", "gsplat", sizes["large"], 6, threads))
    cases: dict = {}
    for r in range(rounds):
        for name, impl, size, views, nth in plan:
            if r > 0 and name.endswith("large_6v"):
                continue  # the large case is slow and far from any target: one round
            for mode in ("fwd", "fwd_bwd"):
                spec = {"impl": impl, "size": list(size), "views": views, "mode": mode,
                        "channels": C, "per_view": per_view, "device": dev, "threads": nth,
                        "repeats": rep}
                key = f"{name}_{mode}"
                res = _run_case(spec)
                cases[key] = {"size": list(size), "views": views, "threads": nth,
                              **_merge(cases.get(key), res)}
    out = {"setup": {"gaussians": 6 * per_view, "channels": f"{C} + depth", "dtype": "float32",
                     "threads": threads,
                     "memory": "peak RSS of a fresh subprocess per case (ru_maxrss, MiB); "
                               "base_rss_mb = RSS after building the inputs",
                     "loss": "mean(F*G) + mean(|D-Dt|), dense random G, Dt",
                     "timing": "min over rounds x repeats (first repeat includes warm-up)"},
           "cases": cases}
    try:
        ratios = {}
        for sfx in ("", "_1t"):
            for mode in ("fwd", "fwd_bwd"):
                t_tiled = cases.get(f"torch_small_6v{sfx}_{mode}")
                t_dense = cases.get(f"dense_small_1v{sfx}_{mode}")
                if not t_tiled or not t_dense or "error" in t_tiled or "error" in t_dense:
                    continue
                ratios[f"{mode}{sfx}"] = {
                    "wall": round(t_dense["time_s"] / (t_tiled["time_s"] / 6), 2),
                    "cpu": round(t_dense["cpu_s"] / (t_tiled["cpu_s"] / 6), 2)}
        out["speedup_per_view_small_vs_dense"] = ratios
        out["peak_rss_large_fwd_bwd_mb"] = cases["torch_large_6v_fwd_bwd"]["peak_rss_mb"]
    except (KeyError, ZeroDivisionError, TypeError):
        pass
    return out
