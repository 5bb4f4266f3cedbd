"""CPU runtime settings: threads that degrade gracefully when the cores are shared, and
huge pages for large tensors.

torch runs its intra-op parallel regions (and MKL its BLAS calls) on one OpenMP thread pool.
With GNU OpenMP's default wait policy a thread that reaches the end of a region *spins* for a
while before it sleeps, and the region itself ends only when its slowest thread arrives. When
another process holds one of the cores, the thread that shares a core with it runs only every
other scheduler time slice, so every parallel op waits for it while the others spin and take
the CPU the competitor and our own late thread need. A training step is thousands of such ops,
so beside a busy process, and worse beside another PyTorch job, a step takes several times as
long as on an idle machine. With ``OMP_WAIT_POLICY=PASSIVE`` waiting threads sleep at once and
the step degrades like a fair share of the cores (``gausstr bench model --compete 1`` measures
it; docs/performance.md has the figures).

The variables that matter (OpenMP reads them once, when torch loads its runtime, so they must be
in the environment before ``import torch``; :func:`apply_env_defaults` does that when called
first thing, and child processes inherit them):

* ``OMP_WAIT_POLICY`` -- ``PASSIVE`` (the default set here): idle threads sleep instead of
  spinning; ``ACTIVE`` spins (slightly faster on an idle machine, much slower on a shared
  one).
* ``GOMP_SPINCOUNT`` -- GNU OpenMP's spin iterations before sleeping (``PASSIVE`` means 0); a
  middle ground such as 10000 if passive costs too much on a dedicated machine.
* ``KMP_BLOCKTIME`` -- the same for Intel OpenMP builds (ms; ``0`` set here, ignored by GNU
  OpenMP).
* ``OMP_NUM_THREADS`` / ``torch.set_num_threads`` -- intra-op threads (default: one per core).
  Fewer threads than cores leave room for other work; more than cores never helps.
* ``MKL_NUM_THREADS`` / ``OPENBLAS_NUM_THREADS`` -- BLAS threads of numpy (and of torch when
  not linked to MKL's OpenMP layer); the voxelizer limits numpy's to one inside its workers.
* ``THP_MEM_ALLOC_ENABLE=1`` (set here) -- torch asks for transparent huge pages for its CPU
  allocations over 2 MiB (when the kernel's ``transparent_hugepage`` mode is ``madvise`` or
  ``always``). Large tensors are fresh memory every time (glibc hands blocks over 32 MiB back to
  the kernel on free), and touching fresh memory a 4 KiB page at a time (a page fault for each)
  is what made every large element-wise op, such as a LayerNorm or a copy of a whole map,
  several times slower than on memory already mapped, and FeatUp's predict noticeably longer.
  Read when torch first allocates, so it too must be set before ``import torch``.

This module does not import torch.
"""

from __future__ import annotations

import os
import sys

__all__ = ["ENV_DEFAULTS", "apply_env_defaults", "configure"]

ENV_DEFAULTS = {"OMP_WAIT_POLICY": "PASSIVE", "KMP_BLOCKTIME": "0", "THP_MEM_ALLOC_ENABLE": "1"}


def apply_env_defaults(environ=None) -> dict[str, str]:
    """Put :data:`ENV_DEFAULTS` into ``environ`` (default ``os.environ``) where the user has not
    set them; returns the ones it set. Call before ``import torch`` (the CLI's entry point):
    once torch has loaded its OpenMP runtime the wait policy of this process is fixed (the
    variables still reach child processes)."""
    env = os.environ if environ is None else environ
    applied = {}
    for key, value in ENV_DEFAULTS.items():
        if key not in env:
            env[key] = value
            applied[key] = value
    return applied


def torch_loaded() -> bool:
    """Whether torch (and so its OpenMP runtime) is already loaded in this process."""
    return "torch" in sys.modules


def configure(threads: int | None = None) -> int:
    """Set torch's intra-op thread count (``None``: leave it) and return the count in use."""
    import torch

    if threads is not None:
        torch.set_num_threads(max(1, int(threads)))
    return torch.get_num_threads()
