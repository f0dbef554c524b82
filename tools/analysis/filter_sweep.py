"""Sweep DynamicGlue's match filter on a *validation* split from one forward pass.

::

    python tools/analysis/filter_sweep.py --data street          # dynamicglue_disk, stage 2's validation set
    python tools/analysis/filter_sweep.py --data homography --thresholds 0.1,0.5 --matchability 0,0.6
    python tools/analysis/filter_sweep.py --model dynamicglue_cpu --arg ckpt_path=<stage 2 checkpoint>

The shipped filter keeps a mutual-max pair ``(i, j)`` when ``P_ij > t``, where ``P_ij`` is the
dual softmax times the matchability sigmoids ``sigma_i sigma_j``. This tool scores that filter
and a second one on top, ``sigma_i sigma_j > m``: a keypoint's matchability alone (what the
loss teaches moving keypoints to lower), apart from how sure the assignment is. Every
``(t, m)`` of the grid is scored by ``dg_plugin.metrics`` from the same ``log_assignment``,
so the sweep costs one forward pass, not one per threshold like ``tools/analysis/tune_threshold.py``;
``m = 0`` reproduces that tool's numbers. The test split is refused: an operating point is
chosen on validation.

On the street split the configuration is that of stage 2's validation (4 sequences, the
label settings of ``conf/experiment/release_disk_street.yaml``); the moving flags are the
renderer's truth, as in ``eval.py``. Prints a markdown table and writes it with the raw numbers
to ``--out`` (``filter_sweep_<data>.md`` / ``.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Iterable, Sequence

import torch
from torch import Tensor

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin from a checkout

STREET_VALIDATION = ("data.num_val_sequences=4", "data.moving.epipolar_px=5.0",
                     "data.moving.mask_px=2.0")


def filter_matches(log_assignment: Tensor, matchability0: Tensor, matchability1: Tensor,
                   threshold: float, matchability_threshold: float = 0.0) -> Tensor:
    """``matches0 (N,)`` of one pair: mutual maxima of ``P`` above ``threshold`` (the model's own
    filter, :func:`dg_plugin.models.dynamicglue.mutual_matches`) whose ``sigma_i sigma_j`` also
    exceeds ``matchability_threshold``; -1 = unmatched.

    Args:
        log_assignment: ``(N + 1, M + 1)`` log assignment of the pair (dustbins last).
        matchability0, matchability1: ``(N,)`` / ``(M,)`` sigmoids of the matchability logits.
        threshold: minimum ``P_ij``, in [0, 1].
        matchability_threshold: minimum ``sigma_i sigma_j``, in [0, 1]; 0 = the plain filter.
    """
    from dg_plugin.models.dynamicglue import mutual_matches

    n, m = log_assignment.shape[0] - 1, log_assignment.shape[1] - 1
    if matchability0.shape != (n,) or matchability1.shape != (m,):
        raise ValueError(f"matchability0/1 must have shapes ({n},) / ({m},) to fit the "
                         f"log_assignment {tuple(log_assignment.shape)}, got "
                         f"{tuple(matchability0.shape)} / {tuple(matchability1.shape)}")
    for name, value in (("threshold", threshold),
                        ("matchability_threshold", matchability_threshold)):
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"{name} must be a probability in [0, 1], got {value}")
    matches0 = mutual_matches(log_assignment[:-1, :-1], threshold)[0]
    if matchability_threshold == 0.0:
        return matches0
    partner_matchability = matchability1[matches0.clamp(min=0)]
    weak = (matches0 >= 0) & (matchability0 * partner_matchability <= matchability_threshold)
    return matches0.masked_fill(weak, -1)


def forward_split(overrides: Sequence[str]) -> list[tuple[dict[str, Any], list[Tensor],
                                                          list[Tensor], list[Tensor]]]:
    """``(batch, log_assignments, matchability0s, matchability1s)`` of every validation batch
    under eval.py's configuration. The model's own filter does not matter: every filter is
    applied again to the full ``log_assignment``."""
    import hydra

    from dg_plugin.metrics import pair_slices
    from dg_plugin.runs import load_module
    from dg_plugin.runs import apply_model_overrides, compose_config

    cfg = apply_model_overrides(compose_config("eval", overrides))
    module = load_module(cfg, cfg.get("ckpt_path")).eval()
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    datamodule.setup("validate")
    out = []
    for batch in datamodule.val_dataloader():
        with torch.no_grad():
            pred = module(batch)
        slices0, slices1 = pair_slices(batch["ptr0"]), pair_slices(batch["ptr1"])
        assignments = list(pred["log_assignment"])
        if "matchability0" in pred:
            matchability0 = [pred["matchability0"][s] for s in slices0]
            matchability1 = [pred["matchability1"][s] for s in slices1]
        else:  # LightGlue's layout: the dustbins hold log(1 - sigma) (0 for a pruned point)
            matchability0 = [-torch.expm1(a[:-1, -1]) for a in assignments]
            matchability1 = [-torch.expm1(a[-1, :-1]) for a in assignments]
        out.append((batch, assignments, matchability0, matchability1))
    return out


def score(cached: Iterable[tuple[dict[str, Any], list[Tensor], list[Tensor], list[Tensor]]],
          threshold: float, matchability_threshold: float) -> dict[str, float]:
    """``dg_plugin.metrics.aggregate`` of the split under one filter."""
    from dg_plugin.metrics import aggregate, batch_statistics

    stats: list[dict[str, Any]] = []
    for batch, log_assignments, matchability0, matchability1 in cached:
        matches0 = [filter_matches(la, a0, a1, threshold, matchability_threshold)
                    for la, a0, a1 in zip(log_assignments, matchability0, matchability1)]
        stats += batch_statistics({"matches0": torch.cat(matches0)}, batch)
    return aggregate(stats)


def table(data: str, rows: dict[tuple[float, float], dict[str, float]]) -> str:
    """Markdown, one row per ``(t, m)``, the columns of ``tools/analysis/tune_threshold.py``."""
    from tools.analysis.tune_threshold import COLUMNS, metric_cells

    columns = COLUMNS[data]
    lines = [f"| t | m | {' | '.join(name for name, _, _ in columns)} |",
             "|---:|---:|" + "---:|" * len(columns)]
    for (threshold, matchability), metrics in rows.items():
        lines.append(f"| {threshold:g} | {matchability:g} | {metric_cells(data, metrics)} |")
    return "\n".join(lines)


def _probabilities(text: str, option: str, parser: argparse.ArgumentParser) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v]
    except ValueError:
        parser.error(f"{option}: {text!r} is not a comma-separated list of numbers")
    for value in values:
        if not 0.0 <= value <= 1.0:
            parser.error(f"{option}: {value} is not a probability in [0, 1]")
    if not values:
        parser.error(f"{option}: give at least one value")
    return values


def main(argv: Sequence[str] | None = None) -> dict[tuple[float, float], dict[str, float]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="dynamicglue_disk")
    parser.add_argument("--data", default="street", choices=("homography", "street"))
    parser.add_argument("--features", default="disk")
    parser.add_argument("--thresholds", default="0.1,0.2,0.3,0.5",
                        help="P thresholds t (comma-separated)")
    parser.add_argument("--matchability", default="0,0.4,0.5,0.6,0.7,0.8",
                        help="matchability thresholds m on sigma_i sigma_j (0 = off)")
    parser.add_argument("--arg", action="append", default=[],
                        help="extra Hydra override of eval.py (repeatable)")
    parser.add_argument("--out", type=Path, default=ROOT / "logs" / "filter_sweep")
    args = parser.parse_args(argv)
    thresholds = _probabilities(args.thresholds, "--thresholds", parser)
    matchabilities = _probabilities(args.matchability, "--matchability", parser)
    overrides = [f"model={args.model}", f"data={args.data}", f"features={args.features}",
                 *(STREET_VALIDATION if args.data == "street" else ()), *args.arg]
    cached = forward_split(overrides)
    rows = {(t, m): score(cached, t, m) for t in thresholds for m in matchabilities}
    text = (f"## {args.data} (validation split, model={args.model}; keep P > t and "
            f"sigma_i sigma_j > m)\n\n{table(args.data, rows)}")
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"filter_sweep_{args.data}.md").write_text(text + "\n")
    (args.out / f"filter_sweep_{args.data}.json").write_text(json.dumps(
        {f"{t},{m}": metrics for (t, m), metrics in rows.items()}, indent=1))
    return rows


if __name__ == "__main__":
    main()
