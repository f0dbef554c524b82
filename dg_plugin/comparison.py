"""Compare evaluated runs: one table row per run, error curves and a moving-object chart.

A *run folder* is what ``train.py`` / ``eval.py`` leave behind: ``metrics.json`` (written by
``callbacks.matching_metrics.MatchingMetrics``), ``test_pairs.csv`` (per-pair statistics) and,
from Hydra, ``.hydra/overrides.yaml``. :func:`write_comparison` turns the run folders below a
sweep folder into

- ``comparison.md``: a markdown table laid out like Table 1 of the DynamicGlue paper (MNN, the
  learned baselines, DynamicGlue, then its ablations; metrics in %, ms per pair). Runs on
  homography data (``data=homography`` / ``hpatches``) report ``h_auc@1/3/5`` instead of the pose
  AUCs: the table has the pose AUC columns when some run has them, the H-AUC columns when some
  run has those, and a ``-`` where a run lacks a column of the other kind;
- ``comparison.csv``: the same rows with full precision (empty cells for ``-``), plus the job
  number and run folder;
- ``pose_error_curves.png``: the fraction of pairs whose pose error is below each threshold, one
  curve per run with pose errors (the curves whose normalised areas are the AUCs); not written
  when no run has pose errors;
- ``homography_error_curves.png``: the same for the homography corner errors (pixels) of the
  runs that have them; written only when some run has;
- ``moving_bars.png``: M_mov and K_mov per run as bars.

Pictures are drawn with OpenCV (no plotting library is a dependency).
"""

from __future__ import annotations

import csv
import io
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dg_plugin.io import write_atomic
from dg_plugin.metrics import (AUC_THRESHOLDS, HOMOGRAPHY_AUC_THRESHOLDS,
                               HOMOGRAPHY_TABLE_COLUMNS, TABLE_COLUMNS, format_cell)

METRICS_FILE = "metrics.json"
PAIRS_FILE = "test_pairs.csv"

# Row order of the paper's Table 1: descriptor baselines, the authors' pretrained LightGlue
# models (as shipped, then fine-tuned here), the learned baselines trained here, DynamicGlue,
# then its ablations; names not listed follow, in job order.
MODEL_ORDER = ("mnn", "mnn_ratio", "lightglue_pretrained", "lighterglue_pretrained",
               "lightglue_finetune", "superglue", "lightglue", "dynamicglue_disk", "dynamicglue",
               "dynamicglue_cpu",
               "dynamicglue_no_edge_features", "dynamicglue_no_time", "dynamicglue_no_pair_norm",
               "dynamicglue_iterative")

# Tableau-10 colours, BGR.
PALETTE = ((180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
           (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23))
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX, without importing cv2 at module import


@dataclass
class Run:
    """One evaluated run: its folder, job number, overrides, metrics and per-pair errors
    (pose errors in degrees, homography corner errors in pixels; inf = failed estimate)."""

    folder: Path
    job: int | None
    model: str
    overrides: list[str]
    metrics: dict[str, float]
    pose_errors: list[float]
    homography_errors: list[float] = field(default_factory=list)


def _job_number(folder: Path) -> int | None:
    match = re.match(r"(\d+)(_|$)", folder.name)
    return int(match.group(1)) if match else None


def read_run(folder: str | Path) -> Run:
    """Read one run folder (module docstring).

    Raises:
        FileNotFoundError: ``metrics.json`` is missing.
        ValueError: ``metrics.json`` or ``test_pairs.csv`` is not what the metric callback writes
            (the message names the file).
    """
    import yaml

    folder = Path(folder)
    metrics_path = folder / METRICS_FILE
    if not metrics_path.is_file():
        raise FileNotFoundError(f"{metrics_path} does not exist: the run did not finish testing")
    try:
        record = json.loads(metrics_path.read_text())
        metrics = {key.split("/", 1)[1]: float(value) for key, value in record.items()
                   if key.startswith("test/")}
        # A NaN (json.loads reads it) would print as "nan"; it is shown as a missing value.
        metrics = {key: value for key, value in metrics.items() if not math.isnan(value)}
        if metrics.get("num_moving_keypoints") == 0.0:
            # Nothing moves in this test split (homography pairs): the moving ratios are
            # undefined, shown as missing rather than as a measured 0.
            metrics = {key: value for key, value in metrics.items()
                       if key not in ("m_mov", "k_mov")}
    except (ValueError, TypeError, AttributeError) as error:
        raise ValueError(f"{metrics_path} is not a metrics file of MatchingMetrics "
                         f"({error})") from error
    if not metrics:
        raise ValueError(f"{metrics_path} holds no test/... metrics")
    overrides: list[str] = []
    overrides_path = folder / ".hydra" / "overrides.yaml"
    if overrides_path.is_file():
        overrides = [str(o) for o in (yaml.safe_load(overrides_path.read_text()) or [])]
    pose_errors: list[float] = []
    homography_errors: list[float] = []
    pairs_path = folder / PAIRS_FILE
    if pairs_path.is_file():
        with open(pairs_path, newline="") as f:
            reader = csv.DictReader(f)
            columns = [c for c in ("pose_error", "homography_error")
                       if c in (reader.fieldnames or [])]
            if not columns:
                raise ValueError(f"{pairs_path} has neither a pose_error nor a homography_error "
                                 f"column")
            try:
                # A pair fills one of the two: homography pairs leave pose_error empty and
                # pose pairs homography_error.
                for row in reader:
                    if row.get("pose_error") not in (None, ""):
                        pose_errors.append(float(row["pose_error"]))
                    if row.get("homography_error") not in (None, ""):
                        homography_errors.append(float(row["homography_error"]))
            except (ValueError, TypeError) as error:
                raise ValueError(f"{pairs_path} has an unreadable {' / '.join(columns)} value "
                                 f"({error})") from error
    model = str(record.get("model") or folder.name)
    return Run(folder, _job_number(folder), model, overrides, metrics, pose_errors,
               homography_errors)


def find_runs(sweep_dir: str | Path) -> list[Run]:
    """Every run folder directly below ``sweep_dir`` that has a ``metrics.json``, by job number."""
    sweep_dir = Path(sweep_dir)
    folders = [p.parent for p in sweep_dir.glob(f"*/{METRICS_FILE}")]
    runs = [read_run(folder) for folder in folders]
    return sorted(runs, key=lambda r: (r.job is None, r.job if r.job is not None else 0,
                                       r.folder.name))


def table_order(runs: Sequence[Run]) -> list[Run]:
    """Runs in the row order of the paper's Table 1 (:data:`MODEL_ORDER`), stable otherwise."""
    def rank(run: Run) -> int:
        return MODEL_ORDER.index(run.model) if run.model in MODEL_ORDER else len(MODEL_ORDER)
    return sorted(runs, key=rank)


def distinguishing_overrides(runs: Sequence[Run]) -> list[str]:
    """Per run, its overrides other than ``model=`` that not every run shares, joined by spaces."""
    own = [[o for o in run.overrides if not o.split("=", 1)[0].lstrip("+~") == "model"]
           for run in runs]
    shared = set.intersection(*(set(o) for o in own)) if len(own) > 1 else set()
    return [" ".join(o for o in overrides if o not in shared) or "-" for overrides in own]


POSE_AUC_COLUMNS = TABLE_COLUMNS[:3]
"""(header, metric key, format) of the pose AUCs: AUC@5/10/20."""
HOMOGRAPHY_AUC_COLUMNS = HOMOGRAPHY_TABLE_COLUMNS[:3]
"""(header, metric key, format) of the homography AUCs: H-AUC@1/3/5."""
OTHER_COLUMNS = TABLE_COLUMNS[3:]
"""The columns every table has after the AUCs: P, MS, M_mov, K_mov, pairs, matches, ms/pair."""

HEADER = ["model", "overrides"] + [label for label, _, _ in TABLE_COLUMNS]
"""The header of a table of pose runs only (:func:`table_columns` gives any table's)."""
_ARROWS = {"M_mov": "M_mov ↓", "K_mov": "K_mov ↓", "ms/pair": "ms/pair ↓"}


def table_columns(runs: Sequence[Run]) -> list[tuple[str, str, str]]:
    """The (header, metric key, format) columns of the runs' table: the pose AUCs when a run has
    one (or when no run has a homography AUC either), then the homography AUCs when a run has
    one, then :data:`OTHER_COLUMNS`."""
    def has_any(columns: Sequence[tuple[str, str, str]]) -> bool:
        return any(key in run.metrics for run in runs for _, key, _ in columns)

    homography = has_any(HOMOGRAPHY_AUC_COLUMNS)
    pose = has_any(POSE_AUC_COLUMNS) or not homography
    return [*(POSE_AUC_COLUMNS if pose else ()), *(HOMOGRAPHY_AUC_COLUMNS if homography else ()),
            *OTHER_COLUMNS]


def table_header(runs: Sequence[Run]) -> list[str]:
    """``model``, ``overrides`` and the labels of :func:`table_columns`."""
    return ["model", "overrides"] + [label for label, _, _ in table_columns(runs)]


def format_markdown(runs: Sequence[Run], title: str | None = None) -> str:
    """The comparison table as markdown: one row per run, metrics in %, counts, ms per pair.

    Columns are :func:`table_columns`; a run without a column's metric shows ``-``. Higher is
    better except for the columns marked ↓; the best AUC, H-AUC, P and MS are in bold when at
    least two runs have the metric and they do not all tie.
    """
    runs = list(runs)
    columns = table_columns(runs)
    overrides = distinguishing_overrides(runs) if runs else []
    best: dict[str, float] = {}
    for label, key, kind in columns:
        values = [r.metrics[key] for r in runs if key in r.metrics]
        if kind == "percent" and label not in _ARROWS and len(values) > 1 \
                and min(values) != max(values):
            best[key] = max(values)
    lines = [f"### {title}", ""] if title else []
    lines.append("| " + " | ".join(_ARROWS.get(h, h) for h in table_header(runs)) + " |")
    lines.append("|---|---|" + "---:|" * len(columns))
    for run, extra in zip(runs, overrides):
        cells = [run.model, extra.replace("|", "\\|")]
        for _, key, kind in columns:
            text = format_cell(run.metrics.get(key), kind)
            if key in best and run.metrics.get(key) == best[key]:
                text = f"**{text}**"
            cells.append(text)
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_csv(runs: Sequence[Run]) -> str:
    """The comparison rows as CSV: the markdown columns (ratios in %, unrounded; a missing metric
    is an empty cell), job, folder."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(table_header(runs) + ["job", "run_dir"])
    for run, extra in zip(runs, distinguishing_overrides(runs) if runs else []):
        row: list[Any] = [run.model, extra]
        for _, key, kind in table_columns(runs):
            value = run.metrics.get(key)
            row.append("" if value is None else 100.0 * value if kind == "percent" else value)
        row += ["" if run.job is None else run.job, str(run.folder)]
        writer.writerow(row)
    return buffer.getvalue()


# Pictures -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlotFrame:
    """Maps data coordinates to pixels of a plot: x in [x_min, x_max], y in [0, y_max]."""

    width: int = 720
    height: int = 480
    left: int = 60
    right: int = 200   # room for the legend
    top: int = 30
    bottom: int = 50
    x_min: float = 0.0
    x_max: float = 20.0
    y_max: float = 1.0

    def to_pixel(self, x: float, y: float) -> tuple[int, int]:
        """Pixel (column, row) of the data point (x, y)."""
        plot_w = self.width - self.left - self.right
        plot_h = self.height - self.top - self.bottom
        column = self.left + (x - self.x_min) / (self.x_max - self.x_min) * plot_w
        row = self.height - self.bottom - y / self.y_max * plot_h
        return int(round(column)), int(round(row))


def _canvas(frame: PlotFrame) -> np.ndarray:
    return np.full((frame.height, frame.width, 3), 255, np.uint8)


def _axes(canvas: np.ndarray, frame: PlotFrame, x_ticks: Sequence[float],
          y_ticks: Sequence[float], x_label: str, y_label: str, title: str,
          y_format: str = "{:.1f}") -> None:
    import cv2

    origin = frame.to_pixel(frame.x_min, 0.0)
    cv2.line(canvas, origin, frame.to_pixel(frame.x_max, 0.0), (0, 0, 0), 1)
    cv2.line(canvas, origin, frame.to_pixel(frame.x_min, frame.y_max), (0, 0, 0), 1)
    for x in x_ticks:
        column, row = frame.to_pixel(x, 0.0)
        cv2.line(canvas, (column, row), (column, row + 4), (0, 0, 0), 1)
        text = f"{x:g}"
        cv2.putText(canvas, text, (column - 4 * len(text), row + 18), _FONT, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)
    for y in y_ticks:
        column, row = frame.to_pixel(frame.x_min, y)
        cv2.line(canvas, (column - 4, row), (column, row), (0, 0, 0), 1)
        cv2.line(canvas, (column + 1, row), (frame.to_pixel(frame.x_max, y)[0], row),
                 (230, 230, 230), 1)
        cv2.putText(canvas, y_format.format(y), (column - 40, row + 4), _FONT, 0.4, (0, 0, 0),
                    1, cv2.LINE_AA)
    cv2.putText(canvas, x_label, (frame.left + 100, frame.height - 12), _FONT, 0.45, (0, 0, 0),
                1, cv2.LINE_AA)
    cv2.putText(canvas, y_label, (8, frame.top - 10), _FONT, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(canvas, title, (frame.left + 100, frame.top - 10), _FONT, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)


def _legend(canvas: np.ndarray, frame: PlotFrame, labels: Sequence[str]) -> None:
    import cv2

    x = frame.width - frame.right + 12
    for i, label in enumerate(labels):
        y = frame.top + 14 + 20 * i
        colour = PALETTE[i % len(PALETTE)]
        cv2.rectangle(canvas, (x, y - 8), (x + 14, y + 4), colour, -1)
        cv2.putText(canvas, label[:26], (x + 20, y + 3), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def recall_curve(errors: Sequence[float], x_max: float) -> tuple[np.ndarray, np.ndarray]:
    """The step curve (x, recall) of :func:`dg_plugin.metrics.pose_auc` up to ``x_max``.

    Recall at ``x`` is the fraction of pairs with error ``<= x``; infinite errors never count.
    """
    n = len(errors)
    if n == 0:
        return np.array([0.0, x_max]), np.array([0.0, 0.0])
    finite = np.sort(np.asarray(errors, np.float64))
    finite = finite[finite <= x_max]
    xs, ys = [0.0], [0.0]
    for i, e in enumerate(finite):
        xs += [e, e]
        ys += [ys[-1], (i + 1) / n]
    xs.append(x_max)
    ys.append(ys[-1])
    return np.array(xs), np.array(ys)


def draw_pose_error_curves(curves: dict[str, Sequence[float]],
                           frame: PlotFrame = PlotFrame(),
                           x_label: str = "pose error threshold (deg)",
                           title: str = "cumulative pose error") -> np.ndarray:
    """Cumulative error curves as a BGR image ``(H, W, 3)``.

    Args:
        curves: legend label -> per-pair errors (pose errors in degrees by default; inf = failed
            estimate).
        frame: plot geometry; ``x_max`` is the largest error shown.
        x_label: the x axis' label (its unit).
        title: the plot's title.
    """
    import cv2

    canvas = _canvas(frame)
    _axes(canvas, frame, x_ticks=np.linspace(frame.x_min, frame.x_max, 5),
          y_ticks=np.linspace(0, frame.y_max, 6), x_label=x_label,
          y_label="pairs below", title=title)
    for i, errors in enumerate(curves.values()):
        xs, ys = recall_curve(errors, frame.x_max)
        points = np.array([frame.to_pixel(x, y) for x, y in zip(xs, ys)], np.int32)
        cv2.polylines(canvas, [points], False, PALETTE[i % len(PALETTE)], 2, cv2.LINE_AA)
    _legend(canvas, frame, list(curves))
    return canvas


def draw_moving_bars(values: dict[str, tuple[float, float]],
                     frame: PlotFrame | None = None) -> np.ndarray:
    """Grouped bars of M_mov and K_mov per model as a BGR image ``(H, W, 3)``.

    Args:
        values: legend label -> (M_mov, K_mov) as fractions in [0, 1].
        frame: plot geometry; by default x spans one unit per model and y [0, 1].

    Bar ``i`` (model ``i``) covers x in ``[i + 0.1, i + 0.45]`` for M_mov and
    ``[i + 0.55, i + 0.9]`` for K_mov, filled with the model's colour (K_mov hatched darker).
    """
    import cv2

    frame = frame or PlotFrame(x_max=max(len(values), 1), y_max=1.0, right=200)
    canvas = _canvas(frame)
    _axes(canvas, frame, x_ticks=[], y_ticks=np.linspace(0, frame.y_max, 6),
          x_label="left bar: M_mov, right bar: K_mov (lower is better)", y_label="%",
          title="matches / keypoints on moving objects",
          y_format="{:.0%}" if frame.y_max <= 1 else "{:.1f}")
    label_text = list(values)
    for i, (m_mov, k_mov) in enumerate(values.values()):
        colour = PALETTE[i % len(PALETTE)]
        darker = tuple(int(c * 0.6) for c in colour)
        for (start, end), value, fill in (((0.1, 0.45), m_mov, colour),
                                          ((0.55, 0.9), k_mov, darker)):
            top_left = frame.to_pixel(i + start, min(float(value), frame.y_max))
            bottom_right = frame.to_pixel(i + end, 0.0)
            cv2.rectangle(canvas, top_left, bottom_right, fill, -1)
            text = f"{100 * value:.1f}"
            cv2.putText(canvas, text, (top_left[0], top_left[1] - 4), _FONT, 0.35, (0, 0, 0), 1,
                        cv2.LINE_AA)
        column, row = frame.to_pixel(i + 0.1, 0.0)
        cv2.putText(canvas, label_text[i][:14], (column, row + 16), _FONT, 0.35, (0, 0, 0), 1,
                    cv2.LINE_AA)
    _legend(canvas, frame, list(values))
    return canvas


def _write_png(path: Path, image: np.ndarray) -> None:
    import cv2

    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"could not encode {path}")
    write_atomic(path, encoded.tobytes())


def _labels(runs: Sequence[Run]) -> list[str]:
    """Legend labels: the model, with the job number where two runs share a model."""
    counts: dict[str, int] = {}
    for run in runs:
        counts[run.model] = counts.get(run.model, 0) + 1
    return [run.model if counts[run.model] == 1 else f"{run.model} (job {run.job})"
            for run in runs]


def write_comparison(sweep_dir: str | Path, runs: Sequence[Run] | None = None,
                     title: str | None = None) -> dict[str, Path]:
    """Write the comparison files (module docstring) into ``sweep_dir``.

    Args:
        sweep_dir: the sweep folder; its run folders are read unless ``runs`` is given.
        runs: the runs to compare, in any order (they are put in table order).
        title: a heading for ``comparison.md``.

    Returns:
        ``{"md", "csv", "bars"}`` plus ``"curves"`` (pose error curves) when a run has pose
        errors and ``"h_curves"`` (homography error curves) when a run has homography errors
        -> the written paths; empty when no run finished.
    """
    sweep_dir = Path(sweep_dir)
    runs = table_order(find_runs(sweep_dir) if runs is None else runs)
    if not runs:
        return {}
    labels = _labels(runs)
    outputs = {"md": sweep_dir / "comparison.md", "csv": sweep_dir / "comparison.csv"}
    write_atomic(outputs["md"], format_markdown(runs, title))
    write_atomic(outputs["csv"], format_csv(runs))
    for output, errors_of, key, thresholds, unit, kind in (
            ("curves", "pose_errors", "auc", AUC_THRESHOLDS, "deg", "pose"),
            ("h_curves", "homography_errors", "h_auc", HOMOGRAPHY_AUC_THRESHOLDS, "px",
             "homography")):
        plotted = [(label, run) for label, run in zip(labels, runs) if getattr(run, errors_of)]
        if not plotted:
            continue
        auc_key = f"{key}@{thresholds[-1]:g}"
        curves = {f"{label} {100 * run.metrics.get(auc_key, 0.0):.1f}": getattr(run, errors_of)
                  for label, run in plotted}
        frame = PlotFrame(x_max=float(thresholds[-1]))
        canvas = draw_pose_error_curves(curves, frame, x_label=f"{kind} error threshold ({unit})",
                                        title=f"cumulative {kind} error")
        import cv2

        cv2.putText(canvas, f"legend: model {auc_key.upper().replace('_', '-')} (%)",
                    (frame.width - frame.right + 12, frame.height - 12), _FONT, 0.35, (0, 0, 0),
                    1, cv2.LINE_AA)
        outputs[output] = sweep_dir / f"{kind}_error_curves.png"
        _write_png(outputs[output], canvas)
    outputs["bars"] = sweep_dir / "moving_bars.png"
    bars = {label: (run.metrics.get("m_mov", 0.0), run.metrics.get("k_mov", 0.0))
            for label, run in zip(labels, runs)}
    _write_png(outputs["bars"], draw_moving_bars(bars))
    return outputs
