"""``gausstr viz`` and ``gausstr query``: load one sample (and a checkpoint), draw PNGs.

``gausstr viz [--checkpoint K] [--sample S] [--index I] [--split S] [--out DIR]`` writes, for one
sample of a split (``--sample`` is its token or its position in the split):

* ``images.png``        the six input images (nuScenes layout);
* ``bev.png``           bird's-eye class maps, prediction next to ground truth;
* ``voxels_3d.png``     3D voxel rendering, prediction next to ground truth;
* ``renders.png``       rendered depth / PCA-coloured features next to their targets (checkpoint);
* ``gaussians.png``     the Gaussians' centres coloured by their class (checkpoint).

Without a checkpoint only the inputs and the ground truth are drawn. The visibility mask of the
evaluation (``eval.mask``, camera by default) is applied to both grids, so the pictures show the
voxels the metric scores.

``gausstr query --checkpoint K --sample S --prompt "traffic light" [--prompt ...]`` writes
``query_<prompt>.png`` per prompt: the prompt's rendered activation over each image and a
bird's-eye activation map. A prompt is scored against the whole vocabulary (the checkpoint's /
dataset's prompts plus the queried ones): every Gaussian's activation for it is its softmax
probability over that vocabulary (``f_G . T^T``, as in inference). The image maps render these
probabilities like features (alpha-composited: 0 where nothing is rendered); the bird's-eye map
is the max over z of :func:`gausstr.vocab.prompt_activations`. A prompt outside the known prompts
is embedded with the text encoder the prototypes came from when that is the synthetic world's
sentence encoder (or its hashed fallback); otherwise give ``--prototypes FILE`` holding it.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import torch

from ..errors import GausstrError

__all__ = ["cli_viz", "cli_query", "load_sample", "resolve_sample", "text_prototypes",
           "gaussian_classes", "query_maps"]


# --------------------------------------------------------------------------------- loading


def resolve_sample(tokens: list[str], sample: str | int) -> int:
    """Position of ``sample`` (a token, or a position ``0 <= i < len``, negative from the end)
    in ``tokens``; a :class:`GausstrError` naming the split size otherwise."""
    s = str(sample).strip()
    if s in tokens:
        return tokens.index(s)
    if re.fullmatch(r"-?\d+", s):
        i = int(s)
        if -len(tokens) <= i < len(tokens):
            return i % len(tokens)
        raise GausstrError(f"--sample {s}: the split has {len(tokens)} samples (give 0.."
                           f"{len(tokens) - 1} or a sample token)")
    near = ", ".join(tokens[:3]) + (" ..." if len(tokens) > 3 else "")
    raise GausstrError(f"--sample '{s}' is neither a sample token of the split nor a position "
                       f"(it has {len(tokens)} samples: {near})")


def _with_data(cfg, index: str | None, split: str | None):
    """``cfg`` with ``data.index`` set to ``index`` (when given), and the split to use."""
    if index:
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, index=str(index)))
    return cfg, (split or cfg.data.val_split)


def load_sample(cfg, split: str, sample: str | int):
    """``(Batch of one frame, index dict of the sample)`` for ``sample`` of ``split`` of the
    index ``cfg.data.index`` (network-input size, test-time augmentation)."""
    from ..data import OccDataset, collate, load_index
    from ..engine.common import check_index

    index_dir = check_index(cfg)
    try:
        entries = load_index(index_dir, split)
    except FileNotFoundError as e:
        raise GausstrError(f"split '{split}' not found in index '{index_dir}': {e}") from None
    if not entries:
        raise GausstrError(f"split '{split}' of index '{index_dir}' has no samples")
    i = resolve_sample([str(e["token"]) for e in entries], sample)
    ds = OccDataset(cfg, split, train=False)
    return collate([ds[i]]), entries[i]


def _load_model(path, device):
    from ..model.checkpoint import load_checkpoint

    p = Path(path)
    if not p.is_file():
        raise GausstrError(f"checkpoint '{p}' not found (give the .pt written by `gausstr train`)")
    model, cfg, prototypes, prompts = load_checkpoint(p, map_location="cpu")
    return model.to(device).eval(), cfg, prototypes, prompts


def _prototypes(cfg, ckpt_protos, ckpt_prompts):
    """``(prototypes [K, C], prompts | None)``: the checkpoint's when it holds them, else the
    config's ``vocab.prototypes`` / the index's ``prototypes.pt``."""
    if ckpt_protos is not None:
        return torch.as_tensor(ckpt_protos, dtype=torch.float32), ckpt_prompts
    from ..engine.common import find_prototypes

    protos, prompts, _ = find_prototypes(cfg)
    if protos is None:
        raise GausstrError(f"no text prototypes: the checkpoint holds none and neither "
                           f"vocab.prototypes nor {Path(cfg.data.index) / 'prototypes.pt'} "
                           "exists (make them with `gausstr prepare text`)")
    return protos, prompts


def _vocab(cfg, prompts):
    """The prompt groups of ``cfg.vocab`` (default: REFERENCE.md's 16 groups), checked against
    the prototypes' prompts."""
    from ..vocab import Vocabulary

    if cfg.vocab.groups:
        return Vocabulary.from_config(cfg.vocab) if hasattr(Vocabulary, "from_config") else \
            Vocabulary(cfg.vocab.groups, list(range(len(cfg.vocab.groups))))
    return Vocabulary.default()


def gaussian_classes(features, prototypes, vocab, prompts=None):
    """Occ3D class of every Gaussian: argmax over the prompt groups of its softmax over prompts.

    Args:
        features: ``[M, C]`` Gaussian features; prototypes: ``[K, C]``.
        vocab: :class:`gausstr.vocab.Vocabulary` (its groups name prompts of ``prompts``).
        prompts: the ``K`` prompts of ``prototypes`` (None: the vocabulary's prompts, in order).
    Returns:
        ``[M]`` int64 Occ3D labels (17 = free for "sky").
    """
    prompts = list(prompts) if prompts is not None else [p for g in vocab.groups for p in g]
    pos = {p: i for i, p in enumerate(prompts)}
    probs = torch.softmax(features.float() @ prototypes.float().T, dim=-1)  # [M, K]
    cols = []
    for g in vocab.groups:
        idx = [pos[p] for p in g if p in pos]
        if not idx:
            raise GausstrError(f"prompt group {g} has no prototype (prompts: {prompts})")
        cols.append(probs[:, idx].amax(dim=-1))
    best = torch.stack(cols, dim=-1).argmax(dim=-1)
    return torch.as_tensor(vocab.group_labels, dtype=torch.int64)[best.cpu()]


def _mask(batch, mode: str):
    mc, ml = batch.mask_camera, batch.mask_lidar
    if mode == "camera":
        return mc[0] if mc is not None else None
    if mode == "lidar":
        return ml[0] if ml is not None else None
    if mode == "both":
        if mc is None or ml is None:
            return mc[0] if mc is not None else (ml[0] if ml is not None else None)
        return mc[0] & ml[0]
    return None


def _names(entry, num_views):
    cams = entry.get("cams") if isinstance(entry, dict) else None
    if cams and len(cams) == num_views:
        return [str(c.get("name", f"view {i}")) for i, c in enumerate(cams)]
    return None


# --------------------------------------------------------------------------------- viz


def cli_viz(args) -> int:
    """``gausstr viz``: the pictures of one sample into ``--out`` (paths printed)."""
    from ..config import load_config
    from ..engine.common import resolve_device
    from . import draw

    out = Path(args.out)
    model = protos = prompts = None
    if args.checkpoint:
        dev = resolve_device(args.device, args.cfg)
        model, ck_cfg, ck_protos, ck_prompts = _load_model(args.checkpoint, dev)
        cfg = args.cfg or ck_cfg
        if args.cfg is not None:  # data / vocab from --config, the network from the checkpoint
            cfg = dataclasses.replace(args.cfg, model=ck_cfg.model)
    else:
        cfg = args.cfg or load_config("demo")
        dev = torch.device("cpu")
    cfg, split = _with_data(cfg, args.index, args.split)
    batch, entry = load_sample(cfg, split, args.sample)
    token = str(entry["token"])
    V = batch.num_views
    names = _names(entry, V)
    written = []
    if batch.images is not None:
        written.append(draw.plot_images(batch.images[0], out / "images.png", names=names,
                                        title=f"sample {token}"))
    mask = _mask(batch, cfg.eval.mask)
    gt = batch.occ[0] if batch.occ is not None else None
    pred = None
    if model is not None:
        protos, prompts = _prototypes(cfg, ck_protos, ck_prompts)
        vocab = _vocab(cfg, prompts)
        b = batch.to(dev)
        with torch.no_grad():
            prediction = model.predict(b, protos.to(dev), vocab)
            g = prediction.gaussians
            pred = prediction.semantics[0].cpu()
            if batch.depth is not None and batch.features is not None:
                r = model.render(b, g)
                written.append(draw.plot_renders(r.depth[0], batch.depth[0], r.features[0],
                                                 batch.features[0], out / "renders.png",
                                                 names=names))
        labels = gaussian_classes(g.features[0], protos.to(dev), vocab, prompts)
        written.append(draw.plot_gaussians(g.means[0], labels, out / "gaussians.png",
                                           opacities=g.opacities[0], vol_range=cfg.vocab.vol_range,
                                           title=f"Gaussians of sample {token}"))
    vr = tuple(cfg.vocab.vol_range)
    if pred is not None or gt is not None:
        grids = [x for x in (pred, gt) if x is not None]
        titles = (["prediction"] if pred is not None else []) + \
                 (["ground truth"] if gt is not None else [])
        second = grids[1] if len(grids) > 1 else None
        written.append(draw.plot_bev(grids[0], second, out / "bev.png", mask=mask,
                                     vol_range=vr, titles=titles))
        written.append(draw.plot_voxels_3d(grids[0], second, out / "voxels_3d.png", mask=mask,
                                           vol_range=vr, titles=titles))
    if not written:
        raise GausstrError(f"sample {token} has neither images nor ground truth to draw; give "
                           "--checkpoint to draw predictions")
    for p in written:
        print(p)
    return 0


# --------------------------------------------------------------------------------- query


def _prototype_model(path) -> str | None:
    """The ``model`` field of a prototypes ``.pt`` dict (None for bare tensors / other files)."""
    p = Path(path)
    if p.suffix != ".pt" or not p.is_file():
        return None
    try:
        d = torch.load(p, map_location="cpu", weights_only=True)
    except Exception:  # noqa: BLE001 - unreadable: no model name
        return None
    return str(d.get("model")) if isinstance(d, dict) and d.get("model") else None


def text_prototypes(queries: list[str], prototypes, prompts, model_name: str | None,
                    source: str = "the prototypes"):
    """Prototypes ``[Q, C]`` of ``queries``: their rows in ``prototypes`` when the prompt is
    known (case-insensitive), else their embedding by the synthetic world's text encoder when
    ``model_name`` is that encoder (or its hashed fallback).

    Raises:
        GausstrError: a prompt is unknown and no encoder for ``model_name`` is available.
    """
    known = {p.lower().strip(): i for i, p in enumerate(prompts or [])}
    rows, missing = [], []
    for q in queries:
        i = known.get(q.lower().strip())
        rows.append(None if i is None else prototypes[i].float())
        if i is None:
            missing.append(q)
    if missing:
        from ..data.synth import text as synth_text

        backend = {synth_text.REAL_MODEL: "real", synth_text.FALLBACK_MODEL: "fallback"}.get(
            model_name or "")
        if backend is None:
            raise GausstrError(
                f"prompt(s) {', '.join(repr(m) for m in missing)} not in the vocabulary of "
                f"{source} ({', '.join(prompts or []) or 'no prompt names'}) and no text encoder "
                f"is known for its model ({model_name or 'unnamed'}); give --prototypes FILE "
                "with their text embeddings (e.g. from `gausstr prepare text`)")
        try:
            emb, used = synth_text.encode_text(missing, backend=backend)
        except ImportError as e:
            raise GausstrError(f"prompt(s) {missing} need the text encoder {model_name}: {e}") \
                from None
        emb = torch.from_numpy(emb)
        if emb.shape[1] != prototypes.shape[1]:
            raise GausstrError(f"the text encoder {used} gives {emb.shape[1]}-d embeddings, the "
                               f"prototypes are {prototypes.shape[1]}-d")
        it = iter(emb)
        rows = [r if r is not None else next(it) for r in rows]
    return torch.stack(rows)


def query_maps(model, batch, gaussians, prototypes, query_idx: list[int], cfg):
    """Per-prompt activation of one frame.

    Args:
        model: the GaussTR model (its ``render`` draws the Gaussians' features).
        batch: a one-frame :class:`Batch` on the model's device.
        gaussians: its :class:`Gaussians` (``B = 1``).
        prototypes: ``[K, C]`` the whole vocabulary, queries included.
        query_idx: rows of ``prototypes`` that are the queried prompts (``Q`` of them).
        cfg: the run's config (``vocab`` section).
    Returns:
        ``(image maps [Q, V, H, W], bird's-eye maps [Q, X, Y])`` activations in [0, 1]: the
        alpha-composited softmax probability of each prompt, and the max over z of
        :func:`gausstr.vocab.prompt_activations`.
    """
    from ..vocab import prompt_activations

    protos = prototypes.to(gaussians.features.device).float()
    probs = torch.softmax(gaussians.features.float() @ protos.T, dim=-1)[..., query_idx]
    g = dataclasses.replace(gaussians, features=probs.contiguous())  # [1, M, Q]
    r = model.render(batch, g)
    img = r.features[0].permute(1, 0, 2, 3)  # [Q, V, H, W]
    act = prompt_activations(gaussians, protos, cfg.vocab)  # [1, X, Y, Z, K]
    bev = act[0][..., query_idx].amax(dim=2).permute(2, 0, 1)  # [Q, X, Y]
    return img.clamp(0, 1).cpu(), bev.cpu()


def _slug(prompt: str) -> str:
    s = re.sub(r"[^A-Za-z0-9]+", "_", prompt.strip()).strip("_").lower()
    return s or "prompt"


def cli_query(args) -> int:
    """``gausstr query``: one activation picture per ``--prompt`` into ``--out``."""
    from ..engine.common import resolve_device
    from ..vocab import load_prototypes
    from . import draw

    dev = resolve_device(args.device, None)
    model, cfg, ck_protos, ck_prompts = _load_model(args.checkpoint, dev)
    cfg, split = _with_data(cfg, args.index, args.split)
    extra = getattr(args, "prototypes", None)
    if extra:
        if not Path(extra).is_file():
            raise GausstrError(f"--prototypes '{extra}' not found")
        protos, prompts = load_prototypes(extra)
        protos = torch.as_tensor(protos, dtype=torch.float32)
        model_name, source = _prototype_model(extra), str(extra)
        if prompts is None:
            raise GausstrError(f"--prototypes '{extra}' has no prompt names (save it as a .pt "
                               "dict with 'prompts', see gausstr.vocab.save_prototypes)")
    else:
        protos, prompts = _prototypes(cfg, ck_protos, ck_prompts)
        model_name = _prototype_model(Path(cfg.data.index) / "prototypes.pt") or \
            (_prototype_model(cfg.vocab.prototypes) if cfg.vocab.prototypes else None)
        source = "the checkpoint" if ck_protos is not None else "the dataset's prototypes"
    prompts = list(prompts) if prompts is not None else []
    queries = list(dict.fromkeys(args.prompt))  # unique, in order
    q_protos = text_prototypes(queries, protos, prompts, model_name, source)
    # the whole vocabulary: the known prompts, then queried prompts that are new
    known = {p.lower().strip(): i for i, p in enumerate(prompts)}
    new = [(q, e) for q, e in zip(queries, q_protos) if q.lower().strip() not in known]
    all_protos = torch.cat([protos.float()] + [e[None] for _, e in new]) if new else protos.float()
    q_idx = []
    for q in queries:
        k = q.lower().strip()
        q_idx.append(known[k] if k in known else len(prompts) + [n for n, _ in new].index(q))
    batch, entry = load_sample(cfg, split, args.sample)
    b = batch.to(dev)
    with torch.no_grad():
        g = model.gaussians(b)[-1]
        img_maps, bev_maps = query_maps(model, b, g, all_protos, q_idx, cfg)
    names = _names(entry, batch.num_views)
    out = Path(args.out)
    vr = tuple(cfg.vocab.vol_range)
    for q, im, bev in zip(queries, img_maps, bev_maps):
        path = draw.plot_activation(batch.images[0] if batch.images is not None else None, im,
                                    bev, q, out / f"query_{_slug(q)}.png", names=names,
                                    vol_range=vr)
        print(path)
    return 0
