"""tools/analysis/moving_label_stats.py: the counts of one label file, by hand."""

from __future__ import annotations


import numpy as np
import pytest


@pytest.fixture()
def tool(load_tool):
    return load_tool("moving_label_stats")


def test_pair_counts_by_hand(tool):
    """Instances: 1 flagged moving (truly moving), 2 undecided with one keypoint per image
    (few), 3 undecided with many, 4 decided static though truly moving; one static keypoint
    wrongly flagged (on instance 1 in image 1, truth says static there)."""
    instance0 = np.array([0, 1, 1, 2, 3, 3, 3, 4])
    instance1 = np.array([0, 1, 1, 2, 3, 3, 3, 4])
    data = {
        "instance_ids": np.array([1, 2, 3, 4]),
        "instance_undecided": np.array([False, True, True, False]),
        "instance_moving": np.array([True, False, False, False]),
        "instance0": instance0, "instance1": instance1,
        "moving_gt0": np.array([0, 1, 1, 1, 1, 1, 1, 1], bool),
        "moving_gt1": np.array([0, 1, 0, 1, 1, 1, 1, 1], bool),
        "moving0": instance0 == 1, "moving1": instance1 == 1,
        "gt_matches0": np.array([0, -1, -1, -2, -2, -2, -2, -2]),
        "gt_matches1": np.array([0, -1, -1, -2, -2, -2, -2, -2]),
    }
    counts = tool.pair_counts(data, min_keypoints=3)
    assert counts["moving"] == 7 + 6
    assert counts["labelled"] == 2 + 1  # truly moving and -1
    assert (counts["flagged"], counts["flagged_true"], counts["static_flagged"]) == (4, 3, 1)
    assert counts["unlabelled"] == 10
    # Instance 2 has 1 keypoint per image (< 3): "few"; instance 3 has 3: "other undecided".
    assert (counts["unlabelled_few"], counts["unlabelled_undecided"],
            counts["unlabelled_static"]) == (2, 6, 2)
