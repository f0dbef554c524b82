"""Which image pairs get labels: temporal pairs by co-visibility, stereo pairs at one timestamp.

Temporal pairs follow the paper: for every first frame ``i`` the candidates for the second image
are every ``stride``-th later frame, ``i + stride, i + 2 stride, ...`` (paper: 37 for
TUM4Seasons, 13 for Hilti), up to ``max_dt`` seconds later; a candidate is kept when the two
frames share at least ``min_covisible`` points (paper: 10). Co-visible points are

- SLAM landmarks observed in both frames, when ``landmarks`` maps frame index -> landmark ids;
- otherwise frame ``i``'s keypoints (``features_fn`` on its left image, or a pixel grid every
  ``grid_step`` pixels) lifted with its depth and moved into frame ``j`` with the two poses,
  counting those in front of ``j`` and inside its image. This direction only (``i`` into
  ``j``); occlusion is not tested.

Stereo pairs are (left, right) of one frame, ``Δt = 0``, and need no pose.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Collection, Mapping

import numpy as np

from dg_plugin.labels.projection import lift, project, sample_map, transform_points
from dg_plugin.labels.protocol import valid_pose

PAIR_KINDS = ("temporal", "stereo")


@dataclass(frozen=True, order=True)
class Pair:
    """Image 0 is the left image of frame ``index0``; image 1 is the left image of ``index1``
    (``kind="temporal"``) or the right image of the same frame (``kind="stereo"``)."""

    index0: int
    index1: int
    kind: str = "temporal"

    def __post_init__(self) -> None:
        if self.kind not in PAIR_KINDS:
            raise ValueError(f"unknown pair kind {self.kind!r}; valid: {', '.join(PAIR_KINDS)}")
        if self.kind == "stereo" and self.index0 != self.index1:
            raise ValueError(f"a stereo pair is one frame, got {self.index0} and {self.index1}")

    @property
    def name(self) -> str:
        """File stem: ``temporal_000012_000025`` / ``stereo_000012_000012``."""
        return f"{self.kind}_{self.index0:06d}_{self.index1:06d}"


def stereo_pairs(seq: Any, frames: Collection[int] | None = None) -> list[Pair]:
    """One (left, right) pair per frame (all frames, or ``frames``)."""
    indices = range(seq.num_frames) if frames is None else sorted(frames)
    return [Pair(i, i, "stereo") for i in indices]


def _grid(image_size: tuple[int, int], step: int) -> np.ndarray:
    width, height = image_size
    xs, ys = np.meshgrid(np.arange(step // 2, width, step), np.arange(step // 2, height, step))
    return np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)


def temporal_pairs(seq: Any, stride: int = 13, min_covisible: int = 10,
                   max_dt: float | None = None,
                   landmarks: Mapping[int, Collection[int]] | None = None,
                   depth_source: Callable[..., np.ndarray] | None = None,
                   features_fn: Callable[[np.ndarray], Mapping[str, Any]] | None = None,
                   grid_step: int = 16) -> tuple[list[Pair], dict[str, Any]]:
    """Temporal pairs of a sequence (see the module docstring).

    Args:
        seq: a :class:`~dg_plugin.labels.protocol.LabelSequence`.
        stride: ``s``, the step between candidate second frames.
        min_covisible: ``c``, the co-visible points a pair needs.
        max_dt: largest ``t1 - t0`` in seconds; None = no bound.
        landmarks: frame index -> ids of the SLAM landmarks it observes.
        depth_source: depth for the keypoint test (``source(frame, K, baseline)``); default
            :class:`~dg_plugin.depth.SGBMDepth`. Unused with ``landmarks``.
        features_fn: image -> dict with ``keypoints (N, 2)``; None uses a pixel grid.
        grid_step: grid spacing in pixels when ``features_fn`` is None.

    Returns:
        The pairs, sorted, and counts: ``frames``, ``frames_without_pose`` (skipped),
        ``candidates`` (pairs tested), ``pairs``.
    """
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if depth_source is None and landmarks is None:
        from dg_plugin.depth import SGBMDepth

        depth_source = SGBMDepth()
    K = np.asarray(seq.K, dtype=np.float64)
    poses: dict[int, np.ndarray] = {}
    times: dict[int, float] = {}
    world_points: dict[int, np.ndarray] = {}
    for i in range(seq.num_frames):
        frame = seq.frame(i)
        pose = valid_pose(frame)
        if pose is None:
            continue
        poses[i], times[i] = pose, float(frame.timestamp)
        if landmarks is None:
            if features_fn is None:
                keypoints = _grid(tuple(seq.image_size), grid_step)
            else:
                keypoints = np.asarray(features_fn(frame.image_left)["keypoints"], np.float64)
            depth = depth_source(frame, K, float(seq.baseline))
            points = lift(keypoints, sample_map(depth, keypoints), K)
            world_points[i] = transform_points(pose, points[np.isfinite(points).all(1)])

    pairs, candidates = [], 0
    for i in sorted(poses):
        for j in range(i + stride, seq.num_frames, stride):
            if j not in poses:
                continue
            if max_dt is not None and times[j] - times[i] > max_dt:
                break
            candidates += 1
            if landmarks is not None:
                shared = len(set(landmarks.get(i, ())) & set(landmarks.get(j, ())))
            else:
                pixels, z = project(K, transform_points(np.linalg.inv(poses[j]), world_points[i]))
                width, height = seq.image_size
                with np.errstate(invalid="ignore"):
                    shared = int(((z > 0) & (pixels[:, 0] >= 0) & (pixels[:, 0] <= width - 1) &
                                  (pixels[:, 1] >= 0) & (pixels[:, 1] <= height - 1)).sum())
            if shared >= min_covisible:
                pairs.append(Pair(i, j, "temporal"))
    stats = {"frames": seq.num_frames, "frames_without_pose": seq.num_frames - len(poses),
             "candidates": candidates, "pairs": len(pairs)}
    return pairs, stats
