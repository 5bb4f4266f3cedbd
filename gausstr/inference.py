"""The test-time step: a trained network's Gaussians -> open-vocabulary occupancy.

:class:`Inference` holds every test-time option in one place (``inference.*``: draws of
reference points, the heads' depth refinement / scale / depth sampling, the queries' scale;
all beyond the paper, the defaults are the paper) beside the occupancy decision's
``vocab.*``; ``gausstr predict``, ``query``, ``eval``, the pictures and the demo all go
through it::

    model, criterion, inference = gausstr.build(cfg)
    pred = inference.predict(model, batch, prototypes)   # Prediction
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .config import Config, InferenceConfig, VocabConfig
from .config_ranges import validate_section
from .data.batch import Batch
from .errors import GausstrError
from .model.gaussians import Gaussians
from .model.head import HeadOptions

__all__ = ["Inference", "Prediction", "head_options", "QUERY_TEMPERATURE",
           "gaussian_query_probabilities", "voxel_query_activations"]

QUERY_TEMPERATURE = 50.0  # softmax temperature on cosine similarities (CLIP uses 100)


@dataclass
class Prediction:
    """Output of :meth:`Inference.predict`.

    Attributes:
        semantics: ``[B, X, Y, Z]`` uint8 Occ3D labels (17 = free).
        density: ``[B, X, Y, Z]`` voxelised Gaussian density.
        gaussians: the voxelised Gaussians (:meth:`Inference.gaussians`).
    """

    semantics: Tensor
    density: Tensor
    gaussians: Gaussians


def head_options(cfg: InferenceConfig, scale: float | None = None) -> HeadOptions:
    """The heads' test-time options of ``cfg`` (``scale``: another factor on the scales)."""
    return HeadOptions(depth_refine=float(cfg.depth_refine),
                       scale=float(cfg.scale if scale is None else scale),
                       depth_sample=cfg.depth_sample)


class Inference:
    """Test-time step of a GaussTR network.

    Args:
        cfg: the test-time options (``cfg.inference``); a whole :class:`Config` is accepted
            (its ``inference`` and ``vocab`` taken).
        vocab: the occupancy decision's settings (``cfg.vocab``; None: the defaults, or the
            Config's).
    """

    def __init__(self, cfg: InferenceConfig | Config | None = None,
                 vocab: VocabConfig | None = None):
        if isinstance(cfg, Config):
            vocab = cfg.vocab if vocab is None else vocab
            cfg = cfg.inference
        self.cfg = InferenceConfig() if cfg is None else cfg
        self.vocab = VocabConfig() if vocab is None else vocab
        validate_section(self.cfg, "inference")  # each key's range, as a loaded config's

    @torch.no_grad()
    def gaussians(self, model, batch: Batch, ref_points: Tensor | None = None,
                  query: bool = False) -> Gaussians:
        """The last layer's Gaussians that inference voxelises, ``[B, N*V*Q, ...]``.

        With ``inference.draws = N > 1`` (and no ``ref_points`` given) those of ``N`` draws of
        random reference points together, each opacity divided by ``N``: the voxelised density
        (linear in the opacities) is then the mean of the ``N`` draws' densities, and each
        voxel's prompt probabilities their density-weighted mean; ``N = 1``: the paper's single
        draw. The heads run with :func:`head_options`. ``query``: the Gaussians the
        open-vocabulary queries voxelise: the scales times ``inference.query_scale`` (null:
        ``inference.scale``) instead; with the same seed they are the occupancy's Gaussians
        (same draws, means, opacities and features), only their scales differ.

        Args:
            model: a :class:`gausstr.model.GaussTR`.
            ref_points: ``[B, V, Q, 2]`` fixed reference points (one draw), or None.
        """
        options = head_options(self.cfg, self.cfg.query_scale if query else None)
        draws = self.cfg.draws if ref_points is None else 1
        feats = model.extract_features(batch)
        if draws == 1:
            return model.gaussians(batch, ref_points, last_only=True, options=options,
                                   features=feats)[-1]
        levels = model.neck(feats)  # shared by the draws
        gs = [model.gaussians(batch, None, last_only=True, options=options, features=feats,
                              levels=levels)[-1]
              for _ in range(draws)]
        cat = {k: torch.cat([getattr(g, k) for g in gs], 1)
               for k in ("means", "quats", "scales", "covariances", "opacities", "features")}
        cat["opacities"] = cat["opacities"] / draws
        return Gaussians(**cat)

    @torch.no_grad()
    def predict(self, model, batch: Batch, prototypes: Tensor, vocab=None,
                ref_points: Tensor | None = None, prompts: list[str] | None = None
                ) -> Prediction:
        """Open-vocabulary occupancy of the last layer's Gaussians
        (:func:`gausstr.vocab.predict_occupancy` with ``vocab.*``).

        Args:
            model: a :class:`gausstr.model.GaussTR`.
            prototypes: ``[K, C]`` text prototypes in the VFM space, one per prompt of
                ``vocab`` in order (or named by ``prompts``).
            vocab: a :class:`gausstr.vocab.Vocabulary` (None: from ``vocab.groups``, the 16
                default groups when empty).
            prompts: the prompt of each prototype row (rows are then picked by name).
        Returns:
            :class:`Prediction` (semantics ``[B, 200, 200, 16]`` uint8 on the Occ3D grid).
        """
        from . import vocab as vocab_mod

        _check_prototypes(model, prototypes)
        g = self.gaussians(model, batch, ref_points)
        labels, density = vocab_mod.predict_occupancy(g, prototypes.to(g.features), vocab,
                                                      self.vocab, prompts=prompts)
        return Prediction(semantics=labels, density=density, gaussians=g)

    @torch.no_grad()
    def activations(self, model, batch: Batch, prototypes: Tensor,
                    ref_points: Tensor | None = None, query: bool = False, **kwargs) -> Tensor:
        """Per-prompt activation grid ``[B, X, Y, Z, K]`` of the last layer's Gaussians
        (:func:`gausstr.vocab.prompt_activations`; ``kwargs`` e.g. ``prompts``, ``mode``;
        ``query``: of the queries' Gaussians, see :meth:`gaussians`)."""
        from . import vocab as vocab_mod

        _check_prototypes(model, prototypes)
        g = self.gaussians(model, batch, ref_points, query=query)
        return vocab_mod.prompt_activations(g, prototypes.to(g.features), self.vocab, **kwargs)


def _check_prototypes(model, prototypes: Tensor) -> None:
    C = model.cfg.feature_dim
    if prototypes.ndim != 2 or prototypes.shape[1] != C:
        raise GausstrError(f"text prototypes must be [K, {C}] (model.feature_dim), got "
                           f"{tuple(prototypes.shape)}; use prototypes made for this VFM")


# ------------------------------------------------------------ open-vocabulary queries


def gaussian_query_probabilities(gaussians, prototypes, query_idx: list[int],
                                 temperature: float = QUERY_TEMPERATURE):
    """Each Gaussian's probability of the queried prompts: ``softmax(temperature x cos(f_G,
    T_k))`` over all ``K`` prototypes, the ``Q`` queried columns.

    Args:
        gaussians: ``[B, M, ...]`` (``features [B, M, C]``); prototypes: ``[K, C]``;
        query_idx: the ``Q`` queried rows of ``prototypes``.
    Returns:
        ``[B, M, Q]`` in [0, 1] (float32).
    """
    import torch.nn.functional as F

    protos = prototypes.to(gaussians.features.device).float()
    cos = F.normalize(gaussians.features.float(), dim=-1) @ F.normalize(protos, dim=-1).T
    return torch.softmax(temperature * cos, dim=-1)[..., list(query_idx)]


def voxel_query_activations(gaussians, prototypes, query_idx: list[int], cfg,
                            temperature: float = QUERY_TEMPERATURE):
    """The voxel grid of :func:`gausstr.viz.pictures.query_maps`: per voxel, the density-weighted mean of its
    Gaussians' :func:`gaussian_query_probabilities`, 0 in free voxels (density ``<=
    cfg.vocab.density_threshold``).

    Args:
        gaussians: one frame's :class:`Gaussians` (``B = 1``, ego frame, metres).
        prototypes: ``[K, C]``; query_idx: the ``Q`` queried rows; cfg: the run's config.
    Returns:
        ``[X, Y, Z, Q]`` probabilities in [0, 1] (``[200, 200, 16, Q]`` on the Occ3D grid).
    """
    probs = gaussian_query_probabilities(gaussians, prototypes, query_idx, temperature)
    return _voxel_mean(gaussians, probs, cfg)


def _voxel_mean(gaussians, probs, cfg):
    """``probs [1, M, Q]`` of one frame's Gaussians -> their density-weighted mean per voxel
    ``[X, Y, Z, Q]``, 0 in free voxels (:func:`voxel_query_activations`)."""
    from .voxelize import voxelize

    vc = cfg.vocab
    # one voxelisation gives both the density and the density-weighted mean probabilities
    density, act = voxelize(gaussians.means, gaussians.covariances, gaussians.opacities, probs,
                            vol_range=tuple(vc.vol_range), voxel_size=vc.voxel_size,
                            memory_cap_mb=vc.memory_cap_mb, filter=vc.filter_gaussians,
                            filter_opacity=vc.filter_opacity, filter_scale=vc.filter_scale)
    occupied = (density[0] > vc.density_threshold).to(act.dtype)
    return (act[0] * occupied[..., None]).clamp(0, 1)
