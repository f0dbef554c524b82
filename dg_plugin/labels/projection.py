"""Projection labels: lift keypoints with depth, move them into the other camera, find partners.

One direction (:func:`directional_labels`), for each keypoint of A:

- no valid depth at the keypoint -> -2 (unlabelled);
- the lifted point lands behind B, outside B's image, or behind B's own depth at that pixel by
  more than ``occlusion_tolerance`` (relative) -> -1 (non-matchable);
- otherwise the nearest keypoint of B: within ``match_px`` -> a candidate match; farther than
  ``unmatchable_px`` -> -1; in between -> -2.

:func:`mutual_labels` keeps what both directions agree on: a match needs A->B and B->A to pick
each other; -1 needs the A->B verdict and no B keypoint claiming A's keypoint as its candidate;
all other keypoints are -2.

Depth is read at a keypoint with ``"nearest"`` (the pixel holding the keypoint, default: depth
edges are where labels break, and nearest never invents a depth between a car and the wall
behind it) or ``"bilinear"`` (the four neighbours, but only where all four are valid and
within 5 % of each other, so it never blends across an edge).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dg_plugin.depth import sanitize_depth

INTERPOLATIONS = ("nearest", "bilinear")
BILINEAR_MAX_SPREAD = 0.05
"""Bilinear depth lookups give NaN where the four neighbours differ by more than this share."""


def sample_map(values: np.ndarray, keypoints: np.ndarray, interpolation: str = "nearest",
               fill: float = np.nan) -> np.ndarray:
    """Read ``values (H, W)`` at ``keypoints (N, 2)`` (x, y) pixels; ``fill`` outside the image.

    Pixel centres sit at integer coordinates (OpenCV). ``"bilinear"`` gives NaN where any of the
    four neighbours is NaN or they spread more than :data:`BILINEAR_MAX_SPREAD`.
    """
    if interpolation not in INTERPOLATIONS:
        raise ValueError(f"unknown interpolation {interpolation!r}; valid: "
                         f"{', '.join(INTERPOLATIONS)}")
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    height, width = values.shape
    out = np.full(len(keypoints), fill, dtype=np.float64)
    finite = np.isfinite(keypoints).all(1)
    x, y = keypoints[:, 0], keypoints[:, 1]
    if interpolation == "nearest":
        col = np.where(finite, np.round(x), -1).astype(np.int64)
        row = np.where(finite, np.round(y), -1).astype(np.int64)
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
        out[inside] = values[row[inside], col[inside]]
        return out
    x0 = np.where(finite, np.floor(x), -2).astype(np.int64)
    y0 = np.where(finite, np.floor(y), -2).astype(np.int64)
    inside = (x0 >= 0) & (x0 + 1 < width) & (y0 >= 0) & (y0 + 1 < height)
    # Keypoints on the last row / column: read the pixel itself.
    edge = ~inside & finite & (np.round(x) >= 0) & (np.round(x) < width) & \
        (np.round(y) >= 0) & (np.round(y) < height)
    out[edge] = sample_map(values, keypoints[edge], "nearest", fill)
    xi, yi = x0[inside], y0[inside]
    corners = np.stack([values[yi, xi], values[yi, xi + 1],
                        values[yi + 1, xi], values[yi + 1, xi + 1]], 1).astype(np.float64)
    wx = (x[inside] - xi)[:, None]
    wy = (y[inside] - yi)[:, None]
    weights = np.concatenate([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], 1)
    blended = (corners * weights).sum(1)
    with np.errstate(invalid="ignore"):
        spread = (corners.max(1) - corners.min(1)) / np.abs(corners).min(1)
    blended[~np.isfinite(spread) | (spread > BILINEAR_MAX_SPREAD)] = np.nan
    out[inside] = blended
    return out


def lift(keypoints: np.ndarray, depth_values: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels ``(N, 2)`` and z-depths ``(N,)`` -> camera points ``(N, 3)``; NaN rows where the
    depth is not finite and positive."""
    keypoints = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    z = np.asarray(depth_values, dtype=np.float64).copy()
    z[~np.isfinite(z) | (z <= 0)] = np.nan
    homogeneous = np.concatenate([keypoints, np.ones((len(keypoints), 1))], 1)
    rays = homogeneous @ np.linalg.inv(np.asarray(K, dtype=np.float64)).T
    return rays * z[:, None]


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``T (4, 4)`` applied to ``points (N, 3)``; ``T`` may also be ``(N, 4, 4)``, one per point."""
    T = np.asarray(T, dtype=np.float64)
    if T.ndim == 3:
        return np.einsum("nij,nj->ni", T[:, :3, :3], points) + T[:, :3, 3]
    return points @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera points ``(N, 3)`` -> pixels ``(N, 2)`` and depths ``(N,)`` (NaN pixels for z <= 0)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    z = points[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (points @ np.asarray(K, dtype=np.float64).T)[:, :2] / z[:, None]
    uv[~(z > 0)] = np.nan
    return uv, z


def visibility(pixels: np.ndarray, z: np.ndarray, image_size: tuple[int, int],
               depth_other: np.ndarray | None, occlusion_tolerance: float) -> np.ndarray:
    """``(N,)`` bool: in front of the camera, inside ``image_size`` (W, H) and not behind the
    other camera's depth by more than ``occlusion_tolerance`` (relative; NaN depth there cannot
    occlude)."""
    width, height = image_size
    with np.errstate(invalid="ignore"):
        inside = (z > 0) & (pixels[:, 0] >= -0.5) & (pixels[:, 0] <= width - 0.5) & \
            (pixels[:, 1] >= -0.5) & (pixels[:, 1] <= height - 0.5)
    if depth_other is not None and inside.any():
        seen = sample_map(depth_other, pixels[inside], "nearest")
        with np.errstate(invalid="ignore"):
            occluded = z[inside] > seen * (1.0 + occlusion_tolerance)
        inside[np.flatnonzero(inside)[occluded]] = False
    return inside


def directional_labels(projections: np.ndarray, has_depth: np.ndarray, visible: np.ndarray,
                       keypoints_other: np.ndarray, match_px: float, unmatchable_px: float
                       ) -> np.ndarray:
    """One direction's verdict for each keypoint (see the module docstring).

    Args:
        projections: ``(N, 2)`` where each keypoint lands in the other image (NaN behind it).
        has_depth: ``(N,)`` the keypoint had a valid depth.
        visible: ``(N,)`` the projection is in view (see :func:`visibility`).
        keypoints_other: ``(M, 2)`` keypoints of the other image.

    Returns:
        ``(N,)`` int64: candidate index into ``keypoints_other``, -1 or -2.
    """
    labels = np.full(len(projections), -2, dtype=np.int64)
    visible = visible & has_depth
    labels[has_depth & ~visible] = -1
    query = visible
    if not query.any():
        return labels
    if len(keypoints_other) == 0:
        labels[query] = -1
        return labels
    distance, nearest = cKDTree(np.asarray(keypoints_other, np.float64)).query(projections[query])
    verdict = np.full(len(distance), -2, dtype=np.int64)
    verdict[distance <= match_px] = nearest[distance <= match_px]
    verdict[distance > unmatchable_px] = -1
    labels[query] = verdict
    return labels


def mutual_labels(candidates0: np.ndarray, candidates1: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Combine A->B and B->A verdicts into ``gt_matches0 (N,)``, ``gt_matches1 (M,)``."""
    n, m = len(candidates0), len(candidates1)
    gt0 = np.full(n, -2, dtype=np.int64)
    gt1 = np.full(m, -2, dtype=np.int64)
    index0 = np.flatnonzero(candidates0 >= 0)
    partner = candidates0[index0]
    mutual = candidates1[partner] == index0
    gt0[index0[mutual]] = partner[mutual]
    gt1[partner[mutual]] = index0[mutual]
    claimed0 = np.zeros(n, dtype=bool)
    claimed0[candidates1[candidates1 >= 0]] = True
    claimed1 = np.zeros(m, dtype=bool)
    claimed1[candidates0[candidates0 >= 0]] = True
    gt0[(candidates0 == -1) & ~claimed0] = -1
    gt1[(candidates1 == -1) & ~claimed1] = -1
    return gt0, gt1


def exclude_keypoints(gt0: np.ndarray, gt1: np.ndarray, drop0: np.ndarray, drop1: np.ndarray,
                      label: int) -> tuple[np.ndarray, np.ndarray]:
    """Give keypoints ``drop0/1`` (bool masks) ``label`` and unlabel (-2) their former partners
    unless those are dropped too."""
    gt0, gt1 = gt0.copy(), gt1.copy()
    partners1 = gt0[drop0 & (gt0 >= 0)]
    partners0 = gt1[drop1 & (gt1 >= 0)]
    gt1[partners1] = -2
    gt0[partners0] = -2
    gt0[drop0] = label
    gt1[drop1] = label
    return gt0, gt1


def project_labels(keypoints0: np.ndarray, keypoints1: np.ndarray, depth0: np.ndarray,
                   depth1: np.ndarray, K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray,
                   image_size0: tuple[int, int], image_size1: tuple[int, int],
                   match_px: float = 3.0, unmatchable_px: float = 50.0,
                   interpolation: str = "nearest", occlusion_tolerance: float = 0.1,
                   transforms0: np.ndarray | None = None, transforms1: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Mutual projection labels of a static scene (module docstring).

    Args:
        keypoints0: ``(N, 2)`` pixels (x, y) of image 0; ``keypoints1`` ``(M, 2)`` of image 1.
        depth0: ``(H0, W0)`` z-depth of image 0 in metres, NaN = none; ``depth1`` of image 1.
        K0, K1: ``(3, 3)`` intrinsics.
        T_0to1: ``(4, 4)``, ``X_cam1 = T_0to1 @ X_cam0``.
        image_size0, image_size1: (W, H).
        transforms0: optional ``(N, 4, 4)`` camera-0 to camera-1 transform per keypoint of image
            0, replacing ``T_0to1`` (objects that moved: ground truth); ``transforms1`` ``(M, 4,
            4)`` camera 1 to camera 0 per keypoint of image 1.

    Returns:
        ``gt_matches0 (N,)`` and ``gt_matches1 (M,)``: partner index, -1 or -2.
    """
    # 0, negative and inf depth must neither lift a keypoint nor occlude a projection.
    depth0, depth1 = sanitize_depth(depth0), sanitize_depth(depth1)
    T_0to1 = np.asarray(T_0to1, dtype=np.float64)
    T0 = T_0to1 if transforms0 is None else transforms0
    T1 = np.linalg.inv(T_0to1) if transforms1 is None else transforms1
    candidates = []
    for kp_a, kp_b, depth_a, depth_b, K_a, K_b, T, size_b in (
            (keypoints0, keypoints1, depth0, depth1, K0, K1, T0, image_size1),
            (keypoints1, keypoints0, depth1, depth0, K1, K0, T1, image_size0)):
        kp_a = np.asarray(kp_a, np.float64).reshape(-1, 2)
        points = lift(kp_a, sample_map(depth_a, kp_a, interpolation), K_a)
        has_depth = np.isfinite(points).all(1)
        pixels, z = project(K_b, transform_points(T, points))
        visible = visibility(pixels, z, size_b, depth_b, occlusion_tolerance)
        candidates.append(directional_labels(pixels, has_depth, visible,
                                             np.asarray(kp_b, np.float64).reshape(-1, 2),
                                             match_px, unmatchable_px))
    return mutual_labels(*candidates)
