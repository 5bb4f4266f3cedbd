"""The ``gausstr`` command line: one entry point, one subcommand per job.

Each subcommand is an ``argparse`` parser here and a handler ``fn(args) -> int`` in the module
that does the work, imported only when the subcommand runs. ``--config`` (with ``--set``) is
loaded and validated before anything else and handed to the handler as ``args.cfg``; without
``--config`` the ``--set`` overrides apply to the checkpoint's config (``--checkpoint``) or to
the ``demo`` preset, so they are checked and used the same way with or without ``--config``. A
:class:`gausstr.errors.GausstrError` ends the program with its one-line message and status 2.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import re
import sys
from pathlib import Path

from .errors import GausstrError

# subcommand -> (handler "module:function", one-line help)
COMMANDS = {
    "demo": ("gausstr.demo:cli_demo", "generate synthetic data, train, evaluate and draw: the whole method in one command"),
    "synth": ("gausstr.data.synth:cli_synth", "write a synthetic surround-view driving dataset (images, depth, features, Occ3D labels)"),
    "train": ("gausstr.engine:cli_train", "self-supervised training of a config (CPU, one GPU or torchrun)"),
    "eval": ("gausstr.engine:cli_eval", "Occ3D mIoU / IoU of a checkpoint, a baseline or saved predictions"),
    "predict": ("gausstr.engine:cli_predict", "write occupancy predictions (<token>.npz) for a split"),
    "query": ("gausstr.viz:cli_query", "open-vocabulary query: where in the scene is 'traffic light'?"),
    "viz": ("gausstr.viz:cli_viz", "PNG pictures of inputs, renders, predictions and ground truth"),
    "prepare": ("gausstr.prepare:cli_prepare", "prepare real data: nuScenes index, depth maps, VFM features, text prototypes, segmentation masks"),
    "bench": ("gausstr.bench:cli_bench", "benchmarks of the pipeline's parts, JSON on stdout: "
              + ", ".join(sorted(p.stem for p in (Path(__file__).resolve().parent / "bench").glob("*.py")
                                 if not p.name.startswith("_")))),
    "convert": ("gausstr.convert:cli_convert", "convert the authors' released checkpoints to gausstr (and back)"),
}

DEFAULT_PRESET = "demo"  # the config of verbs run without --config and without a checkpoint
_DEVICE_HELP = "cpu, cuda, cuda:N or auto (default: the config's device, auto: cuda when available)"
_SPLIT_HELP = "split of the sample index (default: the config's data.val_split, 'val')"
_INDEX_HELP = "sample index directory (default: the config's data.index)"
_SAMPLE_HELP = "sample token, or its position in the split (0: the first)"


# argparse ``type=`` helpers (gausstr/arguments.py): a bad value ends in ``gausstr CMD: error:
# argument --OPT: ...`` (exit 2) before anything runs
from .arguments import (  # noqa: E402,F401 (re-exported)
    int_at_least,
    non_negative_int,
    output_dir,
    output_file,
    positive_float,
    positive_int,
    sample_arg,
)


def _add_config(p: argparse.ArgumentParser, required: bool = False, default: str | None = None,
                checkpoint: str = "") -> None:
    """``--config`` and ``--set``; ``checkpoint``: "required" / "optional" when the command
    takes a ``--checkpoint`` (whose config is then the default), "" when not."""
    own = {"required": " (default: the checkpoint's own config)",
           "optional": f" (default: the checkpoint's own config, else the '{DEFAULT_PRESET}' "
                       "preset)"}.get(checkpoint, "")
    base = {"required": "the checkpoint's config",
            "optional": f"the checkpoint's config, else the '{DEFAULT_PRESET}' preset"}.get(
        checkpoint, f"the '{DEFAULT_PRESET}' preset")
    p.add_argument("--config", "-c", required=required, default=default,
                   help="preset name (demo, gausstr_talk2dino, gausstr_featup) or YAML path"
                        + (f" (default: {default})" if default else own))
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set vocab.density_threshold=0.1 "
                        "(repeatable; applied to --config"
                        + (")" if required else f", else {base})"))


def _plain(doc: str) -> str:
    """The first paragraph of a docstring as plain text (reST ``literals`` unquoted, a leading
    ``gausstr bench X:`` dropped)."""
    first = " ".join(doc.strip().split("\n\n")[0].split())
    first = re.sub(r":\w+:`([^`]*)`", r"\1", first).replace("``", "")
    return re.sub(r"^gausstr \w+ \w+:\s*", "", first)


def _bench_listing() -> str:
    """``name: first sentence of its docstring`` for every module of ``gausstr.bench`` (read
    from the files, not imported: building the parser stays cheap)."""
    lines = []
    for f in sorted((Path(__file__).resolve().parent / "bench").glob("*.py")):
        if f.name.startswith("_"):
            continue
        m = re.match(r'\s*[rRuU]?"""(.*?)"""', f.read_text(errors="replace"), re.S)
        text = _plain(m.group(1)) if m else ""
        text = re.split(r"\.\s|, i\.e\.", text)[0].rstrip(".")
        lines.append(f"  {f.stem:<10} {text[:85]}")
    return "\n".join(lines)


def _prepare_listing() -> str:
    from .prepare import STEPS

    return "\n".join(f"  {k:<10} {v[1]}" for k, v in STEPS.items())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gausstr",
        description="GaussTR: self-supervised, open-vocabulary 3D semantic occupancy.",
        epilog="Run 'gausstr COMMAND --help' for a command's options.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subs = {name: sub.add_parser(name, help=help_, description=help_)
            for name, (_, help_) in COMMANDS.items()}
    for name, p in subs.items():
        _ARGUMENTS[name](p)
    return parser


def _demo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="gausstr_demo", type=output_dir,
                   help="output directory (default: gausstr_demo)")
    p.add_argument("--quick", action="store_true", help="tiny end-to-end run (under a minute)")
    p.add_argument("--labels", default="none", metavar="all|FRACTION|none",
                   help="also train with Occ3D labels on all or FRACTION (e.g. 0.25) of the "
                        "training scenes and report it beside the self-supervised model "
                        "(default: none)")
    _add_config(p, default="demo")


def _synth_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, type=output_dir, help="dataset directory to write")
    p.add_argument("--scenes", type=int, default=8, help="number of scenes (default 8)")
    p.add_argument("--frames", type=int, default=5, help="frames per scene (default 5)")
    p.add_argument("--seed", type=non_negative_int, default=0,
                   help="random seed of the worlds, an integer >= 0 (default 0)")
    p.add_argument("--image-size", type=int, nargs=2, default=[99, 176], metavar=("H", "W"),
                   help="camera image size in pixels (default 99 176)")
    p.add_argument("--patch", type=int, default=8, help="feature-map patch size (pixels)")
    p.add_argument("--val-scenes", type=int, default=None,
                   help="scenes held out as 'val' (default: a quarter of them, at least 1)")


def _train_arguments(p: argparse.ArgumentParser) -> None:
    _add_config(p, required=True)
    p.add_argument("--out", default=None, help="run directory (default: runs/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    p.add_argument("--restart", action="store_true",
                   help="with --resume: when no checkpoint of the run can be read, start it again "
                        "from step 0 instead of stopping (unreadable ones are kept as "
                        "*.unreadable)")
    p.add_argument("--device", default=None, help=_DEVICE_HELP)


def _eval_arguments(p: argparse.ArgumentParser) -> None:
    _add_config(p, checkpoint="optional")
    p.add_argument("--checkpoint", "-k", default=None, help="gausstr checkpoint to evaluate")
    p.add_argument("--baseline", choices=["free", "unproject"], default=None,
                   help="evaluate an input-only baseline instead of a checkpoint")
    p.add_argument("--pred-dir", default=None, help="score saved predictions (<token>.npz)")
    p.add_argument("--gt-root", default=None, help="Occ3D gts/ for --pred-dir")
    p.add_argument("--index", default=None, help=_INDEX_HELP)
    p.add_argument("--split", default=None, help=_SPLIT_HELP)
    p.add_argument("--save-pred", default=None, help="also write predictions to this directory")
    p.add_argument("--mask", choices=["camera", "lidar", "both", "none"], default=None,
                   help="voxels scored: camera-visible (the Occ3D standard), lidar-visible, "
                        "both, or none (every voxel); default: the config's eval.mask")
    p.add_argument("--out", default=None,
                   help="write the metric JSON here (default with --checkpoint: "
                        "eval_<split>.json next to it)")
    p.add_argument("--ray-iou", action="store_true",
                   help="also report RayIoU (SparseOcc's ray metric; origins from the index's "
                        "lidar poses)")
    p.add_argument("--device", default=None, help=_DEVICE_HELP)


def _predict_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", "-k", required=True, help="gausstr checkpoint to run")
    p.add_argument("--index", required=True, help="sample index directory")
    p.add_argument("--split", default="val", help="split of the index (default val)")
    p.add_argument("--out", required=True, help="directory for <token>.npz and predictions.json")
    p.add_argument("--device", default=None, help=_DEVICE_HELP)
    _add_config(p, checkpoint="required")


def _query_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", "-k", required=True, help="gausstr checkpoint to run")
    p.add_argument("--sample", required=True, type=sample_arg, help=_SAMPLE_HELP)
    p.add_argument("--prompt", action="append", required=True, help="a text prompt (repeatable)")
    p.add_argument("--index", default=None, help=_INDEX_HELP)
    p.add_argument("--split", default=None, help=_SPLIT_HELP)
    p.add_argument("--out", default="query_out", type=output_dir,
                   help="output directory (default query_out)")
    p.add_argument("--device", default=None, help=_DEVICE_HELP)
    p.add_argument("--prototypes", default=None,
                   help="text prototypes file (.pt with 'prompts') holding the queried prompts")
    p.add_argument("--temperature", type=positive_float, default=None,
                   help="softmax temperature on cosine similarities, a finite number > 0 "
                        "(default 50)")
    p.add_argument("--html", action="store_true",
                   help="also write query_viewer.html: the activations in 3D (a slider per "
                        "prompt) with the Gaussians, offline in one file (needs plotly)")
    _add_config(p, checkpoint="required")


def _viz_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", "-k", default=None,
                   help="gausstr checkpoint (without: only the inputs and the ground truth)")
    p.add_argument("--sample", default="0", type=sample_arg, help=_SAMPLE_HELP + "; default 0")
    p.add_argument("--index", default=None, help=_INDEX_HELP)
    p.add_argument("--split", default=None, help=_SPLIT_HELP)
    p.add_argument("--out", default="viz_out", type=output_dir,
                   help="output directory (default viz_out)")
    p.add_argument("--device", default=None, help=_DEVICE_HELP)
    p.add_argument("--html", action="store_true",
                   help="also write viewer.html: the frame in 3D, to turn around in a browser "
                        "(offline, one file; needs plotly: pip install 'gausstr[viewer]')")
    p.add_argument("--rerun", default=None, metavar="FILE.rrd", type=output_file("viz.rrd"),
                   help="also write the same layers and the images as a rerun recording "
                        "(needs rerun-sdk: pip install 'gausstr[rerun]')")
    _add_config(p, checkpoint="optional")


def _prepare_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = ("steps:\n" + _prepare_listing()
                + "\n\nRun 'gausstr prepare STEP --help' for a step's options.")
    p.add_argument("what", nargs="?", default=None, metavar="STEP",
                   help="nuscenes | depth | features | text | masks")
    p.add_argument("rest", nargs=argparse.REMAINDER, metavar="...",
                   help="the step's own options")


def _bench_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = "benchmarks:\n" + _bench_listing()
    from .bench import add_arguments as bench_arguments  # (no torch import)

    bench_arguments(p)


def _convert_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--official", metavar="CKPT", default=None,
                   help="an official (mmengine) checkpoint to convert to gausstr")
    g.add_argument("--to-official", metavar="CKPT", default=None,
                   help="a gausstr checkpoint to export in the official layout")
    p.add_argument("--out", required=True, type=output_file("model.pt"),
                   help="output checkpoint path")
    p.add_argument("--preset", default=None,
                   help="with --official: gausstr_featup | gausstr_talk2dino (or a YAML path)")
    p.add_argument("--input-size", type=positive_int, nargs=2, metavar=("H", "W"), default=None,
                   help="network input size in pixels (default: the preset's)")
    p.add_argument("--patch-size", type=positive_int, default=None,
                   help="pixels per feature cell (default: the preset's / the backbone's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset key the shapes cannot tell (repeatable)")
    p.add_argument("--strict", action="store_true",
                   help="refuse (instead of ignoring) any non-tensor class in the file")
    p.add_argument("--no-backbone", action="store_true",
                   help="with --to-official: leave the DINOv2 weights out")


# subcommand -> the function that adds its arguments to its parser (the keys of COMMANDS)
_ARGUMENTS = {"demo": _demo_arguments, "synth": _synth_arguments, "train": _train_arguments,
              "eval": _eval_arguments, "predict": _predict_arguments, "query": _query_arguments,
              "viz": _viz_arguments, "prepare": _prepare_arguments, "bench": _bench_arguments,
              "convert": _convert_arguments}


def _normalise_overrides(items: list[str]) -> list[str]:
    """``vocab.groups=FILE.yaml`` (a bare path) as the one-element list the key holds."""
    import json

    from .config import yaml_value

    out = []
    for item in items:
        key, _, raw = item.partition("=")
        if key.strip() == "vocab.groups":
            value = yaml_value(raw, "override vocab.groups")
            if isinstance(value, str) and value.strip():
                item = f"vocab.groups={json.dumps([value.strip()])}"
        out.append(item)
    return out


def _run_config(args):
    """The config a command runs with (``args.cfg``), None to let the handler choose its own.

    ``--set`` overrides apply to ``--config`` when given; else to the checkpoint's stored
    config (``--checkpoint``); else to the ``demo`` preset. So every ``--set`` is checked (an
    unknown key or a bad value is an error) and applied, with or without ``--config``.
    ``train`` stores absolute paths (a checkpoint then evaluates from any directory)."""
    if not hasattr(args, "config") or not hasattr(args, "overrides"):
        return None  # a command without --config / --set (convert's --set is its own)
    from .config import config_from_dict, config_to_dict, load_config, with_overrides

    args.overrides = _normalise_overrides(list(args.overrides or []))
    if args.config is not None:
        cfg = load_config(args.config, args.overrides)
    elif getattr(args, "checkpoint", None) and args.overrides:
        from .engine.evaluate import checkpoint_config

        keys = tuple(item.partition("=")[0].strip() for item in args.overrides)
        cfg = with_overrides(checkpoint_config(args.checkpoint, skip=keys), *args.overrides)
        cfg = config_from_dict(config_to_dict(cfg))  # every check a loaded config gets
    elif args.overrides:
        cfg = load_config(DEFAULT_PRESET, args.overrides)
    else:
        return None
    if args.command == "train":
        from .engine.evaluate import absolute_paths

        cfg = absolute_paths(cfg)
    return cfg


# the OSErrors that are about the place a command reads or writes, not about gausstr's code:
# errno -> (what is wrong, the fix)
_OUT_FIX = "give --out a folder you can write to"
_PATH_ERRNOS = {
    errno.ENOSPC: ("no space is left on the disk", "free some space or " + _OUT_FIX
                   + " on another disk"),
    errno.EDQUOT: ("the disk quota is exceeded", "free some space or " + _OUT_FIX
                   + " on another disk"),
    errno.EACCES: ("permission denied", _OUT_FIX + " (or fix the permissions)"),
    errno.EPERM: ("operation not permitted", _OUT_FIX + " (or fix the permissions)"),
    errno.EROFS: ("the file system is read-only", _OUT_FIX + " on a writable disk"),
    errno.EEXIST: ("a file of that name is in the way", "remove it or give another path"),
    errno.ENOTDIR: ("a file stands where a folder is needed", "remove it or give another path"),
    errno.EISDIR: ("a folder stands where a file is needed", "remove it or give another path"),
}


def path_error_message(e: OSError, args=None) -> str | None:
    """One line for an ``OSError`` about a file or folder (disk full, no permission,
    read-only file system, a file where a folder should be, or the reverse): the path, its
    folder, what is wrong and the fix. None for any other OSError (a bug: it keeps its
    traceback). A temporary name of :func:`gausstr.atomic.atomic_write` is reported as the
    file it was to become."""
    from . import atomic

    if e.errno not in _PATH_ERRNOS:
        return None
    cause, fix = _PATH_ERRNOS[e.errno]
    if e.filename is None:
        if e.errno not in (errno.ENOSPC, errno.EDQUOT):
            return None  # no path to name: not recognisably the user's folder
        out = getattr(args, "out", None)
        where = f"the folder {out}" if out else "the output folder"
        return f"cannot write to {where}: {cause}; {fix}"
    path = Path(os.fsdecode(e.filename))
    final = getattr(atomic, "temp_file_writer", lambda name: None)(path.name)
    if final is not None:
        path = path.with_name(final[0])
    folder = path if path.is_dir() else path.parent
    return f"cannot use {path}: {cause} (folder {folder}); {fix}"


def _handler(command: str):
    """The handler ``fn(args) -> int`` of ``command``, its module imported now."""
    mod_name, fn_name = COMMANDS[command][0].split(":")
    return getattr(importlib.import_module(mod_name), fn_name)


def _check_memory(args) -> None:
    """Refuse a job whose largest tensors would not fit this machine's (or the GPU's) memory
    before it starts (:func:`gausstr.budget.check_memory`: the message names the key to
    lower); the config is the run's, else the checkpoint's own, else the demo preset's."""
    from . import budget

    if args.command not in budget.JOBS:
        return
    cfg = args.cfg
    if cfg is None:
        if getattr(args, "checkpoint", None):
            from .engine.evaluate import checkpoint_config

            cfg = checkpoint_config(args.checkpoint, quiet=True)
        elif args.command == "demo":
            from .config import load_config

            cfg = load_config(DEFAULT_PRESET)
        else:
            return
    prompts = getattr(args, "prompt", None) if args.command == "query" else None
    budget.check_memory(cfg, args.command, device=getattr(args, "device", None) or cfg.device,
                        grid_prompts=len(prompts) if prompts else None)


def main(argv: list[str] | None = None) -> int:
    # before anything imports torch: OpenMP threads that sleep instead of spinning when the
    # cores are shared, huge pages for large tensors (gausstr.threads; the user's own settings
    # of these variables win)
    from .threads import apply_env_defaults

    apply_env_defaults()
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2, argparse printed the line)
        return e.code if isinstance(e.code, int) else 2
    if args.version:
        from . import __version__

        print(__version__)
        return 0
    if not args.command:
        parser.print_help()
        return 2
    try:
        args.cfg = _run_config(args)
        _check_memory(args)
        fn = _handler(args.command)
        rc = fn(args)
        return int(rc or 0)
    except GausstrError as e:
        print(f"gausstr {args.command}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        msg = path_error_message(e, args)
        if msg is None:
            raise  # not about a path the user chose: a bug, keep its traceback
        print(f"gausstr {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gausstr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
