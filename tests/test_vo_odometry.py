"""Stereo VO on a short rendered street sequence: accuracy, tracking loss, re-initialisation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dg_plugin.api import load_matcher
from dg_plugin.depth import make_depth_source
from dg_plugin.features import extract
from dg_plugin.sim import render_sequence
from dg_plugin.sim.presets import vo_scene
from dg_plugin.vo import StereoVO, VOConfig, ate
from dg_plugin.vo.odometry import backproject, predict_pose

NUM_FRAMES = 10
# Measured (medium grade, 10 frames at 480x240, ground-truth depth, mnn, 512 SIFT): 4-DoF ATE
# 0.010 / 0.023 / 0.014 / 0.015 m for seeds 0-3 (this fixture: seed 3) over 9-10 m of path,
# i.e. 0.1-0.2% of the distance, from SIFT localisation noise alone. 0.05 m (0.5%) is 2x the
# worst seed; a wrong pose chain (inverted transform, lost frame, bad depth) is metres off.
ATE_BOUND_M = 0.05


class FrameList:
    """A rendered sequence with its frames kept in memory (rendering costs ~0.3 s a frame)."""

    def __init__(self, seq, frames):
        self.K, self.baseline, self.image_size = seq.K, seq.baseline, seq.image_size
        self.instances, self.frames = seq.instances, frames
        self.num_frames = len(frames)

    def frame(self, index):
        return self.frames[index]


@pytest.fixture(scope="module")
def street():
    config, cars = vo_scene("medium", seed=3, num_frames=NUM_FRAMES, image_size=(480, 240),
                            focal_length=375.0)
    seq = render_sequence(config, cars)
    return FrameList(seq, [seq.frame(i) for i in range(NUM_FRAMES)])


_FEATURES: dict[bytes, dict] = {}


def sift(image):
    """512 SIFT features, remembered per image: the tests run the VO on the same frames."""
    key = image.tobytes()
    if key not in _FEATURES:
        out = extract(image, "sift", max_keypoints=512)
        _FEATURES[key] = {name: out[name].numpy() for name in ("keypoints", "descriptors")}
    return _FEATURES[key]


def ground_truth(seq):
    return np.stack([f.T_world_cam for f in seq.frames])


def run(seq, matcher=None, config=VOConfig()):
    vo = StereoVO(matcher or load_matcher("mnn"), sift, make_depth_source("gt"), config)
    return vo.run(seq, initial_pose=seq.frames[0].T_world_cam)


def test_backprojected_keypoints_project_back_to_their_pixels():
    K = np.array([[400.0, 0, 200], [0, 400.0, 100], [0, 0, 1]])
    depth = np.full((200, 400), 7.0, np.float32)
    depth[50, 300] = np.nan
    points = backproject(np.array([[120.0, 30.0], [300.0, 50.0]]), depth, K, 0.5, 80.0)
    np.testing.assert_allclose(points[0], [(120 - 200) / 400 * 7, (30 - 100) / 400 * 7, 7.0])
    assert np.isnan(points[1]).all()
    pose = np.eye(4)
    pose[0, 3] = 1.0
    np.testing.assert_allclose(predict_pose([np.eye(4), pose])[0, 3], 2.0)


def test_vo_with_ground_truth_depth_and_mnn_tracks_the_sequence(street):
    result = run(street)
    gt = ground_truth(street)
    path = np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum()
    error = ate(result.poses, gt, "4dof")["rmse"]
    print(f"ATE 4-DoF {error:.4f} m over {path:.1f} m")
    assert error < ATE_BOUND_M and path > 8.0
    assert result.lost_frames == [] and result.tracked.all()
    assert result.keyframes[0] == 0 and len(result.keyframes) >= 2
    assert (result.num_inliers[1:] >= VOConfig().min_inliers).all()
    # Unaligned, the estimate starts at the ground truth and stays near it.
    assert np.linalg.norm(result.poses[-1, :3, 3] - gt[-1, :3, 3]) < 3 * ATE_BOUND_M


def test_blank_frame_is_counted_as_lost_and_tracking_resumes(street):
    frames = list(street.frames)
    blank = 6
    frames[blank] = dataclasses.replace(frames[blank],
                                        image_left=np.zeros_like(frames[blank].image_left))
    seq = FrameList(street, frames)
    result = run(seq)
    assert result.lost_frames == [blank] and "min_matches" in result.failure_reasons[blank]
    assert result.reinitialisations == []  # no keypoints: the old keyframe is kept
    assert not result.tracked[blank] and result.tracked[blank + 1:].all()
    np.testing.assert_allclose(result.poses[blank],
                               predict_pose([result.poses[blank - 2], result.poses[blank - 1]]))
    assert np.isfinite(result.poses).all()
    assert ate(result.poses, ground_truth(street), "4dof")["rmse"] < 2 * ATE_BOUND_M


def test_matcher_failure_reinitialises_on_the_frame_and_is_counted(street):
    mnn = load_matcher("mnn")
    calls = {"n": 0}
    fail_at = 5  # the 5th matching call tracks frame 5

    def flaky(data):
        calls["n"] += 1
        out = dict(mnn(data))
        if calls["n"] == fail_at:
            out["matches"] = out["matches"][:3]
        return out

    result = run(street, matcher=flaky)
    assert result.lost_frames == [fail_at] and result.reinitialisations == [fail_at]
    assert fail_at in result.keyframes and result.tracked[fail_at + 1:].all()
    # One predicted frame: the chain continues from the prediction, with a bounded error.
    assert ate(result.poses, ground_truth(street), "4dof")["rmse"] < 0.5


def test_too_strict_thresholds_lose_every_frame_without_crashing(street):
    seq = FrameList(street, street.frames[:4])
    result = run(seq, config=VOConfig(min_inliers=10_000))
    assert result.lost_frames == [1, 2, 3] and result.reinitialisations == [1, 2, 3]
    assert np.isfinite(result.poses).all()
    # No motion was ever measured: the constant-velocity prediction keeps the first pose.
    np.testing.assert_allclose(result.poses[3], result.poses[0], atol=1e-12)
