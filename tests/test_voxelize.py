import math

import pytest
import torch

from gausstr.errors import GausstrError
from gausstr.geometry import covariance
from gausstr.voxelize import (
    filter_gaussians,
    gaussian_boxes,
    grid_shape,
    release_scratch,
    voxel_centers,
    voxelize,
)
from gausstr.voxelize.reference import loop_voxelize

SMALL = (-2.0, -1.6, -0.8, 2.0, 2.4, 1.2)  # 10 x 10 x 5 voxels of 0.4 m
S = 0.4


def random_gaussians(B, N, C, vol_range, seed, scale=(0.05, 1.2), margin=1.5):
    """Centres spread over the volume and up to ``margin`` metres beyond its faces; random
    sizes and rotations. A few centres sit exactly on the faces."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor(vol_range[:3], dtype=torch.float64)
    hi = torch.tensor(vol_range[3:], dtype=torch.float64)
    means = lo - margin + torch.rand(B, N, 3, generator=g, dtype=torch.float64) * (
        hi - lo + 2 * margin)
    means[:, 0, 0] = lo[0]
    means[:, 1, 1] = hi[1]
    means[:, 2, 2] = hi[2]
    means[:, 3] = hi + 0.2  # beyond the max corner but its box reaches in
    scales = scale[0] + torch.rand(B, N, 3, generator=g, dtype=torch.float64) * (
        scale[1] - scale[0])
    q = torch.randn(B, N, 4, generator=g, dtype=torch.float64)
    covs = covariance(scales, q / q.norm(dim=-1, keepdim=True))
    opac = torch.rand(B, N, generator=g, dtype=torch.float64)
    feats = torch.randn(B, N, C, generator=g, dtype=torch.float64)
    return means, covs, opac, feats


def _assert_close(out, ref, rtol):
    scale = ref.abs().max().clamp_min(1e-30)
    err = (out.double() - ref).abs()
    assert float((err - rtol * ref.abs()).max()) <= rtol * float(scale), float(err.max())


@pytest.mark.parametrize("dtype,rtol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_matches_reference_random(dtype, rtol):
    means, covs, opac, feats = random_gaussians(2, 40, 3, SMALL, seed=1)
    ref_d, ref_f = loop_voxelize(means, covs, opac, feats, SMALL, S)
    assert ref_d.abs().sum() > 0
    for cap in (512, 0.2):  # one chunk / many chunks (Gaussians split across chunks)
        d, f = voxelize(means.to(dtype), covs.to(dtype), opac.to(dtype), feats.to(dtype),
                        SMALL, S, memory_cap_mb=cap)
        assert d.dtype == dtype and d.shape == (2, 10, 10, 5) and f.shape == (2, 10, 10, 5, 3)
        _assert_close(d, ref_d, rtol)
        # weighted means are ratios of small numbers where the density is tiny: compare the
        # numerators everywhere and the features where the density is not negligible
        _assert_close(d.double()[..., None] * f.double(), ref_d[..., None] * ref_f, rtol)
        big = ref_d > 1e-3 * ref_d.max()
        _assert_close(f.double()[big], ref_f[big], 10 * rtol)
        assert (f[ref_d < 1e-6] == 0).all()


def test_matches_reference_occ3d_grid():
    rng = (-40.0, -40.0, -1.0, 40.0, 40.0, 5.4)
    means, covs, opac, feats = random_gaussians(1, 12, 4, rng, seed=2, scale=(0.1, 2.0))
    means[0, 4] = torch.tensor([39.9, -39.9, 5.39], dtype=torch.float64)  # at a corner
    ref_d, ref_f = loop_voxelize(means, covs, opac, feats, rng, 0.4)
    d, f = voxelize(means.float(), covs.float(), opac.float(), feats.float(), rng, 0.4)
    assert d.shape == (1, 200, 200, 16) and f.shape == (1, 200, 200, 16, 4)
    _assert_close(d, ref_d, 1e-5)
    _assert_close(d.double()[..., None] * f.double(), ref_d[..., None] * ref_f, 1e-5)
    d64, f64 = voxelize(means, covs, opac, feats, rng, 0.4)
    _assert_close(d64, ref_d, 1e-10)
    _assert_close(f64, ref_f, 1e-10)


def test_isotropic_gaussian_at_centre_and_one_sigma():
    # centre on a voxel centre, sigma = one voxel: the neighbours' centres are 1 sigma away
    mu = torch.tensor([[[0.2, -0.2, 0.2]]], dtype=torch.float64)  # voxel (5, 3, 2) of SMALL
    cov = (S ** 2 * torch.eye(3, dtype=torch.float64))[None, None]
    opac = torch.tensor([[0.7]], dtype=torch.float64)
    d, _ = voxelize(mu, cov, opac, None, SMALL, S)
    i, j, k = 5, 3, 2
    assert torch.allclose(voxel_centers(SMALL, S, dtype=torch.float64)[i, j, k], mu[0, 0])
    assert d[0, i, j, k].item() == pytest.approx(0.7, rel=1e-12)
    for di, dj, dk in [(1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, 0, -1)]:
        assert d[0, i + di, j + dj, k + dk].item() == pytest.approx(0.7 * math.exp(-0.5), 1e-12)
    assert d[0, i + 1, j + 1, k].item() == pytest.approx(0.7 * math.exp(-1.0), rel=1e-12)
    # the 3-sigma box is exactly 7 voxels wide around the centre (indices 2..8 on x)
    assert d[0, 2:9, 3, 2].gt(0).all() and d[0, :2, 3, 2].eq(0).all() and d[0, 9:, 3, 2].eq(0).all()


def test_gaussian_outside_gives_zero_grid():
    cov = (0.3 ** 2 * torch.eye(3))[None, None].repeat(1, 3, 1, 1)
    # boxes end just short of the volume (3 sigma = 0.9 m) or start just past its max faces
    means = torch.tensor([[[-2.0 - 0.91, 0.0, 0.0], [0.0, 2.4 + 0.91, 0.0], [0.0, 0.0, 1.2 + 0.91]]])
    d, f = voxelize(means, cov, torch.ones(1, 3), torch.ones(1, 3, 2), SMALL, S)
    assert (d == 0).all() and (f == 0).all()
    _, _, valid = gaussian_boxes(means, cov, SMALL, S)
    assert not valid.any()


def test_box_upper_index_clipped_at_max_face():
    # a Gaussian beyond the max x face whose box reaches in: it covers exactly the last voxels
    mu = torch.tensor([[[2.5, 0.2, 0.2]]], dtype=torch.float64)
    cov = (0.3 ** 2 * torch.eye(3, dtype=torch.float64))[None, None]
    i_lo, i_hi, valid = gaussian_boxes(mu, cov, SMALL, S)
    assert valid.item()
    assert i_lo[0, 0].tolist() == [math.floor((2.5 - 0.9 + 2.0) / S), 2, 0]
    assert i_hi[0, 0].tolist() == [9, 6, 4]  # x clipped from floor(4.0 / 0.4) = 10 to 9
    d, _ = voxelize(mu, cov, torch.ones(1, 1, dtype=torch.float64), None, SMALL, S)
    nz = d[0].nonzero()
    assert nz[:, 0].min() == 9 - 0 and nz[:, 0].max() == 9


def test_gradcheck_small_grid():
    g = torch.Generator().manual_seed(3)
    vr = (-1.0, -1.0, -0.5, 1.0, 1.0, 0.5)  # 4 x 4 x 2 voxels of 0.5 m
    means = (torch.rand(1, 3, 3, generator=g, dtype=torch.float64) * 2 - 1) * 0.8
    q = torch.randn(1, 3, 4, generator=g, dtype=torch.float64)
    covs = covariance(0.25 + 0.2 * torch.rand(1, 3, 3, generator=g, dtype=torch.float64),
                      q / q.norm(dim=-1, keepdim=True))
    opac = torch.rand(1, 3, generator=g, dtype=torch.float64)
    feats = torch.randn(1, 3, 2, generator=g, dtype=torch.float64)
    inputs = [t.clone().requires_grad_() for t in (means, covs, opac, feats)]
    # full Jacobians w.r.t. means and opacities of two Gaussians on a 2 x 2 x 2 grid
    tiny = (-0.5, -0.5, -0.5, 0.5, 0.5, 0.5)
    c2, f2 = covs[:, :2], feats[:, :2]
    assert torch.autograd.gradcheck(
        lambda m, o: voxelize(m, c2, o, f2, tiny, 0.5),
        [(0.5 * means[:, :2]).requires_grad_(), opac[:, :2].clone().requires_grad_()],
        eps=1e-6, atol=1e-7, rtol=1e-5)
    # random projections of the Jacobians (fast mode): one chunk / a few columns per chunk
    for cap in (512, 0.01):
        def fn(m, c, o, f, cap=cap):
            return voxelize(m, c, o, f, vr, 0.5, memory_cap_mb=cap)

        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-7, rtol=1e-5,
                                        fast_mode=True)


def test_huge_gaussian_with_tiny_cap_is_exact():
    # one Gaussian covering the whole grid, cap far below its pairs' working memory
    mu = torch.tensor([[[0.0, 0.4, 0.2], [1.0, 1.0, 0.0]]], dtype=torch.float64)
    covs = torch.stack([torch.diag(torch.tensor([9.0, 4.0, 2.0])), 0.1 * torch.eye(3)])
    covs = covs.double()[None]
    opac = torch.tensor([[0.5, 0.9]], dtype=torch.float64)
    feats = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]], dtype=torch.float64)
    ref_d, ref_f = loop_voxelize(mu, covs, opac, feats, SMALL, S)
    n_pairs = 500
    cap_mb = 0.003  # ~3 pieces per batch: the big Gaussian's blocks are split over batches
    d, f = voxelize(mu, covs, opac, feats, SMALL, S, memory_cap_mb=cap_mb)
    assert (ref_d > 0).sum() == n_pairs
    _assert_close(d, ref_d, 1e-10)
    _assert_close(f, ref_f, 1e-10)


def test_mask_and_filter():
    means = torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [3.0, 0.0, 0.0],
                           [0.5, 0.5, 0.5]]])
    covs = torch.eye(3).repeat(1, 5, 1, 1) * 0.04
    covs[0, 2] = torch.diag(torch.tensor([0.04, 0.04, 0.002]))  # 6 * 0.002 = 0.012 < 0.015
    opac = torch.tensor([[0.9, 0.5, 0.9, 0.9, 0.61]])
    keep = filter_gaussians(means, covs, opac, SMALL)
    assert keep.tolist() == [[True, False, False, False, True]]
    keep2 = filter_gaussians(means, covs, opac, SMALL, min_opacity=0.4, min_scale=0.01)
    assert keep2.tolist() == [[True, True, True, False, True]]
    feats = torch.randn(1, 5, 2)
    d_f, f_f = voxelize(means, covs, opac, feats, SMALL, S, filter=True)
    d_m, f_m = voxelize(means, covs, opac, feats, SMALL, S, mask=keep)
    d_s, f_s = voxelize(means[:, keep[0]], covs[:, keep[0]], opac[:, keep[0]],
                        feats[:, keep[0]], SMALL, S)
    assert torch.equal(d_f, d_m) and torch.equal(f_f, f_m)
    assert torch.allclose(d_f, d_s) and torch.allclose(f_f, f_s)


def test_batch_frames_are_independent():
    means, covs, opac, feats = random_gaussians(3, 10, 2, SMALL, seed=4)
    d, f = voxelize(means, covs, opac, feats, SMALL, S)
    for b in range(3):
        d1, f1 = voxelize(means[b:b + 1], covs[b:b + 1], opac[b:b + 1], feats[b:b + 1], SMALL, S)
        assert torch.allclose(d[b:b + 1], d1, atol=1e-12)
        assert torch.allclose(f[b:b + 1], f1, atol=1e-12)


def test_errors_and_shapes():
    assert grid_shape() == (200, 200, 16)
    assert grid_shape(SMALL, S) == (10, 10, 5)
    m = torch.zeros(1, 2, 3)
    c = torch.eye(3).repeat(1, 2, 1, 1)
    with pytest.raises(GausstrError, match="covariances"):
        voxelize(m, c[:, :1], torch.ones(1, 2), None, SMALL, S)
    with pytest.raises(GausstrError, match="opacities"):
        voxelize(m, c, torch.ones(2), None, SMALL, S)
    with pytest.raises(GausstrError, match="mask"):
        voxelize(m, c, torch.ones(1, 2), None, SMALL, S, mask=torch.ones(2, dtype=torch.bool))
    with pytest.raises(GausstrError, match="positive definite"):
        voxelize(m, -c, torch.ones(1, 2), None, SMALL, S)
    with pytest.raises(GausstrError, match="vol_range"):
        grid_shape((0, 0, 0, 1, 1), 0.4)
    d, f = voxelize(torch.zeros(1, 0, 3), torch.zeros(1, 0, 3, 3), torch.zeros(1, 0),
                    torch.zeros(1, 0, 4), SMALL, S)
    assert d.shape == (1, 10, 10, 5) and (d == 0).all() and f.shape == (1, 10, 10, 5, 4)


@pytest.mark.cuda
def test_cuda_matches_cpu():
    means, covs, opac, feats = random_gaussians(2, 40, 3, SMALL, seed=5)
    d, f = voxelize(means, covs, opac, feats, SMALL, S)
    dc, fc = voxelize(means.cuda(), covs.cuda(), opac.cuda(), feats.cuda(), SMALL, S,
                      memory_cap_mb=0.05)
    assert dc.is_cuda and torch.allclose(dc.cpu(), d, atol=1e-10)
    assert torch.allclose(fc.cpu(), f, atol=1e-9)
    m = means.cuda().float().requires_grad_()
    d32, _ = voxelize(m, covs.cuda().float(), opac.cuda().float(), None, SMALL, S)
    d32.sum().backward()
    assert m.grad is not None and torch.isfinite(m.grad).all()


def test_exact_zero_outside_boxes_and_partial_y_tiles():
    # the forward clamps exponents at exp's underflow limit and subtracts the floor: voxels
    # outside every box must stay exactly 0; Y = 13 is not a whole number of 8-row tiles
    vr = (-2.0, -2.6, -0.8, 2.0, 2.6, 1.2)  # 10 x 13 x 5 voxels
    for dt in (torch.float64, torch.float32):
        mu = torch.tensor([[[0.3, 2.3, 0.1], [-1.5, -2.2, -0.5]]], dtype=dt)
        covs = torch.stack([torch.diag(torch.tensor([0.05, 0.02, 0.03])),
                            torch.diag(torch.tensor([0.3, 0.1, 0.2]))])[None].to(dt)
        opac = torch.tensor([[0.8, 0.6]], dtype=dt)
        feats = torch.tensor([[[1.0, 2.0], [3.0, -1.0]]], dtype=dt)
        ref_d, ref_f = loop_voxelize(mu.double(), covs.double(), opac.double(), feats.double(),
                                     vr, S)
        d, f = voxelize(mu, covs, opac, feats, vr, S)
        assert d.shape == (1, 10, 13, 5) and f.shape == (1, 10, 13, 5, 2)
        assert torch.equal(d > 0, ref_d > 0)
        _assert_close(d, ref_d, 1e-10 if dt == torch.float64 else 1e-5)
        _assert_close(f, ref_f, 1e-10 if dt == torch.float64 else 1e-5)


def test_worker_threads_match_single_thread_and_restore_threads(monkeypatch):
    # with several torch threads the CPU forward runs its block batches on worker threads
    # (torch single-threaded meanwhile): same values as one thread, thread count restored
    import threading


    rng = (-8.0, -8.0, -1.0, 8.0, 8.0, 5.4)
    means, covs, opac, feats = random_gaussians(1, 60, 5, rng, seed=7, scale=(0.1, 2.0))
    ref_d, ref_f = loop_voxelize(means, covs, opac, feats, rng, 0.4)
    started = []

    class Spy(threading.Thread):
        def start(self):
            started.append(self)
            super().start()

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        d1, f1 = voxelize(means.float(), covs.float(), opac.float(), feats.float(), rng, 0.4,
                          memory_cap_mb=0.5)
        torch.set_num_threads(2)
        monkeypatch.setattr(threading, "Thread", Spy)
        d2, f2 = voxelize(means.float(), covs.float(), opac.float(), feats.float(), rng, 0.4,
                          memory_cap_mb=0.5)
        assert len(started) == 2 and torch.get_num_threads() == 2
        m = means.float().requires_grad_()
        d3, f3 = voxelize(m, covs.float(), opac.float(), feats.float(), rng, 0.4,
                          memory_cap_mb=0.5)
        (d3.sum() + f3.square().sum()).backward()  # the backward's batches on workers too
        assert len(started) == 8 and torch.get_num_threads() == 2  # (+ the forward again)
        torch.set_num_threads(1)
        m1 = means.float().requires_grad_()
        d4, f4 = voxelize(m1, covs.float(), opac.float(), feats.float(), rng, 0.4,
                          memory_cap_mb=0.5)
        (d4.sum() + f4.square().sum()).backward()
        assert len(started) == 8 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    assert torch.equal(d1, d2) and torch.equal(f1, f2) and torch.equal(d1, d3.detach())
    _assert_close(d2, ref_d, 1e-5)
    _assert_close(d2.double()[..., None] * f2.double(), ref_d[..., None] * ref_f, 1e-5)
    assert m.grad is not None and torch.isfinite(m.grad).all()
    _assert_close(m.grad, m1.grad.double(), 1e-5)  # per-worker sums: same up to rounding


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_workers_must_be_a_positive_int(bad):
    means, covs, opac, feats = random_gaussians(1, 5, 2, SMALL, seed=3)
    with pytest.raises(GausstrError, match="workers"):
        voxelize(means, covs, opac, feats, SMALL, S, workers=bad)


def test_workers_set_the_threads_of_forward_and_backward(monkeypatch):
    # workers=k: k worker threads whatever torch's thread count (the backward uses the
    # forward's k); outputs equal exactly, gradients up to rounding; torch's thread count is
    # left as it was; workers=1 gradients are reproducible bit for bit
    import threading

    rng = (-8.0, -8.0, -1.0, 8.0, 8.0, 5.4)
    means, covs, opac, feats = (t.float() for t in random_gaussians(1, 60, 5, rng, seed=7,
                                                                     scale=(0.1, 2.0)))
    r_f = torch.randn(1, 40, 40, 16, 5, generator=torch.Generator().manual_seed(3))
    started = []

    class Spy(threading.Thread):
        def start(self):
            started.append(self)
            super().start()

    monkeypatch.setattr(threading, "Thread", Spy)

    def run(workers, threads_in_backward=2):
        leaves = [t.clone().requires_grad_() for t in (means, covs, opac, feats)]
        d, f = voxelize(*leaves, rng, 0.4, memory_cap_mb=0.5, workers=workers)
        assert torch.get_num_threads() == 2
        n_fwd = len(started)
        torch.set_num_threads(threads_in_backward)
        try:
            (d.sum() + (f * r_f).sum()).backward()
        finally:
            assert torch.get_num_threads() == threads_in_backward
            torch.set_num_threads(2)
        return d.detach(), f.detach(), [t.grad for t in leaves], n_fwd, len(started) - n_fwd

    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        d1, f1, g1, *n1 = run(1)
        started.clear()
        d2, f2, g2, *n2 = run(2, threads_in_backward=1)  # the backward keeps 2 workers
        started.clear()
        d1b, f1b, g1b, *_ = run(1)
    finally:
        torch.set_num_threads(before)
    assert n1 == [0, 0] and n2 == [2, 4]  # (the backward runs the forward again)
    assert torch.equal(d1, d2) and torch.equal(f1, f2)
    for a, b in zip(g1, g2):
        assert a.abs().max() > 0
        _assert_close(b, a.double(), 1e-5)  # per-worker sums: same up to rounding
    assert torch.equal(d1, d1b) and torch.equal(f1, f1b)
    assert all(torch.equal(a, b) for a, b in zip(g1, g1b))


def test_bench_loop_reference_matches_the_equations():
    # the per-Gaussian loop (both box variants) is the tests' reference and the benchmark's
    # yardstick of the speed target: it must compute the same grid as the equations, written
    # out densely (every Gaussian on every voxel) in _dense_autograd
    means, covs, opac, feats = random_gaussians(1, 25, 3, SMALL, seed=11, scale=(0.1, 1.0))
    ref_d, ref_f = _dense_autograd(means, covs, opac, feats, SMALL, S)
    for boxes in ("per_gaussian", "batched"):
        d, f = loop_voxelize(means, covs, opac, feats, SMALL, S, boxes=boxes)
        _assert_close(d, ref_d, 1e-10)
        _assert_close(f, ref_f, 1e-10)
    with pytest.raises(ValueError, match="boxes"):
        loop_voxelize(means, covs, opac, feats, SMALL, S, boxes="nope")


def test_without_threadpoolctl_the_matmuls_run_on_torch(monkeypatch):
    # without threadpoolctl (or when it cannot inspect the process) the BLAS cannot be held to
    # one thread, so the matmuls run on torch instead of numpy: same grid
    import gausstr.voxelize._cpu as cpu

    rng = (-8.0, -8.0, -1.0, 8.0, 8.0, 5.4)
    means, covs, opac, feats = random_gaussians(2, 50, 4, rng, seed=5, scale=(0.1, 2.0))
    args = (means.float(), covs.float(), opac.float(), feats.float(), rng, 0.4)
    d0, f0 = voxelize(*args)
    monkeypatch.setattr(cpu, "_BLAS_CTL", [None])
    d1, f1 = voxelize(*args)
    assert torch.equal(d1 > 0, d0 > 0)
    _assert_close(d1, d0.double(), 1e-6)
    _assert_close(f1, f0.double(), 1e-6)


def _dense_autograd(means, covs, opac, feats, vol_range, s, eps=1e-6):
    """The equations, densely: every Gaussian on every voxel in plain torch ops (float64),
    differentiable by autograd; each Gaussian's 3-sigma box (gausstr.voxelize's rule, written
    out again here) as a constant mask. The yardstick of the loop reference and of the
    gradients."""
    lo = torch.tensor(vol_range[:3], dtype=torch.float64)
    hi = torch.tensor(vol_range[3:], dtype=torch.float64)
    n = [int(round((vol_range[a + 3] - vol_range[a]) / s)) for a in range(3)]
    axes = [lo[a] + (torch.arange(n[a], dtype=torch.float64) + 0.5) * s for a in range(3)]
    centres = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # [X, Y, Z, 3]
    idx = torch.stack(torch.meshgrid(*[torch.arange(k) for k in n], indexing="ij"), -1)
    sym = 0.5 * (covs + covs.transpose(-1, -2))
    sd = sym.detach().diagonal(dim1=-2, dim2=-1).sqrt()
    a, b = means.detach() - 3 * sd, means.detach() + 3 * sd
    valid = ((b >= lo) & (a < hi)).all(-1)  # [B, N]
    top = torch.tensor(n) - 1
    i0 = torch.minimum(torch.floor((a.clamp(lo, hi) - lo) / s).long(), top)
    i1 = torch.minimum(torch.floor((b.clamp(lo, hi) - lo) / s).long(), top)
    inside = ((idx >= i0[:, :, None, None, None]) & (idx <= i1[:, :, None, None, None])).all(-1)
    inside &= valid[:, :, None, None, None]  # [B, N, X, Y, Z]
    diff = centres - means[:, :, None, None, None, :]
    prec = torch.linalg.inv(sym)
    maha = torch.einsum("bnxyzi,bnij,bnxyzj->bnxyz", diff, prec, diff)
    w = opac[:, :, None, None, None] * torch.exp(-0.5 * maha) * inside
    dens = w.sum(1)
    num = torch.einsum("bnxyz,bnc->bxyzc", w, feats)
    ok = dens >= eps
    return dens, torch.where(ok[..., None], num / torch.where(ok, dens, 1.0)[..., None], 0.0)


@pytest.mark.parametrize("cap", [512, 0.02])
def test_gradients_match_dense_autograd(cap):
    # random sizes / rotations, centres on and beyond the faces, Y = 13 (a partial 8-row
    # tile): every input's gradient equals autograd through the dense float64 reference
    vr = (-2.0, -2.6, -0.8, 2.0, 2.6, 1.2)  # 10 x 13 x 5 voxels
    means, covs, opac, feats = random_gaussians(2, 12, 3, vr, seed=21, scale=(0.1, 1.0))
    g = torch.Generator().manual_seed(5)
    r_d = torch.randn(2, 10, 13, 5, generator=g, dtype=torch.float64)
    r_f = torch.randn(2, 10, 13, 5, 3, generator=g, dtype=torch.float64)
    _assert_grads_match_dense((means, covs, opac, feats), r_d, r_f, vr, cap)


def _assert_grads_match_dense(inputs, r_d, r_f, vol_range, cap):
    """Gradients of sum(density * r_d) + sum(features * r_f) w.r.t. every input: voxelize
    vs autograd through :func:`_dense_autograd`, to 1e-9 (float64)."""
    grads = []
    for fn in (lambda *x: voxelize(*x, vol_range, S, memory_cap_mb=cap),
               lambda *x: _dense_autograd(*x, vol_range, S)):
        leaves = [t.clone().requires_grad_() for t in inputs]
        d, f = fn(*leaves)
        ((d * r_d).sum() + (f * r_f).sum()).backward()
        grads.append([t.grad for t in leaves])
    for name, ours, ref in zip(("means", "covariances", "opacities", "features"), *grads):
        assert ref.abs().max() > 0, name
        _assert_close(ours, ref, 1e-9)


def test_blocks_split_over_batches_under_a_tiny_cap():
    # 40 Gaussians around one point share every block they meet: with a cap of a few pieces
    # per batch each block is split over many batches; values and gradients stay exact
    g = torch.Generator().manual_seed(8)
    means = 0.3 * torch.randn(1, 40, 3, generator=g, dtype=torch.float64)
    q = torch.randn(1, 40, 4, generator=g, dtype=torch.float64)
    covs = covariance(0.2 + 0.4 * torch.rand(1, 40, 3, generator=g, dtype=torch.float64),
                      q / q.norm(dim=-1, keepdim=True))
    opac = torch.rand(1, 40, generator=g, dtype=torch.float64)
    feats = torch.randn(1, 40, 2, generator=g, dtype=torch.float64)
    ref_d, ref_f = loop_voxelize(means, covs, opac, feats, SMALL, S)
    cap = 0.004  # ~5 of the 40 pieces of a block per batch
    d, f = voxelize(means, covs, opac, feats, SMALL, S, memory_cap_mb=cap)
    _assert_close(d, ref_d, 1e-10)
    _assert_close(f, ref_f, 1e-10)
    r_d = torch.randn(d.shape, generator=g, dtype=torch.float64)
    r_f = torch.randn(f.shape, generator=g, dtype=torch.float64)
    _assert_grads_match_dense((means, covs, opac, feats), r_d, r_f, SMALL, cap)
    with pytest.raises(GausstrError, match="memory_cap_mb"):
        voxelize(means, covs, opac, feats, SMALL, S, memory_cap_mb=1e-4)


def test_scratch_is_kept_between_calls_and_can_be_released():
    means, covs, opac, feats = random_gaussians(1, 30, 3, SMALL, seed=2)
    release_scratch()
    d1, f1 = voxelize(means, covs, opac, feats, SMALL, S)
    assert release_scratch() > 0 and release_scratch() == 0
    d2, f2 = voxelize(means, covs, opac, feats, SMALL, S)  # fresh buffers: same grid
    assert torch.equal(d1, d2) and torch.equal(f1, f2)


def test_outputs_may_be_modified_in_place_before_backward():
    means, covs, opac, feats = random_gaussians(1, 15, 3, SMALL, seed=9, scale=(0.2, 1.0))
    m = means.clone().requires_grad_()
    r = torch.randn(1, 10, 10, 5, 3, generator=torch.Generator().manual_seed(1),
                    dtype=torch.float64)
    d, f = voxelize(m, covs, opac, feats, SMALL, S)
    loss = (d * 2).sum() + (f * r).sum()  # (saves neither d nor f)
    d.mul_(0)
    f.zero_()  # voxelize's backward does not read the returned tensors either
    loss.backward()
    m2 = means.clone().requires_grad_()
    d2, f2 = voxelize(m2, covs, opac, feats, SMALL, S)
    ((d2 * 2).sum() + (f2 * r).sum()).backward()
    assert torch.equal(m.grad, m2.grad) and m.grad.abs().max() > 0
