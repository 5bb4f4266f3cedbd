"""The built-in synthetic surround-view driving world (``gausstr synth``, behind ``gausstr demo``).

A seeded procedural world (:mod:`.world`) seen by the nuScenes camera rig and a roof lidar
(:mod:`.rig`), ray cast (:mod:`.raycast`) into pictures, exact depth and semantics, simulated
depth estimates and language-aligned VFM features, Occ3D labels and visibility masks, and
written with a sample index in the project's standard layout (:mod:`.writer`), which
:func:`gausstr.data.load_index` and :class:`gausstr.data.OccDataset` read.

Python API: ``generate_dataset(out, scenes=8, frames=5, seed=0, image_size=(99, 176), patch=8,
val_scenes=None)``. The defaults are what the ``demo`` preset reads (``data.index: data/demo``).
"""

from __future__ import annotations

import time

from .writer import default_val_scenes, generate_dataset

__all__ = ["cli_synth", "generate_dataset", "default_val_scenes"]

_BYTES_PER_PIXEL = 64  # working memory of the frame renderer per camera pixel (an upper bound)


def cli_synth(args) -> int:
    """``gausstr synth --out DIR --scenes N --frames M --seed S --image-size H W --patch P
    [--val-scenes K]``."""
    from ...budget import check_bytes

    H, W = args.image_size
    # the renderer's per-pixel arrays of one frame's six cameras (rays, hits, depth, labels,
    # colours, in float64): refuse a size that cannot fit before writing anything
    check_bytes(6 * H * W * _BYTES_PER_PIXEL, "synth", f"the 6 camera images of {H} x {W} pixels",
                "lower --image-size")
    t0 = time.perf_counter()
    index = generate_dataset(args.out, scenes=args.scenes, frames=args.frames, seed=args.seed,
                             image_size=tuple(args.image_size), patch=args.patch,
                             val_scenes=args.val_scenes)
    n = {k: len(v) for k, v in index["splits"].items()}
    print(f"gausstr synth: wrote {sum(n.values())} samples ({', '.join(f'{k} {v}' for k, v in n.items())}) "
          f"of {args.scenes} scenes to {args.out} in {time.perf_counter() - t0:.1f} s "
          f"(images {index['image_size'][0]}x{index['image_size'][1]}, features "
          f"{index['features']['dim']}x{index['features']['grid'][0]}x"
          f"{index['features']['grid'][1]}, text model {index['features']['text_model']})")
    return 0
