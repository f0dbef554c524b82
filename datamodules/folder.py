"""``data=folder``: any rectified stereo (or monocular + depth) recording in a documented layout.

``data.root`` is one sequence folder or a folder of them (each with a ``calib.yaml``)::

    <sequence>/
      images/left/<stem>.png|jpg     rectified left images, sorted by name
      images/right/<stem>.png|jpg    rectified right images, same stems (optional with depth/)
      times.txt                      '<stem> <t_sec>' per line, or one '<t_sec>' per sorted image
      trajectory.txt                 TUM 't tx ty tz qx qy qz qw': left camera to world, OpenCV
      calib.yaml                     K: [fx, fy, cx, cy], baseline (m); image_size, depth_scale
      depth/<stem>.npy|png           optional metric depth of the left image
      masks/<stem>.png               optional instance ids (0 static, ids stable over time)

Poses are matched to image times by nearest timestamp within ``pose_tolerance``; images without
a pose get no temporal pairs. How to turn a phone or robot recording into this layout:
``docs/datasets.md``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from datamodules.sequences import ImageSequence, SequenceDataModule
from dg_plugin.io.calib import read_folder_calib
from dg_plugin.io.poses import match_timestamps, read_folder_times, read_tum

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _images(folder: Path) -> dict[str, Path]:
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in IMAGE_SUFFIXES}


class FolderDataModule(SequenceDataModule):
    """Sequences in the folder layout (module docstring).

    Args (beyond :class:`~datamodules.sequences.SequenceDataModule`):
        pose_tolerance: largest ``|t_image - t_pose|`` of a matched pose, seconds.
        depth: ``sgbm`` (needs right images) or ``file`` (``depth/``, e.g. a phone's depth or
            a stereo network's output).
    """

    dataset = "folder"

    def __init__(self, root: str | None, cache_dir: str, pose_tolerance: float = 0.005,
                 depth: str = "sgbm", val_sequences: Sequence[str] = (),
                 test_sequences: Sequence[str] = (), stride: int = 10, **kwargs: Any) -> None:
        self.pose_tolerance = float(pose_tolerance)
        super().__init__(root, cache_dir, depth=depth, val_sequences=val_sequences,
                         test_sequences=test_sequences, stride=stride, **kwargs)
        self.hparams.update(pose_tolerance=pose_tolerance)

    def root_help(self) -> str:
        return ("a sequence folder (images/left, images/right, times.txt, trajectory.txt, "
                "calib.yaml) or a folder of them; see docs/datasets.md for the layout and how to "
                "convert a phone or robot recording")

    def _folder(self, name: str) -> Path:
        return self.root if (self.root / "calib.yaml").is_file() else self.root / name

    def available_sequences(self) -> list[str]:
        if (self.root / "calib.yaml").is_file():
            return [self.root.name]
        return sorted(p.parent.name for p in self.root.glob("*/calib.yaml"))

    def masks_location(self, name: str) -> str:
        return f"{self._folder(name) / 'masks'} does not exist"

    def load_sequence(self, name: str) -> ImageSequence:
        folder = self._folder(name)
        calib = read_folder_calib(folder / "calib.yaml")
        left = _images(folder / "images" / "left") if (folder / "images" / "left").is_dir() \
            else {}
        if not left:
            raise FileNotFoundError(f"{folder / 'images' / 'left'} holds no .png/.jpg images")
        stems, times = read_folder_times(folder / "times.txt")
        if stems is None:
            if len(times) != len(left):
                raise ValueError(f"{folder / 'times.txt'} has {len(times)} timestamps for "
                                 f"{len(left)} images in {folder / 'images' / 'left'}")
            stems = list(left)
        missing = [s for s in stems if s not in left]
        if missing:
            raise FileNotFoundError(f"{folder / 'times.txt'} lists images that are not in "
                                    f"{folder / 'images' / 'left'}: {missing[:5]}")
        right = None
        if (folder / "images" / "right").is_dir():
            right_images = _images(folder / "images" / "right")
            absent = [s for s in stems if s not in right_images]
            if absent:
                raise FileNotFoundError(f"{folder / 'images' / 'right'} lacks the right images "
                                        f"of {absent[:5]}")
            right = [str(right_images[s]) for s in stems]
            if calib.baseline <= 0:
                raise ValueError(f"{folder / 'calib.yaml'}: baseline must be positive with right "
                                 f"images")
        elif self.hparams.depth == "sgbm":
            raise ValueError(f"{folder}: depth=sgbm needs images/right; add depth/ and use "
                             f"depth=file")
        image_size = calib.image_size
        if image_size is None:
            from datamodules.sequences import read_gray

            first = read_gray(left[stems[0]])
            image_size = (first.shape[1], first.shape[0])
        trajectory = read_tum(folder / "trajectory.txt")
        index = match_timestamps(times, trajectory.timestamps, self.pose_tolerance)
        poses = np.full((len(stems), 4, 4), np.nan)
        poses[index >= 0] = trajectory.poses[index[index >= 0]]
        depth_paths = None
        if self.hparams.depth == "file":
            depth_dir = folder / "depth"
            found = {p.stem: p for p in depth_dir.glob("*") if p.suffix in (".npy", ".png")} \
                if depth_dir.is_dir() else {}
            absent = [s for s in stems if s not in found]
            if absent:
                raise FileNotFoundError(f"depth=file needs {depth_dir}/<stem>.npy|png for every "
                                        f"image; missing {absent[:5]}")
            depth_paths = [str(found[s]) for s in stems]
        masks_dir = folder / "masks"
        masks = [str(masks_dir / f"{s}.png") for s in stems] if masks_dir.is_dir() else None
        return ImageSequence(name, calib.K, calib.baseline, image_size, times,
                             [str(left[s]) for s in stems], right, poses,
                             depth_paths=depth_paths, depth_scale=calib.depth_scale,
                             mask_paths=masks)
