"""Training on two pair datamodules at once: ``data=mixed``.

The primary datamodule (``data.primary``, street scenes in the release recipe) gives the
validation and test splits and most training batches. After every ``secondary_every`` of its
batches comes one batch of the secondary datamodule's training split (``data.secondary``,
homography pairs of photographs): a stage that learns the street's moving objects keeps seeing
the photographs it learnt to match before, instead of drifting away from them.

Each batch holds pairs of one datamodule only, so every batch keeps its own ground truth
(``T_0to1`` and ``K`` on street pairs, ``H_0to1`` on photographs) and its own batch size. The
order depends only on ``(seed, epoch)``: Lightning calls :meth:`InterleavedBatches.set_epoch`
before every epoch, so a run resumed from a checkpoint draws the batches an uninterrupted run
would. An epoch is one pass over the primary training split plus
``len(primary batches) // secondary_every`` secondary batches (the secondary split is cycled,
reshuffled at each pass).
"""

from __future__ import annotations

from typing import Iterator

import torch
from lightning import LightningDataModule
from torch.utils.data import ConcatDataset, DataLoader, Dataset, Sampler

from datamodules.base import PairDataModule, stage_splits
from dg_plugin.batching import collate_pairs


class WithoutLabels(Dataset):
    """A training split whose pairs are marked ``labeled = False`` (a key of every pair): the
    trainer (:class:`dg_plugin.lit_module.MatcherModule`) then learns from them only through a
    teacher, never from their ground truth (distillation on pairs without labels)."""

    def __init__(self, dataset: Dataset) -> None:
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        return {**self.dataset[index], "labeled": False}


class InterleavedBatches(Sampler[list[int]]):
    """Batches of indices into ``ConcatDataset([primary, secondary])``: the primary split in
    shuffled batches of ``batch_size``, and after every ``every`` of them one batch of
    ``secondary_batch_size`` secondary indices.

    Args:
        primary_length, secondary_length: sizes of the two datasets.
        batch_size, secondary_batch_size: pairs per batch of each.
        every: primary batches between two secondary batches (>= 1).
        seed: base seed of the shuffles; the epoch is mixed in by :meth:`set_epoch`.
    """

    def __init__(self, primary_length: int, secondary_length: int, batch_size: int,
                 secondary_batch_size: int, every: int, seed: int = 0) -> None:
        for name, value in (("primary_length", primary_length), ("batch_size", batch_size),
                            ("secondary_batch_size", secondary_batch_size), ("every", every)):
            if int(value) < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if secondary_length < secondary_batch_size:
            raise ValueError(f"the secondary training split has {secondary_length} pair(s), "
                             f"fewer than one batch of {secondary_batch_size}")
        self.primary_length, self.secondary_length = int(primary_length), int(secondary_length)
        self.batch_size, self.secondary_batch_size = int(batch_size), int(secondary_batch_size)
        self.every, self.seed, self.epoch = int(every), int(seed), 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    @property
    def sampler(self) -> "InterleavedBatches":
        """Lightning calls ``set_epoch`` on ``dataloader.batch_sampler.sampler`` (not on the batch
        sampler itself): pointing it here makes that call reach :meth:`set_epoch`."""
        return self

    def _num_primary_batches(self) -> int:
        return -(-self.primary_length // self.batch_size)

    def __len__(self) -> int:
        primary = self._num_primary_batches()
        return primary + primary // self.every

    def __iter__(self) -> Iterator[list[int]]:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        primary = torch.randperm(self.primary_length, generator=generator).tolist()
        # Secondary indices: whole shuffled passes, drawn in order; no partial batch.
        secondary: list[int] = []
        needed = (self._num_primary_batches() // self.every) * self.secondary_batch_size
        while len(secondary) < needed:
            secondary += torch.randperm(self.secondary_length, generator=generator).tolist()
        drawn = iter(secondary)
        for b in range(self._num_primary_batches()):
            yield primary[b * self.batch_size:(b + 1) * self.batch_size]
            if (b + 1) % self.every == 0:
                yield [self.primary_length + next(drawn)
                       for _ in range(self.secondary_batch_size)]


class MixedDataModule(LightningDataModule):
    """The primary datamodule's splits, with the secondary's training batches interleaved.

    Args:
        primary: the datamodule of the validation and test splits and most training batches.
        secondary: the datamodule whose training split is interleaved.
        secondary_every: primary batches between two secondary batches (>= 1).
        seed: seed of the batch order (the primary's own shuffle is not used).
        descriptor_dim: the descriptor size the models read (``data.descriptor_dim``); both
            inner datamodules must give descriptors of this size. None = the primary's.
        secondary_labels: False marks the secondary training pairs as pairs without labels
            (:class:`WithoutLabels`): a model with a teacher learns them from the teacher alone.
    """

    def __init__(self, primary: PairDataModule, secondary: PairDataModule,
                 secondary_every: int = 4, seed: int = 0,
                 descriptor_dim: int | None = None, secondary_labels: bool = True) -> None:
        super().__init__()
        for name, value in (("primary", primary), ("secondary", secondary)):
            if not isinstance(value, PairDataModule):
                raise TypeError(f"data.{name} must be a pair datamodule config (a _target_ "
                                f"under datamodules/), got {type(value).__name__}")
        if int(secondary_every) < 1:
            raise ValueError(f"data.secondary_every must be >= 1, got {secondary_every}")
        dims = {name: getattr(value.hparams, "descriptor_dim", None)
                for name, value in (("primary", primary), ("secondary", secondary))}
        self.descriptor_dim = dims["primary"] if descriptor_dim is None else int(descriptor_dim)
        for name, dim in dims.items():
            if dim is not None and int(dim) != self.descriptor_dim:
                raise ValueError(f"data.{name} gives {dim}-d descriptors but data.descriptor_dim "
                                 f"is {self.descriptor_dim}: both datamodules must use the "
                                 f"same features")
        self.primary, self.secondary = primary, secondary
        self.secondary_every, self.seed = int(secondary_every), int(seed)
        self.secondary_labels = bool(secondary_labels)

    def _attach(self) -> None:
        # The inner datamodules prepare only the splits the trainer's entry point reads.
        for inner in (self.primary, self.secondary):
            inner.trainer = self.trainer

    def prepare_data(self) -> None:
        self._attach()
        self.primary.prepare_data()
        if "train" in stage_splits(self):
            self.secondary.prepare_data()

    def setup(self, stage: str | None = None) -> None:
        self._attach()
        self.primary.setup(stage)
        if stage in (None, "fit"):
            self.secondary.setup("fit")

    def train_dataloader(self) -> DataLoader:
        primary, secondary = self.primary.data_train, self.secondary.data_train
        if primary is None or secondary is None:
            raise RuntimeError("call setup('fit') before asking for the training dataloader")
        sampler = InterleavedBatches(len(primary), len(secondary),
                                     self.primary.hparams.batch_size,
                                     self.secondary.hparams.batch_size, self.secondary_every,
                                     self.seed)
        workers = self.primary.hparams.num_workers
        if not self.secondary_labels:
            secondary = WithoutLabels(secondary)
        return DataLoader(ConcatDataset([primary, secondary]), batch_sampler=sampler,
                          num_workers=workers, collate_fn=collate_pairs,
                          pin_memory=self.primary.hparams.pin_memory,
                          persistent_workers=workers > 0)

    def val_dataloader(self) -> DataLoader:
        return self.primary.val_dataloader()

    def test_dataloader(self) -> DataLoader:
        return self.primary.test_dataloader()
