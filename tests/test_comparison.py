"""dg_plugin.comparison: table rows from run folders, pose-error curves and moving bars (pixels)."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from dg_plugin import comparison
from dg_plugin.comparison import PALETTE, PlotFrame


def _run_folder(root: Path, name: str, model: str, metrics: dict[str, float],
                pose_errors: list[float], overrides: list[str],
                homography_errors: list[float] | None = None) -> Path:
    """A run folder as MatchingMetrics writes it; with ``homography_errors`` its pairs are
    homography pairs (empty pose_error cells, as in test_pairs.csv of data=homography)."""
    folder = root / name
    (folder / ".hydra").mkdir(parents=True)
    record = {"model": model, "data": "points", **{f"test/{k}": v for k, v in metrics.items()}}
    (folder / "metrics.json").write_text(json.dumps(record))
    with open(folder / "test_pairs.csv", "w", newline="") as f:
        writer = csv.writer(f)
        if homography_errors is None:
            writer.writerow(["pair", "pose_error"])
            writer.writerows([[f"p{i}", e] for i, e in enumerate(pose_errors)])
        else:
            writer.writerow(["pair", "pose_error", "homography_error"])
            writer.writerows([[f"h{i}", "", e] for i, e in enumerate(homography_errors)])
    (folder / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    return folder


METRICS_DG = {"auc@5": 0.25, "auc@10": 0.5, "auc@20": 0.75, "precision": 0.9,
              "matching_score": 0.4, "m_mov": 0.02, "k_mov": 0.1, "num_pairs": 4.0,
              "num_matches": 120.0, "ms_per_pair": 12.345}
METRICS_MNN = {**METRICS_DG, "auc@5": 0.5, "precision": 0.8, "m_mov": 0.2, "k_mov": 0.9,
               "ms_per_pair": 0.5}


@pytest.fixture
def sweep(tmp_path: Path) -> Path:
    # Job order puts DynamicGlue first; the table must still start with MNN (paper order).
    _run_folder(tmp_path, "0_dynamicglue", "dynamicglue", METRICS_DG, [1.0, 3.0, math.inf, 30.0],
                ["model=dynamicglue", "data=points", "trainer.max_epochs=2"])
    _run_folder(tmp_path, "1_mnn", "mnn", METRICS_MNN, [0.5, 0.5, 0.5, 0.5],
                ["model=mnn", "data=points"])
    return tmp_path


def _cells(markdown: str) -> list[list[str]]:
    rows = [line for line in markdown.splitlines() if line.startswith("|")]
    return [[c.strip() for c in row.strip("|").split("|")] for row in rows[2:]]


def test_table_rows_follow_the_paper_order_with_percentages(sweep):
    runs = comparison.table_order(comparison.find_runs(sweep))
    assert [r.model for r in runs] == ["mnn", "dynamicglue"]
    rows = _cells(comparison.format_markdown(runs))
    header = comparison.HEADER
    mnn, dg = (dict(zip(header, row)) for row in rows)
    assert mnn["model"] == "mnn" and dg["model"] == "dynamicglue"
    # Only what is not shared by all jobs: data=points is common, the epochs are not.
    assert dg["overrides"] == "trainer.max_epochs=2" and mnn["overrides"] == "-"
    assert dg["AUC@5"] == "25.00" and mnn["AUC@5"] == "**50.00**"  # the best in bold
    assert dg["P"] == "**90.00**" and mnn["P"] == "80.00"
    assert dg["AUC@20"] == mnn["AUC@20"] == "75.00"  # a tie of all rows: no bold
    assert dg["K_mov"] == "10.00" and mnn["M_mov"] == "20.00"
    assert dg["pairs"] == "4" and dg["matches"] == "120" and dg["ms/pair"] == "12.3"


METRICS_H = {"h_auc@1": 0.2, "h_auc@3": 0.6, "h_auc@5": 0.7, "precision": 0.95,
             "matching_score": 0.3, "m_mov": 0.0, "k_mov": 0.0, "num_pairs": 3.0,
             "num_matches": 90.0, "ms_per_pair": 4.0}
POSE_AUCS = ["AUC@5", "AUC@10", "AUC@20"]
H_AUCS = ["H-AUC@1", "H-AUC@3", "H-AUC@5"]


def _homography_sweep(root: Path, first_job: int = 0) -> Path:
    _run_folder(root, f"{first_job}_dynamicglue", "dynamicglue", METRICS_H, [],
                ["model=dynamicglue", "data=homography"], homography_errors=[0.5, 2.0, math.inf])
    _run_folder(root, f"{first_job + 1}_mnn", "mnn", {**METRICS_H, "h_auc@1": 0.4}, [],
                ["model=mnn", "data=homography"], homography_errors=[0.2, 0.2, 9.0])
    return root


def test_homography_runs_get_h_auc_columns_and_no_pose_auc(tmp_path):
    outputs = comparison.write_comparison(_homography_sweep(tmp_path))
    table = outputs["md"].read_text()
    header = [c.strip() for c in table.splitlines()[0].strip("|").split("|")]
    assert header[:5] == ["model", "overrides", *H_AUCS]
    assert not set(POSE_AUCS) & set(header) and "nan" not in table.lower()
    mnn, dg = (dict(zip(comparison.table_header(comparison.find_runs(tmp_path)), row))
               for row in _cells(table))
    assert (mnn["model"], dg["model"]) == ("mnn", "dynamicglue")
    assert mnn["H-AUC@1"] == "**40.00**" and dg["H-AUC@1"] == "20.00"
    assert mnn["H-AUC@5"] == dg["H-AUC@5"] == "70.00"  # a tie of all rows: no bold
    assert dg["P"] == "95.00" and dg["pairs"] == "3"
    with open(outputs["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[2:5] == H_AUCS and "AUC@5" not in rows[0]
    assert float(rows[1]["H-AUC@3"]) == pytest.approx(60.0)
    # No pose errors: no pose curve; the corner-error curves instead.
    assert set(outputs) == {"md", "csv", "h_curves", "bars"}
    assert outputs["h_curves"].name == "homography_error_curves.png"
    assert not (tmp_path / "pose_error_curves.png").exists()
    runs = comparison.find_runs(tmp_path)
    assert [r.homography_errors for r in runs] == [[0.5, 2.0, math.inf], [0.2, 0.2, 9.0]]
    assert all(r.pose_errors == [] for r in runs)


def test_a_mixed_sweep_shows_both_auc_groups_with_empty_cells(sweep):
    _homography_sweep(sweep, first_job=2)  # jobs 2 and 3 beside the pose jobs 0 and 1
    runs = comparison.table_order(comparison.find_runs(sweep))
    assert [(r.model, r.job) for r in runs] == [("mnn", 1), ("mnn", 3), ("dynamicglue", 0),
                                                 ("dynamicglue", 2)]
    assert comparison.table_header(runs)[2:8] == POSE_AUCS + H_AUCS
    rows = [dict(zip(comparison.table_header(runs), row))
            for row in _cells(comparison.format_markdown(runs))]
    pose_mnn, h_mnn, pose_dg, h_dg = rows
    assert [pose_mnn[k] for k in POSE_AUCS + H_AUCS] == ["**50.00**", "50.00", "75.00",
                                                         "-", "-", "-"]
    assert [h_mnn[k] for k in POSE_AUCS + H_AUCS] == ["-", "-", "-", "**40.00**", "60.00",
                                                      "70.00"]
    assert pose_dg["AUC@5"] == "25.00" and h_dg["H-AUC@1"] == "20.00"
    assert h_dg["P"] == "**95.00**"  # P is compared across both kinds of runs
    with open(comparison.write_comparison(sweep, runs=runs)["csv"]) as f:
        csv_rows = list(csv.DictReader(f))
    assert csv_rows[0]["H-AUC@1"] == "" and csv_rows[1]["AUC@20"] == ""
    assert float(csv_rows[1]["H-AUC@1"]) == pytest.approx(40.0)
    assert all((sweep / name).is_file() for name in ("pose_error_curves.png",
                                                      "homography_error_curves.png"))


def test_rows_put_pretrained_lightglue_between_the_baselines_and_trained_models(tmp_path):
    names = ["dynamicglue_no_time", "my_matcher", "lightglue", "lightglue_finetune",
             "dynamicglue", "lighterglue_pretrained", "superglue", "other", "mnn_ratio",
             "lightglue_pretrained", "mnn"]
    for job, name in enumerate(names):
        _run_folder(tmp_path, f"{job}_{name}", name, METRICS_DG, [1.0], [f"model={name}"])
    runs = comparison.table_order(comparison.find_runs(tmp_path))
    assert [r.model for r in runs] == [
        "mnn", "mnn_ratio", "lightglue_pretrained", "lighterglue_pretrained",
        "lightglue_finetune", "superglue", "lightglue", "dynamicglue", "dynamicglue_no_time",
        "my_matcher", "other"]  # names not listed last, in job order


def test_moving_ratios_are_missing_when_nothing_moves(tmp_path):
    static = {**METRICS_MNN, "num_moving_keypoints": 0.0, "m_mov": 0.0, "k_mov": 0.0}
    _run_folder(tmp_path, "0_mnn", "mnn", static, [1.0], [])
    _run_folder(tmp_path, "1_dynamicglue", "dynamicglue",
                {**METRICS_DG, "num_moving_keypoints": 10.0, "m_mov": 0.0}, [1.0], [])
    table = comparison.format_markdown(comparison.find_runs(tmp_path))
    rows = {row[0]: dict(zip(comparison.HEADER, row)) for row in _cells(table)}
    assert rows["mnn"]["M_mov"] == rows["mnn"]["K_mov"] == "-"
    assert rows["dynamicglue"]["M_mov"] == "0.00"  # something moves: a measured 0


def test_a_nan_metric_is_shown_as_missing(tmp_path):
    _run_folder(tmp_path, "0_mnn", "mnn", {**METRICS_MNN, "auc@5": math.nan}, [1.0], [])
    table = comparison.format_markdown(comparison.find_runs(tmp_path))
    row = dict(zip(comparison.HEADER, _cells(table)[0]))
    assert row["AUC@5"] == "-" and row["AUC@10"] == "50.00" and "nan" not in table.lower()


def test_write_comparison_writes_md_csv_and_plots(sweep):
    outputs = comparison.write_comparison(sweep)
    assert set(outputs) == {"md", "csv", "curves", "bars"}
    with open(outputs["csv"]) as f:
        rows = list(csv.DictReader(f))
    assert [r["model"] for r in rows] == ["mnn", "dynamicglue"]
    assert float(rows[1]["AUC@10"]) == pytest.approx(50.0)
    assert float(rows[1]["ms/pair"]) == pytest.approx(12.345)
    assert rows[1]["job"] == "0" and rows[1]["run_dir"].endswith("0_dynamicglue")
    import cv2

    for key in ("curves", "bars"):
        image = cv2.imread(str(outputs[key]))
        assert image is not None and image.shape == (480, 720, 3)


def test_no_finished_job_writes_nothing(tmp_path):
    (tmp_path / "0_mnn").mkdir()
    assert comparison.write_comparison(tmp_path) == {}
    assert not (tmp_path / "comparison.md").exists()


def test_corrupt_metrics_file_is_named(tmp_path):
    folder = tmp_path / "0_mnn"
    folder.mkdir()
    (folder / "metrics.json").write_text("{not json")
    with pytest.raises(ValueError, match="0_mnn/metrics.json"):
        comparison.find_runs(tmp_path)


def test_recall_curve_steps_at_each_error_below_the_limit():
    xs, ys = comparison.recall_curve([3.0, 1.0, math.inf, 30.0], 20.0)
    # 4 pairs: a quarter recalled at 1 deg, half at 3 deg; inf and 30 deg never (below 20 deg).
    assert xs.tolist() == [0.0, 1.0, 1.0, 3.0, 3.0, 20.0]
    assert ys.tolist() == [0.0, 0.0, 0.25, 0.25, 0.5, 0.5]
    # Its area up to 5 deg with the steps held: (0.25 * 2 + 0.5 * 2) / 5.
    xs5, ys5 = comparison.recall_curve([3.0, 1.0, math.inf, 30.0], 5.0)
    assert float(np.sum(np.diff(xs5) * ys5[:-1])) / 5.0 == pytest.approx(0.3)


def test_curve_pixels_sit_at_the_recall_of_their_model():
    frame = PlotFrame()
    image = comparison.draw_pose_error_curves({"a": [2.0, 6.0], "b": [0.0, 0.0, 0.0, 0.0]}, frame)
    # Model a: half of its pairs are below 4 and 5 degrees; the rise to 1 is at 6 degrees.
    for x, y in ((4.0, 0.5), (5.0, 0.5), (6.0, 0.8)):
        column, row = frame.to_pixel(x, y)
        assert tuple(int(v) for v in image[row, column]) == PALETTE[0]
    # Model b has every pair at 0 degrees: its curve runs along recall 1 (drawn over a's).
    column, row = frame.to_pixel(1.0, 1.0)
    assert tuple(int(v) for v in image[row, column]) == PALETTE[1]
    column, row = frame.to_pixel(1.0, 0.5)
    assert tuple(int(v) for v in image[row, column]) == (255, 255, 255)


def test_bar_heights_are_the_moving_ratios():
    frame = PlotFrame(x_max=2, y_max=1.0)
    image = comparison.draw_moving_bars({"mnn": (0.2, 0.9), "dg": (0.05, 0.4)}, frame)
    mnn_colour = PALETTE[0]
    dg_dark = tuple(int(c * 0.6) for c in PALETTE[1])
    # Inside each bar just below its top, and white just above it.
    for x, value, colour in ((0.27, 0.2, mnn_colour), (1.72, 0.4, dg_dark)):
        column, row = frame.to_pixel(x, value)
        assert tuple(int(v) for v in image[row + 2, column]) == colour
        top = frame.to_pixel(x, value + 0.1)
        assert tuple(int(v) for v in image[top[1], top[0]]) != colour


@pytest.mark.slow
def test_training_multirun_writes_the_same_table(tmp_path):
    """``python train.py -m``: a baseline and a one-epoch tiny DynamicGlue, one row each."""
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT, SMALL_DATA

    sweep = tmp_path / "sweep"
    command = [sys.executable, "train.py", "-m", "model=mnn,dynamicglue", "data=points",
               "+model_overrides.dynamicglue.matcher_conf={descriptor_dim:32,n_layers:1,"
               "num_heads:2,input_dim:256}", "trainer.max_epochs=1",
               "callbacks.match_visualizer.num_val_pairs=0", f"hydra.sweep.dir={sweep}",
               *SMALL_DATA]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    runs = comparison.table_order(comparison.find_runs(sweep))
    assert [r.model for r in runs] == ["mnn", "dynamicglue"]
    with open(sweep / "comparison.csv") as f:
        rows = list(csv.DictReader(f))
    for row, run in zip(rows, runs):
        assert float(row["AUC@20"]) == pytest.approx(100 * run.metrics["auc@20"])
        assert float(row["pairs"]) == 8
    assert (sweep / "1_dynamicglue" / "checkpoints" / "last.ckpt").is_file()
