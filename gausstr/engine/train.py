"""Self-supervised training: one CPU, one GPU or ``torchrun`` with DDP.

Reproducibility contract: every random draw of step ``s`` is a fixed function of
``(cfg.seed, epoch, position of the frame in the epoch)``. The epoch's frame order is a
permutation seeded by ``(seed, epoch)``; each frame's loading (random crop, ...) is seeded by its
position, and so is the forward pass that consumes it (random reference points, dropout). A run
resumed from any checkpoint therefore takes exactly the steps the uninterrupted run took, and a
global batch gives the same result whether one process or K processes split it (with
``train.forward_batch = 1``: the loss is per frame, averaged over the global batch).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from .. import distributed as D
from ..config import Config, config_from_dict, config_to_dict, save_config
from ..errors import GausstrError
from ..seeding import derive_seed, rng_state, seed_everything, set_rng_state
from .common import (
    SeededDataset,
    check_index,
    data_api,
    find_prototypes,
    list_items,
    model_config_diff,
    open_dataset,
    resolve_device,
)
from .train_state import (
    checkpoint_path,
    list_checkpoints,
    newest_valid_checkpoint,
    save_train_state,
)

__all__ = ["train", "cli_train", "lr_factor", "EpochSampler", "final_checkpoint_path"]

FINAL_NAME = "model.pt"


def final_checkpoint_path(run_dir: str | os.PathLike) -> Path:
    """Where :func:`train` writes the model-only checkpoint for evaluation."""
    return Path(run_dir) / FINAL_NAME


def lr_factor(step: int, tcfg, steps_per_epoch: int) -> float:
    """Multiplier of ``train.lr`` for optimizer step ``step`` (0-based): linear warm-up from
    ``warmup_ratio`` to 1 over ``warmup_iters`` steps, times 0.1 per epoch milestone in
    ``lr_steps`` already reached (epoch = step // steps_per_epoch)."""
    f = 1.0
    if tcfg.warmup_iters > 0 and step < tcfg.warmup_iters:
        f = tcfg.warmup_ratio + (1.0 - tcfg.warmup_ratio) * step / tcfg.warmup_iters
    epoch = step // max(1, steps_per_epoch)
    return f * 0.1 ** sum(1 for m in tcfg.lr_steps if epoch >= int(m))


class EpochSampler:
    """Batch sampler of one rank for optimizer steps ``[start, stop)`` of ``epoch``.

    The epoch's order is ``randperm(n)`` seeded by ``(seed, epoch)``; step ``s`` uses the
    positions ``[s * G, (s + 1) * G)`` (``G = world * batch_size * accumulate``; the incomplete
    tail is dropped), of which rank ``r`` takes its contiguous share. Yields lists of
    ``(dataset index, load seed)`` keys for :class:`SeededDataset`, ``batch_size`` per list.
    """

    def __init__(self, n: int, epoch: int, seed: int, rank: int, world: int, batch_size: int,
                 accumulate: int, start: int, stop: int):
        self.n, self.epoch, self.seed = n, epoch, seed
        self.rank, self.world, self.bs, self.acc = rank, world, batch_size, accumulate
        self.start, self.stop = start, stop

    def positions(self, step: int, a: int) -> list[int]:
        per_rank = self.bs * self.acc
        base = step * self.world * per_rank + self.rank * per_rank + a * self.bs
        return list(range(base, base + self.bs))

    def __len__(self) -> int:
        return (self.stop - self.start) * self.acc

    def __iter__(self):
        g = torch.Generator().manual_seed(derive_seed(self.seed, 1, self.epoch))
        perm = torch.randperm(self.n, generator=g).tolist()
        for s in range(self.start, self.stop):
            for a in range(self.acc):
                yield [(perm[p], derive_seed(self.seed, 2, self.epoch, p))
                       for p in self.positions(s, a)]


class _JsonlLog:
    def __init__(self, path: Path, keep_upto: int | None):
        self.path = path
        if keep_upto is None:
            lines = []
        else:  # resumed: keep whole records up to the resumed step, drop the rest
            lines = []
            if path.exists():
                for line in path.read_text().splitlines():
                    try:
                        rec = json.loads(line)
                    except json.JSONDecodeError:
                        continue
                    if isinstance(rec, dict) and rec.get("step", 0) <= keep_upto:
                        lines.append(line)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        tmp.write_text("".join(line + "\n" for line in lines))
        os.replace(tmp, path)
        self.f = open(path, "a")

    def write(self, rec: dict) -> None:
        self.f.write(json.dumps(rec) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def _tensorboard(run_dir: Path, start_step: int):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard not installed
        return None
    try:
        return SummaryWriter(str(run_dir / "tb"), purge_step=start_step or None)
    except Exception as e:  # pragma: no cover
        warnings.warn(f"TensorBoard disabled: {e}", stacklevel=2)
        return None


def _amp_dtype(device: torch.device, enabled: bool):
    if not enabled or device.type != "cuda":
        return None
    return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16


def _build_dataset(cfg: Config):
    check_index(cfg)
    return open_dataset(cfg, cfg.data.train_split, train=True), data_api()[1]


def _collate_to(collate_fn, items, device):
    b = collate_fn(items)
    return b.to(device) if hasattr(b, "to") else b


def _check_resume_compat(cfg: Config, state: dict, path: Path, global_batch: int) -> None:
    try:
        saved = config_from_dict(state["config"])
    except GausstrError as e:
        raise GausstrError(f"checkpoint {path} holds an unreadable config ({e})") from None
    diff = model_config_diff(saved, cfg)
    if diff:
        raise GausstrError(f"cannot resume: {path} was trained with config '{saved.name}', "
                           f"whose model differs from '{cfg.name}' ({'; '.join(diff[:3])}); "
                           "resume with the same config or choose a new --out")
    if int(state.get("global_batch", global_batch)) != global_batch:
        raise GausstrError(f"cannot resume: {path} used a global batch of "
                           f"{state['global_batch']} frames, this launch has {global_batch} "
                           "(processes x data.batch_size x train.accumulate); keep it equal")


def train(cfg: Config, out_dir: str | os.PathLike | None = None, resume: bool = False,
          device: str | None = None, *, model: torch.nn.Module | None = None, dataset=None,
          collate_fn=None, progress: bool = True, final_checkpoint: bool = True) -> Path:
    """Train ``cfg`` into the run directory ``out_dir`` (default ``runs/<cfg.name>``).

    Writes ``config.yaml``, ``log.jsonl`` (one JSON record per logged step: step, epoch, lr,
    losses, grad norm, it/s), ``tb/`` (TensorBoard, when installed), ``checkpoints/step_N.pt``
    (full training state, atomically, every ``train.checkpoint_interval`` steps and at each
    epoch end) and finally ``model.pt`` (model-only, ``gausstr.model.checkpoint`` format, with
    the text prototypes). ``resume=True`` continues from the newest readable checkpoint.
    Under ``torchrun`` each process trains its share with DDP; rank 0 writes the files.

    ``model`` / ``dataset`` / ``collate_fn`` replace ``build_model(cfg)`` /
    ``OccDataset(cfg, train_split)`` / ``gausstr.data.collate`` (tests, custom data).
    Returns the path of the final model checkpoint (``final_checkpoint=False``: no ``model.pt``
    is written and the last training checkpoint's path is returned).
    """
    out = Path(out_dir) if out_dir is not None else Path("runs") / cfg.name
    dev = resolve_device(device, cfg)
    was_init = torch.distributed.is_available() and torch.distributed.is_initialized()
    dist_info = D.setup(dev)
    try:
        return _train(cfg, out, resume, dev, dist_info, model, dataset, collate_fn, progress,
                      final_checkpoint)
    finally:
        if not was_init:
            D.cleanup()


def _train(cfg, out, resume, dev, di, model, dataset, collate_fn, progress, final_ckpt) -> Path:
    tc = cfg.train
    if tc.accumulate < 1 or cfg.data.batch_size < 1 or tc.forward_batch < 0:
        raise GausstrError("train.accumulate and data.batch_size must be >= 1 and "
                           "train.forward_batch >= 0")
    if dataset is None:
        dataset, default_collate = _build_dataset(cfg)
        collate_fn = collate_fn or default_collate
    if collate_fn is None:
        collate_fn = data_api()[1]
    n = len(dataset)
    per_rank = cfg.data.batch_size * tc.accumulate
    global_batch = di.world_size * per_rank
    spe = n // global_batch
    if spe == 0:
        raise GausstrError(f"the training split has {n} frames, fewer than one global batch of "
                           f"{global_batch} (processes x data.batch_size x train.accumulate); "
                           "use more data or a smaller batch")
    total = tc.epochs * spe
    if tc.max_iters > 0:
        total = min(total, tc.max_iters)

    # ---- run directory: refuse to mix runs, pick the resume point
    existing = list_checkpoints(out)
    state = ckpt_path = None
    if resume:
        found = newest_valid_checkpoint(out)
        if found is not None:
            ckpt_path, state = found
            _check_resume_compat(cfg, state, ckpt_path, global_batch)
        elif di.is_main and existing:
            print(f"gausstr train: no readable checkpoint in {out}; starting from scratch",
                  file=sys.stderr)
    elif existing or final_checkpoint_path(out).exists():
        raise GausstrError(f"run directory {out} already holds a run; pass --resume to continue "
                           "it or choose another --out")
    start = int(state["step"]) if state is not None else 0
    if state is not None and int(state.get("steps_per_epoch", spe)) != spe:
        raise GausstrError(f"cannot resume: {ckpt_path} had {state['steps_per_epoch']} steps per "
                           f"epoch, the data now gives {spe}; use the same dataset and batch")

    # ---- model, optimizer, schedule
    seed_everything(cfg.seed)
    if model is None:
        from ..model import build_model

        model = build_model(cfg)
    model.to(dev)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=tc.lr, weight_decay=tc.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, tc, spe))
    amp_dtype = _amp_dtype(dev, tc.amp)
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    if state is not None:
        _load_trainable(model, state["model"], ckpt_path)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        if "scaler" in state and state["scaler"]:
            scaler.load_state_dict(state["scaler"])
        if "rng" in state:
            set_rng_state(state["rng"])
    net = model
    if di.distributed:
        from torch.nn.parallel import DistributedDataParallel as DDP

        net = DDP(model, device_ids=[dev.index] if dev.type == "cuda" else None)

    # ---- outputs (rank 0)
    log = tb = None
    if di.is_main:
        out.mkdir(parents=True, exist_ok=True)
        save_config(cfg, out / "config.yaml")
        log = _JsonlLog(out / "log.jsonl", keep_upto=start if state is not None else None)
        tb = _tensorboard(out, start)
        if state is not None:
            print(f"gausstr train: resuming {ckpt_path} at step {start}/{total}",
                  file=sys.stderr)
    from tqdm import tqdm

    bar = tqdm(total=total, initial=start, desc=f"train {cfg.name}", unit="it",
               disable=not (progress and di.is_main), dynamic_ncols=True, file=sys.stderr)
    fb = tc.forward_batch or cfg.data.batch_size

    def save_state(step: int) -> None:
        if di.is_main:
            save_train_state(out, {
                "model": _trainable_state(model), "optimizer": opt.state_dict(),
                "scheduler": sched.state_dict(), "scaler": scaler.state_dict(),
                "step": step, "epoch": step // spe, "step_in_epoch": step % spe,
                "steps_per_epoch": spe, "global_batch": global_batch,
                "world_size": di.world_size, "rng": rng_state(), "config": config_to_dict(cfg),
            }, keep=tc.keep_checkpoints)
        D.barrier()

    model.train()
    step = start
    t_log = time.perf_counter()
    n_since = 0
    try:
        while step < total:
            epoch, k = divmod(step, spe)
            stop = min(spe, k + (total - step))
            sampler = EpochSampler(n, epoch, cfg.seed, di.rank, di.world_size,
                                   cfg.data.batch_size, tc.accumulate, k, stop)
            loader = DataLoader(SeededDataset(dataset), batch_sampler=sampler,
                                collate_fn=list_items, num_workers=cfg.data.num_workers)
            it = iter(loader)
            for s in range(k, stop):
                opt.zero_grad(set_to_none=True)
                sums: dict[str, float] = {}
                chunks = []
                for a in range(tc.accumulate):
                    items = next(it)
                    pos = sampler.positions(s, a)
                    chunks += [(items[c:c + fb], pos[c]) for c in range(0, len(items), fb)]
                for ci, (sub, p0) in enumerate(chunks):
                    b = _collate_to(collate_fn, sub, dev)
                    seed_everything(derive_seed(cfg.seed, 3, epoch, p0))
                    last = ci == len(chunks) - 1
                    sync = net.no_sync() if (di.distributed and not last) \
                        else contextlib.nullcontext()
                    with sync:
                        amp = torch.autocast(dev.type, dtype=amp_dtype) if amp_dtype \
                            else contextlib.nullcontext()
                        with amp:
                            losses = net(b)
                            loss = sum(losses.values())
                        w = len(sub) / per_rank
                        scaler.scale(loss.float() * w).backward()
                    for name, v in losses.items():
                        sums[name] = sums.get(name, 0.0) + float(v.detach()) * w
                scaler.unscale_(opt)
                gnorm = torch.nn.utils.clip_grad_norm_(
                    params, tc.grad_clip if tc.grad_clip > 0 else float("inf"))
                lr = opt.param_groups[0]["lr"]
                scaler.step(opt)
                scaler.update()
                sched.step()
                step += 1
                n_since += 1
                total_loss = sum(sums.values())
                if not math.isfinite(total_loss) and amp_dtype != torch.float16:
                    raise GausstrError(f"training diverged: the loss is {total_loss} at step "
                                       f"{step}; lower train.lr or check the data")
                bar.update(1)
                bar.set_postfix(loss=f"{total_loss:.4f}", lr=f"{lr:.2e}")
                if step % max(1, tc.log_interval) == 0 or step == total or step == start + 1:
                    names = sorted(sums)
                    vec = D.all_reduce_mean(torch.tensor([sums[x] for x in names],
                                                         dtype=torch.float64))
                    now = time.perf_counter()
                    rec = {"step": step, "epoch": epoch, "lr": lr,
                           "loss": float(vec.sum()),
                           **{x: float(v) for x, v in zip(names, vec)},
                           "grad_norm": float(gnorm), "it_s": n_since / max(now - t_log, 1e-9),
                           "time": time.time()}
                    t_log, n_since = now, 0
                    if log is not None:
                        log.write(rec)
                    if tb is not None:
                        for key, v in rec.items():
                            if key not in ("step", "time", "epoch"):
                                tb.add_scalar(f"train/{key}", v, step)
                if step % max(1, tc.checkpoint_interval) == 0 or s + 1 == spe or step == total:
                    save_state(step)
            del it, loader
    finally:
        bar.close()
        if log is not None:
            log.close()
        if tb is not None:
            tb.close()

    if not final_ckpt:
        return checkpoint_path(out, step)
    final = final_checkpoint_path(out)
    if di.is_main:
        _save_final(final, model, cfg, step)
    D.barrier()
    return final


def _frozen_prefixes(model) -> tuple[str, ...]:
    """Top-level submodules whose parameters are all frozen (the DINOv2 backbone): training
    states leave them out (they are rebuilt from ``model.vit.checkpoint``)."""
    out = []
    for name, child in model.named_children():
        ps = list(child.parameters())
        if ps and not any(p.requires_grad for p in ps):
            out.append(name + ".")
    return tuple(out)


def _trainable_state(model) -> dict:
    frozen = _frozen_prefixes(model)
    return {k: v for k, v in model.state_dict().items() if not (frozen and k.startswith(frozen))}


def _load_trainable(model, sd: dict, path) -> None:
    missing, unexpected = model.load_state_dict(sd, strict=False)
    frozen = _frozen_prefixes(model)
    bad = [k for k in missing if not (frozen and k.startswith(frozen))]
    if bad or unexpected:
        key = (bad or unexpected)[0]
        raise GausstrError(f"cannot resume from {path}: its weights do not fit this model "
                           f"('{key}' {'missing' if bad else 'unexpected'}); another config?")


def _save_final(path: Path, model, cfg: Config, step: int) -> None:
    """The model-only checkpoint (``gausstr.model.checkpoint`` format), written atomically."""
    from ..model.checkpoint import save_checkpoint

    protos, prompts, src = find_prototypes(cfg)
    if protos is None:
        warnings.warn("no text prototypes found (vocab.prototypes empty and no prototypes.pt in "
                      "the index); the checkpoint is saved without them", stacklevel=2)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    try:
        save_checkpoint(tmp, model, cfg, prototypes=protos, prompts=prompts,
                        extra={"step": step, "prototypes_from": str(src) if src else ""})
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def cli_train(args) -> int:
    """``gausstr train --config C [--set k=v] [--out RUN_DIR] [--resume] [--device D]``."""
    path = train(args.cfg, out_dir=args.out, resume=args.resume, device=args.device)
    if D.info().is_main:
        print(f"gausstr train: final checkpoint {path}")
        print(f"  next: gausstr eval --checkpoint {path}")
    return 0
