"""What a config will allocate, checked before a run starts.

:func:`estimate` lists the largest tensors a job (``"train"``, ``"eval"``, ``"predict"``,
``"query"``, ``"viz"``, ``"demo"``) of a config will hold, from the config alone: the voxel grid
``X * Y * Z * (prompts + 1)`` of the occupancy decision, the ``inference.draws * views *
model.num_queries`` Gaussians and their prompt probabilities, the decoder's activations, the
full-resolution renders and the lifted 3D loss of training, the input images and feature maps.
Each :class:`Estimate` names the keys that size it. Estimates are rough lower bounds of the
peak (float32, a factor of 2-3 for autograd and copies), made to catch a value that cannot
run (``model.num_queries=1000000``, ``vocab.voxel_size=0.001``, 20,000 prompts), not to
predict a run's memory to the megabyte.

* :func:`check_memory` (the CLI, before a job starts): every estimate against the memory of the
  device the job runs on (:func:`available_memory`: ``torch.cuda.mem_get_info`` on CUDA,
  ``MemAvailable`` and the cgroup limit on the CPU); raises :class:`GausstrError` naming the
  tensor, its size in GiB and the key to lower. ``GAUSSTR_MEMORY_CHECK=0`` skips it.
* :func:`check_bytes`: the same test for any other allocation (``gausstr synth``'s images).
* :func:`config_overflow` (:func:`gausstr.config_ranges.validate_config`, every config that
  loads): a tensor of more elements than torch indexes (``2**63 - 1``) is refused whatever the
  machine; this check reads no machine state.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from .errors import ConfigError, GausstrError
from .quoting import short

__all__ = ["Estimate", "estimate", "check_memory", "check_bytes", "available_memory",
           "config_overflow", "JOBS", "VIEWS", "INT_MAX"]

INT_MAX = 2**63 - 1  # torch's int64: the largest count a tensor dimension / index / seed holds
GIB = 2**30
VIEWS = 6  # cameras per frame (nuScenes, the synthetic rig) when the caller does not know
JOBS = ("train", "eval", "predict", "query", "viz", "demo")
_F32 = 4
_GAUSSIAN_FLOATS = 23  # mean 3 + quaternion 4 + scale 3 + covariance 9 + opacity 1 + 3 spare
_OCC3D_VOXELS = 200 * 200 * 16
_DEFAULT_PROMPTS = 21
_PIXELS = 504 * 896  # the paper's network input
_QUERIES = 300  # the paper's queries per view


@dataclass(frozen=True)
class Estimate:
    """One large allocation: ``what`` it is (with its shape), ``nbytes`` (the peak, roughly),
    ``elements`` (of its largest single tensor) and ``fixes`` (``"lower model.num_queries
    (300)"``, the most responsible key first)."""

    what: str
    nbytes: int
    elements: int
    fixes: tuple[str, ...]


def _big(n: int) -> str:
    """``n`` in 3 significant digits (``2**k`` past what a float holds)."""
    return f"{n:.3g}" if n < 2**1000 else f"about 2**{n.bit_length()}"


def _gib(n: int) -> str:
    return f"{n / GIB:,.1f}" if n < 2**1000 else _big(n // GIB)


def _grid(cfg) -> tuple[int, int, int]:
    vr, s = cfg.vocab.vol_range, cfg.vocab.voxel_size
    return tuple(max(1, round((vr[a + 3] - vr[a]) / s)) for a in range(3))


def _prompts(cfg, read_files: bool) -> int:
    """Prompts of ``vocab.groups`` (the inline ones; a YAML path's file counted only when
    ``read_files`` and it reads; else the default 21)."""
    groups = cfg.vocab.groups
    if not groups:
        return _DEFAULT_PROMPTS
    from .prompt_groups import Vocabulary, _config_items, prompt_count

    n = prompt_count(groups)
    if n is None and read_files:
        path = _config_items(groups)
        if isinstance(path, str) and Path(path).is_file():
            try:
                n = len(Vocabulary.from_yaml(path).prompts)
            except GausstrError:
                n = None  # the run names the file's problem when it reads it
    return n if n else _DEFAULT_PROMPTS


def _lower(key: str, value) -> str:
    return f"lower {key} ({short(value, 40)})"


def _ranked(*fixes: tuple[float, str]) -> tuple[str, ...]:
    """The fixes, the one whose factor is furthest above its usual value (``ratio``) first."""
    return tuple(f for _, f in sorted(fixes, key=lambda rf: -rf[0]))


def _grid_fixes(cfg, channels: int, channel_fix: str, channels_default: int) -> tuple:
    """The fixes of a ``grid x channels`` tensor, the factor furthest above its usual size
    first."""
    X, Y, Z = _grid(cfg)
    grid_fix = (f"raise vocab.voxel_size ({short(cfg.vocab.voxel_size, 40)}) or shrink "
                f"vocab.vol_range")
    if channels / max(1, channels_default) > X * Y * Z / _OCC3D_VOXELS:
        return channel_fix, grid_fix
    return grid_fix, channel_fix


def _inputs(cfg, B: int, V: int) -> Estimate:
    H, W = cfg.data.image_size
    m = cfg.model
    h, w = H // m.patch_size, W // m.patch_size
    n = B * V * (4 * H * W + m.feature_dim * h * w)  # RGB + depth + the VFM feature map
    return Estimate(f"the input images, depth and feature maps ({B} x {V} views of {H} x {W} "
                    "pixels)", n * _F32 * 2, B * V * max(3 * H * W, m.feature_dim * h * w),
                    _ranked((H * W / _PIXELS, f"lower data.image_size ({H} x {W})"),
                            (B, _lower("data.batch_size", B))))


def _decoder(cfg, B: int, V: int, train: bool) -> list[Estimate]:
    m = cfg.model
    N = B * V * m.num_queries
    per = m.ffn_dim + 8 * m.embed_dim + m.num_levels * m.num_points * m.neck_channels
    layers = m.num_layers if train else 1
    factor = 2 if train else 1
    q_fix = _lower("model.num_queries", m.num_queries)
    out = [Estimate(f"the decoder's activations ({B * V} views x {m.num_queries} queries x "
                    f"{per} floats x {layers} layer(s))", N * per * layers * factor * _F32,
                    N * max(m.ffn_dim, m.num_levels * m.num_points * m.neck_channels),
                    (q_fix, _lower("model.ffn_dim", m.ffn_dim),
                     _lower("model.num_layers", m.num_layers)))]
    if train:
        out.append(Estimate(f"the query embeddings and their optimizer state ({m.num_queries} "
                            f"x {m.embed_dim})", m.num_queries * m.embed_dim * 4 * _F32,
                            m.num_queries * m.embed_dim, (q_fix,)))
        out.append(Estimate(f"the Gaussians of {layers} layer(s) ({_big(N)} x "
                            f"{m.feature_dim + 23} floats)", N * (m.feature_dim + _GAUSSIAN_FLOATS) * layers * 2 * _F32,
                            N * m.feature_dim, (q_fix,)))
    return out


def _training(cfg, B: int, V: int) -> list[Estimate]:
    m, ext = cfg.model, cfg.train.extensions
    H, W = cfg.data.image_size
    q = m.pca_dim if m.pca_dim > 0 else m.feature_dim
    out = [Estimate(f"one layer's rendered features ({B} x {V} views x {q} channels x {H} x "
                    f"{W} pixels)", B * V * q * H * W * 3 * _F32, B * V * q * H * W,
                    _ranked((H * W / _PIXELS, f"lower data.image_size ({H} x {W})"),
                            (q / 128, _lower("model.pca_dim", m.pca_dim)),
                            (B, _lower("data.batch_size", B))))]
    if ext.lifted_loss_weight > 0:
        X, Y, Z = _grid(cfg)
        ch = q + 1  # the voxelised density and (projected) features, and their gradient
        out.append(Estimate(f"the lifted 3D loss's voxel grid ({B} x {X} x {Y} x {Z} x {ch} "
                            "channels)", B * X * Y * Z * ch * 2 * _F32, B * X * Y * Z * ch,
                            _grid_fixes(cfg, q, _lower("model.pca_dim", m.pca_dim), 128)
                            + ("set train.extensions.lifted_loss_weight=0",)))
    return out


def _inference(cfg, B: int, V: int, read_files: bool, grid_prompts: int | None
               ) -> list[Estimate]:
    m, inf = cfg.model, cfg.inference
    K = _prompts(cfg, read_files)
    C = K if grid_prompts is None else max(1, int(grid_prompts))  # the grid's prompt channels
    X, Y, Z = _grid(cfg)
    G = B * X * Y * Z
    N = B * inf.draws * V * m.num_queries
    d_fix = _lower("inference.draws", inf.draws)
    q_fix = _lower("model.num_queries", m.num_queries)
    k_fix = f"use fewer prompts in vocab.groups ({K})"
    return [
        Estimate(f"the voxel grid of the prompts ({B} x {X} x {Y} x {Z} x {C + 1} channels)",
                 G * (C + 1) * 2 * _F32, G * (C + 1),
                 _grid_fixes(cfg, C, k_fix if grid_prompts is None else
                             f"query fewer prompts ({C})", _DEFAULT_PROMPTS)),
        Estimate(f"the Gaussians of {inf.draws} draw(s) ({_big(N)} x {m.feature_dim + 23} floats)",
                 N * (m.feature_dim + _GAUSSIAN_FLOATS) * 2 * _F32, N * m.feature_dim,
                 _ranked((inf.draws, d_fix), (m.num_queries / _QUERIES, q_fix))),
        Estimate(f"the prompt probabilities of those Gaussians ({_big(N)} x {K} prompts)",
                 N * K * 2 * _F32, N * K,
                 _ranked((inf.draws, d_fix), (m.num_queries / _QUERIES, q_fix),
                         (K / _DEFAULT_PROMPTS, k_fix))),
    ]


def estimate(cfg, what: str = "train", views: int = VIEWS, read_files: bool = True,
             grid_prompts: int | None = None) -> list[Estimate]:
    """The large allocations of job ``what`` (one of :data:`JOBS`) of ``cfg``, ``views``
    cameras a frame; ``read_files``: count the prompts of a ``vocab.groups`` YAML file;
    ``grid_prompts``: the prompts voxelised when not all of them (``gausstr query``'s)."""
    if what not in JOBS:
        raise GausstrError(f"budget: unknown job '{what}' (one of {', '.join(JOBS)})")
    V = max(1, int(views))
    out: list[Estimate] = []
    cap = cfg.vocab.memory_cap_mb
    out.append(Estimate(f"the voxelizer's working memory (vocab.memory_cap_mb = {cap})",
                        cap * 2**20, cap * 2**20 // _F32, (_lower("vocab.memory_cap_mb", cap),)))
    if what in ("train", "demo"):
        fb = cfg.train.forward_batch
        B = min(fb, cfg.data.batch_size) if fb > 0 else cfg.data.batch_size
        out += [_inputs(cfg, cfg.data.batch_size, V)] + _decoder(cfg, B, V, True)
        out += _training(cfg, B, V)
    if what != "train":
        B = cfg.eval.batch_size if what in ("eval", "predict", "demo") else 1
        out += [_inputs(cfg, B, V)] + _decoder(cfg, B, V, False)
        out += _inference(cfg, B, V, read_files, grid_prompts)
    return out


def config_overflow(cfg) -> None:
    """Refuse a config whose tensors torch cannot index (more than ``2**63 - 1`` elements),
    whatever the machine: :class:`ConfigError` naming the tensor and the key to lower. Pure
    arithmetic on the config (no file, no machine state); :func:`gausstr.config_ranges.
    validate_config` runs it on every config that loads."""
    for est in estimate(cfg, "demo", read_files=False):
        if est.elements > INT_MAX:
            raise ConfigError(f"config: {est.what} would have {_big(est.elements)} elements, more "
                              f"than a torch tensor holds (2**63 - 1); {est.fixes[0]}")


# ------------------------------------------------------------------------------ the machine


def _cpu_available() -> int:
    avail = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
                break
    except (OSError, ValueError, IndexError):
        avail = None
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            try:
                avail = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            except (ValueError, OSError, AttributeError):
                return 2**62  # unknown: nothing refused
    try:  # a container's own limit (cgroup v2), below the machine's
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit != "max":
            used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
            avail = min(avail, max(0, int(limit) - used))
    except (OSError, ValueError):
        pass
    return avail


def _device_name(device) -> str:
    d = "auto" if device is None else str(device)
    if d == "auto":
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"
    return d


def available_memory(device=None) -> tuple[int, str]:
    """``(bytes free, name)`` of the memory a job on ``device`` allocates from: the GPU's free
    memory for ``cuda`` / ``cuda:N`` (``torch.cuda.mem_get_info``), else the host's available
    memory (``MemAvailable``, within the cgroup limit). ``None`` / ``"auto"``: CUDA when
    available."""
    d = _device_name(device)
    if d.startswith("cuda"):
        import torch

        if torch.cuda.is_available():
            index = int(d.split(":")[1]) if ":" in d else torch.cuda.current_device()
            try:
                free, _ = torch.cuda.mem_get_info(index)
                return int(free), f"GPU {d if ':' in d else f'cuda:{index}'}"
            except (RuntimeError, AssertionError, ValueError):
                pass  # the device's own error comes when the job uses it
    return _cpu_available(), "the host"


def _disabled() -> bool:
    return os.environ.get("GAUSSTR_MEMORY_CHECK", "1").strip().lower() in ("0", "off", "no",
                                                                            "false")


def _refusal(job: str, what: str, nbytes: int, avail: int, where: str, fixes) -> GausstrError:
    fix = fixes[0] + (f" (or {'; or '.join(fixes[1:])})" if len(fixes) > 1 else "")
    return GausstrError(f"{job}: {what} needs about {_gib(nbytes)} GiB, more than the "
                        f"{_gib(avail)} GiB available on {where}; {fix} "
                        "(GAUSSTR_MEMORY_CHECK=0 skips this check)")


def check_memory(cfg, what: str, device=None, views: int = VIEWS,
                 available: int | None = None, grid_prompts: int | None = None
                 ) -> list[Estimate]:
    """Refuse job ``what`` of ``cfg`` before it starts when one of its :func:`estimate` s does
    not fit the memory of ``device`` (default ``cfg.device``; ``available``: that many bytes
    instead of asking the machine). Raises :class:`GausstrError` naming the tensor, the GiB it
    needs and the key to lower; returns the estimates otherwise. ``GAUSSTR_MEMORY_CHECK=0`` in
    the environment skips the machine test (the config-side limits of :func:`config_overflow`
    hold regardless). ``views``, ``grid_prompts``: as :func:`estimate`'s."""
    ests = estimate(cfg, what, views, grid_prompts=grid_prompts)
    if _disabled() and available is None:
        return ests
    if available is None:
        avail, where = available_memory(cfg.device if device is None else device)
    else:
        avail, where = int(available), "this machine"
    for est in sorted(ests, key=lambda e: -e.nbytes):
        if est.nbytes > avail:
            raise _refusal(what, est.what, est.nbytes, avail, where, est.fixes)
    return ests


def check_bytes(nbytes: int, what: str, item: str, fix: str, device="cpu",
                available: int | None = None) -> None:
    """Refuse an allocation of ``nbytes`` (``item``, e.g. ``"the 6 camera images of 20000 x
    20000 pixels"``) for job ``what`` when it does not fit the memory of ``device``; ``fix``
    says what to lower (``"lower --image-size"``). :class:`GausstrError` as
    :func:`check_memory`'s."""
    if not math.isfinite(nbytes):
        nbytes = 2**80
    if available is None:
        if _disabled():
            return
        avail, where = available_memory(device)
    else:
        avail, where = int(available), "this machine"
    if nbytes > avail:
        raise _refusal(what, item, int(nbytes), avail, where, (fix,))
