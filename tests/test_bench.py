"""bench/bench.py: inputs (street cache, cut / pad to N, real photographs), tables, CSV,
allocator rerun, a tiny run of each part."""

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
# bench/bench.py is the module; the bench/ folder beside it has no __init__.py.
sys.path.insert(0, str(ROOT / "bench"))
import bench  # noqa: E402
import bench_inputs  # noqa: E402
import bench_matchers  # noqa: E402
import bench_report  # noqa: E402
import bench_timing  # noqa: E402


def fake_features(left: int, right: int, frames: int = 2) -> dict:
    rng = np.random.default_rng(0)
    features = {}
    for frame in range(frames):
        for view, count in (("left", left), ("right", right)):
            features[f"keypoints_{view}{frame}"] = rng.uniform(0, 100, (count, 2))
            # Descriptor row r of a view is filled with r, so its origin is readable.
            features[f"descriptors_{view}{frame}"] = np.repeat(
                np.arange(count, dtype=np.float32)[:, None] + (1000 if view == "right" else 0),
                4, 1)
    return features


def test_street_side_keeps_the_strongest_and_pads_from_the_right_view():
    features = fake_features(left=5, right=4)
    keypoints, descriptors, real = bench_inputs._street_side(features, 0, 3)
    assert real == 3 and keypoints.shape == (3, 2)
    np.testing.assert_array_equal(descriptors[:, 0], [0, 1, 2])  # first = strongest
    keypoints, descriptors, real = bench_inputs._street_side(features, 0, 7)
    assert real == 5
    np.testing.assert_array_equal(descriptors[:, 0], [0, 1, 2, 3, 4, 1000, 1001])
    with pytest.raises(ValueError, match="fewer than the 10"):
        bench_inputs._street_side(features, 0, 10)


@pytest.fixture()
def small_street(monkeypatch, tmp_path):
    """A 2-frame 240x120 street scene instead of the bench's 1920x960 one."""
    monkeypatch.setattr(bench_inputs, "STREET_SIZE", (240, 120))
    monkeypatch.setattr(bench_inputs, "STREET_FOCAL", 150.0)
    monkeypatch.setattr(bench_inputs, "STREET_FRAMES", 2)
    return tmp_path / "cache"


def test_street_pair_is_cached_and_labels_are_mutual(small_street, monkeypatch):
    pair = bench_inputs.make_pair(40, 0, "street", small_street)
    assert bench_inputs.street_cache_path(small_street).exists()
    assert not list(small_street.glob("*.tmp"))  # written through a temporary + rename
    for side in "01":
        assert pair[f"keypoints{side}"].shape == (40, 2)
        assert pair[f"descriptors{side}"].shape == (40, bench_inputs.SIFT_DIM)
        # RootSIFT: non-negative, unit L2 norm.
        assert (pair[f"descriptors{side}"] >= 0).all()
        torch.testing.assert_close(pair[f"descriptors{side}"].norm(dim=1), torch.ones(40))
    assert float(pair["t1"] - pair["t0"]) == pytest.approx(0.1)
    gt0, gt1 = pair["gt_matches0"], pair["gt_matches1"]
    matched = torch.nonzero(gt0 >= 0).squeeze(1)
    assert len(matched) > 0
    assert torch.equal(gt1[gt0[matched]], matched)  # partners point back

    import dg_plugin.sim

    def no_render(*args, **kwargs):
        raise AssertionError("the cached features should have been read")

    monkeypatch.setattr(dg_plugin.sim, "render_sequence", no_render)
    again = bench_inputs.make_pair(40, 0, "street", small_street)
    assert torch.equal(again["descriptors0"], pair["descriptors0"])


def test_damaged_street_cache_is_rebuilt(small_street):
    path = bench_inputs.street_cache_path(small_street)
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not an npz")
    pair = bench_inputs.make_pair(20, 0, "street", small_street)
    assert pair["keypoints0"].shape == (20, 2)
    with np.load(path) as cached:
        assert "descriptors_left0" in cached


def test_random_pair_has_n_keypoints_and_valid_labels():
    pair = bench_inputs.make_pair(100, 0, "random")
    for side, other in (("0", "1"), ("1", "0")):
        assert pair[f"keypoints{side}"].shape == (100, 2)
        assert pair[f"descriptors{side}"].shape == (100, bench_inputs.DESCRIPTOR_DIM)
        gt = pair[f"gt_matches{side}"]
        assert ((gt >= -2) & (gt < 100)).all()
    with pytest.raises(ValueError, match="inputs"):
        bench_inputs.make_pair(10, 0, "noise")


def row(model, variant, n, median, peak=10.0, device="cpu", allocator="default"):
    return {"model": model, "variant": variant, "device": device, "threads": 2,
            "num_keypoints": n, "median_ms": median, "p10_ms": median * 0.9,
            "p90_ms": median * 1.1, "peak_mem_mb": peak, "allocator": allocator}


def test_ratio_column_divides_kornia_full_by_the_row():
    rows = [row("kornia_lightglue", "full", 512, 300.0), row("dynamicglue", "fast", 512, 75.0),
            row("kornia_lightglue", "full+bf16", 512, 40.0, device="cuda"),
            row("dynamicglue", "fast+bf16", 512, 10.0, device="cuda"),
            row("mnn", "default", 1024, 5.0)]
    lines = bench_report._markdown_table(rows, with_ratio=True)
    cells = {tuple(c.strip() for c in line.split("|")[1:3]): line.split("|")[-2].strip()
             for line in lines[2:]}
    assert cells["dynamicglue", "fast"] == "4.00"
    assert cells["kornia_lightglue", "full"] == "1.00"
    assert cells["dynamicglue", "fast+bf16"] == "4.00"  # against kornia's bf16 row
    assert cells["mnn", "default"] == "-"  # no kornia row at 1024


def test_growth_table_gives_ratio_per_doubling_and_memory_per_keypoint():
    rows = [row("dynamicglue", "fast", 1024, 100.0, peak=20.0),
            row("dynamicglue", "fast", 2048, 210.0, peak=40.0),
            row("dynamicglue", "fast", 4096, 420.0, peak=80.0)]
    line = bench_report.growth_table(rows)[2]
    assert [c.strip() for c in line.split("|")[3:-1]] == ["2.10", "2.00", "20", "20", "20"]


def test_csv_round_trip_has_the_issue_columns(tmp_path):
    rows = [row("dynamicglue", "fast", 512, 12.3456)]
    bench_report.write_csv(tmp_path / "bench.csv", rows)
    with (tmp_path / "bench.csv").open() as handle:
        header = next(csv.reader(handle))
    assert header[:9] == ["model", "variant", "device", "threads", "num_keypoints", "median_ms",
                          "p10_ms", "p90_ms", "peak_mem_mb"]
    back = bench_report.read_csv(tmp_path / "bench.csv")[0]
    assert back["num_keypoints"] == 512 and back["median_ms"] == pytest.approx(12.346)


def test_skip_by_size():
    args = bench.parse_args([])
    assert bench_matchers.skipped(args, "superglue", "default", 4096)
    assert not bench_matchers.skipped(args, "superglue", "default", 2048)
    assert not bench_matchers.skipped(args, "superglue", "default")  # built, then skipped at 4096


def test_tuned_allocator_runs_in_a_child_with_the_glibc_variables(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(bench.subprocess, "run",
                        lambda command, env, check: calls.append((command, env)))
    for key in bench_timing.TUNED_ALLOCATOR_ENV:
        monkeypatch.delenv(key, raising=False)
    bench.main(["--allocator", "tuned", "--out", str(tmp_path)])
    command, env = calls[0]
    assert command[1] == bench.__file__
    for key, value in bench_timing.TUNED_ALLOCATOR_ENV.items():
        assert env[key] == value
    assert not (tmp_path / "bench.csv").exists()  # the child writes it


def test_tiny_run_writes_csv_markdown_and_plot(tmp_path):
    bench.main(["--inputs", "random", "--sizes", "64", "--repeats", "1", "--warmup", "0",
                "--matchers", "dynamicglue", "kornia_lightglue", "mnn",
                "--skip", "dynamicglue:compiled", "dynamicglue:pyg", "kornia_lightglue:adaptive",
                "dynamicglue:torch",
                "--train-sizes", "64", "--allocator", "default", "--out", str(tmp_path)])
    rows = bench_report.read_csv(tmp_path / "bench.csv")
    assert {(r["model"], r["variant"], r["num_keypoints"]) for r in rows} == {
        (m, v, n) for m, v in (("dynamicglue", "fast"), ("kornia_lightglue", "full"),
                               ("mnn", "default")) for n in (64,)}
    assert all(r["median_ms"] > 0 and r["threads"] == 2 for r in rows)
    train = bench_report.read_csv(tmp_path / "train.csv")
    assert {(r["model"], r["variant"]) for r in train} == {("dynamicglue", "fast")}
    text = (tmp_path / "bench.md").read_text()
    assert "x kornia LG full" in text and "Training step" in text and "D=256" in text
    import cv2
    image = cv2.imread(str(tmp_path / "bench.png"))
    assert image is not None and image.shape[0] > 100


def test_make_bench_runs_the_script_in_bench_folder():
    assert Path(bench.__file__).resolve() == ROOT / "bench" / "bench.py"
    recipe = (ROOT / "Makefile").read_text().split("\nbench: setup\n", 1)[1].splitlines()[0]
    assert recipe.split() == ["$(PY)", "bench/bench.py", "$(ARGS)"]
    assert not (ROOT / "bench.py").exists()


def test_real_image_set_falls_back_to_skimage_without_opencv_doc(monkeypatch, tmp_path):
    monkeypatch.setattr(bench_inputs, "OPENCV_DATA", tmp_path)  # no vtest.avi / graf*.png there
    assert bench_inputs.real_image_set("auto") == "skimage"
    with pytest.raises(FileNotFoundError, match="opencv-doc"):
        bench_inputs.real_image_set("opencv")
    photographs = bench_inputs.real_photographs("skimage")
    assert set(photographs) == set(bench_inputs.REAL_PAIRS)
    original, warped = photographs["viewpoint"]["images"]
    assert original.shape == warped.shape and not np.array_equal(original, warped)


def test_lightglue_diagnostics_count_the_survivors_of_pruning():
    # kornia: prune0/1 count the pruning steps a keypoint survived (+1); survivors have the max.
    stop, kept = bench_matchers.lightglue_diagnostics({"stop": 4, "prune0": torch.tensor([[4, 4, 2, 1]]),
                                              "prune1": torch.tensor([[4, 3, 4, 4, 4, 1]])})
    assert stop == 4 and kept == (2 + 4) / 2
    # ours at full depth: every keypoint went through all 9 layers.
    stop, kept = bench_matchers.lightglue_diagnostics({"stop": torch.tensor([9]),
                                              "layers0": torch.full((5,), 9),
                                              "layers1": torch.full((3,), 9)})
    assert stop == 9 and kept == 4.0
    assert bench_matchers.lightglue_diagnostics({"matches0": torch.zeros(3)}) == (None, None)


@pytest.fixture()
def small_real(monkeypatch, tmp_path):
    """DISK at 320 px with at most 128 keypoints instead of 1280 px and 4096."""
    monkeypatch.setattr(bench_inputs, "REAL_LONGER_SIDE", 320)
    monkeypatch.setattr(bench_inputs, "REAL_MAX_KEYPOINTS", 128)
    return tmp_path


def test_real_inputs_time_the_pretrained_lightglue_against_dynamicglue(small_real):
    out = small_real / "run"
    bench.main(["--inputs", "real", "--real-images", "skimage", "--sizes", "128",
                "--repeats", "1", "--warmup", "0", "--allocator", "default",
                "--real-skip", "lightglue:adaptive", "lightglue:full",
                "--cache", str(small_real / "cache"), "--out", str(out)])
    assert not (out / "bench.csv").exists()  # no random-weight tables asked for
    cache = bench_inputs.real_cache_path(small_real / "cache", "skimage",
                                  bench_inputs.real_features(small_real / "cache", "skimage")
                                  ["extractor"].item())
    assert cache.exists() and not list(cache.parent.glob("*.tmp"))
    rows = {(r["pair"], r["model"], r["variant"]): r for r in bench_report.read_real_csv(out / "real.csv")}
    assert set(rows) == {(pair, model, variant) for pair in bench_inputs.REAL_PAIRS
                         for model, variant in (("kornia_lightglue", "adaptive"),
                                                ("kornia_lightglue", "full"),
                                                ("dynamicglue", "fast"))}
    for row in rows.values():
        assert row["image_set"] == "skimage" and row["num_keypoints"] == 128
        assert 0 < row["keypoints0"] <= 128 and 0 < row["keypoints1"] <= 128
        assert row["median_ms"] > 0 and row["repeats"] == 1
    # The shipped adaptive mode stops early on the easy pair, full depth runs all 9 layers; and
    # the authors' weights match most of the strongest keypoints of a stereo pair (random
    # weights give next to none above the filter threshold).
    adaptive = rows["easy", "kornia_lightglue", "adaptive"]
    full = rows["easy", "kornia_lightglue", "full"]
    assert adaptive["stop"] < 9 and adaptive["kept"] <= 128
    assert full["stop"] == 9 and full["kept"] == (full["keypoints0"] + full["keypoints1"]) / 2
    assert full["matches"] > 0.3 * min(full["keypoints0"], full["keypoints1"])
    assert rows["easy", "dynamicglue", "fast"]["stop"] is None
    text = (out / "bench.md").read_text()
    assert "## Against the pretrained LightGlue (real DISK keypoints)" in text
    assert "skimage set" in text
    for pair in bench_inputs.REAL_PAIRS:
        line = next(line for line in text.splitlines() if line.startswith(f"| {pair} | 128 |"))
        cells = [cell.strip() for cell in line.split("|")[1:-1]]
        dynamicglue = rows[pair, "dynamicglue", "fast"]["median_ms"]
        for cell, variant in ((cells[-2], "adaptive"), (cells[-1], "full")):
            lightglue = rows[pair, "kornia_lightglue", variant]["median_ms"]
            assert float(cell) == pytest.approx(lightglue / dynamicglue, abs=0.006)
        assert cells[5] == str(rows[pair, "kornia_lightglue", "adaptive"]["stop"])
        assert cells[8] == "9"


def test_dynamicglue_weights_must_take_disk_descriptors():
    folder = ROOT / "tests" / "fixtures" / "tiny_dynamicglue"  # an exported model, input_dim 32
    with pytest.raises(ValueError, match="dim 32, DISK's are 128"):
        bench_matchers.build_dynamicglue(str(folder))
    matcher, label = bench_matchers.build_dynamicglue(None)
    assert label == "random" and matcher.input_dim == bench_inputs.DISK_DIM
