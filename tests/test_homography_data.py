"""data=homography and data=hpatches: exact labels, fixed pairs, homography metrics, callback."""

from __future__ import annotations

import math
import shutil
import subprocess
from pathlib import Path

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from callbacks.matching_metrics import MatchingMetrics
from datamodules.homography import HomographyDataModule, list_photos, split_photos
from datamodules.hpatches import HPatchesDataModule
from dg_plugin import registry
from dg_plugin.homography import homography_gt_matches, read_homography_file, warp_points
from dg_plugin.metrics import aggregate, homography_corner_error, homography_pair_statistics

FIXTURE = Path(__file__).parent / "fixtures" / "hpatches"
SIZE = (320, 240)


@pytest.fixture(scope="module")
def homography_data(tmp_path_factory):
    dm = HomographyDataModule(cache_dir=str(tmp_path_factory.mktemp("cache")), image_size=SIZE,
                              num_train_pairs=2, num_val_pairs=1, num_test_pairs=2,
                              batch_size=2)
    dm.prepare_data()
    dm.setup()
    return dm


# Ground truth ---------------------------------------------------------------------------------

def test_gt_matches_of_hand_built_keypoints():
    H = np.array([[1.0, 0.0, 10.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # x1 = x0 + 10
    keypoints0 = np.array([[5.0, 5.0],     # -> (15, 5): kp1 0 at 0.5 px, mutual      -> 0
                           [50.0, 50.0],   # -> (60, 50): kp1 1 at 1 px, mutual       -> 1
                           [95.0, 50.0],   # -> (105, 50): outside image 1            -> -1
                           [20.0, 20.0],   # -> (30, 20): kp1 2 at 4 px (3 < d <= 5)  -> -2
                           [70.0, 70.0],   # -> (80, 70): nearest kp1 27 px away      -> -1
                           [40.0, 80.0],   # -> (50, 80): kp1 4 at 1.2 px, but kp1 4 picks kp0 6
                           [41.5, 80.0]])  # -> (51.5, 80): kp1 4 at 0.3 px, mutual   -> 4
    keypoints1 = np.array([[15.5, 5.0], [60.0, 51.0], [34.0, 20.0],
                           [0.0, 0.0],     # <- (-10, 0): outside image 0             -> -1
                           [51.2, 80.0]])
    gt0, gt1 = homography_gt_matches(keypoints0, keypoints1, H, (100, 100), (100, 100),
                                     match_px=3.0, unmatchable_px=5.0)
    assert gt0.tolist() == [0, 1, -1, -2, -1, -2, 4]
    assert gt1.tolist() == [0, 1, -2, -1, 6]


def test_gt_matches_of_a_generated_pair_are_geometrically_right(homography_data):
    pair = homography_data.data_test[0]
    H = pair["H_0to1"].double().numpy()
    keypoints0, keypoints1 = pair["keypoints0"].numpy(), pair["keypoints1"].numpy()
    gt0, gt1 = pair["gt_matches0"].numpy(), pair["gt_matches1"].numpy()
    matched = np.flatnonzero(gt0 >= 0)
    assert len(matched) >= 20
    projected, _ = warp_points(H, keypoints0[matched])
    assert np.linalg.norm(projected - keypoints1[gt0[matched]], axis=1).max() <= 3.0
    assert (gt1[gt0[matched]] == matched).all()
    # -1 keypoints of image 0 land outside image 1 or more than unmatchable_px from any keypoint.
    projected, valid = warp_points(H, keypoints0[gt0 == -1])
    distance = np.linalg.norm(projected[:, None] - keypoints1[None], axis=2).min(1)
    outside = ~valid | (projected < -0.5).any(1) | (projected > np.array(SIZE) - 0.5).any(1)
    assert (outside | (distance > 5.0)).all()
    # The warp really is H: image 1 equals image 0 resampled by H (before photometric changes).
    dm = HomographyDataModule(cache_dir="unused", image_size=SIZE, photometric=False)
    clean = dm.make_pair("test", 0)
    assert np.allclose(clean["H_0to1"], H, atol=1e-4)
    inverse = cv2.warpPerspective(clean["image1"], np.linalg.inv(clean["H_0to1"]), SIZE)
    mask = cv2.warpPerspective(np.ones(SIZE[::-1], np.uint8), np.linalg.inv(clean["H_0to1"]),
                               SIZE, flags=cv2.INTER_NEAREST)
    mask = cv2.erode(mask, np.ones((5, 5), np.uint8)).astype(bool)
    diff = np.abs(inverse.astype(float) - clean["image0"].astype(float))[mask]
    assert mask.sum() > 0.3 * mask.size and diff.mean() < 8.0


def test_pairs_are_a_function_of_seed_and_index():
    def pair(index: int, seed: int = 0) -> dict:
        return HomographyDataModule(cache_dir="unused", image_size=SIZE,
                                    seed=seed).make_pair("val", index)

    first, again, other, reseeded = pair(3), pair(3), pair(4), pair(3, seed=1)
    assert np.array_equal(first["image0"], again["image0"])
    assert np.array_equal(first["image1"], again["image1"])
    assert np.array_equal(first["H_0to1"], again["H_0to1"])
    assert not np.allclose(first["H_0to1"], other["H_0to1"])
    assert not np.allclose(first["H_0to1"], reseeded["H_0to1"])


def test_splits_use_disjoint_photographs_and_keep_stereo_views_together():
    splits = split_photos(list_photos(None))
    names = {split: {p.stem for p in paths} for split, paths in splits.items()}
    assert all(names.values())
    assert not (names["train"] & names["test"]) and not (names["train"] & names["val"])
    assert not (names["val"] & names["test"])
    side = [s for s, stems in names.items() if "motorcycle_left" in stems]
    assert side and "motorcycle_right" in names[side[0]]
    explicit = split_photos(list_photos(None), test_photos=["coffee"], val_photos=["motorcycle"])
    assert [p.stem for p in explicit["test"]] == ["coffee"]
    assert {p.stem for p in explicit["val"]} == {"motorcycle_left", "motorcycle_right"}
    with pytest.raises(ValueError, match="nope"):
        split_photos(list_photos(None), test_photos=["nope"])


# Metrics --------------------------------------------------------------------------------------

def test_corner_error_matches_hand_computation():
    assert homography_corner_error(np.diag([1.0, 1.0, 1.0]) + np.array(
        [[0, 0, 3.0], [0, 0, 4.0], [0, 0, 0]]), np.eye(3), (10, 20)) == pytest.approx(5.0)
    # Scaling by 2 moves the corners (0,0), (10,0), (10,20), (0,20) by 0, 10, sqrt(500), 20.
    assert homography_corner_error(np.diag([2.0, 2.0, 1.0]), np.eye(3), (10, 20)) == \
        pytest.approx((0.0 + 10.0 + math.sqrt(500.0) + 20.0) / 4)


def test_homography_auc_matches_hand_computation_and_has_no_pose_auc():
    stats = [{"homography_error": e, "num_keypoints0": 1, "num_keypoints1": 1, "num_matches": 0,
              "num_correct": 0, "num_moving_matches": 0, "num_moving0": 0, "num_moving1": 0,
              "num_matched_moving0": 0, "num_matched_moving1": 0}
             for e in (0.5, 2.0, math.inf, 4.0)]
    metrics = aggregate(stats)
    # Recall 1/4 at 0.5, 2/4 at 2, 3/4 at 4 (inf never): trapezoids up to 1, 3 and 5 px.
    assert metrics["h_auc@1"] == pytest.approx((0.5 * 0.25 / 2 + 0.5 * 0.25) / 1)
    assert metrics["h_auc@3"] == pytest.approx((0.0625 + 1.5 * 0.375 + 1.0 * 0.5) / 3)
    assert metrics["h_auc@5"] == pytest.approx((0.0625 + 0.5625 + 2.0 * 0.625 + 0.75) / 5)
    assert not any(key.startswith("auc@") for key in metrics)


def test_perfect_matches_give_auc_one_and_too_few_matches_count_as_failure():
    rng = np.random.default_rng(0)
    H = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, -10.0], [1e-4, 2e-4, 1.0]])
    keypoints0 = torch.from_numpy(rng.uniform(0, 300, size=(50, 2)))
    keypoints1 = torch.from_numpy(warp_points(H, keypoints0.numpy())[0])
    perfect = homography_pair_statistics(keypoints0, keypoints1, torch.arange(50),
                                         torch.from_numpy(H), (320, 240))
    assert perfect["homography_error"] < 1e-3
    assert perfect["num_correct"] == perfect["num_matches"] == 50
    few = torch.full((50,), -1)
    few[:3] = torch.arange(3)
    failed = homography_pair_statistics(keypoints0, keypoints1, few, torch.from_numpy(H),
                                        (320, 240))
    assert failed["homography_error"] == math.inf
    assert aggregate([perfect])["h_auc@1"] == pytest.approx(1.0, abs=1e-3)
    both = aggregate([perfect, failed])
    for threshold in (1, 3, 5):
        assert both[f"h_auc@{threshold}"] == pytest.approx(0.5, abs=1e-3)
    assert both["precision"] == pytest.approx(1.0)
    assert both["matching_score"] == pytest.approx((50 / 50 + 3 / 50) / 2)


# HPatches -------------------------------------------------------------------------------------

def test_hpatches_reader_parses_the_fixture(tmp_path):
    from tools.fixtures.make_hpatches_fixture import REFERENCE_SIZE, viewpoint_homographies

    for k, H in enumerate(viewpoint_homographies(REFERENCE_SIZE), start=2):
        assert np.allclose(read_homography_file(FIXTURE / "v_fixture" / f"H_1_{k}"), H / H[2, 2],
                           rtol=1e-8, atol=1e-10)
    dm = HPatchesDataModule(root=str(FIXTURE), cache_dir=str(tmp_path), resize=None)
    dm.setup("test")
    names = [r["name"] for r in dm.data_test.records]
    assert names == [f"i_fixture/1_{k}" for k in range(2, 7)] + \
        [f"v_fixture/1_{k}" for k in range(2, 7)]
    only_v = HPatchesDataModule(root=str(FIXTURE), cache_dir=str(tmp_path), subset="v")
    assert len(only_v.records()) == 5
    with pytest.raises(ValueError, match="test split only"):
        dm.setup("fit")


@pytest.mark.parametrize("resize", [None, 120])
def test_hpatches_pairs_agree_with_the_warps(tmp_path, resize):
    dm = HPatchesDataModule(root=str(FIXTURE), cache_dir=str(tmp_path), subset="v", resize=resize)
    dm.setup("test")
    record, pair = dm.data_test.records[1], dm.data_test[1]  # v_fixture (1, 3)
    H = np.asarray(record["H_0to1"])
    image0 = cv2.imread(record["image_path0"], cv2.IMREAD_GRAYSCALE)
    image1 = cv2.imread(record["image_path1"], cv2.IMREAD_GRAYSCALE)
    size0, size1 = tuple(record["image_size0"]), tuple(record["image_size1"])
    if resize is not None:
        assert max(size0) == max(size1) == resize
        image0 = cv2.resize(image0, size0, interpolation=cv2.INTER_AREA)
        image1 = cv2.resize(image1, size1, interpolation=cv2.INTER_AREA)
    warped = cv2.warpPerspective(image0, H, size1).astype(float)
    interior = np.zeros(image1.shape, bool)
    interior[8:-8, 8:-8] = True
    assert np.abs(warped - image1)[interior].mean() < (6.0 if resize else 2.0)
    gt0 = pair["gt_matches0"].numpy()
    matched = np.flatnonzero(gt0 >= 0)
    assert len(matched) >= 5
    projected, _ = warp_points(H, pair["keypoints0"].numpy()[matched])
    assert np.linalg.norm(projected - pair["keypoints1"].numpy()[gt0[matched]], axis=1).max() <= 3


def test_hpatches_errors_name_the_missing_or_malformed_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere"):
        HPatchesDataModule(root=str(tmp_path / "nowhere"), cache_dir=str(tmp_path)).records()
    root = tmp_path / "copy"
    shutil.copytree(FIXTURE / "v_fixture", root / "v_fixture")
    (root / "v_fixture" / "H_1_4").write_text("1 0 0\n0 1\n")
    with pytest.raises(ValueError, match="H_1_4"):
        HPatchesDataModule(root=str(root), cache_dir=str(tmp_path)).records()
    (root / "v_fixture" / "H_1_4").unlink()
    with pytest.raises(FileNotFoundError, match="H_1_4"):
        HPatchesDataModule(root=str(root), cache_dir=str(tmp_path)).records()
    (root / "v_fixture" / "5.ppm").unlink()
    with pytest.raises(FileNotFoundError, match="5.ppm"):
        HPatchesDataModule(root=str(root), cache_dir=str(tmp_path)).records()


# Matchers and the callback --------------------------------------------------------------------

def test_matchers_take_a_batch_without_intrinsics_or_pose(homography_data):
    batch = next(iter(homography_data.test_dataloader()))
    assert "K0" not in batch and "T_0to1" not in batch and batch["H_0to1"].shape == (2, 3, 3)
    torch.manual_seed(0)
    dynamicglue = registry.get_matcher("dynamicglue", descriptor_dim=64, input_dim=128, n_layers=2)
    for matcher in (dynamicglue, registry.get_matcher("mnn")):
        pred = matcher(batch)
        assert pred["matches0"].shape == batch["gt_matches0"].shape
        assert pred["matches1"].shape == batch["gt_matches1"].shape
    # Training works too: the loss needs only the gt_matches.
    loss, _ = dynamicglue.loss(dynamicglue(batch), batch)
    assert torch.isfinite(loss)
    loss.backward()


class MnnModule(pl.LightningModule):
    def __init__(self) -> None:
        super().__init__()
        self.matcher = registry.get_matcher("mnn")
        self.anchor = torch.nn.Parameter(torch.zeros(()))

    def test_step(self, batch, batch_idx):
        return {"pred": self.matcher(batch), "batch": batch}

    validation_step = test_step


def test_callback_logs_homography_auc_and_no_pose_auc(homography_data, tmp_path):
    callback = MatchingMetrics(output_dir=str(tmp_path))
    trainer = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False,
                         callbacks=[callback])
    trainer.test(MnnModule(), datamodule=homography_data, verbose=False)
    metrics = dict(trainer.callback_metrics)
    assert {"test/h_auc@1", "test/h_auc@3", "test/h_auc@5"} <= set(metrics)
    assert not any(key.startswith("test/auc@") for key in metrics)
    # MNN on SIFT estimates these mild homographies well within 5 px.
    assert 0.0 <= float(metrics["test/h_auc@1"]) <= float(metrics["test/h_auc@5"]) <= 1.0
    assert float(metrics["test/h_auc@5"]) > 0.3
    trainer.validate(MnnModule(), datamodule=homography_data, verbose=False)
    assert "val/h_auc@5" in trainer.callback_metrics
    assert not any(key.startswith("val/auc@") for key in trainer.callback_metrics)
    rows = (tmp_path / "test_pairs.csv").read_text().splitlines()
    assert rows[0].split(",")[-1] == "homography_error" and len(rows) == 3


def test_test_stage_extracts_the_test_split_only_and_its_cache_ignores_train_size(tmp_path):
    def datamodule(num_train_pairs):
        return HomographyDataModule(cache_dir=str(tmp_path), image_size=SIZE,
                                    num_train_pairs=num_train_pairs, num_val_pairs=1,
                                    num_test_pairs=1, batch_size=1)

    dm = datamodule(4)
    dm.prepare_data()
    dm.setup("test")
    assert dm.index_path("test").is_file()
    assert not dm.index_path("train").exists() and not dm.index_path("val").exists()
    features = sorted((tmp_path / "homography").rglob("*.npz"))
    assert len(features) == 2  # the two images of the one test pair
    assert datamodule(400).index_path("test") == dm.index_path("test")
    assert datamodule(400).index_path("train") != dm.index_path("train")


# Multi-view training pairs ----------------------------------------------------------------------

def test_views_relative_homography_maps_view_a_onto_view_b():
    from dg_plugin.homography import make_homography_views, relative_homography

    rng = np.random.default_rng(3)
    photo = cv2.GaussianBlur(rng.integers(0, 255, (300, 400, 3), dtype=np.uint8), (0, 0), 2.0)
    made = make_homography_views(photo, SIZE, 7, 4, photometric=None)
    assert len(made["images"]) == 4 and np.allclose(made["H"][0], np.eye(3))
    for a, b in ((1, 2), (0, 3), (3, 1)):
        H_ab = relative_homography(made["H"][a], made["H"][b])
        # Warping view a by H_ab reproduces view b where both see the crop.
        warped = cv2.warpPerspective(made["images"][a], H_ab, SIZE, flags=cv2.INTER_LINEAR)
        mask = cv2.warpPerspective(np.ones(SIZE[::-1], np.uint8), H_ab, SIZE) > 0
        mask &= cv2.warpPerspective(np.ones(SIZE[::-1], np.uint8), made["H"][b], SIZE) > 0
        mask = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
        assert mask.sum() > 0.2 * mask.size
        diff = np.abs(warped.astype(float) - made["images"][b].astype(float))[mask]
        assert np.median(diff) < 3.0, (a, b, np.median(diff))
        # and differs from the unwarped view (the test would pass trivially otherwise)
        assert np.median(np.abs(made["images"][a].astype(float)
                                - made["images"][b].astype(float))[mask]) > 6.0
    with pytest.raises(ValueError, match="num_views"):
        make_homography_views(photo, SIZE, 0, 1)


def test_train_views_share_extractions(tmp_path):
    dm = HomographyDataModule(cache_dir=str(tmp_path), image_size=SIZE, num_train_pairs=8,
                              num_val_pairs=0, num_test_pairs=0, batch_size=2, train_views=4,
                              features={"name": "sift", "max_keypoints": 256})
    dm.setup("fit")
    records = dm.data_train.records
    assert len(records) == 8                      # 6 pairs of group 0 + 2 of group 1
    files = {r[f"features{s}"] for r in records for s in "01"}
    assert len(files) == 4 + 3                    # group 0: 4 views; group 1: views 0-2 used
    assert len(list((tmp_path / "homography" / "features").rglob("*.npz"))) == 8
    # Labels follow the relative homography: a matched keypoint lands within match_px.
    pair = dm.data_train[3]
    H = pair["H_0to1"].double().numpy()
    gt0 = pair["gt_matches0"].numpy()
    matched = gt0 >= 0
    assert matched.sum() > 10
    projected, _ = warp_points(H, pair["keypoints0"].double().numpy()[matched])
    error = np.linalg.norm(projected - pair["keypoints1"].double().numpy()[gt0[matched]], axis=1)
    assert error.max() <= 3.0 + 1e-6
    with pytest.raises(ValueError, match="train_views"):
        HomographyDataModule(cache_dir=str(tmp_path), train_views=1)


def test_train_roots_add_photographs_to_the_train_split_only(tmp_path):
    extra = tmp_path / "extra"
    (extra / "nested").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for name in ("nested/alpha.png", "beta.jpg"):
        cv2.imwrite(str(extra / name), rng.integers(0, 255, (120, 160, 3), dtype=np.uint8))
    plain = HomographyDataModule(cache_dir=str(tmp_path / "c")).photos()
    more = HomographyDataModule(cache_dir=str(tmp_path / "c"), train_roots=[str(extra)]).photos()
    assert more["val"] == plain["val"] and more["test"] == plain["test"]
    assert more["train"][:len(plain["train"])] == plain["train"]
    assert [p.name for p in more["train"][len(plain["train"]):]] == ["beta.jpg", "alpha.png"]
    with pytest.raises(FileNotFoundError, match="data.train_roots.*fetch_photos"):
        HomographyDataModule(cache_dir=str(tmp_path / "c"),
                             train_roots=[str(tmp_path / "missing")]).photos()


def test_fetch_photos_picks_the_listed_photographs_and_the_largest_plasma_file(tmp_path,
                                                                            load_tool):
    tool = load_tool("fetch_photos")
    mate = tmp_path / "usr/share/backgrounds/mate/nature"
    mate.mkdir(parents=True)
    for name in tool.MATE + ("Storm",):
        (mate / f"{name}.jpg").write_bytes(b"x")
    for name in tool.PLASMA:
        images = tmp_path / f"usr/share/wallpapers/{name}/contents/images"
        images.mkdir(parents=True)
        (images / "720x1440.jpg").write_bytes(b"small")
        (images / "5120x2880.png").write_bytes(b"the largest one")
    found = tool.wallpaper_sources(tmp_path)
    assert len(found) == len(tool.MATE) + len(tool.PLASMA) and "Storm.jpg" not in found
    assert found["EveningGlow.png"].name == "5120x2880.png"
    (mate / "Wood.jpg").unlink()
    with pytest.raises(FileNotFoundError, match="Wood"):
        tool.wallpaper_sources(tmp_path)


def _fake_deb(folder, package, files):
    """A real .deb (dpkg-deb --build) of ``package`` holding ``{path: bytes}``."""
    tree = folder / f"tree_{package}"
    (tree / "DEBIAN").mkdir(parents=True)
    (tree / "DEBIAN" / "control").write_text(
        f"Package: {package}\nVersion: 1.0\nArchitecture: all\nMaintainer: t <t@t>\n"
        f"Description: test\n")
    for path, data in files.items():
        (tree / path).parent.mkdir(parents=True, exist_ok=True)
        (tree / path).write_bytes(data)
    subprocess.run(["dpkg-deb", "--build", str(tree), str(folder / f"{package}_1.0_all.deb")],
                   check=True, capture_output=True)


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs Debian's dpkg-deb")
def test_fetch_photos_unpacks_a_set_from_deb_files_and_skips_it_when_complete(tmp_path,
                                                                            load_tool):
    tool = load_tool("fetch_photos")
    debs = tmp_path / "debs"
    debs.mkdir()
    photos = {name: f"photo {name}".encode() for name in tool.LOMIRI}
    first, last = tool.LOMIRI[:-1], tool.LOMIRI[-1:]
    _fake_deb(debs, "lomiri-wallpapers-16.04",
              {f"usr/share/backgrounds/{n}.jpg": photos[n] for n in first}
              | {"usr/share/backgrounds/Bridge_by_Sander_Klootwijk.jpg": b"left out"})
    _fake_deb(debs, "lomiri-wallpapers-20.04",
              {f"usr/share/backgrounds/{n}.jpg": photos[n] for n in last})
    root = tmp_path / "photos"
    tool.main(["--root", str(root), "--sets", "lomiri", "--deb-dir", str(debs)])
    out = root / "lomiri"
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{n}.jpg" for n in tool.LOMIRI)
    assert all((out / f"{n}.jpg").read_bytes() == photos[n] for n in tool.LOMIRI)
    assert not (root / "wallpapers").exists()          # only the asked set
    (out / f"{first[0]}.jpg").write_bytes(b"kept")     # a complete set is not fetched again
    tool.main(["--root", str(root), "--sets", "lomiri", "--deb-dir", str(tmp_path / "none")])
    assert (out / f"{first[0]}.jpg").read_bytes() == b"kept"
    (out / f"{first[0]}.jpg").unlink()                 # an incomplete one is, from its debs
    with pytest.raises(FileNotFoundError, match="lomiri-wallpapers-16.04"):
        tool.main(["--root", str(root), "--sets", "lomiri", "--deb-dir", str(tmp_path)])
    with pytest.raises(SystemExit):
        tool.main(["--sets", "nature"])
