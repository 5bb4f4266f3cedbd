"""Shared machinery of ``gausstr prepare depth|features|masks|text``.

* models: :func:`load_model` takes a torch.hub entry name with ``--hub`` either a GitHub repo
  (``owner/name``, downloaded by torch.hub unless already in its cache) or a local directory
  holding a ``hubconf.py`` (``torch.hub.load(dir, name, source="local")``), or a
  ``module:function`` factory importable from ``PYTHONPATH``. Nothing is vendored.
* work list: :func:`collect_images` lists the camera images of a gausstr sample index
  (:func:`gausstr.data.load_index`), every split unless one is named, deduplicated by file stem
  (outputs are named ``<image stem>.<ext>``, as the dataset looks them up in
  ``data.depth_dir`` / ``data.feature_dir`` / ``data.seg_dir``).
* sharding: ``--shard i/n`` keeps every n-th image from the i-th; under ``torchrun`` the
  ``RANK`` / ``WORLD_SIZE`` environment splits each shard further (shard ``i * W + rank`` of
  ``n * W``), so any mix of machines and processes covers the list exactly once.
* resume: an output that exists and is complete (for ``.npy``: the file size matches its
  header) is skipped; outputs are written to a hidden ``.<name>.tmp<pid>`` file and renamed,
  so a killed run leaves no partial output under the final name, and a rerun removes the
  temporary files killed runs left of its own outputs (those of this shard: another shard
  may be writing its own on another machine) unless their process still runs.
* :func:`run_images`: threaded decoding ahead of the model, batching, a tqdm bar with images/s,
  decode failures named, skipped and listed in the summary, CUDA out-of-memory turned into a
  message naming a smaller ``--batch-size``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from ..arguments import positive_int
from ..atomic import atomic_write, remove_stale_temp_files
from ..errors import GausstrError

__all__ = ["ImageItem", "collect_images", "parse_shard", "effective_shard", "shard_items",
           "load_model", "npy_complete", "save_npy", "save_png", "output_complete",
           "run_images", "RunSummary", "add_common_args", "pick_device", "autocast"]


@dataclass
class ImageItem:
    """One camera image of the index: absolute ``path``, output ``stem``, ``cam2img [3, 3]``
    (pixels of the image as written), camera ``name``, sample ``token``."""

    path: Path
    stem: str
    cam2img: np.ndarray
    name: str = ""
    token: str = ""
    orig_size: tuple | None = None  # (H0, W0), set when decoded


def collect_images(index_dir, split: str | None = None, dataroot: str | None = None
                   ) -> list[ImageItem]:
    """Camera images of ``split`` (None: every split) of the index in ``index_dir``, in index
    order, one per image stem. Relative image paths resolve against ``dataroot`` (default:
    the index's own dataroot, ``sample["root"]``). Raises GausstrError for a missing index or two images sharing a stem."""
    from ..data import load_index, read_index_meta, resolve

    index_dir = Path(index_dir)
    splits = [split] if split else read_index_meta(index_dir)["split_names"]
    if not splits:
        raise GausstrError(f"sample index {index_dir} has no splits")
    items: list[ImageItem] = []
    seen: dict[str, Path] = {}
    for sp in splits:
        for s in load_index(index_dir, sp):
            root = Path(dataroot) if dataroot else Path(s.get("root") or index_dir)
            for c in s["cams"]:
                p = resolve(root, c["image_path"])
                stem = Path(c["image_path"]).stem
                if stem in seen:
                    if seen[stem] != p:
                        raise GausstrError(f"two images share the file stem '{stem}' ({seen[stem]}"
                                           f" and {p}); outputs are named by stem")
                    continue
                seen[stem] = p
                items.append(ImageItem(p, stem, np.asarray(c["cam2img"], dtype=np.float64),
                                       c.get("name", ""), s["token"]))
    return items


def parse_shard(text: str | None) -> tuple[int, int]:
    """``"i/n"`` -> ``(i, n)`` with ``0 <= i < n`` (None -> ``(0, 1)``)."""
    if not text:
        return 0, 1
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise GausstrError(f"--shard '{text}' must be i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise GausstrError(f"--shard {text}: need 0 <= i < n")
    return i, n


def effective_shard(text: str | None, env=None) -> tuple[int, int]:
    """Combine ``--shard i/n`` with torchrun's ``RANK`` / ``WORLD_SIZE``: ``(i*W + r, n*W)``."""
    env = os.environ if env is None else env
    i, n = parse_shard(text)
    world = int(env.get("WORLD_SIZE", "1") or 1)
    rank = int(env.get("RANK", "0") or 0)
    if world > 1:
        if not 0 <= rank < world:
            raise GausstrError(f"RANK={rank} outside WORLD_SIZE={world}")
        return i * world + rank, n * world
    return i, n


def shard_items(items: Sequence, shard: tuple[int, int]) -> list:
    """Every ``n``-th item from the ``i``-th: shards are disjoint and cover ``items``."""
    i, n = shard
    return list(items[i::n])


# ---------------------------------------------------------------------------------- models


def load_model(name: str, hub: str | None = None, what: str = "model",
               how_to_get: str = "", **kwargs):
    """Load a model: ``name`` is a torch.hub entry point of ``hub`` (a local directory with a
    ``hubconf.py``, or a GitHub ``owner/repo[:ref]``), or, without ``hub``, a
    ``module:function`` factory. ``kwargs`` go to the entry point / factory.

    Raises GausstrError when the model cannot be found, naming how to get a local copy.
    """
    import torch

    hint = how_to_get or ("clone the model's repository (with its weights) on a machine with "
                          "internet access and pass its directory with --hub DIR")
    if hub is None:
        if ":" not in name:
            raise GausstrError(f"{what} '{name}': give --hub REPO_OR_DIR (a torch.hub repo or a "
                               f"local directory with a hubconf.py) or name a factory as "
                               f"module:function")
        mod_name, func_name = name.split(":", 1)
        try:
            mod = importlib.import_module(mod_name)
        except ImportError as e:
            raise GausstrError(f"{what}: cannot import module '{mod_name}' ({e}); put it on "
                               f"PYTHONPATH") from None
        fn = getattr(mod, func_name, None)
        if fn is None:
            raise GausstrError(f"{what}: module '{mod_name}' has no '{func_name}'")
        return fn(**kwargs)
    hub_path = Path(hub).expanduser()
    if hub_path.is_dir():
        if not (hub_path / "hubconf.py").is_file():
            raise GausstrError(f"{what}: {hub_path} has no hubconf.py (a torch.hub repository "
                               f"checkout is needed); {hint}")
        try:
            return torch.hub.load(str(hub_path), name, source="local", **kwargs)
        except RuntimeError as e:
            if "Cannot find callable" in str(e):
                raise GausstrError(f"{what}: {hub_path}/hubconf.py has no entry '{name}' "
                                   f"(it has: {', '.join(_entries(hub_path)) or 'none'})"
                                   ) from None
            raise
    if hub.startswith((".", "/", "~")) or os.sep in hub.replace("/", "", 1):
        raise GausstrError(f"{what}: --hub {hub} is not a directory; {hint}")
    cached = _hub_cache_dir(hub)
    if cached is not None:  # already in torch.hub's cache: no network needed
        return torch.hub.load(str(cached), name, source="local", **kwargs)
    try:
        return torch.hub.load(hub, name, **kwargs)
    except (OSError, ConnectionError) as e:
        raise GausstrError(f"{what}: cannot fetch '{name}' from the torch.hub repo {hub} "
                           f"({type(e).__name__}: {e}); no internet? {hint}") from None
    except Exception as e:  # urllib / http errors are not all OSError subclasses
        if type(e).__name__ in ("URLError", "HTTPError", "RemoteDisconnected", "gaierror") \
                or "internet" in str(e):
            raise GausstrError(f"{what}: cannot fetch '{name}' from {hub} ({e}); no internet? "
                               f"{hint}") from None
        raise


def _hub_cache_dir(repo: str) -> Path | None:
    """torch.hub's cached checkout of ``owner/name[:ref]`` (``<hub dir>/owner_name_ref``)."""
    import torch

    owner_name, _, ref = repo.partition(":")
    if owner_name.count("/") != 1:
        return None
    base = Path(torch.hub.get_dir())
    for r in ([ref] if ref else ["main", "master"]):
        d = base / f"{owner_name.replace('/', '_')}_{r}"
        if (d / "hubconf.py").is_file():
            return d
    return None


def _entries(hub_dir: Path) -> list[str]:
    import ast

    try:
        tree = ast.parse((hub_dir / "hubconf.py").read_text())
    except (OSError, SyntaxError):
        return []
    return [n.name for n in tree.body if isinstance(n, ast.FunctionDef)
            and not n.name.startswith("_")]


def pick_device(name: str | None, env=None) -> str:
    """``--device`` (default: cuda when available). A bare ``cuda`` under torchrun becomes
    ``cuda:$LOCAL_RANK`` so each process of a machine takes its own GPU."""
    import torch

    env = os.environ if env is None else env
    if name and name.startswith("cuda") and not torch.cuda.is_available():
        raise GausstrError("--device cuda given but CUDA is not available; use --device cpu")
    dev = name or ("cuda" if torch.cuda.is_available() else "cpu")
    if dev == "cuda" and env.get("LOCAL_RANK"):
        dev = f"cuda:{int(env['LOCAL_RANK'])}"
    return dev


def autocast(device: str, fp16: bool):
    """fp16 autocast on CUDA when ``fp16``; a no-op context otherwise."""
    import contextlib

    import torch

    if fp16 and device.startswith("cuda"):
        return torch.autocast("cuda", dtype=torch.float16)
    return contextlib.nullcontext()


# ---------------------------------------------------------------------------------- outputs


def npy_complete(path: Path) -> bool:
    """True when ``path`` is a readable ``.npy`` whose size matches its header (a truncated
    file is not complete)."""
    try:
        with open(path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                    else np.lib.format.read_array_header_2_0)
            shape, _, dtype = read(f)
            offset = f.tell()
        expected = offset + int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
        return path.stat().st_size == expected
    except (OSError, ValueError, EOFError):
        return False


def output_complete(path: Path) -> bool:
    if path.suffix == ".npy":
        return npy_complete(path)
    if path.suffix == ".png":
        try:
            from PIL import Image

            with Image.open(path) as im:
                im.load()
            return True
        except Exception:  # noqa: BLE001 - any unreadable file is redone
            return False
    return path.is_file() and path.stat().st_size > 0


def save_npy(path: Path, arr: np.ndarray) -> None:
    """Write ``arr`` to ``path`` atomically (hidden temporary file, then rename)."""
    with atomic_write(path) as f:
        np.save(f, np.ascontiguousarray(arr))


def save_png(path: Path, arr: np.ndarray) -> None:
    """Write a ``uint8 [H, W]`` map as a greyscale PNG atomically."""
    from PIL import Image

    with atomic_write(path) as f:
        Image.fromarray(np.ascontiguousarray(arr, dtype=np.uint8), mode="L").save(f, format="PNG")


# ---------------------------------------------------------------------------------- the loop


@dataclass
class RunSummary:
    total: int = 0  # images in this shard
    written: int = 0
    skipped: int = 0  # complete outputs already there
    failed: list = field(default_factory=list)  # (path, reason) of undecodable images
    seconds: float = 0.0

    @property
    def images_per_s(self) -> float:
        return self.written / self.seconds if self.seconds > 0 else 0.0


def _decode(item: ImageItem, transform=None):
    from PIL import Image

    try:
        with Image.open(item.path) as im:
            img = np.array(im.convert("RGB"))  # writable (torch.from_numpy)
        item.orig_size = tuple(img.shape[:2])
        return (img if transform is None else transform(img)), None
    except FileNotFoundError:
        return None, "file not found"
    except Exception as e:  # noqa: BLE001 - PIL raises many types for corrupt files
        return None, f"{type(e).__name__}: {e}"


def _is_oom(e: BaseException) -> bool:
    import torch

    oom = getattr(torch, "OutOfMemoryError", None) or getattr(torch.cuda, "OutOfMemoryError", ())
    return (oom and isinstance(e, oom)) or "out of memory" in str(e).lower()


def run_images(items: Sequence[ImageItem], out_dir, ext: str,
               process: Callable[[list[ImageItem], list[np.ndarray]], list[np.ndarray]],
               batch_size: int = 1, desc: str = "prepare", workers: int = 2,
               progress: bool = True, writer: Callable[[Path, np.ndarray], None] | None = None,
               same_size_batches: bool = False,
               transform: Callable[[np.ndarray], np.ndarray] | None = None) -> RunSummary:
    """Run ``process(items, images)`` over ``items`` in batches and write one output each.

    Args:
        items: images (this shard's); out_dir: output directory (created).
        ext: output extension (``".npy"`` / ``".png"``); outputs are ``out_dir/<stem><ext>``.
        process: batch of items and their decoded RGB images (``uint8 [H, W, 3]``, after
            ``transform``) -> one array per item (``item.orig_size`` holds the decoded size).
        batch_size: images per ``process`` call; same_size_batches: flush a batch when the
            image size changes (for models that stack raw images).
        workers: decoding / writing threads; writer: ``(path, array)`` (default
            :func:`save_npy` / :func:`save_png` by ``ext``); transform: applied to each
            decoded image in the decoding threads (e.g. the resize + crop).
    Returns:
        :class:`RunSummary`. Raises GausstrError on CUDA out-of-memory (naming a batch size).
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise GausstrError(f"--out {out_dir} is an existing file; outputs go into a folder "
                           f"(<image stem>{ext} each): choose another --out")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        # what killed runs left of this shard's outputs (a live writer's are left alone)
        remove_stale_temp_files(out_dir, names={f"{it.stem}{ext}" for it in items})
    except OSError as e:
        raise GausstrError(f"cannot write into --out {out_dir}: {e.strerror or e}; choose a "
                           "writable folder") from None
    write_one = writer or (save_png if ext == ".png" else save_npy)

    def writer(path: Path, arr: np.ndarray) -> None:
        try:
            write_one(path, arr)
        except OSError as e:  # disk full, read-only: nothing half-written is left (atomic)
            raise GausstrError(f"cannot write {path.name} into {out_dir}: "
                               f"{e.strerror or type(e).__name__} (errno {e.errno}); the "
                               "outputs written before it are complete: free some space (or "
                               "choose a writable --out) and run again to resume") from None

    summary = RunSummary(total=len(items))
    todo = []
    for it in items:
        if output_complete(out_dir / f"{it.stem}{ext}"):
            summary.skipped += 1
        else:
            todo.append(it)
    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), desc=desc, unit="img", dynamic_ncols=True,
                   file=sys.stderr, disable=None)
    t0 = time.perf_counter()
    pool = ThreadPoolExecutor(max_workers=max(1, workers))
    try:
        loop = _BatchLoop(pool, todo, process, batch_size, transform,
                          lambda item: out_dir / f"{item.stem}{ext}", writer, summary, bar, t0)
        loop.run(same_size_batches)
    finally:
        pool.shutdown(wait=True)
        if bar is not None:
            bar.close()
    summary.seconds = time.perf_counter() - t0
    return summary


class _BatchLoop:
    """The body of :func:`run_images`: decoding ahead in ``pool``, batching, writing behind."""

    def __init__(self, pool: ThreadPoolExecutor, todo: list[ImageItem], process, batch_size: int,
                 transform, out_path: Callable[[ImageItem], Path], writer, summary: RunSummary,
                 bar, t0: float):
        self.pool = pool
        self.process = process  # (items, images) -> one array per item
        self.batch_size = batch_size
        self.transform = transform
        self.out_path = out_path  # item -> its output file
        self.writer = writer  # (path, array) -> None
        self.summary = summary
        self.bar = bar  # tqdm bar or None
        self.t0 = t0  # perf_counter() at the start (s)
        self.ahead = max(2 * batch_size, 4)  # images decoded ahead of the model
        self.queue: deque = deque()  # (item, decode future), in order
        self.todo = iter(todo)
        self.pending_writes: deque = deque()
        self.batch_items: list[ImageItem] = []
        self.batch_imgs: list[np.ndarray] = []

    def run(self, same_size_batches: bool) -> None:
        """Decode, batch, process and write every item; wait for the last writes."""
        self.refill()
        while self.queue:
            item, fut = self.queue.popleft()
            self.refill()
            img, err = fut.result()
            if img is None:
                self.summary.failed.append((str(item.path), err))
                if self.bar is not None:
                    self.bar.write(f"cannot decode {item.path}: {err} (skipped)")
                    self.bar.update(1)
                continue
            if same_size_batches and self.batch_imgs and self.batch_imgs[0].shape != img.shape:
                self.flush()
            self.batch_items.append(item)
            self.batch_imgs.append(img)
            if len(self.batch_items) >= self.batch_size:
                self.flush()
        self.flush()
        while self.pending_writes:
            self.pending_writes.popleft().result()

    def refill(self) -> None:
        """Submit decodes until ``ahead`` items are queued (or none are left)."""
        while len(self.queue) < self.ahead:
            nxt = next(self.todo, None)
            if nxt is None:
                return
            self.queue.append((nxt, self.pool.submit(_decode, nxt, self.transform)))

    def flush(self) -> None:
        """Process the pending batch, submit its writes (at most ``2 * ahead`` in flight) and
        count it."""
        batch_items, batch_imgs = self.batch_items, self.batch_imgs
        if not batch_items:
            return
        try:
            outs = self.process(list(batch_items), list(batch_imgs))
        except Exception as e:  # noqa: BLE001 - re-raised unless out of memory
            if _is_oom(e):
                raise self._oom_error() from None
            raise
        for bi, arr in zip(batch_items, outs):
            self.pending_writes.append(self.pool.submit(self.writer, self.out_path(bi), arr))
        while len(self.pending_writes) > 2 * self.ahead:
            self.pending_writes.popleft().result()
        self.summary.written += len(batch_items)
        if self.bar is not None:
            self.bar.update(len(batch_items))
            el = time.perf_counter() - self.t0
            self.bar.set_postfix_str(f"{self.summary.written / max(el, 1e-9):.1f} images/s")
        batch_items.clear()
        batch_imgs.clear()

    def _oom_error(self) -> GausstrError:
        """The out-of-memory message for the pending batch, naming a smaller batch size."""
        batch_size, img = self.batch_size, self.batch_imgs[0]
        smaller = max(1, batch_size // 2)
        tip = (f"try --batch-size {smaller}" if batch_size > 1 else
               "batch size is already 1: use a smaller model, --fp16, or a GPU "
               "with more memory")
        return GausstrError(f"out of GPU memory at --batch-size {batch_size} "
                            f"({len(self.batch_items)} images of "
                            f"{img.shape[1]}x{img.shape[0]}); {tip}")


def report(summary: RunSummary, what: str, out_dir, shard: tuple[int, int]) -> int:
    """Print the end summary (stderr); return the exit code (1 when images failed)."""
    sh = f" (shard {shard[0]}/{shard[1]})" if shard[1] > 1 else ""
    print(f"prepare {what}{sh}: {summary.written} written, {summary.skipped} already complete, "
          f"{len(summary.failed)} failed, of {summary.total} images in {summary.seconds:.1f} s "
          f"({summary.images_per_s:.2f} images/s) -> {out_dir}", file=sys.stderr)
    if summary.failed:
        print(f"{len(summary.failed)} image(s) could not be decoded and have no output:",
              file=sys.stderr)
        for path, why in summary.failed:
            print(f"  {path}: {why}", file=sys.stderr)
        return 1
    return 0


def add_common_args(p: argparse.ArgumentParser, batch_size: int = 4) -> None:
    """``--index --split --dataroot --out --shard --batch-size --device --fp32 --workers
    --no-progress``."""
    p.add_argument("--index", required=True, help="gausstr sample index directory")
    p.add_argument("--split", default=None, help="one split of the index (default: all)")
    p.add_argument("--dataroot", default=None,
                   help="base of the index's relative image paths (default: the index's "
                        "dataroot)")
    p.add_argument("--out", required=True, help="output directory (one file per image stem)")
    p.add_argument("--shard", default=None, help="i/n: process every n-th image from the i-th")
    p.add_argument("--batch-size", type=positive_int, default=batch_size,
                   help=f"images per forward pass (default {batch_size})")
    p.add_argument("--device", default=None, help="cuda | cpu (default: cuda when available)")
    p.add_argument("--fp32", action="store_true", help="no fp16 autocast on CUDA")
    p.add_argument("--workers", type=positive_int, default=2, help="decode / write threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def prepare_items(args) -> tuple[list[ImageItem], tuple[int, int]]:
    if args.batch_size < 1:
        raise GausstrError("--batch-size must be >= 1")
    shard = effective_shard(args.shard)
    items = shard_items(collect_images(args.index, args.split, args.dataroot), shard)
    return items, shard
