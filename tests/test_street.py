"""data=street: rendering + labelling into a cache, reuse, batches, feature cache, bad files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import datamodules.street as street
from datamodules.street import CachedFeatures, StreetDataModule, read_pair
from dg_plugin.labels import load_pair_arrays
from dg_plugin.labels.protocol import instance_moved
from dg_plugin.sim import load_sequence
from make_labels import REPORT_KEYS, make_labels

TINY = dict(num_train_sequences=1, num_val_sequences=1, num_test_sequences=1, num_frames=6,
            image_size=(320, 160), stride=2, max_dt=1.0, stereo_fraction=0.25,
            features={"name": "sift", "max_keypoints": 256, "root_sift": True})
TINY_OVERRIDES = ["data=street", "data.num_train_sequences=1", "data.num_val_sequences=1",
                  "data.num_test_sequences=1", "data.num_frames=6", "data.image_size=[320,160]",
                  "data.stride=2", "data.max_dt=1.0", "data.stereo_fraction=0.25",
                  "features.max_keypoints=256"]


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("street_cache")


@pytest.fixture(scope="module")
def prepared(cache_dir: Path) -> StreetDataModule:
    datamodule = StreetDataModule(cache_dir=str(cache_dir), **TINY)
    datamodule.setup()
    return datamodule


def _files(folder: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def _refuse(*args, **kwargs):
    raise AssertionError("the cache should have made this call unnecessary")


def test_second_datamodule_reuses_the_cache_without_work(prepared, cache_dir, monkeypatch):
    before = _files(cache_dir)
    assert any("/sequences/" in p and p.endswith("calib.json") for p in before)
    monkeypatch.setattr(street, "render_sequence", _refuse)
    monkeypatch.setattr(street, "make_pair_labels", _refuse)
    monkeypatch.setattr(street, "temporal_pairs", _refuse)
    monkeypatch.setattr(street, "extract", _refuse)
    again = StreetDataModule(cache_dir=str(cache_dir), **TINY)
    again.setup()
    assert _files(cache_dir) == before
    assert again.data_train.paths == prepared.data_train.paths
    assert len(again.data_val) == len(prepared.data_val) > 0


def test_splits_use_disjoint_scene_seeds(prepared):
    seeds = {split: {prepared.street_config(split, i).seed for i in range(3)}
             for split in street.SPLITS}
    assert not (seeds["train"] & seeds["val"] or seeds["train"] & seeds["test"]
                or seeds["val"] & seeds["test"])
    names = [item.name for item in prepared.sequences()]
    assert len(set(names)) == 3


def test_pairs_mix_temporal_and_stereo_as_configured(prepared):
    for item in prepared.sequences():
        kinds = [p.kind for p in item.pairs]
        temporal, stereo = kinds.count("temporal"), kinds.count("stereo")
        assert temporal > 0
        assert stereo == min(6, round(0.25 / 0.75 * temporal))
        assert all(p.index1 - p.index0 in (2, 4) for p in item.pairs if p.kind == "temporal")


def test_batches_are_consistent_and_evaluation_moving_comes_from_truth(prepared):
    checked_moving = 0
    for loader, split in ((prepared.val_dataloader(), "val"),
                          (prepared.test_dataloader(), "test"),
                          (prepared.train_dataloader(), "train")):
        for batch in loader:
            assert batch["descriptors0"].shape[1] == 128
            for b, path in enumerate(batch["path"]):
                s0 = slice(int(batch["ptr0"][b]), int(batch["ptr0"][b + 1]))
                s1 = slice(int(batch["ptr1"][b]), int(batch["ptr1"][b + 1]))
                gt0, gt1 = batch["gt_matches0"][s0], batch["gt_matches1"][s1]
                matched = (gt0 >= 0).nonzero().flatten()
                assert (gt1[gt0[matched]] == matched).all()
                assert ((gt1 >= 0).sum() == len(matched))
                arrays = load_pair_arrays(path)
                # Truth per pair: instances that moved more than MIN_TRUE_MOTION between the
                # two frames, from the renderer's poses on disk.
                seq = load_sequence(Path(batch["image_path0"][b]).parents[1])
                moved = instance_moved(seq, seq.frame(int(arrays["index0"])),
                                       seq.frame(int(arrays["index1"])))
                truly_moving = [key for key, value in moved.items() if value]
                truth0 = np.isin(arrays["instance0"], truly_moving) & \
                    (batch["pair_kind"][b] == "temporal")
                assert np.array_equal(batch["moving_gt0"][s0].numpy(), truth0)
                expected = truth0 if split != "train" else arrays["moving0"]
                assert np.array_equal(batch["moving0"][s0].numpy(), expected)
                checked_moving += int(truth0.sum())
    assert checked_moving > 0, "the tiny scenes should show some moving keypoints"


def test_feature_cache_is_keyed_by_the_features_config(prepared, cache_dir, tmp_path,
                                                       monkeypatch):
    image = prepared.sequences()[0].sequence.frame(0).image_left
    small = CachedFeatures({"name": "sift", "max_keypoints": 50}, tmp_path)
    large = CachedFeatures({"name": "sift", "max_keypoints": 100}, tmp_path)
    assert small.key != large.key
    first, second = small(image), large(image)
    assert len(first["keypoints"]) == 50 and len(second["keypoints"]) == 100
    assert small.path(image).is_file() and large.path(image).is_file()
    assert small.path(image).parent != large.path(image).parent
    monkeypatch.setattr(street, "extract", _refuse)
    again = CachedFeatures({"max_keypoints": 50, "name": "sift"}, tmp_path)(image)
    np.testing.assert_array_equal(again["descriptors"], first["descriptors"])
    other = StreetDataModule(cache_dir=str(cache_dir), **{**TINY, "features": {
        "name": "sift", "max_keypoints": 50}})
    assert other._folders("train", 0)[2] != prepared._folders("train", 0)[2]


def test_corrupt_or_missing_label_file_error_names_the_file(prepared, tmp_path):
    source = prepared.data_val.paths[0]
    corrupt = tmp_path / source.name
    shutil.copy(source, corrupt)
    corrupt.write_bytes(corrupt.read_bytes()[:200])
    with pytest.raises(ValueError, match=str(corrupt)):
        street.StreetPairs([corrupt], moving="gt")[0]
    missing = tmp_path / "temporal_000000_000099.npz"
    with pytest.raises(FileNotFoundError, match=str(missing)):
        read_pair(missing, moving="gt")


def test_corrupt_image_or_depth_error_names_the_file(prepared, tmp_path):
    sequence_dir = prepared.sequences()[0].sequence.folder
    copy = tmp_path / "seq"
    shutil.copytree(sequence_dir, copy)
    (copy / "left" / "000003.png").write_bytes(b"not a png")
    with pytest.raises(OSError, match=str(copy / "left" / "000003.png")):
        street.CachedSequence(copy, "copy").frame(3)
    depth = copy / "depth" / "000002.npy"
    depth.write_bytes(depth.read_bytes()[:100])
    with pytest.raises(ValueError, match=str(depth)):
        street.CachedSequence(copy, "copy").frame(2)


def test_make_labels_writes_the_quality_report(prepared, cache_dir, compose_cfg):
    cfg = compose_cfg(TINY_OVERRIDES + [f"paths.cache_dir={cache_dir}"])
    report = make_labels(cfg)
    path = Path(report["report_path"])
    assert path == prepared.report_path and path.is_file()
    written = json.loads(path.read_text())
    assert set(REPORT_KEYS) <= set(written)
    assert written["num_pairs"] == sum(len(item.pairs) for item in prepared.sequences())
    assert set(written["quality"]) == {"gt", "sgbm"}
    for quality in written["quality"].values():
        assert quality["num_pairs"] == written["num_pairs"]
        assert {"temporal", "stereo"} == set(quality["by_kind"])
    # With exact depth the labels only differ from the reference by its stricter occlusion test.
    assert written["quality"]["gt"]["match_precision"] > 0.95
    # The sweep recomputes the Chamfer test on its own; at the configured threshold it must
    # agree with the instance counts of the labels themselves.
    threshold = str(prepared.label_config.moving.threshold)
    for source, variants in written["moving_sweep"].items():
        assert set(variants) == {"paper_mean", "covisible_mean", "covisible_p75", "configured"}
        for variant in variants.values():
            assert variant["decided"] <= variant["instances"]
            recalls = [v["recall_all"] for v in variant["thresholds"].values()]
            assert all(a >= b for a, b in zip(recalls, recalls[1:]) if a is not None)
        configured = variants["configured"]["thresholds"][threshold]
        quality = written["quality"][source]
        assert configured["precision"] == quality["moving_instance_precision"]
        assert configured["recall"] == quality["moving_instance_recall"]


def test_train_config_defaults_to_street_and_input_dim_follows_the_features(tmp_path):
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from tests.conftest import CONF_DIR

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        default = compose(config_name="train")
        points = compose(config_name="train", overrides=["data=points"])
        superpoint = compose(config_name="train", overrides=["features=superpoint",
                                                             "model=lightglue"])
        mnn = compose(config_name="train", overrides=["model=mnn"])
    GlobalHydra.instance().clear()
    assert default.data._target_ == "datamodules.street.StreetDataModule"
    assert default.model.matcher == "dynamicglue"
    assert default.data.descriptor_dim == 128 == default.model.matcher_conf.input_dim
    assert points.model.matcher_conf.input_dim == 256 == points.data.descriptor_dim
    assert superpoint.model.matcher_conf.input_dim == 256
    assert "input_dim" not in mnn.model.get("matcher_conf", {})


def test_descriptor_dim_that_the_extractor_does_not_give_is_refused(tmp_path):
    image = np.random.default_rng(0).integers(0, 255, (120, 160), dtype=np.uint8)
    features = CachedFeatures({**TINY["features"], "descriptor_dim": 256}, tmp_path)
    assert features.key == CachedFeatures(TINY["features"], tmp_path).key  # not in the key
    with pytest.raises(ValueError, match="128-d descriptors but the features config says "
                                         "descriptor_dim: 256"):
        features(image)
    with pytest.raises(ValueError, match="descriptor_dim 128 differs"):
        StreetDataModule(cache_dir=str(tmp_path), **{**TINY, "features": {
            **TINY["features"], "descriptor_dim": 256}}, descriptor_dim=128)


def test_moving_config_reaches_the_labels_and_their_cache_key(tmp_path):
    default = StreetDataModule(cache_dir=str(tmp_path), **TINY)
    paper = StreetDataModule(cache_dir=str(tmp_path), **TINY, moving={
        "threshold": 5.0, "percentile": None, "covisible": False, "max_depth": None})
    assert paper.label_config.moving.threshold == 5.0
    assert paper.label_config.moving.percentile is None
    assert default.label_config.moving.threshold == 0.3
    assert default._folders("train", 0)[2] != paper._folders("train", 0)[2]
    with pytest.raises(TypeError, match="trheshold"):
        StreetDataModule(cache_dir=str(tmp_path), **TINY, moving={"trheshold": 1.0})


@pytest.mark.parametrize("stage, expected", [("test", ["test"]), ("fit", ["train", "val"]),
                                             ("validate", ["val"]),
                                             (None, ["train", "val", "test"])])
def test_prepare_data_labels_only_the_splits_of_the_trainer_stage(monkeypatch, tmp_path,
                                                                  stage, expected):
    from types import SimpleNamespace

    from lightning.pytorch.trainer.states import TrainerFn

    prepared = []
    monkeypatch.setattr(StreetDataModule, "_prepare_sequence",
                        lambda self, split, index: prepared.append(split) or split)
    dm = StreetDataModule(cache_dir=str(tmp_path), num_train_sequences=2, num_val_sequences=1,
                          num_test_sequences=1)
    if stage is not None:
        dm.trainer = SimpleNamespace(state=SimpleNamespace(fn=TrainerFn(stage)))
    dm.prepare_data()
    assert sorted(set(prepared)) == sorted(expected)
    assert prepared.count("train") == (2 if "train" in expected else 0)
    dm.prepare_data()  # a second call prepares nothing again
    assert len(prepared) == sum({"train": 2, "val": 1, "test": 1}[s] for s in expected)


def _rewrite(source: Path, target: Path, **arrays) -> Path:
    with np.load(source, allow_pickle=False) as data:
        content = {key: data[key] for key in data.files}
    content.update(arrays)
    np.savez(target, **content)
    return target


def test_truth_labels_refuse_truly_moving_keypoints_and_unlabel_their_partners(prepared,
                                                                               tmp_path):
    source = prepared.data_train.paths[0]
    with np.load(source, allow_pickle=False) as data:
        n0, n1 = len(data["keypoints0"]), len(data["keypoints1"])
    # Hand-set labels: 0<->0, 1<->1, 2<->2 matched, 3 of image 0 non-matchable, the rest ignored;
    # truth: keypoint 0 of image 0 and keypoint 2 of image 1 moved.
    gt0, gt1 = np.full(n0, -2), np.full(n1, -2)
    gt0[:3] = gt1[:3] = np.arange(3)
    gt0[3] = -1
    moving_gt0, moving_gt1 = np.zeros(n0, bool), np.zeros(n1, bool)
    moving_gt0[0] = moving_gt1[2] = True
    pipeline0 = np.zeros(n0, bool)
    pipeline0[3] = True  # what the tests flagged
    path = _rewrite(source, tmp_path / source.name, gt_matches0=gt0, gt_matches1=gt1,
                    moving_gt0=moving_gt0, moving_gt1=moving_gt1, moving0=pipeline0,
                    moving1=np.zeros(n1, bool), has_moving_gt=np.array(True))

    as_made = read_pair(path, moving="pipeline")
    np.testing.assert_array_equal(as_made["gt_matches0"].numpy(), gt0)
    np.testing.assert_array_equal(as_made["moving0"].numpy(), pipeline0)

    truth = read_pair(path, moving="gt", exclude_moving_gt=True)
    expected0, expected1 = gt0.copy(), gt1.copy()
    expected0[0], expected1[0] = -1, -2  # moved: refused; its partner left without a label
    expected1[2], expected0[2] = -1, -2
    np.testing.assert_array_equal(truth["gt_matches0"].numpy(), expected0)
    np.testing.assert_array_equal(truth["gt_matches1"].numpy(), expected1)
    np.testing.assert_array_equal(truth["moving0"].numpy(), moving_gt0)
    np.testing.assert_array_equal(truth["moving1"].numpy(), moving_gt1)


def test_train_moving_gt_changes_the_training_split_only(prepared, cache_dir, monkeypatch):
    monkeypatch.setattr(street, "make_pair_labels", _refuse)  # the same label cache
    truth = StreetDataModule(cache_dir=str(cache_dir), **TINY, train_moving="gt")
    truth.setup()
    assert truth.data_train.paths == prepared.data_train.paths
    for index in range(len(truth.data_train)):
        pair = truth.data_train[index]
        for side in "01":
            moved = pair[f"moving_gt{side}"]
            assert (pair[f"moving{side}"] == moved).all()
            assert (pair[f"gt_matches{side}"][moved] == -1).all()
            partners = pair[f"gt_matches{side}"][~moved]
            other = pair[f"moving_gt{'1' if side == '0' else '0'}"]
            assert not other[partners[partners >= 0]].any()
    val_truth, val_made = truth.data_val[0], prepared.data_val[0]
    for key in ("gt_matches0", "gt_matches1", "moving0", "moving1"):
        assert (val_truth[key] == val_made[key]).all()
    with pytest.raises(ValueError, match="train_moving must be one of pipeline, gt"):
        StreetDataModule(cache_dir=str(cache_dir), **TINY, train_moving="truth")
