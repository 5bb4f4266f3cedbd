"""Which training scenes carry labels (``train.labels``), and the label terms' class weights.

Semi-supervised training: ``train.labels.scenes`` names the labelled scenes, else
``train.labels.fraction`` of the training split's scenes are drawn: ``round(fraction x S)``
of the ``S`` scenes (at least one), the first of a permutation of the sorted scene names by a
generator seeded with ``train.labels.subset_seed``, so the choice depends on the scene names,
the fraction and the seed only (not on the run seed, the data order or the process count).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..errors import GausstrError

__all__ = ["label_scenes", "class_weights"]


def label_scenes(cfg, scenes: list[str]) -> list[str]:
    """The labelled scenes, sorted, of the training split's ``scenes`` (module docstring)."""
    lc = cfg.train.labels
    names = sorted(set(scenes))
    if lc.scenes:
        unknown = sorted(set(lc.scenes) - set(names))
        if unknown:
            shown = ", ".join(names[:6]) + (", ..." if len(names) > 6 else "")
            raise GausstrError(f"train.labels.scenes names scenes not in the training split: "
                               f"{unknown}; its scenes are {shown}")
        return sorted(set(lc.scenes))
    if not names:
        raise GausstrError("train.labels: the training split has no scenes")
    n = min(len(names), max(1, int(math.floor(lc.fraction * len(names) + 0.5))))
    perm = torch.randperm(len(names), generator=torch.Generator().manual_seed(lc.subset_seed))
    return sorted(names[int(i)] for i in perm[:n])


def class_weights(dataset, indices, num_labels: int, mask: str = "camera") -> torch.Tensor:
    """``[num_labels]`` float32 cross-entropy weights ``1 / ln(1.02 + share)`` (the share of
    each label among the scored voxels -- under ``mask``, as ``train.labels.mask`` -- of the
    samples ``indices`` of ``dataset``, read with :meth:`gausstr.data.OccDataset.read_labels`),
    scaled to mean 1 over the labels seen; 0 for labels never seen."""
    from ..metrics.occupancy import MASK_FIELDS

    names = MASK_FIELDS[mask]
    counts = np.zeros(num_labels, np.int64)
    for i in indices:
        lab = dataset.read_labels(i)
        sem = np.asarray(lab["semantics"]).reshape(-1)
        keep = np.ones(sem.shape, bool)
        for n in names:
            if lab.get(n) is None:
                raise GausstrError(f"train.labels.mask={mask} needs {n} in the labels; set "
                                   "train.labels.mask=none or write the masks")
            keep &= np.asarray(lab[n]).reshape(-1).astype(bool)
        sem = sem[keep]
        counts += np.bincount(sem[sem < num_labels], minlength=num_labels)[:num_labels]
    total = counts.sum()
    if total == 0:
        raise GausstrError("train.labels.class_weighting=frequency: the labelled frames hold "
                           "no scored voxel")
    seen = counts > 0
    w = np.zeros(num_labels)
    w[seen] = 1.0 / np.log(1.02 + counts[seen] / total)
    w[seen] /= w[seen].mean()
    return torch.tensor(w, dtype=torch.float32)
