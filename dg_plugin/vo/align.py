"""Trajectory alignment: Umeyama (SE(3) or Sim(3)) and position + yaw (4-DoF).

Written here rather than taken from evo (GPL). Both solve ``min sum ||dst_i - (s R src_i + t)||^2``
in closed form (Umeyama, TPAMI 1991): centre both point sets, take the SVD of their
cross-covariance, and fix the sign so that ``R`` is a rotation. The 4-DoF variant restricts
``R`` to a rotation about the gravity (``up``) axis, which is what a visual-inertial system can
observe; its optimum is the 2-D Procrustes angle of the centred points projected on the plane
orthogonal to ``up``.
"""

from __future__ import annotations

import numpy as np


def _check_points(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.ndim != 2 or src.shape[1] != 3 or src.shape != dst.shape:
        raise ValueError(f"src and dst must both be (N, 3), got {src.shape} and {dst.shape}")
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        raise ValueError("src and dst must be finite (drop frames without a pose first)")
    return src, dst


def umeyama(src: np.ndarray, dst: np.ndarray,
            with_scale: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """``(s, R, t)`` minimising ``sum ||dst_i - (s R src_i + t)||^2``.

    Args:
        src: (N, 3) points to move (e.g. estimated positions).
        dst: (N, 3) target points (e.g. ground truth).
        with_scale: also fit the scale (Sim(3)); otherwise ``s = 1`` (SE(3)).

    Returns:
        scale, (3, 3) rotation, (3,) translation. With fewer than 3 points (or all points on a
        line) the rotation about the degenerate axis is not determined; the SVD's choice is
        returned.
    """
    src, dst = _check_points(src, dst)
    if len(src) == 0:
        return 1.0, np.eye(3), np.zeros(3)
    mean_src, mean_dst = src.mean(0), dst.mean(0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    covariance = dst_c.T @ src_c / len(src)
    u, singular, vt = np.linalg.svd(covariance)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0
    rotation = u @ sign @ vt
    scale = 1.0
    if with_scale:
        variance = (src_c ** 2).sum() / len(src)
        scale = float(np.trace(np.diag(singular) @ sign) / variance) if variance > 0 else 1.0
    translation = mean_dst - scale * rotation @ mean_src
    return scale, rotation, translation


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians) about the unit ``axis`` (Rodrigues)."""
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    cross = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]],
                      [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1.0 - np.cos(angle)) * cross @ cross


def align_position_yaw(src: np.ndarray, dst: np.ndarray,
                       up: np.ndarray = (0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """``(R, t)`` with ``R`` a rotation about ``up`` minimising ``sum ||dst_i - (R src_i + t)||^2``.

    Args:
        src, dst: (N, 3) points.
        up: the gravity axis both trajectories share (world z for the street scenes).

    Returns:
        (3, 3) rotation about ``up``, (3,) translation.
    """
    src, dst = _check_points(src, dst)
    up = np.asarray(up, dtype=np.float64)
    if up.shape != (3,) or not np.linalg.norm(up) > 0:
        raise ValueError(f"up must be a non-zero 3-vector, got {up}")
    up = up / np.linalg.norm(up)
    if len(src) == 0:
        return np.eye(3), np.zeros(3)
    mean_src, mean_dst = src.mean(0), dst.mean(0)
    src_c, dst_c = src - mean_src, dst - mean_dst
    # For R = rotation_about(up, a): sum dst . R src = a-independent + cos(a) C + sin(a) S.
    src_plane = src_c - np.outer(src_c @ up, up)
    cos_term = float((dst_c * src_plane).sum())
    sin_term = float((dst_c * np.cross(up, src_plane)).sum())
    angle = np.arctan2(sin_term, cos_term)
    rotation = rotation_about(up, angle)
    return rotation, mean_dst - rotation @ mean_src


def apply_to_poses(poses: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                   scale: float = 1.0) -> np.ndarray:
    """(N, 4, 4) camera-to-world poses moved by ``x -> s R x + t`` (orientations by ``R``)."""
    poses = np.array(poses, dtype=np.float64, copy=True)
    poses[:, :3, 3] = scale * poses[:, :3, 3] @ rotation.T + translation
    poses[:, :3, :3] = rotation @ poses[:, :3, :3]
    return poses


__all__ = ["umeyama", "align_position_yaw", "rotation_about", "apply_to_poses"]
