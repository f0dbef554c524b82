"""VO alignment and trajectory metrics against known transforms and hand-computed errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dg_plugin.io.poses import read_tum
from dg_plugin.vo.align import align_position_yaw, apply_to_poses, rotation_about, umeyama
from dg_plugin.vo.metrics import (align_trajectory, ate, dynamic_label, mean_rpe,
                                  moving_pixel_share, rpe, write_trajectory)


def _poses(positions: np.ndarray, rotations: np.ndarray | None = None) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(positions), 1, 1))
    poses[:, :3, 3] = positions
    if rotations is not None:
        poses[:, :3, :3] = rotations
    return poses


def test_umeyama_recovers_a_known_similarity_and_rigid_transform():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3)) * [10.0, 3.0, 1.0]
    R = Rotation.from_euler("zyx", [40, -15, 25], degrees=True).as_matrix()
    t = np.array([3.0, -2.0, 0.5])
    scale, R_fit, t_fit = umeyama(src, 2.5 * src @ R.T + t, with_scale=True)
    assert scale == pytest.approx(2.5, rel=1e-10)
    np.testing.assert_allclose(R_fit, R, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-9)
    scale, R_fit, t_fit = umeyama(src, src @ R.T + t)
    assert scale == 1.0
    np.testing.assert_allclose(R_fit, R, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-9)
    # A reflection in the data still gives a proper rotation (det +1).
    _, R_fit, _ = umeyama(src, src * [1.0, 1.0, -1.0])
    assert np.linalg.det(R_fit) == pytest.approx(1.0)


def test_position_yaw_alignment_recovers_yaw_and_is_optimal_among_yaws():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(40, 3)) * [20.0, 5.0, 1.0]
    R = rotation_about([0, 0, 1], np.deg2rad(-70.0))
    t = np.array([1.0, 2.0, -3.0])
    R_fit, t_fit = align_position_yaw(src, src @ R.T + t)
    np.testing.assert_allclose(R_fit, R, atol=1e-10)
    np.testing.assert_allclose(t_fit, t, atol=1e-9)
    # With a pitch in the true transform, no yaw fits exactly; the returned one is the best yaw.
    tilted = src @ (R @ rotation_about([0, 1, 0], 0.2)).T + t
    R_fit, t_fit = align_position_yaw(src, tilted)
    assert R_fit[2, 2] == pytest.approx(1.0) and abs(R_fit[0, 2]) < 1e-12

    def cost(rotation):
        moved = src @ rotation.T
        return ((tilted - (moved + (tilted.mean(0) - moved.mean(0)))) ** 2).sum()

    best = min(cost(rotation_about([0, 0, 1], a)) for a in np.linspace(-np.pi, np.pi, 20001))
    assert cost(R_fit) <= best + 1e-6
    # Another up axis: rotation about world y.
    R_y = rotation_about([0, 1, 0], 0.9)
    R_fit, _ = align_position_yaw(src, src @ R_y.T, up=(0.0, 2.0, 0.0))
    np.testing.assert_allclose(R_fit, R_y, atol=1e-10)


def test_ate_is_zero_after_alignment_and_hand_computed_for_known_errors():
    positions = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    gt = _poses(positions)
    R = rotation_about([0, 0, 1], 0.4)
    moved = apply_to_poses(gt, R, np.array([5.0, -1.0, 2.0]))
    assert ate(moved, gt, "4dof")["rmse"] == pytest.approx(0.0, abs=1e-9)
    assert ate(moved, gt, "se3")["rmse"] == pytest.approx(0.0, abs=1e-9)
    # Alternating +-0.3 m in height: zero mean, no yaw can remove it -> RMSE 0.3 m exactly.
    noisy = gt.copy()
    noisy[:, 2, 3] = 0.3 * (-1.0) ** np.arange(10)
    result = ate(noisy, gt, "4dof")
    assert result["rmse"] == pytest.approx(0.3) and result["max"] == pytest.approx(0.3)
    assert result["num_frames"] == 10
    # A pitched estimate: SE(3) removes the pitch, 4-DoF cannot.
    pitched = apply_to_poses(gt, rotation_about([0, 1, 0], 0.1), np.zeros(3))
    assert ate(pitched, gt, "se3")["rmse"] == pytest.approx(0.0, abs=1e-9)
    assert ate(pitched, gt, "4dof")["rmse"] > 0.1
    # Frames without a pose are skipped; none at all gives None, not NaN.
    missing = noisy.copy()
    missing[3] = np.nan
    assert ate(missing, gt)["num_frames"] == 9
    assert ate(np.full_like(gt, np.nan), gt)["rmse"] is None
    with pytest.raises(ValueError, match="unknown alignment"):
        align_trajectory(gt, gt, "sim2")


def test_rpe_matches_hand_computed_scale_and_yaw_drift():
    positions = np.stack([np.arange(11.0), np.zeros(11), np.zeros(11)], 1)
    gt = _poses(positions)
    # 10% too long steps: every sub-trajectory of L metres is 0.1 L too long -> 10%, 0 deg/m.
    scaled = _poses(positions * 1.1)
    out = rpe(scaled, gt, [2, 5, 20])
    assert out["2"]["translation_pct"] == pytest.approx(10.0)
    assert out["2"]["num_pairs"] == 9 and out["5"]["num_pairs"] == 6
    assert out["5"]["rotation_deg_per_m"] == pytest.approx(0.0, abs=1e-9)
    assert out["20"] == {"translation_pct": None, "rotation_deg_per_m": None, "num_pairs": 0}
    # Orientation drifting by 0.5 deg per metre about the up axis -> 0.5 deg/m for any length.
    yaws = np.stack([rotation_about([0, 0, 1], np.deg2rad(0.5 * k)) for k in range(11)])
    drift = rpe(_poses(positions, yaws), gt, [2, 5])
    assert drift["2"]["rotation_deg_per_m"] == pytest.approx(0.5)
    assert drift["5"]["rotation_deg_per_m"] == pytest.approx(0.5)
    assert mean_rpe(out)["translation_pct"] == pytest.approx(10.0)
    assert mean_rpe({"5": out["20"]}) == {"translation_pct": None, "rotation_deg_per_m": None}


def test_dynamic_label_from_moving_pixel_share():
    instance = np.zeros((10, 10), np.int32)
    instance[:2, :5] = 3  # 10% on a moving id
    instance[5, :] = 4  # parked, not moving
    share = moving_pixel_share(instance, [3, 7])
    assert share == pytest.approx(0.10)
    assert dynamic_label(share) == "high"
    assert dynamic_label(0.005) == "low" and dynamic_label(0.02) == "medium"
    assert dynamic_label(None) == "n/a"


def test_tum_trajectory_round_trips_and_skips_missing_poses(tmp_path):
    rng = np.random.default_rng(2)
    rotations = Rotation.from_rotvec(rng.normal(size=(6, 3))).as_matrix()
    poses = _poses(rng.normal(size=(6, 3)) * 10, rotations)
    poses[2] = np.nan
    times = np.arange(6) * 0.1 + 1000.0
    write_trajectory(tmp_path / "trajectory.txt", times, poses)
    read = read_tum(tmp_path / "trajectory.txt")
    keep = [0, 1, 3, 4, 5]
    np.testing.assert_allclose(read.timestamps, times[keep], atol=1e-9)
    np.testing.assert_allclose(read.poses, poses[keep], atol=1e-12)
    assert not list(tmp_path.glob("*.tmp"))
