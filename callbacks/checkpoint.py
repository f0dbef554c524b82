"""ModelCheckpoint that follows the pose AUC when the run computes it, the homography AUC on
homography data, else the loss."""

from __future__ import annotations

import logging
import math
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.callbacks import ModelCheckpoint

log = logging.getLogger(__name__)


class MatchingCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` monitoring the first of these that the validation logs:

    1. ``monitor`` (``val/auc@20``, maximised), logged by
       :class:`callbacks.matching_metrics.MatchingMetrics` for pairs with a pose;
    2. ``homography_monitor`` (``val/h_auc@5``, maximised), logged by ``MatchingMetrics`` instead
       of the pose AUCs on homography data (``data=homography``);
    3. ``fallback_monitor`` (``val/loss``, minimised).

    Without a ``MatchingMetrics`` callback the fallback is chosen in ``setup``, before any
    checkpoint is written or restored. With one, the choice is made once per fit, after the first
    validation (sanity check excluded) and before its checkpoint is saved: which AUCs are logged
    depends on the data. The chosen monitor is saved in the checkpoint's callback state (under a
    key of the configured ``monitor``, so that a resumed run finds it) and taken up again on
    resume. All other arguments are those of ``ModelCheckpoint`` (``save_last``, ``save_top_k``,
    ...).

    With ``save_last``, ``last.ckpt`` is written after every epoch. Lightning 2.6 rewrites it only
    when a best checkpoint was saved in the same step, which leaves a stale ``last.ckpt`` after
    epochs that do not improve the monitored metric and breaks ``ckpt_path=last`` resuming; the
    private helpers used here are those of the pinned Lightning (constraints.txt).

    Args:
        homography_monitor: the metric to monitor when the validation logs it and not
            ``monitor``; None to skip this step.
        homography_mode: ``min`` or ``max`` for ``homography_monitor``.
        fallback_monitor: the metric to monitor without pose or homography metrics.
        fallback_mode: ``min`` or ``max`` for ``fallback_monitor``.
    """

    def __init__(self, *args, homography_monitor: str | None = "val/h_auc@5",
                 homography_mode: str = "max", fallback_monitor: str = "val/loss",
                 fallback_mode: str = "min", **kwargs) -> None:
        super().__init__(*args, **kwargs)
        for name, mode in (("homography_mode", homography_mode), ("fallback_mode", fallback_mode)):
            if mode not in ("min", "max"):
                raise ValueError(f"{name} must be 'min' or 'max', got {mode!r}")
        self.homography_monitor = homography_monitor
        self.homography_mode = homography_mode
        self.fallback_monitor = fallback_monitor
        self.fallback_mode = fallback_mode
        # The monitor and mode that name the callback state (state_key), fixed before a fit.
        self._key_monitor, self._key_mode = self.monitor, self.mode
        self._monitor_chosen = True

    def _candidates(self) -> list[tuple[str, str]]:
        """(monitor, mode) in the order of preference (class docstring)."""
        candidates = [(self._key_monitor, self._key_mode)]
        if self.homography_monitor is not None:
            candidates.append((self.homography_monitor, self.homography_mode))
        return candidates + [(self.fallback_monitor, self.fallback_mode)]

    @property
    def state_key(self) -> str:
        return self._generate_state_key(
            monitor=self._key_monitor,
            mode=self._key_mode,
            every_n_train_steps=self._every_n_train_steps,
            every_n_epochs=self._every_n_epochs,
            train_time_interval=self._train_time_interval,
        )

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        from callbacks.matching_metrics import MatchingMetrics

        has_matching_metrics = any(isinstance(c, MatchingMetrics) for c in trainer.callbacks)
        if self.monitor is not None and not has_matching_metrics:
            if self.monitor != self.fallback_monitor:  # not again in the test after a fit
                log.info("No MatchingMetrics callback: checkpoints monitor %s (%s) instead of %s",
                         self.fallback_monitor, self.fallback_mode, self.monitor)
                self._switch_monitor(self.fallback_monitor, self.fallback_mode)
            # The state is named by what is monitored for the whole fit, as before this class
            # chose after validation: checkpoints of such runs keep resuming.
            self._key_monitor, self._key_mode = self.monitor, self.mode
        if stage == "fit":
            self._monitor_chosen = self.monitor is None or not has_matching_metrics
        super().setup(trainer, pl_module, stage)

    def _switch_monitor(self, monitor: str, mode: str) -> None:
        """Monitor ``monitor`` (``mode``) from now on, forgetting the best scores of the other."""
        self.monitor, self.mode = monitor, mode
        self.kth_value = torch.tensor(math.inf if mode == "min" else -math.inf)
        self.best_k_models = {}
        self.best_model_score = None
        self.best_model_path = self.kth_best_model_path = ""

    def _choose_monitor(self, trainer: pl.Trainer) -> None:
        """After the first validation of a fit: the first candidate that was logged."""
        if self._monitor_chosen or trainer.sanity_checking:
            return
        logged = self._monitor_candidates(trainer)
        chosen = next(((monitor, mode) for monitor, mode in self._candidates()
                       if monitor in logged), None)
        if chosen is None:  # no validation metric yet (e.g. validation every n epochs)
            return
        self._monitor_chosen = True
        if chosen[0] != self.monitor:
            log.info("The validation logs %s and not %s: checkpoints monitor %s (%s)",
                     chosen[0], self.monitor, *chosen)
            self._switch_monitor(*chosen)

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        saved = state_dict.get("monitor")
        resumed = next(((monitor, mode) for monitor, mode in self._candidates()
                        if monitor == saved), None)
        if resumed is not None and resumed[0] != self.monitor:
            # Scores of the saved monitor follow; the first validation checks the choice again.
            self.monitor, self.mode = resumed
        super().load_state_dict(state_dict)

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._choose_monitor(trainer)
        super().on_validation_end(trainer, pl_module)
        self._save_last_every_epoch(trainer, at_train_epoch_end=False)

    def on_train_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._choose_monitor(trainer)
        super().on_train_epoch_end(trainer, pl_module)
        self._save_last_every_epoch(trainer, at_train_epoch_end=True)

    def _save_last_every_epoch(self, trainer: pl.Trainer, at_train_epoch_end: bool) -> None:
        if not self.save_last or self._should_save_on_train_epoch_end(trainer) != at_train_epoch_end:
            return
        if self._should_skip_saving_checkpoint(trainer):  # also: already saved at this step
            return
        self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
