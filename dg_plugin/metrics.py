"""Matching metrics for dynamic scenes: pose AUC, precision, matching score, moving-object ratios.

The functions work in three steps so that a callback can gather plain numbers across processes:

1. :func:`pair_statistics` turns one pair's keypoints, predicted matches and ground-truth geometry
   into a dict of python numbers (pose error, match and keypoint counts, moving-object counts).
2. :func:`batch_statistics` does so for every pair of a batch laid out as in
   :mod:`dg_plugin.batching`.
3. :func:`aggregate` pools a list of such dicts over a split into the reported numbers.

Pairs related by a homography (a batch with ``H_0to1 (B, 3, 3)``, no ``K`` / ``T_0to1``) go
through :func:`homography_pair_statistics` instead: the homography estimated from the matches is
scored by its mean corner error (SuperGlue / LightGlue's HPatches protocol) and a match is
correct when its transfer error under the true homography is below
:data:`HOMOGRAPHY_CORRECT_PX`. Their AUCs are reported as ``h_auc@1/3/5`` (pixels), and the pose
AUCs only over the pairs that have a pose.

Conventions:
    - Keypoints are pixel coordinates (x, y); ``K`` maps camera coordinates to pixels.
    - ``T_0to1`` maps camera-0 to camera-1 coordinates: ``X_cam1 = R @ X_cam0 + t``.
    - Angles are in degrees. A pose that cannot be estimated has an infinite error and counts as a
      failure in the AUC.
    - A predicted match is *correct* when its squared symmetric epipolar distance under the
      ground-truth essential matrix ``E = [t]x R``, in normalized image coordinates, is below
      :data:`EPIPOLAR_THRESHOLD`. For a pair without translation (``||t|| < ROTATION_ONLY_EPS``) the
      epipolar constraint is void (``E = 0``), so the squared symmetric transfer error under the
      rotation homography ``x1 ~ R x0`` is compared with the same threshold instead.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import cv2
import numpy as np
import torch
from kornia.geometry.epipolar import symmetrical_epipolar_distance
from kornia.geometry.homography import symmetric_transfer_error
from torch import Tensor

from dg_plugin.batching import pair_slices
from dg_plugin.homography import image_corners, warp_points

EPIPOLAR_THRESHOLD = 5e-4
"""Squared symmetric epipolar distance (normalized coordinates) below which a match is correct."""

ROTATION_ONLY_EPS = 1e-8
"""A ground-truth translation shorter than this makes the pair rotation-only."""

MIN_MATCHES_FOR_POSE = 5
"""The five-point solver needs at least this many matches."""

AUC_THRESHOLDS = (5.0, 10.0, 20.0)
"""Pose-error thresholds (degrees) of the reported AUCs."""

HOMOGRAPHY_AUC_THRESHOLDS = (1.0, 3.0, 5.0)
"""Corner-error thresholds (pixels) of the reported homography AUCs."""

HOMOGRAPHY_CORRECT_PX = 3.0
"""Transfer error (pixels, under the true homography) below which a match is correct."""

MIN_MATCHES_FOR_HOMOGRAPHY = 4
"""A homography needs at least this many matches."""


# ----------------------------------------------------------------------------------------------
# Geometry helpers
# ----------------------------------------------------------------------------------------------


def normalize_keypoints(keypoints: Tensor, K: Tensor) -> Tensor:
    """Pixel coordinates ``(N, 2)`` -> normalized coordinates ``K^-1 [x, y, 1]``, ``(N, 2)``."""
    keypoints = keypoints.to(torch.float64)
    K = K.to(torch.float64)
    principal_point = K[:2, 2]
    focal = torch.stack([K[0, 0], K[1, 1]])
    # K^-1 by back-substitution rather than kornia's normalize_points_with_intrinsics, which
    # ignores the skew entry K[0, 1].
    y = (keypoints[:, 1] - principal_point[1]) / focal[1]
    x = (keypoints[:, 0] - principal_point[0] - K[0, 1] * y) / focal[0]
    return torch.stack([x, y], dim=-1)


def skew_symmetric(v: Tensor) -> Tensor:
    """``(3,)`` -> the ``(3, 3)`` matrix ``[v]x`` with ``[v]x @ w = v x w``."""
    zero = v.new_zeros(())
    return torch.stack(
        [
            torch.stack([zero, -v[2], v[1]]),
            torch.stack([v[2], zero, -v[0]]),
            torch.stack([-v[1], v[0], zero]),
        ]
    )


def is_rotation_only(T_0to1: Tensor) -> bool:
    """True when the relative pose ``(4, 4)`` has (almost) no translation."""
    return float(torch.linalg.norm(T_0to1[:3, 3].to(torch.float64))) < ROTATION_ONLY_EPS


def match_errors(
    kpts0: Tensor, kpts1: Tensor, K0: Tensor, K1: Tensor, T_0to1: Tensor
) -> Tensor:
    """Squared two-image error of each correspondence under the ground truth (normalized coords).

    The squared symmetric epipolar distance under ``E = [t]x R``; for a rotation-only pair the
    squared symmetric transfer error under ``x1 ~ R x0`` (see the module docstring).

    Args:
        kpts0: ``(M, 2)`` matched keypoints in image 0, pixels (x, y).
        kpts1: ``(M, 2)`` their partners in image 1, pixels (x, y).
        K0: ``(3, 3)`` intrinsics of image 0.
        K1: ``(3, 3)`` intrinsics of image 1.
        T_0to1: ``(4, 4)`` relative pose, ``X_cam1 = R X_cam0 + t``.

    Returns:
        ``(M,)`` float64 errors; compare with :data:`EPIPOLAR_THRESHOLD`.
    """
    if kpts0.shape[0] == 0:
        return torch.zeros(0, dtype=torch.float64)
    points0 = normalize_keypoints(kpts0, K0)[None]
    points1 = normalize_keypoints(kpts1, K1)[None]
    T_0to1 = T_0to1.to(torch.float64)
    R, t = T_0to1[:3, :3], T_0to1[:3, 3]
    if is_rotation_only(T_0to1):
        return symmetric_transfer_error(points0, points1, R[None], squared=True)[0]
    E = skew_symmetric(t) @ R
    # kornia's argument order: first-image points, second-image points, F with x1^T F x0 = 0.
    return symmetrical_epipolar_distance(points0, points1, E[None], squared=True)[0]


def rotation_error_deg(R_gt: np.ndarray, R_est: np.ndarray) -> float:
    """Angle in degrees of ``R_gt^T R_est``, the rotation from the ground truth to the estimate."""
    cos = (np.trace(np.asarray(R_gt).T @ np.asarray(R_est)) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(cos, -1.0, 1.0))))


def translation_error_deg(t_gt: np.ndarray, t_est: np.ndarray) -> float:
    """Angle in degrees between two translation directions, ``min(theta, 180 - theta)``.

    The essential matrix fixes the translation only up to sign, so opposite directions score 0.
    """
    t_gt = np.asarray(t_gt, dtype=np.float64).ravel()
    t_est = np.asarray(t_est, dtype=np.float64).ravel()
    norms = np.linalg.norm(t_gt) * np.linalg.norm(t_est)
    if norms == 0.0:
        return math.inf
    cos = float(np.clip(t_gt @ t_est / norms, -1.0, 1.0))
    theta = math.degrees(math.acos(cos))
    return min(theta, 180.0 - theta)


def estimate_relative_pose(
    kpts0: Tensor, kpts1: Tensor, K0: Tensor, K1: Tensor, ransac_px: float = 1.0
) -> tuple[np.ndarray, np.ndarray, int] | None:
    """Relative pose from matched keypoints with OpenCV's five-point RANSAC.

    ``cv2.findEssentialMat`` runs on normalized coordinates with an identity camera matrix, so the
    pixel threshold is divided by the mean focal length of both cameras. When it returns several
    stacked candidates, each goes through ``cv2.recoverPose`` and the one whose pose puts the most
    RANSAC inliers in front of both cameras wins (the first on ties).

    Args:
        kpts0: ``(M, 2)`` matched keypoints in image 0, pixels (x, y).
        kpts1: ``(M, 2)`` their partners in image 1.
        K0: ``(3, 3)`` intrinsics of image 0.
        K1: ``(3, 3)`` intrinsics of image 1.
        ransac_px: RANSAC inlier threshold in pixels.

    Returns:
        ``(R (3, 3), t (3,) unit, num_inliers)``, or None with fewer than
        :data:`MIN_MATCHES_FOR_POSE` matches or when OpenCV finds no model.
    """
    if kpts0.shape[0] < MIN_MATCHES_FOR_POSE:
        return None
    points0 = normalize_keypoints(kpts0, K0).numpy()
    points1 = normalize_keypoints(kpts1, K1).numpy()
    focal = torch.stack([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]).to(torch.float64).mean()
    threshold = ransac_px / float(focal)
    identity = np.eye(3)
    try:
        E, inlier_mask = cv2.findEssentialMat(
            points0, points1, identity, method=cv2.RANSAC, prob=0.99999, threshold=threshold
        )
    except cv2.error:
        return None
    if E is None or E.shape[0] < 3 or inlier_mask is None:
        return None
    best: tuple[np.ndarray, np.ndarray, int] | None = None
    for candidate in np.split(E, E.shape[0] // 3, axis=0):
        try:
            num_inliers, R, t, _ = cv2.recoverPose(
                candidate, points0, points1, identity, mask=inlier_mask.copy()
            )
        except cv2.error:
            continue
        if best is None or num_inliers > best[2]:
            best = (R, t.ravel(), int(num_inliers))
    return best


# ----------------------------------------------------------------------------------------------
# Per-pair and per-batch statistics
# ----------------------------------------------------------------------------------------------


def _check_shape(name: str, value: Tensor, shape: tuple[int | None, ...]) -> None:
    if value.dim() != len(shape) or any(
        want is not None and have != want for have, want in zip(value.shape, shape)
    ):
        readable = tuple("*" if s is None else s for s in shape)
        raise ValueError(f"{name} has shape {tuple(value.shape)} but {readable} is expected")


def pair_statistics(
    kpts0: Tensor,
    kpts1: Tensor,
    matches0: Tensor,
    K0: Tensor,
    K1: Tensor,
    T_0to1: Tensor,
    moving0: Tensor | None = None,
    moving1: Tensor | None = None,
    ransac_px: float = 1.0,
) -> dict[str, Any]:
    """Statistics of one pair's predicted matches, as plain python numbers.

    Args:
        kpts0: ``(N, 2)`` keypoints of image 0, pixels (x, y).
        kpts1: ``(M, 2)`` keypoints of image 1.
        matches0: ``(N,)`` index into ``kpts1`` for each keypoint of image 0, -1 = unmatched.
        K0: ``(3, 3)`` intrinsics of image 0.
        K1: ``(3, 3)`` intrinsics of image 1.
        T_0to1: ``(4, 4)`` ground-truth relative pose, ``X_cam1 = R X_cam0 + t``.
        moving0: ``(N,)`` bool, keypoint on a moving object; None = nothing moves.
        moving1: ``(M,)`` bool, the same for image 1.
        ransac_px: RANSAC threshold in pixels for the pose estimate.

    Returns:
        A dict with ``pose_error``, ``rotation_error``, ``translation_error`` (degrees; inf when the
        pose cannot be estimated; ``translation_error`` is NaN for a rotation-only pair, whose
        ``pose_error`` is its rotation error), ``rotation_only``, ``num_keypoints0``,
        ``num_keypoints1``, ``num_matches``, ``num_correct``, ``num_moving_matches`` (matches with
        an endpoint on a moving object), ``num_moving0/1`` and ``num_matched_moving0/1``
        (moving keypoints, and those that are matched).
    """
    kpts0 = torch.as_tensor(kpts0).detach().cpu()
    kpts1 = torch.as_tensor(kpts1).detach().cpu()
    matches0 = torch.as_tensor(matches0).detach().cpu().long()
    K0 = torch.as_tensor(K0).detach().cpu().to(torch.float64)
    K1 = torch.as_tensor(K1).detach().cpu().to(torch.float64)
    T_0to1 = torch.as_tensor(T_0to1).detach().cpu().to(torch.float64)
    _check_shape("kpts0", kpts0, (None, 2))
    _check_shape("kpts1", kpts1, (None, 2))
    _check_shape("matches0", matches0, (kpts0.shape[0],))
    _check_shape("K0", K0, (3, 3))
    _check_shape("K1", K1, (3, 3))
    _check_shape("T_0to1", T_0to1, (4, 4))
    num_keypoints0, num_keypoints1 = kpts0.shape[0], kpts1.shape[0]
    moving0 = _moving_flags(moving0, num_keypoints0)
    moving1 = _moving_flags(moving1, num_keypoints1)
    _check_shape("moving0", moving0, (num_keypoints0,))
    _check_shape("moving1", moving1, (num_keypoints1,))
    index0, index1 = _matched_indices(matches0, num_keypoints1)
    matched_kpts0, matched_kpts1 = kpts0[index0], kpts1[index1]
    num_correct = int((match_errors(matched_kpts0, matched_kpts1, K0, K1, T_0to1)
                       < EPIPOLAR_THRESHOLD).sum())

    rotation_only = is_rotation_only(T_0to1)
    estimate = estimate_relative_pose(matched_kpts0, matched_kpts1, K0, K1, ransac_px)
    if estimate is None:
        rotation_error = translation_error = math.inf
    else:
        R_est, t_est, _ = estimate
        rotation_error = rotation_error_deg(T_0to1[:3, :3].numpy(), R_est)
        translation_error = translation_error_deg(T_0to1[:3, 3].numpy(), t_est)
    if rotation_only:
        translation_error = math.nan
        pose_error = rotation_error
    else:
        pose_error = max(rotation_error, translation_error)

    return {
        "pose_error": float(pose_error),
        "rotation_error": float(rotation_error),
        "translation_error": float(translation_error),
        "rotation_only": bool(rotation_only),
        **_match_counts(index0, index1, num_correct, moving0, moving1),
    }


def _match_counts(index0: Tensor, index1: Tensor, num_correct: int, moving0: Tensor,
                  moving1: Tensor) -> dict[str, int]:
    """Keypoint, match and moving-object counts of one pair (see :func:`pair_statistics`)."""
    matched_moving1 = torch.zeros(moving1.shape[0], dtype=torch.bool)
    matched_moving1[index1] = True
    matched_moving1 &= moving1
    return {
        "num_keypoints0": int(moving0.shape[0]),
        "num_keypoints1": int(moving1.shape[0]),
        "num_matches": int(index0.numel()),
        "num_correct": int(num_correct),
        "num_moving_matches": int((moving0[index0] | moving1[index1]).sum()),
        "num_moving0": int(moving0.sum()),
        "num_moving1": int(moving1.sum()),
        "num_matched_moving0": int(moving0[index0].sum()),
        "num_matched_moving1": int(matched_moving1.sum()),
    }


def _moving_flags(moving: Tensor | None, count: int) -> Tensor:
    if moving is None:
        return torch.zeros(count, dtype=torch.bool)
    return torch.as_tensor(moving).detach().cpu().bool()


def _matched_indices(matches0: Tensor, num_keypoints1: int) -> tuple[Tensor, Tensor]:
    if matches0.numel() and (matches0.min() < -1 or matches0.max() >= num_keypoints1):
        raise ValueError(
            f"matches0 holds values outside [-1, {num_keypoints1}) for a pair with "
            f"{num_keypoints1} keypoints in image 1"
        )
    index0 = torch.nonzero(matches0 >= 0).flatten()
    return index0, matches0[index0]


# ----------------------------------------------------------------------------------------------
# Homography pairs
# ----------------------------------------------------------------------------------------------


def homography_corner_error(H_est: np.ndarray, H_gt: np.ndarray,
                            image_size: Sequence[float]) -> float:
    """Mean distance in pixels between the four corners of image 0 moved by ``H_est`` and by
    ``H_gt`` (both ``(3, 3)``, image 0 -> image 1).

    The corners are (0, 0), (W, 0), (W, H), (0, H) of ``image_size`` (W, H), as in glue-factory's
    HPatches evaluation (SuperGlue's uses W - 1, H - 1: a sub-pixel difference).
    """
    corners = image_corners(image_size)
    distances = np.linalg.norm(warp_points(H_est, corners)[0] - warp_points(H_gt, corners)[0],
                               axis=1)
    return float(distances.mean())


def estimate_homography(kpts0: Tensor, kpts1: Tensor, ransac_px: float = 3.0
                        ) -> np.ndarray | None:
    """``H (3, 3)`` with ``x1 ~ H x0`` from matched keypoints by ``cv2.findHomography`` (RANSAC).

    Args:
        kpts0: ``(M, 2)`` matched keypoints in image 0, pixels (x, y).
        kpts1: ``(M, 2)`` their partners in image 1.
        ransac_px: RANSAC reprojection threshold in pixels.

    Returns:
        The homography, or None with fewer than :data:`MIN_MATCHES_FOR_HOMOGRAPHY` matches or
        when OpenCV finds none.
    """
    if kpts0.shape[0] < MIN_MATCHES_FOR_HOMOGRAPHY:
        return None
    points0 = torch.as_tensor(kpts0).to(torch.float64).numpy()
    points1 = torch.as_tensor(kpts1).to(torch.float64).numpy()
    try:
        H, _ = cv2.findHomography(points0, points1, cv2.RANSAC, ransacReprojThreshold=ransac_px,
                                  maxIters=10000, confidence=0.9999)
    except cv2.error:
        return None
    if H is None or H.shape != (3, 3) or not np.isfinite(H).all():
        return None
    return H


def homography_pair_statistics(
    kpts0: Tensor,
    kpts1: Tensor,
    matches0: Tensor,
    H_0to1: Tensor,
    image_size0: Sequence[float] | Tensor,
    moving0: Tensor | None = None,
    moving1: Tensor | None = None,
    ransac_px: float = 3.0,
) -> dict[str, Any]:
    """Statistics of one homography pair's predicted matches, as plain python numbers.

    Args:
        kpts0: ``(N, 2)`` keypoints of image 0, pixels (x, y).
        kpts1: ``(M, 2)`` keypoints of image 1.
        matches0: ``(N,)`` index into ``kpts1`` for each keypoint of image 0, -1 = unmatched.
        H_0to1: ``(3, 3)`` ground-truth homography, ``x1 ~ H_0to1 x0``.
        image_size0: (W, H) of image 0, whose corners score the estimate.
        moving0, moving1: ``(N,)`` / ``(M,)`` bool; None = nothing moves.
        ransac_px: RANSAC reprojection threshold of :func:`estimate_homography`, pixels.

    Returns:
        ``homography_error`` (:func:`homography_corner_error` in pixels; inf when no homography
        can be estimated) and the counts of :func:`pair_statistics` (``num_keypoints0``, ...,
        ``num_correct``: matches within :data:`HOMOGRAPHY_CORRECT_PX` of the true transfer).
    """
    kpts0 = torch.as_tensor(kpts0).detach().cpu()
    kpts1 = torch.as_tensor(kpts1).detach().cpu()
    matches0 = torch.as_tensor(matches0).detach().cpu().long()
    H_0to1 = torch.as_tensor(H_0to1).detach().cpu().to(torch.float64)
    _check_shape("kpts0", kpts0, (None, 2))
    _check_shape("kpts1", kpts1, (None, 2))
    _check_shape("matches0", matches0, (kpts0.shape[0],))
    _check_shape("H_0to1", H_0to1, (3, 3))
    moving0 = _moving_flags(moving0, kpts0.shape[0])
    moving1 = _moving_flags(moving1, kpts1.shape[0])
    _check_shape("moving0", moving0, (kpts0.shape[0],))
    _check_shape("moving1", moving1, (kpts1.shape[0],))
    index0, index1 = _matched_indices(matches0, kpts1.shape[0])
    matched_kpts0, matched_kpts1 = kpts0[index0], kpts1[index1]
    H_gt = H_0to1.numpy()
    transfer = np.linalg.norm(warp_points(H_gt, matched_kpts0.numpy())[0]
                              - matched_kpts1.to(torch.float64).numpy(), axis=1)
    num_correct = int((transfer < HOMOGRAPHY_CORRECT_PX).sum())
    H_est = estimate_homography(matched_kpts0, matched_kpts1, ransac_px)
    size = torch.as_tensor(image_size0).tolist()
    error = math.inf if H_est is None else homography_corner_error(H_est, H_gt, size)
    return {"homography_error": float(error),
            **_match_counts(index0, index1, num_correct, moving0, moving1)}


def batch_statistics(
    pred: dict[str, Any], batch: dict[str, Any], ransac_px: float = 1.0,
    homography_ransac_px: float = 3.0,
) -> list[dict[str, Any]]:
    """:func:`pair_statistics` for every pair of a batch, or :func:`homography_pair_statistics`
    when the batch carries ``H_0to1``.

    Args:
        pred: matcher output with ``matches0 (N_total,)``, indices local to each pair.
        batch: a batch from :func:`dg_plugin.batching.collate_pairs` with ``keypoints0/1``,
            ``ptr0/1``, ``K0/K1 (B, 3, 3)``, ``T_0to1 (B, 4, 4)`` (or ``H_0to1 (B, 3, 3)`` and
            ``image_size0 (B, 2)``) and optionally ``moving0/1``.
        ransac_px: RANSAC threshold in pixels of the relative pose.
        homography_ransac_px: RANSAC reprojection threshold in pixels of the homography.

    Returns:
        One statistics dict per pair, in batch order.
    """
    if "H_0to1" in batch:
        return _homography_batch_statistics(pred, batch, homography_ransac_px)
    for key in ("keypoints0", "keypoints1", "ptr0", "ptr1", "K0", "K1", "T_0to1"):
        if key not in batch:
            raise ValueError(f"batch has no '{key}', which the matching metrics need")
    if "matches0" not in pred:
        raise ValueError("pred has no 'matches0', which the matching metrics need")
    matches0 = pred["matches0"]
    if matches0.dim() != 1 or matches0.shape[0] != batch["keypoints0"].shape[0]:
        raise ValueError(
            f"pred['matches0'] has shape {tuple(matches0.shape)} but the batch has "
            f"{batch['keypoints0'].shape[0]} keypoints in image 0"
        )
    slices0, slices1 = pair_slices(batch["ptr0"]), pair_slices(batch["ptr1"])
    moving0, moving1 = batch.get("moving0"), batch.get("moving1")
    stats = []
    for b, (s0, s1) in enumerate(zip(slices0, slices1)):
        stats.append(
            pair_statistics(
                batch["keypoints0"][s0],
                batch["keypoints1"][s1],
                matches0[s0],
                batch["K0"][b],
                batch["K1"][b],
                batch["T_0to1"][b],
                None if moving0 is None else moving0[s0],
                None if moving1 is None else moving1[s1],
                ransac_px=ransac_px,
            )
        )
    return stats


def _homography_batch_statistics(pred: dict[str, Any], batch: dict[str, Any],
                                 ransac_px: float) -> list[dict[str, Any]]:
    for key in ("keypoints0", "keypoints1", "ptr0", "ptr1", "H_0to1", "image_size0"):
        if key not in batch:
            raise ValueError(f"batch has no '{key}', which the homography metrics need")
    if "matches0" not in pred:
        raise ValueError("pred has no 'matches0', which the matching metrics need")
    matches0 = pred["matches0"]
    if matches0.dim() != 1 or matches0.shape[0] != batch["keypoints0"].shape[0]:
        raise ValueError(
            f"pred['matches0'] has shape {tuple(matches0.shape)} but the batch has "
            f"{batch['keypoints0'].shape[0]} keypoints in image 0"
        )
    moving0, moving1 = batch.get("moving0"), batch.get("moving1")
    return [
        homography_pair_statistics(
            batch["keypoints0"][s0], batch["keypoints1"][s1], matches0[s0], batch["H_0to1"][b],
            batch["image_size0"][b], None if moving0 is None else moving0[s0],
            None if moving1 is None else moving1[s1], ransac_px=ransac_px)
        for b, (s0, s1) in enumerate(zip(pair_slices(batch["ptr0"]), pair_slices(batch["ptr1"])))
    ]


# ----------------------------------------------------------------------------------------------
# Aggregation over a split
# ----------------------------------------------------------------------------------------------


def pose_auc(errors: Sequence[float], thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """Area under the recall-vs-error curve up to each threshold, divided by the threshold.

    The errors are sorted, the i-th (0-based) gets recall ``(i + 1) / n``, the curve starts at
    ``(0, 0)``, is cut at the threshold (carrying the last recall below it) and integrated with the
    trapezoid rule. Infinite errors never count as recalled. No errors gives 0.0.

    Args:
        errors: pose errors in degrees, one per pair (inf = failure).
        thresholds: thresholds in degrees.

    Returns:
        One AUC in [0, 1] per threshold.
    """
    n = len(errors)
    if n == 0:
        return [0.0 for _ in thresholds]
    sorted_errors = np.concatenate([[0.0], np.sort(np.asarray(errors, dtype=np.float64))])
    recall = np.concatenate([[0.0], np.arange(1, n + 1, dtype=np.float64) / n])
    aucs = []
    for threshold in thresholds:
        end = int(np.searchsorted(sorted_errors, threshold))
        x = np.concatenate([sorted_errors[:end], [threshold]])
        y = np.concatenate([recall[:end], [recall[end - 1]]])
        aucs.append(float(np.trapezoid(y, x) / threshold))
    return aucs


def aggregate(stats: Sequence[dict[str, Any]]) -> dict[str, float]:
    """Pool per-pair statistics of a split into the reported metrics.

    - ``auc@5/10/20``: :func:`pose_auc` of the pose errors, in [0, 1].
    - ``precision``: mean over pairs with at least one match of correct / predicted matches;
      0.0 when no pair has a match. ``num_pairs_without_matches`` counts the pairs left out.
    - ``matching_score``: mean over pairs with keypoints in image 0 of correct matches / keypoints
      of image 0; 0.0 when there is none. ``num_pairs_without_keypoints0`` counts those left out.
    - ``m_mov``: matches with an endpoint on a moving object / all matches, pooled; 0.0 without
      matches.
    - ``k_mov``: matched moving keypoints / moving keypoints, both images pooled; 0.0 without
      moving keypoints. The raw counts come as ``num_moving_keypoints`` and
      ``num_matched_moving_keypoints``.

    - ``h_auc@1/3/5``: :func:`pose_auc` of the corner errors (pixels) of the pairs with a
      ``homography_error`` (:func:`homography_pair_statistics`); present only when there are
      such pairs. ``auc@5/10/20`` are then computed over the pairs with a ``pose_error`` only,
      and left out when there is none (a homography split has no pose AUC, rather than 0).

    Returns:
        The metrics above plus ``num_pairs``, ``num_matches``, ``num_correct`` and
        ``num_moving_matches``, all as python floats.
    """
    pose_errors = [s["pose_error"] for s in stats if "pose_error" in s]
    homography_errors = [s["homography_error"] for s in stats if "homography_error" in s]
    aucs: dict[str, float] = {}
    if pose_errors or not homography_errors:
        aucs.update({f"auc@{t:g}": auc
                     for t, auc in zip(AUC_THRESHOLDS, pose_auc(pose_errors, AUC_THRESHOLDS))})
    if homography_errors:
        aucs.update({f"h_auc@{t:g}": auc for t, auc in zip(
            HOMOGRAPHY_AUC_THRESHOLDS, pose_auc(homography_errors, HOMOGRAPHY_AUC_THRESHOLDS))})

    precisions = [s["num_correct"] / s["num_matches"] for s in stats if s["num_matches"] > 0]
    scores = [s["num_correct"] / s["num_keypoints0"] for s in stats if s["num_keypoints0"] > 0]
    num_matches = sum(s["num_matches"] for s in stats)
    num_moving_matches = sum(s["num_moving_matches"] for s in stats)
    num_moving = sum(s["num_moving0"] + s["num_moving1"] for s in stats)
    num_matched_moving = sum(s["num_matched_moving0"] + s["num_matched_moving1"] for s in stats)
    return {
        **aucs,
        "precision": float(np.mean(precisions)) if precisions else 0.0,
        "matching_score": float(np.mean(scores)) if scores else 0.0,
        "m_mov": num_moving_matches / num_matches if num_matches else 0.0,
        "k_mov": num_matched_moving / num_moving if num_moving else 0.0,
        "num_pairs": float(len(stats)),
        "num_matches": float(num_matches),
        "num_correct": float(sum(s["num_correct"] for s in stats)),
        "num_moving_matches": float(num_moving_matches),
        "num_moving_keypoints": float(num_moving),
        "num_matched_moving_keypoints": float(num_matched_moving),
        "num_pairs_without_matches": float(len(stats) - len(precisions)),
        "num_pairs_without_keypoints0": float(len(stats) - len(scores)),
    }


TABLE_COLUMNS = (
    ("AUC@5", "auc@5", "percent"),
    ("AUC@10", "auc@10", "percent"),
    ("AUC@20", "auc@20", "percent"),
    ("P", "precision", "percent"),
    ("MS", "matching_score", "percent"),
    ("M_mov", "m_mov", "percent"),
    ("K_mov", "k_mov", "percent"),
    ("pairs", "num_pairs", "count"),
    ("matches", "num_matches", "count"),
    ("ms/pair", "ms_per_pair", "time"),
)
"""(header, metric key, format) of the reported table, in the order of the paper's Table 1."""

HOMOGRAPHY_TABLE_COLUMNS = (
    ("H-AUC@1", "h_auc@1", "percent"),
    ("H-AUC@3", "h_auc@3", "percent"),
    ("H-AUC@5", "h_auc@5", "percent"),
) + TABLE_COLUMNS[3:]
"""The table of a homography split: corner-error AUCs in place of the pose AUCs."""


def format_cell(value: float | None, kind: str) -> str:
    """One table cell: ratios in % with 2 decimals, counts as integers, times with 1 decimal."""
    if value is None:
        return "-"
    if kind == "percent":
        return f"{100.0 * float(value):.2f}"
    if kind == "count":
        return f"{int(value)}"
    return f"{float(value):.1f}"


def format_table(metrics: dict[str, float], title: str) -> str:
    """Render aggregated metrics as a one-row markdown table (cells by :func:`format_cell`).

    Keys may carry a stage prefix (``test/auc@5``); a missing key shows as ``-``. Metrics with
    homography AUCs and no pose AUCs get :data:`HOMOGRAPHY_TABLE_COLUMNS`.
    """
    plain = {key.rsplit("/", 1)[-1]: value for key, value in metrics.items()}
    columns = HOMOGRAPHY_TABLE_COLUMNS if "h_auc@1" in plain and "auc@5" not in plain \
        else TABLE_COLUMNS
    header = [label for label, _, _ in columns]
    cells = [format_cell(plain.get(key), kind) for _, key, kind in columns]
    widths = [max(len(h), len(c)) for h, c in zip(header, cells)]
    lines = [
        f"{title}",
        "| " + " | ".join(h.rjust(w) for h, w in zip(header, widths)) + " |",
        "|" + "|".join("-" * (w + 1) + ":" for w in widths) + "|",
        "| " + " | ".join(c.rjust(w) for c, w in zip(cells, widths)) + " |",
    ]
    return "\n".join(lines)
