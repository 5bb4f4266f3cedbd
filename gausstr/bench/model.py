"""``gausstr bench model``: one training step of GaussTR.

For each case it times the forward pass (losses) and forward + backward of one training step on
a synthetic frame (a 6-camera nuScenes-like rig looking at a ground plane, smooth random VFM
features; no dataset needed), reports the peak memory (CUDA: ``max_memory_allocated``; CPU: the
process's peak RSS) and the time spent inside the renderer separately (``render_s``, summed
over the 3 layers' render calls of the timed step; included in the totals).

Cases: ``demo`` on CPU always (the small CPU model at its own input size); with CUDA (or
``--device cuda``) also ``gausstr_talk2dino`` (random-weight ViT-B/14 run on 504 x 896 images)
and ``gausstr_featup`` (precomputed 512-d features, 432 x 768) at full resolution. ``--quick``
runs one timed repetition instead of three (after one warm-up step each).

This module is the runner (:func:`run`: which cases, the report); the cases are in
``_step_cases`` (the training step, ``--switches``, ``--compete``) and ``_preset_cases``
(``--preset``), the measurement tools in ``_measure``, the child processes in ``_processes``, the
synthetic frame in :mod:`gausstr.testing`.
"""

from __future__ import annotations

import os

import torch

from ..testing import nuscenes_rig, synthetic_batch, with_static_neighbours  # noqa: F401
from ._measure import STAGES, StageClock, count_flops, matmul_rate  # noqa: F401
from ._preset_cases import VARIANTS, predict_case, startup_case, train_case  # noqa: F401
from ._processes import child_case, run_python
from ._step_cases import SWITCHES, compete_case, step_case, switches_case  # noqa: F401

__all__ = ["run", "synthetic_batch", "nuscenes_rig"]


def run(args) -> dict:
    """The cases ``args`` asks for (see the module docstring) as one JSON-able dict."""
    device = getattr(args, "device", None) or "cpu"
    quick = bool(getattr(args, "quick", False))
    reps = getattr(args, "reps", None) or (1 if quick else 3)
    threads = getattr(args, "threads", None) or torch.get_num_threads()
    presets = list(getattr(args, "preset", None) or [])
    compete = int(getattr(args, "compete", 0) or 0)
    switches = bool(getattr(args, "switches", False))
    out: dict = {"load_average": [round(x, 2) for x in os.getloadavg()],
                 "threads": threads}
    if not presets and not compete and not switches:
        before = torch.get_num_threads()
        torch.set_num_threads(threads)  # --threads holds here too (in this process)
        try:
            cases = [step_case("demo", "cpu", reps)]
            if device.startswith("cuda"):
                for name in ("gausstr_talk2dino", "gausstr_featup"):
                    cases.append(step_case(name, device, reps))
        finally:
            torch.set_num_threads(before)
        out.update({"cases": cases, "note": _NOTE})
    variants = []
    for p in presets:
        if p == "gausstr_talk2dino":
            variants += ["gausstr_talk2dino_no_vit"] + ([] if getattr(args, "no_vit", False)
                                                        else ["gausstr_talk2dino"])
        elif p in VARIANTS:
            variants.append(p)
        else:
            from ..errors import GausstrError

            raise GausstrError(f"bench model --preset: unknown preset {p!r} (one of "
                               f"{', '.join(VARIANTS)})")
    if variants:
        out["predict"] = [child_case("predict_case", v, device, reps, threads) for v in variants]
        if getattr(args, "train", False):
            kw = {"labels": True} if getattr(args, "labels", False) else {}
            out["train"] = [child_case("train_case", v, device, 1, threads, **kw)
                            for v in variants]
        out["startup"] = {v: startup_case(v) for v in dict.fromkeys(variants)}
    if compete:
        rounds = 1 if quick else 3
        code = ("import json, torch; from gausstr.bench import model as m; "
                f"torch.set_num_threads({threads}); "
                "print(json.dumps(m.compete_case({n}, {r}, {k})))")
        res = {"passive": run_python(code.format(n=compete, r=rounds, k=3), threads=threads)}
        if not quick:  # the runtime's default, for comparison (slow when contended)
            res["spin"] = run_python(code.format(n=compete, r=1, k=2), threads=threads, spin=True)
        out["compete"] = res
    if switches:
        out["switches"] = run_python("import json, torch; from gausstr.bench import model as m; "
                                  f"torch.set_num_threads({threads}); print(json.dumps("
                                  f"m.switches_case({device!r}, {1 if quick else reps})))",
                                  threads=threads)
    out["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    return out


_NOTE = ("seconds per training step (min over repetitions). forward_render_s / "
         "forward_backward_render_s: time inside gausstr.render.rasterize's forward "
         "calls during the step (one per decoder layer); render_forward_s / "
         "render_forward_backward_s: the renderer alone on the step's Gaussians "
         "(same number of calls, pca_dim channels, backward included). CPU threads: "
         "machine.threads (OMP_NUM_THREADS=1 is steadier on a loaded box)")
