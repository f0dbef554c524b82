"""Weighted 8-point, epipolar distances and cross-edge features against hand computations."""

import math

import numpy as np
import pytest
import torch

from dg_plugin.geometry import (cross_edge_features, fallback_log_distance, inverse_3x3,
                                intrinsics_from_image_size, normalize_keypoints,
                                normalize_keypoints_exportable, smallest_symmetric_eigenvector,
                                symmetric_epipolar_distance,
                                symmetric_epipolar_distance_exportable, weighted_fundamental,
                                weighted_fundamental_exportable)

K = np.array([[400.0, 0.0, 160.0], [0.0, 410.0, 120.0], [0.0, 0.0, 1.0]])


def _rotation(axis_angle):
    angle = np.linalg.norm(axis_angle)
    axis = np.asarray(axis_angle) / angle
    skew = _skew(axis)
    return np.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _two_view_scene(num_points, seed=0):
    """Pixels of random 3D points in two cameras, and the ground-truth F (x1^T F x0 = 0)."""
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(-1.5, 1.5, num_points), rng.uniform(-1, 1, num_points),
                              rng.uniform(4, 8, num_points)])
    rotation, translation = _rotation([0.05, -0.1, 0.02]), np.array([0.6, 0.1, 0.05])
    points1 = points @ rotation.T + translation
    pixels0 = points @ K.T
    pixels1 = points1 @ K.T
    pixels0, pixels1 = pixels0[:, :2] / pixels0[:, 2:], pixels1[:, :2] / pixels1[:, 2:]
    K_inv = np.linalg.inv(K)
    fundamental = K_inv.T @ _skew(translation) @ rotation @ K_inv
    return torch.from_numpy(pixels0), torch.from_numpy(pixels1), torch.from_numpy(fundamental)


def _same_up_to_scale(a, b):
    a, b = a / a.norm(), b / b.norm()
    return min((a - b).norm(), (a + b).norm())


def _hand_symmetric_distance(points0, points1, fundamental):
    f = fundamental.numpy()
    out = []
    for x0, x1 in zip(points0.numpy(), points1.numpy()):
        h0, h1 = np.append(x0, 1.0), np.append(x1, 1.0)
        line1, line0 = f @ h0, f.T @ h1  # epipolar lines in image 1 and image 0
        d1 = (h1 @ line1) ** 2 / (line1[0] ** 2 + line1[1] ** 2)
        d0 = (h0 @ line0) ** 2 / (line0[0] ** 2 + line0[1] ** 2)
        out.append(d0 + d1)
    return np.array(out)


def test_weighted_eight_point_recovers_ground_truth_fundamental():
    pixels0, pixels1, fundamental = _two_view_scene(30)
    estimate = weighted_fundamental(pixels0, pixels1, torch.ones(30, dtype=torch.float64))
    assert estimate is not None
    assert _same_up_to_scale(estimate, fundamental) < 1e-6
    h0 = torch.cat([pixels0, torch.ones(30, 1, dtype=torch.float64)], 1)
    h1 = torch.cat([pixels1, torch.ones(30, 1, dtype=torch.float64)], 1)
    residual = torch.einsum("ni,ij,nj->n", h1, estimate / estimate.norm(), h0)
    assert residual.abs().max() < 1e-8


def test_zero_weight_outliers_do_not_change_the_fit():
    pixels0, pixels1, fundamental = _two_view_scene(40, seed=1)
    rng = np.random.default_rng(5)
    outliers = torch.from_numpy(rng.uniform([0, 0], [320, 240], (12, 2)))
    corrupted1 = pixels1.clone()
    corrupted1[-12:] = outliers
    weights = torch.ones(40, dtype=torch.float64)
    weights[-12:] = 0.0
    down_weighted = weighted_fundamental(pixels0, corrupted1, weights)
    assert _same_up_to_scale(down_weighted, fundamental) < 1e-6
    inlier_distance = symmetric_epipolar_distance(pixels0[:28], pixels1[:28], down_weighted)
    assert inlier_distance.max() < 1e-8
    # With the outliers at full weight the fit is wrong: inliers are pixels off their lines.
    full_weight = weighted_fundamental(pixels0, corrupted1, torch.ones(40, dtype=torch.float64))
    assert _same_up_to_scale(full_weight, fundamental) > 1e-2
    assert symmetric_epipolar_distance(pixels0[:28], pixels1[:28], full_weight).mean() > 1.0


def test_collinear_points_in_one_image_give_no_fundamental():
    pixels0, pixels1, _ = _two_view_scene(12)
    assert weighted_fundamental(pixels0, pixels1, torch.ones(12, dtype=torch.float64)) is not None
    line = torch.linspace(0, 1, 12, dtype=torch.float64)[:, None]
    assert weighted_fundamental(pixels0, torch.cat([line * 90, line * 30 + 5], 1),
                                torch.ones(12, dtype=torch.float64)) is None


def test_fewer_than_eight_positive_weights_gives_no_fundamental():
    pixels0, pixels1, _ = _two_view_scene(12)
    assert weighted_fundamental(pixels0[:7], pixels1[:7], torch.ones(7)) is None
    weights = torch.zeros(12)
    weights[:7] = 0.5
    assert weighted_fundamental(pixels0, pixels1, weights) is None
    weights[7] = 0.5
    assert weighted_fundamental(pixels0, pixels1, weights) is not None


@pytest.mark.parametrize("layout", ["same_pixel", "collinear"])
def test_degenerate_points_never_give_non_finite_values(layout):
    if layout == "same_pixel":
        points0 = torch.full((10, 2), 50.0)
        points1 = torch.full((10, 2), 70.0)
    else:
        line = torch.linspace(0, 1, 10)[:, None]
        points0 = torch.cat([line * 100, line * 50 + 3], 1)
        points1 = torch.cat([line * 80 + 1, line * 20], 1)
    # The 8-point system has no unique solution there: no F, the fallback features instead.
    assert weighted_fundamental(points0, points1, torch.ones(10)) is None
    # Even an arbitrary F gives finite, nonnegative distances on such points.
    distance = symmetric_epipolar_distance(points0, points1, torch.eye(3))
    assert torch.isfinite(distance).all() and (distance >= 0).all()
    fundamental = None
    edges = torch.stack([torch.arange(10), torch.arange(10)])
    features = cross_edge_features(points0, points1, edges, edges, fundamental, 1.0, 0.5)
    assert all(torch.isfinite(f).all() for f in features)


def test_degenerate_epipolar_line_is_clamped_not_infinite():
    # The epipole of this F is the origin of both images: points there have no epipolar line.
    fundamental = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    points = torch.zeros(1, 2)
    distance = symmetric_epipolar_distance(points, points, fundamental, max_distance=1e4)
    assert distance.tolist() == [1e4]


def test_symmetric_distance_matches_hand_computed_lines():
    generator = torch.Generator().manual_seed(0)
    fundamental = torch.randn(3, 3, generator=generator, dtype=torch.float64)
    points0 = torch.rand(6, 2, generator=generator, dtype=torch.float64) * 2 - 1
    points1 = torch.rand(6, 2, generator=generator, dtype=torch.float64) * 2 - 1
    distance = symmetric_epipolar_distance(points0, points1, fundamental)
    expected = _hand_symmetric_distance(points0, points1, fundamental)
    np.testing.assert_allclose(distance.numpy(), expected, rtol=1e-10)


def test_cross_edge_features_match_hand_computation():
    generator = torch.Generator().manual_seed(4)
    fundamental = torch.randn(3, 3, generator=generator, dtype=torch.float64)
    points0 = torch.rand(4, 2, generator=generator, dtype=torch.float64)
    points1 = torch.rand(3, 2, generator=generator, dtype=torch.float64)
    # 0->1: source in image 0, target in image 1. 1->0: source in image 1, target in image 0.
    edges_0to1 = torch.tensor([[0, 3], [2, 1]])
    edges_1to0 = torch.tensor([[1, 0, 2], [0, 3, 3]])
    eps, t0, t1 = 1e-8, 10.0, 10.25
    features_0to1, features_1to0 = cross_edge_features(
        points0, points1, edges_0to1, edges_1to0, fundamental, 3.5, t1 - t0, eps=eps)
    # The same (image-0 keypoint, image-1 keypoint) pairs, written out by hand.
    pairs = [(0, 2), (3, 1), (0, 1), (3, 0), (3, 2)]
    distance = _hand_symmetric_distance(points0[[p[0] for p in pairs]],
                                        points1[[p[1] for p in pairs]], fundamental)
    log_distance = np.log(distance + eps)
    expected = np.column_stack([log_distance, np.full(5, log_distance.mean()),
                                np.full(5, log_distance.min()), np.full(5, 3.5),
                                # t_source - t_target
                                [t0 - t1, t0 - t1, t1 - t0, t1 - t0, t1 - t0]])
    np.testing.assert_allclose(features_0to1.numpy(), expected[:2], rtol=1e-9)
    np.testing.assert_allclose(features_1to0.numpy(), expected[2:], rtol=1e-9)


def test_fallback_features_without_fundamental_are_constant_and_finite():
    points0, points1 = torch.rand(5, 2), torch.rand(4, 2)
    edges_0to1 = torch.tensor([[0, 1, 4], [3, 3, 0]])
    edges_1to0 = torch.tensor([[2], [1]])
    features_0to1, features_1to0 = cross_edge_features(points0, points1, edges_0to1, edges_1to0,
                                                       None, 0.0, -2.0, fallback_distance=1e2)
    features = torch.cat([features_0to1, features_1to0])
    log_fallback = math.log(1e2 + 1e-8)
    assert fallback_log_distance(1e2, 1e-8) == pytest.approx(log_fallback)
    torch.testing.assert_close(features[:, :3], torch.full((4, 3), log_fallback))
    assert features[:, 3].tolist() == [0.0] * 4
    assert features[:, 4].tolist() == [2.0, 2.0, 2.0, -2.0]


def test_normalize_keypoints_with_and_without_intrinsics():
    keypoints = torch.tensor([[0.0, 0.0], [320.0, 240.0], [100.0, 50.0]], dtype=torch.float64)
    by_size = normalize_keypoints(keypoints, image_size=torch.tensor([320.0, 240.0]))
    expected = (keypoints.numpy() - [160.0, 120.0]) / 320.0
    np.testing.assert_allclose(by_size.numpy(), expected)
    by_k = normalize_keypoints(keypoints, K=torch.from_numpy(K))
    homogeneous = np.column_stack([keypoints.numpy(), np.ones(3)])
    camera = homogeneous @ np.linalg.inv(K).T
    np.testing.assert_allclose(by_k.numpy(), camera[:, :2] / camera[:, 2:], rtol=1e-12)


# ONNX-exportable versions (no SVD / eigh / inverse) against kornia and torch.linalg -----------

def _noisy_scene_with_outliers(seed):
    """Normalised coordinates of a two-view scene with pixel noise, a third outliers and
    similarity-like weights in [0, 1] (some exactly 0), as the lightweight matching gives."""
    pixels0, pixels1, _ = _two_view_scene(60, seed=seed)
    rng = np.random.default_rng(seed)
    pixels1 = pixels1 + torch.from_numpy(rng.normal(0, 0.5, pixels1.shape))
    pixels1[:20] = torch.from_numpy(rng.uniform([0, 0], [320, 240], (20, 2)))
    K_t = torch.from_numpy(K).float()
    points0 = normalize_keypoints(pixels0.float(), K=K_t)
    points1 = normalize_keypoints(pixels1.float(), K=K_t)
    weights = torch.from_numpy(rng.uniform(0, 1, 60)).float()
    weights[rng.choice(60, 10, replace=False)] = 0.0
    return points0, points1, weights


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_exportable_eight_point_equals_kornia_up_to_scale(seed):
    points0, points1, weights = _noisy_scene_with_outliers(seed)
    expected = weighted_fundamental(points0, points1, weights)
    estimate, valid = weighted_fundamental_exportable(points0, points1, weights)
    assert bool(valid) and expected is not None
    assert _same_up_to_scale(estimate.double(), expected.double()) < 1e-5
    # Both are scaled to F[2, 2] = 1 and rank 2, as kornia returns them.
    torch.testing.assert_close(estimate, expected, rtol=1e-4, atol=1e-5)
    assert torch.linalg.svdvals(estimate.double())[2] < 1e-6 * torch.linalg.svdvals(
        estimate.double())[0]
    # The epipolar features only see F through these distances.
    torch.testing.assert_close(symmetric_epipolar_distance_exportable(points0, points1, estimate),
                               symmetric_epipolar_distance(points0, points1, expected),
                               rtol=1e-4, atol=1e-9)


def test_exportable_eight_point_recovers_exact_fundamental():
    pixels0, pixels1, fundamental = _two_view_scene(30)
    estimate, valid = weighted_fundamental_exportable(pixels0, pixels1,
                                                      torch.ones(30, dtype=torch.float64))
    assert bool(valid)
    assert _same_up_to_scale(estimate, fundamental) < 1e-6


def test_exportable_eight_point_flags_exactly_the_rejected_cases():
    pixels0, pixels1, _ = _two_view_scene(12)
    weights = torch.zeros(12, dtype=torch.float64)
    weights[:7] = 0.5
    line = torch.linspace(0, 1, 12, dtype=torch.float64)[:, None]
    collinear1 = torch.cat([line * 90, line * 30 + 5], 1)
    for points1, w in ((pixels1, weights), (collinear1, torch.ones(12, dtype=torch.float64)),
                       (torch.full((12, 2), 7.0, dtype=torch.float64),
                        torch.ones(12, dtype=torch.float64))):
        assert weighted_fundamental(pixels0, points1, w) is None
        estimate, valid = weighted_fundamental_exportable(pixels0, points1, w)
        assert not bool(valid) and torch.isfinite(estimate).all()
    weights[7] = 0.5
    assert bool(weighted_fundamental_exportable(pixels0, pixels1, weights)[1])


@pytest.mark.parametrize("rank", [9, 8, 6])
def test_smallest_eigenvector_equals_eigh(rank):
    generator = torch.Generator().manual_seed(rank)
    factor = torch.randn(40, 9, generator=generator, dtype=torch.float64)
    if rank < 9:  # an exact null space of dimension 9 - rank: any unit vector in it will do
        factor = factor @ torch.randn(9, rank, generator=generator, dtype=torch.float64) @ \
            torch.randn(rank, 9, generator=generator, dtype=torch.float64)
    matrix = factor.T @ factor
    vector = smallest_symmetric_eigenvector(matrix)
    eigenvalues, eigenvectors = torch.linalg.eigh(matrix)
    assert abs(float(vector.norm()) - 1.0) < 1e-12
    # Rayleigh quotient = the smallest eigenvalue (relative to the largest).
    assert float(vector @ matrix @ vector - eigenvalues[0]) < 1e-12 * float(eigenvalues[-1])
    if rank == 9:
        expected = eigenvectors[:, 0]
        assert min(float((vector - expected).norm()), float((vector + expected).norm())) < 1e-9


def test_exportable_distance_clamps_degenerate_lines_like_the_reference():
    fundamental = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    points = torch.tensor([[0.0, 0.0], [1.0, 2.0], [1e3, -2e3]])
    torch.testing.assert_close(
        symmetric_epipolar_distance_exportable(points, points.flip(0), fundamental, 1e4),
        symmetric_epipolar_distance(points, points.flip(0), fundamental, 1e4))
    assert symmetric_epipolar_distance_exportable(points[:1], points[:1], fundamental,
                                                  1e4).tolist() == [1e4]


def test_inverse_3x3_and_exportable_normalisation():
    generator = torch.Generator().manual_seed(0)
    matrix = torch.randn(5, 3, 3, generator=generator, dtype=torch.float64) + 3 * torch.eye(3)
    torch.testing.assert_close(inverse_3x3(matrix), torch.linalg.inv(matrix))
    keypoints = torch.rand(50, 2, generator=generator) * torch.tensor([640.0, 480.0])
    K_t = torch.from_numpy(K).float()
    torch.testing.assert_close(normalize_keypoints_exportable(keypoints, K_t),
                               normalize_keypoints(keypoints, K=K_t), rtol=0, atol=1e-6)
    # The image-size normalisation is the one of K = [[s, 0, W/2], [0, s, H/2], [0, 0, 1]].
    size = torch.tensor([640.0, 480.0])
    K_size = intrinsics_from_image_size(size)
    assert K_size.tolist() == [[640.0, 0.0, 320.0], [0.0, 640.0, 240.0], [0.0, 0.0, 1.0]]
    torch.testing.assert_close(normalize_keypoints_exportable(keypoints, K_size.float()),
                               normalize_keypoints(keypoints, size), rtol=0, atol=1e-6)
