"""Where a matcher's wrong matches on the homography photographs are.

::

    python tools/analysis/match_errors.py                # dynamicglue_disk vs lightglue_pretrained
    python tools/analysis/match_errors.py --models dynamicglue_disk,mnn --split val
    python tools/analysis/match_errors.py --arg model.matcher_conf.filter_threshold=0.1
    python tools/analysis/match_errors.py --overlap      # out-of-view keypoints: training vs test pairs

For every match of the homography pairs (``data=homography features=disk``, eval.py's model
loading), the transfer error is the distance between the true warp ``H_0to1 x0`` and the
matched keypoint of image 1. A match is correct below ``HOMOGRAPHY_CORRECT_PX`` (3 px, the
metric's rule). The wrong ones are split by their error (near misses of 3-10 px against gross
errors of more than 30 px), and by why they could not be right:

- *out of view*: ``H_0to1 x0`` falls outside image 1, so keypoint ``x0`` has no partner at all;
- *no partner*: it falls inside, but no keypoint of image 1 lies within 3 px of it.

Keypoints without a partner are what the matchability head exists to refuse. Prints one
markdown table; the counts are pooled over the split's pairs. Diagnosis, not selection: it
reads the test split by default, like ``eval.py``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin from a checkout

ERROR_BINS = (3.0, 10.0, 30.0)  # px: correct < 3 <= near miss < 10 <= middle < 30 <= gross
FIELDS = ("matches", "correct", "wrong", "near_miss", "middle", "gross", "out_of_view",
          "no_partner")


def warp_in_view(keypoints0: np.ndarray, H_0to1: np.ndarray, image_size1: Sequence[float]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 2)`` true positions of ``keypoints0`` in image 1 (inf behind the horizon) and
    ``(N,)`` whether each lies inside image 1, by the rule of the ground-truth labels
    (:func:`dg_plugin.homography.inside_image`)."""
    from dg_plugin.homography import inside_image, warp_points

    warped, valid = warp_points(np.asarray(H_0to1, np.float64), keypoints0)
    inside = inside_image(warped, valid, image_size1)
    return np.where(valid[:, None], warped, np.inf), inside  # behind the horizon: no partner


def error_breakdown(keypoints0: np.ndarray, keypoints1: np.ndarray, matches0: np.ndarray,
                    H_0to1: np.ndarray, image_size1: Sequence[float]) -> dict[str, int]:
    """Counts of one pair's matches (:data:`FIELDS`).

    Args:
        keypoints0, keypoints1: ``(N, 2)`` / ``(M, 2)`` pixels (x, y).
        matches0: ``(N,)`` index into ``keypoints1``, -1 = unmatched.
        H_0to1: ``(3, 3)``, ``x1 ~ H_0to1 x0``.
        image_size1: ``(W, H)`` of image 1 (:func:`warp_in_view` tells what is in view).

    Returns:
        ``matches``; ``correct`` (transfer error < 3 px) and ``wrong``; the wrong ones by error,
        ``near_miss`` (3-10 px), ``middle`` (10-30 px), ``gross`` (>= 30 px); and by cause,
        ``out_of_view`` and ``no_partner`` (in view, no keypoint of image 1 within 3 px).
    """
    keypoints0 = np.asarray(keypoints0, np.float64).reshape(-1, 2)
    keypoints1 = np.asarray(keypoints1, np.float64).reshape(-1, 2)
    matches0 = np.asarray(matches0).reshape(-1)
    if matches0.shape[0] != keypoints0.shape[0]:
        raise ValueError(f"matches0 has {matches0.shape[0]} entries but keypoints0 has "
                         f"{keypoints0.shape[0]} keypoints")
    if matches0.size and matches0.max(initial=-1) >= keypoints1.shape[0]:
        raise ValueError(f"matches0 indexes keypoint {int(matches0.max())} of image 1, which "
                         f"has {keypoints1.shape[0]}")
    matched = np.flatnonzero(matches0 >= 0)
    counts = dict.fromkeys(FIELDS, 0)
    counts["matches"] = int(matched.size)
    if not matched.size:
        return counts
    warped, inside = warp_in_view(keypoints0[matched], H_0to1, image_size1)
    with np.errstate(invalid="ignore"):
        error = np.nan_to_num(np.linalg.norm(warped - keypoints1[matches0[matched]], axis=1),
                              nan=np.inf)
        nearest = np.nan_to_num(np.linalg.norm(warped[:, None] - keypoints1[None], axis=2)
                                .min(axis=1, initial=np.inf), nan=np.inf)
    wrong = error >= ERROR_BINS[0]
    counts.update(
        correct=int((~wrong).sum()), wrong=int(wrong.sum()),
        near_miss=int((wrong & (error < ERROR_BINS[1])).sum()),
        middle=int(((error >= ERROR_BINS[1]) & (error < ERROR_BINS[2])).sum()),
        gross=int((error >= ERROR_BINS[2]).sum()),
        out_of_view=int((wrong & ~inside).sum()),
        no_partner=int((wrong & inside & (nearest >= ERROR_BINS[0])).sum()))
    return counts


def split_breakdown(overrides: Sequence[str], split: str) -> dict[str, int]:
    """:func:`error_breakdown` pooled over a homography split under eval.py's configuration."""
    import hydra
    import torch

    from dg_plugin.metrics import pair_slices
    from dg_plugin.runs import load_module
    from dg_plugin.runs import apply_model_overrides, compose_config

    cfg = apply_model_overrides(compose_config("eval", ["data=homography", *overrides]))
    module = load_module(cfg, cfg.get("ckpt_path")).eval()
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    datamodule.setup("validate" if split == "val" else "test")
    loader = datamodule.val_dataloader() if split == "val" else datamodule.test_dataloader()
    total = dict.fromkeys(FIELDS, 0)
    for batch in loader:
        with torch.no_grad():
            matches0 = module(batch)["matches0"]
        for b, (s0, s1) in enumerate(zip(pair_slices(batch["ptr0"]),
                                         pair_slices(batch["ptr1"]))):
            size1 = batch["image_size1"][b] if "image_size1" in batch else batch["image_size0"][b]
            counts = error_breakdown(batch["keypoints0"][s0].numpy(),
                                     batch["keypoints1"][s1].numpy(), matches0[s0].numpy(),
                                     batch["H_0to1"][b].double().numpy(), size1.tolist())
            for key in FIELDS:
                total[key] += counts[key]
    return total


def out_of_view_shares(overrides: Sequence[str], split: str, max_pairs: int = 150
                       ) -> np.ndarray:
    """Per pair of a homography split (at most ``max_pairs``, evenly spaced): the share of
    image 0's keypoints whose true position lies outside image 1 (no partner at all)."""
    import hydra

    from dg_plugin.runs import compose_config

    cfg = compose_config("train", ["data=homography", *overrides])
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    datamodule.setup("fit" if split in ("train", "val") else "test")
    dataset = {"train": datamodule.data_train, "val": datamodule.data_val,
               "test": datamodule.data_test}[split]
    shares = []
    for index in range(0, len(dataset), max(1, len(dataset) // max_pairs)):
        pair = dataset[index]
        size1 = pair.get("image_size1", pair["image_size0"])
        _, inside = warp_in_view(pair["keypoints0"].numpy(), pair["H_0to1"].double().numpy(),
                                 size1.tolist())
        shares.append(1.0 - inside.mean() if inside.size else 0.0)
    return np.asarray(shares)


def table(rows: dict[str, dict[str, int]]) -> str:
    lines = ["| matcher | matches | correct | wrong | 3-10 px | 10-30 px | >= 30 px | "
             "out of view | no partner |", "|---|" + "---:|" * 8]
    for name, c in rows.items():
        lines.append(f"| {name} | " + " | ".join(str(c[key]) for key in FIELDS) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", default="dynamicglue_disk,lightglue_pretrained",
                        help="comma-separated model configs (conf/model)")
    parser.add_argument("--features", default="disk")
    parser.add_argument("--split", default="test", choices=("val", "test"))
    parser.add_argument("--arg", action="append", default=[],
                        help="extra Hydra override of eval.py for the first model (repeatable)")
    parser.add_argument("--overlap", action="store_true",
                        help="instead: the share of keypoints that warp out of view, in the "
                             "training pairs of stage 1b (experiment=release_disk_wallpapers) "
                             "and the val / test pairs")
    args = parser.parse_args(argv)
    if args.overlap:
        return overlap_report(args.features)
    models = [m for m in args.models.split(",") if m]
    if not models:
        parser.error("--models: give at least one model config")
    rows: dict[str, dict[str, int]] = {}
    for k, model in enumerate(models):
        extra = args.arg if k == 0 else []
        name = model + "".join(f" {e}" for e in extra)
        rows[name] = split_breakdown([f"model={model}", f"features={args.features}", *extra],
                                     args.split)
    print(f"## homography {args.split} split: where the wrong matches are\n\n{table(rows)}")
    return rows


def overlap_report(features: str) -> dict[str, dict[str, float]]:
    """Out-of-view shares of stage 1b's training pairs against the val and test pairs."""
    stage = ["experiment=release_disk_wallpapers", f"features={features}"]
    rows = {}
    for split in ("train", "val", "test"):
        shares = out_of_view_shares(stage, split)
        rows[split] = {"pairs": float(shares.size), "mean": float(shares.mean()),
                       "median": float(np.median(shares)),
                       "p90": float(np.percentile(shares, 90))}
    lines = ["| pairs of stage 1b | pairs read | out of view: mean | median | 90th percentile |",
             "|---|---:|---:|---:|---:|"]
    lines += [f"| {split} | {r['pairs']:.0f} | {100 * r['mean']:.1f}% | {100 * r['median']:.1f}% "
              f"| {100 * r['p90']:.1f}% |" for split, r in rows.items()]
    print("## keypoints of image 0 whose true position lies outside image 1\n\n"
          + "\n".join(lines))
    return rows


if __name__ == "__main__":
    main()
