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


def instance_is_moving(seq: Any) -> Mapping[int, bool] | None:
    """``{instance id: is_moving}`` from ``seq.instances`` (renderer truth), or None."""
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
