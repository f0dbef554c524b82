"""Which keypoints matchers match on the street test split: background, static objects, moving
objects, per pair kind, against a reference matcher.

::

    python tools/analysis/object_matches.py --features xfeat \
        --matchers "lighterglue-xfeat,dynamicglue-xfeat,<run>/checkpoints/epoch_002.ckpt@weights=xfeat+filter_threshold=0.4"

K_mov says how many moving keypoints a matcher keeps; it does not say what the refusal costs on
the cars and people that stand still. A matcher that learnt "objects move" from their look
refuses those too, and they are often the nearest points of a street scene, the ones that fix
the translation of a pose. Every keypoint of image 0 of every test pair falls in one class:

- ``moving``: its instance moved more than 0.2 m (``moving_gt0``, renderer truth);
- ``static object``: on an instance (``instance0 > 0``) that did not move;
- ``background``: on no instance.

For each pair kind (``stereo``: one instant, nothing moves; ``temporal``) and class the table
gives the keypoints, how many of them each matcher matched, and that count as a share of the
first matcher's (the reference). Matchers are zoo names or checkpoints, with inference
arguments as in ``bench/equal_time.py`` (``name@key=value+key=value``). Uses the cached
features of ``data=street features=<features>`` (512 keypoints per image).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

CLASSES = ("background", "static object", "moving")


def keypoint_classes(instance: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """``(N,)`` index into :data:`CLASSES` of each keypoint: 2 where ``moving``, else 1 on an
    instance (``instance > 0``), else 0.

    Raises:
        ValueError: ``instance`` and ``moving`` differ in shape.
    """
    instance, moving = np.asarray(instance), np.asarray(moving, bool)
    if instance.shape != moving.shape or instance.ndim != 1:
        raise ValueError(f"instance {instance.shape} and moving {moving.shape} must be the same "
                         "(N,) shape")
    classes = np.where(instance > 0, 1, 0)
    classes[moving] = 2
    return classes


def tally(classes: np.ndarray, matches0: np.ndarray) -> np.ndarray:
    """``(len(CLASSES), 2)``: per class, the keypoints and the matched ones (``matches0 > -1``)."""
    classes, matched = np.asarray(classes), np.asarray(matches0) > -1
    if classes.shape != matched.shape:
        raise ValueError(f"classes {classes.shape} and matches0 {matched.shape} must be the same "
                         "shape")
    return np.array([[int((classes == c).sum()), int(((classes == c) & matched).sum())]
                     for c in range(len(CLASSES))])


def table(counts: dict[str, dict[str, np.ndarray]], names: Sequence[str]) -> tuple[str, dict]:
    """Markdown table and JSON-ready dict of ``counts[kind][matcher]`` (:func:`tally` sums);
    the share is of the first matcher's matched count (NaN where it matched none)."""
    reference = names[0]
    lines = ["| pair kind | keypoints | count | " +
             " | ".join(f"{n}: matched (x {reference})" for n in names) + " |",
             "|---|---|---:|" + "---:|" * len(names)]
    result: dict[str, Any] = {}
    for kind in sorted(counts):
        for c, label in enumerate(CLASSES):
            total = int(counts[kind][reference][c, 0])
            ref = counts[kind][reference][c, 1]
            cells, entry = [], {"keypoints": total}
            for name in names:
                got = int(counts[kind][name][c, 1])
                share = got / ref if ref else float("nan")
                entry[name] = {"matched": got, "share_of_reference": share}
                cells.append(f"{got} ({share:.2f})")
            result.setdefault(kind, {})[label] = entry
            lines.append(f"| {kind} | {label} | {total} | " + " | ".join(cells) + " |")
    return "\n".join(lines), result


def street_pairs(features: str, overrides: Sequence[str], split: str = "test") -> list[Path]:
    """The label files of every pair of a split of ``data=street``, in the datamodule's order."""
    import hydra

    from dg_plugin.runs import compose_config

    cfg = compose_config("eval", ["data=street", f"features={features}", *overrides])
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    return [item.label_dir / f"{pair.name}.npz"
            for item in datamodule._prepare_split(split) for pair in item.pairs]


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    import torch

    from datamodules.street import read_pair
    from dg_plugin.api import load_matcher
    from dg_plugin.batching import collate_pairs
    from equal_time import matcher_spec

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matchers", default="lightglue-disk,dynamicglue-lg-disk",
                        help="comma-separated; the first is the reference")
    parser.add_argument("--features", default="disk")
    parser.add_argument("--arg", action="append", default=[], help="extra Hydra override")
    parser.add_argument("--max-pairs", type=int, default=None, help="first pairs only (a quick look)")
    args = parser.parse_args(argv)
    names = args.matchers.split(",")
    matchers = {}
    for spec in names:
        name, arguments = matcher_spec(spec)
        matchers[spec] = load_matcher(name, **arguments).eval()
    counts: dict[str, dict[str, np.ndarray]] = {}
    torch.set_grad_enabled(False)
    for path in street_pairs(args.features, args.arg)[:args.max_pairs]:
        data = read_pair(path, "gt")
        with np.load(path) as arrays:
            classes = keypoint_classes(arrays["instance0"], arrays["moving_gt0"])
            kind = str(arrays["pair_kind"])
        batch = collate_pairs([data])
        for spec, matcher in matchers.items():
            matches0 = matcher.matcher(batch)["matches0"].reshape(-1).numpy()
            per_kind = counts.setdefault(kind, {})
            per_kind[spec] = per_kind.get(spec, 0) + tally(classes, matches0)
    text, result = table(counts, names)
    print(text)
    return result


if __name__ == "__main__":
    main()
