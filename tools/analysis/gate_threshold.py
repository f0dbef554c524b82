"""Choose a matcher's ``filter_threshold`` on the validation splits by the release gates' own
eight criteria.

::

    python tools/analysis/gate_threshold.py --candidate logs/release/xfeat/eval_tight3 \
        --reference logs/release/xfeat/eval_refs_val --features xfeat

Each folder holds the validation sweeps of ``tools/analysis/filter_sweep.py`` in the layout its
``--out`` gives them: ``<folder>/sweep/filter_sweep_street.json`` (``--data street``) and
``<folder>/sweep_h<N>/filter_sweep_homography.json`` (``--data homography --arg
features.max_keypoints=N``) for each ``N`` of ``--photo-keypoints``. The candidate's sweeps
hold a grid of thresholds; the reference's (the authors' matcher, at its own threshold) one
entry, or ``--reference-threshold``'s.

For every threshold of the candidate's grid (matchability filter 0) the street and photograph
criteria of :func:`tools.release.release_gates.gate_rows` are scored against the reference on
validation: M_mov and K_mov at most 25% of the reference's, AUC@20 at most 1 point below it,
P at least its, and at each ``N`` correct matches at least 90% of its and P at least its. The
pick is the threshold that meets the most criteria; ties go to the higher validation AUC@20,
then to the higher threshold. The test splits are never read: the gates score the pick on
them afterwards. Prints one markdown table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin and tools from a checkout

from tools.release.release_gates import BASELINES, gate_rows  # noqa: E402

CANDIDATE = "candidate"


def read_sweep(path: Path) -> dict[float, dict[str, float]]:
    """threshold -> metrics of a ``filter_sweep`` JSON, the entries with matchability 0 only.

    Raises:
        FileNotFoundError: no such file (the message names the ``filter_sweep`` run it needs).
        ValueError: a key that is not ``"<threshold>,<matchability>"``, or no entry with
            matchability 0.
    """
    if not path.is_file():
        raise FileNotFoundError(f"{path}: run tools/analysis/filter_sweep.py with --out "
                                f"{path.parent}")
    out: dict[float, dict[str, float]] = {}
    for key, metrics in json.loads(path.read_text()).items():
        try:
            threshold, matchability = (float(part) for part in key.split(","))
        except ValueError as error:
            raise ValueError(f"{path}: key {key!r} is not '<threshold>,<matchability>'") from error
        if matchability == 0:
            out[threshold] = metrics
    if not out:
        raise ValueError(f"{path}: no entry with matchability 0")
    return out


def street_row(metrics: dict[str, float]) -> dict[str, float]:
    """The gates' street fields (in %) from a street sweep entry."""
    return {"M_mov": 100 * metrics["m_mov"], "K_mov": 100 * metrics["k_mov"],
            "AUC@20": 100 * metrics["auc@20"], "P": 100 * metrics["precision"]}


def photo_row(metrics: dict[str, float]) -> dict[str, float]:
    """The gates' photograph fields from a homography sweep entry."""
    return {"correct": metrics["num_correct"], "P": 100 * metrics["precision"]}


def sweeps(folder: Path, photo_keypoints: Sequence[int]
           ) -> tuple[dict[float, dict], dict[int, dict[float, dict]]]:
    street = read_sweep(folder / "sweep" / "filter_sweep_street.json")
    photos = {n: read_sweep(folder / f"sweep_h{n}" / "filter_sweep_homography.json")
              for n in photo_keypoints}
    return street, photos


def reference_entry(table: dict[float, dict], threshold: float | None, name: str) -> dict:
    if threshold is None:
        if len(table) != 1:
            raise ValueError(f"the reference's {name} sweep holds {len(table)} thresholds "
                             f"({sorted(table)}); give --reference-threshold")
        return next(iter(table.values()))
    if threshold not in table:
        raise ValueError(f"the reference's {name} sweep has no threshold {threshold} "
                         f"(it has {sorted(table)})")
    return table[threshold]


def score(candidate: Path, reference: Path, photo_keypoints: Sequence[int] = (512, 2048),
          reference_threshold: float | None = None, baseline: str = BASELINES["disk"]
          ) -> list[dict[str, Any]]:
    """One row per threshold that all the candidate's sweeps hold, in threshold order:
    ``{"threshold", "passed", "failed", "auc20", "rows"}`` (``rows``: :func:`gate_rows` on
    validation)."""
    street_c, photos_c = sweeps(candidate, photo_keypoints)
    street_r, photos_r = sweeps(reference, photo_keypoints)
    ref_street = street_row(reference_entry(street_r, reference_threshold, "street"))
    ref_photos = {n: photo_row(reference_entry(photos_r[n], reference_threshold, f"@{n}"))
                  for n in photo_keypoints}
    common = set(street_c).intersection(*(photos_c[n] for n in photo_keypoints))
    if not common:
        raise ValueError(f"the candidate's sweeps share no threshold (street: "
                         f"{sorted(street_c)}; photographs: "
                         f"{ {n: sorted(photos_c[n]) for n in photo_keypoints} })")
    out = []
    for threshold in sorted(common):
        street = {CANDIDATE: street_row(street_c[threshold]), baseline: ref_street}
        photos = {n: {CANDIDATE: photo_row(photos_c[n][threshold]), baseline: ref_photos[n]}
                  for n in photo_keypoints}
        rows = gate_rows(street, photos, None, CANDIDATE, baseline=baseline)
        out.append({"threshold": threshold, "passed": sum(row["passed"] for row in rows),
                    "failed": [row["gate"] for row in rows if not row["passed"]],
                    "auc20": street[CANDIDATE]["AUC@20"], "rows": rows})
    return out


def pick(scored: list[dict[str, Any]]) -> dict[str, Any]:
    """The row with the most criteria met; ties: the higher AUC@20, then the higher threshold."""
    if not scored:
        raise ValueError("no thresholds to choose from")
    return max(scored, key=lambda row: (row["passed"], row["auc20"], row["threshold"]))


def markdown(scored: list[dict[str, Any]], chosen: dict[str, Any]) -> str:
    total = len(scored[0]["rows"])
    lines = ["| threshold | criteria met | AUC@20 | not met |", "|---:|---:|---:|---|"]
    for row in scored:
        mark = "**" if row is chosen else ""
        lines.append(f"| {mark}{row['threshold']:g}{mark} | {row['passed']} of {total} | "
                     f"{row['auc20']:.2f} | {', '.join(row['failed']) or '-'} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--candidate", type=Path, required=True,
                        help="folder of the candidate's validation sweeps")
    parser.add_argument("--reference", type=Path, required=True,
                        help="folder of the reference matcher's validation sweeps")
    parser.add_argument("--features", default="disk", choices=sorted(BASELINES))
    parser.add_argument("--photo-keypoints", default="512,2048")
    parser.add_argument("--reference-threshold", type=float, default=None)
    args = parser.parse_args(argv)
    keypoints = [int(n) for n in args.photo_keypoints.split(",")]
    scored = score(args.candidate, args.reference, keypoints, args.reference_threshold,
                   BASELINES[args.features])
    chosen = pick(scored)
    print(markdown(scored, chosen))
    print(f"chosen: filter_threshold={chosen['threshold']:g} ({chosen['passed']} of "
          f"{len(chosen['rows'])} criteria on validation)")
    return chosen


if __name__ == "__main__":
    main()
