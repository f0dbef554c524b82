"""datamodules/mixed.py: the interleaved batch order by hand, and the datamodule on two real
pair datamodules."""

from __future__ import annotations

import hydra
import pytest
import torch
from lightning.fabric.utilities.data import _set_sampler_epoch

from datamodules.mixed import InterleavedBatches, MixedDataModule
from datamodules.homography import HomographyDataModule
from datamodules.points import PointsDataModule
from datamodules.street import StreetDataModule


def test_order_by_hand():
    """10 primary pairs in batches of 3 -> 4 batches (3, 3, 3, 1); one secondary batch of 2
    after every 2 of them -> P P S P P S."""
    sampler = InterleavedBatches(10, 5, batch_size=3, secondary_batch_size=2, every=2, seed=1)
    batches = list(sampler)
    assert len(batches) == len(sampler) == 6
    kinds = ["S" if min(b) >= 10 else "P" for b in batches]
    assert kinds == ["P", "P", "S", "P", "P", "S"]
    assert [len(b) for b in batches] == [3, 3, 2, 3, 1, 2]
    primary = [i for b, k in zip(batches, kinds) if k == "P" for i in b]
    assert sorted(primary) == list(range(10))
    secondary = [i - 10 for b, k in zip(batches, kinds) if k == "S" for i in b]
    assert len(set(secondary)) == 4 and set(secondary) <= set(range(5))  # one shuffled pass


def test_order_depends_only_on_seed_and_epoch_and_lightning_reaches_set_epoch():
    def order(epoch, seed=0):
        sampler = InterleavedBatches(20, 7, 4, 3, every=1, seed=seed)
        sampler.set_epoch(epoch)
        return list(sampler)

    assert order(3) == order(3)
    assert order(3) != order(4) and order(3, seed=1) != order(3)
    # the secondary split (7) is cycled: 5 batches of 3 take more than one pass
    assert sum(len(b) for b in order(0) if min(b) >= 20) == 15
    sampler = InterleavedBatches(20, 7, 4, 3, every=1)
    loader = torch.utils.data.DataLoader(list(range(27)), batch_sampler=sampler)
    _set_sampler_epoch(loader, 5)          # what Lightning calls before each epoch
    assert sampler.epoch == 5


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="every must be >= 1"):
        InterleavedBatches(10, 5, 3, 2, every=0)
    with pytest.raises(ValueError, match=r"secondary training split has 1 pair\(s\), fewer "
                                         r"than one batch of 2"):
        InterleavedBatches(10, 1, 3, 2, every=1)
    points = PointsDataModule(num_train=4, num_val=2, num_test=2, num_points=20)
    with pytest.raises(TypeError, match="data.secondary must be a pair datamodule"):
        MixedDataModule(points, object())
    with pytest.raises(ValueError, match="data.secondary_every must be >= 1"):
        MixedDataModule(points, points, secondary_every=0)
    other = PointsDataModule(num_train=4, num_val=2, num_test=2, num_points=20,
                             descriptor_dim=64)
    with pytest.raises(ValueError, match="data.secondary gives 64-d descriptors but "
                                         "data.descriptor_dim is 256"):
        MixedDataModule(points, other)


def test_batches_come_whole_from_each_datamodule():
    primary = PointsDataModule(num_train=12, num_val=3, num_test=2, batch_size=4,
                               num_points=30, seed=0)
    secondary = PointsDataModule(num_train=6, num_val=2, num_test=2, batch_size=2,
                                 num_points=30, seed=7)
    mixed = MixedDataModule(primary, secondary, secondary_every=1, seed=0)
    mixed.setup("fit")
    loader = mixed.train_dataloader()
    batches = list(loader)
    assert len(batches) == len(loader) == 6
    secondary_keypoints = {tuple(secondary.data_train[i]["keypoints0"][0].tolist())
                           for i in range(6)}
    primary_keypoints = {tuple(primary.data_train[i]["keypoints0"][0].tolist())
                         for i in range(12)}
    sources = []
    for batch in batches:
        firsts = {tuple(batch["keypoints0"][s].tolist()) for s in batch["ptr0"][:-1].tolist()}
        if firsts <= secondary_keypoints:
            sources.append(("S", len(firsts)))
        else:
            assert firsts <= primary_keypoints
            sources.append(("P", len(firsts)))
    assert sources == [("P", 4), ("S", 2)] * 3
    assert all("labeled" not in batch for batch in batches)
    # pairs without labels: the secondary batches alone are marked, the pairs unchanged
    unlabeled = MixedDataModule(primary, secondary, secondary_every=1, seed=0,
                                secondary_labels=False)
    unlabeled.setup("fit")
    marked = list(unlabeled.train_dataloader())
    assert [batch.get("labeled") for batch in marked] == [None, [False, False]] * 3
    for plain, batch in zip(batches, marked):
        assert torch.equal(plain["keypoints0"], batch["keypoints0"])
    # validation and test are the primary's alone
    assert len(mixed.val_dataloader().dataset) == 3
    mixed.setup("test")
    assert len(mixed.test_dataloader().dataset) == 2


def test_the_config_composes_street_with_photographs(tmp_path):
    from dg_plugin.runs import compose_config

    cfg = compose_config("train", ["data=mixed", "features=disk", "model=dynamicglue_cpu",
                                   f"paths.cache_dir={tmp_path}",
                                   "data.primary.num_train_sequences=3",
                                   "data.secondary.num_train_pairs=45"])
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    assert isinstance(datamodule, MixedDataModule) and datamodule.secondary_every == 4
    assert isinstance(datamodule.primary, StreetDataModule)
    assert isinstance(datamodule.secondary, HomographyDataModule)
    assert datamodule.primary.hparams.num_train_sequences == 3
    assert datamodule.secondary.hparams.num_train_pairs == 45
    assert cfg.model.matcher_conf.input_dim == datamodule.descriptor_dim == 128
