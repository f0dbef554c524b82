"""Depth: SGBM on a ray-cast textured stereo pair, disparity maths, files, left->right warp."""

from __future__ import annotations

import numpy as np
import pytest

from dg_plugin.depth import (FolderDepth, GroundTruthDepth, SGBMParams, disparity_to_depth,
                             load_depth_file, make_depth_source, save_depth_png, sgbm_disparity,
                             stereo_depth, warp_depth_left_to_right)
from tests.test_labels import BASELINE, FOCAL, street_scene


def test_sgbm_depth_stays_in_the_measured_error_band():
    """Measured on the test street (320x240, f = 300 px, b = 0.6 m, depth 4-45 m, 64
    disparities), frames 0 / 4. Raw SGBM (no discontinuity test): valid share 0.80 / 0.79 (the
    left 64 columns cannot be matched; 0.998 / 0.986 right of them), median relative error
    0.6 / 1.2 %, 90th percentile 2.8 / 4.8 %, 97 / 95 % of valid pixels within 5 %, 99th
    percentile 7.0 / 8.1 %. The default discontinuity test (1 px) keeps 0.94 / 0.92 right of
    the band and cuts the 99th percentile to 6.6 / 7.0 %.
    """
    scene = street_scene()
    for index in (0, 4):
        frame = scene.frame(index)
        raw = stereo_depth(frame.image_left, frame.image_right, scene.K, scene.baseline,
                           SGBMParams(num_disparities=64, max_disparity_step=None))
        edged = stereo_depth(frame.image_left, frame.image_right, scene.K, scene.baseline,
                             SGBMParams(num_disparities=64))
        tails = []
        for depth, right_share in ((raw, 0.97), (edged, 0.9)):
            valid = np.isfinite(depth)
            assert valid.mean() > 0.7 and valid[:, 64:].mean() > right_share
            assert not valid[:, :60].any()  # SGBM's dead band is NaN, never 0 or inf
            relative = np.abs(depth[valid] - frame.depth[valid]) / frame.depth[valid]
            assert np.median(relative) < 0.02
            assert np.percentile(relative, 90) < 0.06
            assert (relative < 0.05).mean() > 0.93
            tails.append(np.percentile(relative, 99))
        assert np.isfinite(edged).sum() < np.isfinite(raw).sum()
        assert tails[1] < tails[0]  # dropping discontinuities removes the worst errors


def test_disparity_to_depth_is_focal_times_baseline_over_disparity():
    disparity = np.array([[10.0, 2.5, 0.0, -1.0, np.nan]], np.float32)
    depth = disparity_to_depth(disparity, focal=100.0, baseline=0.5)
    np.testing.assert_allclose(depth[0, :2], [5.0, 20.0])
    assert np.isnan(depth[0, 2:]).all()


def test_sgbm_marks_textureless_and_out_of_range_pixels_nan():
    flat = np.full((64, 128), 128, np.uint8)
    disparity = sgbm_disparity(flat, flat, SGBMParams(num_disparities=16))
    assert np.isnan(disparity).mean() > 0.9
    assert not (disparity <= 0).any()  # NaN, never 0 or negative
    with pytest.raises(ValueError, match="multiple of 16"):
        sgbm_disparity(flat, flat, SGBMParams(num_disparities=20))


def test_warped_left_depth_matches_the_rendered_right_depth():
    frame = street_scene().frame(2)
    warped = warp_depth_left_to_right(frame.depth, FOCAL, BASELINE)
    both = np.isfinite(warped)
    # Only what the left camera cannot see stays empty: mostly the right border (disparities
    # up to ~45 px), where the right camera looks past the left image.
    assert both.mean() > 0.9 and both[:, :-50].mean() > 0.98
    relative = np.abs(warped[both] - frame.depth_right[both]) / frame.depth_right[both]
    assert (relative < 0.03).mean() > 0.98  # splatting to whole columns: <= 1 px off


def test_depth_files_round_trip(tmp_path):
    depth = np.array([[1.5, 0.0], [np.nan, 12.3456]], np.float32)
    np.save(tmp_path / "000007.npy", depth)
    save_depth_png(tmp_path / "000007.png", depth, scale=1000.0)
    from_npy = load_depth_file(tmp_path / "000007.npy")
    from_png = load_depth_file(tmp_path / "000007.png", scale=1000.0)
    for loaded in (from_npy, from_png):
        np.testing.assert_allclose(loaded[[0, 1], [0, 1]], [1.5, 12.3456], atol=5e-4)
        assert np.isnan(loaded[0, 1]) and np.isnan(loaded[1, 0])

    class FrameStub:
        index, timestamp = 7, 0.7

    source = FolderDepth(str(tmp_path), "{index:06d}.png", scale=1000.0)
    np.testing.assert_array_equal(source(FrameStub(), np.eye(3), 0.5), from_png)
    with pytest.raises(FileNotFoundError):
        load_depth_file(tmp_path / "missing.npy")
    with pytest.raises(ValueError, match="unknown depth source"):
        make_depth_source("lidar")


def test_ground_truth_source_turns_inf_and_zero_into_nan():
    class FrameStub:
        index, depth = 0, np.array([[np.inf, 0.0, 3.0]], np.float32)

    depth = GroundTruthDepth()(FrameStub(), np.eye(3), 0.5)
    assert np.isnan(depth[0, :2]).all() and depth[0, 2] == 3.0


def test_disparity_edges_flag_a_step_and_the_neighbours_of_holes():
    from dg_plugin.depth import disparity_edges

    disparity = np.full((5, 20), 20.0, np.float32)
    disparity[:, 10:] = 5.0  # a 15 px disparity step between columns 9 and 10
    disparity[2, 3] = np.nan
    edges = disparity_edges(disparity, max_step=1.0, radius=1)
    expected = np.zeros((5, 20), bool)
    expected[:, 9:11] = True  # both sides of the step, radius 1
    expected[1:4, 2:5] = True  # the hole and its 8 neighbours
    np.testing.assert_array_equal(edges, expected)
    assert not disparity_edges(disparity[:, 12:], max_step=1.0).any()  # flat: nothing
