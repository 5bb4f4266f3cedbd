"""``gausstr viz`` and ``gausstr query``: argparse adapters of :func:`gausstr.viz.draw_sample`
and :func:`gausstr.viz.query` (what they write: :mod:`gausstr.viz.pictures`).

``gausstr viz [--checkpoint K] [--sample S] [--index I] [--split S] [--out DIR]`` draws one
sample of a split (``--sample`` is its token or its position in the split); without a
checkpoint only the inputs and the ground truth.

``gausstr query --checkpoint K --sample S --prompt "traffic light" [--prompt ...]
[--prototypes FILE] [--temperature T]`` writes ``query_<prompt>.png`` per prompt.

Both print the written paths, one a line. ``--config`` (``args.cfg``) supplies the data / vocab
/ eval settings; without it the checkpoint's own (``viz`` without a checkpoint: the ``demo``
preset).
"""

from __future__ import annotations

from .pictures import QUERY_TEMPERATURE, draw_sample, query

__all__ = ["cli_viz", "cli_query"]


def cli_viz(args) -> int:
    """``gausstr viz``: the pictures of one sample into ``--out`` (paths printed)."""
    for path in draw_sample(args.out, checkpoint=args.checkpoint, cfg=args.cfg,
                            sample=args.sample, index=args.index, split=args.split,
                            device=args.device):
        print(path)
    return 0


def cli_query(args) -> int:
    """``gausstr query``: one activation picture per ``--prompt`` into ``--out``."""
    for path in query(args.prompt, args.out, checkpoint=args.checkpoint, cfg=args.cfg,
                      sample=args.sample, index=args.index, split=args.split,
                      device=args.device, prototypes=args.prototypes,
                      temperature=args.temperature or QUERY_TEMPERATURE):
        print(path)
    return 0
