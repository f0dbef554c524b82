"""``data=points``: synthetic two-view pairs of a dynamic street scene (see dg_plugin.synthetic).

Pairs are generated on the fly from per-pair seeds, so the datamodule needs no files, trains
in minutes on a CPU and gives the same pairs on every run with the same ``seed``.
"""

from __future__ import annotations

from typing import Any, Sequence

from torch.utils.data import Dataset

from datamodules.base import EpochSeededSampler, PairDataModule  # noqa: F401 (re-export)
from dg_plugin.synthetic import SceneConfig, generate_pair


class PointsDataset(Dataset):
    """``length`` synthetic pairs of one split, generated lazily in ``__getitem__``.

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``; each split draws from its own seeds.
        length: number of pairs.
        seed: base seed shared by the splits.
        scene_config: scene, camera and labelling parameters.
        cache: keep generated pairs in memory (per worker process).
    """

    def __init__(self, split: str, length: int, seed: int = 0,
                 scene_config: SceneConfig | None = None, cache: bool = False) -> None:
        if length < 0:
            raise ValueError(f"length of the {split} split must be non-negative, got {length}")
        self.split = split
        self.length = length
        self.seed = seed
        self.scene_config = scene_config or SceneConfig()
        self.cache = cache
        self._pairs: dict[int, dict[str, Any]] = {}

    def __len__(self) -> int:
        return self.length

    def __getitem__(self, index: int) -> dict[str, Any]:
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} {self.split} pairs")
        if index in self._pairs:
            return self._pairs[index]
        pair = generate_pair(self.seed, self.split, index, self.scene_config)
        if self.cache:
            self._pairs[index] = pair
        return pair


class PointsDataModule(PairDataModule):
    """Synthetic dynamic-scene pairs with variable keypoint counts, batched by collate_pairs.

    Args:
        num_train, num_val, num_test: pairs per split.
        batch_size: pairs per batch.
        num_workers: DataLoader worker processes.
        seed: base seed of the pairs and of the training shuffle.
        descriptor_dim: descriptor dimension.
        num_points: mean number of 3D points per scene (keypoints per image follow it).
        image_size: (W, H) in pixels.
        focal_length: in pixels.
        stereo_fraction: share of stereo pairs (t0 == t1, nothing moves).
        pixel_noise: keypoint noise standard deviation in pixels.
        descriptor_noise: norm of the per-observation descriptor noise (unit descriptors).
        extra_fraction: unmatched random keypoints per image, as a share of the visible ones.
        num_moving_objects: (low, high) objects that drive between t0 and t1.
        num_parked_objects: (low, high) objects of the same kind that stay put.
        dt_range: (low, high) t1 - t0 of temporal pairs in seconds.
        cache: keep generated pairs in memory.
        pin_memory: passed to the DataLoaders.
    """

    def __init__(self, num_train: int = 2000, num_val: int = 100, num_test: int = 200,
                 batch_size: int = 8, num_workers: int = 0, seed: int = 0,
                 descriptor_dim: int = 256, num_points: int = 300,
                 image_size: Sequence[int] = (640, 480), focal_length: float = 500.0,
                 stereo_fraction: float = 0.25, pixel_noise: float = 0.75,
                 descriptor_noise: float = 1.6, extra_fraction: float = 0.2,
                 num_moving_objects: Sequence[int] = (1, 4),
                 num_parked_objects: Sequence[int] = (1, 3),
                 dt_range: Sequence[float] = (0.05, 0.3), cache: bool = False,
                 pin_memory: bool = False) -> None:
        super().__init__()
        self.save_hyperparameters(logger=False)
        self.scene_config = SceneConfig(
            image_size=(int(image_size[0]), int(image_size[1])), focal_length=focal_length,
            num_points=num_points, descriptor_dim=descriptor_dim,
            stereo_fraction=stereo_fraction, pixel_noise=pixel_noise,
            descriptor_noise=descriptor_noise, extra_fraction=extra_fraction,
            num_moving_objects=(int(num_moving_objects[0]), int(num_moving_objects[1])),
            num_parked_objects=(int(num_parked_objects[0]), int(num_parked_objects[1])),
            dt_range=(float(dt_range[0]), float(dt_range[1])))
        self.data_train: PointsDataset | None = None
        self.data_val: PointsDataset | None = None
        self.data_test: PointsDataset | None = None

    def _dataset(self, split: str, length: int) -> PointsDataset:
        return PointsDataset(split, length, seed=self.hparams.seed,
                             scene_config=self.scene_config, cache=self.hparams.cache)

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit") and self.data_train is None:
            self.data_train = self._dataset("train", self.hparams.num_train)
        if stage in (None, "fit", "validate") and self.data_val is None:
            self.data_val = self._dataset("val", self.hparams.num_val)
        if stage in (None, "test") and self.data_test is None:
            self.data_test = self._dataset("test", self.hparams.num_test)
