"""Real-dataset datamodules (tum4seasons, hilti, waymo, folder) on fixtures in the published
layouts: each labels its pairs and trains one fast_dev_run batch through train.train.

Images are rendered here: a textured plane 15 m in front of the first camera, seen by every
frame through its real pose (the homography of the plane), so SIFT finds keypoints, SGBM finds
the plane's depth and the projection labels have matches.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from dg_plugin.io.poses import match_timestamps, read_4seasons_result, read_4seasons_times

from tests.conftest import shared_fixture  # noqa: E402

FIXTURE = shared_fixture("4seasons")
RECORDING = "2020-10-07_14-47-51"
pytestmark = pytest.mark.skipif(not FIXTURE.is_dir(), reason="4Seasons fixture missing")


# Rendering ------------------------------------------------------------------------------------

def _texture(seed: int = 0) -> np.ndarray:
    """A 1000 x 2000 grey texture: scikit-image photos tiled, with blob-rich detail."""
    from skimage import data

    tiles = [data.camera(), cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY),
             cv2.cvtColor(data.coffee(), cv2.COLOR_RGB2GRAY), data.coins(),
             cv2.cvtColor(data.chelsea(), cv2.COLOR_RGB2GRAY), data.moon(),
             cv2.cvtColor(data.rocket(), cv2.COLOR_RGB2GRAY), data.text()]
    tiles = [cv2.resize(t, (500, 500)) for t in tiles]
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(tiles))
    return np.vstack([np.hstack([tiles[i] for i in order[:4]]),
                      np.hstack([tiles[i] for i in order[4:]])])


class PlaneWorld:
    """A textured plane at ``distance`` metres in front of ``T_world_cam0``, 0.02 m per texel."""

    def __init__(self, T_world_cam0: np.ndarray, distance: float = 15.0, texel: float = 0.02,
                 texture: np.ndarray | None = None):
        self.texture = _texture() if texture is None else texture
        height, width = self.texture.shape
        R, C = T_world_cam0[:3, :3], T_world_cam0[:3, 3]
        self.ex, self.ey = R[:, 0] * texel, R[:, 1] * texel
        self.origin = C + distance * R[:, 2] - width / 2 * self.ex - height / 2 * self.ey

    def render(self, K: np.ndarray, T_world_cam: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        R, C = T_world_cam[:3, :3], T_world_cam[:3, 3]
        M = np.column_stack([R.T @ self.ex, R.T @ self.ey, R.T @ (self.origin - C)])
        return cv2.warpPerspective(self.texture, K @ M, size, flags=cv2.INTER_AREA)

    def stereo(self, K: np.ndarray, T_world_cam: np.ndarray, baseline: float,
               size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        T_right = T_world_cam.copy()
        T_right[:3, 3] = T_world_cam[:3, 3] + T_world_cam[:3, :3] @ np.array([baseline, 0, 0])
        return self.render(K, T_world_cam, size), self.render(K, T_right, size)


def _write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


# 4Seasons -------------------------------------------------------------------------------------

FOUR_SEASONS_K = np.array([[501.4757919305817, 0, 421.7953735163109],
                           [0, 501.4757919305817, 167.65799492501083], [0, 0, 1]])


def make_4seasons_tree(root: Path, num_frames: int, names: tuple[str, ...] = (RECORDING,),
                       masks: bool = False) -> Path:
    """Copy the real metadata to ``root`` (once per name in ``names``) and render the first
    ``num_frames`` frames' images; frames without a pose get the previous frame's images."""
    shutil.copytree(FIXTURE / "calibration", root / "calibration")
    source = FIXTURE / f"recording_{RECORDING}"
    times = read_4seasons_times(source / "times.txt")
    result = read_4seasons_result(source / "result.txt")
    index = match_timestamps(times.timestamps, result.timestamps, 0.002)
    world = PlaneWorld(result.poses[index[1]])
    images = []
    pose = result.poses[index[1]]
    for k in range(num_frames):
        pose = result.poses[index[k]] if index[k] >= 0 else pose
        images.append(world.stereo(FOUR_SEASONS_K, pose, 0.3004961618953472, (800, 400)))
    for name in names:
        folder = root / f"recording_{name}"
        shutil.copytree(source, folder)
        for k, (left, right) in enumerate(images):
            stem = f"{times.frame_ids[k]}.png"
            _write_png(folder / "undistorted_images" / "cam0" / stem, left)
            _write_png(folder / "undistorted_images" / "cam1" / stem, right)
            if masks:
                _write_png(folder / "masks" / stem, np.zeros((400, 800), np.uint8))
    return root


def _train(overrides: list[str], tmp_path: Path) -> dict:
    from dg_plugin.runs import train
    from tests.conftest import compose_train, small_model_overrides

    cfg = compose_train(small_model_overrides("dynamicglue") + [
        "trainer=cpu", "debug=fast_dev_run", f"paths.cache_dir={tmp_path / 'cache'}",
        "model.matcher_conf.input_dim=128", "features.max_keypoints=256",
        "data.batch_size=2"] + overrides, tmp_path / "run")
    return train(cfg)


@pytest.fixture(scope="module")
def four_seasons(tmp_path_factory) -> Path:
    # The fixture recording trains; a copy under one of the paper's names validates and tests.
    return make_4seasons_tree(tmp_path_factory.mktemp("4seasons"), 46,
                              (RECORDING, "2021-05-10_19-15-19"))


def test_tum4seasons_default_splits_are_the_papers_and_the_rest_trains(four_seasons, tmp_path,
                                                                        caplog):
    from datamodules.tum4seasons import TUM4SeasonsDataModule

    module = TUM4SeasonsDataModule(str(four_seasons), str(tmp_path / "cache"))
    assert module.available_sequences() == ["2020-10-07_14-47-51", "2021-05-10_19-15-19"]
    with caplog.at_level(logging.WARNING):
        assert module.split_names("train") == [RECORDING]
        assert module.split_names("val") == ["2021-05-10_19-15-19"]
        assert module.split_names("test") == []
    assert "2021-01-07_10-49-45" in caplog.text  # a listed recording that is not on disk
    module.hparams.test_sequences = ["2021-05-*"]
    assert module.split_names("test") == ["2021-05-10_19-15-19"]
    assert module.split_names("train") == [RECORDING]
    with pytest.raises(ValueError, match="the test split is empty"):
        TUM4SeasonsDataModule(str(four_seasons), str(tmp_path / "cache")).setup("test")


def test_tum4seasons_labels_and_trains_fast_dev_run(four_seasons, tmp_path, caplog):
    with caplog.at_level(logging.WARNING):
        # One recording in every split: labelled once (the default split rule is tested on
        # the same tree without labelling in test_tum4seasons_default_splits...).
        metrics = _train(["data=tum4seasons", f"data.root={four_seasons}", "data.max_frames=16",
                          "data.frame_step=3", "data.stride=12",
                          f"data.train_sequences=[{RECORDING}]",
                          f"data.val_sequences=[{RECORDING}]",
                          f"data.test_sequences=[{RECORDING}]"], tmp_path)
    assert np.isfinite(metrics["train/loss"])
    assert "NO moving-object masks" in caplog.text
    labels = sorted((tmp_path / "cache" / "tum4seasons" / "labels").rglob("pairs.json"))
    assert [p.parts[-3] for p in labels] == [RECORDING]
    index = json.loads(labels[0].read_text())
    assert index["masks"] is False
    # Every 3rd of 46 frames, s = 12: candidates (0, 12) ... (3, 15); selected frames 0 and 1
    # (original frames 0 and 3) have no pose in result.txt, the other two are co-visible.
    temporal = [(p["index0"], p["index1"]) for p in index["pairs"] if p["kind"] == "temporal"]
    assert temporal == [(2, 14), (3, 15)]
    assert [p["kind"] for p in index["pairs"]].count("stereo") == 1  # 0.25 share of 3 pairs
    assert index["summary"]["written"] == 3
    # The labelled matches follow the scene: the plane's homography between the two frames
    # (from result.txt's poses, read here independently) maps each keypoint onto its partner.
    from dg_plugin.labels import load_pair_arrays

    source = four_seasons / f"recording_{RECORDING}"
    times = read_4seasons_times(source / "times.txt")
    result = read_4seasons_result(source / "result.txt")
    pose_index = match_timestamps(times.timestamps, result.timestamps, 0.002)
    world = PlaneWorld(result.poses[pose_index[1]])

    def homography(frame: int) -> np.ndarray:
        T = result.poses[pose_index[3 * frame]]  # frame_step = 3
        M = np.column_stack([T[:3, :3].T @ world.ex, T[:3, :3].T @ world.ey,
                             T[:3, :3].T @ (world.origin - T[:3, 3])])
        return FOUR_SEASONS_K @ M

    for i, j in temporal:
        pair = load_pair_arrays(labels[0].parent / f"temporal_{i:06d}_{j:06d}.npz")
        matched = np.flatnonzero(pair["gt_matches0"] >= 0)
        assert len(matched) > 20
        H = homography(j) @ np.linalg.inv(homography(i))
        x0 = np.column_stack([pair["keypoints0"][matched], np.ones(len(matched))])
        x1 = x0 @ H.T
        error = np.linalg.norm(x1[:, :2] / x1[:, 2:] -
                               pair["keypoints1"][pair["gt_matches0"][matched]], axis=1)
        assert np.median(error) < 1.5 and np.mean(error < 3.0) > 0.95


# Folder layout --------------------------------------------------------------------------------

FOLDER_K = np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]])
FOLDER_SIZE = (320, 240)


class MovingBox:
    """A textured 3 m x 2 m board 8 m ahead that slides 0.3 m to the right per frame."""

    def __init__(self, T_world_cam0: np.ndarray, speed: float = 0.3):
        self.board = PlaneWorld(T_world_cam0, distance=8.0, texel=0.02,
                                texture=cv2.resize(_texture(seed=3), (150, 100)))
        self.step = T_world_cam0[:3, 0] * speed

    def render(self, K: np.ndarray, T_world_cam: np.ndarray, size: tuple[int, int],
               frame: int) -> tuple[np.ndarray, np.ndarray]:
        origin = self.board.origin
        self.board.origin = origin + frame * self.step
        image = self.board.render(K, T_world_cam, size)
        texture = self.board.texture
        self.board.texture = np.full_like(texture, 255)
        mask = self.board.render(K, T_world_cam, size) > 127
        self.board.texture, self.board.origin = texture, origin
        return image, mask


def _forward_poses(count: int, step: float = 0.15) -> np.ndarray:
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 2, 3] = np.arange(count) * step
    poses[:, 0, 3] = 0.02 * np.sin(np.arange(count))
    return poses


def render_stereo_sequence(poses: np.ndarray, K: np.ndarray, size: tuple[int, int],
                           baseline: float, moving: bool):
    """Left, right images and instance maps (1 = the moving board) of a forward drive."""
    world = PlaneWorld(poses[0])
    box = MovingBox(poses[0]) if moving else None
    frames = []
    for k, pose in enumerate(poses):
        T_right = pose.copy()
        T_right[:3, 3] += pose[:3, :3] @ np.array([baseline, 0, 0])
        views, instance = [], np.zeros(size[::-1], np.uint16)
        for side, T in enumerate((pose, T_right)):
            image = world.render(K, T, size)
            if box is not None:
                board, mask = box.render(K, T, size, k)
                image = np.where(mask, board, image)
                if side == 0:
                    instance[mask] = 1
            views.append(image)
        frames.append((views[0], views[1], instance))
    return frames


def make_folder_sequence(folder: Path, num_frames: int = 10, moving: bool = False,
                         masks: bool = False, one_column_times: bool = False) -> Path:
    from dg_plugin.io.calib import write_folder_calib
    from dg_plugin.io.poses import write_tum

    poses = _forward_poses(num_frames)
    times = 100.0 + 0.1 * np.arange(num_frames)
    for k, (left, right, instance) in enumerate(
            render_stereo_sequence(poses, FOLDER_K, FOLDER_SIZE, 0.2, moving)):
        _write_png(folder / "images" / "left" / f"{k:04d}.png", left)
        _write_png(folder / "images" / "right" / f"{k:04d}.png", right)
        if masks:
            _write_png(folder / "masks" / f"{k:04d}.png", instance)
    lines = [f"{t:.6f}" if one_column_times else f"{k:04d} {t:.6f}" for k, t in enumerate(times)]
    (folder / "times.txt").write_text("\n".join(lines) + "\n")
    # The trajectory runs at its own clock, 1 ms off the images (matched within 5 ms).
    write_tum(folder / "trajectory.txt", times + 0.001, poses)
    write_folder_calib(folder / "calib.yaml", FOLDER_K, 0.2)
    return folder


@pytest.fixture(scope="module")
def folder_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("folder")
    make_folder_sequence(root / "drive_a", num_frames=8, one_column_times=True)
    make_folder_sequence(root / "drive_b", num_frames=8, moving=True, masks=True)
    return root


def test_folder_labels_and_trains_and_masks_exclude_the_moving_board(folder_root, tmp_path):
    metrics = _train(["data=folder", f"data.root={folder_root}", "data.stride=4",
                      "data.val_sequences=[drive_b]", "data.test_sequences=[drive_b]"], tmp_path)
    assert np.isfinite(metrics["train/loss"])
    labels = tmp_path / "cache" / "folder" / "labels"
    index_a = json.loads(next((labels / "drive_a").rglob("pairs.json")).read_text())
    index_b = json.loads(next((labels / "drive_b").rglob("pairs.json")).read_text())
    assert index_a["masks"] is False and index_b["masks"] is True
    from dg_plugin.labels import load_pair_arrays

    moved = []
    for path in sorted((labels / "drive_b").rglob("temporal_*.npz")):
        pair = load_pair_arrays(path)
        on_board = pair["instance0"] == 1
        assert on_board.sum() > 10
        moved.append(bool(pair["instance_moving"][pair["instance_ids"] == 1].all()) and
                     1 in pair["instance_ids"])
        # Keypoints on the sliding board are moving and never matched.
        assert (pair["moving0"] == on_board).all()
        assert (pair["gt_matches0"][on_board] < 0).all()
        # Static background keypoints do get matches.
        assert (pair["gt_matches0"][~on_board] >= 0).sum() > 10
    assert moved and all(moved)
    # make_labels.py reuses the cache (no relabelling) and reports counts without quality.
    from make_labels import make_labels
    from tests.conftest import compose_train

    stamps = {p: p.stat().st_mtime_ns for p in labels.rglob("*.npz")}
    cfg = compose_train(["data=folder", f"data.root={folder_root}", "data.stride=4",
                         "data.val_sequences=[drive_b]", "data.test_sequences=[drive_b]",
                         f"paths.cache_dir={tmp_path / 'cache'}", "features.max_keypoints=256"],
                        tmp_path / "labels_run")
    report = make_labels(cfg)
    assert report["quality"] == {} and report["num_pairs"] == len(index_a["pairs"]) + 2 * len(
        index_b["pairs"])
    assert {p: p.stat().st_mtime_ns for p in labels.rglob("*.npz")} == stamps


# Hilti ----------------------------------------------------------------------------------------

HILTI_SIZE = (720, 540)


def _hilti_camchain() -> str:
    """A Kalibr camchain of an Alphasense-like front pair (equidistant, 11 cm baseline)."""
    from scipy.spatial.transform import Rotation

    T_cam0_imu = np.eye(4)
    T_cam0_imu[:3, :3] = Rotation.from_euler("xyz", [90, 0, 90], degrees=True).as_matrix().T
    T_cam0_imu[:3, 3] = [0.05, -0.02, 0.01]
    T_cam1_cam0 = np.eye(4)
    T_cam1_cam0[:3, :3] = Rotation.from_euler("xyz", [0.3, -0.8, 0.2], degrees=True).as_matrix()
    T_cam1_cam0[:3, 3] = [-0.11, 0.001, 0.002]
    T_cam1_imu = T_cam1_cam0 @ T_cam0_imu

    def rows(T: np.ndarray) -> str:
        return "".join(f"    - [{', '.join(repr(float(v)) for v in row)}]\n" for row in T)

    text = ""
    for name, T_imu, fx, extra in (("cam0", T_cam0_imu, 352.0, ""),
                                   ("cam1", T_cam1_imu, 351.0, "  T_cn_cnm1:\n" +
                                    rows(T_cam1_cam0))):
        text += (f"{name}:\n  T_cam_imu:\n{rows(T_imu)}{extra}"
                 f"  cam_overlaps: [{1 if name == 'cam0' else 0}]\n"
                 f"  camera_model: pinhole\n"
                 f"  distortion_coeffs: [-0.04, 0.012, -0.006, 0.001]\n"
                 f"  distortion_model: equidistant\n"
                 f"  intrinsics: [{fx}, {fx + 0.5}, 361.0, 272.0]\n"
                 f"  resolution: [720, 540]\n"
                 f"  rostopic: /alphasense/{name}/image_raw\n")
    return text


def _distort(rectified_image: np.ndarray, camera, rectified, side: int) -> np.ndarray:
    """The raw fisheye image whose rectification is ``rectified_image``."""
    width, height = HILTI_SIZE
    xs, ys = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    raw = np.stack([xs.ravel(), ys.ravel()], 1)[None]
    R = rectified.R_rect_cam0 if side == 0 else rectified.R_rect_cam1
    P = rectified.K
    mapped = cv2.fisheye.undistortPoints(raw, camera.K, camera.distortion_coeffs.reshape(4, 1),
                                         R=R, P=P)[0].reshape(height, width, 2).astype(np.float32)
    return cv2.remap(rectified_image, mapped[..., 0], mapped[..., 1], cv2.INTER_LINEAR)


def make_hilti_root(root: Path, name: str, num_frames: int = 8) -> np.ndarray:
    """Write ``<name>.bag``, ``<name>_imu.txt`` and ``camchain.yaml``; returns the rectified
    cam0-to-world poses the datamodule must recover."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    from dg_plugin.io.calib import read_kalibr_camchain, rectify_fisheye_stereo
    from dg_plugin.io.poses import write_tum

    root.mkdir(parents=True, exist_ok=True)
    (root / "camchain.yaml").write_text(_hilti_camchain())
    cameras = list(read_kalibr_camchain(root / "camchain.yaml").values())
    rectified = rectify_fisheye_stereo(*cameras)
    poses = _forward_poses(num_frames, step=0.25)
    frames = render_stereo_sequence(poses, rectified.K, HILTI_SIZE, rectified.baseline, False)
    typestore = get_typestore(Stores.ROS1_NOETIC)
    Image = typestore.types["sensor_msgs/msg/Image"]
    Header = typestore.types["std_msgs/msg/Header"]
    Time = typestore.types["builtin_interfaces/msg/Time"]
    stamps = 1650000000.0 + 0.1 * np.arange(num_frames)
    with Writer(root / f"{name}.bag") as writer:
        connections = [writer.add_connection(f"/alphasense/cam{i}/image_raw",
                                             "sensor_msgs/msg/Image", typestore=typestore)
                       for i in range(2)]
        for k, (left, right, _) in enumerate(frames):
            ns = int(round(stamps[k] * 1e9))
            for side, image in enumerate((left, right)):
                raw = _distort(image, cameras[side], rectified, side)
                msg = Image(header=Header(seq=k, stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9),
                                          frame_id=f"cam{side}"),
                            height=HILTI_SIZE[1], width=HILTI_SIZE[0], encoding="mono8",
                            is_bigendian=0, step=HILTI_SIZE[0], data=raw.reshape(-1))
                writer.write(connections[side], ns,
                             typestore.serialize_ros1(msg, "sensor_msgs/msg/Image"))
    # Ground truth of the IMU: T_world_imu = T_world_rect @ R_rect @ T_cam0_imu.
    R_rect = np.eye(4)
    R_rect[:3, :3] = rectified.R_rect_cam0
    write_tum(root / f"{name}_imu.txt", stamps, poses @ R_rect @ cameras[0].T_cam_imu)
    return poses


def test_hilti_bag_rectified_and_poses_recovered(tmp_path):
    from datamodules.hilti import HiltiDataModule

    root = tmp_path / "hilti"
    poses = make_hilti_root(root, "exp01_construction_ground_level", num_frames=6)
    module = HiltiDataModule(str(root), str(tmp_path / "cache"))
    [(name, seq)] = module.raw_sequences("train")
    assert name == "exp01_construction_ground_level" and seq.num_frames == 6
    np.testing.assert_allclose(seq.poses, poses, atol=1e-9)
    assert seq.baseline == pytest.approx(0.11, abs=0.005)
    # Label workers get the sequence pickled: it must come back readable.
    import pickle

    copy = pickle.loads(pickle.dumps(seq))
    np.testing.assert_array_equal(copy.frame(2).image_right, seq.frame(2).image_right)
    # The rectified image matches the pinhole rendering it was distorted from (inside the
    # borders the fisheye round trip resamples twice).
    frame = seq.frame(3)
    rendered = render_stereo_sequence(poses, seq.K, HILTI_SIZE, seq.baseline, False)[3][0]
    inner = np.s_[60:-60, 60:-60]
    error = np.abs(frame.image_left[inner].astype(float) - rendered[inner].astype(float))
    assert np.median(error) < 6.0
    # A second datamodule finds the rectified frames in the cache.
    frames = sorted((tmp_path / "cache" / "hilti" / "frames").rglob("*.png"))
    assert len(frames) == 12
    stamps = [p.stat().st_mtime_ns for p in frames]
    HiltiDataModule(str(root), str(tmp_path / "cache")).raw_sequences("train")
    assert [p.stat().st_mtime_ns for p in frames] == stamps


@pytest.mark.slow
def test_hilti_labels_and_trains_fast_dev_run(tmp_path):
    root = tmp_path / "hilti"
    make_hilti_root(root, "exp01_construction_ground_level", num_frames=6)
    metrics = _train(["data=hilti", f"data.root={root}", "data.stride=3",
                      "data.val_sequences=[exp01_*]", "data.test_sequences=[exp01_*]",
                      "data.train_sequences=[exp01_*]"], tmp_path)
    assert np.isfinite(metrics["train/loss"])
    index = json.loads(next((tmp_path / "cache" / "hilti" / "labels").rglob(
        "pairs.json")).read_text())
    assert index["masks"] is False
    assert [(p["index0"], p["index1"]) for p in index["pairs"] if p["kind"] == "temporal"] == [
        (0, 3), (1, 4), (2, 5)]


# Waymo ----------------------------------------------------------------------------------------

def _plane_depth(K: np.ndarray, T_world_cam: np.ndarray, plane: PlaneWorld,
                 size: tuple[int, int]) -> np.ndarray:
    """Exact z-depth of an (infinite) textured plane in a camera."""
    normal = np.cross(plane.ex, plane.ey)
    normal /= np.linalg.norm(normal)
    xs, ys = np.meshgrid(np.arange(size[0]) + 0.0, np.arange(size[1]) + 0.0)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T
    world_rays = rays @ T_world_cam[:3, :3].T
    return (normal @ (plane.origin - T_world_cam[:3, 3]) / (world_rays @ normal)).astype(
        np.float32)


def make_waymo_segment(folder: Path, num_frames: int = 10) -> np.ndarray:
    """A converted segment: a forward drive past the background wall and a sliding board (a
    moving instance, id 7); the vehicle frame is x-forward, the camera 1.5 m up looking ahead."""
    from dg_plugin.depth import save_depth_png
    from dg_plugin.io.poses import write_tum
    from dg_plugin.io.waymo_convert import DEPTH_SCALE, R_WAYMO_OPENCV

    T_vehicle_cam = np.eye(4)
    T_vehicle_cam[:3, :3] = R_WAYMO_OPENCV  # the camera looks along the vehicle's x axis
    T_vehicle_cam[:3, 3] = [1.5, 0.0, 1.5]
    camera_poses = _forward_poses(num_frames)
    vehicle_poses = camera_poses @ np.linalg.inv(T_vehicle_cam)
    world, box = PlaneWorld(camera_poses[0]), MovingBox(camera_poses[0])
    for k, pose in enumerate(camera_poses):
        image = world.render(FOLDER_K, pose, FOLDER_SIZE)
        depth = _plane_depth(FOLDER_K, pose, world, FOLDER_SIZE)
        board, mask = box.render(FOLDER_K, pose, FOLDER_SIZE, k)
        origin = box.board.origin
        box.board.origin = origin + k * box.step
        board_depth = _plane_depth(FOLDER_K, pose, box.board, FOLDER_SIZE)
        box.board.origin = origin
        image, depth = np.where(mask, board, image), np.where(mask, board_depth, depth)
        (folder / "images").mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(folder / "images" / f"{k:06d}.jpg"),
                           cv2.cvtColor(image, cv2.COLOR_GRAY2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, 95])
        (folder / "depth").mkdir(exist_ok=True)
        save_depth_png(folder / "depth" / f"{k:06d}.png", depth, DEPTH_SCALE)
        _write_png(folder / "masks" / f"{k:06d}.png", (mask * 7).astype(np.uint16))
    write_tum(folder / "vehicle_poses.txt", 1.5e9 + 0.1 * np.arange(num_frames), vehicle_poses)
    (folder / "instances.json").write_text(json.dumps(
        {"7": {"track": "abc", "type": 1, "max_speed": 3.0, "is_moving": True,
               "size": [3.0, 2.0, 0.1]}}))
    boxes = {}
    for k in range(num_frames):
        T_world_box = camera_poses[0].copy()
        T_world_box[:3, 3] = box.board.origin + k * box.step + 75 * box.board.ex + \
            50 * box.board.ey
        boxes[str(k)] = {"7": T_world_box.reshape(-1).tolist()}
    (folder / "boxes.json").write_text(json.dumps(boxes))
    (folder / "calib.json").write_text(json.dumps(
        {"K": FOLDER_K.tolist(), "image_size": list(FOLDER_SIZE),
         "T_vehicle_cam": T_vehicle_cam.tolist(), "camera": "FRONT", "depth_scale": DEPTH_SCALE,
         "speed_threshold": 1.0}))
    return camera_poses


def test_waymo_converted_layout_labels_with_box_truth_and_trains(tmp_path):
    from datamodules.waymo import WaymoDataModule
    from dg_plugin.labels import load_pair_arrays

    root = tmp_path / "waymo"
    camera_poses = make_waymo_segment(root / "training" / "segment-1")
    make_waymo_segment(root / "validation" / "segment-2")
    module = WaymoDataModule(str(root), str(tmp_path / "cache"), stride=4)
    assert module.split_names("train") == ["training/segment-1"]
    assert module.split_names("test") == ["validation/segment-2"]
    [(_, seq)] = module.raw_sequences("train")
    np.testing.assert_allclose(seq.poses, camera_poses, atol=1e-9)
    assert seq.right_paths is None and seq.baseline == 0.0
    metrics = _train(["data=waymo", f"data.root={root}", "data.stride=4"], tmp_path)
    assert np.isfinite(metrics["train/loss"])
    labels = tmp_path / "cache" / "waymo" / "labels"
    test_pairs = sorted((labels / "validation__segment-2").rglob("*.npz"))
    assert test_pairs and all(p.name.startswith("temporal_") for p in test_pairs)
    for path in test_pairs:
        pair = load_pair_arrays(path)
        on_board = pair["instance0"] == 7
        assert bool(pair["has_moving_gt"])
        assert (pair["moving_gt0"] == on_board).all() and on_board.any()
        assert (pair["gt_matches0"][~on_board] >= 0).sum() > 10


def test_waymo_malformed_calib_and_instances_name_the_file(tmp_path):
    from datamodules.waymo import WaymoDataModule

    folder = tmp_path / "waymo" / "validation" / "seg"
    folder.mkdir(parents=True)
    (folder / "calib.json").write_text(json.dumps({"K": [[1, 0, 0], [0, 1, 0]],
                                                   "image_size": [4, 4],
                                                   "T_vehicle_cam": np.eye(4).tolist()}))
    module = WaymoDataModule(str(tmp_path / "waymo"), str(tmp_path / "cache"))
    with pytest.raises(ValueError, match=r"seg/calib.json: K must have shape \(3, 3\)"):
        module.load_sequence("validation/seg")
    (folder / "calib.json").write_text("{")
    with pytest.raises(ValueError, match=r"seg/calib.json is not valid JSON"):
        module.load_sequence("validation/seg")


def test_waymo_axes_conversion_projects_forward_points_to_the_principal_point():
    from dg_plugin.io.waymo_convert import project_points, waymo_camera_to_opencv

    # A Waymo camera 2 m ahead of the vehicle origin, yawed 90 degrees left (looking along +y).
    T_vehicle_waymo_cam = np.eye(4)
    T_vehicle_waymo_cam[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T_vehicle_waymo_cam[:3, 3] = [2.0, 0.0, 1.0]
    T = waymo_camera_to_opencv(T_vehicle_waymo_cam)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    K = np.array([[1000.0, 0, 960], [0, 1000.0, 640], [0, 0, 1]])
    points = np.array([[2.0, 10.0, 1.0],   # straight ahead of the camera (vehicle +y)
                       [1.0, 10.0, 1.0],   # towards the rear = left of a left-looking camera
                       [2.0, 10.0, 2.0]])  # above
    pixels, z = project_points(points, T, K)
    np.testing.assert_allclose(z, [10.0, 10.0, 10.0])
    np.testing.assert_allclose(pixels[0], [960, 640])
    np.testing.assert_allclose(pixels[1], [860, 640])  # image x grows to the right
    np.testing.assert_allclose(pixels[2], [960, 540])   # image y grows downwards


def test_waymo_moving_masks_from_boxes_over_the_speed_threshold():
    from dg_plugin.io.waymo_convert import R_WAYMO_OPENCV, box_corners, box_speed, \
        boxes_to_instance_mask, lidar_depth_image

    corners = box_corners([10.0, 0.0, 1.0], 4.0, 2.0, 1.5, np.pi / 2)
    # Heading 90 degrees: the 4 m length lies along the vehicle y axis.
    np.testing.assert_allclose(corners.min(0), [9.0, -2.0, 0.25])
    np.testing.assert_allclose(corners.max(0), [11.0, 2.0, 1.75])
    assert box_speed(3.0, 4.0) == 5.0 and box_speed(0.1, 0.0) < 1.0
    T_vehicle_cam = np.eye(4)
    T_vehicle_cam[:3, :3] = R_WAYMO_OPENCV
    T_vehicle_cam[:3, 3] = [0.0, 0.0, 1.0]
    K = np.array([[100.0, 0, 100], [0, 100.0, 50], [0, 0, 1]])
    near = box_corners([9.0, 0.0, 1.0], 2.0, 2.0, 2.0, 0.0)     # faces at x = 8..10
    far = box_corners([20.0, 0.5, 1.0], 2.0, 6.0, 2.0, 0.0)     # wider, behind it
    behind = box_corners([-10.0, 0.0, 1.0], 2.0, 2.0, 2.0, 0.0)
    mask = boxes_to_instance_mask([(1, near), (2, far), (3, behind)], T_vehicle_cam, K,
                                  (200, 100))
    # The near box covers the image centre (y in +-1 m at 8 m: x in 100 -+ 12.5 px); the far
    # one (y in [-2.5, 3.5] m at 19 m: x in [81.6, 113.2] px) shows only left of it; the box
    # behind the camera nowhere.
    assert mask[50, 100] == 1 and mask[50, 90] == 1 and mask[50, 110] == 1
    assert mask[50, 84] == 2 and mask[50, 80] == 0 and mask[50, 150] == 0 and 3 not in mask
    # LiDAR depth: nearest point per pixel, holes filled within the radius only.
    points = np.array([[10.0, 0.0, 1.0], [20.0, 0.0, 1.0], [10.0, -5.0, 1.0]])
    depth = lidar_depth_image(points, T_vehicle_cam, K, (200, 100), fill_radius=1)
    assert depth[50, 100] == pytest.approx(10.0) and depth[51, 101] == pytest.approx(10.0)
    assert np.isnan(depth[50, 103]) and depth[50, 150] == pytest.approx(10.0)


# Cheap checks (no training) -------------------------------------------------------------------

@pytest.mark.parametrize("name", ["tum4seasons", "hilti", "waymo", "folder"])
def test_missing_root_says_what_is_expected_where_to_download_and_that_street_works(
        name, tmp_path):
    import hydra

    from tests.conftest import compose_train

    cfg = compose_train([f"data={name}", f"paths.cache_dir={tmp_path}"], tmp_path)
    # Hydra wraps the datamodule's FileNotFoundError, keeping its message.
    with pytest.raises(Exception) as error:
        hydra.utils.instantiate(cfg.data, _convert_="all")
    message = str(error.value)
    assert "data.root is not set" in message and "data=street" in message and "offline" in message
    if name == "tum4seasons":
        assert "https://www.4seasons-dataset.com" in message and "recording_" in message
    cfg = compose_train([f"data={name}", f"data.root={tmp_path / 'nope'}",
                         f"paths.cache_dir={tmp_path}"], tmp_path)
    with pytest.raises(Exception, match="nope does not exist"):
        hydra.utils.instantiate(cfg.data, _convert_="all")


def test_registry_and_configs_name_the_real_datamodules(tmp_path):
    from dg_plugin import registry
    from tests.conftest import compose_train

    expected = {"tum4seasons": (37, "TUM4SeasonsDataModule"), "hilti": (13, "HiltiDataModule"),
                "waymo": (5, "WaymoDataModule"), "folder": (10, "FolderDataModule")}
    for name, (stride, cls) in expected.items():
        assert registry.get_datamodule_class(name).__name__ == cls
        cfg = compose_train([f"data={name}"], tmp_path)
        assert cfg.data.stride == stride and cfg.data.min_covisible == 10
        assert cfg.data._target_.endswith(cls)


def test_tum4seasons_okvis2_poses_landmark_pairs_and_keyframe_depth(four_seasons, tmp_path):
    """OKVIS2 IMU poses moved to the rectified cam0 equal result.txt's; landmark pair selection
    uses c shared landmarks at the paper's s = 37; KeyFrameData gives sparse depth 1/idepth."""
    from datamodules.tum4seasons import TUM4SeasonsDataModule
    from dg_plugin.io.calib import read_kalibr_camchain, rectify_fisheye_stereo
    from dg_plugin.io.poses import read_4seasons_keyframe, write_okvis_csv

    root = tmp_path / "tree"
    shutil.copytree(four_seasons, root)
    folder = root / f"recording_{RECORDING}"
    vio = TUM4SeasonsDataModule(str(root), str(tmp_path / "cache"), max_frames=46)
    [(_, seq_vio)] = vio.raw_sequences("train")
    cameras = read_kalibr_camchain(root / "calibration" / "camchain.yaml")
    R = np.eye(4)
    R[:3, :3] = rectify_fisheye_stereo(cameras["cam0"], cameras["cam1"]).R_rect_cam0
    have = np.isfinite(seq_vio.poses).all(axis=(1, 2))
    imu = seq_vio.poses[have] @ R @ cameras["cam0"].T_cam_imu
    stamps = np.round(seq_vio.timestamps[have] * 1e9).astype(np.int64)
    write_okvis_csv(folder / "okvis2" / "trajectory.csv", stamps, imu)
    # Landmarks: frame k sees ids k .. k + 39, so frames 37 apart share 3 and 10 apart 30.
    lines = []
    for state, stamp in enumerate(stamps):
        lines.append(f"VERTEX_SE3:QUAT_TIME {state} 0 0 0 0 0 0 1 {stamp}")
        frame = int(np.flatnonzero(have)[state])
        lines += [f"EDGE_OBS {state} 0 {i} {frame + i} 1.0 2.0 1 0 0 1" for i in range(40)]
    (folder / "okvis2" / "final_map.g2o").write_text("\n".join(lines) + "\n")

    okvis = TUM4SeasonsDataModule(str(root), str(tmp_path / "cache"), max_frames=46,
                                  poses="okvis2", pair_selection="landmarks",
                                  min_covisible=3, stereo_fraction=0.0)
    [(_, seq)] = okvis.raw_sequences("train")
    np.testing.assert_allclose(seq.poses[have], seq_vio.poses[have], atol=1e-6)
    pairs = okvis.select_pairs(seq)
    expected = [(i, i + 37) for i in range(46 - 37) if have[i] and have[i + 37]]
    assert [(p.index0, p.index1) for p in pairs] == expected and expected
    okvis.hparams.min_covisible = 4
    assert okvis.select_pairs(seq) == []

    gnss = TUM4SeasonsDataModule(str(root), str(tmp_path / "cache"), max_frames=46,
                                 poses="gnss")
    [(_, seq)] = gnss.raw_sequences("train")
    # GNSSPoses.txt row 1 is frame 1; frame 0 and the non-keyframes 3, 4 have no GNSS pose.
    np.testing.assert_allclose(seq.poses[1][:3, 3], [-0.060722, 0.057625, -0.150040])
    assert np.isnan(seq.poses[[0, 3, 4]]).all() and np.isfinite(seq.poses[2]).all()

    sparse = TUM4SeasonsDataModule(str(root), str(tmp_path / "cache"), max_frames=46,
                                   depth="keyframes")
    [(_, seq)] = sparse.raw_sequences("train")
    keyframe = read_4seasons_keyframe(folder / "KeyFrameData" /
                                      "KeyFrame_1602074877390449152.txt")
    depth = seq.frame(1).depth  # frame 1 is that keyframe
    u, v, idepth = keyframe["points"][0]
    assert depth[int(v), int(u)] == pytest.approx(1.0 / idepth, rel=1e-5)
    assert np.isfinite(depth).sum() == len(np.unique(keyframe["points"][:, :2], axis=0))
    assert np.isnan(seq.frame(0).depth).all()  # not a keyframe


def test_tum4seasons_missing_image_and_bad_result_line_name_the_file(four_seasons, tmp_path):
    from datamodules.tum4seasons import TUM4SeasonsDataModule

    module = TUM4SeasonsDataModule(str(four_seasons), str(tmp_path / "cache"))
    [(_, seq)] = module.raw_sequences("train")
    assert seq.num_frames == 10030
    with pytest.raises(FileNotFoundError, match=r"undistorted_images/cam0/\d+\.png does not"):
        seq.frame(100)
    root = tmp_path / "tree"
    shutil.copytree(FIXTURE, root)
    result = root / f"recording_{RECORDING}" / "result.txt"
    lines = result.read_text().splitlines()
    lines[41] = lines[41].rsplit(" ", 1)[0]
    result.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"result.txt, line 42: expected 8 values"):
        TUM4SeasonsDataModule(str(root), str(tmp_path / "cache")).raw_sequences("train")
