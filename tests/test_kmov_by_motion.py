"""tools/analysis/kmov_by_motion.py: image motion and its distance to the epipolar line, by geometry."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


@pytest.fixture()
def tool(load_tool):
    return load_tool("kmov_by_motion")


def _translation(x: float, y: float, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def test_motion_along_and_across_the_epipolar_line_hand_computed(tool):
    """f = 100 px, depth 10 m, camera 1 moved 1 m along +x: epipolar lines are the image rows,
    and a static point at the principal point lands 10 px left. Object 1 drives 0.5 m along
    +x (5 px along its row: epipolar distance 0); object 2 rises 0.3 m (3 px across it);
    the background keypoint has neither measure."""
    K = np.array([[100.0, 0, 50], [0, 100.0, 40], [0, 0, 1]])
    instance_map = np.zeros((80, 100), np.int32)
    frames = [SimpleNamespace(depth=np.full((80, 100), 10.0), T_world_cam=pose,
                              instance_poses={1: np.eye(4), 2: np.eye(4)} if k == 0 else
                              {1: _translation(0.5, 0, 0), 2: _translation(0, -0.3, 0)},
                              instance=instance_map)
                   for k, pose in enumerate((np.eye(4), _translation(1.0, 0, 0)))]
    seq = SimpleNamespace(K=K, frame=lambda index: frames[index])
    pair = SimpleNamespace(index0=0, index1=1)
    keypoints = np.array([[50.0, 40.0], [50.0, 40.0], [20.0, 30.0]])
    instance = np.array([1, 2, 0])
    static, moved = tool.true_landing(seq, pair, keypoints, instance)
    np.testing.assert_allclose(static, [[40.0, 40.0], [40.0, 40.0], [10.0, 30.0]], atol=1e-9)
    np.testing.assert_allclose(moved[:2], [[45.0, 40.0], [40.0, 37.0]], atol=1e-9)
    np.testing.assert_allclose(tool.image_motion(seq, pair, keypoints, instance)[:2], [5.0, 3.0],
                               atol=1e-9)
    distance = tool.epipolar_motion(seq, pair, keypoints, instance)
    np.testing.assert_allclose(distance[:2], [0.0, 3.0], atol=1e-6)
    assert np.isnan(distance[2])
