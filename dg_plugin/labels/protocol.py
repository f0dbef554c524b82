"""What the label pipeline reads from a sequence: a small structural interface.

The street renderer (:mod:`dg_plugin.sim`) satisfies it as is; a real dataset (TUM4Seasons,
Hilti, KITTI) plugs in by wrapping its files in an object with these attributes. Attributes
typed ``... | None`` may be missing (``getattr(frame, name, None)`` is how they are read):

- no ``image_right``: only :class:`~dg_plugin.depth.FolderDepth` / ground-truth depth work and
  stereo pairs cannot be made;
- no ``depth``: use a stereo or folder depth source;
- no ``instance``: nothing is tested for motion (every keypoint counts as static);
- ``T_world_cam`` None or non-finite: the frame has no pose; temporal pairs with it are skipped
  and counted;
- ``instance_poses`` and ``seq.instances``: ground truth only (``moving_gt``, label quality).
  Truth is per pair (:func:`instance_moved`): an instance is moving in a pair when some corner
  of its boxes (``seq.instances[id].boxes``; its pose origin without boxes) moves more than
  :data:`MIN_TRUE_MOTION` between the two timestamps, so a car that has braked to a stop is
  static for the pairs after it stopped.

Conventions: images are ``(H, W)`` uint8, sizes ``(W, H)``, pixels ``(x, y)``, poses are
camera-to-world 4x4 in the OpenCV camera convention (x right, y down, z forward), the right
camera of the rectified rig is the left one translated by ``+baseline`` along its x axis.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class LabelFrame(Protocol):
    """One time step of a sequence."""

    index: int
    timestamp: float  # seconds
    image_left: np.ndarray  # (H, W) uint8
    image_right: np.ndarray | None  # (H, W) uint8, rectified with the left one
    depth: np.ndarray | None  # (H, W) float metres z-depth of the left image, non-finite = none
    instance: np.ndarray | None  # (H, W) int, 0 = static background, > 0 ids stable over time
    T_world_cam: np.ndarray | None  # (4, 4) left camera to world


@runtime_checkable
class LabelSequence(Protocol):
    """A rectified stereo sequence with poses."""

    K: np.ndarray  # (3, 3), shared by left and right
    baseline: float  # metres
    image_size: tuple[int, int]  # (W, H)
    num_frames: int

    def frame(self, index: int) -> Any:
        """The :class:`LabelFrame` at ``index``."""
        ...


MIN_TRUE_MOTION = 0.2
"""Metres an instance must move between the two frames of a pair to count as truly moving.

At f = 400 px (640 px wide images) 0.2 m is 4 px at 20 m, the range in which the Chamfer test
decides (:class:`~dg_plugin.labels.MovingConfig`), about the 3 px a projection label tolerates;
smaller motions hardly corrupt a label, and stereo depth cannot resolve them."""


def instance_is_moving(seq: Any) -> Mapping[int, bool] | None:
    """``{instance id: is_moving}`` from ``seq.instances`` (renderer truth: moves at some time of
    the sequence), or None. Per pair, use :func:`instance_moved`."""
    instances = getattr(seq, "instances", None)
    if instances is None:
        return None
    return {int(key): bool(getattr(info, "is_moving", False)) for key, info in instances.items()}


def valid_pose(frame: Any) -> np.ndarray | None:
    """The frame's ``(4, 4)`` float64 camera-to-world pose, or None when missing or non-finite."""
    pose = getattr(frame, "T_world_cam", None)
    if pose is None:
        return None
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        return None
    return pose


def _box_corners(boxes: Any) -> np.ndarray:
    """``(8 B, 3)`` corners of ``((centre), (half size), yaw)`` boxes in their object frame;
    the origin alone when there are no boxes."""
    corners = []
    for centre, half_size, yaw in boxes or ():
        c, s = np.cos(float(yaw)), np.sin(float(yaw))
        rotation = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        corners.append(np.asarray(centre, np.float64) + (signs * half_size) @ rotation.T)
    return np.concatenate(corners) if corners else np.zeros((1, 3))


def instance_displacement(seq: Any, frame0: Any, frame1: Any) -> dict[int, float] | None:
    """``{instance id: largest corner displacement (m) between the frames}`` for instances with
    a pose in both frames (``frame.instance_poses``), or None without ground truth."""
    poses0 = getattr(frame0, "instance_poses", None)
    poses1 = getattr(frame1, "instance_poses", None)
    instances = getattr(seq, "instances", None)
    if poses0 is None or poses1 is None or instances is None:
        return None
    out = {}
    for key in sorted(set(poses0) & set(poses1)):
        corners = _box_corners(getattr(instances.get(key), "boxes", None))
        moved = []
        for pose in (poses0[key], poses1[key]):
            pose = np.asarray(pose, np.float64)
            moved.append(corners @ pose[:3, :3].T + pose[:3, 3])
        out[int(key)] = float(np.linalg.norm(moved[1] - moved[0], axis=1).max())
    return out


def instance_moved(seq: Any, frame0: Any, frame1: Any, min_motion: float = MIN_TRUE_MOTION
                   ) -> dict[int, bool] | None:
    """``{instance id: moved more than min_motion metres between frame0 and frame1}`` (renderer
    truth for one pair), or None without ground truth. Frames at one timestamp move nothing."""
    displacement = instance_displacement(seq, frame0, frame1)
    if displacement is None:
        return None
    static = float(frame0.timestamp) == float(frame1.timestamp)
    return {key: (not static) and value > min_motion for key, value in displacement.items()}
