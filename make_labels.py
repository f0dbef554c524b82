"""Make pseudo-labels and a label-quality report: ``python make_labels.py data=street``.

``make_labels(cfg)`` is a plain function (tests call it directly); ``main`` is the Hydra wrapper.
It works for any datamodule with

- ``prepare_data()``: writes sequences, features and labels (reusing what exists);
- ``sequences()``: the labelled sequences, each with ``split``, ``name``, ``sequence`` (a
  :class:`~dg_plugin.labels.LabelSequence` with ground truth) and ``pairs``;
- ``features_fn`` and optionally ``label_config`` (a :class:`~dg_plugin.labels.LabelConfig`)
  and ``report_path`` (else ``<paths.cache_dir>/label_quality.json``).

The report compares the pipeline's labels with labels from exact geometry
(:func:`dg_plugin.labels.reference_labels`), once with ground-truth depth and once with SGBM,
pooled over all pairs and per pair kind, and sweeps the moving-detection threshold for the
paper's Chamfer test and the refinements of :mod:`dg_plugin.labels.moving` (``moving_sweep``).
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import hydra
import numpy as np
from omegaconf import DictConfig

from dg_plugin.depth import GroundTruthDepth, SGBMDepth
from dg_plugin.io import write_atomic
from dg_plugin.labels import LabelConfig, MovingConfig, compute_pair_labels, \
    detect_moving_instances, label_quality, reference_labels
from dg_plugin.labels.protocol import instance_moved, valid_pose
from dg_plugin.labels.pipeline import FrameCache

log = logging.getLogger(__name__)

REPORT_KEYS = ("data", "num_sequences", "num_pairs", "pairs_by_split", "pairs_by_kind",
               "generation_s", "evaluation_s", "quality", "moving_sweep")
_KEEP = ("gt_matches0", "gt_matches1", "moving0", "moving1", "instance_ids", "instance_moving",
         "instance_chamfer")


def quality_report(items: Iterable[Any], features_fn: Callable[..., Mapping[str, Any]],
                   depth_sources: Mapping[str, Callable[..., Any]],
                   config: LabelConfig = LabelConfig()) -> dict[str, Any]:
    """``{source: label_quality dict + by_kind}`` pooled over every pair of every sequence.

    Args:
        items: labelled sequences (``sequence`` and ``pairs`` attributes).
        features_fn: the features the labels were made with.
        depth_sources: name -> depth source to label with.
        config: label parameters.
    """
    items = list(items)
    report: dict[str, Any] = {}
    for source_name, source in depth_sources.items():
        labels, truths, kinds = [], [], []
        for item in items:
            cache = FrameCache(item.sequence, features_fn, source)
            for pair in item.pairs:
                label = compute_pair_labels(item.sequence, pair, features_fn, source, config,
                                            cache)
                if label is None:
                    continue
                truth = reference_labels(item.sequence, pair, label["keypoints0"],
                                         label["keypoints1"], config)
                if truth is None:
                    continue
                labels.append({k: label[k] for k in _KEEP})
                truths.append(truth)
                kinds.append(pair.kind)
        quality = label_quality(labels, truths)
        quality["by_kind"] = {
            kind: label_quality([l for l, k in zip(labels, kinds) if k == kind],
                                [t for t, k in zip(truths, kinds) if k == kind])
            for kind in sorted(set(kinds))}
        report[source_name] = quality
    return report


SWEEP_THRESHOLDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.75, 1.0, 1.5, 2.0, 5.0)


def moving_variants(config: MovingConfig) -> dict[str, MovingConfig]:
    """The configured Chamfer test and the steps from the paper's test to it, for the sweep."""
    return {
        "paper_mean": replace(config, percentile=None, covisible=False, max_depth=None),
        "covisible_mean": replace(config, percentile=None, max_depth=None),
        "covisible_p75": replace(config, percentile=75.0, max_depth=None),
        "configured": config,
    }


def moving_sweep(items: Iterable[Any], depth_sources: Mapping[str, Callable[..., Any]],
                 variants: Mapping[str, MovingConfig],
                 thresholds: Iterable[float] = SWEEP_THRESHOLDS) -> dict[str, Any]:
    """Instance-level precision / recall of moving detection per depth source, Chamfer variant
    and threshold over the temporal pairs (truth: :func:`dg_plugin.labels.protocol.
    instance_moved`, for instances in both frames' masks).

    Returns:
        ``{source: {variant: {"instances", "decided", "true_moving", "true_moving_decided",
        "thresholds": {t: {"precision", "recall", "recall_all"}}}}}``; precision and recall over
        the decided instances, ``recall_all`` over all of them.
    """
    items = list(items)
    thresholds = list(thresholds)
    out: dict[str, Any] = {}
    for source_name, source in depth_sources.items():
        values: dict[str, list[tuple[float, bool]]] = {name: [] for name in variants}
        totals: Counter = Counter()
        for item in items:
            seq = item.sequence
            K = np.asarray(seq.K, np.float64)
            depth: dict[int, np.ndarray] = {}
            for pair in item.pairs:
                if pair.kind != "temporal":
                    continue
                frames = [seq.frame(i) for i in (pair.index0, pair.index1)]
                truth = instance_moved(seq, *frames)
                poses = [valid_pose(f) for f in frames]
                if truth is None or any(p is None for p in poses):
                    continue
                for frame in frames:
                    if frame.index not in depth:
                        depth[frame.index] = source(frame, K, float(seq.baseline))
                ids = set(np.intersect1d(
                    np.unique(frames[0].instance[frames[0].instance > 0]),
                    np.unique(frames[1].instance[frames[1].instance > 0])).tolist())
                totals["instances"] += len(ids)
                totals["true_moving"] += sum(truth.get(i, False) for i in ids)
                for name, variant in variants.items():
                    result = detect_moving_instances(
                        frames[0].instance, depth[frames[0].index], poses[0], frames[1].instance,
                        depth[frames[1].index], poses[1], K, variant)
                    for instance_id, chamfer in zip(result.instance_ids.tolist(),
                                                    result.chamfer.tolist()):
                        if instance_id in ids and np.isfinite(chamfer):
                            values[name].append((chamfer, bool(truth.get(instance_id, False))))
        report = {}
        for name, found in values.items():
            chamfer = np.array([c for c, _ in found])
            true = np.array([t for _, t in found], bool)
            sweep = {}
            for threshold in thresholds:
                predicted = chamfer > threshold
                correct = int((predicted & true).sum())
                sweep[str(threshold)] = {
                    "precision": float(correct / predicted.sum()) if predicted.any() else None,
                    "recall": float(correct / true.sum()) if true.any() else None,
                    "recall_all": (float(correct / totals["true_moving"])
                                   if totals["true_moving"] else None)}
            report[name] = {"instances": totals["instances"], "decided": len(found),
                            "true_moving": totals["true_moving"],
                            "true_moving_decided": int(true.sum()), "thresholds": sweep}
        out[source_name] = report
    return out


def make_labels(cfg: DictConfig) -> dict[str, Any]:
    """Prepare ``cfg.data``'s labels, write the quality report JSON and return it."""
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    for method in ("prepare_data", "sequences"):
        if not callable(getattr(datamodule, method, None)):
            raise TypeError(f"{type(datamodule).__name__} has no {method}(); make_labels.py "
                            f"needs a datamodule that exposes its labelled sequences")
    start = time.perf_counter()
    datamodule.prepare_data()
    items = list(datamodule.sequences())
    generation_s = time.perf_counter() - start
    start = time.perf_counter()
    quality, sweep = {}, {}
    # Real datasets (has_ground_truth False) have no exact depth to measure the labels against.
    if getattr(datamodule, "has_ground_truth", True):
        label_config = getattr(datamodule, "label_config", LabelConfig())
        sources = {"gt": GroundTruthDepth(), "sgbm": SGBMDepth()}
        quality = quality_report(items, datamodule.features_fn, sources, label_config)
        sweep = moving_sweep(items, sources, moving_variants(label_config.moving))
    report = {
        "data": cfg.data.get("_target_"),
        "num_sequences": len(items),
        "num_pairs": sum(len(item.pairs) for item in items),
        "pairs_by_split": dict(Counter(item.split for item in items for _ in item.pairs)),
        "pairs_by_kind": dict(Counter(pair.kind for item in items for pair in item.pairs)),
        "generation_s": generation_s,
        "evaluation_s": time.perf_counter() - start,
        "quality": quality,
        "moving_sweep": sweep,
    }
    path = Path(getattr(datamodule, "report_path", None)
                or Path(cfg.paths.cache_dir) / "label_quality.json")
    write_atomic(path, json.dumps(report, indent=1))
    report["report_path"] = str(path)
    log.info("Wrote the label-quality report to %s", path)
    return report


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> None:
    report = make_labels(cfg)
    for source, quality in report["quality"].items():
        numbers = {k: v for k, v in quality.items() if isinstance(v, float)}
        print(f"{source}: " + ", ".join(f"{k}={v:.3f}" for k, v in numbers.items()))
    print(f"{report['num_pairs']} pairs; report: {report['report_path']}")


if __name__ == "__main__":
    main()
