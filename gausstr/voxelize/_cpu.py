"""The voxelizer's CPU helpers: scratch workspace, worker threads, numpy / BLAS shims.

- :class:`_Workspace` / :func:`_workspace`: scratch buffers kept from one call to the next
  (:func:`release_scratch` frees them);
- :class:`_one_thread` and :func:`_parallel`: torch and the BLAS single-threaded inside a
  call, the block batches spread over Python worker threads instead;
- :func:`_exp_`, :func:`_bmm`, :func:`_scatter_rows`, :func:`_zeros`: the few ops that go
  through numpy on the same memory on CPU (plain torch on other devices; :func:`_bmm` also
  without threadpoolctl, which holds numpy's BLAS to one thread).

Why each is there, with the measurements: :mod:`gausstr.bench.voxelize`.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor


class _Workspace:
    """Scratch buffers kept from one call to the next (CPU): fresh multi-MB temporaries cost
    a page fault per 4 KiB on every call. :func:`_workspace` hands one out per call (a
    concurrent call gets its own); it holds at most ``_WORKSPACE_BYTES``. Buffers are never
    returned to callers."""

    def __init__(self):
        self.bufs: dict = {}

    def get(self, name, numel: int, dtype: torch.dtype, device) -> Tensor:
        """A flat ``[numel]`` tensor (uninitialised) named ``name``."""
        if torch.device(device).type != "cpu":
            return torch.empty(numel, dtype=dtype, device=device)
        key = (name, dtype)
        buf = self.bufs.get(key)
        if buf is None or buf.numel() < numel:
            if numel * torch.empty((), dtype=dtype).element_size() > _WORKSPACE_BYTES:
                return torch.empty(numel, dtype=dtype)  # too big to keep
            buf = self.bufs[key] = torch.empty(max(numel, 1), dtype=dtype)
        return buf[:numel]

    def nbytes(self) -> int:
        return sum(b.numel() * b.element_size() for b in self.bufs.values())


_WORKSPACE_BYTES = 256 << 20  # what one workspace keeps at most
_FREE_WORKSPACES: list = []


def release_scratch() -> int:
    """Free the scratch buffers :func:`voxelize` keeps between calls on CPU (at most 256 MiB
    per kept workspace, ~40 MB after an Occ3D frame; the next call allocates them again).
    Returns the bytes released."""
    n = sum(ws.nbytes() for ws in _FREE_WORKSPACES)
    _FREE_WORKSPACES.clear()
    return n


class _workspace:
    """``with _workspace() as ws``: a :class:`_Workspace` for this call, returned after."""

    def __enter__(self) -> _Workspace:
        try:
            self.ws = _FREE_WORKSPACES.pop()
        except IndexError:
            self.ws = _Workspace()
        return self.ws

    def __exit__(self, *exc):
        if self.ws.nbytes() <= _WORKSPACE_BYTES and len(_FREE_WORKSPACES) < 2:
            _FREE_WORKSPACES.append(self.ws)
        return False


def _parallel(n: int, fn, workers: int) -> None:
    """``fn(i, state)`` for ``i`` in ``range(n)``, on ``workers`` Python threads pulling ``i``
    from a shared counter (``workers <= 1``: in this thread); ``state`` is per thread, made by
    ``fn(None, k)`` for worker ``k``. Used with torch single-threaded (see
    :class:`_one_thread`): torch ops release the GIL, so the threads run in parallel without
    intra-op barriers."""
    if workers <= 1 or n < 2:
        state = fn(None, 0)
        for i in range(n):
            fn(i, state)
        return
    import threading

    lock, nxt, errors = threading.Lock(), [0], []

    def worker(k):
        try:
            torch.set_num_threads(1)
            torch.set_grad_enabled(False)  # (thread-local; the kernels never record a graph)
            state = fn(None, k)
            while True:
                with lock:
                    i = nxt[0]
                    nxt[0] += 1
                if i >= n or errors:
                    return
                fn(i, state)
        except BaseException as exc:  # re-raised in the calling thread
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,), daemon=True)
               for k in range(min(workers, n))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]


def _zeros(shape: tuple, like: Tensor) -> Tensor:
    """``torch.zeros(shape)`` like ``like``. A large CPU buffer is allocated by numpy, which
    asks the kernel for transparent huge pages (madvise): on Linux its first touch (the
    ~54 MB Occ3D feature grid) then costs far fewer page faults than 4 KiB pages."""
    n = math.prod(shape) * like.element_size()
    if like.device.type == "cpu" and n >= 4 << 20 and like.dtype in (torch.float32,
                                                                     torch.float64):
        dt = np.float32 if like.dtype == torch.float32 else np.float64
        return torch.from_numpy(np.zeros(shape, dt))
    return like.new_zeros(shape)


class _one_thread:
    """On CPU, torch (and numpy's BLAS) single-threaded inside the block (restored on exit);
    ``.workers`` is the number of Python worker threads for the block batches: ``workers``
    when given, else the torch thread count there was (1 on other devices). The voxelizer's
    ops are small: intra-op parallelism barely pays on them, and each parallel op is a barrier
    that stalls for a whole scheduler time slice whenever another process holds one of the
    cores; BLAS threads of two workers' concurrent matmuls oversubscribe the cores. The block
    batches are spread over ``.workers`` Python threads instead (:func:`_parallel`), which
    need no barrier but the final join."""

    def __init__(self, device: torch.device, workers: int | None = None):
        self.cpu = device.type == "cpu"
        self.threads = torch.get_num_threads() if self.cpu else 1  # restored on exit
        self.workers = (self.threads if workers is None else workers) if self.cpu else 1
        self._blas = None

    def __enter__(self):
        if self.cpu and self.threads > 1:
            torch.set_num_threads(1)
        if self.cpu:
            ctl = _blas_controller()
            if ctl is not None:
                self._blas = ctl.limit(limits=1, user_api="blas")
        return self

    def __exit__(self, *exc):
        if self._blas is not None:
            self._blas.restore_original_limits()
            self._blas = None
        if self.cpu and self.threads > 1:
            torch.set_num_threads(self.threads)
        return False


_BLAS_CTL: list = []


def _blas_controller():
    """threadpoolctl's controller of the BLAS libraries loaded (numpy's), made once; None
    without threadpoolctl (then the matmuls run on torch when several workers share them)."""
    if not _BLAS_CTL:
        try:
            from threadpoolctl import ThreadpoolController
            _BLAS_CTL.append(ThreadpoolController())
        except Exception:  # not installed / cannot inspect the process: no BLAS control
            _BLAS_CTL.append(None)
    return _BLAS_CTL[0]


def _exp_(x: Tensor) -> Tensor:
    """In-place exp. On CPU through numpy (same memory): its vectorised exp is faster than
    torch's, and unlike torch's it does not slow down on the -inf arguments that mark the
    voxels outside the boxes (exp(-inf) = 0 exactly in both)."""
    if x.device.type == "cpu":
        a = x.numpy()
        np.exp(a, out=a)
        return x
    return x.exp_()


def _bmm(a: Tensor, b: Tensor, out: Tensor) -> Tensor:
    """``out [..., n, k] = a [..., n, m] @ b [..., m, k]`` (batched or 2-D). On CPU through
    numpy's BLAS (faster than torch's batched matmul for these many small products) when
    threadpoolctl holds it to one thread; else torch."""
    if a.device.type == "cpu" and _blas_controller() is not None:
        np.matmul(a.numpy(), b.numpy(), out=out.numpy())
        return out
    return torch.matmul(a, b, out=out)


def _scatter_rows(dst: Tensor, ids: Tensor, src: Tensor) -> None:
    """``dst[ids] = src`` along dim 0 (CPU: numpy's row copies, faster than
    ``index_copy_``)."""
    if dst.device.type == "cpu":
        dst.numpy()[ids.numpy()] = src.numpy()
    else:
        dst.index_copy_(0, ids, src)
