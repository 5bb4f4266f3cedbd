"""What a training run reports: the progress bar (plain lines when stderr is not a terminal),
warnings on the console, and on rank 0 ``config.yaml``, ``log.jsonl`` (one JSON record per
logged step) and TensorBoard (when installed)."""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

import torch

from .. import distributed as D
from ..atomic import atomic_write_text
from ..config import Config, save_config

__all__ = ["RunLog"]


class RunLog:
    """What a run reports: the progress bar, and on rank 0 ``config.yaml``, ``log.jsonl`` and
    TensorBoard (when installed). Resumed (``resumed_from`` a state), the log keeps its records
    up to ``start``."""

    def __init__(self, run_dir: Path, cfg: Config, start: int, total: int,
                 resumed_from: Path | None, is_main: bool, progress: bool):
        self.jsonl = self.tb = None
        if is_main:
            run_dir.mkdir(parents=True, exist_ok=True)
            save_config(cfg, run_dir / "config.yaml")
            self.jsonl = _JsonlLog(run_dir / "log.jsonl",
                                   keep_upto=start if resumed_from is not None else None)
            self.tb = _tensorboard(run_dir, start)
            if resumed_from is not None:
                print(f"gausstr train: resuming {resumed_from} at step {start}/{total}",
                      file=sys.stderr)
        from tqdm import tqdm

        # not a terminal (a log file, a pipe): plain lines at every logged step, no tqdm bar
        self.plain = bool(progress and is_main and not sys.stderr.isatty())
        self.bar = tqdm(total=total, initial=start, desc=f"train {cfg.name}", unit="it",
                        disable=not (progress and is_main) or self.plain, dynamic_ncols=True,
                        file=sys.stderr)
        self.t_last, self.steps_since = time.perf_counter(), 0
        self.name, self.total, self.start, self.t0 = cfg.name, total, start, self.t_last

    def note(self, message: str, record: dict) -> None:
        """A fact of the run's set-up: on the console, and as a ``log.jsonl`` record
        (``{"step": 0, "note": message, **record}``; a resumed run writes it again)."""
        if self.jsonl is None:
            return
        from tqdm import tqdm

        tqdm.write(f"gausstr train: {message}", file=sys.stderr)
        self.jsonl.write({"step": 0, "note": message, **record})

    def warn(self, message: str) -> None:
        """A warning of the run on the console (rank 0's stderr, above the progress bar)."""
        if self.jsonl is None:
            return
        from tqdm import tqdm

        tqdm.write(f"gausstr train: warning: {message}", file=sys.stderr)

    def step(self, step: int, epoch: int, losses: dict[str, float], grad_norm: float, lr: float,
             record: bool, extra: dict | None = None) -> None:
        """After optimizer step ``step`` (``losses`` of this process). With ``record`` (on all
        ranks at once: the losses are averaged over them) one record goes to the logs, with
        the ``extra`` keys (e.g. ``skipped``, ``warning``)."""
        self.steps_since += 1
        self.bar.update(1)
        self.bar.set_postfix(loss=f"{sum(losses.values()):.4f}", lr=f"{lr:.2e}")
        if not record:
            return
        names = sorted(losses)
        mean = D.all_reduce_mean(torch.tensor([losses[x] for x in names], dtype=torch.float64))
        now = time.perf_counter()
        rec = {"step": step, "epoch": epoch, "lr": lr, "loss": float(mean.sum()),
               **{x: float(v) for x, v in zip(names, mean)}, "grad_norm": grad_norm,
               "it_s": self.steps_since / max(now - self.t_last, 1e-9), "time": time.time(),
               **(extra or {})}
        self.t_last, self.steps_since = now, 0
        if self.plain:
            per = (now - self.t0) / max(step - self.start, 1)
            print(f"train {self.name}: step {step}/{self.total}, loss {rec['loss']:.4f}, "
                  f"lr {lr:.2e}, {per:.2f} s/step, ~{per * (self.total - step):.0f} s left",
                  file=sys.stderr, flush=True)
        if self.jsonl is not None:
            self.jsonl.write(rec)
        if self.tb is not None:
            for key, v in rec.items():
                if key not in ("step", "time", "epoch") and type(v) in (int, float):
                    self.tb.add_scalar(f"train/{key}", v, step)

    def close(self) -> None:
        self.bar.close()
        if self.jsonl is not None:
            self.jsonl.close()
        if self.tb is not None:
            self.tb.close()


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
        atomic_write_text(path, "".join(line + "\n" for line in lines))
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
