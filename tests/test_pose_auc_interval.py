"""tools/analysis/pose_auc_interval.py: the paired AUC difference, by hand and by a loop."""

from __future__ import annotations

import math

import numpy as np
import pytest


@pytest.fixture()
def tool(load_tool):
    return load_tool("pose_auc_interval")


def _write(path, rows, header="pair,pose_error,num_matches"):
    path.write_text(header + "\n" + "".join(f"{p},{e},10\n" for p, e in rows))
    return path


def test_difference_is_the_hand_computed_auc_gap(tool):
    # the recall curve through (0, 0), (e_i, i / n), cut at 20, by trapezoids, / 20:
    # model [0, 10, inf]: 0 + 10 * (1/3 + 2/3) / 2 + 10 * 2/3 = 35/3 -> 7/12
    # reference [5, 5, 30]: 5 * (1/3) / 2 + 0 + 15 * 2/3 = 65/6 -> 13/24
    r = tool.paired_auc_difference([0.0, 10.0, math.inf], [5.0, 5.0, 30.0], resamples=200)
    assert r["model"] == pytest.approx(7 / 12) and r["reference"] == pytest.approx(13 / 24)
    assert r["difference"] == pytest.approx(1 / 24) and r["pairs"] == 3
    # identical runs: every resample gives zero
    same = tool.paired_auc_difference([1.0, 7.0, 40.0], [1.0, 7.0, 40.0], resamples=50)
    assert same["difference"] == same["low"] == same["high"] == 0.0


def test_interval_is_the_percentile_of_paired_resamples(tool):
    rng = np.random.default_rng(3)
    reference = rng.uniform(0, 30, 40)
    model = reference + rng.normal(2.0, 3.0, 40).clip(min=-reference)
    r = tool.paired_auc_difference(model, reference, resamples=300, seed=7)

    def auc(errors, t=20.0):  # the same curve, integrated segment by segment in a loop
        e = sorted(float(x) for x in errors)
        n, area, x0, y0 = len(e), 0.0, 0.0, 0.0
        for i, x in enumerate(e):
            if x >= t:
                break
            area += (x - x0) * (y0 + (i + 1) / n) / 2
            x0, y0 = x, (i + 1) / n
        return (area + (t - x0) * y0) / t

    picks = np.random.default_rng(7).integers(0, 40, size=(300, 40))
    loop = np.array([auc(model[p]) - auc(reference[p]) for p in picks])
    assert r["difference"] == pytest.approx(auc(model) - auc(reference))
    assert (r["low"], r["high"]) == pytest.approx(tuple(np.quantile(loop, [0.025, 0.975])))
    # a model worse on every pair: the whole interval lies below zero
    worse = tool.paired_auc_difference(reference + 3.0, reference, resamples=300)
    assert worse["high"] < 0


def test_runs_are_paired_by_pair_name(tool, tmp_path):
    ref = _write(tmp_path / "ref.csv", [("a", 0.0), ("b", 10.0), ("c", 30.0)])
    run = _write(tmp_path / "run.csv", [("c", 0.0), ("a", 0.0), ("b", 10.0)])  # other order
    (row,) = tool.compare_runs(ref, [run], resamples=100)
    # pair c goes from a failure to 0 degrees: +1/3
    assert row["difference"] == pytest.approx(1 / 3)
    # the AUC ignores the order, the resamples do not: the same errors in another row order
    # pair up exactly, so every resample gives zero (row-order pairing would not)
    shuffled = _write(tmp_path / "shuffled.csv", [("c", 30.0), ("a", 0.0), ("b", 10.0)])
    (same,) = tool.compare_runs(ref, [shuffled], resamples=100)
    assert same["difference"] == same["low"] == same["high"] == 0.0
    out = tmp_path / "gap.json"
    tool.main([str(run), "--reference", str(ref), "--resamples", "100", "--out", str(out)])
    assert "+33.33" in out.with_suffix(".md").read_text()


def test_bad_files_are_named(tool, tmp_path):
    ref = _write(tmp_path / "ref.csv", [("a", 1.0), ("b", 2.0)])
    with pytest.raises(ValueError, match="lacks 1 pair"):
        tool.compare_runs(ref, [_write(tmp_path / "short.csv", [("a", 1.0)])])
    with pytest.raises(ValueError, match="line 3: pose_error must be >= 0"):
        tool.read_pose_errors(_write(tmp_path / "nan.csv", [("a", 1.0), ("b", "nan")]))
    with pytest.raises(ValueError, match="line 2: pose_error must be a number"):
        tool.read_pose_errors(_write(tmp_path / "text.csv", [("a", "x")]))
    with pytest.raises(ValueError, match="appears twice"):
        tool.read_pose_errors(_write(tmp_path / "twice.csv", [("a", 1.0), ("a", 2.0)]))
    with pytest.raises(ValueError, match="missing \\['pose_error'\\]"):
        tool.read_pose_errors(_write(tmp_path / "cols.csv", [], header="pair,error"))
    with pytest.raises(ValueError, match="holds no pair"):
        tool.read_pose_errors(_write(tmp_path / "empty.csv", []))
    with pytest.raises(ValueError, match="same pairs"):
        tool.paired_auc_difference([1.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="at least one of the pairs"):
        tool.paired_auc_difference([], [])
    with pytest.raises(ValueError, match="threshold"):
        tool.paired_auc_difference([1.0], [1.0], threshold=0)
