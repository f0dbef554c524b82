"""Pseudo-label pipeline: projection labels, Chamfer motion test, pairs, files, quality report.

The test street is rendered here by a tiny numpy ray caster, independent of the library: a
textured road, two facades and an end wall, a parked car (instance 1) and an oncoming car
(instance 2, 20 m/s) as boxes; the stereo camera drives +z at 10 m/s, 10 fps, with a little
sway. Ground truth correspondences come from casting the keypoint's own ray, carrying the hit
point with its car and casting back from the other camera (occlusion) -- not from depth maps.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial import cKDTree

from dg_plugin import labels
from dg_plugin.depth import GroundTruthDepth, SGBMDepth, SGBMParams
from dg_plugin.labels import pipeline
from dg_plugin.labels.pairs import Pair
from dg_plugin.labels.projection import project_labels

# Scene -----------------------------------------------------------------------------------------

WIDTH, HEIGHT, FOCAL, BASELINE = 320, 240, 300.0, 0.6
K_TEST = np.array([[FOCAL, 0, (WIDTH - 1) / 2], [0, FOCAL, (HEIGHT - 1) / 2], [0, 0, 1.0]])
PLANES = ((1, 1.6), (0, -8.0), (0, 8.0), (2, 45.0))  # (axis, value): road, facades, end wall
SGBM_TEST = SGBMDepth(SGBMParams(num_disparities=64))  # 320 px wide: keep the dead band small
_TABLE = np.random.default_rng(7).random(1 << 16)


def _hash(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray) -> np.ndarray:
    h = (ix.astype(np.uint64) * np.uint64(0x9E3779B1) + iy.astype(np.uint64) *
         np.uint64(0x85EBCA77) + iz.astype(np.uint64) * np.uint64(0xC2B2AE3D))
    h ^= h >> np.uint64(15)
    h *= np.uint64(0x2C1B3C6D)
    h ^= h >> np.uint64(12)
    return _TABLE[(h & np.uint64(0xFFFF)).astype(np.int64)]


def _value_noise(points: np.ndarray, scale: float) -> np.ndarray:
    q = points / scale
    cell = np.floor(q)
    f = q - cell
    f = f * f * (3 - 2 * f)
    cell = cell.astype(np.int64)
    out = np.zeros(len(points))
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                weight = ((f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) *
                          (f[:, 2] if dz else 1 - f[:, 2]))
                out += weight * _hash(cell[:, 0] + dx, cell[:, 1] + dy, cell[:, 2] + dz)
    return out


def _texture(points: np.ndarray) -> np.ndarray:
    """Solid value noise, three octaves, grey 20..235."""
    return 20 + 215 * (0.5 * _value_noise(points, 0.5) + 0.35 * _value_noise(points, 0.15) +
                       0.15 * _value_noise(points, 0.06))


@dataclass
class Box:
    instance_id: int
    half_size: np.ndarray
    centre0: np.ndarray  # world, t = 0
    velocity: np.ndarray  # m/s

    def centre(self, t: float) -> np.ndarray:
        return self.centre0 + self.velocity * t


def cast(origin: np.ndarray, dirs: np.ndarray, boxes: list[Box], t: float):
    """Rays ``origin + s dirs`` (dirs with unit camera z, so s is z-depth) -> s, surface id
    (0 static), hit points, texture coordinates (object-local on cars)."""
    best = np.full(len(dirs), np.inf)
    surface = np.zeros(len(dirs), np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, value in PLANES:
            s = (value - origin[axis]) / dirs[:, axis]
            s[~(s > 1e-6)] = np.inf
            closer = s < best
            best[closer], surface[closer] = s[closer], 0
        for box in boxes:
            o = origin - box.centre(t)
            t1, t2 = (-box.half_size - o) / dirs, (box.half_size - o) / dirs
            near = np.nanmax(np.minimum(t1, t2), 1)
            far = np.nanmin(np.maximum(t1, t2), 1)
            s = np.where((far >= near) & (near > 1e-6), near, np.inf)
            closer = s < best
            best[closer], surface[closer] = s[closer], box.instance_id
    points = origin + best[:, None] * dirs
    coords = points.copy()
    for box in boxes:
        on = surface == box.instance_id
        coords[on] = points[on] - box.centre(t) + 100.0 * box.instance_id
    return best, surface, points, coords


def pixel_rays(T_world_cam: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    dx = (pixels[:, 0:1] - K_TEST[0, 2]) / K_TEST[0, 0]
    dy = (pixels[:, 1:2] - K_TEST[1, 2]) / K_TEST[1, 1]
    R = T_world_cam[:3, :3]
    return dx * R[:, 0] + dy * R[:, 1] + R[:, 2]


def render(T_world_cam: np.ndarray, boxes: list[Box], t: float, supersample: int = 2):
    """-> image (H, W) uint8 (supersampled), z-depth (H, W) float32, instance (H, W) int32."""
    xs, ys = np.meshgrid(np.arange(WIDTH, dtype=float), np.arange(HEIGHT, dtype=float))
    centre = np.stack([xs.ravel(), ys.ravel()], 1)
    origin = T_world_cam[:3, 3]
    depth, surface, _, _ = cast(origin, pixel_rays(T_world_cam, centre), boxes, t)
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    image = np.zeros(len(centre))
    for ox in offsets:
        for oy in offsets:
            image += _texture(cast(origin, pixel_rays(T_world_cam, centre + [ox, oy]), boxes,
                                   t)[3])
    image /= supersample ** 2
    shape = (HEIGHT, WIDTH)
    return (np.clip(image, 0, 255).round().astype(np.uint8).reshape(shape),
            depth.astype(np.float32).reshape(shape), surface.astype(np.int32).reshape(shape))


def translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


@dataclass(frozen=True)
class InstanceInfo:
    id: int
    cls: str
    is_moving: bool


@dataclass
class Frame:
    index: int
    timestamp: float
    image_left: np.ndarray
    image_right: np.ndarray
    depth: np.ndarray
    depth_right: np.ndarray
    instance: np.ndarray
    semantic: np.ndarray
    T_world_cam: np.ndarray | None
    instance_poses: dict


class StreetScene:
    """The test street (module docstring); frames render on first use and are kept."""

    def __init__(self, num_frames: int = 5, missing_pose: tuple[int, ...] = ()) -> None:
        self.K, self.baseline, self.image_size = K_TEST.copy(), BASELINE, (WIDTH, HEIGHT)
        self.num_frames, self.fps, self.name = num_frames, 10.0, "street"
        self.missing_pose = missing_pose
        half = np.array([1.0, 0.75, 2.25])
        self.boxes = [Box(1, half, np.array([-4.0, 0.85, 11.0]), np.zeros(3)),
                      Box(2, half, np.array([2.5, 0.85, 19.0]), np.array([0.0, 0.0, -20.0]))]
        self.instances = {1: InstanceInfo(1, "car", False), 2: InstanceInfo(2, "car", True)}
        self._frames: dict[int, Frame] = {}

    def pose(self, i: int) -> np.ndarray:
        return translation(0.3 * np.sin(i), 0.0, i)

    def frame(self, i: int) -> Frame:
        if i not in self._frames:
            t, pose = i / self.fps, self.pose(i)
            left, depth, instance = render(pose, self.boxes, t)
            right, depth_right, _ = render(pose @ translation(self.baseline, 0, 0), self.boxes, t)
            self._frames[i] = Frame(
                i, t, left, right, depth, depth_right, instance, (instance > 0).astype(np.int32),
                None if i in self.missing_pose else pose,
                {b.instance_id: translation(*b.centre(t)) for b in self.boxes})
        return self._frames[i]


@functools.lru_cache(maxsize=None)
def street_scene() -> StreetScene:
    """One rendered street shared by the test modules (rendering is the slow part)."""
    scene = StreetScene()
    for i in range(scene.num_frames):
        scene.frame(i)
    return scene


def true_labels(scene: StreetScene, pair: Pair, keypoints0: np.ndarray, keypoints1: np.ndarray,
                match_px: float = 3.0) -> dict[str, np.ndarray]:
    """Ray-cast truth: a match is a mutual nearest keypoint within ``match_px`` of the keypoint's
    true position in the other image; -1 if there is none, it is out of view or occluded, or it
    lies on the moving car in a temporal pair; -2 for the partners of removed matches."""
    frames = (scene.frame(pair.index0), scene.frame(pair.index1))
    stereo = pair.kind == "stereo"
    poses = [scene.pose(pair.index0), scene.pose(pair.index1)]
    if stereo:
        poses[1] = poses[0] @ translation(scene.baseline, 0, 0)
    times = [frames[0].timestamp, frames[1].timestamp]
    keypoints = [np.asarray(keypoints0, float), np.asarray(keypoints1, float)]
    nearest, on_moving = [], []
    for a, b in ((0, 1), (1, 0)):
        _, surface, points, _ = cast(poses[a][:3, 3], pixel_rays(poses[a], keypoints[a]),
                                     scene.boxes, times[a])
        for box in scene.boxes:
            points[surface == box.instance_id] += box.centre(times[b]) - box.centre(times[a])
        cam = (points - poses[b][:3, 3]) @ poses[b][:3, :3]
        z = cam[:, 2]
        uv = cam[:, :2] / z[:, None] * FOCAL + K_TEST[:2, 2]
        inside = ((z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= WIDTH - 0.5) &
                  (uv[:, 1] >= -0.5) & (uv[:, 1] <= HEIGHT - 0.5))
        seen = cast(poses[b][:3, 3], pixel_rays(poses[b], uv), scene.boxes, times[b])[0]
        visible = inside & (np.abs(seen - z) < 0.01 * z)
        distance, index = cKDTree(keypoints[b]).query(np.where(visible[:, None], uv, 0.0))
        nearest.append(np.where(visible & (distance <= match_px), index, -1))
        on_moving.append(np.zeros(len(surface), bool) if stereo else surface == 2)
    out = {}
    for a, b in ((0, 1), (1, 0)):
        gt = np.full(len(keypoints[a]), -2)
        gt[nearest[a] < 0] = -1
        mutual = nearest[a] >= 0
        mutual[mutual] = nearest[b][nearest[a][mutual]] == np.flatnonzero(mutual)
        gt[mutual] = nearest[a][mutual]
        partner_moving = np.zeros(len(gt), bool)
        partner_moving[mutual] = on_moving[b][nearest[a][mutual]]
        gt[on_moving[a]] = -1
        gt[~on_moving[a] & partner_moving] = -2
        out[f"gt_matches{a}"], out[f"moving_gt{a}"] = gt, on_moving[a]
    return out


def sift(image: np.ndarray) -> dict[str, np.ndarray]:
    """OpenCV SIFT without torch, so that spawned workers start quickly."""
    import cv2

    keypoints, descriptors = cv2.SIFT_create(nfeatures=1024).detectAndCompute(image, None)
    return {"keypoints": np.array([k.pt for k in keypoints], np.float32).reshape(-1, 2),
            "descriptors": descriptors.astype(np.float32),
            "keypoint_scores": np.array([k.response for k in keypoints], np.float32)}


PAIRS = [Pair(0, 2), Pair(0, 4), Pair(1, 3), Pair(2, 4), Pair(0, 0, "stereo"),
         Pair(2, 2, "stereo")]
CONFIG = labels.LabelConfig()  # Chamfer test: see test_chamfer_detects_only_the_moving_car


@pytest.fixture(scope="module")
def scene() -> StreetScene:
    return street_scene()


@pytest.fixture(scope="module")
def sift_1024():
    from dg_plugin.features import extract

    return functools.partial(extract, features="sift", max_keypoints=1024)


# Projection labels -----------------------------------------------------------------------------

def _plane_keypoints():
    """A fronto-parallel plane at z = 10 m, camera 1 moved 1 m right: x shifts by -30 px."""
    depth = np.full((HEIGHT, WIDTH), 10.0, np.float32)
    kp0 = np.array([[100.0, 100.0], [200.0, 120.0], [10.0, 50.0], [150.0, 200.0], [250.0, 60.0]])
    kp1 = np.array([[70.5, 100.0],  # partner of 0 (0.5 px off)
                    [160.0, 120.0],  # 10 px from where keypoint 1 lands: unlabelled
                    [180.0, 200.0],  # 60 px from keypoint 3's landing point: non-matchable
                    [221.0, 61.0]])  # partner of 4
    T_0to1 = translation(-1.0, 0.0, 0.0)
    return kp0, kp1, depth, T_0to1


def test_projection_labels_on_a_plane_match_hand_computed():
    kp0, kp1, depth, T_0to1 = _plane_keypoints()
    gt0, gt1 = project_labels(kp0, kp1, depth, depth, K_TEST, K_TEST, T_0to1, (WIDTH, HEIGHT),
                              (WIDTH, HEIGHT))
    # Keypoint 2 lands at x = -20, outside image 1; keypoint 3 lands at (120, 200), 60 px from
    # the nearest keypoint of image 1, which lands back at (210, 200), 60 px from keypoint 3.
    np.testing.assert_array_equal(gt0, [0, -2, -1, -1, 3])
    np.testing.assert_array_equal(gt1, [0, -2, -1, 4])


@pytest.mark.parametrize("bad", [np.nan, 0.0, np.inf, -3.0])
def test_invalid_depth_leaves_keypoints_unlabelled(bad):
    kp0, kp1, depth, T_0to1 = _plane_keypoints()
    depth0 = depth.copy()
    depth0[100, 100] = bad  # under keypoint 0 of image 0
    depth1 = depth.copy()
    depth1[61, 221] = bad  # under keypoint 3 of image 1
    gt0, gt1 = project_labels(kp0, kp1, depth0, depth1, K_TEST, K_TEST, T_0to1, (WIDTH, HEIGHT),
                              (WIDTH, HEIGHT))
    assert gt0[0] == -2 and gt1[3] == -2
    # Their partners lose the mutual match and are not claimed non-matchable either.
    assert gt1[0] == -2 and gt0[4] == -2
    assert gt0[2] == -1  # the rest is untouched


def test_all_nan_depth_and_empty_keypoints_are_fine():
    kp0, kp1, depth, T_0to1 = _plane_keypoints()
    nan = np.full_like(depth, np.nan)
    gt0, gt1 = project_labels(kp0, kp1, nan, nan, K_TEST, K_TEST, T_0to1, (WIDTH, HEIGHT),
                              (WIDTH, HEIGHT))
    assert (gt0 == -2).all() and (gt1 == -2).all()
    gt0, gt1 = project_labels(kp0, np.zeros((0, 2)), depth, depth, K_TEST, K_TEST, T_0to1,
                              (WIDTH, HEIGHT), (WIDTH, HEIGHT))
    np.testing.assert_array_equal(gt0, [-1] * len(kp0))
    assert gt1.shape == (0,)


@pytest.mark.parametrize("source", ["gt", "sgbm"])
def test_labels_agree_with_ray_cast_truth(scene, sift_1024, source):
    """Measured on this street (6 pairs, ~1000 SIFT keypoints each): match precision 0.998 with
    either depth, recall 0.999 (exact depth) / 0.84 (SGBM), -1 labels truly non-matchable
    0.999 / 0.96. The thresholds leave room for OpenCV versions; a wrong transform direction,
    a flipped stereo baseline or a non-mutual rule drops precision far below them."""
    depth_source = GroundTruthDepth() if source == "gt" else SGBM_TEST
    cache = pipeline.FrameCache(scene, sift_1024, depth_source)
    computed = [labels.compute_pair_labels(scene, p, sift_1024, depth_source, CONFIG, cache)
                for p in PAIRS]
    truths = [true_labels(scene, p, c["keypoints0"], c["keypoints1"])
              for p, c in zip(PAIRS, computed)]
    quality = labels.label_quality(computed, truths)
    assert quality["counts"]["label_matches"] > 1500
    assert quality["match_precision"] >= 0.97
    assert quality["match_recall"] >= (0.95 if source == "gt" else 0.7)
    assert quality["nonmatchable_precision"] >= 0.9
    assert quality["moving_recall"] == 1.0


# Moving objects --------------------------------------------------------------------------------

def test_chamfer_detects_only_the_moving_car(scene):
    """Default test (co-visible 75th percentile, 0.3 m), measured here: with exact depth the
    parked car gives 0.04-0.05 m and the oncoming car (4-8 m displacement) 2.7-6.1 m on every
    pair; with SGBM the parked car gives 0.19 m on pair (2, 4) but 0.6-1.4 m on the pairs
    with frames 0 and 1, where it sits in or beside SGBM's dead left band (no valid disparity
    search there), so SGBM is only checked on the pair where the car is outside that band."""
    config = labels.MovingConfig()
    for pair in PAIRS[:4]:
        f0, f1 = scene.frame(pair.index0), scene.frame(pair.index1)
        result = labels.detect_moving_instances(f0.instance, f0.depth, f0.T_world_cam,
                                                f1.instance, f1.depth, f1.T_world_cam, scene.K,
                                                config)
        np.testing.assert_array_equal(result.instance_ids, [1, 2])
        np.testing.assert_array_equal(result.moving, [False, True])
        assert result.chamfer[0] < 0.1 and result.chamfer[1] > 2.0
    f0, f1 = scene.frame(2), scene.frame(4)
    result = labels.detect_moving_instances(
        f0.instance, SGBM_TEST(f0, scene.K, scene.baseline), f0.T_world_cam, f1.instance,
        SGBM_TEST(f1, scene.K, scene.baseline), f1.T_world_cam, scene.K, config)
    np.testing.assert_array_equal(result.moving, [False, True])
    assert result.chamfer[0] < config.threshold < 2.0 < result.chamfer[1]


def test_paper_mean_chamfer_is_diluted_by_partial_views(scene):
    """The paper's statistic (mean over all points, no co-visibility) gives the parked car
    0.11-0.37 m with exact depth (faces seen in one frame only); the co-visible 75th
    percentile gives it under 0.1 m, well below the default 0.3 m threshold."""
    paper = labels.MovingConfig(threshold=5.0, percentile=None, covisible=False, max_depth=None)
    f0, f1 = scene.frame(0), scene.frame(4)
    mean = labels.detect_moving_instances(f0.instance, f0.depth, f0.T_world_cam, f1.instance,
                                          f1.depth, f1.T_world_cam, scene.K, paper)
    refined = labels.detect_moving_instances(f0.instance, f0.depth, f0.T_world_cam, f1.instance,
                                             f1.depth, f1.T_world_cam, scene.K)
    assert mean.chamfer[0] > 0.3 and refined.chamfer[0] < 0.1
    # 0.2 s apart the oncoming car moves 4 m: the paper's 5 m (meant for pairs seconds apart)
    # misses it, the default catches it.
    f1 = scene.frame(2)
    mean = labels.detect_moving_instances(f0.instance, f0.depth, f0.T_world_cam, f1.instance,
                                          f1.depth, f1.T_world_cam, scene.K, paper)
    refined = labels.detect_moving_instances(f0.instance, f0.depth, f0.T_world_cam, f1.instance,
                                             f1.depth, f1.T_world_cam, scene.K)
    assert not mean.moving[1] and refined.moving[1]


def test_instances_beyond_the_decision_range_are_undecided(scene):
    f0, f1 = scene.frame(2), scene.frame(4)
    near = labels.MovingConfig(max_depth=5.0)  # both cars are farther than 5 m
    result = labels.detect_moving_instances(f0.instance, f0.depth, f0.T_world_cam, f1.instance,
                                            f1.depth, f1.T_world_cam, scene.K, near)
    np.testing.assert_array_equal(result.undecided, [True, True])
    assert not result.moving.any() and np.isnan(result.chamfer).all()


def test_chamfer_distance_of_a_shifted_cloud_is_hand_computed():
    points = np.random.default_rng(0).random((200, 3)) * [0.001, 10.0, 10.0]  # a thin sheet
    assert labels.chamfer_distance(points, points) == 0.0
    assert labels.chamfer_distance(points, points + [2.0, 0, 0]) == pytest.approx(2.0, abs=0.01)


def test_moving_keypoints_are_non_matchable_in_temporal_pairs(scene):
    label = labels.compute_pair_labels(scene, Pair(2, 4), sift, SGBM_TEST, CONFIG)
    for side in "01":
        on_moving_car = label[f"instance{side}"] == 2
        assert on_moving_car.sum() > 10
        np.testing.assert_array_equal(label[f"moving{side}"], on_moving_car)
        np.testing.assert_array_equal(label[f"moving_gt{side}"], on_moving_car)
        assert (label[f"gt_matches{side}"][on_moving_car] == -1).all()
    # The parked car keeps its matches (exact depth: SGBM has none in the left band it sits in).
    label = labels.compute_pair_labels(scene, Pair(2, 4), sift, GroundTruthDepth(), CONFIG)
    assert not label["moving0"][label["instance0"] == 1].any()
    assert (label["gt_matches0"][label["instance0"] == 1] >= 0).sum() > 5


def test_stereo_pairs_keep_everything_matchable(scene):
    pair = Pair(4, 4, "stereo")
    label = labels.compute_pair_labels(scene, pair, sift, SGBM_TEST, CONFIG)
    assert not label["moving0"].any() and not label["moving1"].any()
    assert not label["moving_gt0"].any() and bool(label["has_moving_gt"])
    assert float(label["t0"]) == float(label["t1"])
    np.testing.assert_allclose(label["T_0to1"], translation(-BASELINE, 0, 0))
    # Exactly the projection labels: no motion exclusion at Δt = 0 ...
    depth0 = SGBM_TEST(scene.frame(4), scene.K, scene.baseline)
    from dg_plugin.depth import warp_depth_left_to_right

    depth1 = warp_depth_left_to_right(depth0, FOCAL, BASELINE)
    gt0, gt1 = project_labels(label["keypoints0"], label["keypoints1"], depth0, depth1, K_TEST,
                              K_TEST, label["T_0to1"], (WIDTH, HEIGHT), (WIDTH, HEIGHT))
    np.testing.assert_array_equal(label["gt_matches0"], gt0)
    np.testing.assert_array_equal(label["gt_matches1"], gt1)
    # ... so the moving car is matched between left and right.
    assert (label["gt_matches0"][label["instance0"] == 2] >= 0).sum() > 5


# Pairs -----------------------------------------------------------------------------------------

def test_temporal_pairs_take_every_stride_th_frame_within_max_dt(scene):
    pairs, stats = labels.temporal_pairs(scene, stride=2, min_covisible=10,
                                         depth_source=GroundTruthDepth())
    assert pairs == [Pair(0, 2), Pair(0, 4), Pair(1, 3), Pair(2, 4)]
    pairs, _ = labels.temporal_pairs(scene, stride=2, min_covisible=10, max_dt=0.25,
                                     depth_source=GroundTruthDepth())
    assert pairs == [Pair(0, 2), Pair(1, 3), Pair(2, 4)]
    assert stats["frames_without_pose"] == 0


def test_temporal_pairs_need_co_visible_points(scene):
    landmarks = {0: range(0, 30), 1: range(25, 60), 2: range(5, 20), 3: range(100, 120),
                 4: range(0, 9)}
    pairs, _ = labels.temporal_pairs(scene, stride=1, min_covisible=10, landmarks=landmarks)
    # shared: (0,1) 5, (0,2) 15, (0,4) 9, (1,2) 0, (2,4) 4, others 0
    assert pairs == [Pair(0, 2)]


def test_frame_without_pose_is_skipped_and_counted(tmp_path):
    base = street_scene()
    scene = StreetScene(missing_pose=(2,))
    scene._frames = {i: Frame(**{**f.__dict__, "T_world_cam": None if i == 2 else f.T_world_cam})
                     for i, f in base._frames.items()}
    pairs, stats = labels.temporal_pairs(scene, stride=2, depth_source=GroundTruthDepth())
    assert stats["frames_without_pose"] == 1
    assert pairs == [Pair(0, 4), Pair(1, 3)]
    summary = labels.make_pair_labels(scene, [Pair(0, 2), Pair(1, 3), Pair(2, 2, "stereo")],
                                      tmp_path, sift, depth_source=SGBM_TEST, progress=False)
    assert summary["skipped_no_pose"] == 1 and summary["written"] == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stereo_000002_000002.npz",
                                                          "temporal_000001_000003.npz"]


# Files -----------------------------------------------------------------------------------------

def _assert_same_files(dir_a, dir_b):
    names = sorted(p.name for p in dir_a.iterdir())
    assert names == sorted(p.name for p in dir_b.iterdir())
    for name in names:
        a, b = labels.load_pair_arrays(dir_a / name), labels.load_pair_arrays(dir_b / name)
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}:{key}")


def test_interrupted_run_resumes_to_the_same_files(scene, tmp_path, monkeypatch):
    reference, resumed = tmp_path / "reference", tmp_path / "resumed"
    labels.make_pair_labels(scene, PAIRS, reference, sift, depth_source=SGBM_TEST,
                            config=CONFIG, progress=False)
    assert len(list(reference.iterdir())) == len(PAIRS)

    real_savez, calls = np.savez, []

    def savez_crashing_on_third(handle, **arrays):
        calls.append(1)
        if len(calls) == 3:
            handle.write(b"PK\x03\x04 half a zip")  # a partial write, then the crash
            raise KeyboardInterrupt
        real_savez(handle, **arrays)

    monkeypatch.setattr(np, "savez", savez_crashing_on_third)
    with pytest.raises(KeyboardInterrupt):
        labels.make_pair_labels(scene, PAIRS, resumed, sift, depth_source=SGBM_TEST,
                                config=CONFIG, progress=False)
    assert sorted(p.name for p in resumed.iterdir()) == sorted(f"{p.name}.npz"
                                                               for p in PAIRS[:2])
    monkeypatch.setattr(np, "savez", real_savez)

    # A run killed mid-write (no handler ran) leaves its temporary file behind.
    stale = resumed / f".{PAIRS[2].name}.npz.abc123.tmp"
    stale.write_bytes(b"partial")
    summary = labels.make_pair_labels(scene, PAIRS + PAIRS[:1], resumed, sift,
                                      depth_source=SGBM_TEST, config=CONFIG, progress=False)
    assert summary == {"pairs": len(PAIRS), "existing": 2, "written": len(PAIRS) - 2,
                       "skipped_no_pose": 0}
    assert not stale.exists()
    _assert_same_files(reference, resumed)
    assert labels.make_pair_labels(scene, PAIRS, resumed, sift, depth_source=SGBM_TEST,
                                   config=CONFIG, progress=False)["written"] == 0


def test_spawned_workers_write_the_same_files(scene, tmp_path):
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    pairs = PAIRS[:2] + PAIRS[4:5]
    labels.make_pair_labels(scene, pairs, serial, sift, num_workers=0, depth_source=SGBM_TEST,
                            config=CONFIG, progress=False)
    summary = labels.make_pair_labels(scene, pairs, parallel, sift, num_workers=2,
                                      depth_source=SGBM_TEST, config=CONFIG, progress=False)
    assert summary["written"] == len(pairs)
    _assert_same_files(serial, parallel)


def test_load_pair_gives_the_batching_layout(scene, tmp_path):
    import torch

    from dg_plugin.batching import collate_pairs

    labels.make_pair_labels(scene, [Pair(0, 2), Pair(0, 0, "stereo")], tmp_path, sift,
                            depth_source=SGBM_TEST, config=CONFIG, progress=False)
    arrays = labels.load_pair_arrays(tmp_path / "temporal_000000_000002.npz")
    assert set(labels.NPZ_KEYS) <= set(arrays)
    pair = labels.load_pair(tmp_path / "temporal_000000_000002.npz")
    assert pair["moving_source"] == "gt"
    assert torch.equal(pair["moving0"], torch.from_numpy(arrays["moving_gt0"]))
    assert pair["keypoints0"].dtype == torch.float32 and pair["gt_matches0"].dtype == torch.long
    assert pair["keypoints0"].shape == (len(arrays["keypoints0"]), 2)
    assert torch.equal(pair["image_size0"], torch.tensor([WIDTH, HEIGHT], dtype=torch.float32))
    # X_cam1 = T_0to1 X_cam0: the camera centre of frame 2 is at the origin of camera 1.
    centre2 = torch.from_numpy(np.linalg.inv(scene.pose(0)) @ scene.pose(2)[:, 3]).float()
    assert torch.allclose(pair["T_0to1"] @ centre2, torch.tensor([0, 0, 0, 1.0]), atol=1e-5)
    matched = pair["gt_matches0"] >= 0
    assert torch.equal(pair["gt_matches1"][pair["gt_matches0"][matched]],
                       torch.nonzero(matched).flatten())
    piped = labels.load_pair(tmp_path / "temporal_000000_000002.npz", moving="pipeline")
    assert torch.equal(piped["moving0"], torch.from_numpy(arrays["moving0"]))
    batch = collate_pairs([pair, labels.load_pair(tmp_path / "stereo_000000_000000.npz")])
    assert batch["ptr0"][-1] == batch["keypoints0"].shape[0] and batch["t0"].shape == (2,)


# Quality report --------------------------------------------------------------------------------

def test_quality_report_is_json_and_separates_depth_sources(scene):
    # Pair (2, 4): the parked car is outside SGBM's dead band (test_chamfer_detects_...).
    report = labels.evaluate_labels(scene, PAIRS[3:5], sift,
                                    {"gt": GroundTruthDepth(), "sgbm": SGBM_TEST}, CONFIG)
    report = json.loads(json.dumps(report))
    assert set(report) == {"gt", "sgbm"}
    for quality in report.values():
        assert quality["num_pairs"] == 2
        assert quality["match_precision"] >= 0.97
        assert quality["moving_instance_precision"] == 1.0
        assert quality["moving_instance_recall"] == 1.0
        assert quality["moving_instance_recall_all"] == 1.0
        assert quality["instance_decided_share"] == 1.0
    assert report["gt"]["match_recall"] > report["sgbm"]["match_recall"]


def test_label_quality_counts_hand_made_pairs():
    label = {"gt_matches0": np.array([1, 0, -1, -2]), "gt_matches1": np.array([1, 0, -1]),
             "moving0": np.array([0, 0, 1, 0], bool), "moving1": np.zeros(3, bool)}
    truth = {"gt_matches0": np.array([1, 2, -1, -1]), "gt_matches1": np.array([-2, 0, 1]),
             "moving_gt0": np.array([0, 0, 1, 1], bool), "moving_gt1": np.zeros(3, bool)}
    quality = labels.label_quality([label], [truth])
    assert quality["match_precision"] == 0.5 and quality["match_recall"] == 0.5
    assert quality["nonmatchable_precision"] == 0.5  # (0, 2) right, (1, 2) wrong
    assert quality["moving_precision"] == 1.0 and quality["moving_recall"] == 0.5
    assert quality["moving_instance_precision"] is None


# The renderer ----------------------------------------------------------------------------------

@pytest.mark.slow
def test_labels_on_the_street_renderer(sift_1024):
    sim = pytest.importorskip("dg_plugin.sim")
    seq = sim.render_sequence(sim.StreetConfig(seed=0, num_frames=9, image_size=(480, 240),
                                               focal_length=300.0))
    pairs, _ = labels.temporal_pairs(seq, stride=4, depth_source=GroundTruthDepth())
    assert pairs
    report = labels.evaluate_labels(seq, pairs[:2] + labels.stereo_pairs(seq, [0]), sift_1024,
                                    {"gt": GroundTruthDepth(),
                                     "sgbm": SGBMDepth(SGBMParams(num_disparities=64))}, CONFIG)
    assert report["gt"]["match_precision"] >= 0.95
    # Measured: 0.99 with exact depth, 0.89 with SGBM (0.3 m baseline, 300 px focal length).
    assert report["sgbm"]["match_precision"] >= 0.85


# Per-pair motion truth -------------------------------------------------------------------------

def test_instance_moved_uses_box_corners_and_treats_a_stopped_car_as_static():
    from types import SimpleNamespace

    from dg_plugin.labels.protocol import instance_displacement, instance_moved

    box = (((0.0, 0.0, 0.75), (2.0, 1.0, 0.75), 0.0),)  # 4 x 2 x 1.5 m, origin on the ground
    seq = SimpleNamespace(instances={k: SimpleNamespace(boxes=box) for k in (1, 2, 3, 4)})
    turn = np.eye(4)
    turn[:2, :2] = [[0.0, -1.0], [1.0, 0.0]]  # 90 degrees about z, in place
    pose0 = {k: np.eye(4) for k in (1, 2, 3, 4)}
    pose1 = {1: np.eye(4), 2: translation(0.1, 0, 0), 3: translation(0.5, 0, 0), 4: turn}
    frame0 = SimpleNamespace(timestamp=0.0, instance_poses=pose0)
    frame1 = SimpleNamespace(timestamp=0.4, instance_poses=pose1)
    displacement = instance_displacement(seq, frame0, frame1)
    # Corner (2, 1) turns to (-1, 2): sqrt(3^2 + 1^2).
    np.testing.assert_allclose([displacement[k] for k in (1, 2, 3, 4)],
                               [0.0, 0.1, 0.5, np.sqrt(10.0)])
    assert instance_moved(seq, frame0, frame1) == {1: False, 2: False, 3: True, 4: True}
    same_time = SimpleNamespace(timestamp=0.0, instance_poses=pose1)
    assert not any(instance_moved(seq, frame0, same_time).values())
    assert instance_moved(SimpleNamespace(), frame0, frame1) is None


def test_static_residual_is_the_distance_to_the_disparity_segment_hand_computed():
    """f = 100 px, b = 0.5 m, the camera moves 1 m along +x; the keypoint at the principal
    point has depth 10 m, so disparity 5 px and, with 1 px of uncertainty, depth 8.33-12.5 m:
    a static point lands 12 to 8 px left of the principal point in image 1."""
    from dg_plugin.labels.moving import static_residuals

    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    T_0to1 = translation(-1.0, 0.0, 0.0)
    depth = np.full((80, 100), 10.0)
    keypoints0 = np.array([[50.0, 40.0]] * 4)
    keypoints1 = np.array([[40.0, 40.0], [40.0, 47.0], [30.0, 40.0], [50.0, 40.0]])
    residual = static_residuals(keypoints0, keypoints1, depth, K, T_0to1, 0.5, 1.0)
    np.testing.assert_allclose(residual, [0.0, 7.0, 8.0, 8.0], atol=1e-9)
    # Without depth the whole ray (0.5 m to 1000 m: 200 px to 0.1 px left) is allowed.
    residual = static_residuals(keypoints0, keypoints1, np.full((80, 100), np.nan), K, T_0to1,
                                0.5, 1.0)
    np.testing.assert_allclose(residual, [0.0, 7.0, 0.0, 0.1], atol=1e-9)


def test_epipolar_test_finds_the_oncoming_car_beyond_the_decision_range(scene):
    """Both cars farther than max_depth = 5 m: the Chamfer test leaves both undecided; the
    epipolar test of their own keypoints finds the oncoming car moving and leaves the parked
    car undecided (its residual is small), so its keypoints stay unlabelled, not -1."""
    from dataclasses import replace

    config = replace(CONFIG, moving=labels.MovingConfig(max_depth=5.0, epipolar_px=5.0))
    plain = replace(CONFIG, moving=labels.MovingConfig(max_depth=5.0))
    label = labels.compute_pair_labels(scene, Pair(2, 4), sift, SGBM_TEST, config)
    without = labels.compute_pair_labels(scene, Pair(2, 4), sift, SGBM_TEST, plain)
    np.testing.assert_array_equal(without["instance_undecided"], [True, True])
    assert np.isnan(without["instance_epipolar"]).all()
    np.testing.assert_array_equal(label["instance_moving"], [False, True])
    np.testing.assert_array_equal(label["instance_undecided"], [True, False])
    assert label["instance_epipolar"][0] < 5.0 < label["instance_epipolar"][1]
    for side in "01":
        on_moving_car = label[f"instance{side}"] == 2
        np.testing.assert_array_equal(label[f"moving{side}"], on_moving_car)
        assert (label[f"gt_matches{side}"][on_moving_car] == -1).all()
        assert (without[f"gt_matches{side}"][on_moving_car] == -2).all()
        assert (label[f"gt_matches{side}"][label[f"instance{side}"] == 1] == -2).all()
    with pytest.raises(ValueError, match="epipolar_px"):
        labels.MovingConfig(epipolar_px=0.0)


def _square_mask(left: int, size: tuple[int, int] = (80, 100)) -> np.ndarray:
    mask = np.zeros(size, np.int32)
    mask[20:30, left:left + 10] = 7
    return mask


def test_mask_residual_allows_the_disparity_segment_and_measures_the_rest_hand_computed():
    """f = 100 px, b = 0.5 m, depth 10 m everywhere, the camera moves 1 m along +x: a static
    pixel lands 12 to 8 px left of where it was (disparity 5 +- 1 px). A 10 x 10 px mask at
    columns 20-29 seen 10 px left (static) has no residual; seen 16 px left, its columns 26-29
    miss by 1-4 px in both directions, so the 90th percentile of the 100 pixels is 3.1 px."""
    from dg_plugin.labels.moving import mask_moving_instances, mask_residuals

    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    T_0to1 = translation(-1.0, 0.0, 0.0)
    depth = np.full((80, 100), 10.0)
    config = labels.MovingConfig(erosion_px=0, mask_px=2.0)
    static = mask_residuals(7, _square_mask(20), depth, _square_mask(10), depth, K, T_0to1, 0.5,
                            config)
    assert static.shape == (100,) and np.abs(static).max() < 1e-9
    moved = mask_residuals(7, _square_mask(20), depth, _square_mask(4), depth, K, T_0to1, 0.5,
                           config)
    np.testing.assert_allclose(np.sort(moved), np.repeat([0.0, 1, 2, 3, 4], [60, 10, 10, 10, 10]),
                               atol=1e-9)
    residual, moving = mask_moving_instances(np.array([7]), _square_mask(20), depth,
                                             _square_mask(4), depth, K, T_0to1, 0.5, config)
    np.testing.assert_allclose(residual, [3.1], atol=1e-9)
    assert moving.tolist() == [True]
    residual, moving = mask_moving_instances(np.array([7, 9]), _square_mask(20), depth,
                                             _square_mask(10), depth, K, T_0to1, 0.5, config)
    np.testing.assert_allclose(residual[:1], [0.0], atol=1e-9)
    assert np.isnan(residual[1]) and moving.tolist() == [False, False]  # id 9: in no mask


def test_mask_residual_skips_pixels_hidden_or_without_depth():
    """Pixels without depth have no segment; a pixel whose static position is covered by a
    nearer object in image b is not counted (its absence there is no motion)."""
    from dg_plugin.labels.moving import mask_residuals

    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    depth = np.full((80, 100), 10.0)
    config = labels.MovingConfig(erosion_px=0)
    holes = depth.copy()
    holes[20:30, 20:25] = np.nan
    residual = mask_residuals(7, _square_mask(20), holes, _square_mask(20), depth, K, np.eye(4),
                              0.5, config)
    assert residual.shape == (50,) and np.abs(residual).max() < 1e-9
    # In image b a nearer pole (id 3, 5 m) covers columns 20-24 of the car, whose mask there
    # keeps only columns 25-29: only the visible half of image a's pixels counts, with no residual.
    covered = _square_mask(20)
    covered[:, 20:25] = 3
    near = depth.copy()
    near[:, 20:25] = 5.0
    residual = mask_residuals(7, _square_mask(20), depth, covered, near, K, np.eye(4), 0.5, config)
    assert residual.shape == (50,) and np.abs(residual).max() < 1e-9
    with pytest.raises(ValueError, match="mask_px"):
        labels.MovingConfig(mask_px=-1.0)


def test_mask_test_finds_the_oncoming_car_without_keypoint_matches(scene):
    """The same scene as the epipolar test, with the mask test alone: the oncoming car's mask
    lands 8 px from where a static object would be, the parked car's 0.4 px (SGBM depth)."""
    from dataclasses import replace

    config = replace(CONFIG, moving=labels.MovingConfig(max_depth=5.0, mask_px=2.0))
    label = labels.compute_pair_labels(scene, Pair(2, 4), sift, SGBM_TEST, config)
    np.testing.assert_array_equal(label["instance_moving"], [False, True])
    np.testing.assert_array_equal(label["instance_undecided"], [True, False])
    assert label["instance_mask"][0] < 1.0 and label["instance_mask"][1] > 5.0
    assert np.isnan(label["instance_epipolar"]).all()  # the epipolar test is off
    for side in "01":
        on_moving_car = label[f"instance{side}"] == 2
        np.testing.assert_array_equal(label[f"moving{side}"], on_moving_car)
        assert (label[f"gt_matches{side}"][on_moving_car] == -1).all()
