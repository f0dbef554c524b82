"""Hostile inputs, one test per row of the issue's table: a clear error or a defined result.

Rows 9 and 10 (dataset files) and the label-pipeline rows need readers that do not exist yet.
"""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import MissingConfigException

from dg_plugin.batching import collate_pairs, ensure_batched
from dg_plugin.geometry import fallback_log_distance, weighted_fundamental
from dg_plugin.graph import cross_topk_edges, self_knn_edges
from dg_plugin.lit_module import MatcherModule
from dg_plugin.models.base import KEYPOINT_MARGIN_PX
from dg_plugin.models.dynamicglue import DynamicGlue
from dg_plugin.models.mnn import MutualNearestNeighbor
from dg_plugin.registry import get_datamodule_class, get_matcher
from dg_plugin.synthetic import SceneConfig, generate_pair
from tests.conftest import CONF_DIR, SMALL_DATA

DIM = 32
SMALL = dict(descriptor_dim=16, n_layers=1, num_heads=2, input_dim=DIM, filter_threshold=0.0)
W, H = 640.0, 480.0


def small_dynamicglue(**kwargs) -> DynamicGlue:
    torch.manual_seed(0)
    return DynamicGlue(**{**SMALL, **kwargs}).eval()


def custom_pair(keypoints0, keypoints1, descriptors0=None, descriptors1=None, t0=0.0, t1=0.1):
    """A pair in image-size mode (no K) with every keypoint non-matchable (-1)."""
    keypoints0 = torch.as_tensor(keypoints0, dtype=torch.float32).reshape(-1, 2)
    keypoints1 = torch.as_tensor(keypoints1, dtype=torch.float32).reshape(-1, 2)
    generator = torch.Generator().manual_seed(len(keypoints0) * 31 + len(keypoints1))
    if descriptors0 is None:
        descriptors0 = torch.randn(len(keypoints0), DIM, generator=generator)
    if descriptors1 is None:
        descriptors1 = torch.randn(len(keypoints1), DIM, generator=generator)
    return {"keypoints0": keypoints0, "keypoints1": keypoints1,
            "descriptors0": descriptors0, "descriptors1": descriptors1,
            "image_size0": torch.tensor([W, H]), "image_size1": torch.tensor([W, H]),
            "t0": torch.tensor(t0, dtype=torch.float64),
            "t1": torch.tensor(t1, dtype=torch.float64),
            "gt_matches0": torch.full((len(keypoints0),), -1, dtype=torch.long),
            "gt_matches1": torch.full((len(keypoints1),), -1, dtype=torch.long)}


def synthetic_pair(index: int = 0) -> dict:
    return generate_pair(0, "test", index, SceneConfig(num_points=40, descriptor_dim=DIM))


def random_keypoints(n: int, seed: int = 0) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(n, 2, generator=generator) * torch.tensor([W - 1, H - 1])


def assert_defined_output(model, pair) -> dict:
    """Forward (and for DynamicGlue loss + backward) give finite values of the right shapes."""
    batch = ensure_batched(pair)
    n, m = len(batch["keypoints0"]), len(batch["keypoints1"])
    pred = model(batch)
    assert pred["matches0"].shape == (n,) and pred["matches1"].shape == (m,)
    for key in ("matching_scores0", "matching_scores1"):
        assert torch.isfinite(pred[key]).all(), key
    matched = pred["matches0"] >= 0
    assert (pred["matches1"][pred["matches0"][matched]] == torch.nonzero(matched)[:, 0]).all()
    if isinstance(model, DynamicGlue):
        model.zero_grad()
        loss, _ = model.loss(pred, batch)
        assert torch.isfinite(loss), loss
        loss.backward()
        for name, parameter in model.named_parameters():
            assert parameter.grad is None or torch.isfinite(parameter.grad).all(), name
    return pred


MODELS = [pytest.param(small_dynamicglue, id="dynamicglue"),
          pytest.param(MutualNearestNeighbor, id="mnn")]


# Row 1 -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("make_model", MODELS)
@pytest.mark.parametrize("n, m", [(0, 5), (5, 0), (0, 0)])
def test_zero_keypoints_give_empty_matches_and_finite_loss(make_model, n, m):
    pair = custom_pair(random_keypoints(n), random_keypoints(m, 1))
    pred = assert_defined_output(make_model(), pair)
    assert (pred["matches0"] == -1).all() and (pred["matches1"] == -1).all()


def test_empty_pair_in_a_batch_leaves_the_other_pair_unchanged():
    model = small_dynamicglue()
    pair = synthetic_pair()
    empty = custom_pair(random_keypoints(0), random_keypoints(3))
    for key in ("K0", "K1"):
        empty[key] = pair[key]
    alone = model(pair)
    together = model(collate_pairs([empty, pair]))
    assert torch.equal(together["matches0"], alone["matches0"])
    assert torch.allclose(together["matching_scores0"], alone["matching_scores0"], atol=1e-5)


# Row 2 -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("make_model", MODELS)
@pytest.mark.parametrize("n, m", [(1, 1), (1, 4), (3, 2)])
def test_fewer_keypoints_than_k_runs_with_k_capped(make_model, n, m):
    model = make_model()
    pair = custom_pair(random_keypoints(n), random_keypoints(m, 1))
    assert_defined_output(model, pair)
    batch = ensure_batched(pair)
    k = 10
    assert self_knn_edges(batch["keypoints0"], batch["ptr0"], k).shape[1] == n * min(k, n - 1)
    edges_0to1, edges_1to0 = cross_topk_edges(batch["descriptors0"], batch["descriptors1"],
                                              batch["ptr0"], batch["ptr1"], k)
    assert edges_0to1.shape[1] == m * min(k, n) and edges_1to0.shape[1] == n * min(k, m)


# Row 3 -----------------------------------------------------------------------------------------

def test_fewer_than_8_lightweight_matches_use_the_documented_fallback_features():
    model = small_dynamicglue()
    pair = custom_pair(random_keypoints(5), random_keypoints(6, 1), t0=1.0, t1=1.25)
    batch = ensure_batched(pair)
    points = [batch["keypoints0"] / W], [batch["keypoints1"] / W]
    assert weighted_fundamental(points[0][0][:5], points[1][0][:5], torch.ones(5)) is None
    _, features = model._cross_graph(batch["descriptors0"], batch["descriptors1"], points[0],
                                     points[1], batch["ptr0"], batch["ptr1"],
                                     torch.tensor([0.25]))
    fallback = fallback_log_distance(model.fallback_distance, model.epipolar_eps)
    assert features.shape == (5 * 6 + 6 * 5, 5)
    assert torch.allclose(features[:, :3], torch.full((60, 3), fallback))
    assert (features[:, 3] == 0).all()  # no fit: the match-weight sum is 0
    assert_defined_output(model, pair)


# Row 4 -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("make_model", MODELS)
@pytest.mark.parametrize("layout", ["same_pixel", "collinear"])
def test_coincident_or_collinear_keypoints_give_no_nan(make_model, layout):
    n = 12
    if layout == "same_pixel":
        keypoints = torch.full((n, 2), 100.0)
    else:
        keypoints = torch.stack([torch.linspace(10, 600, n), torch.full((n,), 240.0)], 1)
    # Identical descriptors on both sides give 12 mutual matches: the 8-point sees them all.
    descriptors = torch.randn(n, DIM, generator=torch.Generator().manual_seed(3))
    pair = custom_pair(keypoints, keypoints.clone(), descriptors, descriptors.clone())
    pair["gt_matches0"] = pair["gt_matches1"] = torch.arange(n)
    assert_defined_output(make_model(), pair)


# Row 5 -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("make_model", MODELS)
@pytest.mark.parametrize("field", ["descriptors0", "descriptors1", "keypoints0", "keypoints1"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_non_finite_inputs_raise_naming_the_field(make_model, field, value):
    pair = custom_pair(random_keypoints(4), random_keypoints(4, 1))
    pair[field] = pair[field].clone()
    pair[field][2, 1] = value
    with pytest.raises(ValueError, match=f"{field} contains NaN or inf"):
        make_model()(pair)


def test_non_finite_timestamp_raises_naming_it():
    pair = custom_pair(random_keypoints(4), random_keypoints(4, 1), t1=math.nan)
    with pytest.raises(ValueError, match="t1 contains NaN or inf"):
        small_dynamicglue()(pair)


# Row 6 -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("make_model", MODELS)
@pytest.mark.parametrize("side, point", [("0", (W + 5, 10.0)), ("1", (10.0, -3.0))])
def test_keypoints_outside_the_image_raise_naming_field_and_bound(make_model, side, point):
    pair = custom_pair(random_keypoints(4), random_keypoints(4, 1))
    pair[f"keypoints{side}"][3] = torch.tensor(point)
    with pytest.raises(ValueError, match=rf"keypoints{side}\[3\].*outside the image "
                                         rf"image_size{side}.*W \+ 1"):
        make_model()(pair)


@pytest.mark.parametrize("make_model", MODELS)
def test_keypoints_within_the_margin_are_accepted(make_model):
    keypoints = torch.tensor([[-KEYPOINT_MARGIN_PX, 0.0], [W + KEYPOINT_MARGIN_PX, H], [W, H + 0.5],
                              [10.0, 10.0]])
    assert_defined_output(make_model(), custom_pair(keypoints, random_keypoints(4, 1)))


def test_outside_check_uses_each_pairs_own_image_size():
    small = custom_pair(random_keypoints(3) / 4, random_keypoints(3, 1) / 4)
    small["image_size0"] = small["image_size1"] = torch.tensor([W / 4, H / 4])
    large = custom_pair(random_keypoints(3), random_keypoints(3, 1))
    MutualNearestNeighbor()(collate_pairs([small, large]))  # fine: each within its own image
    small["keypoints0"] = small["keypoints0"] + W / 4  # now outside the small image only
    with pytest.raises(ValueError, match=r"keypoints0\[\d\] .* outside"):
        MutualNearestNeighbor()(collate_pairs([small, large]))


# Row 7 -----------------------------------------------------------------------------------------

def test_wrong_descriptor_dim_names_both_dims():
    pair = custom_pair(random_keypoints(4), random_keypoints(4, 1))
    pair["descriptors0"] = torch.randn(4, 128)
    with pytest.raises(ValueError, match=f"descriptors0 has dim 128 but the model expects {DIM}"):
        small_dynamicglue()(pair)
    pair["descriptors1"] = torch.randn(4, 64)
    with pytest.raises(ValueError, match="descriptors0 has dim 128 but descriptors1 has dim 64"):
        MutualNearestNeighbor()(pair)


# Row 8 -----------------------------------------------------------------------------------------

def test_negative_time_difference_is_a_valid_feature():
    model = small_dynamicglue()
    pair = custom_pair(random_keypoints(6), random_keypoints(6, 1), t0=10.0, t1=9.5)
    pred = assert_defined_output(model, pair)
    batch = ensure_batched(pair)
    points = [batch["keypoints0"] / W], [batch["keypoints1"] / W]
    _, features = model._cross_graph(batch["descriptors0"], batch["descriptors1"], points[0],
                                     points[1], batch["ptr0"], batch["ptr1"], torch.tensor([-0.5]))
    assert set(features[:, 4].tolist()) == {0.5, -0.5}  # t_j - t_i for both edge directions
    forward = model(custom_pair(random_keypoints(6), random_keypoints(6, 1), t0=9.5, t1=10.0))
    assert not torch.equal(forward["matchability0"], pred["matchability0"])


@pytest.mark.parametrize("missing", ["t0", "t1"])
def test_missing_timestamp_raises_for_dynamicglue_and_is_ignored_by_mnn(missing):
    pair = custom_pair(random_keypoints(4), random_keypoints(4, 1))
    del pair[missing]
    with pytest.raises(ValueError, match=f"{missing} .*timestamp.* is missing"):
        small_dynamicglue()(pair)
    assert_defined_output(MutualNearestNeighbor(), pair)
    timed = custom_pair(random_keypoints(4), random_keypoints(4, 1))
    batch = collate_pairs([{**timed, missing: None}, timed])
    with pytest.raises(ValueError, match=f"{missing} .*missing for some pairs"):
        small_dynamicglue()(batch)


# Row 11 ----------------------------------------------------------------------------------------

def _save_checkpoint(module: MatcherModule, path) -> None:
    checkpoint = {"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                  "pytorch-lightning_version": "2.6.6"}
    module.on_save_checkpoint(checkpoint)
    torch.save(checkpoint, path)


def test_checkpoint_of_another_architecture_names_the_mismatch(tmp_path):
    path = tmp_path / "dg.ckpt"
    _save_checkpoint(MatcherModule("dynamicglue", {**SMALL}), path)
    with pytest.raises(ValueError, match=r"n_layers: checkpoint 1, model 2.*weights do not fit"):
        MatcherModule.load_from_checkpoint(path, matcher_conf={**SMALL, "n_layers": 2})
    with pytest.raises(ValueError, match=r"descriptor_dim: checkpoint 16, model 32"):
        MatcherModule.load_from_checkpoint(path, matcher_conf={**SMALL, "descriptor_dim": 32})
    with pytest.raises(ValueError, match="holds matcher 'dynamicglue' but .* builds 'mnn'"):
        MatcherModule.load_from_checkpoint(path, matcher="mnn", matcher_conf={})
    # A setting that leaves the weights alone may change at load time.
    loaded = MatcherModule.load_from_checkpoint(path, matcher_conf={**SMALL,
                                                                     "filter_threshold": 0.3})
    assert loaded.matcher.filter_threshold == 0.3


def test_train_with_a_checkpoint_of_another_architecture_names_the_mismatch(compose_cfg,
                                                                            tmp_path):
    from dg_plugin.runs import train

    path = tmp_path / "other.ckpt"
    _save_checkpoint(MatcherModule("dynamicglue", {**SMALL, "input_dim": 256}), path)
    cfg = compose_cfg(["model=dynamicglue", "model.matcher_conf.descriptor_dim=16",
                       "model.matcher_conf.n_layers=3", "model.matcher_conf.num_heads=2",
                       "model.matcher_conf.input_dim=256", f"ckpt_path={path}", "callbacks=none",
                       "logger=[]", *SMALL_DATA])
    with pytest.raises(ValueError, match=r"n_layers: checkpoint 1, model 3"):
        train(cfg)


# Row 12 ----------------------------------------------------------------------------------------

class _WritesMarker:
    """Unpickling this calls ``open(marker, "w")``: code run by the pickle."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_checkpoint_whose_pickle_runs_code_is_refused(compose_cfg, tmp_path, monkeypatch):
    from dg_plugin.runs import train

    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    checkpoint = {"state_dict": MatcherModule("dynamicglue", {**SMALL}).state_dict(),
                  "payload": _WritesMarker(str(marker))}
    torch.save(checkpoint, path)
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        MatcherModule.load_from_checkpoint(path)
    # train.py passes weights_only=True explicitly, so even this opt-out does not unpickle code.
    monkeypatch.setenv("TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD", "1")
    cfg = compose_cfg(["model=dynamicglue", f"ckpt_path={path}", "callbacks=none", "logger=[]",
                       *SMALL_DATA])
    with pytest.raises(pickle.UnpicklingError, match="Weights only load failed"):
        train(cfg)
    assert not marker.exists()


# Row 13 ----------------------------------------------------------------------------------------

def test_non_finite_loss_batch_is_skipped_counted_and_training_goes_on(tmp_path):
    import csv

    import lightning as L
    from lightning.pytorch.loggers import CSVLogger

    from datamodules.points import PointsDataModule

    torch.manual_seed(0)
    datamodule = PointsDataModule(num_train=8, num_val=0, batch_size=2, num_points=20)
    module = MatcherModule("dynamicglue", {**SMALL, "input_dim": 256},
                           optimizer=lambda p: torch.optim.SGD(p, lr=0.1))
    real_loss, calls = module.matcher.loss, []

    def loss_nan_every_other_batch(pred, data):
        loss, terms = real_loss(pred, data)
        calls.append(len(calls))
        return (loss * math.nan if len(calls) % 2 == 0 else loss), terms

    module.matcher.loss = loss_nan_every_other_batch
    snapshots = [[p.detach().clone() for p in module.parameters()]]

    class Snapshot(L.Callback):
        def on_train_batch_end(self, *args) -> None:
            snapshots.append([p.detach().clone() for p in module.parameters()])

    trainer = L.Trainer(max_epochs=1, limit_val_batches=0, logger=CSVLogger(tmp_path),
                        log_every_n_steps=1, enable_checkpointing=False, callbacks=[Snapshot()],
                        enable_progress_bar=False, enable_model_summary=False)
    trainer.fit(module, datamodule=datamodule)
    assert len(calls) == 4 and module.skipped_batches == 2
    changed = [any(not torch.equal(a, b) for a, b in zip(before, after))
               for before, after in zip(snapshots, snapshots[1:])]
    assert changed == [True, False, True, False]  # the NaN batches left the weights alone
    assert all(torch.isfinite(p).all() for p in module.parameters())
    with open(next(tmp_path.rglob("metrics.csv"))) as file:
        skipped = [float(row["train/skipped_batches"]) for row in csv.DictReader(file)
                   if row.get("train/skipped_batches")]
    assert skipped[-1] == 2


# Row 14 ----------------------------------------------------------------------------------------

def test_unknown_registry_names_list_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown matcher 'nope'; valid names: .*dynamicglue"):
        get_matcher("nope")
    with pytest.raises(ValueError, match=r"unknown datamodule 'nope'; valid names: .*points"):
        get_datamodule_class("nope")
    from dg_plugin.features import extract

    with pytest.raises(ValueError, match=r"unknown features 'nope'; valid: .*sift"):
        extract(torch.zeros(8, 8), features="nope")


@pytest.mark.parametrize("group, valid", [("model", "dynamicglue"), ("data", "points"),
                                          ("trainer", "ddp")])
def test_unknown_config_group_option_lists_the_valid_ones(group, valid):
    GlobalHydra.instance().clear()
    try:
        with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
            with pytest.raises(MissingConfigException, match=rf"(?s)Available options.*{valid}"):
                compose(config_name="train", overrides=[f"{group}=nope"])
    finally:
        GlobalHydra.instance().clear()


# Rows 9 and 10: a saved street sequence with a corrupt image or a truncated pose file ---------

@pytest.fixture(scope="module")
def saved_street_sequence(tmp_path_factory):
    from dg_plugin.sim import StreetConfig, render_sequence, save_sequence

    folder = tmp_path_factory.mktemp("street") / "seq"
    save_sequence(render_sequence(StreetConfig(seed=3, num_frames=3, image_size=(160, 80),
                                               focal_length=100.0)), folder)
    return folder


def _copy(folder, tmp_path):
    import shutil

    return Path(shutil.copytree(folder, tmp_path / "copy"))


def test_row9_corrupt_or_truncated_image_names_the_file(saved_street_sequence, tmp_path):
    from dg_plugin.sim import load_sequence

    folder = _copy(saved_street_sequence, tmp_path)
    image = folder / "left" / "000001.png"
    image.write_bytes(image.read_bytes()[:40])  # truncated mid-header
    seq = load_sequence(folder)
    assert seq.frame(0).image_left.shape == (80, 160)  # other frames still load
    with pytest.raises(OSError, match=r"left/000001\.png is corrupt or truncated"):
        seq.frame(1)
    image.unlink()
    with pytest.raises(FileNotFoundError, match=r"left/000001\.png is missing"):
        seq.frame(1)


def test_row10_truncated_or_missing_pose_names_file_and_line(saved_street_sequence, tmp_path):
    from dg_plugin.sim import load_sequence

    folder = _copy(saved_street_sequence, tmp_path)
    poses = folder / "poses.txt"
    lines = poses.read_text().splitlines()
    poses.write_text("\n".join(lines[:1] + [" ".join(lines[1].split()[:7])] + lines[2:]) + "\n")
    with pytest.raises(ValueError, match=r"poses\.txt line 2: expected 12 numbers, got 7"):
        load_sequence(folder)
    poses.write_text("\n".join(lines[:2]) + "\n")  # the last frame's pose is missing
    with pytest.raises(ValueError, match=r"3 timestamps in times\.txt and 2 poses.*frame 2"):
        load_sequence(folder)
