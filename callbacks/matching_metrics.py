"""Lightning callback that reports the matching metrics of :mod:`dg_plugin.metrics` per split."""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Mapping
from typing import Any

import lightning.pytorch as pl
import torch
from lightning.pytorch.utilities import rank_zero_only

from dg_plugin.io import write_atomic
from dg_plugin.metrics import aggregate, batch_statistics, format_table


class MatchingMetrics(pl.Callback):
    """Collect per-pair statistics every validation / test batch; aggregate and log at epoch end.

    The LightningModule's ``validation_step`` / ``test_step`` return
    ``{"pred": pred, "batch": batch}``; without ``"batch"`` the hook's own ``batch`` is used.
    Statistics of all dataloaders of a stage are pooled. Under DDP the per-pair statistics of
    every rank are gathered before aggregation, so each rank logs the same numbers.
    Logged keys are ``{stage}/{key}`` for every key of :func:`dg_plugin.metrics.aggregate`, with
    ``stage`` ``val`` or ``test``; the last aggregate of a stage stays in ``self.metrics[stage]``.
    The sanity check is aggregated (so that a broken batch fails early) but not logged.

    Batches that carry ``H_0to1`` (homography pairs, e.g. ``data=homography`` / ``hpatches``)
    are scored by the estimated homography instead of a pose: ``{stage}/h_auc@1/3/5`` are
    logged and the pose AUCs are absent when no pair of the stage has a pose.

    When a step also returns ``matcher_seconds`` (the matcher's forward time on the batch, as
    :class:`dg_plugin.lit_module.MatcherModule` does), ``{stage}/ms_per_pair`` is logged too: the
    summed time over the split divided by its pairs, in milliseconds.

    After testing, global rank 0 prints :func:`dg_plugin.metrics.format_table` and, when
    ``output_dir`` is set, writes atomically ``{output_dir}/metrics.json`` (the ``test/...`` metrics
    plus ``model`` and ``data``) and ``{output_dir}/test_pairs.csv`` (one row per test pair, in
    loader order: its label file or name and every value of :func:`dg_plugin.metrics.pair_statistics`, pose
    errors in degrees with ``inf`` for a failed estimate; homography pairs fill
    ``homography_error`` in pixels and leave the pose columns empty), which the comparison plots
    read.

    Args:
        ransac_px: RANSAC threshold in pixels for the relative-pose estimate.
        homography_ransac_px: RANSAC reprojection threshold in pixels for the homography
            estimate of homography pairs.
        output_dir: where ``metrics.json`` goes; None writes no file.
        model_name: ``model`` entry of ``metrics.json``; None uses the LightningModule's class name.
        data_name: ``data`` entry of ``metrics.json``; None uses the datamodule's class name.
    """

    def __init__(
        self,
        ransac_px: float = 1.0,
        output_dir: str | None = None,
        model_name: str | None = None,
        data_name: str | None = None,
        homography_ransac_px: float = 3.0,
    ) -> None:
        super().__init__()
        if ransac_px <= 0:
            raise ValueError(f"ransac_px must be positive, got {ransac_px}")
        if homography_ransac_px <= 0:
            raise ValueError(f"homography_ransac_px must be positive, got {homography_ransac_px}")
        self.ransac_px = float(ransac_px)
        self.homography_ransac_px = float(homography_ransac_px)
        self.output_dir = output_dir
        self.model_name = model_name
        self.data_name = data_name
        self.metrics: dict[str, dict[str, float]] = {}
        self.pairs: dict[str, list[dict[str, Any]]] = {}
        self._stats: dict[str, list[dict[str, Any]]] = {"val": [], "test": []}
        self._seconds: dict[str, list[float]] = {"val": [], "test": []}

    # -- collecting ------------------------------------------------------------------------------

    def _collect(self, stage: str, outputs: Any, batch: Any) -> None:
        if not isinstance(outputs, Mapping) or "pred" not in outputs:
            raise TypeError(
                f"MatchingMetrics needs the {stage} step to return a dict with 'pred' (and "
                f"optionally 'batch'), got {type(outputs).__name__}"
            )
        pair_batch = outputs.get("batch", batch)
        stats = batch_statistics(outputs["pred"], pair_batch, self.ransac_px,
                                 self.homography_ransac_px)
        names = pair_names(pair_batch, len(stats))
        for name, pair in zip(names, stats):
            pair["pair"] = name
        self._stats[stage].extend(stats)
        if outputs.get("matcher_seconds") is not None:
            self._seconds[stage].append(float(outputs["matcher_seconds"]))

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._stats["val"], self._seconds["val"] = [], []

    def on_test_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._stats["test"], self._seconds["test"] = [], []

    def on_validation_batch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._collect("val", outputs, batch)

    def on_test_batch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        outputs: Any,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        self._collect("test", outputs, batch)

    # -- reporting -------------------------------------------------------------------------------

    def _gathered(self, trainer: pl.Trainer, local: list[Any]) -> list[Any]:
        if (
            trainer.world_size > 1
            and torch.distributed.is_available()
            and torch.distributed.is_initialized()
        ):
            gathered: list[Any] = [None] * torch.distributed.get_world_size()
            torch.distributed.all_gather_object(gathered, local)
            return [item for rank_items in gathered for item in rank_items]
        return list(local)

    def _aggregate_and_log(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str
    ) -> dict[str, float]:
        stats = self._gathered(trainer, self._stats[stage])
        metrics = aggregate(stats)
        seconds = self._gathered(trainer, self._seconds[stage])
        if seconds and stats:
            metrics["ms_per_pair"] = 1000.0 * sum(seconds) / len(stats)
        self.metrics[stage] = metrics
        self.pairs[stage] = stats
        self._stats[stage], self._seconds[stage] = [], []
        if not trainer.sanity_checking:
            # Every rank holds the gathered numbers already, so no further reduction is needed.
            pl_module.log_dict(
                {f"{stage}/{key}": float(value) for key, value in metrics.items()},
                sync_dist=False,
            )
        return metrics

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._aggregate_and_log(trainer, pl_module, "val")

    def on_test_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        metrics = self._aggregate_and_log(trainer, pl_module, "test")
        self._report(trainer, pl_module, metrics)

    @rank_zero_only
    def _report(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, metrics: dict[str, float]
    ) -> None:
        model = self.model_name or type(pl_module).__name__
        datamodule = getattr(trainer, "datamodule", None)
        data = self.data_name or (type(datamodule).__name__ if datamodule is not None else None)
        print(format_table(metrics, title=f"test metrics: model={model} data={data}"))
        if self.output_dir is None:
            return
        record: dict[str, Any] = {"model": model, "data": data}
        record.update({f"test/{key}": float(value) for key, value in metrics.items()})
        write_json_atomic(os.path.join(self.output_dir, "metrics.json"), record)
        write_pairs_csv(os.path.join(self.output_dir, "test_pairs.csv"), self.pairs["test"])


def pair_names(batch: Mapping[str, Any], num_pairs: int) -> list[str]:
    """A name per pair of a batch: its label file ``path`` (unique across sequences), else its
    ``name``, else ``""``."""
    for key in ("path", "name"):
        values = batch.get(key)
        if isinstance(values, (list, tuple)) and len(values) == num_pairs:
            return [str(v) for v in values]
    return [""] * num_pairs


PAIR_COLUMNS = ("pair", "pose_error", "rotation_error", "translation_error", "rotation_only",
                "num_keypoints0", "num_keypoints1", "num_matches", "num_correct",
                "num_moving_matches", "num_moving0", "num_moving1", "num_matched_moving0",
                "num_matched_moving1", "homography_error")
"""Columns of ``test_pairs.csv``, in order."""


def write_pairs_csv(path: str, pairs: list[dict[str, Any]]) -> None:
    """Per-pair statistics as CSV (``inf`` / ``nan`` spelled so that ``float()`` reads them)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=PAIR_COLUMNS, extrasaction="ignore",
                            lineterminator="\n")
    writer.writeheader()
    for pair in pairs:
        writer.writerow({key: pair.get(key, "") for key in PAIR_COLUMNS})
    write_atomic(path, buffer.getvalue())


def write_json_atomic(path: str, record: dict[str, Any]) -> None:
    """Write ``record`` as strict JSON to ``path`` so that readers never see a partial file."""
    # allow_nan=False: every aggregated metric is finite by construction, keep the file strict JSON.
    write_atomic(path, json.dumps(record, indent=2, sort_keys=True, allow_nan=False) + "\n")
