"""How far a matcher's pose AUC lies from its peer's on the same pairs: the difference and its
paired bootstrap interval.

::

    python tools/analysis/pose_auc_interval.py \
        --reference logs/release/xfeat/gates_refs/street/1_lighterglue_pretrained/test_pairs.csv \
        logs/release/xfeat/eval_dense/gates_0.1/street/0_dynamicglue_lg/test_pairs.csv \
        logs/release/xfeat/eval_dense/gates_0.5/street/0_dynamicglue_lg/test_pairs.csv

The street gate asks for an AUC@20 at most 1 point below the peer's, on 112 test pairs. A few
pairs decide such a gap: one pair that goes from 0 to 25 degrees moves the AUC@20 by 0.9
points. This tool reads the per-pair pose errors that ``eval.py`` writes
(``<run>/test_pairs.csv``, columns ``pair`` and ``pose_error``), pairs the runs by ``pair``,
and resamples the pairs with replacement: the AUC of the matcher minus the AUC of the reference
on each resample, the percentile interval of those differences. A gap whose interval excludes
zero is the matchers'; one whose interval spans it is not decided by that split. Prints a
markdown table (AUC in points, as the gate tables); ``--out`` writes it with the numbers as
JSON.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin from a checkout


def read_pose_errors(path: Path) -> dict[str, float]:
    """``pair -> pose error`` (degrees; inf = no pose) of one ``test_pairs.csv``.

    Raises:
        ValueError: no ``pair`` / ``pose_error`` column, a pair twice, or an error that is NaN,
            negative or not a number (the file and the row are named).
    """
    path = Path(path)
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = {"pair", "pose_error"} - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"{path}: needs the columns pair and pose_error "
                             f"(eval.py's test_pairs.csv), missing {sorted(missing)}")
        errors: dict[str, float] = {}
        for line, row in enumerate(reader, start=2):
            try:
                error = float(row["pose_error"])
            except (TypeError, ValueError):
                raise ValueError(f"{path}, line {line}: pose_error must be a number of "
                                 f"degrees (inf = no pose), got {row['pose_error']!r}") from None
            if math.isnan(error) or error < 0:
                raise ValueError(f"{path}, line {line}: pose_error must be >= 0 degrees or "
                                 f"inf, got {error}")
            if row["pair"] in errors:
                raise ValueError(f"{path}, line {line}: pair {row['pair']!r} appears twice")
            errors[row["pair"]] = error
    if not errors:
        raise ValueError(f"{path}: holds no pair")
    return errors


def paired_auc_difference(model: Sequence[float], reference: Sequence[float],
                          threshold: float = 20.0, confidence: float = 0.95,
                          resamples: int = 10_000, seed: int = 0) -> dict[str, float | int]:
    """AUC@threshold of ``model`` minus that of ``reference`` on the same pairs, with a
    percentile bootstrap interval over the pairs (the same resampled pairs for both).

    Args:
        model, reference: (K,) pose errors in degrees of the same K pairs, in the same order
            (inf = no pose).
        threshold: of the AUC, degrees (> 0).
        confidence: of the interval, in (0, 1).
        resamples: bootstrap resamples (>= 1).
        seed: of the resampling generator.

    Returns:
        ``{"pairs", "model", "reference", "difference", "low", "high"}``: the AUCs and their
        difference in [0, 1] units (:func:`dg_plugin.metrics.pose_auc`), the interval's ends.
    """
    from dg_plugin.metrics import pose_auc
    from dg_plugin.vo.stats import paired_samples

    model, reference = paired_samples(model, reference, "pairs", "the AUC differences")
    for name, values in (("model", model), ("reference", reference)):
        if np.isnan(values).any() or (values < 0).any():
            raise ValueError(f"{name} pose errors must be >= 0 degrees or inf, got NaN or a "
                             f"negative value")
    if not threshold > 0:
        raise ValueError(f"threshold must be > 0 degrees, got {threshold}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    if int(resamples) < 1:
        raise ValueError(f"resamples must be >= 1, got {resamples}")
    auc_model = pose_auc(model, [threshold])[0]
    auc_reference = pose_auc(reference, [threshold])[0]
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, model.size, size=(int(resamples), model.size))
    differences = np.array([pose_auc(model[p], [threshold])[0]
                            - pose_auc(reference[p], [threshold])[0] for p in picks])
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(differences, [alpha, 1.0 - alpha])
    return {"pairs": int(model.size), "model": auc_model, "reference": auc_reference,
            "difference": auc_model - auc_reference, "low": float(low), "high": float(high)}


def compare_runs(reference: Path, runs: Sequence[Path], threshold: float = 20.0,
                 resamples: int = 10_000) -> list[dict[str, Any]]:
    """One :func:`paired_auc_difference` per run against ``reference``, on the pairs of the
    reference. A run that lacks one of them is refused (the pairs are named)."""
    ref = read_pose_errors(reference)
    pairs = sorted(ref)
    rows = []
    for run in runs:
        errors = read_pose_errors(run)
        missing = sorted(set(ref) - set(errors))
        if missing:
            raise ValueError(f"{run} lacks {len(missing)} pair(s) of the reference {reference}, "
                             f"e.g. {missing[0]!r}: compare runs of the same split")
        result = paired_auc_difference([errors[p] for p in pairs], [ref[p] for p in pairs],
                                       threshold=threshold, resamples=resamples)
        rows.append({"run": str(run), **result})
    return rows


def markdown(rows: Sequence[dict[str, Any]], reference: Path, threshold: float) -> str:
    t = f"{threshold:g}"
    lines = [f"reference: {reference}", "",
             f"| run | pairs | AUC@{t} | reference | difference | 95% interval |",
             "|---|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['run']} | {r['pairs']} | {100 * r['model']:.2f} | "
                     f"{100 * r['reference']:.2f} | {100 * r['difference']:+.2f} | "
                     f"{100 * r['low']:+.2f} to {100 * r['high']:+.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="test_pairs.csv of the matchers")
    parser.add_argument("--reference", type=Path, required=True,
                        help="test_pairs.csv of the peer, on the same split")
    parser.add_argument("--threshold", type=float, default=20.0, help="AUC threshold, degrees")
    parser.add_argument("--resamples", type=int, default=10_000)
    parser.add_argument("--out", type=Path, help="results JSON (a .md is written beside it)")
    args = parser.parse_args(argv)
    rows = compare_runs(args.reference, args.runs, args.threshold, args.resamples)
    text = markdown(rows, args.reference, args.threshold)
    print(text)
    if args.out:
        from dg_plugin.io import write_atomic

        write_atomic(args.out, json.dumps({"reference": str(args.reference),
                                           "threshold": args.threshold, "rows": rows},
                                          indent=1) + "\n")
        write_atomic(args.out.with_suffix(".md"), text)
    return rows


if __name__ == "__main__":
    main()
