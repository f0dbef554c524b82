"""``tools/analysis/gate_threshold.py``: the operating point chosen on validation sweeps by the
release gates' eight criteria, on hand-made sweeps whose counts are worked out below."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tools.analysis import gate_threshold as tool


def street(m_mov, k_mov, auc20, precision):
    return {"m_mov": m_mov, "k_mov": k_mov, "auc@20": auc20, "precision": precision}


def photos(correct, precision):
    return {"num_correct": correct, "precision": precision}


def write(folder: Path, street_entries: dict, photo_entries: dict[int, dict]) -> Path:
    (folder / "sweep").mkdir(parents=True)
    (folder / "sweep" / "filter_sweep_street.json").write_text(json.dumps(street_entries))
    for n, entries in photo_entries.items():
        (folder / f"sweep_h{n}").mkdir()
        (folder / f"sweep_h{n}" / "filter_sweep_homography.json").write_text(json.dumps(entries))
    return folder


@pytest.fixture
def folders(tmp_path):
    # reference: M_mov 4%, K_mov 40%, AUC@20 88, P 99; photos 1000 (60%) and 5000 (70%)
    reference = write(tmp_path / "ref", {"0.1,0.0": street(0.04, 0.4, 0.88, 0.99)},
                      {512: {"0.1,0.0": photos(1000, 0.6)}, 2048: {"0.1,0.0": photos(5000, 0.7)}})
    candidate = write(tmp_path / "cand", {
        # 0.1: moving 50% / 50% of the reference's, precision below it on both photo sizes: 4
        "0.1,0.0": street(0.02, 0.2, 0.885, 0.995),
        # 0.3: all but AUC@20 (86.5 < 88 - 1): 7, the higher AUC of the two sevens
        "0.3,0.0": street(0.009, 0.09, 0.865, 0.995),
        # 0.4: all but AUC@20 (86.0): 7
        "0.4,0.0": street(0.008, 0.08, 0.86, 0.996),
        # 0.5: AUC@20 and both correct counts (88% of the reference's) fail: 5
        "0.5,0.0": street(0.005, 0.05, 0.868, 0.997),
        # with a matchability filter: would meet all eight, but the pick uses m = 0 only
        "0.3,0.2": street(0.001, 0.01, 0.99, 0.999),
        # a threshold the photograph sweeps lack is left out
        "0.05,0.0": street(0.03, 0.3, 0.89, 0.99),
    }, {512: {"0.1,0.0": photos(1000, 0.55), "0.3,0.0": photos(950, 0.62),
              "0.4,0.0": photos(930, 0.64), "0.5,0.0": photos(880, 0.7),
              "0.3,0.2": photos(1000, 0.9)},
        2048: {"0.1,0.0": photos(5000, 0.65), "0.3,0.0": photos(4600, 0.72),
               "0.4,0.0": photos(4550, 0.74), "0.5,0.0": photos(4400, 0.75),
               "0.3,0.2": photos(5000, 0.9)}})
    return candidate, reference


def test_the_most_criteria_win_and_ties_go_to_the_higher_auc(folders):
    candidate, reference = folders
    scored = tool.score(candidate, reference)
    assert [row["threshold"] for row in scored] == [0.1, 0.3, 0.4, 0.5]
    assert [row["passed"] for row in scored] == [4, 7, 7, 5]
    assert scored[0]["failed"] == ["street M_mov (%)", "street K_mov (%)", "photos @512 P (%)",
                                   "photos @2048 P (%)"]
    assert scored[3]["failed"] == ["street AUC@20", "photos @512 correct matches",
                                   "photos @2048 correct matches"]
    chosen = tool.pick(scored)
    assert chosen["threshold"] == 0.3
    assert chosen["failed"] == ["street AUC@20"]
    table = tool.markdown(scored, chosen)
    assert "| **0.3** | 7 of 8 | 86.50 | street AUC@20 |" in table


def test_bad_sweeps_are_named(folders, tmp_path):
    candidate, reference = folders
    with pytest.raises(FileNotFoundError, match="filter_sweep.py with --out"):
        tool.score(candidate, tmp_path / "missing")
    two = write(tmp_path / "two", {"0.1,0.0": street(0.04, 0.4, 0.88, 0.99),
                                   "0.2,0.0": street(0.03, 0.3, 0.87, 0.99)},
                {512: {"0.1,0.0": photos(1000, 0.6)}, 2048: {"0.1,0.0": photos(5000, 0.7)}})
    with pytest.raises(ValueError, match="holds 2 thresholds.*--reference-threshold"):
        tool.score(candidate, two)
    assert tool.score(candidate, two, reference_threshold=0.1)[1]["passed"] == 7
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"0.1": {}}))
    with pytest.raises(ValueError, match="is not '<threshold>,<matchability>'"):
        tool.read_sweep(bad)
