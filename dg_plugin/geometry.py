"""Two-view geometry for DynamicGlue's cross-edge features: weighted 8-point and epipolar distances.

Conventions:

- Pixel coordinates are (x, y), image sizes (W, H).
- Keypoints are first mapped to *normalised coordinates* (:func:`normalize_keypoints`): with
  intrinsics, normalised camera coordinates ``K^-1 (x, y, 1)``; without, pixels centred on the
  image and divided by its longer side, ``((x - W/2) / max(W, H), (y - H/2) / max(W, H))``.
  Distances in this module are in these units.
- ``F`` maps image 0 to image 1: ``x1^T F x0 = 0`` (kornia's ``find_fundamental(points0,
  points1)`` order). Epipolar lines of image-0 points in image 1 are ``F x0``, those of image-1
  points in image 0 are ``F^T x1``.

The 8-point fit and the distances run in float64 (a 9x9 normal matrix in float32 loses the null
vector for well-conditioned data already) and are cast back to the input dtype.
"""

from __future__ import annotations

import math

import torch
from kornia.geometry.epipolar import find_fundamental, symmetrical_epipolar_distance
from torch import Tensor

MIN_MATCHES = 8
# Smallest / largest eigenvalue of a point set's weighted covariance below which the points are
# taken as collinear (or coincident), where the 8-point system has no unique solution.
COLLINEAR_RATIO = 1e-8


def normalize_keypoints(keypoints: Tensor, image_size: Tensor | None = None,
                        K: Tensor | None = None) -> Tensor:
    """Map pixels of one image to the normalised coordinates described in the module docstring.

    Args:
        keypoints: ``(N, 2)`` pixels (x, y).
        image_size: ``(2,)`` (W, H), used when ``K`` is None.
        K: ``(3, 3)`` pinhole intrinsics, or None.

    Returns:
        ``(N, 2)`` normalised coordinates.
    """
    if K is not None:
        K = K.to(torch.float64)
        homogeneous = torch.cat([keypoints.to(torch.float64),
                                 keypoints.new_ones(keypoints.shape[0], 1, dtype=torch.float64)], 1)
        camera = torch.linalg.solve(K, homogeneous.T).T
        return (camera[:, :2] / camera[:, 2:]).to(keypoints.dtype)
    if image_size is None:
        raise ValueError("normalize_keypoints needs image_size (W, H) when K is not given")
    size = image_size.to(keypoints)
    return (keypoints - size / 2) / size.max()


def _collinear(points: Tensor, weights: Tensor) -> bool:
    """Whether weighted points ``(K, 2)`` lie (numerically) on one line or at one point."""
    weights = weights.clamp_min(0)
    mean = (weights[:, None] * points).sum(0) / weights.sum()
    centred = points - mean
    covariance = (weights[:, None] * centred).T @ centred / weights.sum()
    eigenvalues = torch.linalg.eigvalsh(covariance)
    return bool(eigenvalues[0] <= COLLINEAR_RATIO * eigenvalues[1].clamp_min(1e-300))


def weighted_fundamental(points0: Tensor, points1: Tensor, weights: Tensor,
                         min_matches: int = MIN_MATCHES) -> Tensor | None:
    """Weighted 8-point fundamental matrix of one pair, or None where it cannot be estimated.

    Args:
        points0: ``(K, 2)`` matched points of image 0 (normalised coordinates).
        points1: ``(K, 2)`` their matches in image 1.
        weights: ``(K,)`` nonnegative weight of each correspondence's equation.
        min_matches: matches with a positive weight needed for a fit (8 for the 8-point).

    Returns:
        ``F (3, 3)`` with ``x1^T F x0 = 0`` in the input dtype, or None when fewer than
        ``min_matches`` matches have a positive weight, the weighted points of either image are
        collinear or coincident (no unique solution), or the fit is not finite or zero.
    """
    if int((weights > 0).sum()) < min_matches:
        return None
    dtype = points0.dtype
    points0, points1 = points0.to(torch.float64), points1.to(torch.float64)
    weights64 = weights.to(torch.float64)
    if _collinear(points0, weights64) or _collinear(points1, weights64):
        return None
    fundamental = find_fundamental(points0[None], points1[None], weights64[None])[0]
    if not torch.isfinite(fundamental).all() or fundamental.abs().max() == 0:
        return None
    return fundamental.to(dtype)


def symmetric_epipolar_distance(points0: Tensor, points1: Tensor, fundamental: Tensor,
                                max_distance: float = 1e4) -> Tensor:
    """``d(x1, F x0)^2 + d(x0, F^T x1)^2`` per correspondence, made finite.

    kornia's :func:`symmetrical_epipolar_distance` gives ``inf`` or NaN for a point whose
    epipolar line is degenerate (``a = b = 0``); those and any value above ``max_distance``
    become ``max_distance``.

    Args:
        points0: ``(E, 2)`` points of image 0; ``points1`` ``(E, 2)`` of image 1.
        fundamental: ``(3, 3)``, ``x1^T F x0 = 0``.
        max_distance: upper bound of the squared distance (normalised units).

    Returns:
        ``(E,)`` squared distances in ``[0, max_distance]``.
    """
    distance = symmetrical_epipolar_distance(points0.to(torch.float64), points1.to(torch.float64),
                                             fundamental.to(torch.float64), squared=True)
    distance = torch.nan_to_num(distance, nan=max_distance, posinf=max_distance)
    return distance.clamp(0.0, max_distance).to(points0.dtype)


def cross_edge_features(points0: Tensor, points1: Tensor, edges_0to1: Tensor, edges_1to0: Tensor,
                        fundamental: Tensor | None, weight_sum: Tensor | float,
                        time_difference: Tensor | float, eps: float = 1e-8,
                        fallback_distance: float = 1e2,
                        max_distance: float = 1e4) -> tuple[Tensor, Tensor]:
    """The five features of one pair's cross edges.

    Each edge with source ``j`` (one image) and target ``i`` (the other) gets
    ``[log(d_ij + eps), mean_e log(d_e + eps), min_e log(d_e + eps), weight_sum, t_j - t_i]``
    with ``d`` the :func:`symmetric_epipolar_distance` of the edge's two keypoints under ``F``
    (the image-0 keypoint is always passed as ``x0``, so the direction of the edge does not
    change ``d``) and the mean and min taken over all cross edges of the pair, both directions.

    Fallback: without ``F`` (fewer than 8 lightweight matches or a degenerate fit), every edge
    gets ``d = fallback_distance`` (so the log features are ``log(fallback_distance + eps)``) and
    ``weight_sum`` should be passed as 0 by the caller.

    Args:
        points0: ``(N, 2)`` normalised keypoints of image 0; ``points1`` ``(M, 2)`` of image 1.
        edges_0to1: ``(2, E01)`` local indices: row 0 into image 0 (source), row 1 into image 1.
        edges_1to0: ``(2, E10)``: row 0 into image 1 (source), row 1 into image 0 (target).
        fundamental: ``(3, 3)`` with ``x1^T F x0 = 0``, or None.
        weight_sum: the sum of the lightweight match weights of the pair.
        time_difference: ``t1 - t0`` in seconds; 0->1 edges get ``t0 - t1``, 1->0 edges ``t1 - t0``.
        eps: added before the log.
        fallback_distance: the squared distance used without ``F``.
        max_distance: bound of :func:`symmetric_epipolar_distance`.

    Returns:
        ``features_0to1 (E01, 5)`` and ``features_1to0 (E10, 5)``.
    """
    num_0to1 = edges_0to1.shape[1]
    if num_0to1 + edges_1to0.shape[1] == 0:
        empty = points0.new_empty(0, 5)
        return empty, empty
    # Both directions as (image-0 keypoint, image-1 keypoint) pairs.
    index0 = torch.cat([edges_0to1[0], edges_1to0[1]])
    index1 = torch.cat([edges_0to1[1], edges_1to0[0]])
    if fundamental is None:
        distance = points0.new_full((index0.shape[0],), fallback_distance)
    else:
        distance = symmetric_epipolar_distance(points0[index0], points1[index1], fundamental,
                                               max_distance)
    log_distance = torch.log(distance + eps)
    num_edges = log_distance.shape[0]
    mean = log_distance.mean().expand(num_edges)
    minimum = log_distance.min().expand(num_edges)
    weights = torch.as_tensor(weight_sum, dtype=points0.dtype, device=points0.device)
    weights = weights.expand(num_edges)
    dt = torch.as_tensor(time_difference, dtype=points0.dtype, device=points0.device)
    time = torch.cat([(-dt).expand(num_0to1), dt.expand(num_edges - num_0to1)])
    features = torch.stack([log_distance, mean, minimum, weights, time], dim=1)
    return features[:num_0to1], features[num_0to1:]


def fallback_log_distance(fallback_distance: float = 1e2, eps: float = 1e-8) -> float:
    """The constant log-distance feature of a pair without ``F`` (:func:`cross_edge_features`)."""
    return math.log(fallback_distance + eps)
