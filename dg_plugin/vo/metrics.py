"""Trajectory errors (ATE, RPE), the dynamic grade of a sequence, and TUM trajectory files.

- **ATE**: RMSE of the camera positions after aligning the estimate to the ground truth, either
  by position + yaw (4-DoF, the paper's VIO setting) or by a rigid SE(3) transform
  (:mod:`dg_plugin.vo.align`).
- **RPE**: for every start frame ``i`` and sub-trajectory length ``L`` (metres of ground-truth
  path), the first ``j`` whose path length from ``i`` reaches ``L``; the error of the relative
  motion ``E = (G_i^-1 G_j)^-1 (P_i^-1 P_j)`` gives a translation error ``|t_E| / L`` (percent)
  and a rotation error ``angle(R_E) / L`` (degrees per metre), averaged over start frames (the
  KITTI odometry protocol, with lengths suited to short sequences).

Poses are ``(N, 4, 4)`` camera-to-world; frames without ground truth carry NaN and are skipped.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from dg_plugin.vo.align import align_position_yaw, apply_to_poses, umeyama

ALIGNMENTS = ("4dof", "se3", "sim3")


def valid_pose_mask(poses: np.ndarray) -> np.ndarray:
    """(N,) True where a (4, 4) pose is entirely finite."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.isfinite(poses.reshape(len(poses), -1)).all(1)


def align_trajectory(estimate: np.ndarray, ground_truth: np.ndarray, alignment: str = "4dof",
                     up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """The estimate (N, 4, 4) moved onto the ground truth by ``alignment`` (see :data:`ALIGNMENTS`).

    The transform is fitted on the frames where both poses are finite.
    """
    estimate = np.asarray(estimate, dtype=np.float64)
    ground_truth = np.asarray(ground_truth, dtype=np.float64)
    if estimate.shape != ground_truth.shape or estimate.shape[1:] != (4, 4):
        raise ValueError(f"estimate and ground truth must both be (N, 4, 4), got "
                         f"{estimate.shape} and {ground_truth.shape}")
    both = valid_pose_mask(estimate) & valid_pose_mask(ground_truth)
    src, dst = estimate[both, :3, 3], ground_truth[both, :3, 3]
    if alignment == "4dof":
        rotation, translation = align_position_yaw(src, dst, np.asarray(up, dtype=np.float64))
        scale = 1.0
    elif alignment in ("se3", "sim3"):
        scale, rotation, translation = umeyama(src, dst, with_scale=alignment == "sim3")
    else:
        raise ValueError(f"unknown alignment {alignment!r}; valid: {', '.join(ALIGNMENTS)}")
    return apply_to_poses(estimate, rotation, translation, scale)


def ate(estimate: np.ndarray, ground_truth: np.ndarray, alignment: str = "4dof",
        up: Sequence[float] = (0.0, 0.0, 1.0)) -> dict[str, float | int | None]:
    """Absolute trajectory error after ``alignment``: ``rmse``, ``mean``, ``median``, ``max``
    (metres) and ``num_frames`` used; None values when no frame has both poses."""
    aligned = align_trajectory(estimate, ground_truth, alignment, up)
    both = valid_pose_mask(aligned) & valid_pose_mask(ground_truth)
    errors = np.linalg.norm(aligned[both, :3, 3] - np.asarray(ground_truth)[both, :3, 3], axis=1)
    if len(errors) == 0:
        return {"rmse": None, "mean": None, "median": None, "max": None, "num_frames": 0}
    return {"rmse": float(np.sqrt(np.mean(errors ** 2))), "mean": float(errors.mean()),
            "median": float(np.median(errors)), "max": float(errors.max()),
            "num_frames": int(len(errors))}


def _rotation_angle_deg(rotation: np.ndarray) -> float:
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def rpe(estimate: np.ndarray, ground_truth: np.ndarray,
        lengths: Sequence[float]) -> dict[str, dict[str, float | int | None]]:
    """Relative pose error per sub-trajectory length (module docstring).

    Returns:
        ``{str(length): {"translation_pct", "rotation_deg_per_m", "num_pairs"}}``; a length
        longer than the ground-truth path has ``num_pairs = 0`` and None errors.
    """
    estimate = np.asarray(estimate, dtype=np.float64)
    ground_truth = np.asarray(ground_truth, dtype=np.float64)
    if estimate.shape != ground_truth.shape:
        raise ValueError(f"estimate {estimate.shape} and ground truth {ground_truth.shape} differ")
    valid = valid_pose_mask(estimate) & valid_pose_mask(ground_truth)
    index = np.flatnonzero(valid)
    positions = ground_truth[index, :3, 3]
    path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))])
    out: dict[str, dict[str, float | int | None]] = {}
    for length in lengths:
        if not length > 0:
            raise ValueError(f"RPE lengths must be positive, got {length}")
        translation, rotation = [], []
        for a in range(len(index)):
            b = int(np.searchsorted(path, path[a] + length))
            if b >= len(index):
                break
            i, j = index[a], index[b]
            gt_rel = np.linalg.inv(ground_truth[i]) @ ground_truth[j]
            est_rel = np.linalg.inv(estimate[i]) @ estimate[j]
            error = np.linalg.inv(gt_rel) @ est_rel
            translation.append(np.linalg.norm(error[:3, 3]) / length * 100.0)
            rotation.append(_rotation_angle_deg(error[:3, :3]) / length)
        out[f"{length:g}"] = {
            "translation_pct": float(np.mean(translation)) if translation else None,
            "rotation_deg_per_m": float(np.mean(rotation)) if rotation else None,
            "num_pairs": len(translation)}
    return out


def mean_rpe(per_length: Mapping[str, Mapping[str, Any]]) -> dict[str, float | None]:
    """The RPE averaged over the lengths that have pairs (None when none has)."""
    rows = [v for v in per_length.values() if v["num_pairs"]]
    if not rows:
        return {"translation_pct": None, "rotation_deg_per_m": None}
    return {key: float(np.mean([v[key] for v in rows]))
            for key in ("translation_pct", "rotation_deg_per_m")}


# Dynamic grade ------------------------------------------------------------------------------

def moving_pixel_share(instance: np.ndarray, moving_ids: Sequence[int]) -> float:
    """Share of the pixels of an ``(H, W)`` instance map that belong to a moving instance."""
    instance = np.asarray(instance)
    if instance.size == 0:
        return 0.0
    return float(np.isin(instance, np.asarray(list(moving_ids), dtype=instance.dtype)).mean())


def dynamic_label(share: float | None, thresholds: Sequence[float] = (0.01, 0.05)) -> str:
    """``"low"`` / ``"medium"`` / ``"high"`` from the mean moving-pixel share; ``"n/a"`` for None.

    ``thresholds = (low_max, medium_max)``; see docs/vo.md for how they were chosen.
    """
    if share is None:
        return "n/a"
    low_max, medium_max = thresholds
    if not 0 <= low_max <= medium_max:
        raise ValueError(f"thresholds must be 0 <= low_max <= medium_max, got {thresholds}")
    return "low" if share < low_max else "medium" if share < medium_max else "high"


# TUM files ----------------------------------------------------------------------------------

def write_trajectory(path: str | Path, timestamps: Sequence[float], poses: np.ndarray) -> None:
    """A VO trajectory as a TUM file (:func:`dg_plugin.io.poses.write_tum`, atomic).

    Frames whose pose is not finite are left out (TUM files have no missing-value marker).
    """
    from dg_plugin.io.poses import write_tum

    poses = np.asarray(poses, dtype=np.float64)
    if len(timestamps) != len(poses):
        raise ValueError(f"{len(timestamps)} timestamps for {len(poses)} poses")
    keep = valid_pose_mask(poses)
    write_tum(path, np.asarray(timestamps, dtype=np.float64)[keep], poses[keep])


__all__ = ["ALIGNMENTS", "align_trajectory", "ate", "rpe", "mean_rpe", "moving_pixel_share",
           "dynamic_label", "write_trajectory", "valid_pose_mask"]
