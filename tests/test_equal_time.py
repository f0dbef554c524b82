"""bench/equal_time.py: correct matches under a homography by hand, the table's cells."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import equal_time  # noqa: E402


def test_correct_matches_under_a_homography_by_hand():
    homography = np.array([[2.0, 0.0, 10.0], [0.0, 2.0, -5.0], [0.0, 0.0, 1.0]])
    keypoints0 = torch.tensor([[0.0, 0.0], [10.0, 10.0], [5.0, 5.0], [1.0, 1.0]])
    # true positions: (10, -5), (30, 15), (20, 5), (12, -3)
    keypoints1 = torch.tensor([[10.0, -5.0], [32.0, 15.0], [20.0, 9.0], [12.0, -3.0]])
    matches0 = torch.tensor([0, 1, 2, -1])
    # errors: 0 (correct), 2 (correct), 4 (> 3 px: wrong); keypoint 3 unmatched
    assert equal_time.count_correct(matches0, keypoints0, keypoints1, homography) == 2
    assert equal_time.count_correct(torch.full((4,), -1), keypoints0, keypoints1,
                                    homography) == 0


def test_table_cells():
    rows = [{"matcher": "mnn", "keypoints": 512, "ms": 2.4, "matches": 300, "correct": 150,
             "P": 0.5},
            {"matcher": "lightglue-disk", "keypoints": 2048, "ms": 1234.5, "matches": 900}]
    text = equal_time.markdown(rows, {"mnn": {"512": 91.234}})
    lines = text.splitlines()
    assert lines[2] == "| `mnn` | 512 | 2 | 300 | 150 | 50.0 | 91.23 |"
    assert lines[3] == "| `lightglue-disk` | 2048 | 1234 | 900 | - | - | - |"


def test_matcher_specs_carry_inference_arguments():
    assert equal_time.matcher_spec("mnn") == ("mnn", {})
    assert equal_time.matcher_spec("dynamicglue-lg-disk@depth_confidence=0.9+width_confidence=-1"
                                   ) == ("dynamicglue-lg-disk",
                                         {"depth_confidence": 0.9, "width_confidence": -1})
    with pytest.raises(ValueError, match="'depth' is not key=value"):
        equal_time.matcher_spec("dynamicglue-lg-disk@depth")
    matcher = equal_time.build("dynamicglue-disk@filter_threshold=0.3")
    assert matcher.matcher.filter_threshold == 0.3
