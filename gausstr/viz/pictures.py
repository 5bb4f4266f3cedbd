"""Pictures of one sample and open-vocabulary queries: the Python API behind ``gausstr viz`` and
``gausstr query`` (the CLI handlers in :mod:`gausstr.viz.cli` only translate their arguments).

Two levels, each writing PNGs (atomically: a temporary name in the same folder, then a rename)
and returning the written paths, in the order they were drawn:

* from files: :func:`draw_sample` and :func:`query` load a checkpoint (``model.pt`` or a
  training state), one sample of a split of a sample index, and call
* in memory: :func:`draw_batch` and :func:`query_batch`, for a model and a one-frame
  :class:`gausstr.data.Batch` already at hand.

:func:`draw_batch` writes into ``out_dir``:

* ``images.png``        the input images (nuScenes layout), when the batch has images;
* ``renders.png``       rendered depth / PCA-coloured features next to their targets (with a
  model, when the batch has depth targets);
* ``gaussians.png``     the Gaussians' centres coloured by their class (with a model);
* ``bev.png``           bird's-eye class maps, prediction next to ground truth;
* ``voxels_3d.png``     3D voxel rendering, prediction next to ground truth.

Without a model only the inputs and the ground truth are drawn. The visibility mask of the
evaluation (``cfg.eval.mask``) is applied to both grids, so the pictures show the voxels the
metric scores.

:func:`query_batch` writes one ``query_<name>.png`` per prompt (:func:`query_file_name`: a
prompt of plain words, ASCII letters and digits separated by single spaces, is its words
lower-cased and joined by ``_``, ``query_traffic_light.png``; any other prompt -- ``traffic_light``,
punctuation, non-ASCII text, a very long one -- gets its ASCII slug plus a short stable hash of
the prompt, ``query_traffic_light-3f1c09ab.png``, so two prompts never share a file), each
returned as a :class:`QueryPicture` (a path whose ``.prompt`` says which prompt it shows): the
prompt's activation over each image and a bird's-eye activation map (see :func:`query_maps`). A prompt is scored against the
whole vocabulary (the known prompts plus the queried ones) by a softmax over the cosine
similarities of the Gaussians' features to the prototypes. :func:`query` finds the queried
prompts' prototypes: a prompt outside the known prompts (the vocabulary's, plus the synthetic
index's ``prototypes_all.pt``) is embedded with the text encoder the prototypes came from when
that is the synthetic world's sentence encoder (or its hashed fallback,
:mod:`gausstr.data.synth.text`); otherwise pass ``prototypes=FILE`` holding it, or it fails
naming the prompt and that option.

Both levels seed the global RNGs with ``cfg.seed`` right before the forward pass (the decoder's
reference points are random), so a sample gives the same Gaussians, and the same pictures,
every run and in both commands.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from pathlib import Path

import torch

from ..classes import DEFAULT_PROMPTS
from ..errors import GausstrError
from ..inference import (  # noqa: F401 (the query activations, re-exported)
    QUERY_TEMPERATURE,
    _check_prototypes,
    _voxel_mean,
    gaussian_query_probabilities,
    voxel_query_activations,
)

__all__ = ["draw_sample", "draw_batch", "query", "query_batch", "load_sample", "resolve_sample",
           "camera_names", "text_prototypes", "gaussian_classes", "query_maps",
           "QUERY_TEMPERATURE", "query_file_name", "QueryPicture"]

# a query whose largest probability (over the images and the bird's-eye grid) stays below this
# is drawn as "not found" (every query picture uses the fixed 0-1 colour scale)
QUERY_FOUND = 0.5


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


def _with_data(cfg, index: str | Path | None, split: str | None):
    """``cfg`` with ``data.index`` set to ``index`` (when given), and the split to use."""
    from ..config import with_overrides

    if index:
        cfg = with_overrides(cfg, ("data.index", str(index)))
    return cfg, (split or cfg.data.val_split)


def load_sample(cfg, split: str, sample: str | int):
    """``(Batch of one frame, index dict of the sample)`` for ``sample`` (token or position) of
    ``split`` of the index ``cfg.data.index`` (network-input size, test-time crop). Ground truth
    is optional (``batch.occ`` is None without it)."""
    from ..data import OccDataset, check_index, collate

    check_index(cfg)
    ds = OccDataset(cfg, split, train=False, require_occ=False)
    i = resolve_sample([str(e["token"]) for e in ds.samples], sample)
    return collate([ds[i]]), ds.samples[i]


def camera_names(entry, num_views: int) -> list[str] | None:
    """The ``num_views`` camera names of a sample index entry (its ``cams``' ``name``), or None
    when the entry has no camera list of that length (the views are then taken to be in the
    nuScenes order, :data:`gausstr.viz.NUSCENES_CAMERAS`)."""
    cams = entry.get("cams") if isinstance(entry, dict) else None
    if cams and len(cams) == num_views:
        return [str(c.get("name", f"view {i}")) for i, c in enumerate(cams)]
    return None


def _load_model(path, device, cfg=None):
    """``(model in eval mode on device, its config, prototypes | None, prompts | None)`` of a
    model checkpoint or a training state (``gausstr.engine.evaluate.load_model``); with ``cfg``
    the checkpoint must be the same network."""
    from ..engine.evaluate import load_model

    model, ck_cfg, protos, prompts = load_model(path, cfg)
    return model.to(device).eval(), ck_cfg, protos, prompts


def _select_prototypes(cfg, ckpt_protos, ckpt_prompts):
    """Which text prototypes win, for both :func:`draw_sample` and :func:`query` (the one place
    that decides it): ``(prototypes [K, C], prompts | None)`` as evaluation picks them, the
    config's ``vocab.prototypes`` when set, else the checkpoint's, else the index's
    ``prototypes.pt``."""
    from ..vocab import resolve_prototypes

    protos, prompts, _ = resolve_prototypes(cfg, checkpoint=(ckpt_protos, ckpt_prompts))
    if protos is None:
        raise GausstrError(f"no text prototypes: the checkpoint holds none and neither "
                           f"vocab.prototypes nor {Path(cfg.data.index) / 'prototypes.pt'} "
                           "exists (make them with `gausstr prepare text`)")
    return protos, prompts


def _model_device(model) -> torch.device:
    p = next(iter(model.parameters()), None)
    return p.device if p is not None else torch.device("cpu")


# --------------------------------------------------------------------------------- classes


def gaussian_classes(features, prototypes, vocab, prompts=None):
    """Occ3D class of every Gaussian: argmax over the prompt groups (max over each group's
    prompts) of its softmax over prompts, as :func:`gausstr.vocab.predict_occupancy` decides
    voxels (no denoising, no density threshold).

    Args:
        features: ``[..., M, C]`` Gaussian features; prototypes: ``[K, C]``.
        vocab: :class:`gausstr.vocab.Vocabulary`.
        prompts: the ``K`` prompt names of ``prototypes`` (None: ``vocab.prompts`` in order).
    Returns:
        ``[..., M]`` int64 Occ3D labels (17 = free for "sky"), on the CPU.
    """
    from ..vocab import merge_groups, prompt_probabilities

    protos = vocab.select(prototypes, prompts)
    best = merge_groups(prompt_probabilities(features, protos), vocab).argmax(-1)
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


# --------------------------------------------------------------------------------- sample pictures


def draw_batch(batch, out_dir: str | Path, cfg, *, model=None, prototypes=None,
               prompts: Sequence[str] | None = None, names: Sequence[str] | None = None,
               token: str | None = None, html: bool = False,
               rerun: str | Path | None = None) -> list[Path]:
    """The pictures of one frame (module docstring: which files) into ``out_dir``.

    Args:
        batch: a one-frame :class:`gausstr.data.Batch` (``B = 1``, network-input size ``H x W``;
            any device, moved to the model's): ``images`` ``[1, V, 3, H, W]`` RGB in [0, 1],
            ``depth`` ``[1, V, H, W]`` metres, ``occ`` ``[1, X, Y, Z]`` Occ3D labels and the
            masks ``[1, X, Y, Z]``, each optional.
        out_dir: folder to write into (created when missing); files of the same names are
            replaced.
        cfg: the run's :class:`gausstr.config.Config`: ``vocab`` (groups, grid ``vol_range`` in
            metres), ``eval.mask`` (camera | lidar | both | none), ``model.depth_max``
            (metres; depth targets at or beyond it are sky, drawn as no value) and ``seed``.
        model: a GaussTR model in eval mode, or None (inputs and ground truth only).
        prototypes: ``[K, C]`` text prototypes in the model's feature space; required with a
            model.
        prompts: the ``K`` prompt names of ``prototypes`` (case-insensitive; None: they are the
            vocabulary's ``cfg.vocab`` prompts in order).
        names: the ``V`` camera names (placement in the 2 x 3 layout and titles; None: the
            nuScenes order), e.g. :func:`camera_names` of the sample's index entry.
        token: the sample token, for the titles.
        html: also write ``viewer.html``, the interactive 3D viewer of the same frame
            (:func:`gausstr.viz.viewer.write_viewer`; needs plotly).
        rerun: also write the same layers and the images to this rerun file (``.rrd``,
            :func:`gausstr.viz.rerun_export.write_rerun`; needs rerun-sdk).
    Returns:
        the written PNG paths, in the order images, renders, gaussians, bev, voxels_3d (those
        drawn), then ``viewer.html`` with ``html``, then the ``rerun`` file.
    Raises:
        GausstrError: the batch has neither images nor ground truth and there is no model;
            a model without prototypes; prototypes that miss a prompt of the vocabulary.
    """
    from . import draw

    out = Path(out_dir)
    V = batch.num_views
    written = []
    if batch.images is not None:
        written.append(draw.plot_images(batch.images[0], out / "images.png", names=names,
                                        title=f"sample {token}" if token else None))
    mask = _mask(batch, cfg.eval.mask)
    gt = batch.occ[0] if batch.occ is not None else None
    pred = density = gauss = None
    if model is not None:
        from ..inference import Inference
        from ..render import render_gaussians
        from ..seeding import seed_everything
        from ..vocab import Vocabulary

        if prototypes is None:
            raise GausstrError("draw_batch with a model needs its text prototypes [K, C]")
        dev = _model_device(model)
        vocab = Vocabulary.from_config(cfg.vocab)
        # rows in the vocabulary's prompt order
        protos = vocab.select(torch.as_tensor(prototypes, dtype=torch.float32), prompts).to(dev)
        b = batch.to(dev)
        seed_everything(cfg.seed)  # the reference points are random: same picture every run
        with torch.no_grad():
            prediction = Inference(cfg).predict(model, b, protos, vocab)
            g = prediction.gaussians
            pred = prediction.semantics[0].cpu()
            density = prediction.density[0].cpu()
            if batch.depth is not None:
                r = render_gaussians(b, g, cfg.model.render)
                # the VFM targets: the batch's precomputed maps or the frozen backbone's
                feats = model.extract_features(b).unflatten(0, (1, V))  # [1, V, C, h, w]
                # as in training: targets at or beyond model.depth_max (sky) have no value
                dmax = float(cfg.model.depth_max)
                td = torch.where(batch.depth[0] < dmax, batch.depth[0], 0.0)
                written.append(draw.plot_renders(r.depth[0], td, r.features[0],
                                                 feats[0], out / "renders.png",
                                                 names=names, depth_max=dmax))
        labels = gaussian_classes(g.features[0], protos, vocab)
        gauss = {"means": g.means[0], "scales": g.scales[0], "opacities": g.opacities[0],
                 "labels": labels}
        written.append(draw.plot_gaussians(
            g.means[0], labels, out / "gaussians.png", opacities=g.opacities[0],
            vol_range=cfg.vocab.vol_range,
            title=f"Gaussians of sample {token}" if token else None))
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
                           "a checkpoint (--checkpoint) to draw predictions")
    if html:
        from .viewer import write_viewer

        written.append(write_viewer(
            out / "viewer.html", prediction=pred, ground_truth=gt, mask=mask, density=density,
            gaussians=gauss, cam2ego=batch.cam2ego[0], cam2img=_input_intrinsics(batch),
            image_size=batch.image_size if batch.depth is not None or batch.images is not None
            else None, vol_range=vr, voxel_size=cfg.vocab.voxel_size,
            title=f"gausstr: sample {token}" if token else "gausstr"))
    if rerun:
        from .rerun_export import write_rerun

        if gauss is not None:
            gauss = dict(gauss, quats=g.quats[0])
        written.append(write_rerun(
            rerun, prediction=pred, ground_truth=gt, mask=mask, gaussians=gauss,
            cam2ego=batch.cam2ego[0], cam2img=_input_intrinsics(batch),
            image_size=batch.image_size if batch.depth is not None or batch.images is not None
            else None, images=batch.images[0] if batch.images is not None else None,
            camera_names=names, vol_range=vr, voxel_size=cfg.vocab.voxel_size))
    return written


def _input_intrinsics(batch):
    """``[V, 3, 3]`` intrinsics of the network-input image (the viewer's frusta)."""
    from ..geometry import augmented_intrinsics

    return augmented_intrinsics(batch.cam2img[0].double(), batch.img_aug_mat[0].double())


def draw_sample(out_dir: str | Path, *, checkpoint: str | Path | None = None, cfg=None,
                sample: str | int = 0, index: str | Path | None = None,
                split: str | None = None, device: str | None = None,
                html: bool = False, rerun: str | Path | None = None) -> list[Path]:
    """The pictures of one sample of a split (``gausstr viz``): loads it (and the checkpoint)
    and calls :func:`draw_batch`.

    Args:
        out_dir: folder to write into (created when missing).
        checkpoint: a gausstr checkpoint (``model.pt`` or a training state), or None: inputs
            and ground truth only.
        cfg: the config for data / vocab / eval settings (with a checkpoint it must describe the
            same network); None: the checkpoint's own, or the ``demo`` preset without one.
        sample: the sample's token, or its position in the split (negative from the end).
        index: the sample index directory (None: ``cfg.data.index``).
        split: the split (None: ``cfg.data.val_split``).
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``auto`` for the model (None: ``cfg.device``,
            else auto); without a checkpoint everything runs on the CPU.
    Returns:
        the written PNG paths (see :func:`draw_batch`).
    Raises:
        GausstrError: a missing checkpoint / index / prototypes, an unknown sample, or nothing
            to draw.
    """
    from ..config import load_config
    from ..distributed import resolve_device

    model = ck_protos = ck_prompts = None
    if checkpoint:
        dev = resolve_device(device, cfg)
        model, ck_cfg, ck_protos, ck_prompts = _load_model(checkpoint, dev, cfg)
        # data / vocab / eval settings from the given config, else the checkpoint's own
        cfg = cfg or ck_cfg
    else:
        cfg = cfg or load_config("demo")
    cfg, split = _with_data(cfg, index, split)
    batch, entry = load_sample(cfg, split, sample)
    protos = prompts = None
    if model is not None:
        protos, prompts = _select_prototypes(cfg, ck_protos, ck_prompts)
    return draw_batch(batch, out_dir, cfg, model=model, prototypes=protos, prompts=prompts,
                      names=camera_names(entry, batch.num_views), token=str(entry["token"]),
                      html=html, rerun=rerun)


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


def query_maps(batch, gaussians, prototypes, query_idx: list[int], cfg,
               temperature: float = QUERY_TEMPERATURE, voxels: bool = False):
    """Per-prompt activation of one frame, in the images and in bird's-eye view.

    Each Gaussian's probability of prompt ``k`` is its softmax over the whole vocabulary of
    ``temperature x`` its cosine similarities to the prototypes: cosines are independent of the
    features' norms, which the self-supervised losses leave free, and the temperature makes the
    winner visible (a plain softmax of dot products is close to uniform for unit-scale
    features). A place's activation is the weighted mean of its Gaussians' probabilities, as
    inference mixes each voxel's prompt probabilities: a small object's Gaussians keep their
    share where they overlap a larger neighbour (a softmax of the mean cosine would hand the
    voxel to the neighbour whole).

    * images: the probabilities of the ``Q`` queried prompts rendered like features
      (alpha-composited: the weighted mean times alpha), so pixels with nothing rendered are 0;
    * bird's-eye: :func:`voxel_query_activations`, max over z.

    Args:
        batch: a one-frame :class:`Batch` on the model's device.
        gaussians: its :class:`Gaussians` (``B = 1``).
        prototypes: ``[K, C]`` the whole vocabulary, queried prompts included.
        query_idx: rows of ``prototypes`` that are the ``Q`` queried prompts.
        cfg: the run's config (``vocab`` section: grid, density threshold).
        voxels: also return the voxel grid the bird's-eye maps are the max of.
    Returns:
        ``(image maps [Q, V, H, W], bird's-eye maps [Q, X, Y])`` in [0, 1], on the CPU
        (with ``voxels``, then ``[X, Y, Z, Q]``).
    """
    probs = gaussian_query_probabilities(gaussians, prototypes, query_idx, temperature)
    from ..render import render_gaussians

    img = render_gaussians(batch, gaussians, cfg.model.render, features=probs).features[0]
    # img: [V, Q, H, W]
    p = _voxel_mean(gaussians, probs, cfg)
    bev = p.amax(dim=2).permute(2, 0, 1)  # [Q, X, Y]
    out = img.permute(1, 0, 2, 3).clamp(0, 1).cpu(), bev.clamp(0, 1).cpu()
    return (*out, p.clamp(0, 1).cpu()) if voxels else out


def _index_extras(cfg, dim: int, prompts: list[str]):
    """``(prototypes [E, C], prompts)`` of the index's ``prototypes_all.pt`` (the synthetic
    world's extra prompts, e.g. "traffic light") not in ``prompts``; None when there are none."""
    path = Path(cfg.data.index) / "prototypes_all.pt"
    if not path.is_file():
        return None
    from ..vocab import load_prototypes

    try:
        t, names = load_prototypes(path)
    except GausstrError:
        return None
    t = torch.as_tensor(t, dtype=torch.float32)
    if names is None or t.ndim != 2 or t.shape[1] != dim:
        return None
    have = {p.lower().strip() for p in prompts}
    keep = [i for i, n in enumerate(names) if n.lower().strip() not in have]
    return (t[keep], [names[i] for i in keep]) if keep else None


_PLAIN_PROMPT = re.compile(r"[a-z0-9]+(?: [a-z0-9]+)*")
_SLUG_CHARS = 60  # longest slug in a file name (longer prompts are cut and hashed)


def _slug(prompt: str) -> str:
    s = re.sub(r"[^A-Za-z0-9]+", "_", prompt.strip()).strip("_").lower()
    return s or "prompt"


def query_file_name(prompt: str) -> str:
    """The picture file of ``prompt`` (``gausstr query``): ``query_<words>.png`` for a prompt
    of plain words (ASCII letters and digits separated by single spaces; case and surrounding
    spaces do not count: the same prompt to the vocabulary), else
    ``query_<slug>-<8 hex digits>.png`` with a hash of the prompt, so that different prompts
    (``traffic light`` / ``traffic_light``, any two non-ASCII prompts) never share a file and a
    prompt always gets the same one."""
    key = prompt.lower().strip()
    slug = _slug(key)
    if _PLAIN_PROMPT.fullmatch(key) and len(slug) <= _SLUG_CHARS:
        return f"query_{slug}.png"
    digest = hashlib.sha1(key.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    return f"query_{slug[:_SLUG_CHARS].rstrip('_') or 'prompt'}-{digest}.png"


class QueryPicture(type(Path())):
    """The path of a query picture, with ``prompt``: the prompt it shows."""

    prompt: str = ""

    @classmethod
    def of(cls, path, prompt: str) -> QueryPicture:
        p = cls(path)
        p.prompt = prompt
        return p


def query_batch(model, batch, queries: Sequence[str], out_dir: str | Path, cfg, *,
                prototypes, prompts: Sequence[str], names: Sequence[str] | None = None,
                temperature: float = QUERY_TEMPERATURE, html: bool = False) -> list[Path]:
    """One activation picture per queried prompt of one frame (:func:`query_maps`, drawn by
    :func:`gausstr.viz.plot_activation`) into ``out_dir``.

    Args:
        model: a GaussTR model in eval mode.
        batch: a one-frame :class:`gausstr.data.Batch` (``B = 1``; any device, moved to the
            model's); its ``images`` ``[1, V, 3, H, W]`` are drawn under the activation (black
            without them).
        queries: the ``Q`` prompts to draw, each one of ``prompts`` (case-insensitive).
        out_dir: folder to write ``query_<name>.png`` into (:func:`query_file_name`; created
            when missing; files of the same names are replaced).
        cfg: the run's config: ``vocab`` (grid ``vol_range`` in metres, voxel size, density
            threshold) and ``seed``.
        prototypes: ``[K, C]`` text prototypes of the whole vocabulary in the model's feature
            space, the queried prompts included (the softmax runs over all ``K``).
        prompts: the ``K`` prompt names of ``prototypes`` (``""`` for a row without a name).
        names: the ``V`` camera names (placement and titles; None: the nuScenes order).
        temperature: softmax temperature on the cosine similarities.
    Returns:
        the ``Q`` written PNG paths (:class:`QueryPicture`, ``.prompt`` the query), in the
        order of ``queries``; every picture's colour scale
        is the fixed probability range 0-1, and a prompt whose largest activation (images and
        bird's-eye) stays below :data:`QUERY_FOUND` is titled "not found".
    Raises:
        GausstrError: a query is not one of ``prompts``.
    """
    from ..inference import Inference
    from ..seeding import seed_everything
    from . import draw

    if len(prompts) != prototypes.shape[0]:
        raise GausstrError(f"{len(prompts)} prompts for {prototypes.shape[0]} prototype rows")
    pos = {str(p).lower().strip(): i for i, p in enumerate(prompts)}
    missing = [q for q in queries if not q.strip() or q.lower().strip() not in pos]
    if missing:
        raise GausstrError(f"queried prompt(s) {missing} are not among the prototypes' prompts "
                           f"({', '.join(prompts)}); embed them first (see gausstr.viz.query)")
    q_idx = [pos[q.lower().strip()] for q in queries]
    dev = _model_device(model)
    b = batch.to(dev)
    seed_everything(cfg.seed)  # the same Gaussians as `gausstr viz` draws
    with torch.no_grad():
        g = Inference(cfg).gaussians(model, b, query=True)
        img_maps, bev_maps, grid = query_maps(b, g, torch.as_tensor(prototypes), q_idx, cfg,
                                              temperature=temperature, voxels=True)
    out = Path(out_dir)
    vr = tuple(cfg.vocab.vol_range)
    written = [QueryPicture.of(draw.plot_activation(
                   batch.images[0] if batch.images is not None else None, im, bev, q,
                   out / query_file_name(q), names=names, vol_range=vr, vmax=1.0,
                   note=query_verdict(im, bev)), q)
               for q, im, bev in zip(queries, img_maps, bev_maps)]
    if html:
        from ..vocab import Vocabulary
        from .viewer import write_viewer

        vocab = Vocabulary.from_config(cfg.vocab)
        labels = gaussian_classes(g.features[0], vocab.select(
            torch.as_tensor(prototypes, dtype=torch.float32),
            [p for p in prompts]).to(g.features.device), vocab)
        written.append(write_viewer(
            out / "query_viewer.html", ground_truth=batch.occ[0] if batch.occ is not None
            else None, mask=_mask(batch, cfg.eval.mask),
            gaussians={"means": g.means[0], "scales": g.scales[0],
                       "opacities": g.opacities[0], "labels": labels},
            cam2ego=batch.cam2ego[0], cam2img=_input_intrinsics(batch),
            image_size=batch.image_size, queries={q: grid[..., k] for k, q in enumerate(queries)},
            vol_range=vr, voxel_size=cfg.vocab.voxel_size,
            title="gausstr query: " + ", ".join(queries)))
    return written


def query_verdict(img_map, bev_map, threshold: float | None = None) -> str:
    """``"found (max p = 0.93)"`` or ``"not found (max p = 2e-06 < 0.5)"`` of one prompt's
    activation maps (``[V, H, W]`` and ``[X, Y]``, probabilities; threshold: default
    :data:`QUERY_FOUND`)."""
    th = QUERY_FOUND if threshold is None else threshold
    top = max(float(torch.as_tensor(img_map).max()), float(torch.as_tensor(bev_map).max()))
    return f"found (max p = {top:.2f})" if top >= th else \
        f"not found (max p = {top:.2g} < {th:g})"


def query(queries: Sequence[str] | str, out_dir: str | Path, *, checkpoint: str | Path,
          cfg=None, sample: str | int = 0, index: str | Path | None = None,
          split: str | None = None, device: str | None = None,
          prototypes: str | Path | None = None,
          temperature: float = QUERY_TEMPERATURE, html: bool = False) -> list[Path]:
    """Where in one sample are the ``queries`` (``gausstr query``): loads the checkpoint and the
    sample, finds the queries' text prototypes (module docstring) and calls
    :func:`query_batch`.

    Args:
        queries: the text prompts (one string or several); repeats differing only in case or
            surrounding spaces are drawn once.
        out_dir: folder to write ``query_<name>.png`` into (:func:`query_file_name`; created
            when missing).
        checkpoint: a gausstr checkpoint (``model.pt`` or a training state).
        cfg: the config for data / vocab settings (it must describe the checkpoint's network);
            None: the checkpoint's own.
        sample: the sample's token, or its position in the split (negative from the end).
        index: the sample index directory (None: ``cfg.data.index``).
        split: the split (None: ``cfg.data.val_split``).
        device: ``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (None: ``cfg.device``, else auto).
        prototypes: a text prototypes file (``.pt`` with ``prompts``) holding the queried
            prompts; it replaces the vocabulary (None: the checkpoint's / dataset's prototypes,
            plus the index's ``prototypes_all.pt`` and the synthetic world's encoder for
            prompts outside them).
        temperature: softmax temperature on the cosine similarities.
    Returns:
        the written PNG paths, one per distinct query, in query order
        (:class:`QueryPicture`: ``.prompt`` is the query each shows).
    Raises:
        GausstrError: a missing checkpoint / index / prototypes file, an unknown sample, an
            empty prompt, or a prompt with no prototype and no known text encoder.
    """
    from ..distributed import resolve_device
    from ..vocab import load_prototypes

    dev = resolve_device(device, cfg)
    model, ck_cfg, ck_protos, ck_prompts = _load_model(checkpoint, dev, cfg)
    cfg = cfg or ck_cfg
    cfg, split = _with_data(cfg, index, split)
    extra = prototypes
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
        protos, prompts = _select_prototypes(cfg, ck_protos, ck_prompts)
        model_name = _prototype_model(cfg.vocab.prototypes) if cfg.vocab.prototypes else \
            _prototype_model(Path(cfg.data.index) / "prototypes.pt")
        source = "the checkpoint" if ck_protos is not None else "the dataset's prototypes"
    try:  # prototypes of another VFM: the width check evaluation makes, naming the source
        _check_prototypes(model, protos)
    except GausstrError as e:
        raise GausstrError(f"{source}: {e}") from None
    if prompts is None and protos.shape[0] == len(DEFAULT_PROMPTS):
        prompts = list(DEFAULT_PROMPTS)  # a bare [21, C] tensor: the default prompts in order
    prompts = list(prompts) if prompts is not None else []
    if isinstance(queries, str):
        queries = [queries]
    queries = list({q.lower().strip(): q.strip() for q in list(queries)[::-1]}.values())[::-1]
    if not queries or not all(queries):
        raise GausstrError("--prompt must be a non-empty text, e.g. --prompt 'traffic light'")
    # look-up table: the vocabulary's prompts, plus the dataset's extra prompts when it has them
    look_protos, look_prompts = protos, prompts
    if not extra:
        more = _index_extras(cfg, protos.shape[1], prompts)
        if more is not None:
            look_protos = torch.cat([protos.float(), more[0]])
            look_prompts = prompts + more[1]
    q_protos = text_prototypes(queries, look_protos, look_prompts, model_name, source)
    # the whole vocabulary: the known prompts, then queried prompts that are new
    known = {p.lower().strip() for p in prompts}
    new = [(q, e) for q, e in zip(queries, q_protos) if q.lower().strip() not in known]
    all_protos = torch.cat([protos.float()] + [e[None] for _, e in new]) if new else protos.float()
    # rows of a bare prototype tensor have no names: they are never a queried prompt
    all_prompts = prompts + [""] * (protos.shape[0] - len(prompts)) + [q for q, _ in new]
    batch, entry = load_sample(cfg, split, sample)
    return query_batch(model, batch, queries, out_dir, cfg, prototypes=all_protos,
                       prompts=all_prompts, names=camera_names(entry, batch.num_views),
                       temperature=temperature, html=html)
