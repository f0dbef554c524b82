"""Moving-object detection: Chamfer distance between an instance's world point clouds.

For every instance id seen in both frames, its mask pixels (eroded by ``erosion_px`` so that
stereo depth bleeding across the object's outline does not drag background points in) are
lifted with the frame's depth and moved to world coordinates with the frame's pose. The
symmetric mean nearest-neighbour distance between the two clouds,

    d(P, Q) = 1/2 (mean_p min_q |p - q| + mean_q min_p |q - p|),

is the instance's Chamfer distance; above ``threshold`` metres it moved. A parked object gives
a small distance (partial views and depth noise only), a moving one roughly its displacement
minus the overlap of its surface with itself, so the threshold must sit below the smallest
displacement worth detecting (see :class:`MovingConfig`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dg_plugin.labels.projection import lift, transform_points


@dataclass(frozen=True)
class MovingConfig:
    """Attributes:
        threshold: Chamfer distance (metres) above which an instance moved. The paper uses 5 m
            for pairs several seconds apart; on the test streets (cars moving 2 m and more
            between the two frames, parked ones at 0.1-0.3 m with SGBM depth) 1 m separates
            them, which is the default here.
        min_points: instances with fewer valid depth points in either frame are *undecided*.
        max_points: clouds are subsampled (deterministically, evenly) to this many points.
        erosion_px: the instance mask is eroded by this many pixels before lifting.
    """

    threshold: float = 1.0
    min_points: int = 30
    max_points: int = 2000
    erosion_px: int = 2


def chamfer_distance(points0: np.ndarray, points1: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance between ``(N, 3)`` and ``(M, 3)`` clouds."""
    if len(points0) == 0 or len(points1) == 0:
        raise ValueError("chamfer_distance needs two non-empty point clouds")
    d01, _ = cKDTree(points1).query(points0)
    d10, _ = cKDTree(points0).query(points1)
    return 0.5 * (float(d01.mean()) + float(d10.mean()))


def instance_cloud(instance: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                   instance_id: int, config: MovingConfig) -> np.ndarray:
    """World points ``(P, 3)`` of one instance from its (eroded) mask and the depth map."""
    import cv2

    mask = (instance == instance_id).astype(np.uint8)
    if config.erosion_px > 0:
        kernel = np.ones((2 * config.erosion_px + 1,) * 2, np.uint8)
        mask = cv2.erode(mask, kernel)
    rows, cols = np.nonzero(mask & np.isfinite(depth))
    if len(rows) > config.max_points:
        keep = np.linspace(0, len(rows) - 1, config.max_points).round().astype(np.int64)
        rows, cols = rows[keep], cols[keep]
    pixels = np.stack([cols, rows], 1).astype(np.float64)
    points = lift(pixels, depth[rows, cols], K)
    return transform_points(T_world_cam, points)


@dataclass
class MovingResult:
    """Per-instance outcome for one pair: ids seen in either frame, their Chamfer distances
    (NaN = undecided or seen in one frame only) and the verdicts."""

    instance_ids: np.ndarray  # (I,) int64, sorted
    chamfer: np.ndarray  # (I,) float64
    moving: np.ndarray  # (I,) bool
    undecided: np.ndarray  # (I,) bool: seen in both frames but too few depth points
    only_in0: np.ndarray  # (I,) bool: absent from frame 1's mask
    only_in1: np.ndarray  # (I,) bool: absent from frame 0's mask


def detect_moving_instances(instance0: np.ndarray, depth0: np.ndarray, T_world_cam0: np.ndarray,
                            instance1: np.ndarray, depth1: np.ndarray, T_world_cam1: np.ndarray,
                            K: np.ndarray, config: MovingConfig = MovingConfig()) -> MovingResult:
    """Chamfer test of every instance in two frames (``(H, W)`` masks, 0 = background)."""
    ids0 = set(np.unique(instance0[instance0 > 0]).tolist())
    ids1 = set(np.unique(instance1[instance1 > 0]).tolist())
    ids = np.array(sorted(ids0 | ids1), dtype=np.int64)
    chamfer = np.full(len(ids), np.nan)
    undecided = np.zeros(len(ids), dtype=bool)
    for k, instance_id in enumerate(ids.tolist()):
        if instance_id not in ids0 or instance_id not in ids1:
            continue
        cloud0 = instance_cloud(instance0, depth0, K, T_world_cam0, instance_id, config)
        cloud1 = instance_cloud(instance1, depth1, K, T_world_cam1, instance_id, config)
        if min(len(cloud0), len(cloud1)) < config.min_points:
            undecided[k] = True
            continue
        chamfer[k] = chamfer_distance(cloud0, cloud1)
    with np.errstate(invalid="ignore"):
        moving = chamfer > config.threshold
    return MovingResult(
        instance_ids=ids, chamfer=chamfer, moving=moving, undecided=undecided,
        only_in0=np.array([i not in ids1 for i in ids.tolist()], dtype=bool),
        only_in1=np.array([i not in ids0 for i in ids.tolist()], dtype=bool))
