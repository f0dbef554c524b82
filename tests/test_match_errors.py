"""tools/analysis/match_errors.py: wrong homography matches by error and by cause, hand-computed."""

from __future__ import annotations

import numpy as np
import pytest

from dg_plugin.metrics import homography_pair_statistics


@pytest.fixture()
def tool(load_tool):
    return load_tool("match_errors")


def test_breakdown_of_a_shift_by_hand(tool):
    """Image 1 is image 0 shifted 10 px right (100 x 80 px). Keypoint 0 lands on (30, 20), where
    image 1 has a keypoint (correct); keypoint 1 lands 5 px from its match (near miss, but its
    true partner exists); keypoint 2 lands on (50, 60), matched 40 px away, and no keypoint of
    image 1 lies within 3 px (gross, no partner); keypoint 3 lands at x = 105, out of view,
    matched 20 px away (middle); keypoint 4 is unmatched."""
    H = np.array([[1.0, 0, 10], [0, 1, 0], [0, 0, 1]])
    keypoints0 = np.array([[20.0, 20], [40, 40], [40, 60], [95, 10], [5, 5]])
    keypoints1 = np.array([[30.0, 20], [50, 40], [55, 40], [90, 60], [85, 10]])
    matches0 = np.array([0, 2, 3, 4, -1])
    counts = tool.error_breakdown(keypoints0, keypoints1, matches0, H, (100, 80))
    assert counts == {"matches": 4, "correct": 1, "wrong": 3, "near_miss": 1, "middle": 1,
                      "gross": 1, "out_of_view": 1, "no_partner": 1}
    # the same correct count as the metric's own rule
    stats = homography_pair_statistics(keypoints0, keypoints1, matches0, H, (100, 80))
    assert stats["num_correct"] == counts["correct"]


def test_a_warp_behind_the_horizon_is_wrong_and_out_of_view(tool):
    H = np.array([[1.0, 0, 0], [0, 1, 0], [-0.02, 0, 1]])   # w = 1 - 0.02 x < 0 for x > 50
    counts = tool.error_breakdown(np.array([[60.0, 10]]), np.array([[10.0, 10]]),
                                  np.array([0]), H, (100, 80))
    assert (counts["correct"], counts["wrong"], counts["gross"], counts["out_of_view"]) == \
        (0, 1, 1, 1)


def test_no_matches_and_bad_inputs(tool):
    counts = tool.error_breakdown(np.zeros((2, 2)), np.zeros((0, 2)), np.array([-1, -1]),
                                  np.eye(3), (10, 10))
    assert set(counts.values()) == {0}
    with pytest.raises(ValueError, match="matches0 has 1 entries but keypoints0 has 2"):
        tool.error_breakdown(np.zeros((2, 2)), np.zeros((1, 2)), np.array([0]), np.eye(3),
                             (10, 10))
    with pytest.raises(ValueError, match="indexes keypoint 3 of image 1, which has 1"):
        tool.error_breakdown(np.zeros((1, 2)), np.zeros((1, 2)), np.array([3]), np.eye(3),
                             (10, 10))


def test_warp_in_view_by_hand(tool):
    """A 10 px shift right into a 100 x 80 image 1: x = 85 lands at 95 (in), x = 95 at 105
    (out), y = -1 is out; a point behind the horizon is out and at infinity."""
    H = np.array([[1.0, 0, 10], [0, 1, 0], [0, 0, 1]])
    warped, inside = tool.warp_in_view(np.array([[85.0, 5], [95, 5], [20, -1]]), H, (100, 80))
    np.testing.assert_allclose(warped, [[95, 5], [105, 5], [30, -1]])
    assert inside.tolist() == [True, False, False]
    horizon = np.array([[1.0, 0, 0], [0, 1, 0], [-0.02, 0, 1]])
    warped, inside = tool.warp_in_view(np.array([[60.0, 10]]), horizon, (100, 80))
    assert not inside[0] and np.isinf(warped).all()
