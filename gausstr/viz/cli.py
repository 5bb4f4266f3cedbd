"""``gausstr viz`` and ``gausstr query``: argparse adapters of :func:`gausstr.viz.draw_sample`
and :func:`gausstr.viz.query` (what they write: :mod:`gausstr.viz.pictures`).

``gausstr viz [--checkpoint K] [--sample S] [--index I] [--split S] [--out DIR] [--html]``
draws one sample of a split (``--sample`` is its token or its position in the split); without
a checkpoint only the inputs and the ground truth; ``--html`` also writes ``viewer.html``, the
interactive 3D viewer (:mod:`gausstr.viz.viewer`), ``--rerun FILE.rrd`` the same layers as a
rerun recording (:mod:`gausstr.viz.rerun_export`).

``gausstr query --checkpoint K --sample S --prompt "traffic light" [--prompt ...]
[--prototypes FILE] [--temperature T]`` writes ``query_<name>.png`` per prompt (a plain
slug of the prompt, plus a short hash where slugs would collide or the prompt is not plain
ASCII; the listing names the prompt of each hashed file).

Both print the written paths, one a line. ``--config`` (``args.cfg``) supplies the data / vocab
/ eval settings; without it the checkpoint's own (``viz`` without a checkpoint: the ``demo``
preset).
"""

from __future__ import annotations

from pathlib import Path

from .pictures import QUERY_TEMPERATURE, draw_sample, query

__all__ = ["cli_viz", "cli_query"]


def cli_viz(args) -> int:
    """``gausstr viz``: the pictures of one sample into ``--out`` (paths printed)."""
    for path in draw_sample(args.out, checkpoint=args.checkpoint, cfg=args.cfg,
                            sample=args.sample, index=args.index, split=args.split,
                            device=args.device, html=getattr(args, "html", False),
                            rerun=getattr(args, "rerun", None)):
        print(path)
    return 0


def cli_query(args) -> int:
    """``gausstr query``: one activation picture per ``--prompt`` into ``--out``."""
    if args.prototypes:
        _check_prototypes_file(args.prototypes, args.checkpoint)
    temperature = QUERY_TEMPERATURE if args.temperature is None else args.temperature
    for path in query(args.prompt, args.out, checkpoint=args.checkpoint, cfg=args.cfg,
                      sample=args.sample, index=args.index, split=args.split,
                      device=args.device, prototypes=args.prototypes,
                      temperature=temperature, html=getattr(args, "html", False)):
        # a name with a hash (prompts whose plain names would collide) says its prompt
        print(f"{path}  (prompt {path.prompt!r})" if "-" in Path(path).name else path)
    return 0


def _check_prototypes_file(path, checkpoint) -> None:
    """``--prototypes`` read and its width checked against the checkpoint's network before
    the model is built (the check evaluation makes: :func:`gausstr.inference._check_prototypes`),
    so a file made for another VFM is named instead of failing inside a matrix product."""
    from types import SimpleNamespace

    from ..engine.evaluate import checkpoint_config
    from ..errors import GausstrError
    from ..inference import _check_prototypes
    from ..vocab import load_prototypes

    protos, _ = load_prototypes(path)
    network = checkpoint_config(checkpoint, quiet=True).model
    try:
        _check_prototypes(SimpleNamespace(cfg=network), protos)
    except GausstrError as e:
        raise GausstrError(f"--prototypes {path}: {e}") from None
