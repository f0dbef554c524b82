"""Convert Waymo Open Perception TFRecord segments into the layout ``data=waymo`` reads.

    dg-waymo-convert /data/waymo/validation/*.tfrecord --out /data/waymo_dg/validation

Needs ``waymo-open-dataset`` (and TensorFlow), imported only when this script runs; the project
does not depend on it. Per segment it writes (``docs/datasets.md``)::

    <out>/<segment>/
      calib.json          K (3x3, of the undistorted images), image_size [W, H], T_vehicle_cam
                          (4x4, camera-to-vehicle in OpenCV axes), depth_scale, speed_threshold
      images/<i:06d>.jpg  the FRONT camera, undistorted
      vehicle_poses.txt   TUM: t_sec, vehicle-to-world
      depth/<i:06d>.png   16-bit LiDAR depth of the image (depth_scale units per metre, 0 none)
      masks/<i:06d>.png   16-bit instance ids of the projected 3D boxes (0 = background)
      instances.json      {"<id>": {"track": Waymo id, "type": Waymo label type, "max_speed": m/s,
                                    "is_moving": max_speed > speed_threshold,
                                    "size": [length, width, height]}}
      boxes.json          {"<frame index>": {"<id>": T_world_box (16 values, row-major)}}

The numpy parts (axes, boxes, masks, depth) are plain functions below and tested without Waymo's
package.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

# Waymo's camera frame is x forward, y left, z up; OpenCV's is x right, y down, z forward.
# Columns: the OpenCV axes written in Waymo camera coordinates (X_waymo = R X_opencv).
R_WAYMO_OPENCV = np.array([[0.0, 0.0, 1.0],
                           [-1.0, 0.0, 0.0],
                           [0.0, -1.0, 0.0]])
DEFAULT_SPEED_THRESHOLD = 1.0  # m/s: slower boxes count as parked (label noise is ~0.2 m/s)
DEPTH_SCALE = 256.0  # 16-bit depth PNG units per metre (KITTI style, up to 256 m)


def waymo_camera_to_opencv(T_vehicle_camera: np.ndarray) -> np.ndarray:
    """Camera-to-vehicle extrinsic of a Waymo camera (x-forward axes) -> the same camera with
    OpenCV axes (x right, y down, z forward)."""
    T = np.eye(4)
    T[:3, :3] = R_WAYMO_OPENCV
    return np.asarray(T_vehicle_camera, np.float64) @ T


def waymo_intrinsics(intrinsic: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    """Waymo's ``[f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3]`` -> ``K (3, 3)`` and OpenCV
    distortion ``(k1, k2, p1, p2, k3)``."""
    f_u, f_v, c_u, c_v, k1, k2, p1, p2, k3 = (float(v) for v in intrinsic)
    K = np.array([[f_u, 0.0, c_u], [0.0, f_v, c_v], [0.0, 0.0, 1.0]])
    return K, np.array([k1, k2, p1, p2, k3])


def box_corners(center: Sequence[float], length: float, width: float, height: float,
                heading: float) -> np.ndarray:
    """``(8, 3)`` corners of a Waymo 3D box (centre, extent along its heading x / y / z, yaw
    ``heading`` about the vehicle z axis), in the box's frame (the vehicle frame)."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    local = signs * np.array([length, width, height]) / 2.0
    c, s = np.cos(heading), np.sin(heading)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return local @ R.T + np.asarray(center, np.float64)


def box_pose(center: Sequence[float], heading: float) -> np.ndarray:
    """``(4, 4)`` box-to-vehicle transform of a Waymo box (yaw ``heading`` about z)."""
    c, s = np.cos(heading), np.sin(heading)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = np.asarray(center, np.float64)
    return T


def box_speed(speed_x: float, speed_y: float) -> float:
    """Ground speed of a box, m/s (Waymo's ``metadata.speed_x / speed_y``)."""
    return float(np.hypot(speed_x, speed_y))


def project_points(points_vehicle: np.ndarray, T_vehicle_cam: np.ndarray,
                   K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels ``(N, 2)`` and depths ``(N,)`` of vehicle-frame points in an OpenCV camera."""
    points = np.asarray(points_vehicle, np.float64).reshape(-1, 3)
    T_cam_vehicle = np.linalg.inv(T_vehicle_cam)
    camera = points @ T_cam_vehicle[:3, :3].T + T_cam_vehicle[:3, 3]
    z = camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        pixels = (camera @ np.asarray(K, np.float64).T)[:, :2] / z[:, None]
    return pixels, z


def boxes_to_instance_mask(boxes: Iterable[tuple[int, np.ndarray]], T_vehicle_cam: np.ndarray,
                           K: np.ndarray, image_size: tuple[int, int],
                           min_depth: float = 0.5) -> np.ndarray:
    """``(H, W)`` uint16 instance map: each box ``(id, corners (8, 3) vehicle frame)`` filled
    as the convex hull of its projected corners, far boxes first so near ones occlude them.
    Boxes with fewer than 3 corners in front of the camera are skipped (the hull of the visible
    corners approximates a box cut by the image plane)."""
    import cv2

    width, height = image_size
    mask = np.zeros((height, width), np.uint16)
    drawn = []
    for instance_id, corners in boxes:
        pixels, z = project_points(corners, T_vehicle_cam, K)
        front = z > min_depth
        if front.sum() < 3:
            continue
        drawn.append((float(np.median(z[front])), int(instance_id), pixels[front]))
    for _, instance_id, pixels in sorted(drawn, key=lambda item: -item[0]):
        hull = cv2.convexHull(np.round(pixels).astype(np.int32).reshape(-1, 1, 2))
        cv2.fillConvexPoly(mask, hull, int(instance_id))
    return mask


def lidar_depth_image(points_vehicle: np.ndarray, T_vehicle_cam: np.ndarray, K: np.ndarray,
                      image_size: tuple[int, int], fill_radius: int = 2) -> np.ndarray:
    """``(H, W)`` float32 z-depth of LiDAR points in the image (nearest point per pixel, NaN
    none), with holes filled from the nearest-in-depth point within ``fill_radius`` pixels
    (LiDAR is sparse; keypoints need depth at their pixel)."""
    import cv2

    width, height = image_size
    pixels, z = project_points(points_vehicle, T_vehicle_cam, K)
    u, v = np.round(pixels[:, 0]), np.round(pixels[:, 1])
    keep = (z > 0.1) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
    inverse = np.zeros(height * width, np.float32)
    np.maximum.at(inverse, (v[keep] * width + u[keep]).astype(np.int64),
                  (1.0 / z[keep]).astype(np.float32))
    inverse = inverse.reshape(height, width)
    if fill_radius > 0:
        # The largest inverse depth nearby is the nearest surface: dilation fills holes only.
        kernel = np.ones((2 * fill_radius + 1, 2 * fill_radius + 1), np.uint8)
        inverse = np.where(inverse > 0, inverse, cv2.dilate(inverse, kernel))
    with np.errstate(divide="ignore"):
        depth = np.where(inverse > 0, 1.0 / inverse, np.nan)
    return depth.astype(np.float32)


# Reading TFRecords (needs waymo-open-dataset) -------------------------------------------------

def _convert_segment(path: Path, out: Path, speed_threshold: float, camera_name: str) -> None:
    import cv2
    import tensorflow as tf
    from waymo_open_dataset import dataset_pb2
    from waymo_open_dataset.utils import frame_utils

    from dg_plugin.depth import save_depth_png
    from dg_plugin.io import write_atomic
    from dg_plugin.io.poses import write_tum

    camera_id = getattr(dataset_pb2.CameraName, camera_name)
    track_ids: dict[str, int] = {}
    instances: dict[int, dict] = {}
    stamps, vehicle_poses = [], []
    box_poses: dict[str, dict[str, list[float]]] = {}
    K = distortion = T_vehicle_cam = image_size = None
    folder = None
    for index, record in enumerate(tf.data.TFRecordDataset(str(path), compression_type="")):
        frame = dataset_pb2.Frame()
        frame.ParseFromString(bytes(record.numpy()))
        if folder is None:
            folder = out / frame.context.name
            calibration = next(c for c in frame.context.camera_calibrations
                               if c.name == camera_id)
            K, distortion = waymo_intrinsics(calibration.intrinsic)
            T_vehicle_cam = waymo_camera_to_opencv(
                np.asarray(calibration.extrinsic.transform).reshape(4, 4))
            image_size = (int(calibration.width), int(calibration.height))
        image = next(i for i in frame.images if i.name == camera_id)
        raw = cv2.imdecode(np.frombuffer(image.image, np.uint8), cv2.IMREAD_COLOR)
        undistorted = cv2.undistort(raw, K, distortion)
        ok, jpeg = cv2.imencode(".jpg", undistorted, [cv2.IMWRITE_JPEG_QUALITY, 95])
        write_atomic(folder / "images" / f"{index:06d}.jpg", jpeg.tobytes())
        stamps.append(frame.timestamp_micros * 1e-6)
        vehicle_poses.append(np.asarray(frame.pose.transform).reshape(4, 4))
        box_poses[str(index)] = {}

        boxes = []
        for label in frame.laser_labels:
            box = label.box
            instance_id = track_ids.setdefault(label.id, len(track_ids) + 1)
            speed = box_speed(label.metadata.speed_x, label.metadata.speed_y)
            info = instances.setdefault(instance_id, {"track": label.id, "type": int(label.type),
                                                      "max_speed": 0.0,
                                                      "size": [box.length, box.width, box.height]})
            info["max_speed"] = max(info["max_speed"], speed)
            T_world_box = vehicle_poses[-1] @ box_pose([box.center_x, box.center_y, box.center_z],
                                                       box.heading)
            box_poses[str(index)][str(instance_id)] = T_world_box.reshape(-1).tolist()
            boxes.append((instance_id, box_corners([box.center_x, box.center_y, box.center_z],
                                                   box.length, box.width, box.height,
                                                   box.heading)))
        mask = boxes_to_instance_mask(boxes, T_vehicle_cam, K, image_size)
        ok, png = cv2.imencode(".png", mask)
        write_atomic(folder / "masks" / f"{index:06d}.png", png.tobytes())

        range_images, projections, _, top_pose = \
            frame_utils.parse_range_image_and_camera_projection(frame)
        points, _ = frame_utils.convert_range_image_to_point_cloud(frame, range_images,
                                                                   projections, top_pose)
        depth = lidar_depth_image(np.concatenate(points, 0), T_vehicle_cam, K, image_size)
        (folder / "depth").mkdir(parents=True, exist_ok=True)
        save_depth_png(folder / "depth" / f"{index:06d}.png", depth, DEPTH_SCALE)
    if folder is None:
        raise ValueError(f"{path} holds no frames")
    for info in instances.values():
        info["is_moving"] = bool(info["max_speed"] > speed_threshold)
    write_tum(folder / "vehicle_poses.txt", stamps, np.stack(vehicle_poses))
    write_atomic(folder / "boxes.json", json.dumps(box_poses))
    write_atomic(folder / "instances.json", json.dumps({str(k): v for k, v in instances.items()},
                                                       indent=1))
    # calib.json last: data=waymo only reads segments that have it.
    write_atomic(folder / "calib.json", json.dumps({
        "K": K.tolist(), "image_size": list(image_size), "T_vehicle_cam": T_vehicle_cam.tolist(),
        "camera": camera_name, "depth_scale": DEPTH_SCALE, "speed_threshold": speed_threshold},
        indent=1))


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("segments", nargs="+", type=Path, help="Waymo .tfrecord segment files")
    parser.add_argument("--out", type=Path, required=True, help="output folder (one per split)")
    parser.add_argument("--speed-threshold", type=float, default=DEFAULT_SPEED_THRESHOLD,
                        help="boxes faster than this (m/s) at some frame are moving")
    parser.add_argument("--camera", default="FRONT", help="Waymo camera name")
    args = parser.parse_args(argv)
    try:
        import waymo_open_dataset  # noqa: F401
    except ImportError:
        parser.error("needs the waymo-open-dataset package (the build matching your "
                     "TensorFlow, e.g. waymo-open-dataset-tf-2-12-0); it is not a dg_plugin "
                     "dependency")
    for path in args.segments:
        print(f"converting {path}")
        _convert_segment(path, args.out, args.speed_threshold, args.camera)


if __name__ == "__main__":
    main()
