"""dg_plugin.metrics against hand computations, OpenCV's Rodrigues and projective geometry."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dg_plugin.batching import collate_pairs
from dg_plugin.metrics import (
    EPIPOLAR_THRESHOLD,
    aggregate,
    batch_statistics,
    format_table,
    match_errors,
    pair_statistics,
    pose_auc,
    rotation_error_deg,
    translation_error_deg,
)

K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
T_TRUE = torch.tensor([1.0, 0.1, 0.2], dtype=torch.float64)


def rotation(axis: list[float], degrees: float) -> torch.Tensor:
    """Rotation by ``degrees`` about ``axis``, built by OpenCV's Rodrigues formula."""
    axis_np = np.asarray(axis, dtype=np.float64)
    rvec = axis_np / np.linalg.norm(axis_np) * math.radians(degrees)
    return torch.from_numpy(cv2.Rodrigues(rvec)[0])


R_TRUE = rotation([0.0, 1.0, 0.2], 10.0)


def pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3], T[:3, 3] = R, t
    return T


def project(points: torch.Tensor, R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Pixels of world (= camera 0) points ``(N, 3)`` seen by a camera at ``X_cam = R X + t``."""
    camera = points @ R.T + t
    pixels = camera @ K.T
    return pixels[:, :2] / pixels[:, 2:]


def scene(num_points: int, seed: int = 0, R: torch.Tensor = R_TRUE, t: torch.Tensor = T_TRUE):
    """Exact correspondences: keypoint i of image 0 and keypoint i of image 1 see the same point."""
    generator = torch.Generator().manual_seed(seed)
    low = torch.tensor([-2.0, -1.5, 4.0], dtype=torch.float64)
    high = torch.tensor([2.0, 1.5, 8.0], dtype=torch.float64)
    unit = torch.rand(num_points, 3, generator=generator, dtype=torch.float64)
    points = low + (high - low) * unit
    identity = torch.eye(3, dtype=torch.float64)
    return project(points, identity, torch.zeros(3, dtype=torch.float64)), project(points, R, t)


def identity_matches(n: int) -> torch.Tensor:
    return torch.arange(n)


def hand_symmetric_epipolar(kpts0, kpts1, R, t) -> np.ndarray:
    """(x1^T E x0)^2 (1/|l1_xy|^2 + 1/|l0_xy|^2) with E = [t]x R, in normalized coordinates."""
    K_inv = np.linalg.inv(K.numpy())
    x0 = np.c_[kpts0.numpy(), np.ones(len(kpts0))] @ K_inv.T
    x1 = np.c_[kpts1.numpy(), np.ones(len(kpts1))] @ K_inv.T
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]], dtype=np.float64)
    E = tx @ R.numpy()
    line1 = x0 @ E.T  # epipolar lines in image 1, E x0
    line0 = x1 @ E  # epipolar lines in image 0, E^T x1
    residual = np.sum(x1 * line1, axis=1)
    return residual**2 * (1 / (line1[:, 0] ** 2 + line1[:, 1] ** 2)
                          + 1 / (line0[:, 0] ** 2 + line0[:, 1] ** 2))


# ---- AUC -------------------------------------------------------------------------------------


def test_auc_matches_hand_computed_for_errors_1_3_inf():
    # Sorted errors 1, 3, inf with recalls 1/3, 2/3, 1; curve from (0, 0).
    # t=2:  (0,0)-(1,1/3)-(2,1/3): 1/6 + 1/3 = 1/2, / 2 = 0.25
    # t=5:  (0,0)-(1,1/3)-(3,2/3)-(5,2/3): 1/6 + 1 + 4/3 = 5/2, / 5 = 0.5
    # t=10: ... -(10,2/3): 1/6 + 1 + 14/3 = 35/6, / 10 = 0.58333
    assert pose_auc([3.0, math.inf, 1.0], [2.0, 5.0, 10.0]) == pytest.approx([0.25, 0.5, 35 / 60])


def test_auc_matches_hand_computed_for_errors_2_8_30():
    # Recalls 1/3, 2/3, 1 at 2, 8, 30 degrees.
    # t=5:  1/3 + 1/3*3 = 4/3, / 5 = 4/15
    # t=10: 1/3 + (1/3+2/3)/2*6 + 2/3*2 = 14/3, / 10 = 7/15
    # t=20: 1/3 + 3 + 2/3*12 = 34/3, / 20 = 17/30
    assert pose_auc([30.0, 2.0, 8.0]) == pytest.approx([4 / 15, 7 / 15, 17 / 30])


def test_auc_is_zero_without_pairs_or_with_only_failures():
    assert pose_auc([]) == [0.0, 0.0, 0.0]
    assert pose_auc([math.inf, math.inf]) == [0.0, 0.0, 0.0]


def test_auc_of_perfect_poses_is_one():
    assert pose_auc([0.0, 0.0, 0.0]) == pytest.approx([1.0, 1.0, 1.0])


# ---- pose error ------------------------------------------------------------------------------


@pytest.mark.parametrize("degrees", [0.0, 7.0, 33.0, 120.0, 179.0])
def test_rotation_error_is_the_angle_of_the_relative_rotation(degrees):
    R_gt = rotation([0.3, -1.0, 0.5], 25.0)
    R_est = R_gt @ rotation([1.0, 2.0, -0.5], degrees)
    assert rotation_error_deg(R_gt.numpy(), R_est.numpy()) == pytest.approx(degrees, abs=1e-5)


@pytest.mark.parametrize("degrees, expected", [(0.0, 0.0), (30.0, 30.0), (90.0, 90.0),
                                               (150.0, 30.0), (180.0, 0.0)])
def test_translation_error_folds_opposite_directions(degrees, expected):
    t_gt = np.array([1.0, 0.0, 0.0])
    t_est = 3.0 * (rotation([0.0, 0.0, 1.0], degrees).numpy() @ t_gt)
    assert translation_error_deg(t_gt, t_est) == pytest.approx(expected, abs=1e-5)


def test_pose_error_is_near_zero_for_exact_projections():
    kpts0, kpts1 = scene(40)
    stats = pair_statistics(kpts0, kpts1, identity_matches(40), K, K, pose(R_TRUE, T_TRUE))
    assert stats["pose_error"] < 1e-3
    assert stats["num_matches"] == stats["num_correct"] == 40
    assert stats["rotation_only"] is False


def test_pose_error_equals_a_known_rotation_perturbation_of_the_ground_truth():
    kpts0, kpts1 = scene(40)
    # The matches follow R_TRUE; the ground truth claims R_TRUE @ Q with Q a 7 degree rotation.
    R_gt = R_TRUE @ rotation([0.2, 0.1, 1.0], 7.0)
    stats = pair_statistics(kpts0, kpts1, identity_matches(40), K, K, pose(R_gt, T_TRUE))
    assert stats["rotation_error"] == pytest.approx(7.0, abs=1e-3)
    assert stats["translation_error"] < 1e-3
    assert stats["pose_error"] == pytest.approx(7.0, abs=1e-3)


def test_flipped_ground_truth_translation_gives_zero_error():
    kpts0, kpts1 = scene(40)
    stats = pair_statistics(kpts0, kpts1, identity_matches(40), K, K, pose(R_TRUE, -T_TRUE))
    assert stats["pose_error"] < 1e-3


@pytest.mark.parametrize("num_matches", [0, 1, 4])
def test_fewer_than_five_matches_give_infinite_error(num_matches):
    kpts0, kpts1 = scene(10)
    matches0 = torch.full((10,), -1)
    matches0[:num_matches] = torch.arange(num_matches)
    stats = pair_statistics(kpts0, kpts1, matches0, K, K, pose(R_TRUE, T_TRUE))
    assert math.isinf(stats["pose_error"])
    assert stats["num_correct"] == num_matches


def test_rotation_only_pair_scores_the_rotation_error_alone():
    kpts0, kpts1 = scene(40)
    # A translation-free ground truth: its translation error is undefined and must not count,
    # otherwise the error would be max(6, inf) or NaN instead of the 6 degree rotation error.
    R_gt = R_TRUE @ rotation([1.0, 0.0, 0.3], 6.0)
    stats = pair_statistics(
        kpts0, kpts1, identity_matches(40), K, K, pose(R_gt, torch.zeros(3, dtype=torch.float64))
    )
    assert stats["rotation_only"] is True
    assert math.isnan(stats["translation_error"])
    assert stats["pose_error"] == pytest.approx(6.0, abs=1e-3)


def test_rotation_only_pair_judges_matches_by_the_rotation_homography():
    zero = torch.zeros(3, dtype=torch.float64)
    kpts0, kpts1 = scene(6, R=R_TRUE, t=zero)
    kpts1[3:] += torch.tensor([30.0, 0.0], dtype=torch.float64)
    errors = match_errors(kpts0, kpts1, K, K, pose(R_TRUE, zero))
    assert errors[:3].max() < 1e-12
    # A 30 px shift is 0.06 in normalized units in image 1 alone: 0.0036 > 5e-4.
    assert errors[3:].min() > 0.06**2
    stats = pair_statistics(kpts0, kpts1, identity_matches(6), K, K, pose(R_TRUE, zero))
    assert stats["num_correct"] == 3


# ---- epipolar correctness --------------------------------------------------------------------


def test_epipolar_error_matches_hand_computation():
    kpts0, kpts1 = scene(20, seed=3)
    generator = torch.Generator().manual_seed(1)
    kpts1 = kpts1 + 20 * torch.randn(kpts1.shape, generator=generator, dtype=torch.float64)
    expected = hand_symmetric_epipolar(kpts0, kpts1, R_TRUE, T_TRUE)
    errors = match_errors(kpts0, kpts1, K, K, pose(R_TRUE, T_TRUE)).numpy()
    np.testing.assert_allclose(errors, expected, rtol=1e-9)


def test_match_along_the_epipolar_line_is_correct_and_off_the_line_is_not():
    kpts0, kpts1 = scene(1, seed=5)
    K_inv = torch.linalg.inv(K)
    tx = torch.tensor([[0, -T_TRUE[2], T_TRUE[1]], [T_TRUE[2], 0, -T_TRUE[0]],
                       [-T_TRUE[1], T_TRUE[0], 0]], dtype=torch.float64)
    F = K_inv.T @ tx @ R_TRUE @ K_inv
    a, b, _ = F @ torch.tensor([kpts0[0, 0], kpts0[0, 1], 1.0], dtype=torch.float64)
    along = torch.stack([-b, a]) / torch.hypot(a, b)
    normal = torch.stack([a, b]) / torch.hypot(a, b)
    candidates = torch.stack([
        kpts1[0] + 40.0 * along,  # still on the line: correct
        kpts1[0] + 2.0 * normal,  # 2 px off: about 2 * (2 / 500)^2 = 3e-5 < 5e-4, correct
        kpts1[0] + 30.0 * normal,  # 30 px off: (30 / 500)^2 = 3.6e-3 in image 1 alone, wrong
    ])
    errors = match_errors(kpts0.expand(3, 2), candidates, K, K, pose(R_TRUE, T_TRUE))
    assert errors[0] < 1e-12
    assert errors[1] < EPIPOLAR_THRESHOLD
    assert errors[2] > EPIPOLAR_THRESHOLD
    stats = pair_statistics(kpts0.expand(3, 2), candidates, torch.arange(3), K, K,
                            pose(R_TRUE, T_TRUE))
    assert stats["num_correct"] == 2


# ---- precision, matching score, moving ratios ------------------------------------------------


def three_pairs() -> list[dict]:
    """Pair A: 25 + 20 keypoints, 18 exact + 2 swapped matches; B: 3 exact matches; C: none."""
    T = pose(R_TRUE, T_TRUE).to(torch.float32)
    kpts0_a, kpts1_a = scene(20, seed=11)
    extra = torch.tensor([[10.0, 10.0], [600, 20], [300, 400], [50, 450], [620, 470]],
                         dtype=torch.float64)
    matches0_a = torch.cat([torch.arange(18), torch.tensor([19, 18]), torch.full((5,), -1)])
    moving0_a = torch.zeros(25, dtype=torch.bool)
    moving0_a[[0, 1, 20]] = True
    moving1_a = torch.zeros(20, dtype=torch.bool)
    moving1_a[[1, 5, 19]] = True
    kpts0_b, kpts1_b = scene(4, seed=12)
    pairs = [
        dict(keypoints0=torch.cat([kpts0_a, extra]), keypoints1=kpts1_a, matches0=matches0_a,
             moving0=moving0_a, moving1=moving1_a),
        dict(keypoints0=kpts0_b, keypoints1=kpts1_b, matches0=torch.tensor([0, 1, 2, -1]),
             moving0=torch.tensor([False, False, False, True]), moving1=torch.zeros(4, dtype=bool)),
        dict(keypoints0=torch.tensor([[100.0, 100.0], [200, 200]]),
             keypoints1=torch.tensor([[100.0, 100.0], [200, 200], [300, 300]]),
             matches0=torch.tensor([-1, -1]), moving0=torch.zeros(2, dtype=bool),
             moving1=torch.tensor([True, False, False])),
    ]
    for p in pairs:
        p.update(K0=K.float(), K1=K.float(), T_0to1=T)
        p["keypoints0"], p["keypoints1"] = p["keypoints0"].float(), p["keypoints1"].float()
    return pairs


def collate_with_predictions(pairs: list[dict]) -> tuple[dict, dict]:
    data = [{k: v for k, v in p.items() if k != "matches0"} for p in pairs]
    return {"matches0": torch.cat([p["matches0"] for p in pairs])}, collate_pairs(data)


def test_swapped_matches_of_pair_a_are_far_from_their_epipolar_lines():
    # Precondition of the hand counts below: the two swapped matches of pair A are wrong.
    kpts0, kpts1 = scene(20, seed=11)
    swapped = hand_symmetric_epipolar(kpts0[[18, 19]], kpts1[[19, 18]], R_TRUE, T_TRUE)
    assert swapped.min() > 10 * EPIPOLAR_THRESHOLD


def test_batch_statistics_count_matches_per_pair():
    pred, batch = collate_with_predictions(three_pairs())
    stats = batch_statistics(pred, batch)
    assert [s["num_matches"] for s in stats] == [20, 3, 0]
    assert [s["num_correct"] for s in stats] == [18, 3, 0]
    assert [s["num_keypoints0"] for s in stats] == [25, 4, 2]
    # Pair A: matches 0 (moving0), 1 (both), 5 (moving1[5]) and 18 -> 19 (moving1[19]).
    assert [s["num_moving_matches"] for s in stats] == [4, 0, 0]
    assert [s["num_matched_moving0"] for s in stats] == [2, 0, 0]
    assert [s["num_matched_moving1"] for s in stats] == [3, 0, 0]
    assert [s["num_moving0"] + s["num_moving1"] for s in stats] == [6, 1, 1]
    assert stats[0]["pose_error"] < 1e-2
    assert math.isinf(stats[1]["pose_error"]) and math.isinf(stats[2]["pose_error"])


def test_aggregate_matches_hand_computed_metrics():
    pred, batch = collate_with_predictions(three_pairs())
    metrics = aggregate(batch_statistics(pred, batch))
    # Errors ~0, inf, inf: the curve jumps to 1/3 at ~0 and stays there, AUC = 1/3.
    for key in ("auc@5", "auc@10", "auc@20"):
        assert metrics[key] == pytest.approx(1 / 3, abs=1e-3)
    assert metrics["precision"] == pytest.approx((18 / 20 + 3 / 3) / 2)  # C left out
    assert metrics["num_pairs_without_matches"] == 1
    assert metrics["matching_score"] == pytest.approx((18 / 25 + 3 / 4 + 0 / 2) / 3)
    assert metrics["m_mov"] == pytest.approx(4 / 23)
    assert metrics["k_mov"] == pytest.approx((2 + 3) / (6 + 1 + 1))
    assert metrics["num_moving_keypoints"] == 8
    assert metrics["num_matched_moving_keypoints"] == 5
    assert metrics["num_pairs"] == 3
    assert metrics["num_matches"] == 23


def test_aggregate_of_no_pairs_is_zero():
    metrics = aggregate([])
    assert metrics["num_pairs"] == 0
    for key in ("auc@5", "auc@10", "auc@20", "precision", "matching_score", "m_mov", "k_mov"):
        assert metrics[key] == 0.0


def test_batch_statistics_rejects_matches_of_the_wrong_length():
    pred, batch = collate_with_predictions(three_pairs())
    with pytest.raises(ValueError, match="matches0"):
        batch_statistics({"matches0": pred["matches0"][:-1]}, batch)


def test_format_table_shows_percentages_and_counts():
    table = format_table({"test/auc@5": 0.5, "test/precision": 0.95, "test/num_pairs": 3.0},
                         title="demo")
    lines = table.splitlines()
    assert lines[0] == "demo"
    header = [cell.strip() for cell in lines[1].strip("|").split("|")]
    values = [cell.strip() for cell in lines[3].strip("|").split("|")]
    row = dict(zip(header, values))
    assert row["AUC@5"] == "50.00"
    assert row["P"] == "95.00"
    assert row["pairs"] == "3"
    assert row["AUC@10"] == "-"


# ---- property test ---------------------------------------------------------------------------


@st.composite
def random_pairs(draw):
    pairs, matches = [], []
    for _ in range(draw(st.integers(1, 3))):
        n0, n1 = draw(st.integers(0, 8)), draw(st.integers(0, 8))
        coords = st.floats(0.0, 640.0, allow_nan=False)
        kpts0 = torch.tensor(draw(st.lists(st.tuples(coords, coords), min_size=n0, max_size=n0)),
                             dtype=torch.float32).reshape(n0, 2)
        kpts1 = torch.tensor(draw(st.lists(st.tuples(coords, coords), min_size=n1, max_size=n1)),
                             dtype=torch.float32).reshape(n1, 2)
        matches0 = torch.tensor(draw(st.lists(st.integers(-1, n1 - 1), min_size=n0, max_size=n0)),
                                dtype=torch.long)
        translation = torch.tensor(draw(st.sampled_from([[0.0, 0, 0], [1.0, 0, 0], [0.3, -1, 2]])))
        angle = draw(st.floats(0.0, 90.0))
        pairs.append(dict(
            keypoints0=kpts0, keypoints1=kpts1,
            moving0=torch.tensor(draw(st.lists(st.booleans(), min_size=n0, max_size=n0)),
                                 dtype=torch.bool),
            moving1=torch.tensor(draw(st.lists(st.booleans(), min_size=n1, max_size=n1)),
                                 dtype=torch.bool),
            K0=K.float(), K1=K.float(),
            T_0to1=pose(rotation([0.0, 1.0, 0.0], angle), translation.double()).float(),
        ))
        matches.append(matches0)
    return pairs, matches


@settings(max_examples=40, deadline=None)
@given(random_pairs())
def test_random_batches_give_finite_metrics_with_fixed_keys(pairs_and_matches):
    pairs, matches = pairs_and_matches
    batch = collate_pairs(pairs)
    stats = batch_statistics({"matches0": torch.cat(matches)}, batch)
    metrics = aggregate(stats)
    assert set(metrics) == set(aggregate([]))
    assert all(math.isfinite(v) for v in metrics.values())
    for key in ("auc@5", "auc@10", "auc@20", "precision", "matching_score", "m_mov", "k_mov"):
        assert 0.0 <= metrics[key] <= 1.0
    assert metrics["num_pairs"] == len(pairs)
    assert metrics["num_matches"] == sum(int((m >= 0).sum()) for m in matches)
    assert all(s["num_correct"] <= s["num_matches"] for s in stats)
