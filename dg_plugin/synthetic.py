"""Synthetic two-view pairs of a dynamic street scene, labelled for matching (``data=points``).

A scene holds static background points (a street-like volume 2-40 m in front of camera 0, rays
that would pass below the road land on it), plus car-sized boxes sampled on their surface: some
drive between t0 and t1 (rigid motion), others are parked. Moving and parked boxes are drawn
from the same distribution and every 3D point gets a random descriptor, so appearance alone
cannot tell moving from static; only geometry can.

A pair is either *temporal* (camera 1 at t1 = t0 + dt, ego motion mostly forward) or *stereo*
(t1 == t0, camera 1 ``stereo_baseline`` metres to the right, nothing moves).

Frames: camera coordinates are x right, y down, z forward; the world frame is camera 0 at t0,
so ``X_cam1 = T_0to1 @ X_world`` holds for static points. Pixels are (x, y), sizes (W, H).

Pair ``i`` of split ``s`` is drawn from its own generator seeded by ``(seed, s, i)``, so pairs
are reproducible one by one and the splits never share a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class SceneConfig:
    """Scene, camera and labelling parameters. Ranges are ``(low, high)``, counts inclusive.

    Attributes:
        image_size: (W, H) of both images in pixels.
        focal_length: focal length in pixels; the principal point is the image centre.
        num_points: mean number of 3D points in a scene (background plus objects).
        num_points_jitter: the count is drawn from ``num_points * [1 - j, 1 + j]``.
        depth_range: depth of background points in camera 0, metres.
        camera_height: height of the cameras above the road, metres.
        num_moving_objects: how many objects drive between t0 and t1 (temporal pairs).
        num_parked_objects: how many objects of the same kind stay put.
        object_point_fraction: 3D points sampled on each object's surface, as a share of
            ``num_points`` (at least 3), so objects keep their weight in small scenes.
        object_depth_range: depth of object centres in camera 0, metres.
        object_translation: distance a moving object travels between t0 and t1, metres.
        object_rotation_deg: largest yaw change of a moving object, degrees.
        stereo_fraction: share of stereo pairs (t0 == t1, nothing moves).
        stereo_baseline: stereo baseline along camera x, metres.
        dt_range: t1 - t0 of temporal pairs, seconds.
        ego_translation: forward ego motion of temporal pairs, metres.
        ego_rotation_deg: largest ego yaw change; pitch and roll stay within a third of it.
        pixel_noise: standard deviation of the keypoint noise, pixels.
        descriptor_dim: descriptor dimension.
        descriptor_noise: norm of the noise added to a point's unit descriptor per observation.
        extra_fraction: unmatched random keypoints added per image, as a share of the visible ones.
        min_depth: points closer than this to a camera (or behind it) are not seen by it, metres.
    """

    image_size: tuple[int, int] = (640, 480)
    focal_length: float = 500.0
    num_points: int = 300
    num_points_jitter: float = 0.4
    depth_range: tuple[float, float] = (2.0, 40.0)
    camera_height: float = 1.5
    num_moving_objects: tuple[int, int] = (1, 4)
    num_parked_objects: tuple[int, int] = (1, 3)
    object_point_fraction: tuple[float, float] = (0.05, 0.12)
    object_depth_range: tuple[float, float] = (5.0, 30.0)
    object_translation: tuple[float, float] = (0.3, 2.0)
    object_rotation_deg: float = 5.0
    stereo_fraction: float = 0.25
    stereo_baseline: float = 0.3
    dt_range: tuple[float, float] = (0.05, 0.3)
    ego_translation: tuple[float, float] = (0.5, 2.0)
    ego_rotation_deg: float = 3.0
    pixel_noise: float = 0.75
    descriptor_dim: int = 256
    descriptor_noise: float = 1.6
    extra_fraction: float = 0.2
    min_depth: float = 0.5

    def __post_init__(self) -> None:
        for name in ("depth_range", "object_depth_range", "object_translation", "dt_range",
                     "ego_translation", "num_moving_objects", "num_parked_objects",
                     "object_point_fraction"):
            low, high = getattr(self, name)
            if low > high or low < 0:
                raise ValueError(f"{name} must be a range 0 <= low <= high, got {(low, high)}")
        if not 0.0 <= self.stereo_fraction <= 1.0:
            raise ValueError(f"stereo_fraction must lie in [0, 1], got {self.stereo_fraction}")
        if self.num_points < 1 or self.descriptor_dim < 1:
            raise ValueError("num_points and descriptor_dim must be positive, got "
                             f"{self.num_points} and {self.descriptor_dim}")
        if min(self.image_size) < 1 or self.focal_length <= 0:
            raise ValueError(f"image_size {self.image_size} and focal_length "
                             f"{self.focal_length} must be positive")


@dataclass(frozen=True)
class Scene:
    """One sampled scene: P 3D points at both timestamps and the two cameras.

    Attributes:
        points_t0: (P, 3) world (= camera 0) coordinates at t0.
        points_t1: (P, 3) world coordinates at t1 (differ from ``points_t0`` on moving objects).
        object_index: (P,) object of each point, -1 for the static background.
        moving: (P,) True where the point's object moved between t0 and t1.
        descriptors: (P, D) unit descriptor of each point.
        K0, K1: (3, 3) intrinsics.
        T_0to1: (4, 4) world -> camera 1.
        t0, t1: timestamps in seconds.
        is_stereo: True for a stereo pair.
    """

    points_t0: np.ndarray
    points_t1: np.ndarray
    object_index: np.ndarray
    moving: np.ndarray
    descriptors: np.ndarray
    K0: np.ndarray
    K1: np.ndarray
    T_0to1: np.ndarray
    t0: float
    t1: float
    is_stereo: bool


@dataclass(frozen=True)
class SyntheticPair:
    """A pair together with the scene it was rendered from (for tests and debugging).

    Attributes:
        pair: the per-pair dict (layout of :mod:`dg_plugin.batching`).
        scene: the scene.
        point_index0: (N,) scene point behind each keypoint of image 0, -1 for extra keypoints.
        point_index1: (M,) the same for image 1.
    """

    pair: dict
    scene: Scene
    point_index0: np.ndarray
    point_index1: np.ndarray


def pair_rng(seed: int, split: str, index: int) -> np.random.Generator:
    """The generator of pair ``index`` of ``split``; distinct for every (seed, split, index)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if index < 0:
        raise ValueError(f"index must be non-negative, got {index}")
    return np.random.default_rng(np.random.SeedSequence([seed, SPLITS.index(split), index]))


def intrinsics(image_size: tuple[int, int], focal_length: float) -> np.ndarray:
    """(3, 3) pinhole matrix with square pixels and the principal point at the image centre."""
    width, height = image_size
    return np.array([[focal_length, 0.0, width / 2.0],
                     [0.0, focal_length, height / 2.0],
                     [0.0, 0.0, 1.0]])


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) rigid transform to (P, 3) points."""
    return points @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, points_cam: np.ndarray) -> np.ndarray:
    """(P, 3) camera coordinates -> (P, 2) pixels (x, y); points need z != 0."""
    homogeneous = points_cam @ K.T
    return homogeneous[:, :2] / homogeneous[:, 2:3]


def _rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Rotation about camera y (yaw), then x (pitch), then z (roll); angles in radians."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    rot_y = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    rot_x = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    rot_z = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return rot_y @ rot_x @ rot_z


def _unit_rows(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True).clip(min=1e-12)


def _background_points(rng: np.random.Generator, count: int, cfg: SceneConfig,
                       K: np.ndarray) -> np.ndarray:
    """Points along random rays of camera 0 (5% beyond the image border), cut by the road."""
    width, height = cfg.image_size
    margin = 0.05
    pixels = np.stack([rng.uniform(-margin * width, (1 + margin) * width, count),
                       rng.uniform(-margin * height, (1 + margin) * height, count)], 1)
    rays = np.concatenate([pixels, np.ones((count, 1))], 1) @ np.linalg.inv(K).T
    depth = rng.uniform(*cfg.depth_range, count)
    # A ray that would end below the road ends on it instead (y is down, the road at +height).
    below_road = rays[:, 1] * depth > cfg.camera_height
    depth[below_road] = cfg.camera_height / rays[below_road, 1]
    return rays * depth[:, None]


def _box_surface(rng: np.random.Generator, count: int, dims: np.ndarray) -> np.ndarray:
    """(count, 3) points uniform on the surface of a centred box with side lengths ``dims``."""
    points = rng.uniform(-0.5, 0.5, (count, 3)) * dims
    face_areas = np.array([dims[1] * dims[2], dims[0] * dims[2], dims[0] * dims[1]])
    axis = rng.choice(3, count, p=face_areas / face_areas.sum())
    side = rng.choice([-0.5, 0.5], count)
    points[np.arange(count), axis] = side * dims[axis]
    return points


def _ego_motion(rng: np.random.Generator, cfg: SceneConfig) -> np.ndarray:
    """(4, 4) world -> camera 1 for a temporal pair: mostly forward, a few degrees of rotation."""
    centre = np.array([rng.normal(0.0, 0.05), rng.normal(0.0, 0.02),
                       rng.uniform(*cfg.ego_translation)])
    max_angle = np.deg2rad(cfg.ego_rotation_deg)
    rotation_cam1_to_world = _rotation(rng.uniform(-max_angle, max_angle),
                                       rng.uniform(-max_angle, max_angle) / 3,
                                       rng.uniform(-max_angle, max_angle) / 3)
    T = np.eye(4)
    T[:3, :3] = rotation_cam1_to_world.T
    T[:3, 3] = -rotation_cam1_to_world.T @ centre
    return T


def sample_scene(rng: np.random.Generator, cfg: SceneConfig) -> Scene:
    """Draw one scene (points, objects, their motion, descriptors, cameras) from ``rng``."""
    K = intrinsics(cfg.image_size, cfg.focal_length)
    is_stereo = bool(rng.random() < cfg.stereo_fraction)
    t0 = float(rng.uniform(0.0, 60.0))
    if is_stereo:
        t1 = t0
        T_0to1 = np.eye(4)
        T_0to1[0, 3] = -cfg.stereo_baseline  # camera 1 sits to the right of camera 0
    else:
        t1 = t0 + float(rng.uniform(*cfg.dt_range))
        T_0to1 = _ego_motion(rng, cfg)

    num_moving = int(rng.integers(cfg.num_moving_objects[0], cfg.num_moving_objects[1] + 1))
    num_parked = int(rng.integers(cfg.num_parked_objects[0], cfg.num_parked_objects[1] + 1))
    width, _ = cfg.image_size
    points_t0, points_t1, object_index, moving = [], [], [], []
    for obj in range(num_moving + num_parked):
        dims = np.array([rng.uniform(3.5, 5.0), rng.uniform(1.4, 1.8), rng.uniform(1.6, 2.0)])
        depth = rng.uniform(*cfg.object_depth_range)
        lateral = (rng.uniform(0.05, 0.95) * width - K[0, 2]) * depth / K[0, 0]
        centre = np.array([lateral, cfg.camera_height - dims[1] / 2, depth])
        heading = _rotation(rng.uniform(0.0, 2 * np.pi))
        count = max(int(round(cfg.num_points * rng.uniform(*cfg.object_point_fraction))), 3)
        local = _box_surface(rng, count, dims)
        at_t0 = local @ heading.T + centre
        # Objects are drawn the same way whether they will drive or not (appearance can't tell).
        drives = obj < num_moving and not is_stereo
        if drives:
            max_yaw = np.deg2rad(cfg.object_rotation_deg)
            turn = _rotation(rng.uniform(-max_yaw, max_yaw))
            direction = heading[:, 0] * rng.choice([-1.0, 1.0])
            shift = direction * rng.uniform(*cfg.object_translation)
            at_t1 = (at_t0 - centre) @ turn.T + centre + shift
        else:
            at_t1 = at_t0
        points_t0.append(at_t0)
        points_t1.append(at_t1)
        object_index.append(np.full(count, obj))
        moving.append(np.full(count, drives))

    num_object_points = sum(len(p) for p in points_t0)
    jitter = rng.uniform(1 - cfg.num_points_jitter, 1 + cfg.num_points_jitter)
    num_background = max(int(round(cfg.num_points * jitter)) - num_object_points, 0)
    background = _background_points(rng, num_background, cfg, K)
    points_t0 = np.concatenate([background, *points_t0]) if points_t0 else background
    points_t1 = np.concatenate([background, *points_t1]) if points_t1 else background
    object_index = np.concatenate([np.full(num_background, -1), *object_index])
    moving = np.concatenate([np.zeros(num_background, bool), *moving])
    descriptors = _unit_rows(rng.standard_normal((len(points_t0), cfg.descriptor_dim)))
    return Scene(points_t0=points_t0, points_t1=points_t1, object_index=object_index,
                 moving=moving, descriptors=descriptors, K0=K, K1=K.copy(), T_0to1=T_0to1,
                 t0=t0, t1=t1, is_stereo=is_stereo)


def _visible(points_cam: np.ndarray, K: np.ndarray, cfg: SceneConfig) -> tuple[np.ndarray,
                                                                                np.ndarray]:
    """Pixels (P, 2) and visibility (P,): in front of the camera and inside the image."""
    width, height = cfg.image_size
    in_front = points_cam[:, 2] > cfg.min_depth
    safe = points_cam.copy()
    safe[~in_front, 2] = 1.0
    pixels = project(K, safe)
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < width)
              & (pixels[:, 1] >= 0) & (pixels[:, 1] < height))
    return pixels, in_front & inside


def _observe(rng: np.random.Generator, scene: Scene, points_cam: np.ndarray, K: np.ndarray,
             cfg: SceneConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy keypoints, descriptors and point indices of one image, extras added, shuffled."""
    width, height = cfg.image_size
    pixels, visible = _visible(points_cam, K, cfg)
    point_index = np.flatnonzero(visible)
    keypoints = pixels[point_index] + rng.normal(0.0, cfg.pixel_noise, (len(point_index), 2))
    noise = rng.standard_normal((len(point_index), cfg.descriptor_dim))
    descriptors = (scene.descriptors[point_index]
                   + noise * cfg.descriptor_noise / np.sqrt(cfg.descriptor_dim))
    num_extra = int(round(cfg.extra_fraction * len(point_index)))
    extra_keypoints = rng.uniform((0.0, 0.0), (width, height), (num_extra, 2))
    extra_descriptors = rng.standard_normal((num_extra, cfg.descriptor_dim))
    keypoints = np.concatenate([keypoints, extra_keypoints])
    descriptors = _unit_rows(np.concatenate([descriptors, extra_descriptors]))
    point_index = np.concatenate([point_index, np.full(num_extra, -1)])
    order = rng.permutation(len(point_index))
    # Noise may push a keypoint just past the border; detectors never report those.
    keypoints = keypoints[order].clip((0.0, 0.0), (width - 1e-3, height - 1e-3))
    return keypoints, descriptors[order], point_index[order]


def _gt_matches(point_index: np.ndarray, point_index_other: np.ndarray, moving: np.ndarray,
                num_points: int) -> np.ndarray:
    """Index of each keypoint's counterpart in the other image; -1 if none or moving."""
    position_other = np.full(num_points + 1, -1)  # slot num_points absorbs extra keypoints (-1)
    seen = point_index_other >= 0
    position_other[point_index_other[seen]] = np.flatnonzero(seen)
    matches = position_other[point_index]
    matches[(point_index < 0) | moving[point_index.clip(min=0)]] = -1
    return matches


def render_pair(rng: np.random.Generator, scene: Scene, cfg: SceneConfig,
                name: str = "") -> SyntheticPair:
    """Observe ``scene`` from both cameras and label the keypoints.

    Args:
        rng: generator for the observation noise, extra keypoints and order.
        scene: the scene.
        cfg: the config the scene was drawn with.
        name: stored as ``pair["name"]``.

    Returns:
        The pair (torch tensors, float32 / long / bool) and the keypoint -> point indices.
    """
    points_cam1 = transform_points(scene.T_0to1, scene.points_t1)
    keypoints0, descriptors0, point_index0 = _observe(rng, scene, scene.points_t0, scene.K0, cfg)
    keypoints1, descriptors1, point_index1 = _observe(rng, scene, points_cam1, scene.K1, cfg)
    num_points = len(scene.points_t0)
    moving_point = scene.moving
    moving0 = (point_index0 >= 0) & moving_point[point_index0.clip(min=0)]
    moving1 = (point_index1 >= 0) & moving_point[point_index1.clip(min=0)]
    size = torch.tensor(cfg.image_size, dtype=torch.float32)
    pair = {
        "name": name,
        "keypoints0": torch.from_numpy(keypoints0).float(),
        "keypoints1": torch.from_numpy(keypoints1).float(),
        "descriptors0": torch.from_numpy(descriptors0).float(),
        "descriptors1": torch.from_numpy(descriptors1).float(),
        "image_size0": size,
        "image_size1": size.clone(),
        "t0": torch.tensor(scene.t0, dtype=torch.float32),
        "t1": torch.tensor(scene.t1, dtype=torch.float32),
        "K0": torch.from_numpy(scene.K0).float(),
        "K1": torch.from_numpy(scene.K1).float(),
        "T_0to1": torch.from_numpy(scene.T_0to1).float(),
        "gt_matches0": torch.from_numpy(
            _gt_matches(point_index0, point_index1, moving_point, num_points)).long(),
        "gt_matches1": torch.from_numpy(
            _gt_matches(point_index1, point_index0, moving_point, num_points)).long(),
        "moving0": torch.from_numpy(moving0),
        "moving1": torch.from_numpy(moving1),
    }
    return SyntheticPair(pair=pair, scene=scene, point_index0=point_index0,
                         point_index1=point_index1)


def generate_pair_with_scene(seed: int, split: str, index: int,
                             cfg: SceneConfig | None = None) -> SyntheticPair:
    """Pair ``index`` of ``split`` with its scene and point indices (deterministic)."""
    cfg = cfg or SceneConfig()
    rng = pair_rng(seed, split, index)
    scene = sample_scene(rng, cfg)
    return render_pair(rng, scene, cfg, name=f"points/{split}/{index:06d}")


def generate_pair(seed: int, split: str, index: int, cfg: SceneConfig | None = None
                  ) -> dict[str, Tensor | str]:
    """Pair ``index`` of ``split`` as a per-pair dict (deterministic in all arguments)."""
    return generate_pair_with_scene(seed, split, index, cfg).pair
