"""vo.py: the Hydra entry point end to end on tiny graded street sequences, and the table."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import open_dict

from dg_plugin.io.poses import read_tum

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["data.image_size=[480,240]", "sequence_options={num_frames: 5}", "depth.name=gt"]


def compose_vo(overrides: list[str], tmp_path: Path):
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(config_name="vo", overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.root_dir = str(ROOT)
        cfg.paths.output_dir = str(tmp_path / "run")
        cfg.paths.log_dir = str(tmp_path / "logs")
        cfg.paths.cache_dir = str(tmp_path / "cache")
        cfg.hydra.runtime.output_dir = str(tmp_path / "run")
        cfg.hydra.job.num = 0
    HydraConfig().set_config(cfg)
    return cfg


@pytest.fixture(scope="module")
def mnn_run(tmp_path_factory):
    from dg_plugin.vo.run import vo

    tmp_path = tmp_path_factory.mktemp("vo")
    cfg = compose_vo(["model=mnn"] + SMALL, tmp_path)
    return vo(cfg), tmp_path / "run", cfg


def test_vo_writes_metrics_trajectories_and_plots(mnn_run):
    report, run_dir, cfg = mnn_run
    names = ["street_low", "street_medium", "street_high"]
    assert list(report["sequences"]) == names
    assert json.loads((run_dir / "vo_metrics.json").read_text()) == report
    shares = [report["sequences"][n]["dynamic_share"] for n in names]
    assert shares[0] < shares[1] < shares[2]
    assert report["sequences"]["street_high"]["dynamic_label"] == "high"
    for name in names:
        metrics = report["sequences"][name]
        assert metrics["ate_4dof"]["rmse"] < 0.05 and metrics["ate_se3"]["rmse"] < 0.05
        assert metrics["tracking_losses"] == 0 and metrics["num_frames"] == 5
        assert set(metrics["rpe"]) == {"5", "10", "20", "40"}
        trajectory = read_tum(run_dir / f"trajectory_{name}.txt")
        assert len(trajectory.timestamps) == 5
        np.testing.assert_allclose(np.diff(trajectory.timestamps), 0.1, atol=1e-9)
        # The estimate starts at the ground truth's first pose (the anchor).
        seq = dict(cfg_sequences(cfg))[name]
        np.testing.assert_allclose(trajectory.poses[0], seq.frame(0).T_world_cam, atol=1e-9)
        np.testing.assert_allclose(trajectory.poses[-1][:3, 3], seq.frame(4).T_world_cam[:3, 3],
                                   atol=0.1)
    picture = cv2.imread(str(run_dir / "trajectories.png"))
    assert picture.shape == (28 + 420, 3 * 420, 3)
    assert cv2.imread(str(run_dir / "rpe.png")).shape == (420, 640, 3)
    assert not (run_dir / "vo_comparison.md").exists()  # single run: no table


def cfg_sequences(cfg):
    import hydra

    return hydra.utils.instantiate(cfg.data, _convert_="all").raw_sequences(
        "test", num_frames=5)


def test_learned_matcher_without_checkpoint_is_refused_with_the_fix(tmp_path):
    from dg_plugin.vo.run import vo

    with pytest.raises(ValueError, match="ckpts.lightglue"):
        vo(compose_vo(["model=lightglue"] + SMALL, tmp_path))
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        vo(compose_vo(["model=lightglue", "ckpt_path=missing.ckpt"] + SMALL, tmp_path))


def test_comparison_table_has_one_row_per_sequence_and_model(mnn_run, tmp_path):
    from dg_plugin.vo.run import write_comparison

    report, _, _ = mnn_run
    other = copy.deepcopy(report)
    other["model"] = "dynamicglue"
    for metrics in other["sequences"].values():
        metrics["ate_4dof"]["rmse"] *= 0.5
    for index, content in enumerate((report, other)):
        (tmp_path / f"{index}_{content['model']}").mkdir()
        (tmp_path / f"{index}_{content['model']}" / "vo_metrics.json").write_text(
            json.dumps(content))
    table = write_comparison(tmp_path).read_text().splitlines()
    rows = [line for line in table if line.startswith("| street_")]
    assert len(rows) == 6
    assert [r.split(" | ")[2] for r in rows] == ["dynamicglue", "mnn"] * 3
    assert rows[0].startswith("| street_high | high (")
    assert all(" | -50% | " in r for r in rows if "dynamicglue" in r)
    assert all(" | n/a | " in r for r in rows if "| mnn |" in r)


@pytest.mark.slow
def test_multirun_writes_the_comparison_in_the_sweep_folder(tmp_path):
    command = [sys.executable, "vo.py", "-m", "model=mnn,mnn_ratio", *SMALL,
               f"paths.cache_dir={tmp_path / 'cache'}", f"hydra.sweep.dir={tmp_path / 'sweep'}"]
    subprocess.run(command, cwd=ROOT, check=True, capture_output=True, timeout=600)
    table = (tmp_path / "sweep" / "vo_comparison.md").read_text()
    assert table.count("| street_") == 6 and "| mnn_ratio |" in table
    for job in ("0_mnn", "1_mnn_ratio"):
        assert (tmp_path / "sweep" / job / "trajectories.png").is_file()


def test_checkpoints_resolve_from_ckpts_or_a_training_sweep(tmp_path):
    from dg_plugin.vo.run import checkpoint_for

    sweep = tmp_path / "train_sweep"
    for job in ("0_lightglue", "1_dynamicglue"):
        (sweep / job / "checkpoints").mkdir(parents=True)
        (sweep / job / "checkpoints" / "last.ckpt").write_bytes(b"")
    cfg = compose_vo([f"ckpt_sweep={sweep}", f"ckpts.superglue={sweep}/0_lightglue/checkpoints/"
                                              f"last.ckpt"], tmp_path)
    assert checkpoint_for(cfg, "dynamicglue") == str(sweep / "1_dynamicglue/checkpoints/last.ckpt")
    assert checkpoint_for(cfg, "superglue") == str(sweep / "0_lightglue/checkpoints/last.ckpt")
    assert checkpoint_for(cfg, "mnn") is None


def test_descriptor_size_mismatch_is_named_before_running(mnn_run, tmp_path):
    from dg_plugin.vo.run import vo

    cfg = compose_vo(["model=lightglue", "allow_untrained=true", "model.matcher_conf.input_dim=64",
                      "model.matcher_conf.descriptor_dim=32", "model.matcher_conf.n_layers=1",
                      "model.matcher_conf.num_heads=2"] + SMALL, tmp_path)
    with open_dict(cfg):
        cfg.paths.cache_dir = mnn_run[2].paths.cache_dir  # the sequences rendered for mnn_run
    with pytest.raises(ValueError, match="expects 64-d descriptors but features=sift gives 128"):
        vo(cfg)


def test_max_frames_and_matcher_overrides(mnn_run, tmp_path):
    from dg_plugin.vo.run import build_matcher, vo

    cfg = compose_vo(["model=mnn", "max_frames=3", "matcher_overrides={ratio_threshold: 0.9}"]
                     + SMALL, tmp_path)
    with open_dict(cfg):
        cfg.paths.cache_dir = mnn_run[2].paths.cache_dir
    matcher, ckpt = build_matcher(cfg, "mnn")
    assert ckpt is None and matcher.conf["ratio_threshold"] == 0.9
    report = vo(cfg)
    assert {m["num_frames"] for m in report["sequences"].values()} == {3}
    assert len(read_tum(Path(cfg.paths.output_dir) / "trajectory_street_low.txt").poses) == 3


def test_command_line_matcher_conf_beats_the_checkpoint_as_in_eval(tmp_path):
    # Session 8: vo.py with a checkpoint ignored model.matcher_conf.filter_threshold=..., which
    # eval.py applies, so a threshold sweep over both gave VO numbers of the stored threshold.
    from dg_plugin.vo.run import build_matcher

    tiny = ROOT / "tests" / "fixtures" / "tiny_dynamicglue"  # an exported model
    stored = json.loads((tiny / "config.json").read_text())["matcher_conf"]["filter_threshold"]
    base = ["model=dynamicglue", f"ckpt_path={tiny}"]
    matcher, ckpt = build_matcher(compose_vo(base, tmp_path / "a"), "dynamicglue")
    assert ckpt is not None and matcher.matcher.filter_threshold == stored
    matcher, _ = build_matcher(
        compose_vo(base + ["model.matcher_conf.filter_threshold=0.77"], tmp_path / "b"),
        "dynamicglue")
    assert matcher.matcher.filter_threshold == 0.77 != stored
    matcher, _ = build_matcher(  # matcher_overrides win over both
        compose_vo(base + ["model.matcher_conf.filter_threshold=0.77",
                           "matcher_overrides={filter_threshold: 0.66}"], tmp_path / "c"),
        "dynamicglue")
    assert matcher.matcher.filter_threshold == 0.66


def test_uncached_features_give_the_same_trajectories_and_report_fps(mnn_run, tmp_path):
    from dg_plugin.vo.run import vo

    report, run_dir, _ = mnn_run
    uncached = vo(compose_vo(["model=mnn", "cache_features=false"] + SMALL, tmp_path))
    for name, metrics in uncached["sequences"].items():
        cached = report["sequences"][name]
        assert not metrics["features_cached"] and cached["features_cached"]
        # extraction is deterministic: the cache changes the time, not the answer
        assert metrics["ate_4dof"]["rmse"] == pytest.approx(cached["ate_4dof"]["rmse"], abs=1e-9)
        assert metrics["fps"] == pytest.approx(metrics["num_frames"] / metrics["seconds"])
    assert not any((tmp_path / "cache" / "vo" / "features").rglob("*.npz"))  # nothing cached


def test_more_scenes_per_grade_are_new_streets_grouped_by_grade(tmp_path):
    """per_grade=2: a second scene per grade from another seed (the first one unchanged), and
    the summary and the comparison table average each grade over its scenes."""
    from dg_plugin.vo.run import group_means, vo, write_comparison

    options = ["data.image_size=[480,240]", "depth.name=gt"]
    cfg = compose_vo(["model=mnn", "sequence_options={num_frames: 3, per_grade: 2}"] + options,
                     tmp_path)
    import hydra

    module = hydra.utils.instantiate(cfg.data, _convert_="all")
    both = dict(module.raw_sequences("test", num_frames=3, per_grade=2))
    assert list(both) == ["street_low", "street_low@2", "street_medium", "street_medium@2",
                          "street_high", "street_high@2"]
    # the first scene of a grade is the one per_grade=1 renders (the same cached folder)
    single = dict(module.raw_sequences("test", num_frames=3))
    assert single["street_high"].folder == both["street_high"].folder
    first = single["street_high"].frame(0).image_left
    assert not np.array_equal(both["street_high@2"].frame(0).image_left, first)
    with pytest.raises(ValueError, match="per_grade must be >= 1"):
        module.raw_sequences("test", per_grade=0)
    report = vo(cfg)
    groups = report["summary"]["groups"]
    assert list(groups) == ["street_low", "street_medium", "street_high"]
    for grade, values in groups.items():
        ates = [report["sequences"][name]["ate_4dof"]["rmse"] for name in (grade, f"{grade}@2")]
        assert values["sequences"] == 2
        assert values["ate_4dof_rmse_mean"] == pytest.approx(sum(ates) / 2)
    assert group_means({"a": report["sequences"]["street_low"]})["a"]["sequences"] == 1
    (tmp_path / "sweep" / "0_mnn").mkdir(parents=True)
    (tmp_path / "sweep" / "0_mnn" / "vo_metrics.json").write_text(json.dumps(report))
    table = write_comparison(tmp_path / "sweep").read_text()
    mean = groups["street_high"]["ate_4dof_rmse_mean"]
    assert f"| street_high | 2 | mnn | {mean:.3f} |" in table
