"""``gausstr bench synth``: time per frame of the synthetic world (``gausstr synth``).

Measures, single-threaded torch (as ``gausstr synth`` runs):
* ``mask_rays_setup_s``: the one-off traversal of the fixed camera / lidar mask rays (cached
  for every later frame of a run);
* ``demo_frame_s``: rendering one frame (6 cameras ray cast, features, depth estimate, Occ3D
  labels, both masks) at the demo resolution 99 x 176, patch 8 (mean of 3 frames);
* ``demo_frame_with_io_s``: the same through ``generate_dataset`` including the PNG / npy / npz
  writes (mean over 3 frames), and ``demo_dataset_estimate_s`` for the default 8 x 5 frames;
* ``full_frame_s``: one frame at nuScenes' 1600 x 900 (patch 14); ``--quick``: 450 x 800.
"""

from __future__ import annotations

import tempfile
import time

import numpy as np
import torch

from ..data.synth import generate_dataset
from ..data.synth.text import ALL_PROMPTS, encode_text
from ..data.synth.world import generate_scene
from ..data.synth.writer import INSTANCE_NORM, render_frame

__all__ = ["run"]


def _frame_time(scene, frames, size, patch, emb, iv) -> float:
    t0 = time.perf_counter()
    for f in range(frames):
        render_frame(scene, f, size, patch, emb, iv, 0, 0)
    return (time.perf_counter() - t0) / frames


def run(args) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        res: dict = {"threads_used": 1}
        t0 = time.perf_counter()
        emb, model = encode_text(ALL_PROMPTS)
        res["text_model"] = model
        res["text_embeddings_s"] = time.perf_counter() - t0
        scene = generate_scene(0, 0, 5)
        rng = np.random.default_rng(0)
        iv = rng.standard_normal((scene.num_instances, emb.shape[1]))
        iv *= INSTANCE_NORM / np.linalg.norm(iv, axis=1, keepdims=True)
        t0 = time.perf_counter()
        generate_scene(0, 1, 5)
        res["scene_generation_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        render_frame(scene, 0, (99, 176), 8, emb, iv, 0, 0)  # warms the mask-ray cache
        res["mask_rays_setup_s"] = time.perf_counter() - t0
        n = 1 if args.quick else 3
        res["demo_frame_s"] = _frame_time(scene, n, (99, 176), 8, emb, iv)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            generate_dataset(tmp, scenes=1, frames=n, image_size=(99, 176), patch=8,
                             progress=False, log=lambda m: None)
            res["demo_frame_with_io_s"] = (time.perf_counter() - t0) / n
        res["demo_dataset_estimate_s"] = (res["text_embeddings_s"] + res["mask_rays_setup_s"]
                                          + 40 * res["demo_frame_with_io_s"])
        full = (450, 800) if args.quick else (900, 1600)
        res["full_size"] = list(full)
        res["full_frame_s"] = _frame_time(scene, 1, full, 14, emb, iv)
        from ..bench import peak_rss_mb
        res["peak_rss_mb"] = peak_rss_mb()
        return res
    finally:
        torch.set_num_threads(threads)
