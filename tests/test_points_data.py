"""The synthetic ``data=points`` pairs: geometry, labels, determinism, batching, appearance."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kornia.feature import match_mnn
from kornia.geometry.camera import project_points, unproject_points
from kornia.geometry.epipolar import (essential_from_Rt, fundamental_from_essential,
                                      sampson_epipolar_distance)

from datamodules.points import PointsDataModule, PointsDataset
from dg_plugin.synthetic import (SceneConfig, SyntheticPair, generate_pair,
                                 generate_pair_with_scene, intrinsics, project)

NUM_PAIRS = 24


@pytest.fixture(scope="module")
def pairs() -> list[SyntheticPair]:
    return [generate_pair_with_scene(0, "train", i) for i in range(NUM_PAIRS)]


@pytest.fixture(scope="module")
def noise_free_pairs() -> list[SyntheticPair]:
    cfg = SceneConfig(pixel_noise=0.0)
    return [generate_pair_with_scene(0, "train", i, cfg) for i in range(8)]


def _true_counterparts(sp: SyntheticPair, keypoints0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints of image 0 (indices) whose 3D point is also seen in image 1, and those in 1."""
    position1 = {int(p): j for j, p in enumerate(sp.point_index1) if p >= 0}
    kept = [int(k) for k in keypoints0 if int(sp.point_index0[k]) in position1]
    return np.array(kept, int), np.array([position1[int(sp.point_index0[k])] for k in kept], int)


def _essential(T_0to1: torch.Tensor) -> torch.Tensor:
    """x1^T E x0 = 0 for camera 0 = world and camera 1 = T_0to1 (kornia)."""
    return essential_from_Rt(torch.eye(3, dtype=torch.float64)[None],
                             torch.zeros(1, 3, 1, dtype=torch.float64),
                             T_0to1[None, :3, :3].double(), T_0to1[None, :3, 3:].double())


def test_project_matches_hand_computed():
    K = intrinsics((640, 480), 500.0)
    assert np.allclose(K, [[500, 0, 320], [0, 500, 240], [0, 0, 1]])
    # x = 500 * 1 / 10 + 320, y = 500 * 0.5 / 10 + 240
    assert np.allclose(project(K, np.array([[1.0, 0.5, 10.0]])), [[370.0, 265.0]])


def test_noise_free_keypoints_are_projections_of_their_points(noise_free_pairs):
    for sp in noise_free_pairs:
        pair, scene = sp.pair, sp.scene
        seen0, seen1 = sp.point_index0 >= 0, sp.point_index1 >= 0
        points0 = torch.from_numpy(scene.points_t0[sp.point_index0[seen0]])
        points1 = torch.from_numpy(scene.points_t1[sp.point_index1[seen1]])
        T = torch.from_numpy(scene.T_0to1)
        points1_cam = points1 @ T[:3, :3].T + T[:3, 3]
        expected0 = project_points(points0, torch.from_numpy(scene.K0)[None])
        expected1 = project_points(points1_cam, torch.from_numpy(scene.K1)[None])
        assert torch.allclose(pair["keypoints0"][seen0].double(), expected0, atol=1e-3)
        assert torch.allclose(pair["keypoints1"][seen1].double(), expected1, atol=1e-3)


def test_static_matches_reproject_with_true_depth(noise_free_pairs):
    checked = 0
    for sp in noise_free_pairs:
        pair, scene = sp.pair, sp.scene
        matched = torch.nonzero(pair["gt_matches0"] >= 0)[:, 0]
        depth = torch.from_numpy(scene.points_t0[sp.point_index0[matched.numpy()], 2:3]).float()
        points_cam0 = unproject_points(pair["keypoints0"][matched], depth, pair["K0"][None])
        T = pair["T_0to1"]
        points_cam1 = points_cam0 @ T[:3, :3].T + T[:3, 3]
        reprojected = project_points(points_cam1, pair["K1"][None])
        target = pair["keypoints1"][pair["gt_matches0"][matched]]
        assert torch.allclose(reprojected, target, atol=1e-2)
        checked += len(matched)
    assert checked > 500


def test_epipolar_constraint_holds_for_static_and_fails_for_moving(pairs):
    static_errors, moving_errors = [], []
    for sp in pairs:
        pair = sp.pair
        F = fundamental_from_essential(_essential(pair["T_0to1"]), pair["K0"][None].double(),
                                       pair["K1"][None].double())
        matched = torch.nonzero(pair["gt_matches0"] >= 0)[:, 0]
        static_errors.append(sampson_epipolar_distance(
            pair["keypoints0"][matched][None].double(),
            pair["keypoints1"][pair["gt_matches0"][matched]][None].double(), F, squared=False)[0])
        moving0, moving1 = _true_counterparts(sp, np.flatnonzero(pair["moving0"].numpy()))
        if len(moving0):
            moving_errors.append(sampson_epipolar_distance(
                pair["keypoints0"][moving0][None].double(),
                pair["keypoints1"][moving1][None].double(), F, squared=False)[0])
    static_errors, moving_errors = torch.cat(static_errors), torch.cat(moving_errors)
    # Pixel noise 0.75 px per coordinate: the Sampson distance stays around a pixel.
    assert static_errors.mean() < 1.5 and static_errors.quantile(0.99) < 5.0
    assert moving_errors.mean() > 5.0 * static_errors.mean()
    assert len(moving_errors) > 100


def test_moving_keypoints_are_unmatchable_and_parked_objects_matchable(pairs):
    parked_matched = 0
    for sp in pairs:
        pair, scene = sp.pair, sp.scene
        for side, point_index in (("0", sp.point_index0), ("1", sp.point_index1)):
            moving = pair[f"moving{side}"].numpy()
            gt = pair[f"gt_matches{side}"].numpy()
            on_point = point_index >= 0
            assert np.array_equal(moving[on_point], scene.moving[point_index[on_point]])
            assert not moving[~on_point].any() and (gt[~on_point] == -1).all()
            assert (gt[moving] == -1).all()
        moved = np.linalg.norm(scene.points_t1 - scene.points_t0, axis=1)
        assert (moved[scene.moving] > 0.2).all() and (moved[~scene.moving] == 0).all()
        parked = (sp.point_index0 >= 0) & (scene.object_index[sp.point_index0] >= 0) \
            & ~pair["moving0"].numpy()
        parked_seen, _ = _true_counterparts(sp, np.flatnonzero(parked))
        assert (pair["gt_matches0"][parked_seen] >= 0).all()
        parked_matched += len(parked_seen)
    assert parked_matched > 100


def test_stereo_pairs_are_static_with_x_baseline(pairs):
    stereo = [sp.pair for sp in pairs if sp.scene.is_stereo]
    temporal = [sp.pair for sp in pairs if not sp.scene.is_stereo]
    assert stereo and temporal
    expected_T = torch.eye(4)
    expected_T[0, 3] = -0.3
    for pair in stereo:
        assert torch.equal(pair["T_0to1"], expected_T)
        assert pair["t0"] == pair["t1"]
        assert not pair["moving0"].any() and not pair["moving1"].any()
    for pair in temporal:
        assert 0.05 <= float(pair["t1"] - pair["t0"]) <= 0.3 + 1e-5
        assert 0.5 <= float(-pair["T_0to1"][2, 3]) <= 2.2  # mostly forward ego motion
    assert any(pair["moving0"].any() for pair in temporal)


def test_pair_layout_shapes_and_dtypes(pairs):
    pair = pairs[0].pair
    n, m = len(pair["keypoints0"]), len(pair["keypoints1"])
    assert pair["keypoints0"].dtype == torch.float32 and pair["descriptors1"].shape == (m, 256)
    assert pair["descriptors0"].shape == (n, 256) and pair["gt_matches0"].dtype == torch.long
    assert pair["moving1"].dtype == torch.bool and pair["moving0"].shape == (n,)
    assert pair["K0"].shape == (3, 3) and pair["T_0to1"].shape == (4, 4) and pair["t0"].dim() == 0
    assert pair["image_size0"].tolist() == [640.0, 480.0] and pair["name"] == "points/train/000000"
    assert torch.allclose(pair["descriptors0"].norm(dim=1), torch.ones(n))
    for sp in pairs:
        assert ((sp.pair["keypoints0"] >= 0) & (sp.pair["keypoints0"] < 640)).all()
        assert (sp.point_index0 < 0).any()  # extra keypoints are present


def test_keypoint_counts_vary_and_follow_num_points(pairs):
    counts = [len(sp.pair["keypoints0"]) for sp in pairs]
    assert len(set(counts)) > NUM_PAIRS // 2 and 150 <= np.mean(counts) <= 450
    small = [len(generate_pair(0, "train", i, SceneConfig(num_points=60))["keypoints0"])
             for i in range(8)]
    assert np.mean(small) < np.mean(counts) / 3


def test_gt_matches_are_mutual(pairs):
    for sp in pairs:
        gt0, gt1 = sp.pair["gt_matches0"], sp.pair["gt_matches1"]
        matched0 = torch.nonzero(gt0 >= 0)[:, 0]
        matched1 = torch.nonzero(gt1 >= 0)[:, 0]
        assert torch.equal(gt1[gt0[matched0]], matched0)
        assert torch.equal(gt0[gt1[matched1]], matched1)
        assert len(matched0) == len(matched1) > 0


def test_pairs_are_deterministic_per_seed():
    first, again = generate_pair(3, "val", 5), generate_pair(3, "val", 5)
    for key, value in first.items():
        assert torch.equal(value, again[key]) if torch.is_tensor(value) else value == again[key]
    other_seed = generate_pair(4, "val", 5)
    assert not torch.equal(first["descriptors0"][:5], other_seed["descriptors0"][:5])


def test_splits_hold_different_pairs():
    descriptors = [generate_pair(0, split, i)["descriptors0"][0]
                   for split in ("train", "val", "test") for i in range(3)]
    for a in range(len(descriptors)):
        for b in range(a + 1, len(descriptors)):
            assert not torch.allclose(descriptors[a], descriptors[b])


def test_config_rejects_bad_ranges():
    with pytest.raises(ValueError, match="dt_range"):
        SceneConfig(dt_range=(0.3, 0.1))
    with pytest.raises(ValueError, match="split"):
        generate_pair(0, "holdout", 0)


def test_dataset_caches_and_bounds_indices():
    dataset = PointsDataset("test", 2, seed=1, cache=True)
    assert dataset[1] is dataset[1] and dataset[0]["name"] == "points/test/000000"
    with pytest.raises(IndexError):
        dataset[2]


def test_datamodule_batches_have_consistent_ptr_and_reproducible_shuffle():
    dm = PointsDataModule(num_train=6, num_val=5, num_test=3, batch_size=3, num_points=80)
    dm.setup("fit")
    batch = next(iter(dm.val_dataloader()))
    expected = [dm.data_val[i] for i in range(3)]
    for side in "01":
        counts = [len(p[f"keypoints{side}"]) for p in expected]
        assert batch[f"ptr{side}"].tolist() == [0, *np.cumsum(counts).tolist()]
        assert torch.bincount(batch[f"batch{side}"], minlength=3).tolist() == counts
        assert len(batch[f"gt_matches{side}"]) == sum(counts)
    assert batch["name"] == [f"points/val/{i:06d}" for i in range(3)]
    assert batch["T_0to1"].shape == (3, 4, 4) and batch["t0"].shape == (3,)
    for b, pair in enumerate(expected):
        sl = slice(int(batch["ptr0"][b]), int(batch["ptr0"][b + 1]))
        assert torch.equal(batch["gt_matches0"][sl], pair["gt_matches0"])
    other = PointsDataModule(num_train=6, batch_size=3, num_points=80)
    other.setup("fit")
    assert next(iter(dm.train_dataloader()))["name"] == next(iter(other.train_dataloader()))["name"]
    with pytest.raises(RuntimeError, match="setup"):
        dm.test_dataloader()


def test_mnn_matches_static_and_moving_alike(pairs):
    correct_static = matched_static = moving_hit = moving_total = 0
    for sp in pairs:
        pair = sp.pair
        _, indices = match_mnn(pair["descriptors0"], pair["descriptors1"])
        i0, i1 = indices[:, 0], indices[:, 1]
        gt = pair["gt_matches0"][i0]
        correct_static += int((gt[gt >= 0] == i1[gt >= 0]).sum())
        matched_static += int((gt >= 0).sum())
        moving0, moving1 = _true_counterparts(sp, np.flatnonzero(pair["moving0"].numpy()))
        mnn_of = dict(zip(i0.tolist(), i1.tolist()))
        moving_hit += sum(mnn_of.get(int(k), -1) == int(j) for k, j in zip(moving0, moving1))
        moving_total += len(moving0)
    assert correct_static / matched_static > 0.8
    # Moving points look like any other point: MNN matches them too, so geometry must reject them.
    assert moving_total > 100 and moving_hit / moving_total > 0.5
