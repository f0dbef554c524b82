"""tools/analysis/object_matches.py: keypoint classes and their matched counts, by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest


@pytest.fixture()
def tool(load_tool):
    return load_tool("object_matches")


def test_classes_put_moving_before_the_instance(tool):
    instance = np.array([0, 0, 3, 3, 7, 0])
    moving = np.array([False, False, False, True, True, False])
    assert tool.keypoint_classes(instance, moving).tolist() == [0, 0, 1, 2, 2, 0]
    with pytest.raises(ValueError, match="same"):
        tool.keypoint_classes(instance, moving[:-1])


def test_tally_counts_keypoints_and_matches_per_class(tool):
    classes = np.array([0, 0, 1, 2, 2, 0])
    matches0 = np.array([4, -1, 0, -1, 2, 5])
    # background: 3 keypoints, 2 matched; static object: 1, 1; moving: 2, 1
    assert tool.tally(classes, matches0).tolist() == [[3, 2], [1, 1], [2, 1]]
    with pytest.raises(ValueError, match="matches0"):
        tool.tally(classes, matches0[:3])


def test_table_shares_are_of_the_reference(tool):
    ref = np.array([[10, 8], [4, 4], [2, 0]])
    other = np.array([[10, 6], [4, 1], [2, 1]])
    text, result = tool.table({"temporal": {"ref": ref, "other": other}}, ["ref", "other"])
    entry = result["temporal"]
    assert entry["background"]["other"] == {"matched": 6, "share_of_reference": 0.75}
    assert entry["static object"]["other"]["share_of_reference"] == 0.25
    assert entry["static object"]["keypoints"] == 4
    # the reference matched no moving keypoint: the share is undefined, not 0 or inf
    assert math.isnan(entry["moving"]["other"]["share_of_reference"])
    assert "| temporal | static object | 4 | 4 (1.00) | 1 (0.25) |" in text
