"""Training, evaluation and prediction (``gausstr train`` / ``eval`` / ``predict``).

Plain functions (for scripts and ``gausstr demo``):

- ``train(cfg, out_dir=None, resume=False, device=None, *, model=None, criterion=None, ...)
  -> Path`` of the final ``model.pt``;
- ``evaluate(cfg=None, checkpoint=None, *, baseline=None, pred_dir=None, gt_root=None,
  index=None, split=None, save_pred=None, mask=None, out=None, device=None) -> dict``;
- ``predict(checkpoint, index, split="val", out="predictions", device=None) -> Path``;
- ``score_predictions(pred_dir, gt_root=None, index=None, split=None, mask="camera") -> dict``;
- ``load_model(path, cfg=None) -> (model, cfg, prototypes, prompts)``.

CLI handlers: ``cli_train``, ``cli_eval``, ``cli_predict``.

Modules: ``train`` (the training run and its optimizer steps; the losses are the criterion's,
:class:`gausstr.model.criterion.Criterion`), ``plan`` (steps, epochs, the frames' order),
``resume`` (where a run continues), ``optimiser`` (AdamW, schedule, clipping), ``health``
(skipped and collapsed steps), ``run_log`` (log.jsonl, TensorBoard, progress),
``run_checkpoints`` (the run directory's checkpoints), ``run_lock`` (one owner per run
directory: the lock file, write failures in one line), ``evaluate`` (a checkpoint, baseline or
saved predictions over a split), ``scoring`` (saved predictions against the labels, their
files checked first), ``train_state`` (the resumable training checkpoints). Processes and
devices: ``gausstr.distributed``; seeds: ``gausstr.seeding``; data loaders: ``gausstr.data``.
"""

from .evaluate import (
    cli_eval,
    cli_predict,
    evaluate,
    load_model,
    predict,
    save_prediction,
    score_predictions,
)
from .train import cli_train, final_checkpoint_path, lr_factor, train

__all__ = [
    "train", "evaluate", "predict", "score_predictions", "load_model", "save_prediction",
    "final_checkpoint_path", "lr_factor", "cli_train", "cli_eval", "cli_predict",
]
