"""Measurement tools of ``gausstr bench model``: the machine's matmul rate, the resident memory
of this process, wall time and peak memory per stage of the model (:class:`StageClock`) and the
FLOPs of a call per stage (:func:`count_flops`)."""

from __future__ import annotations

import math
import os
import threading
import time
from contextlib import contextmanager

import torch

__all__ = ["matmul_rate", "rss_mb", "STAGES", "StageClock", "count_flops"]


def matmul_rate(device: str = "cpu", n: int = 2048, reps: int = 5) -> float:
    """The machine's fp32 matmul rate now (GFLOP/s): best of ``reps`` ``n x n`` products at the
    current thread count (the yardstick of :func:`predict_case`'s floor)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    c = torch.empty(n, n, device=device)
    torch.mm(a, b, out=c)
    best = math.inf
    for _ in range(reps):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        torch.mm(a, b, out=c)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        best = min(best, time.perf_counter() - t0)
    return 2 * n ** 3 / best / 1e9


def rss_mb() -> float | None:
    """The resident memory of this process now (MiB; None where ``/proc`` cannot tell)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


STAGES = ("backbone", "neck", "decoder", "heads", "render", "voxelize_vocab", "losses",
          "backward", "other")


class StageClock:
    """Exclusive wall time (and, with ``rss``, the peak resident memory) per stage of the model
    calls inside the block.

    Stages: ``backbone``, ``neck``, ``decoder``, ``heads`` (forward hooks on ``model.backbone``,
    ``model.neck``, ``model.decoder``, each ``model.gauss_heads[i]``), ``render``
    (``criterion.render``, with a criterion), ``voxelize_vocab`` (``gausstr.vocab.predict_occupancy``: voxelizer and
    vocabulary) and whatever :meth:`stage` marks (``losses``, ``backward``); the rest of the
    block is ``other``. A stage entered inside another is charged to itself only. ``rss``
    starts a thread that reads this process's resident set every 5 ms and keeps each stage's
    peak (MiB, absolute; glibc returns blocks over 32 MiB to the system on free, so the
    resident set follows the tensors closely)."""

    def __init__(self, model, device: str = "cpu", rss: bool = False, criterion=None):
        self.criterion = criterion  # its render calls are the render stage
        self.model, self.sync = model, device.startswith("cuda")
        self.rss = rss and rss_mb() is not None
        self.seconds = dict.fromkeys(STAGES, 0.0)
        self.peak_mb: dict[str, float] = {}
        self._stack = ["other"]
        self._handles = []
        self._restore = []

    @property
    def current(self) -> str:
        return self._stack[-1]

    def _switch(self, push: str | None):
        if self.sync:
            torch.cuda.synchronize()
        now = time.perf_counter()
        self.seconds[self._stack[-1]] += now - self._t
        self._t = now
        if push is None:
            if len(self._stack) > 1:
                self._stack.pop()
        else:
            self._stack.append(push)
        if self.rss:
            self._sample()

    def _sample(self):
        r = rss_mb()
        if r is not None:
            k = self._stack[-1]
            if r > self.peak_mb.get(k, 0.0):
                self.peak_mb[k] = r

    def _sampler(self):
        while not self._stop.wait(0.005):
            self._sample()

    @contextmanager
    def stage(self, name: str):
        self._switch(name)
        try:
            yield
        finally:
            self._switch(None)

    def _hook(self, module, name: str):
        self._handles.append(module.register_forward_pre_hook(
            lambda m, a: self._switch(name)))
        self._handles.append(module.register_forward_hook(lambda m, a, o: self._switch(None)))

    def _wrap(self, owner, attr: str, name: str, instance: bool):
        inner = getattr(owner, attr)

        def timed(*args, **kwargs):
            with self.stage(name):
                return inner(*args, **kwargs)

        setattr(owner, attr, timed)
        self._restore.append((owner, attr, inner, instance))

    def __enter__(self):
        from .. import vocab as vocab_mod

        m = self.model
        if getattr(m, "backbone", None) is not None:
            self._hook(m.backbone, "backbone")
        self._hook(m.neck, "neck")
        self._hook(m.decoder, "decoder")
        for h in m.gauss_heads:
            self._hook(h, "heads")
        if self.criterion is not None:
            self._wrap(self.criterion, "render", "render", instance=True)
        self._wrap(vocab_mod, "predict_occupancy", "voxelize_vocab", instance=False)
        self._stop = threading.Event()
        self._thread = None
        if self.rss:
            self.base_mb = rss_mb()
            self._thread = threading.Thread(target=self._sampler, daemon=True)
            self._thread.start()
        if self.sync:
            torch.cuda.synchronize()
        self._t0 = self._t = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self._switch(None)
        self.total = time.perf_counter() - self._t0
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        for h in self._handles:
            h.remove()
        for owner, attr, inner, instance in reversed(self._restore):
            if instance:
                delattr(owner, attr)  # the instance attribute shadowed the method
            else:
                setattr(owner, attr, inner)
        return False

    def summary(self) -> dict:
        out = {k: round(v, 4) for k, v in self.seconds.items() if v > 0}
        return out


@contextmanager
def _frozen(model):
    """Parameters temporarily without ``requires_grad`` (FlopCounterMode's module tracker
    cannot hook the grad-requiring views that ``no_grad`` code still makes of them)."""
    flags = [(p, p.requires_grad) for p in model.parameters()]
    for p, _ in flags:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in flags:
            p.requires_grad_(f)


def _cpu_sdpa_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """``q @ k^T`` and ``softmax @ v`` of CPU flash attention (``[B, H, N, D]`` operands):
    ``2 N_q N_k D + 2 N_q N_k D_v`` per batch and head (the counter has no formula for the CPU
    kernel and would count the ViT's attention, ~1/3 of its arithmetic, as 0)."""
    B, H, Nq, D = query_shape
    Nk, Dv = key_shape[-2], value_shape[-1]
    return 2 * B * H * Nq * Nk * (D + Dv)


_EXTRA_FLOPS = {torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flops}


def count_flops(model, fn) -> tuple[int, dict[str, int]]:
    """FLOPs of ``fn()`` by ``torch.utils.flop_counter.FlopCounterMode`` (matmuls and
    convolutions; element-wise work counts 0): the total and the share of each stage
    (``backbone``, ``neck``, ``decoder`` (with the regression branches it calls), ``heads``,
    ``other``: everything outside those modules)."""
    from torch.utils.flop_counter import FlopCounterMode

    with _frozen(model), FlopCounterMode(display=False, custom_mapping=_EXTRA_FLOPS) as fc:
        fn()
    total = int(fc.get_total_flops())
    counts = {k: int(sum(v.values())) for k, v in fc.get_flop_counts().items() if "." not in k}
    # (a module's FLOPs count for every module active around it: the regression branches the
    # decoder calls are inside its count already)
    names = {"neck": [type(model.neck).__name__], "decoder": [type(model.decoder).__name__],
             "heads": [type(model.gauss_heads[0]).__name__]}
    if getattr(model, "backbone", None) is not None:
        names["backbone"] = [type(model.backbone).__name__]
    stages = {k: sum(counts.get(n, 0) for n in v) for k, v in names.items()}
    stages["other"] = max(0, total - sum(stages.values()))
    return total, stages
