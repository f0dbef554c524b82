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


# ONNX-exportable versions ---------------------------------------------------------------------
#
# ONNX has no SVD, eigen-decomposition, matrix inverse or linear solve, so the functions below
# compute the same quantities as the ones above from matrix products, square roots and divisions
# only, with a fixed number of steps and no data-dependent Python branches (degenerate cases are
# reported by a ``valid`` tensor instead of ``None``). :mod:`dg_plugin.onnx` traces them; in
# PyTorch they also run as ordinary functions. They work in float64 like the reference.

# Repeated squarings of the inverse in smallest_symmetric_eigenvector: the k-th eigenvalue ratio
# r = (l1 + shift) / (l2 + shift) of the inverse is raised to the power 2**SQUARINGS.
EIGEN_SQUARINGS = 24
# Relative shift (times the trace) that keeps the Cholesky factorisation of a PSD matrix defined.
EIGEN_SHIFT = 1e-13


def inverse_3x3(matrix: Tensor) -> Tensor:
    """The inverse of ``(3, 3)`` matrices ``(..., 3, 3)`` by the adjugate over the determinant."""
    m = matrix
    cofactor = torch.stack([
        m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1],
        m[..., 0, 2] * m[..., 2, 1] - m[..., 0, 1] * m[..., 2, 2],
        m[..., 0, 1] * m[..., 1, 2] - m[..., 0, 2] * m[..., 1, 1],
        m[..., 1, 2] * m[..., 2, 0] - m[..., 1, 0] * m[..., 2, 2],
        m[..., 0, 0] * m[..., 2, 2] - m[..., 0, 2] * m[..., 2, 0],
        m[..., 0, 2] * m[..., 1, 0] - m[..., 0, 0] * m[..., 1, 2],
        m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0],
        m[..., 0, 1] * m[..., 2, 0] - m[..., 0, 0] * m[..., 2, 1],
        m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0],
    ], dim=-1).reshape(*m.shape[:-2], 3, 3)
    determinant = (m[..., 0, 0] * cofactor[..., 0, 0] + m[..., 0, 1] * cofactor[..., 1, 0]
                   + m[..., 0, 2] * cofactor[..., 2, 0])
    return cofactor / determinant[..., None, None]


def normalize_keypoints_exportable(keypoints: Tensor, K: Tensor) -> Tensor:
    """:func:`normalize_keypoints` with intrinsics ``K (3, 3)``, without ``torch.linalg.solve``.

    Without intrinsics, ``K = [[s, 0, W/2], [0, s, H/2], [0, 0, 1]]`` with ``s = max(W, H)``
    gives the image-size normalisation (:func:`intrinsics_from_image_size`).
    """
    K_inv = inverse_3x3(K.to(torch.float64))
    points = keypoints.to(torch.float64)
    camera = points @ K_inv[:, :2].T + K_inv[:, 2]
    return (camera[:, :2] / camera[:, 2:]).to(keypoints.dtype)


def intrinsics_from_image_size(image_size: Tensor) -> Tensor:
    """The ``K (3, 3)`` whose normalisation equals the image-size one of
    :func:`normalize_keypoints`: ``(x - W/2) / max(W, H)``, ``(y - H/2) / max(W, H)``."""
    size = torch.as_tensor(image_size, dtype=torch.float64)
    scale = size.max()
    return torch.tensor([[scale, 0.0, size[0] / 2], [0.0, scale, size[1] / 2], [0.0, 0.0, 1.0]],
                        dtype=torch.float64)


def _cholesky_inverse(matrix: Tensor) -> Tensor:
    """The inverse of a symmetric positive definite ``(n, n)`` matrix through an unrolled
    Cholesky factorisation ``A = L L^T`` (no pivoting needed for SPD matrices) and
    ``A^-1 = L^-T L^-1``; ``n`` is fixed at trace time."""
    n = matrix.shape[-1]
    columns: list[Tensor] = []
    eye = torch.eye(n, dtype=matrix.dtype, device=matrix.device)
    for j in range(n):
        column = matrix[:, j]
        if j > 0:
            lower = torch.stack(columns, 1)  # (n, j)
            column = column - lower @ lower[j]
        pivot = column[j].clamp_min(torch.finfo(matrix.dtype).tiny).sqrt()
        columns.append(column / pivot * (torch.arange(n, device=matrix.device) >= j))
    lower = torch.stack(columns, 1)
    # Forward substitution for L^-1, one row at a time.
    rows: list[Tensor] = []
    for i in range(n):
        row = eye[i]
        if i > 0:
            row = row - lower[i, :i] @ torch.stack(rows, 0)
        rows.append(row / lower[i, i])
    lower_inverse = torch.stack(rows, 0)
    return lower_inverse.T @ lower_inverse


def smallest_symmetric_eigenvector(matrix: Tensor, squarings: int = EIGEN_SQUARINGS,
                                   shift: float = EIGEN_SHIFT) -> Tensor:
    """A unit eigenvector of the smallest eigenvalue of a symmetric PSD ``(n, n)`` matrix.

    What ``torch.linalg.eigh(matrix)[1][:, 0]`` gives (up to sign), computed by inverse
    iteration accelerated by repeated squaring: ``P = (A + s I)^-1`` (Cholesky, see
    :func:`_cholesky_inverse`) is squared ``squarings`` times (renormalised each time), which
    turns it into ``v v^T`` with ``v`` the wanted eigenvector, unless the two smallest
    eigenvalues agree to about ``2^-squarings`` relative (where ``eigh``'s vector is not
    defined either). The largest column of the result, refined by one more inverse-iteration
    step, is ``v``. ``shift`` (times the trace) keeps ``A + s I`` positive definite when ``A``
    is singular or rounded slightly indefinite.
    """
    n = matrix.shape[-1]
    eye = torch.eye(n, dtype=matrix.dtype, device=matrix.device)
    # (matrix * eye).sum() rather than diagonal(), which exports as a conditional.
    scale = (matrix * eye).sum().clamp_min(torch.finfo(matrix.dtype).tiny)
    normalised = matrix / scale
    inverse = _cholesky_inverse(normalised + shift * eye)
    power = inverse / inverse.abs().amax()
    for _ in range(squarings):
        power = power @ power
        power = power / power.abs().amax()
    best = power.square().sum(0).argmax()
    vector = power.index_select(1, best.reshape(1))[:, 0]
    vector = inverse @ (vector / vector.norm())
    return vector / vector.norm()


def _weighted_point_normalisation(points: Tensor, weights: Tensor) -> Tensor:
    """Kornia's weighted Hartley normalisation ``T (3, 3)`` of ``points (K, 2)``: weighted
    centroid to the origin, weighted mean distance ``sqrt(2)`` (kornia's ``normalize_points``
    with its ``eps = 1e-8``). ``weights`` sum to a positive value."""
    total = weights.sum()
    mean = (points * weights[:, None]).sum(0) / total
    radius = ((points - mean).norm(dim=-1) * weights).sum() / total
    scale = math.sqrt(2.0) / (radius + 1e-8)
    zero, one = scale.new_zeros(()), scale.new_ones(())
    return torch.stack([torch.stack([scale, zero, -scale * mean[0]]),
                        torch.stack([zero, scale, -scale * mean[1]]),
                        torch.stack([zero, zero, one])])


def _collinear_exportable(points: Tensor, weights: Tensor) -> Tensor:
    """:func:`_collinear` as a bool tensor, with the 2x2 eigenvalues in closed form."""
    mean = (weights[:, None] * points).sum(0) / weights.sum()
    centred = points - mean
    covariance = (weights[:, None] * centred).T @ centred / weights.sum()
    a, b, c = covariance[0, 0], covariance[0, 1], covariance[1, 1]
    half_trace = (a + c) / 2
    radius = (((a - c) / 2).square() + b.square()).sqrt()
    smallest, largest = half_trace - radius, half_trace + radius
    return smallest <= COLLINEAR_RATIO * largest.clamp_min(1e-300)


def weighted_fundamental_exportable(points0: Tensor, points1: Tensor, weights: Tensor,
                                    min_matches: int = MIN_MATCHES) -> tuple[Tensor, Tensor]:
    """:func:`weighted_fundamental` from products, square roots and divisions only.

    The steps are kornia's ``find_fundamental`` (8-point, weighted): weighted Hartley
    normalisation of both point sets, the weighted normal matrix ``A^T W A`` of the epipolar
    constraints, its smallest eigenvector (:func:`smallest_symmetric_eigenvector` instead of
    ``eigh``), the nearest rank-2 matrix ``F (I - v v^T)`` with ``v`` the smallest eigenvector
    of ``F^T F``, the denormalisation ``T1^T F T0`` and the scaling ``F[2, 2] = 1`` (kept as is
    when ``|F[2, 2]| <= 1e-8``). Correspondences with weight 0 take no part, so the caller can
    pass all keypoints with zero weights for the unmatched ones instead of indexing.

    Args:
        points0: ``(K, 2)`` normalised coordinates of image 0; ``points1`` ``(K, 2)``.
        weights: ``(K,)`` nonnegative weights.
        min_matches: positive weights needed.

    Returns:
        ``F (3, 3)`` in the input dtype (only meaningful where ``valid``) and ``valid``, a bool
        scalar: False exactly where :func:`weighted_fundamental` returns None.
    """
    dtype = points0.dtype
    points0, points1 = points0.to(torch.float64), points1.to(torch.float64)
    weights = weights.to(torch.float64).clamp_min(0.0)
    enough = (weights > 0).sum() >= min_matches
    # A stand-in for too few matches keeps every step finite; the result is flagged invalid.
    safe_weights = torch.where(enough, weights, torch.ones_like(weights))
    collinear = (_collinear_exportable(points0, safe_weights)
                 | _collinear_exportable(points1, safe_weights))
    T0 = _weighted_point_normalisation(points0, safe_weights)
    T1 = _weighted_point_normalisation(points1, safe_weights)
    x0 = points0 * T0[0, 0] + T0[:2, 2]
    x1 = points1 * T1[0, 0] + T1[:2, 2]
    u0, v0 = x0[:, 0:1], x0[:, 1:2]
    u1, v1 = x1[:, 0:1], x1[:, 1:2]
    design = torch.cat([u1 * u0, u1 * v0, u1, v1 * u0, v1 * v0, v1, u0, v0,
                        torch.ones_like(u0)], dim=1)  # (K, 9), row . vec(F) = x1^T F x0
    normal = (design * safe_weights[:, None]).T @ design
    null = smallest_symmetric_eigenvector(normal).reshape(3, 3)
    right = smallest_symmetric_eigenvector(null.T @ null)
    rank2 = null - (null @ right[:, None]) @ right[None, :]
    fundamental = T1.T @ rank2 @ T0
    corner = fundamental[2, 2]
    fundamental = torch.where(corner.abs() > 1e-8, fundamental / torch.where(
        corner.abs() > 1e-8, corner, torch.ones_like(corner)), fundamental)
    finite = torch.isfinite(fundamental).all() & (fundamental.abs().amax() > 0)
    valid = enough & ~collinear & finite
    return torch.where(valid, fundamental, torch.zeros_like(fundamental)).to(dtype), valid


def symmetric_epipolar_distance_exportable(points0: Tensor, points1: Tensor, fundamental: Tensor,
                                           max_distance: float = 1e4) -> Tensor:
    """:func:`symmetric_epipolar_distance` without kornia's data-dependent branches: the
    squared distances ``(E,)`` in ``[0, max_distance]``, ``max_distance`` where a line is
    degenerate or the value is not finite."""
    p0, p1 = points0.to(torch.float64), points1.to(torch.float64)
    f = fundamental.to(torch.float64)
    x, y, u, v = p0[:, 0], p0[:, 1], p1[:, 0], p1[:, 1]
    line1_a = f[0, 0] * x + f[0, 1] * y + f[0, 2]
    line1_b = f[1, 0] * x + f[1, 1] * y + f[1, 2]
    line1_c = f[2, 0] * x + f[2, 1] * y + f[2, 2]
    line0_a = f[0, 0] * u + f[1, 0] * v + f[2, 0]
    line0_b = f[0, 1] * u + f[1, 1] * v + f[2, 1]
    numerator = (u * line1_a + v * line1_b + line1_c).square()
    norm1 = line1_a.square() + line1_b.square()
    norm0 = line0_a.square() + line0_b.square()
    degenerate = (norm1 == 0) | (norm0 == 0)
    one = torch.ones_like(norm1)
    distance = numerator * (1.0 / torch.where(degenerate, one, norm1)
                            + 1.0 / torch.where(degenerate, one, norm0))
    distance = torch.where(degenerate | torch.isnan(distance),
                           torch.full_like(distance, max_distance), distance)
    return distance.clamp(0.0, max_distance).to(points0.dtype)
