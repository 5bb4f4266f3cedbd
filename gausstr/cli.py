"""The ``gausstr`` command line: one entry point, one subcommand per job.

Each subcommand is an ``argparse`` parser here and a handler ``fn(args) -> int`` in the module
that does the work, imported only when the subcommand runs. ``--config`` (with ``--set``) is
loaded and validated before anything else and handed to the handler as ``args.cfg``. A
:class:`gausstr.errors.GausstrError` ends the program with its one-line message and status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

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
    "prepare": ("gausstr.prepare:cli_prepare", "prepare real data: nuScenes index, depth, VFM features, text prototypes"),
    "bench": ("gausstr.bench:cli_bench", "benchmarks (JSON on stdout): render, voxelize, model, synth, ..."),
    "convert": ("gausstr.convert:cli_convert", "convert the authors' released checkpoints to gausstr (and back)"),
}


def _add_config(p: argparse.ArgumentParser, required: bool = False, default: str | None = None) -> None:
    p.add_argument("--config", "-c", required=required, default=default,
                   help="preset name (demo, gausstr_talk2dino, gausstr_featup) or YAML path")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key, e.g. --set model.num_queries=200 (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gausstr",
        description="GaussTR: self-supervised, open-vocabulary 3D semantic occupancy.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    subs = {name: sub.add_parser(name, help=help_, description=help_)
            for name, (_, help_) in COMMANDS.items()}

    p = subs["demo"]
    p.add_argument("--out", default="gausstr_demo", help="output directory (default: gausstr_demo)")
    p.add_argument("--quick", action="store_true", help="tiny end-to-end run (under a minute)")
    _add_config(p, default="demo")

    p = subs["synth"]
    p.add_argument("--out", required=True, help="dataset directory to write")
    p.add_argument("--scenes", type=int, default=8)
    p.add_argument("--frames", type=int, default=5, help="frames per scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-size", type=int, nargs=2, default=[99, 176], metavar=("H", "W"))
    p.add_argument("--patch", type=int, default=8, help="feature-map patch size (pixels)")
    p.add_argument("--val-scenes", type=int, default=None,
                   help="scenes held out as 'val' (default: a quarter of them, at least 1)")

    p = subs["train"]
    _add_config(p, required=True)
    p.add_argument("--out", default=None, help="run directory (default: runs/<config name>)")
    p.add_argument("--resume", action="store_true", help="continue from the newest checkpoint")
    p.add_argument("--restart", action="store_true",
                   help="with --resume: when no checkpoint of the run can be read, start it again "
                        "from step 0 instead of stopping (unreadable ones are kept as "
                        "*.unreadable)")
    p.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: config.device)")

    p = subs["eval"]
    _add_config(p)
    p.add_argument("--checkpoint", "-k", default=None, help="gausstr checkpoint to evaluate")
    p.add_argument("--baseline", choices=["free", "unproject"], default=None,
                   help="evaluate an input-only baseline instead of a checkpoint")
    p.add_argument("--pred-dir", default=None, help="score saved predictions (<token>.npz)")
    p.add_argument("--gt-root", default=None, help="Occ3D gts/ for --pred-dir")
    p.add_argument("--index", default=None, help="sample index directory (default: data.index)")
    p.add_argument("--split", default=None, help="split to evaluate (default: data.val_split)")
    p.add_argument("--save-pred", default=None, help="also write predictions to this directory")
    p.add_argument("--mask", choices=["camera", "lidar", "both", "none"], default=None)
    p.add_argument("--out", default=None, help="write the metric JSON here")
    p.add_argument("--ray-iou", action="store_true", help="also report RayIoU")
    p.add_argument("--device", default=None)

    p = subs["predict"]
    p.add_argument("--checkpoint", "-k", required=True)
    p.add_argument("--index", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--out", required=True)
    p.add_argument("--device", default=None)

    p = subs["query"]
    p.add_argument("--checkpoint", "-k", required=True)
    p.add_argument("--sample", required=True, help="sample token (or its position in the split)")
    p.add_argument("--prompt", action="append", required=True, help="a text prompt (repeatable)")
    p.add_argument("--index", default=None)
    p.add_argument("--split", default=None)
    p.add_argument("--out", default="query_out")
    p.add_argument("--device", default=None)
    p.add_argument("--prototypes", default=None,
                   help="text prototypes file (.pt with 'prompts') holding the queried prompts")
    p.add_argument("--temperature", type=float, default=None,
                   help="softmax temperature on cosine similarities (default 50)")

    p = subs["viz"]
    p.add_argument("--checkpoint", "-k", default=None)
    p.add_argument("--sample", default="0", help="sample token (or its position in the split)")
    p.add_argument("--index", default=None)
    p.add_argument("--split", default=None)
    p.add_argument("--out", default="viz_out")
    p.add_argument("--device", default=None)
    _add_config(p)

    p = subs["prepare"]
    p.add_argument("what", nargs="?", default=None,
                   help="nuscenes | depth | features | text | masks")
    p.add_argument("rest", nargs=argparse.REMAINDER)

    p = subs["bench"]
    p.add_argument("what", help="render | voxelize | model | synth | ...")
    p.add_argument("--device", default=None)
    p.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke test")
    p.add_argument("--out", default=None, help="also write the JSON here")

    p = subs["convert"]
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--official", metavar="CKPT", default=None,
                   help="an official (mmengine) checkpoint to convert to gausstr")
    g.add_argument("--to-official", metavar="CKPT", default=None,
                   help="a gausstr checkpoint to export in the official layout")
    p.add_argument("--out", required=True, help="output checkpoint path")
    p.add_argument("--preset", default=None,
                   help="with --official: gausstr_featup | gausstr_talk2dino (or a YAML path)")
    p.add_argument("--input-size", type=int, nargs=2, metavar=("H", "W"), default=None,
                   help="network input size in pixels (default: the preset's)")
    p.add_argument("--patch-size", type=int, default=None,
                   help="pixels per feature cell (default: the preset's / the backbone's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset key the shapes cannot tell (repeatable)")
    p.add_argument("--strict", action="store_true",
                   help="refuse (instead of ignoring) any non-tensor class in the file")
    p.add_argument("--no-backbone", action="store_true",
                   help="with --to-official: leave the DINOv2 weights out")
    return parser


def _handler(command: str):
    """The handler ``fn(args) -> int`` of ``command``, its module imported now."""
    mod_name, fn_name = COMMANDS[command][0].split(":")
    return getattr(importlib.import_module(mod_name), fn_name)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from . import __version__

        print(__version__)
        return 0
    if not args.command:
        parser.print_help()
        return 2
    try:
        if getattr(args, "config", None) is not None:
            from .config import load_config

            args.cfg = load_config(args.config, args.overrides)
        else:
            args.cfg = None
        fn = _handler(args.command)
        rc = fn(args)
        return int(rc or 0)
    except GausstrError as e:
        print(f"gausstr {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"gausstr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
