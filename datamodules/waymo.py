"""``data=waymo``: Waymo Open Perception segments converted by ``dg_plugin/io/waymo_convert.py``.

``data.root`` holds segment folders (at any depth, e.g. ``training/<segment>`` and
``validation/<segment>``; a sequence is named by its path relative to the root), each::

    calib.json          K, image_size, T_vehicle_cam (OpenCV axes), depth_scale
    images/<i:06d>.jpg  front camera, undistorted
    vehicle_poses.txt   TUM: vehicle-to-world
    depth/<i:06d>.png   16-bit LiDAR depth
    masks/<i:06d>.png   16-bit instance ids of the 3D boxes
    instances.json      per id: track, type, max_speed, is_moving, size
    boxes.json          per frame: box-to-world pose of every box

The front camera is monocular: depth comes from the LiDAR files and there are no stereo pairs.
Camera poses are ``T_world_vehicle @ T_vehicle_cam``. The boxes are ground truth: a box moves
in a pair when it is faster than the converter's speed threshold at some frame (``is_moving``)
and its corners move more than the pipeline's ``MIN_TRUE_MOTION`` between the two frames, so
val/test pairs carry true moving flags (``has_moving_gt``); training uses the pipeline's Chamfer
test on the masks as everywhere else.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Sequence

import numpy as np

from datamodules.sequences import ImageSequence, SequenceDataModule
from dg_plugin.io.poses import read_tum


def read_waymo_calib(path: Path) -> dict[str, Any]:
    """``calib.json`` of a converted segment, checked (errors name the file and key)."""
    if not path.is_file():
        raise FileNotFoundError(f"{path} does not exist; convert the segment with "
                                f"dg_plugin/io/waymo_convert.py")
    try:
        data = json.loads(path.read_text())
    except ValueError as error:
        raise ValueError(f"{path} is not valid JSON ({error})") from None
    for key, shape in (("K", (3, 3)), ("T_vehicle_cam", (4, 4)), ("image_size", (2,))):
        try:
            value = np.asarray(data[key], np.float64)
        except KeyError:
            raise ValueError(f"{path}: missing key {key!r}") from None
        except (TypeError, ValueError):
            value = np.zeros(0)
        if value.shape != shape or not np.isfinite(value).all():
            raise ValueError(f"{path}: {key} must have shape {shape}, got {data[key]!r}")
    return data


class WaymoDataModule(SequenceDataModule):
    """Converted Waymo segments (module docstring); evaluation data of the paper.

    ``depth`` is always ``file`` (LiDAR) and ``stereo_fraction`` 0 (one camera).
    """

    dataset = "waymo"

    def __init__(self, root: str | None, cache_dir: str,
                 val_sequences: Sequence[str] = ("validation/*",),
                 test_sequences: Sequence[str] = ("validation/*",), stride: int = 5,
                 **kwargs: Any) -> None:
        kwargs.update(depth="file", stereo_fraction=0.0)
        super().__init__(root, cache_dir, val_sequences=val_sequences,
                         test_sequences=test_sequences, stride=stride, **kwargs)

    def root_help(self) -> str:
        return ("segments converted by dg_plugin/io/waymo_convert.py (each with calib.json, images/, "
                "vehicle_poses.txt, depth/, masks/, instances.json), e.g. training/<segment> and "
                "validation/<segment>. Download the Perception TFRecords from "
                "https://waymo.com/open and convert them first")

    def available_sequences(self) -> list[str]:
        return sorted(str(p.parent.relative_to(self.root)) for p in self.root.rglob("calib.json"))

    def masks_location(self, name: str) -> str:
        return f"{self.root / name / 'masks'} does not exist"

    def load_sequence(self, name: str) -> ImageSequence:
        folder = self.root / name
        calib = read_waymo_calib(folder / "calib.json")
        images = sorted((folder / "images").glob("*.jpg"))
        trajectory = read_tum(folder / "vehicle_poses.txt")
        if len(images) != len(trajectory.timestamps):
            raise ValueError(f"{folder / 'vehicle_poses.txt'} has {len(trajectory.timestamps)} "
                             f"poses for {len(images)} images in {folder / 'images'}")
        stems = [p.stem for p in images]
        poses = trajectory.poses @ np.asarray(calib["T_vehicle_cam"], np.float64)
        masks_dir = folder / "masks"
        masks = [str(masks_dir / f"{s}.png") for s in stems] if masks_dir.is_dir() else None
        instances, instance_poses = self._truth(folder, len(images))
        size = tuple(int(v) for v in calib["image_size"])
        return ImageSequence(name, np.asarray(calib["K"], np.float64), 0.0, size,
                             trajectory.timestamps, [str(p) for p in images], None, poses,
                             depth_paths=[str(folder / "depth" / f"{s}.png") for s in stems],
                             depth_scale=float(calib.get("depth_scale", 256.0)),
                             mask_paths=masks, instances=instances,
                             instance_poses=instance_poses)

    def _truth(self, folder: Path, num_frames: int
               ) -> tuple[dict[int, Any] | None, list[dict[int, np.ndarray]] | None]:
        """Instances (with their box) and per-frame box poses. A box never faster than the
        converter's speed threshold keeps its first pose, so label jitter of parked cars does
        not count as motion."""
        if not (folder / "instances.json").is_file():
            return None, None
        path = folder / "instances.json"
        try:
            listed = json.loads(path.read_text())
            instances = {int(k): SimpleNamespace(
                is_moving=bool(v["is_moving"]), track=v.get("track"),
                boxes=[((0.0, 0.0, 0.0), tuple(float(x) / 2 for x in v["size"]), 0.0)])
                for k, v in listed.items()}
            path = folder / "boxes.json"
            boxes = json.loads(path.read_text())
            poses: list[dict[int, np.ndarray]] = []
            first: dict[int, np.ndarray] = {}
            for index in range(num_frames):
                frame_poses = {}
                for key, values in boxes.get(str(index), {}).items():
                    pose = np.asarray(values, np.float64).reshape(4, 4)
                    first.setdefault(int(key), pose)
                    frame_poses[int(key)] = pose if instances[int(key)].is_moving \
                        else first[int(key)]
                poses.append(frame_poses)
        except (OSError, ValueError, KeyError, TypeError) as error:
            raise ValueError(f"{path} is missing or malformed ({type(error).__name__}: {error}); "
                             f"see dg_plugin/io/waymo_convert.py for the layout") from None
        return instances, poses
