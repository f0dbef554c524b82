"""How many truly moving keypoints the label pipeline makes non-matchable, per split.

::

    python tools/analysis/moving_label_stats.py experiment=release_disk_street
    python tools/analysis/moving_label_stats.py experiment=release_disk_street data.moving.mask_px=null

Reads (and, where the cache lacks them, makes) the label files of the train and val splits of
the composed ``train.yaml`` configuration and counts, over both images of every temporal pair,
the keypoints on instances that truly moved (``moving_gt0/1``, renderer truth) against what
the pipeline did with them:

- ``labelled -1``: truly moving and non-matchable in ``gt_matches`` (flagged moving, or on an
  instance seen in one frame only);
- ``flagged``: ``moving0/1`` (the Chamfer, epipolar and mask tests), with its precision and
  recall against the truth, and the number of static keypoints flagged;
- ``unlabelled``: truly moving keypoints left at -2, split by why: the instance was undecided
  with fewer than ``epipolar_min_matches`` keypoints in either image, it was undecided
  otherwise, or the Chamfer test called it static.

The truth is only read here, never by the labels. These are the tables of ``docs/street.md``.
"""

from __future__ import annotations

import sys
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def pair_counts(data: Any, min_keypoints: int) -> Counter:
    """The counts of one temporal label file (module docstring)."""
    counts: Counter = Counter()
    ids = np.asarray(data["instance_ids"])
    undecided = ids[np.asarray(data["instance_undecided"], bool)]
    static = ids[~np.asarray(data["instance_undecided"], bool) &
                 ~np.asarray(data["instance_moving"], bool)]
    per_image = [np.asarray(data[f"instance{side}"]) for side in "01"]
    few = [k for k in undecided.tolist()
           if min(int((inst == k).sum()) for inst in per_image) < min_keypoints]
    for side, instance in zip("01", per_image):
        truth = np.asarray(data[f"moving_gt{side}"], bool)
        flagged = np.asarray(data[f"moving{side}"], bool)
        gt = np.asarray(data[f"gt_matches{side}"])
        counts["moving"] += int(truth.sum())
        counts["labelled"] += int((truth & (gt == -1)).sum())
        counts["flagged"] += int(flagged.sum())
        counts["flagged_true"] += int((flagged & truth).sum())
        counts["static_flagged"] += int((flagged & ~truth).sum())
        left = truth & (gt == -2)
        counts["unlabelled"] += int(left.sum())
        counts["unlabelled_few"] += int((left & np.isin(instance, few)).sum())
        counts["unlabelled_undecided"] += int((left & np.isin(instance, undecided) &
                                               ~np.isin(instance, few)).sum())
        counts["unlabelled_static"] += int((left & np.isin(instance, static)).sum())
    return counts


def split_counts(datamodule: Any, split: str) -> Counter:
    """:func:`pair_counts` summed over the temporal pairs of ``split``."""
    min_keypoints = int(datamodule.label_config.moving.epipolar_min_matches)
    total: Counter = Counter()
    for item in datamodule._prepare_split(split):
        for pair in item.pairs:
            if pair.kind == "temporal":
                with np.load(item.label_dir / f"{pair.name}.npz") as data:
                    total += pair_counts(data, min_keypoints)
    return total


def table(rows: dict[str, Counter]) -> str:
    lines = ["| split | moving keypoints | labelled -1 | flagged: precision / recall | static "
             "flagged | unlabelled: few keypoints / other undecided / Chamfer-static |",
             "|---|---:|---:|---|---:|---|"]
    for split, c in rows.items():
        precision = c["flagged_true"] / max(c["flagged"], 1)
        recall = c["flagged_true"] / max(c["moving"], 1)
        lines.append(f"| {split} | {c['moving']} | {c['labelled']} | {precision:.3f} / "
                     f"{recall:.3f} | {c['static_flagged']} | {c['unlabelled_few']} / "
                     f"{c['unlabelled_undecided']} / {c['unlabelled_static']} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Counter]:
    import hydra

    from dg_plugin.runs import compose_config

    overrides = list(sys.argv[1:] if argv is None else argv)
    cfg = compose_config("train", overrides)
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    rows = {split: split_counts(datamodule, split) for split in ("train", "val")}
    print(table(rows))
    return rows


if __name__ == "__main__":
    main()
