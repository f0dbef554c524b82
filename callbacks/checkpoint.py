"""ModelCheckpoint that follows the pose AUC when the run computes it, else the loss."""

from __future__ import annotations

import logging
import math

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

log = logging.getLogger(__name__)


class MatchingCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` monitoring ``monitor`` (``val/auc@20``, maximised) when the trainer
    has a :class:`callbacks.matching_metrics.MatchingMetrics` callback, which logs it, and
    ``fallback_monitor`` (``val/loss``, minimised) otherwise, e.g. for data without poses.

    The choice is made in ``setup``, before any checkpoint is written or restored. All other
    arguments are those of ``ModelCheckpoint`` (``save_last``, ``save_top_k``, ...).

    With ``save_last``, ``last.ckpt`` is written after every epoch. Lightning 2.6 rewrites it only
    when a best checkpoint was saved in the same step, which leaves a stale ``last.ckpt`` after
    epochs that do not improve the monitored metric and breaks ``ckpt_path=last`` resuming; the
    private helpers used here are those of the pinned Lightning (constraints.txt).

    Args:
        fallback_monitor: the metric to monitor without pose metrics.
        fallback_mode: ``min`` or ``max`` for ``fallback_monitor``.
    """

    def __init__(self, *args, fallback_monitor: str = "val/loss", fallback_mode: str = "min",
                 **kwargs) -> None:
        super().__init__(*args, **kwargs)
        if fallback_mode not in ("min", "max"):
            raise ValueError(f"fallback_mode must be 'min' or 'max', got {fallback_mode!r}")
        self.fallback_monitor = fallback_monitor
        self.fallback_mode = fallback_mode

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        from callbacks.matching_metrics import MatchingMetrics

        has_pose_metrics = any(isinstance(c, MatchingMetrics) for c in trainer.callbacks)
        if self.monitor is not None and not has_pose_metrics:
            log.info("No MatchingMetrics callback: checkpoints monitor %s (%s) instead of %s",
                     self.fallback_monitor, self.fallback_mode, self.monitor)
            self.monitor = self.fallback_monitor
            self.mode = self.fallback_mode
            self.kth_value = torch.tensor(math.inf if self.mode == "min" else -math.inf)
        super().setup(trainer, pl_module, stage)

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        self._save_last_every_epoch(trainer, at_train_epoch_end=False)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        self._save_last_every_epoch(trainer, at_train_epoch_end=True)

    def _save_last_every_epoch(self, trainer: pl.Trainer, at_train_epoch_end: bool) -> None:
        if not self.save_last or self._should_save_on_train_epoch_end(trainer) != at_train_epoch_end:
            return
        if self._should_skip_saving_checkpoint(trainer):  # also: already saved at this step
            return
        self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
