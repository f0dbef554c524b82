"""Moving-object detection: Chamfer distance between an instance's world point clouds.

For every instance id seen in both frames, its mask pixels (eroded by ``erosion_px`` so that
stereo depth bleeding across the object's outline does not drag background points in) are
lifted with the frame's depth and moved to world coordinates with the frame's pose. The
paper's test is the symmetric mean nearest-neighbour distance between the two clouds,

    d(P, Q) = 1/2 (mean_p min_q |p - q| + mean_q min_p |q - p|),

above a threshold (5 m there, for pairs seconds apart). Measured on the street data (see
``docs/street.md``), three refinements keep that method but make it work for pairs 0.2-0.6 s
apart, where pedestrians move 0.1-1 m and cars slide along their own length:

- **co-visible parts only:** a point of P enters the sum only if the static hypothesis puts it
  inside the other image and not behind something else there. A parked car seen from two
  viewpoints shows different faces; without this, the faces seen once look like motion.
- **a percentile instead of the mean** (``percentile``, default the 75th): a car moving along
  its length moves only its ends away from the other cloud; the mean dilutes them with the
  sliding sides, the 75th percentile keeps them, and still ignores stray depth outliers.
- **a decision range** (``max_depth``): stereo depth error grows as ``z^2 / (f b)`` (1.7 m per
  pixel of disparity at 45 m with f = 400 px, b = 0.3 m), so beyond ``max_depth`` the instance
  is *undecided* (its keypoints unlabelled) instead of guessed.

``percentile=None, covisible=False, max_depth=None, threshold=5.0`` is the paper's test.

**Epipolar test of undecided instances** (``epipolar_px``, off by default): beyond the decision
range most instances cannot be decided from their clouds, yet a car crossing 30 m ahead moves
tens of pixels in 0.2 s. :func:`epipolar_moving_instances` tests such an instance with its own
keypoints instead of its depth: mutual nearest neighbours of the descriptors *within* the
instance (the tracker's id in both frames) are checked against the static hypothesis. A static
point of depth z lands, in the other image, on the projection of its viewing ray between the
depths that the stereo disparity allows (``fb/(d + e)`` to ``fb/(d - e)``, ``e`` =
``epipolar_disparity_px``; the whole ray where the keypoint has no depth); the residual is the
distance of the partner to that segment. The instance is moving when the median residual of at
least ``epipolar_min_matches`` matches exceeds ``epipolar_px``. A small residual is no proof of
rest (a motion along the epipolar line leaves none), so such instances stay undecided.
Measured on the release data (``docs/street.md``): at 5 px, instance precision / recall 0.95 /
0.48 on the undecided instances of the training split, 1.00 / 0.31 on the validation split.

**Mask test of instances still undecided** (``mask_px``, off by default): most of the rest
have too few keypoints for mutual matches, but every pixel of their tracker mask has a
static-hypothesis segment (as above, from its own depth). :func:`mask_moving_instances` measures
how far those segments land from the instance's mask in the other image, in both directions,
over the pixels with depth that are in view there and not hidden by something nearer; the
instance is moving when the mean of the two directions' ``mask_percentile`` exceeds
``mask_px``. A static object's segments fall inside its own mask (90th percentile at most
0.42 px for 90% of the static keypoints' instances); a motion shows at the mask's leading and
trailing edges, hence a high percentile. Measured on the release data (``docs/street.md``): at
the 90th percentile and 2 px, 572 more moving keypoints flagged on 5 training sequences, 9 of
them wrongly; with all three tests, keypoint flag precision 0.977 on the 20 training sequences.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dg_plugin.labels.projection import lift, project, sample_map, transform_points


@dataclass(frozen=True)
class MovingConfig:
    """Attributes:
        threshold: distance (metres) above which an instance moved (paper: 5 m for pairs
            seconds apart). 0.3 m: on the default street data the sweep of ``python
            make_labels.py data=street`` gives precision / recall 0.946 / 0.927 with SGBM depth
            and 1.000 / 0.922 with exact depth there (``docs/street.md``).
        percentile: per-direction statistic of the nearest-neighbour distances: a percentile
            (50 = median) or None for the mean (the paper's Chamfer distance).
        covisible: use only points that the static hypothesis puts in view of the other frame.
        max_depth: instances whose median depth exceeds this (metres, either frame) are
            undecided; None decides at any range.
        min_points: instances with fewer (co-visible) depth points in either frame are
            undecided.
        max_points: clouds are subsampled (deterministically, evenly) to this many points.
        erosion_px: the instance mask is eroded by this many pixels before lifting.
        occlusion_tolerance: relative depth margin of the co-visibility test.
        epipolar_px: the epipolar test of undecided instances (module docstring): moving when
            the median residual exceeds this many pixels; None = off.
        epipolar_disparity_px: disparity uncertainty (pixels) that bounds a static point's
            depth in that test.
        epipolar_min_matches: mutual nearest neighbours an instance needs for that test.
        mask_px: the mask test of instances still undecided (module docstring): moving when
            the residual exceeds this many pixels; None = off.
        mask_percentile: per-direction percentile of the mask test's pixel residuals.
    """

    threshold: float = 0.3
    percentile: float | None = 75.0
    covisible: bool = True
    max_depth: float | None = 20.0
    min_points: int = 30
    max_points: int = 2000
    erosion_px: int = 2
    occlusion_tolerance: float = 0.1
    epipolar_px: float | None = None
    epipolar_disparity_px: float = 1.0
    epipolar_min_matches: int = 3
    mask_px: float | None = None
    mask_percentile: float = 90.0

    def __post_init__(self) -> None:
        if self.percentile is not None and not 0.0 <= self.percentile <= 100.0:
            raise ValueError(f"MovingConfig.percentile must be in [0, 100] or None, got "
                             f"{self.percentile}")
        if self.threshold <= 0:
            raise ValueError(f"MovingConfig.threshold must be positive, got {self.threshold}")
        if self.epipolar_px is not None and self.epipolar_px <= 0:
            raise ValueError(f"MovingConfig.epipolar_px must be positive or None, got "
                             f"{self.epipolar_px}")
        if self.mask_px is not None and self.mask_px <= 0:
            raise ValueError(f"MovingConfig.mask_px must be positive or None, got "
                             f"{self.mask_px}")
        if not 0.0 <= self.mask_percentile <= 100.0:
            raise ValueError(f"MovingConfig.mask_percentile must be in [0, 100], got "
                             f"{self.mask_percentile}")
        if self.epipolar_disparity_px <= 0 or self.epipolar_min_matches < 1:
            raise ValueError(f"MovingConfig needs epipolar_disparity_px > 0 and "
                             f"epipolar_min_matches >= 1, got {self.epipolar_disparity_px} and "
                             f"{self.epipolar_min_matches}")


def _statistic(distances: np.ndarray, percentile: float | None) -> float:
    if percentile is None:
        return float(distances.mean())
    return float(np.percentile(distances, percentile))


def chamfer_distance(points0: np.ndarray, points1: np.ndarray,
                     percentile: float | None = None) -> float:
    """Symmetric nearest-neighbour distance between ``(N, 3)`` and ``(M, 3)`` clouds: the mean
    of the two directions' means (the Chamfer distance) or of their ``percentile``."""
    if len(points0) == 0 or len(points1) == 0:
        raise ValueError("chamfer_distance needs two non-empty point clouds")
    d01, _ = cKDTree(points1).query(points0)
    d10, _ = cKDTree(points0).query(points1)
    return 0.5 * (_statistic(d01, percentile) + _statistic(d10, percentile))


def covisible_points(points: np.ndarray, instance_id: int, T_world_cam_other: np.ndarray,
                     K: np.ndarray, depth_other: np.ndarray, instance_other: np.ndarray,
                     occlusion_tolerance: float = 0.1) -> np.ndarray:
    """``(P,)`` bool: world ``points`` of an instance that, if nothing moved, land inside the
    other image and are not hidden there by something else (a nearer pixel of another
    instance or of the static world; the instance's own pixels never hide it, since those are
    what a motion would change)."""
    height, width = depth_other.shape
    pixels, z = project(K, transform_points(np.linalg.inv(T_world_cam_other), points))
    with np.errstate(invalid="ignore"):
        inside = (z > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= width - 1) & \
            (pixels[:, 1] >= 0) & (pixels[:, 1] <= height - 1)
    index = np.flatnonzero(inside)
    if len(index):
        seen = sample_map(depth_other, pixels[index], "nearest")
        owner = sample_map(instance_other.astype(np.float64), pixels[index], "nearest", fill=0)
        with np.errstate(invalid="ignore"):
            hidden = (z[index] > seen * (1.0 + occlusion_tolerance)) & (owner != instance_id)
        inside[index[hidden]] = False
    return inside


def _mask_pixels(instance: np.ndarray, instance_id: int, erosion_px: int) -> np.ndarray:
    """``(P, 2)`` (x, y) pixels of one instance's mask, eroded by ``erosion_px``, row-major."""
    import cv2

    mask = (instance == instance_id).astype(np.uint8)
    if erosion_px > 0:
        mask = cv2.erode(mask, np.ones((2 * erosion_px + 1,) * 2, np.uint8))
    rows, cols = np.nonzero(mask)
    return np.stack([cols, rows], 1).astype(np.float64)


def _pixels_with_depth(instance: np.ndarray, depth: np.ndarray, instance_id: int,
                       config: MovingConfig) -> np.ndarray:
    """The eroded mask's pixels with depth, subsampled evenly to ``config.max_points``."""
    pixels = _mask_pixels(instance, instance_id, config.erosion_px)
    pixels = pixels[np.isfinite(depth[pixels[:, 1].astype(np.int64),
                                      pixels[:, 0].astype(np.int64)])]
    if len(pixels) > config.max_points:
        pixels = pixels[np.linspace(0, len(pixels) - 1, config.max_points).round().astype(int)]
    return pixels


def instance_cloud(instance: np.ndarray, depth: np.ndarray, K: np.ndarray, T_world_cam: np.ndarray,
                   instance_id: int, config: MovingConfig) -> np.ndarray:
    """World points ``(P, 3)`` of one instance from its (eroded) mask and the depth map."""
    pixels = _pixels_with_depth(instance, depth, instance_id, config)
    rows, cols = pixels[:, 1].astype(np.int64), pixels[:, 0].astype(np.int64)
    return transform_points(T_world_cam, lift(pixels, depth[rows, cols], K))


@dataclass
class MovingResult:
    """Per-instance outcome for one pair: ids seen in either frame, their Chamfer distances
    (NaN = undecided or seen in one frame only) and the verdicts."""

    instance_ids: np.ndarray  # (I,) int64, sorted
    chamfer: np.ndarray  # (I,) float64
    moving: np.ndarray  # (I,) bool
    undecided: np.ndarray  # (I,) bool: in both frames, too few depth points or too far
    only_in0: np.ndarray  # (I,) bool: absent from frame 1's mask
    only_in1: np.ndarray  # (I,) bool: absent from frame 0's mask


def detect_moving_instances(instance0: np.ndarray, depth0: np.ndarray, T_world_cam0: np.ndarray,
                            instance1: np.ndarray, depth1: np.ndarray, T_world_cam1: np.ndarray,
                            K: np.ndarray, config: MovingConfig = MovingConfig()) -> MovingResult:
    """Chamfer test of every instance in two frames (``(H, W)`` masks, 0 = background; depth
    ``(H, W)`` metres, NaN = none; camera-to-world poses)."""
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
        if config.max_depth is not None:
            depths = [np.median(transform_points(np.linalg.inv(pose), cloud)[:, 2])
                      for pose, cloud in ((T_world_cam0, cloud0), (T_world_cam1, cloud1))]
            if max(depths) > config.max_depth:
                undecided[k] = True
                continue
        d01, _ = cKDTree(cloud1).query(cloud0)
        d10, _ = cKDTree(cloud0).query(cloud1)
        if config.covisible:
            d01 = d01[covisible_points(cloud0, instance_id, T_world_cam1, K, depth1, instance1,
                                       config.occlusion_tolerance)]
            d10 = d10[covisible_points(cloud1, instance_id, T_world_cam0, K, depth0, instance0,
                                       config.occlusion_tolerance)]
            if min(len(d01), len(d10)) < config.min_points:
                undecided[k] = True
                continue
        chamfer[k] = 0.5 * (_statistic(d01, config.percentile) +
                            _statistic(d10, config.percentile))
    with np.errstate(invalid="ignore"):
        moving = chamfer > config.threshold
    return MovingResult(
        instance_ids=ids, chamfer=chamfer, moving=moving, undecided=undecided,
        only_in0=np.array([i not in ids1 for i in ids.tolist()], dtype=bool),
        only_in1=np.array([i not in ids0 for i in ids.tolist()], dtype=bool))


def _segment_distance(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """``(N,)`` distance of each point to its segment ``start -> end`` (all ``(N, 2)``)."""
    direction = end - start
    length2 = np.maximum((direction * direction).sum(1), 1e-12)
    t = np.clip(((points - start) * direction).sum(1) / length2, 0.0, 1.0)
    return np.linalg.norm(points - (start + t[:, None] * direction), axis=1)


def static_segments(keypoints0: np.ndarray, depth0: np.ndarray, K: np.ndarray,
                    T_0to1: np.ndarray, baseline: float, disparity_px: float = 1.0,
                    max_depth: float = 1000.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where ``keypoints0 (N, 2)`` land in image 1 if static: the projected viewing-ray segment
    of the depths that the disparity allows (``f b / (d +- disparity_px)``), or of the whole ray
    (0.5 m to ``max_depth``) without depth at the keypoint (module docstring).

    Returns:
        ``(N, 2)`` near and ``(N, 2)`` far ends in pixels of image 1, and ``(N,)`` bool: some
        part of the ray is in front of camera 1 (only that part is projected).
    """
    keypoints0 = np.asarray(keypoints0, np.float64).reshape(-1, 2)
    focal_baseline = float(K[0, 0]) * float(baseline)
    z = sample_map(np.asarray(depth0, np.float64), keypoints0, "nearest")
    known = np.isfinite(z) & (z > 0)
    disparity = np.where(known, focal_baseline / np.where(known, z, 1.0), 1.0)
    near = np.where(known, focal_baseline / (disparity + disparity_px), 0.5)
    far_disparity = disparity - disparity_px
    far = np.where(known & (far_disparity > 0),
                   focal_baseline / np.maximum(far_disparity, 1e-9), max_depth)
    far = np.minimum(np.maximum(far, near), max_depth)
    # Only the part of the ray in front of camera 1 projects (z1 >= 0.1 m): the near end
    # moves up to where the ray crosses that plane; a ray wholly behind it is not visible.
    T_0to1 = np.asarray(T_0to1, np.float64)
    rays = lift(keypoints0, np.ones(len(keypoints0)), K)
    slope = rays @ T_0to1[2, :3]
    with np.errstate(divide="ignore", invalid="ignore"):
        crossing = (0.1 - T_0to1[2, 3]) / slope
    near = np.where(slope > 0, np.maximum(near, crossing), near)
    visible = np.where(slope > 0, far >= near, T_0to1[2, 3] + slope * far >= 0.1)
    start, end = (project(K, transform_points(T_0to1, lift(keypoints0, depth, K)))[0]
                  for depth in (near, far))
    return start, end, visible


def static_residuals(keypoints0: np.ndarray, keypoints1: np.ndarray, depth0: np.ndarray,
                     K: np.ndarray, T_0to1: np.ndarray, baseline: float,
                     disparity_px: float = 1.0, max_depth: float = 1000.0) -> np.ndarray:
    """``(N,)`` pixels between ``keypoints1`` and the segment where their partners
    ``keypoints0`` land in image 1 if static (:func:`static_segments`); NaN where that part of
    the ray is behind camera 1."""
    start, end, visible = static_segments(keypoints0, depth0, K, T_0to1, baseline,
                                          disparity_px, max_depth)
    keypoints1 = np.asarray(keypoints1, np.float64).reshape(-1, 2)
    distance = _segment_distance(keypoints1, start, end)
    distance[~visible] = np.nan
    return distance


def epipolar_moving_instances(instance_ids: np.ndarray, keypoints0: np.ndarray,
                              descriptors0: np.ndarray, instance0: np.ndarray,
                              keypoints1: np.ndarray, descriptors1: np.ndarray,
                              instance1: np.ndarray, depth0: np.ndarray, K: np.ndarray,
                              T_0to1: np.ndarray, baseline: float,
                              config: MovingConfig) -> tuple[np.ndarray, np.ndarray]:
    """The epipolar test (module docstring) of each id of ``instance_ids``.

    Args:
        instance_ids: ``(I,)`` ids to test.
        keypoints0/1, descriptors0/1: ``(N, 2)`` / ``(N, D)`` of both images. Mutual nearest
            neighbours by dot product (for unit descriptors the same pairs as kornia's
            ``match_mnn``, which the labels, being numpy, do not call).
        instance0/1: ``(N,)`` id under each keypoint (0 = static background).
        depth0: ``(H, W)`` metres of image 0 (NaN = none).
        K, T_0to1, baseline: intrinsics, ``X_cam1 = T_0to1 X_cam0``, stereo baseline (metres).

    Returns:
        ``(I,)`` median residual in pixels (NaN: fewer than ``epipolar_min_matches``
        matches) and ``(I,)`` bool moving (median above ``config.epipolar_px``).
    """
    if config.epipolar_px is None:
        raise ValueError("epipolar_moving_instances needs MovingConfig.epipolar_px")
    residual = np.full(len(instance_ids), np.nan)
    descriptors0 = np.asarray(descriptors0, np.float32)
    descriptors1 = np.asarray(descriptors1, np.float32)
    for k, instance_id in enumerate(np.asarray(instance_ids).tolist()):
        rows0 = np.flatnonzero(instance0 == instance_id)
        rows1 = np.flatnonzero(instance1 == instance_id)
        if min(len(rows0), len(rows1)) < config.epipolar_min_matches:
            continue
        similarity = descriptors0[rows0] @ descriptors1[rows1].T
        forward, backward = similarity.argmax(1), similarity.argmax(0)
        mutual = backward[forward] == np.arange(len(rows0))
        if mutual.sum() < config.epipolar_min_matches:
            continue
        distances = static_residuals(keypoints0[rows0[mutual]],
                                     keypoints1[rows1[forward[mutual]]], depth0, K, T_0to1,
                                     baseline, config.epipolar_disparity_px)
        distances = distances[np.isfinite(distances)]
        if len(distances) >= config.epipolar_min_matches:
            residual[k] = float(np.median(distances))
    with np.errstate(invalid="ignore"):
        moving = residual > config.epipolar_px
    return residual, moving


def mask_residuals(instance_id: int, instance_a: np.ndarray, depth_a: np.ndarray,
                   instance_b: np.ndarray, depth_b: np.ndarray, K: np.ndarray,
                   T_a_to_b: np.ndarray, baseline: float, config: MovingConfig,
                   samples: int = 9) -> np.ndarray:
    """``(P,)`` pixels between the static-hypothesis segments of an instance's mask pixels of
    image a (:func:`static_segments`, pixels with depth only) and its mask in image b; only the
    pixels whose segment is in view of image b and not hidden there by something nearer."""
    pixels = _pixels_with_depth(instance_a, depth_a, instance_id, config)
    target = _mask_pixels(instance_b, instance_id, 0)
    if len(pixels) == 0 or len(target) == 0:
        return np.zeros(0)
    start, end, visible = static_segments(pixels, depth_a, K, T_a_to_b, baseline,
                                          config.epipolar_disparity_px)
    # Co-visibility at the measured depth, as in the Chamfer test: camera a's frame plays the
    # world, so camera b's pose in it is inv(T_a_to_b).
    points = lift(pixels, sample_map(depth_a, pixels, "nearest"), K)
    keep = visible & covisible_points(points, instance_id, np.linalg.inv(T_a_to_b), K, depth_b,
                                      instance_b, config.occlusion_tolerance)
    if not keep.any():
        return np.zeros(0)
    t = np.linspace(0.0, 1.0, samples)
    along = start[keep, None] + t[None, :, None] * (end[keep] - start[keep])[:, None]
    distance, _ = cKDTree(target).query(along.reshape(-1, 2))
    return distance.reshape(-1, samples).min(1)


def mask_moving_instances(instance_ids: np.ndarray, instance0: np.ndarray, depth0: np.ndarray,
                          instance1: np.ndarray, depth1: np.ndarray, K: np.ndarray,
                          T_0to1: np.ndarray, baseline: float,
                          config: MovingConfig) -> tuple[np.ndarray, np.ndarray]:
    """The mask test (module docstring) of each id of ``instance_ids``: ``(H, W)`` tracker masks
    and depth maps of both images, ``X_cam1 = T_0to1 X_cam0``.

    Returns:
        ``(I,)`` residual in pixels (the mean of both directions' ``mask_percentile``; NaN:
        fewer than ``min_points`` co-visible pixels with depth in a direction) and ``(I,)``
        bool moving (residual above ``config.mask_px``).
    """
    if config.mask_px is None:
        raise ValueError("mask_moving_instances needs MovingConfig.mask_px")
    T_0to1 = np.asarray(T_0to1, np.float64)
    T_1to0 = np.linalg.inv(T_0to1)
    residual = np.full(len(instance_ids), np.nan)
    for k, instance_id in enumerate(np.asarray(instance_ids).tolist()):
        directions = [mask_residuals(instance_id, instance0, depth0, instance1, depth1, K,
                                     T_0to1, baseline, config),
                      mask_residuals(instance_id, instance1, depth1, instance0, depth0, K,
                                     T_1to0, baseline, config)]
        if min(len(d) for d in directions) >= config.min_points:
            residual[k] = 0.5 * sum(float(np.percentile(d, config.mask_percentile))
                                    for d in directions)
    with np.errstate(invalid="ignore"):
        moving = residual > config.mask_px
    return residual, moving
