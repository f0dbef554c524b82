"""Pose and timestamp files of real datasets: readers and writers.

Every pose here is a ``(4, 4)`` float64 rigid transform; trajectories are
:class:`Trajectory` (timestamps in seconds, ``poses[i]`` maps the body frame at ``timestamps[i]``
into the world frame). Quaternions are always read and written in the order the format uses and
converted with :class:`scipy.spatial.transform.Rotation` (scalar-last ``x, y, z, w``).

Formats:

- **TUM** (:func:`read_tum`, :func:`write_tum`): ``t tx ty tz qx qy qz qw`` per line, spaces,
  ``#`` comments.
- **4Seasons** ``result.txt`` (:func:`read_4seasons_result`): the TUM columns separated by runs
  of spaces, timestamps with 5 decimals; cam0-to-world VIO poses. ``times.txt``
  (:func:`read_4seasons_times`): ``frame_id_ns t_sec exposure_ms``. ``GNSSPoses.txt``
  (:func:`read_gnss_poses`): comma separated, a header naming one column more than the rows hold.
  ``KeyFrameData/KeyFrame_<id>.txt`` (:func:`read_4seasons_keyframe`): intrinsics, camToWorld and
  sparse inverse depths.
- **OKVIS2** trajectory CSV (:func:`read_okvis_csv`, :func:`write_okvis_csv`): a header, then
  ``t_ns, px, py, pz, qx, qy, qz, qw, ...`` (velocity, biases, maybe a keyframe id) and often a
  trailing comma; the pose is ``T_WS`` (IMU/sensor to world). ``final_map.g2o``
  (:func:`read_okvis_g2o_observations`): landmark observations per state.

Every reader raises ``ValueError`` naming the file and the 1-based line of a malformed line.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

from dg_plugin.io import write_atomic


class Trajectory(NamedTuple):
    """Attributes:
        timestamps: ``(N,)`` float64 seconds, in file order.
        poses: ``(N, 4, 4)`` float64 body-to-world transforms.
    """

    timestamps: np.ndarray
    poses: np.ndarray


class FrameTimes(NamedTuple):
    """4Seasons ``times.txt``: ``frame_ids (N,)`` int64 nanoseconds (the image file stems),
    ``timestamps (N,)`` float64 seconds, ``exposures_ms (N,)`` float64."""

    frame_ids: np.ndarray
    timestamps: np.ndarray
    exposures_ms: np.ndarray


def pose_matrix(translation: Sequence[float], quaternion_xyzw: Sequence[float]) -> np.ndarray:
    """``(4, 4)`` transform from a translation and an ``x, y, z, w`` quaternion (normalised)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quaternion_xyzw, np.float64)).as_matrix()
    T[:3, 3] = np.asarray(translation, np.float64)
    return T


def pose_to_translation_quaternion(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(3,)`` translation and ``(4,)`` ``x, y, z, w`` quaternion (``w >= 0``) of a transform."""
    T = np.asarray(T, np.float64)
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return T[:3, 3].copy(), q if q[3] >= 0 else -q


def _error(path: Path, line_number: int, what: str, line: str) -> ValueError:
    return ValueError(f"{path}, line {line_number}: {what}; got {line.strip()[:120]!r}")


def _floats(path: Path, line_number: int, fields: Sequence[str], line: str,
            expected: str) -> list[float]:
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise _error(path, line_number, f"expected {expected} (numbers)", line) from None
    if not np.isfinite(values).all():
        raise _error(path, line_number, f"expected {expected}, found a non-finite value", line)
    return values


def _pose(path: Path, line_number: int, values: Sequence[float], line: str) -> np.ndarray:
    q = np.asarray(values[3:7])
    if not 0.5 < np.linalg.norm(q) < 1.5:
        raise _error(path, line_number, f"the quaternion has norm {np.linalg.norm(q):.3g}, "
                                        f"expected a unit quaternion", line)
    return pose_matrix(values[:3], q)


def _lines(path: str | Path) -> tuple[Path, list[str]]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    return path, path.read_text().splitlines()


def _stack(path: Path, times: list[float], poses: list[np.ndarray]) -> Trajectory:
    if not times:
        raise ValueError(f"{path} holds no poses")
    return Trajectory(np.asarray(times, np.float64), np.stack(poses))


# TUM and 4Seasons result.txt ------------------------------------------------------------------

def read_tum(path: str | Path) -> Trajectory:
    """A TUM trajectory: ``timestamp tx ty tz qx qy qz qw`` per line (any runs of whitespace,
    ``#`` comments and blank lines skipped).

    Raises:
        ValueError: a line without 8 numbers or with a non-unit quaternion (file and line named).
    """
    path, lines = _lines(path)
    times, poses = [], []
    for number, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.replace(",", " ").split()
        if len(fields) != 8:
            raise _error(path, number, f"expected 8 values 'timestamp tx ty tz qx qy qz qw', "
                                       f"found {len(fields)}", line)
        values = _floats(path, number, fields, line, "'timestamp tx ty tz qx qy qz qw'")
        times.append(values[0])
        poses.append(_pose(path, number, values[1:], line))
    return _stack(path, times, poses)


def write_tum(path: str | Path, timestamps: Sequence[float], poses: np.ndarray,
              time_decimals: int = 9) -> None:
    """Write a TUM trajectory (atomically); ``poses (N, 4, 4)`` body-to-world."""
    rows = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T in zip(timestamps, np.asarray(poses)):
        translation, q = pose_to_translation_quaternion(T)
        rows.append(f"{float(t):.{time_decimals}f} " +
                    " ".join(f"{v:.15g}" for v in (*translation, *q)))
    write_atomic(path, "\n".join(rows) + "\n")


def read_4seasons_result(path: str | Path) -> Trajectory:
    """4Seasons ``result.txt``: cam0-to-world VIO poses in the TUM column order, columns
    separated by runs of spaces, timestamps in seconds with 5 decimals (so they match
    ``times.txt`` only to within ~10 microseconds: match with :func:`match_timestamps`)."""
    return read_tum(path)


def write_4seasons_result(path: str | Path, timestamps: Sequence[float],
                          poses: np.ndarray) -> None:
    """Write ``result.txt`` as 4Seasons does: 5-decimal timestamps, values padded with spaces."""
    rows = []
    for t, T in zip(timestamps, np.asarray(poses)):
        translation, q = pose_to_translation_quaternion(T)
        rows.append(f"{float(t):.5f} " + " ".join(f"{v:19.15g}" for v in (*translation, *q)))
    write_atomic(path, "\n".join(rows) + "\n")


def read_4seasons_times(path: str | Path) -> FrameTimes:
    """4Seasons ``times.txt``: ``frame_id_ns t_sec exposure_ms`` per line.

    Raises:
        ValueError: a line without 3 values, a non-integer frame id, or timestamps that do not
            increase (file and line named).
    """
    path, lines = _lines(path)
    ids, times, exposures = [], [], []
    for number, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.split()
        if len(fields) != 3:
            raise _error(path, number, f"expected 3 values 'frame_id_ns t_sec exposure_ms', "
                                       f"found {len(fields)}", line)
        if not fields[0].isdigit():
            raise _error(path, number, "the frame id must be an integer (nanoseconds)", line)
        t, exposure = _floats(path, number, fields[1:], line, "'t_sec exposure_ms'")
        if times and t <= times[-1]:
            raise _error(path, number, f"timestamps must increase ({t} after {times[-1]})", line)
        ids.append(int(fields[0]))
        times.append(t)
        exposures.append(exposure)
    if not ids:
        raise ValueError(f"{path} lists no frames")
    return FrameTimes(np.asarray(ids, np.int64), np.asarray(times, np.float64),
                      np.asarray(exposures, np.float64))


def write_4seasons_times(path: str | Path, times: FrameTimes) -> None:
    """Write ``times.txt`` (atomically) in the 4Seasons layout."""
    rows = [f"{int(i)} {float(t):.10f} {float(e):.10f}"
            for i, t, e in zip(times.frame_ids, times.timestamps, times.exposures_ms)]
    write_atomic(path, "\n".join(rows) + "\n")


GNSS_COLUMNS = ("timestamp_ns", "tran_x", "tran_y", "tran_z", "quat_x", "quat_y", "quat_z",
                "quat_w", "scale", "fusion_quality")


def read_gnss_poses(path: str | Path) -> dict[str, np.ndarray]:
    """4Seasons ``GNSSPoses.txt``.

    The header line names 11 columns (``..., scale, fusion_quality, v3``) while the rows hold
    10 values; the rows are read by position as :data:`GNSS_COLUMNS` and the header is only
    skipped. Returns ``timestamps`` (s), ``frame_ids`` (ns), ``poses (N, 4, 4)``, ``scale`` and
    ``fusion_quality``.
    """
    path, lines = _lines(path)
    ids, poses, scale, quality = [], [], [], []
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f for f in text.split(",") if f.strip()]
        if len(fields) < len(GNSS_COLUMNS):
            raise _error(path, number, f"expected {len(GNSS_COLUMNS)} comma-separated values "
                                       f"({', '.join(GNSS_COLUMNS)}), found {len(fields)}", line)
        if not fields[0].strip().isdigit():
            raise _error(path, number, "the timestamp must be integer nanoseconds", line)
        values = _floats(path, number, fields[1:len(GNSS_COLUMNS)], line, "pose values")
        ids.append(int(fields[0]))
        poses.append(_pose(path, number, values[:7], line))
        scale.append(values[7])
        quality.append(values[8])
    if not ids:
        raise ValueError(f"{path} holds no poses")
    frame_ids = np.asarray(ids, np.int64)
    return {"frame_ids": frame_ids, "timestamps": frame_ids / 1e9, "poses": np.stack(poses),
            "scale": np.asarray(scale), "fusion_quality": np.asarray(quality)}


def read_4seasons_keyframe(path: str | Path) -> dict[str, object]:
    """One ``KeyFrameData/KeyFrame_<frame_id>.txt``.

    Layout: ``#``-titled blocks (timestamp; ``fx, fy, cx, cy, width, height, npoints``;
    camToWorld ``tx,ty,tz,qx,qy,qz,qw``; exposure), then the point cloud: one line
    ``u,v,idepth_scaled,idepth_hessian,maxRelBaseline,numGoodRes,status`` per point, each
    followed by a line of 8 colour values.

    Returns:
        ``frame_id`` (ns), ``intrinsics`` (fx, fy, cx, cy), ``image_size`` (W, H),
        ``T_world_cam (4, 4)``, ``points (P, 3)`` as ``u, v, inverse depth`` (1/m).
    """
    path, lines = _lines(path)
    blocks: dict[str, list[tuple[int, str]]] = {}
    title = None
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text:
            continue
        if text.startswith("#"):
            title = text.lstrip("#").strip().lower()
            blocks.setdefault(title, [])
        elif title is not None:
            blocks[title].append((number, text))

    def block(prefix: str) -> list[tuple[int, str]]:
        for name, rows in blocks.items():
            if name.startswith(prefix) and rows:
                return rows
        raise ValueError(f"{path}: no '# {prefix}...' block")

    number, text = block("timestamp")[0]
    if not text.isdigit():
        raise _error(path, number, "the timestamp must be integer nanoseconds", text)
    frame_id = int(text)
    number, text = block("fx")[0]
    intrinsics = _floats(path, number, text.split(","), text,
                         "'fx, fy, cx, cy, width, height, npoints'")
    if len(intrinsics) != 7:
        raise _error(path, number, "expected 7 values 'fx, fy, cx, cy, width, height, npoints'",
                     text)
    number, text = block("camtoworld")[0]
    pose_values = _floats(path, number, text.split(","), text, "'tx,ty,tz,qx,qy,qz,qw'")
    if len(pose_values) != 7:
        raise _error(path, number, "expected 7 values 'tx,ty,tz,qx,qy,qz,qw'", text)
    T_world_cam = _pose(path, number, pose_values, text)
    # The point rows sit under the '# color information' title; point and colour lines alternate.
    rows = next((r for name, r in blocks.items() if name.startswith("color information")), [])
    points = []
    for index in range(0, len(rows), 2):
        number, text = rows[index]
        fields = [f for f in text.split(",") if f.strip()]
        if len(fields) != 7:
            raise _error(path, number, "expected a point line of 7 values 'u,v,idepth_scaled,"
                                       "idepth_hessian,maxRelBaseline,numGoodRes,status'", text)
        points.append(_floats(path, number, fields[:3], text, "'u,v,idepth_scaled'"))
    return {"frame_id": frame_id, "intrinsics": np.asarray(intrinsics[:4]),
            "image_size": (int(intrinsics[4]), int(intrinsics[5])), "T_world_cam": T_world_cam,
            "points": np.asarray(points, np.float64).reshape(-1, 3)}


# OKVIS2 ---------------------------------------------------------------------------------------

OKVIS_HEADER = ("timestamp, p_WS_W_x, p_WS_W_y, p_WS_W_z, q_WS_x, q_WS_y, q_WS_z, q_WS_w, "
                "v_WS_W_x, v_WS_W_y, v_WS_W_z, b_g_x, b_g_y, b_g_z, b_a_x, b_a_y, b_a_z")


def read_okvis_csv(path: str | Path) -> Trajectory:
    """An OKVIS2 trajectory CSV: ``T_WS`` (sensor/IMU to world) per state.

    Rows are ``t_ns, p_x, p_y, p_z, q_x, q_y, q_z, q_w`` followed by any further columns
    (velocity, biases, keyframe id), comma separated with optional spaces and an optional
    trailing comma; a first line starting with ``timestamp`` (or ``#``) is the header.
    """
    path, lines = _lines(path)
    times, poses = [], []
    for number, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#") or text.lower().startswith("timestamp"):
            continue
        fields = [f.strip() for f in text.split(",")]
        if fields and fields[-1] == "":
            fields = fields[:-1]  # the trailing comma
        if len(fields) < 8 or "" in fields[:8]:
            raise _error(path, number, "expected at least 8 comma-separated values "
                                       "'t_ns, px, py, pz, qx, qy, qz, qw'", line)
        if not fields[0].isdigit():
            raise _error(path, number, "the timestamp must be integer nanoseconds", line)
        values = _floats(path, number, fields[1:8], line, "'px, py, pz, qx, qy, qz, qw'")
        times.append(int(fields[0]) / 1e9)
        poses.append(_pose(path, number, values, line))
    return _stack(path, times, poses)


def write_okvis_csv(path: str | Path, timestamps_ns: Sequence[int], poses: np.ndarray) -> None:
    """Write an OKVIS2-style CSV (header, pose, zero velocity and biases, trailing comma)."""
    rows = [OKVIS_HEADER]
    for t, T in zip(timestamps_ns, np.asarray(poses)):
        translation, q = pose_to_translation_quaternion(T)
        values = [*translation, *q] + [0.0] * 9
        rows.append(f"{int(t)}, " + ", ".join(f"{v:.18e}" for v in values) + ",")
    write_atomic(path, "\n".join(rows) + "\n")


def read_okvis_g2o_observations(path: str | Path, camera_index: int = 0
                                ) -> dict[float, set[int]]:
    """Landmark ids observed by camera ``camera_index`` per state, from OKVIS2's
    ``final_map.g2o``: ``{state timestamp (s): {landmark ids}}``.

    Reads ``VERTEX_SE3:QUAT_TIME id px py pz qx qy qz qw t_ns`` (the state's time) and
    ``EDGE_OBS state_id camera_idx keypoint_idx landmark_id u v ...``; other records are skipped.
    """
    path, lines = _lines(path)
    state_time: dict[int, float] = {}
    observed: dict[int, set[int]] = {}
    for number, line in enumerate(lines, 1):
        fields = line.split()
        if not fields:
            continue
        try:
            if fields[0] == "VERTEX_SE3:QUAT_TIME":
                state_time[int(fields[1])] = int(fields[9]) / 1e9
            elif fields[0] == "EDGE_OBS":
                if int(fields[2]) == camera_index:
                    observed.setdefault(int(fields[1]), set()).add(int(fields[4]))
        except (IndexError, ValueError):
            raise _error(path, number, f"malformed {fields[0]} record", line) from None
    missing = sorted(set(observed) - set(state_time))
    if missing:
        raise ValueError(f"{path}: EDGE_OBS records refer to states without a "
                         f"VERTEX_SE3:QUAT_TIME (ids {missing[:5]})")
    return {state_time[state]: ids for state, ids in observed.items()}


# Matching -------------------------------------------------------------------------------------

def match_timestamps(query: Sequence[float], reference: Sequence[float],
                     tolerance: float) -> np.ndarray:
    """Index of the nearest ``reference`` time for every ``query`` time, or -1 when the
    nearest is more than ``tolerance`` seconds away. ``reference`` need not be sorted."""
    query = np.asarray(query, np.float64)
    reference = np.asarray(reference, np.float64)
    if reference.size == 0:
        return np.full(query.shape, -1, np.int64)
    order = np.argsort(reference, kind="stable")
    ordered = reference[order]
    right = np.clip(np.searchsorted(ordered, query), 0, len(ordered) - 1)
    left = np.clip(right - 1, 0, len(ordered) - 1)
    nearer = np.where(np.abs(ordered[left] - query) <= np.abs(ordered[right] - query),
                      left, right)
    index = order[nearer]
    index[np.abs(reference[index] - query) > tolerance] = -1
    return index.astype(np.int64)


def read_folder_times(path: str | Path) -> tuple[list[str] | None, np.ndarray]:
    """``times.txt`` of the folder layout: ``<image stem> <t_sec>`` per line, or one ``t_sec``
    per line for the images in sorted order (``#`` comments skipped).

    Returns:
        The stems (None for the one-column form) and ``(N,)`` float64 seconds.
    """
    path, lines = _lines(path)
    stems: list[str] = []
    times: list[float] = []
    columns = None
    for number, line in enumerate(lines, 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.replace(",", " ").split()
        if columns is None:
            columns = len(fields)
        if len(fields) != columns or columns not in (1, 2):
            raise _error(path, number, "expected '<image stem> <t_sec>' or '<t_sec>' on every "
                                       "line (the same form throughout)", line)
        (t,) = _floats(path, number, fields[-1:], line, "a timestamp in seconds")
        if times and t < times[-1]:
            raise _error(path, number, f"timestamps must not decrease ({t} after {times[-1]})",
                         line)
        if columns == 2:
            stems.append(fields[0])
        times.append(t)
    if not times:
        raise ValueError(f"{path} lists no timestamps")
    return (stems if columns == 2 else None), np.asarray(times, np.float64)
