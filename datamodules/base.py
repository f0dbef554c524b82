"""What every pair datamodule shares: the resumable shuffle and the three dataloaders."""

from __future__ import annotations

from typing import Iterator

import torch
from lightning import LightningDataModule
from torch.utils.data import DataLoader, Dataset, Sampler

from dg_plugin.batching import collate_pairs


class EpochSeededSampler(Sampler[int]):
    """A random permutation of ``range(length)`` that depends only on ``(seed, epoch)``.

    Lightning calls :meth:`set_epoch` before every training epoch (as it does for a
    ``DistributedSampler``), so a run resumed from a checkpoint of epoch ``e`` draws the same
    order for epoch ``e + 1`` as an uninterrupted run; a generator seeded once per DataLoader
    would restart at the order of the first epoch instead.

    Args:
        length: number of samples.
        seed: base seed of the shuffle.
    """

    def __init__(self, length: int, seed: int = 0) -> None:
        self.length = length
        self.seed = seed
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self) -> Iterator[int]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        return iter(torch.randperm(self.length, generator=generator).tolist())

    def __len__(self) -> int:
        return self.length


SPLITS = ("train", "val", "test")
# The splits each trainer entry point reads (Lightning's TrainerFn values).
_STAGE_SPLITS = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",),
                 "predict": ("test",)}


def stage_splits(datamodule: LightningDataModule) -> tuple[str, ...]:
    """The splits the attached trainer's current entry point needs; all three without one.

    ``prepare_data`` runs before every ``trainer.fit`` / ``validate`` / ``test``, so a datamodule
    that extracts and labels per split prepares only these: ``eval.py`` then costs the test
    split, not the training data too.
    """
    trainer = getattr(datamodule, "trainer", None)
    function = getattr(getattr(trainer, "state", None), "fn", None)
    return _STAGE_SPLITS.get(getattr(function, "value", None), SPLITS)


class PairDataModule(LightningDataModule):
    """Base of the datamodules that yield pair dicts (:mod:`dg_plugin.batching`).

    Subclasses set ``data_train``, ``data_val`` and ``data_test`` in ``setup`` and save the
    hyperparameters ``batch_size``, ``num_workers``, ``seed`` and ``pin_memory``.
    """

    data_train: Dataset | None = None
    data_val: Dataset | None = None
    data_test: Dataset | None = None

    def _dataset(self, split: str) -> Dataset:
        """The dataset of ``split`` (``train`` / ``val`` / ``test``), built by the subclass."""
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        """Build the datasets the stage needs (:meth:`_dataset`), once each."""
        if stage in (None, "fit") and self.data_train is None:
            self.data_train = self._dataset("train")
        if stage in (None, "fit", "validate") and self.data_val is None:
            self.data_val = self._dataset("val")
        if stage in (None, "test") and self.data_test is None:
            self.data_test = self._dataset("test")

    def _loader(self, dataset: Dataset | None, shuffle: bool) -> DataLoader:
        if dataset is None:
            raise RuntimeError("call setup() with the right stage before asking for a dataloader")
        # Under DDP Lightning swaps the sampler for a DistributedSampler (also set_epoch-seeded).
        sampler = EpochSeededSampler(len(dataset), self.hparams.seed) if shuffle else None
        return DataLoader(dataset, batch_size=self.hparams.batch_size, sampler=sampler,
                          num_workers=self.hparams.num_workers,
                          collate_fn=collate_pairs, pin_memory=self.hparams.pin_memory,
                          persistent_workers=self.hparams.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.data_train, shuffle=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.data_val, shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.data_test, shuffle=False)
