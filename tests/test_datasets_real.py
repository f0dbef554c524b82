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
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from dg_plugin.io.poses import match_timestamps, read_4seasons_result, read_4seasons_times

FIXTURE = Path(__file__).resolve().parents[2] / "shared" / "fixtures" / "4seasons"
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

    def __init__(self, T_world_cam0: np.ndarray, distance: float = 15.0, texel: float = 0.02):
        self.texture = _texture()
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
    import train
    from tests.conftest import compose_train, small_model_overrides

    cfg = compose_train(small_model_overrides("dynamicglue") + [
        "trainer=cpu", "debug=fast_dev_run", f"paths.cache_dir={tmp_path / 'cache'}",
        "model.matcher_conf.input_dim=128", "features.max_keypoints=256",
        "data.batch_size=2"] + overrides, tmp_path / "run")
    return train.train(cfg)


@pytest.fixture(scope="module")
def four_seasons(tmp_path_factory) -> Path:
    # The fixture recording trains; a copy under one of the paper's names validates and tests.
    return make_4seasons_tree(tmp_path_factory.mktemp("4seasons"), 46,
                              (RECORDING, "2021-05-10_19-15-19"))


def test_tum4seasons_labels_and_trains_fast_dev_run(four_seasons, tmp_path, caplog):
    with caplog.at_level(logging.WARNING):
        metrics = _train(["data=tum4seasons", f"data.root={four_seasons}", "data.max_frames=16", "data.frame_step=3", "data.stride=12",
                          "data.test_sequences=[2021-05-10_19-15-19]"],
                         tmp_path)
    assert np.isfinite(metrics["train/loss"])
    assert "NO moving-object masks" in caplog.text
    labels = sorted((tmp_path / "cache" / "tum4seasons" / "labels").rglob("pairs.json"))
    # val and test share one recording and so one label folder.
    assert sorted(p.parts[-3] for p in labels) == sorted([RECORDING, "2021-05-10_19-15-19"])
    index = json.loads(next(p for p in labels if p.parts[-3] == RECORDING).read_text())
    assert index["masks"] is False
    # Every 3rd of 46 frames, s = 12: candidates (0, 12) ... (3, 15); selected frames 0 and 1
    # (original frames 0 and 3) have no pose in result.txt, the other two are co-visible.
    temporal = [(p["index0"], p["index1"]) for p in index["pairs"] if p["kind"] == "temporal"]
    assert temporal == [(2, 14), (3, 15)]
    assert [p["kind"] for p in index["pairs"]].count("stereo") == 1  # 0.25 share of 3 pairs
    assert index["summary"]["written"] == 3


# Folder layout --------------------------------------------------------------------------------

FOLDER_K = np.array([[300.0, 0, 160.0], [0, 300.0, 120.0], [0, 0, 1]])
FOLDER_SIZE = (320, 240)


class MovingBox:
    """A textured 3 m x 2 m board 8 m ahead that slides 0.3 m to the right per frame."""

    def __init__(self, T_world_cam0: np.ndarray, speed: float = 0.3):
        self.board = PlaneWorld(T_world_cam0, distance=8.0, texel=0.02)
        self.board.texture = cv2.resize(_texture(seed=3), (150, 100))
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
    make_folder_sequence(root / "drive_a", one_column_times=True)
    make_folder_sequence(root / "drive_b", moving=True, masks=True)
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
        moved.append(bool(pair["instance_moving"][pair["instance_ids"] == 1].all()))
        # Keypoints on the sliding board are moving and never matched.
        assert (pair["moving0"] == on_board).all()
        assert (pair["gt_matches0"][on_board] < 0).all()
        # Static background keypoints do get matches.
        assert (pair["gt_matches0"][~on_board] >= 0).sum() > 10
    assert moved and all(moved)
