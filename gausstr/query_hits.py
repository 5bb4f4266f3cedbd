"""Does an open-vocabulary query land on the object? Hit rates on the synthetic world.

For a prompt such as "traffic light", the *hit rate* of one frame is the share of its
``top`` (100) most activated voxels whose centre lies within ``radius`` (1 m) of a box of the
synthetic world carrying that prompt (the box list is regenerated from the dataset's seed, read
from the scene name, a deterministic function of ``(seed, scene index)``, :func:`gausstr.data.synth.world.generate_scene`).
Voxels with activation ``<= 1e-6`` count as misses, so a model that never activates the prompt
scores 0. *Chance* is the share of the ground-truth occupied voxels (camera mask) within the same
radius: what picking occupied voxels at random would give.

Methods compared: a GaussTR checkpoint (:func:`gausstr.inference.voxel_query_activations`:
each voxel's density-weighted mean of its Gaussians' prompt probabilities, the Gaussians of
:meth:`gausstr.inference.Inference.gaussians` with ``query=True``, i.e. at
``inference.query_scale``) and the ``unproject`` lifting (each lifted voxel's mean of its pixels' prompt probabilities,
:func:`gausstr.lifting.pseudo_occupancy`); a probability is the softmax over the prototypes of
the temperature times the cosine similarities, for a Gaussian's or a pixel's feature.
"""

from __future__ import annotations

import functools
import math
import re

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from .errors import GausstrError

__all__ = ["prompt_boxes", "box_distance", "hit_rate", "query_hit_rates", "prompt_frames"]


def box_distance(points: Tensor, centre: Tensor, half: Tensor, yaw: Tensor) -> Tensor:
    """Euclidean distance (metres, 0 inside) from ``points [N, 3]`` to each of ``M`` yaw-oriented
    boxes (``centre [M, 3]``, ``half [M, 3]`` half sizes, ``yaw [M]`` radians about z):
    ``[N, M]``."""
    d = points[:, None, :] - centre[None]
    c, s = torch.cos(yaw), torch.sin(yaw)
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    q = torch.stack([lx, ly, d[..., 2]], -1).abs() - half[None]
    return q.clamp(min=0).norm(dim=-1)


def prompt_boxes(scene_name: str, ego2global, prompt: str, frames: int):
    """``(centre [M, 3], half [M, 3], yaw [M])`` float64 of the synthetic scene's boxes carrying
    ``prompt``, in the frame's ego coordinates (``ego2global [4, 4]``, metres). The dataset's
    seed and the scene index are read from ``scene_name`` (``scene-<seed>-<index>``), so the
    boxes do not depend on the seed a model was trained with; ``frames``: the dataset's frames
    per scene (the scene is regenerated with it)."""
    from .data.synth.world import PROMPT_INDEX

    m = re.fullmatch(r"scene-(\d+)-(\d+)", scene_name)
    if m is None:
        raise GausstrError(f"'{scene_name}' is not a synthetic scene name (scene-<seed>-<index>)")
    if prompt not in PROMPT_INDEX:
        raise GausstrError(f"'{prompt}' is not a prompt of the synthetic world")
    scene = _scene(int(m.group(1)), int(m.group(2)), frames)
    sel = scene.prompt == PROMPT_INDEX[prompt]
    E = np.asarray(ego2global, dtype=np.float64)
    Ei = np.linalg.inv(E)
    c = scene.centre[sel] @ Ei[:3, :3].T + Ei[:3, 3]
    yaw = scene.yaw[sel] - math.atan2(E[1, 0], E[0, 0])
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    return t(c), t(scene.half[sel]), t(yaw)


@functools.lru_cache(maxsize=16)
def _scene(seed: int, index: int, frames: int):
    """The synthetic scene ``index`` of ``seed`` (regenerated once: every frame and prompt of a
    scene reads the same one; nothing changes it)."""
    from .data.synth.world import generate_scene

    return generate_scene(seed, index, frames)


def _centres(flat: Tensor, vol_range, voxel_size: float, shape) -> Tensor:
    X, Y, Z = shape
    ijk = torch.stack([flat // (Y * Z), (flat // Z) % Y, flat % Z], -1).double()
    return torch.tensor(vol_range[:3], dtype=torch.float64) + (ijk + 0.5) * voxel_size


def hit_rate(activation: Tensor, boxes, vol_range, voxel_size: float, top: int = 100,
             radius: float = 1.0) -> float:
    """Share of the ``top`` most activated voxels of ``activation [X, Y, Z]`` (ties: lower flat
    id first) within ``radius`` metres of one of ``boxes`` (:func:`prompt_boxes`); voxels with
    activation ``<= 1e-6`` are misses."""
    shape = tuple(activation.shape)
    a = activation.reshape(-1).double().cpu()
    # stable top-k, sorted by (-activation, id): only the voxels at or above the top-th value
    # (ties included) are sorted
    if a.numel() > top:
        cand = (a >= torch.topk(a, top).values[-1]).nonzero().squeeze(1)
        order = cand[torch.argsort(-a[cand], stable=True)[:top]]
    else:
        order = torch.argsort(-a, stable=True)[:top]
    ok = a[order] > 1e-6
    if not ok.any() or boxes[0].numel() == 0:
        return 0.0
    d = box_distance(_centres(order[ok], vol_range, voxel_size, shape), *boxes)
    return float((d.min(1).values <= radius).sum()) / top


def _near(occ: Tensor, mask: Tensor | None, boxes, vol_range, voxel_size, radius) -> Tensor:
    """``[N]`` bool: for each ground-truth occupied voxel (under ``mask``), whether its centre
    lies within ``radius`` of one of ``boxes``."""
    keep = occ != 17
    if mask is not None:
        keep &= mask
    flat = keep.reshape(-1).nonzero().squeeze(1)
    if flat.numel() == 0 or boxes[0].numel() == 0:
        return torch.zeros(0, dtype=torch.bool)
    d = box_distance(_centres(flat, vol_range, voxel_size, tuple(occ.shape)), *boxes)
    return d.min(1).values <= radius


def _chance(occ: Tensor, mask: Tensor | None, boxes, vol_range, voxel_size, radius) -> float:
    near = _near(occ, mask, boxes, vol_range, voxel_size, radius)
    return float(near.float().mean()) if near.numel() else 0.0


def _generator_frames(index_dir) -> int:
    """``generator.frames`` of a ``gausstr synth`` dataset's ``index.json``."""
    import json
    from pathlib import Path

    path = Path(index_dir) / "index.json"
    try:
        frames = json.loads(path.read_text())["generator"]["frames"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise GausstrError(f"query hit rates need a 'gausstr synth' dataset: cannot read "
                           f"generator.frames from {path} ({e}); pass frames_per_scene") from None
    return int(frames)


@torch.no_grad()
def query_hit_rates(cfg, prompts: list[str], checkpoint=None, *, split: str | None = None,
                    top: int = 100, radius: float = 1.0, frames_per_scene: int | None = None,
                    device: str = "cpu", temperature: float | None = None) -> dict:
    """Mean hit rate per prompt over the frames of ``split`` (default ``cfg.data.val_split``).

    Args:
        cfg: the demo's config (``data.index``: a ``gausstr synth`` dataset with
            ``prototypes_all.pt``; ``seed``: the seed of the model's reference-point draws).
        prompts: the queried prompts (each among the dataset's prompts).
        checkpoint: a GaussTR checkpoint, or None for the ``unproject`` lifting.
        frames_per_scene: the dataset's frames per scene (the scene is regenerated with it);
            None: the ``generator.frames`` of the dataset's ``index.json``.
    Returns:
        ``{prompt: {"hit": mean hit rate, "chance": mean chance, "frames": n}}`` (frames
        without such an object in the grid are skipped).
    """
    from pathlib import Path

    from .data.dataset import collate
    from .data.loader import open_dataset
    from .engine.evaluate import load_model
    from .inference import QUERY_TEMPERATURE, Inference, voxel_query_activations
    from .lifting import pixel_features, pseudo_occupancy
    from .seeding import seed_everything
    from .vocab import load_prototypes
    from .voxelize import grid_shape

    T = QUERY_TEMPERATURE if temperature is None else temperature
    split = split or cfg.data.val_split
    protos, names = load_prototypes(Path(cfg.data.index) / "prototypes_all.pt")
    names = [n.lower().strip() for n in names or []]
    missing = [p for p in prompts if p.lower().strip() not in names]
    if missing:
        raise GausstrError(f"prompts {missing} are not in {Path(cfg.data.index) / 'prototypes_all.pt'}"
                           f"; query one of {names}")
    q_idx = [names.index(p.lower().strip()) for p in prompts]
    frames = frames_per_scene if frames_per_scene is not None else _generator_frames(cfg.data.index)
    vc = cfg.vocab
    vr, vs = tuple(vc.vol_range), vc.voxel_size
    shape = grid_shape(vr, vs)
    model = None
    if checkpoint is not None:
        model = load_model(checkpoint, cfg)[0].to(device).eval()
    ds = open_dataset(cfg, split, train=False)
    acc = {p: {"hit": 0.0, "chance": 0.0, "frames": 0} for p in prompts}
    for i in range(len(ds)):
        item = ds[i]
        batch = collate([item]).to(device)
        if model is not None:
            seed_everything(cfg.seed)
            g = Inference(cfg).gaussians(model, batch, query=True)
            act = voxel_query_activations(g, protos, q_idx, cfg, T).cpu()  # [X, Y, Z, Q]
        else:
            # each pixel's probabilities (softmax of T x its feature's cosines), averaged per
            # lifted voxel: the same mean of probabilities as the model's Gaussians
            H, W = batch.depth.shape[-2:]
            pf = F.normalize(pixel_features(batch.features[0].float(), (H, W)), dim=-1)
            probs = torch.softmax(T * (pf @ F.normalize(protos.float(), dim=-1).T), dim=-1)
            po = pseudo_occupancy(batch.depth[0], batch.cam2img[0], batch.cam2ego[0],
                                  batch.img_aug_mat[0], probs.permute(0, 3, 1, 2),
                                  vol_range=vr, voxel_size=vs, shape=shape,
                                  depth_max=cfg.model.depth_max, free_fractions=())
            act = torch.zeros(math.prod(shape), len(q_idx))
            act[po.occupied.cpu()] = po.features[:, q_idx].cpu()
            act = act.view(*shape, len(q_idx))
        meta = item["meta"]
        for k, prompt in enumerate(prompts):
            boxes = prompt_boxes(meta["scene_name"], meta["ego2global"], prompt, frames)
            occ = item.get("occ")
            if occ is None:
                raise GausstrError("query hit rates need the ground truth (occ) of the split")
            chance = _chance(occ, item.get("mask_camera"), boxes, vr, vs, radius)
            if chance == 0.0:
                continue  # no such object in this frame's grid
            acc[prompt]["hit"] += hit_rate(act[..., k], boxes, vr, vs, top, radius)
            acc[prompt]["chance"] += chance
            acc[prompt]["frames"] += 1
    for v in acc.values():
        n = max(v["frames"], 1)
        v["hit"] /= n
        v["chance"] /= n
    return acc


def prompt_frames(cfg, prompts: list[str], *, split: str | None = None, radius: float = 1.0,
                  frames_per_scene: int | None = None) -> dict:
    """Per prompt, the frame of ``split`` (default ``cfg.data.val_split``) that shows the most
    of the prompt's objects: its position in the split, the one whose ground-truth occupied
    voxels (camera mask) within ``radius`` metres of those objects are the most (ties: the
    earliest); None when no frame has any. It depends on the synthetic world only, never on a
    model, so a query picture drawn there shows a frame that contains the object.

    Args:
        cfg: the demo's config (``data.index``: a ``gausstr synth`` dataset).
        prompts: prompts of the synthetic world (e.g. "traffic light").
        frames_per_scene: as in :func:`query_hit_rates`.
    Returns:
        ``{prompt: position | None}``.
    """
    from .data.loader import open_dataset

    split = split or cfg.data.val_split
    frames = frames_per_scene if frames_per_scene is not None else _generator_frames(cfg.data.index)
    vr, vs = tuple(cfg.vocab.vol_range), cfg.vocab.voxel_size
    ds = open_dataset(cfg, split, train=False)
    best = {p: (0, None) for p in prompts}
    for i in range(len(ds)):
        item = ds[i]
        occ = item.get("occ")
        if occ is None:
            raise GausstrError(f"choosing the query frames needs the ground truth (occ) of "
                               f"split '{split}': use a `gausstr synth` dataset, which writes it, "
                               "or pass --sample to `gausstr query`")
        meta = item["meta"]
        for p in prompts:
            boxes = prompt_boxes(meta["scene_name"], meta["ego2global"], p, frames)
            n = int(_near(occ, item.get("mask_camera"), boxes, vr, vs, radius).sum())
            if n > best[p][0]:
                best[p] = (n, i)
    return {p: b[1] for p, b in best.items()}
