"""Sweep a matcher's ``filter_threshold`` on the *validation* split (never the test split).

::

    python tools/analysis/tune_threshold.py                                  # dynamicglue_disk, street + homography
    python tools/analysis/tune_threshold.py --thresholds 0.05,0.1,0.2 --data street
    python tools/analysis/tune_threshold.py --model dynamicglue_cpu --arg ckpt_path=logs/release/disk/2_street

Each (data, threshold) runs ``trainer.validate`` with the configuration of ``eval.py`` (the
same model loading, ``features=disk`` by default) and the validation metrics of
``callbacks.MatchingMetrics``: on the street split the moving flags are the renderer's truth,
as in the test split. Prints one markdown table per dataset and writes them, with the raw
numbers, to ``--out`` (``tune_threshold.md`` / ``.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin from a checkout

COLUMNS = {  # column -> (metric key, scale)
    "street": [("AUC@5", "auc@5", 100), ("AUC@20", "auc@20", 100), ("P", "precision", 100),
               ("MS", "matching_score", 100), ("M_mov", "m_mov", 100), ("K_mov", "k_mov", 100),
               ("matches", "num_matches", 1), ("correct", "num_correct", 1)],
    "homography": [("H-AUC@3", "h_auc@3", 100), ("H-AUC@5", "h_auc@5", 100),
                   ("P", "precision", 100), ("matches", "num_matches", 1),
                   ("correct", "num_correct", 1)],
}


def validate(overrides: Sequence[str]) -> dict[str, float]:
    """Validation metrics (without the ``val/`` prefix) of eval.py's configuration."""
    import hydra
    import lightning as L

    from callbacks.matching_metrics import MatchingMetrics
    from dg_plugin.runs import load_module
    from dg_plugin.runs import apply_model_overrides, compose_config, make_trainer

    cfg = compose_config("eval", overrides)
    L.seed_everything(int(cfg.seed), workers=True)
    cfg = apply_model_overrides(cfg)
    module = load_module(cfg, cfg.get("ckpt_path"))
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    metrics = MatchingMetrics()
    trainer = make_trainer(cfg, [metrics], [])
    trainer.validate(model=module, datamodule=datamodule, verbose=False)
    return {k: float(v) for k, v in metrics.metrics["val"].items()}


def metric_cells(data: str, metrics: dict[str, float]) -> str:
    """The :data:`COLUMNS` of ``data`` as markdown cells (percentages to 2 decimals, counts)."""
    cells = []
    for _, key, scale in COLUMNS[data]:
        value = metrics.get(key)
        cells.append("-" if value is None else
                     (f"{value * scale:.2f}" if scale != 1 else f"{value:.0f}"))
    return " | ".join(cells)


def table(data: str, rows: dict[float, dict[str, float]]) -> str:
    columns = COLUMNS[data]
    lines = [f"| threshold | {' | '.join(name for name, _, _ in columns)} |",
             "|---:|" + "---:|" * len(columns)]
    for threshold, metrics in rows.items():
        lines.append(f"| {threshold:g} | {metric_cells(data, metrics)} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="dynamicglue_disk")
    parser.add_argument("--data", default="street,homography")
    parser.add_argument("--features", default="disk")
    parser.add_argument("--thresholds", default="0.05,0.1,0.2,0.3,0.5,0.7")
    parser.add_argument("--arg", action="append", default=[],
                        help="extra Hydra override of eval.py (repeatable)")
    parser.add_argument("--out", type=Path, default=ROOT / "logs" / "tune_threshold")
    args = parser.parse_args(argv)
    thresholds = [float(t) for t in args.thresholds.split(",")]
    for t in thresholds:
        if not 0.0 <= t <= 1.0:
            parser.error(f"--thresholds: {t} is not a probability in [0, 1]")
    datasets = args.data.split(",")
    for data in datasets:
        if data not in COLUMNS:
            parser.error(f"--data: {data!r} is not one of {', '.join(COLUMNS)}")
    results: dict[str, dict[float, dict[str, float]]] = {}
    for data in datasets:
        results[data] = {}
        for t in thresholds:
            overrides = [f"model={args.model}", f"data={data}", f"features={args.features}",
                         f"model.matcher_conf.filter_threshold={t}",
                         "callbacks=none", "logger=csv", *args.arg]
            results[data][t] = validate(overrides)
            print(f"[tune] {data} threshold {t}: {results[data][t]}", flush=True)
    text = "\n\n".join(f"## {data} (validation split, model={args.model})\n\n"
                       f"{table(data, rows)}" for data, rows in results.items())
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "tune_threshold.md").write_text(text + "\n")
    (args.out / "tune_threshold.json").write_text(json.dumps(
        {data: {str(t): m for t, m in rows.items()} for data, rows in results.items()}, indent=1))
    return results


if __name__ == "__main__":
    main()
