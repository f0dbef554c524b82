"""Camera calibration files of real datasets, and fisheye stereo rectification.

- 4Seasons undistorted calibration (:func:`read_4seasons_camera`,
  :func:`read_4seasons_stereo`): ``undistorted_calib_<i>.txt`` is ``Pinhole fx fy cx cy 0 0 0 0``,
  the input size, ``crop``, the output size; ``undistorted_calib_stereo.txt`` the 4x4
  ``T_cam1_cam0`` of the rectified pair.
- Kalibr camchain YAML (:func:`read_kalibr_camchain`): ``cam0``, ``cam1``, ... with
  ``intrinsics [fu, fv, pu, pv]``, ``distortion_model``, ``distortion_coeffs``, ``resolution
  [W, H]``, ``T_cam_imu`` and, from the second camera on, ``T_cn_cnm1`` (previous camera to this
  one). Rectified with OpenCV's fisheye model (:func:`rectify_fisheye_stereo`) when the model
  is ``equidistant``.
- The ``data=folder`` ``calib.yaml`` (:func:`read_folder_calib`): ``K``, ``baseline`` and
  optional ``image_size`` and ``depth_scale``.

Errors name the file and, for YAML, the line of the offending entry.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np


def _text(path: str | Path) -> tuple[Path, str]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist")
    return path, path.read_text()


def _matrix(path: Path, rows: list[tuple[int, str]], shape: tuple[int, int]) -> np.ndarray:
    values = []
    for number, line in rows:
        try:
            values.append([float(v) for v in line.replace(",", " ").split()])
        except ValueError:
            raise ValueError(f"{path}, line {number}: expected numbers, got {line!r}") from None
        if len(values[-1]) != shape[1]:
            raise ValueError(f"{path}, line {number}: expected {shape[1]} numbers, found "
                             f"{len(values[-1])}")
    if len(values) != shape[0]:
        raise ValueError(f"{path}: expected {shape[0]} rows of {shape[1]} numbers, found "
                         f"{len(values)}")
    matrix = np.asarray(values, np.float64)
    if not np.isfinite(matrix).all():
        raise ValueError(f"{path}: non-finite value in the matrix")
    return matrix


# 4Seasons -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PinholeCamera:
    """Attributes: ``K (3, 3)`` and ``image_size`` (W, H) of an undistorted camera."""

    K: np.ndarray
    image_size: tuple[int, int]


def read_4seasons_camera(path: str | Path) -> PinholeCamera:
    """``undistorted_calib_<i>.txt``: ``Pinhole fx fy cx cy 0 0 0 0`` / ``W H`` / ``crop`` /
    ``W H``. The output size (last line) is the size of the undistorted images."""
    path, text = _text(path)
    lines = [(n, l.strip()) for n, l in enumerate(text.splitlines(), 1) if l.strip()]
    if len(lines) != 4:
        raise ValueError(f"{path}: expected 4 lines (Pinhole fx fy cx cy ..., W H, crop, W H), "
                         f"found {len(lines)}")
    number, first = lines[0]
    fields = first.split()
    if fields[0] != "Pinhole":
        raise ValueError(f"{path}, line {number}: expected the undistorted 'Pinhole' model, got "
                         f"{fields[0]!r} (use undistorted_calib_*.txt, not calib_*.txt)")
    try:
        fx, fy, cx, cy = (float(v) for v in fields[1:5])
    except ValueError:
        raise ValueError(f"{path}, line {number}: expected 'Pinhole fx fy cx cy ...', got "
                         f"{first!r}") from None
    if len(fields) < 5 or any(abs(float(v)) > 0 for v in fields[5:]):
        raise ValueError(f"{path}, line {number}: an undistorted camera has zero distortion, "
                         f"got {first!r}")
    number, last = lines[3]
    try:
        width, height = (int(v) for v in last.split())
    except ValueError:
        raise ValueError(f"{path}, line {number}: expected the image size 'W H', got "
                         f"{last!r}") from None
    if min(fx, fy, width, height) <= 0:
        raise ValueError(f"{path}: focal lengths and image size must be positive")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return PinholeCamera(K, (width, height))


def read_4seasons_stereo(path: str | Path) -> np.ndarray:
    """``undistorted_calib_stereo.txt``: the ``(4, 4)`` ``T_cam1_cam0`` (X_cam1 = T X_cam0)."""
    path, text = _text(path)
    rows = [(n, l.strip()) for n, l in enumerate(text.splitlines(), 1) if l.strip()]
    return _matrix(path, rows, (4, 4))


def rectified_baseline(T_cam1_cam0: np.ndarray, source: str = "T_cam1_cam0",
                       tolerance: float = 1e-6) -> float:
    """The baseline of a rectified rig (right camera at ``+baseline`` along the left x axis).

    Raises:
        ValueError: the transform is not a pure translation along -x (not rectified).
    """
    T = np.asarray(T_cam1_cam0, np.float64)
    if (np.abs(T[:3, :3] - np.eye(3)).max() > tolerance or np.abs(T[1:3, 3]).max() > tolerance
            or T[0, 3] >= 0):
        raise ValueError(f"{source} is not a rectified pair (identity rotation, translation "
                         f"(-baseline, 0, 0)); got\n{T}")
    return float(-T[0, 3])


# Kalibr ---------------------------------------------------------------------------------------

def _yaml_lines(text: str) -> dict[tuple[str, ...], int]:
    """1-based line of every mapping key of a YAML document, by key path."""
    import yaml

    lines: dict[tuple[str, ...], int] = {}

    def walk(node: Any, prefix: tuple[str, ...]) -> None:
        if isinstance(node, yaml.MappingNode):
            for key, value in node.value:
                path = prefix + (str(key.value),)
                lines[path] = key.start_mark.line + 1
                walk(value, path)

    walk(yaml.compose(text), ())
    return lines


def _load_yaml(path: Path, text: str) -> tuple[Any, dict[tuple[str, ...], int]]:
    import yaml

    try:
        return yaml.safe_load(text), _yaml_lines(text)
    except yaml.YAMLError as error:
        mark = getattr(error, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        raise ValueError(f"{path}{where}: not valid YAML ({error})") from None


@dataclass(frozen=True)
class KalibrCamera:
    """One camera of a Kalibr camchain.

    Attributes:
        name: ``cam0``, ``cam1``, ...
        intrinsics: ``(fu, fv, pu, pv)``.
        distortion_model: e.g. ``equidistant``, ``radtan``.
        distortion_coeffs: ``(4,)`` (equidistant k1..k4, radtan k1 k2 p1 p2).
        resolution: (W, H).
        T_cam_imu: ``(4, 4)`` IMU to this camera, or None.
        T_cn_cnm1: ``(4, 4)`` previous camera to this one, None for ``cam0``.
    """

    name: str
    intrinsics: tuple[float, float, float, float]
    distortion_model: str
    distortion_coeffs: np.ndarray
    resolution: tuple[int, int]
    T_cam_imu: np.ndarray | None
    T_cn_cnm1: np.ndarray | None

    @property
    def K(self) -> np.ndarray:
        fu, fv, pu, pv = self.intrinsics
        return np.array([[fu, 0.0, pu], [0.0, fv, pv], [0.0, 0.0, 1.0]])


def read_kalibr_camchain(path: str | Path) -> dict[str, KalibrCamera]:
    """A Kalibr ``camchain.yaml`` -> ``{cam name: KalibrCamera}`` in file order.

    Raises:
        ValueError: invalid YAML, a camera without a required field, or a field of the wrong
            shape; the message names the file, the line and the field.
    """
    path, text = _text(path)
    data, lines = _load_yaml(path, text)
    if not isinstance(data, dict) or not any(str(k).startswith("cam") for k in data):
        raise ValueError(f"{path}: expected a Kalibr camchain with cam0, cam1, ... entries")
    cameras: dict[str, KalibrCamera] = {}
    for name, entry in data.items():
        name = str(name)
        if not name.startswith("cam"):
            continue
        where = f"{path}, line {lines.get((name,), 0)}, {name}"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: expected a mapping of camera fields")

        def field(key: str, length: int | None = None, required: bool = True) -> Any:
            if key not in entry:
                if required:
                    raise ValueError(f"{where}: missing field '{key}'")
                return None
            value = entry[key]
            line = lines.get((name, key), 0)
            if length is not None:
                try:
                    array = np.asarray(value, np.float64)
                except (TypeError, ValueError):
                    array = np.zeros(0)
                if array.shape != ((length,) if length > 0 else (4, 4)) or \
                        not np.isfinite(array).all():
                    shape = f"{length} numbers" if length > 0 else "a 4x4 matrix"
                    raise ValueError(f"{path}, line {line}, {name}.{key}: expected {shape}, got "
                                     f"{value!r}")
                return array
            return value

        intrinsics = field("intrinsics", 4)
        resolution = field("resolution", 2)
        model = field("distortion_model")
        coeffs = np.asarray(field("distortion_coeffs"), np.float64).reshape(-1)
        T_cam_imu = field("T_cam_imu", 0, required=False)
        T_prev = field("T_cn_cnm1", 0, required=False)
        if cameras and T_prev is None:
            # Some camchains (4Seasons) store the pair transform at the top level instead;
            # otherwise both cameras' T_cam_imu give it.
            previous = list(cameras.values())[-1]
            top_key = f"T_{name}_{previous.name}"
            if top_key in data:
                T_prev = np.asarray(data[top_key], np.float64)
                if T_prev.shape != (4, 4):
                    raise ValueError(f"{path}, line {lines.get((top_key,), 0)}, {top_key}: "
                                     f"expected a 4x4 matrix")
            elif T_cam_imu is not None and previous.T_cam_imu is not None:
                T_prev = T_cam_imu @ np.linalg.inv(previous.T_cam_imu)
            else:
                raise ValueError(f"{where}: missing field 'T_cn_cnm1' (transform from "
                                 f"{previous.name}), and no {top_key} or T_cam_imu of both "
                                 f"cameras to derive it")
        cameras[name] = KalibrCamera(name, tuple(float(v) for v in intrinsics), str(model),
                                     coeffs, (int(resolution[0]), int(resolution[1])),
                                     T_cam_imu, T_prev)
    return cameras


@dataclass(frozen=True)
class RectifiedStereo:
    """A rectified pair built from two calibrated cameras.

    Attributes:
        K: ``(3, 3)`` intrinsics shared by both rectified images.
        baseline: metres (right camera at ``+baseline`` along the rectified left x axis).
        image_size: (W, H).
        R_rect_cam0: ``(3, 3)`` rotation from the raw left camera into the rectified one
            (``X_rect = R X_cam0``); a rectified left pose is ``T_world_cam0 @ [R^T 0; 0 1]``.
        R_rect_cam1: the same for the right camera.
        maps0, maps1: ``cv2.remap`` maps ``(map_x, map_y)`` of the left and right images.
    """

    K: np.ndarray
    baseline: float
    image_size: tuple[int, int]
    R_rect_cam0: np.ndarray
    R_rect_cam1: np.ndarray
    maps0: tuple[np.ndarray, np.ndarray]
    maps1: tuple[np.ndarray, np.ndarray]

    def rectify(self, image: np.ndarray, side: int) -> np.ndarray:
        """Remap a raw image of camera ``side`` (0 left, 1 right) into the rectified pair."""
        import cv2

        map_x, map_y = self.maps0 if side == 0 else self.maps1
        return cv2.remap(np.asarray(image), map_x, map_y, cv2.INTER_LINEAR)


def rectify_fisheye_stereo(cam0: KalibrCamera, cam1: KalibrCamera,
                           balance: float = 0.0) -> RectifiedStereo:
    """Rectify an equidistant (fisheye) pair with ``cv2.fisheye.stereoRectify``.

    ``cam1.T_cn_cnm1`` is the cam0-to-cam1 transform, OpenCV's ``(R, T)``. ``balance`` trades
    black borders (1) against cropping (0), as in OpenCV.
    """
    import cv2

    for camera in (cam0, cam1):
        if camera.distortion_model != "equidistant":
            raise ValueError(f"{camera.name} has distortion model {camera.distortion_model!r}; "
                             f"fisheye rectification needs 'equidistant'")
        if camera.distortion_coeffs.shape != (4,):
            raise ValueError(f"{camera.name}: equidistant distortion needs 4 coefficients, got "
                             f"{camera.distortion_coeffs.tolist()}")
    if cam1.T_cn_cnm1 is None:
        raise ValueError(f"{cam1.name} has no T_cn_cnm1 (the transform from {cam0.name})")
    size = cam0.resolution
    R = np.ascontiguousarray(cam1.T_cn_cnm1[:3, :3])
    T = np.ascontiguousarray(cam1.T_cn_cnm1[:3, 3])
    D0 = cam0.distortion_coeffs.reshape(4, 1)
    D1 = cam1.distortion_coeffs.reshape(4, 1)
    R0, R1, P0, P1, _ = cv2.fisheye.stereoRectify(
        cam0.K, D0, cam1.K, D1, size, R, T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY,
        newImageSize=size, balance=balance, fov_scale=1.0)
    maps0 = cv2.fisheye.initUndistortRectifyMap(cam0.K, D0, R0, P0, size, cv2.CV_32FC1)
    maps1 = cv2.fisheye.initUndistortRectifyMap(cam1.K, D1, R1, P1, size, cv2.CV_32FC1)
    baseline = float(-P1[0, 3] / P1[0, 0])
    if baseline <= 0:
        raise ValueError(f"{cam1.name} is not to the right of {cam0.name} after rectification "
                         f"(baseline {baseline:.4f} m); swap the cameras")
    return RectifiedStereo(np.asarray(P0[:3, :3], np.float64), baseline, tuple(size),
                           np.asarray(R0, np.float64), np.asarray(R1, np.float64), maps0, maps1)


# data=folder calib.yaml -----------------------------------------------------------------------

@dataclass(frozen=True)
class FolderCalib:
    """Attributes: ``K (3, 3)``, ``baseline`` metres (0: no right images), ``image_size``
    (W, H) or None, ``depth_scale`` (16-bit depth PNG units per metre)."""

    K: np.ndarray
    baseline: float
    image_size: tuple[int, int] | None
    depth_scale: float


def read_folder_calib(path: str | Path) -> FolderCalib:
    """``calib.yaml`` of the folder layout.

    Keys: ``K`` as ``[fx, fy, cx, cy]`` or a 3x3 matrix; ``baseline`` in metres (the right
    camera sits at ``+baseline`` along the left camera's x axis of the rectified pair);
    optional ``image_size: [W, H]`` and ``depth_scale`` (default 1000: millimetre PNGs).
    """
    path, text = _text(path)
    data, lines = _load_yaml(path, text)
    if not isinstance(data, Mapping):
        raise ValueError(f"{path}: expected a mapping with K and baseline")
    for key in ("K", "baseline"):
        if key not in data:
            raise ValueError(f"{path}: missing key '{key}' (expected K: [fx, fy, cx, cy] and "
                             f"baseline: metres)")

    def line(key: str) -> int:
        return lines.get((key,), 0)

    try:
        K = np.asarray(data["K"], np.float64)
    except (TypeError, ValueError):
        K = np.zeros(0)
    if K.shape == (4,):
        K = np.array([[K[0], 0.0, K[2]], [0.0, K[1], K[3]], [0.0, 0.0, 1.0]])
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{path}, line {line('K')}: K must be [fx, fy, cx, cy] or a 3x3 matrix "
                         f"with positive focal lengths, got {data['K']!r}")
    try:
        baseline = float(data["baseline"])
    except (TypeError, ValueError):
        baseline = float("nan")
    if not np.isfinite(baseline) or baseline < 0:
        raise ValueError(f"{path}, line {line('baseline')}: baseline must be a non-negative "
                         f"number of metres, got {data['baseline']!r}")
    size = data.get("image_size")
    if size is not None:
        if not (isinstance(size, (list, tuple)) and len(size) == 2 and
                all(isinstance(v, int) and v > 0 for v in size)):
            raise ValueError(f"{path}, line {line('image_size')}: image_size must be [W, H] "
                             f"positive integers, got {size!r}")
        size = (int(size[0]), int(size[1]))
    scale = data.get("depth_scale", 1000.0)
    if not isinstance(scale, (int, float)) or scale <= 0:
        raise ValueError(f"{path}, line {line('depth_scale')}: depth_scale must be a positive "
                         f"number, got {scale!r}")
    return FolderCalib(K, baseline, size, float(scale))


def write_folder_calib(path: str | Path, K: np.ndarray, baseline: float,
                       image_size: tuple[int, int] | None = None,
                       depth_scale: float = 1000.0) -> None:
    """Write a folder-layout ``calib.yaml`` (atomically)."""
    from dg_plugin.io import write_atomic

    K = np.asarray(K, np.float64)
    fx, fy, cx, cy = (repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    text = (f"K: [{fx}, {fy}, {cx}, {cy}]  # fx, fy, cx, cy (pixels)\n"
            f"baseline: {float(baseline)!r}  # metres, right camera at +x of the left one\n"
            f"depth_scale: {float(depth_scale)!r}  # 16-bit depth PNG units per metre\n")
    if image_size is not None:
        text += f"image_size: [{int(image_size[0])}, {int(image_size[1])}]  # W, H\n"
    write_atomic(path, text)
