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
pooled over all pairs and per pair kind.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import hydra
from omegaconf import DictConfig

from dg_plugin.depth import GroundTruthDepth, SGBMDepth
from dg_plugin.io import write_atomic
from dg_plugin.labels import LabelConfig, compute_pair_labels, label_quality, reference_labels
from dg_plugin.labels.pipeline import FrameCache

log = logging.getLogger(__name__)

REPORT_KEYS = ("data", "num_sequences", "num_pairs", "pairs_by_split", "pairs_by_kind",
               "generation_s", "evaluation_s", "quality")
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
    quality = {}
    # Real datasets (has_ground_truth False) have no exact depth to measure the labels against.
    if getattr(datamodule, "has_ground_truth", True):
        quality = quality_report(items, datamodule.features_fn,
                                 {"gt": GroundTruthDepth(), "sgbm": SGBMDepth()},
                                 getattr(datamodule, "label_config", LabelConfig()))
    report = {
        "data": cfg.data.get("_target_"),
        "num_sequences": len(items),
        "num_pairs": sum(len(item.pairs) for item in items),
        "pairs_by_split": dict(Counter(item.split for item in items for _ in item.pairs)),
        "pairs_by_kind": dict(Counter(pair.kind for item in items for pair in item.pairs)),
        "generation_s": generation_s,
        "evaluation_s": time.perf_counter() - start,
        "quality": quality,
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
