"""eval.py: checkpoints, refusals, metrics files, per-model checkpoints, and a real multirun."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig

from dg_plugin.metrics import pose_auc
from dg_plugin.runs import evaluate, load_module, resolve_checkpoint
from tests.conftest import ROOT, SMALL_DATA, SMALL_DG, compose_config, compose_train
from dg_plugin.runs import train

EVAL_DATA = ["data=points", "data.num_test=8", "data.batch_size=4", "data.num_points=60"]


def compose_eval(overrides: list[str], output_dir: Path) -> DictConfig:
    """Compose conf/eval.yaml like ``python eval.py <overrides>``, writing into output_dir."""
    return compose_config("eval", overrides, output_dir)


@pytest.fixture(autouse=True)
def _clear_hydra():
    yield
    GlobalHydra.instance().clear()


def test_learned_model_without_checkpoint_is_refused(tmp_path):
    cfg = compose_eval(["model=lightglue"] + EVAL_DATA, tmp_path)
    with pytest.raises(ValueError, match=r"model=lightglue is a learned matcher.*ckpt_path"):
        evaluate(cfg)
    assert not (tmp_path / "metrics.json").exists()


def test_baseline_writes_metrics_and_pairs_that_agree(tmp_path):
    metrics = evaluate(compose_eval(["model=mnn"] + EVAL_DATA, tmp_path))
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["model"] == "mnn" and written["test/num_pairs"] == 8
    assert written["test/ms_per_pair"] > 0
    with open(tmp_path / "test_pairs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8
    # The per-pair file carries exactly what the AUC and match count were computed from.
    errors = [float(r["pose_error"]) for r in rows]
    assert pose_auc(errors) == pytest.approx([metrics["test/auc@5"], metrics["test/auc@10"],
                                              metrics["test/auc@20"]], abs=1e-6)
    assert sum(int(r["num_matches"]) for r in rows) == written["test/num_matches"]
    assert sorted(p.name for p in (tmp_path / "matches" / "test").iterdir()) == [
        f"pair_{i:02d}.png" for i in range(4)]


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> tuple[Path, dict[str, float]]:
    """A one-epoch tiny DynamicGlue trained and tested by train.py on the points data."""
    folder = tmp_path_factory.mktemp("train_run")
    cfg = compose_train(["model=dynamicglue"] + SMALL_DG + SMALL_DATA +
                        ["trainer.max_epochs=1", "callbacks.match_visualizer.num_val_pairs=0"],
                        folder)
    metrics = train(cfg)
    GlobalHydra.instance().clear()
    return folder, metrics


def test_checkpoint_evaluation_reproduces_the_training_test(trained_run, tmp_path):
    run_dir, train_metrics = trained_run
    cfg = compose_eval(["model=dynamicglue", f"ckpt_path={run_dir}", "data=points"] + SMALL_DATA,
                       tmp_path)
    metrics = evaluate(cfg)
    # Same weights, same test split: the numbers of train.py's own test after fitting.
    for key in ("test/auc@10", "test/precision", "test/matching_score", "test/k_mov",
                "test/num_matches"):
        assert metrics[key] == pytest.approx(train_metrics[key], abs=1e-6), key


def test_checkpoint_of_another_matcher_is_refused(trained_run, tmp_path):
    run_dir, _ = trained_run
    cfg = compose_eval(["model=lightglue", f"ckpt_path={run_dir}", "data=points"] + SMALL_DATA,
                       tmp_path)
    with pytest.raises(ValueError, match="holds matcher 'dynamicglue'"):
        evaluate(cfg)


def test_command_line_matcher_settings_win_over_the_checkpoint(trained_run, tmp_path):
    run_dir, _ = trained_run
    checkpoint = resolve_checkpoint(run_dir, "dynamicglue")
    cfg = compose_eval(["model=dynamicglue", "model.matcher_conf.filter_threshold=0.75"],
                       tmp_path)
    module = load_module(cfg, checkpoint)
    assert module.matcher.filter_threshold == 0.75
    # The architecture is the checkpoint's (32-d, 2 layers), not conf/model/dynamicglue.yaml's.
    assert module.hparams.matcher_conf["descriptor_dim"] == 32
    saved = torch.load(checkpoint, weights_only=True)["state_dict"]
    for key, value in module.state_dict().items():
        assert torch.equal(value, saved[key]), key


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"")
    return path


def test_checkpoints_are_found_in_run_and_multirun_folders(tmp_path):
    best = _touch(tmp_path / "0_lightglue" / "checkpoints" / "epoch_002.ckpt")
    _touch(tmp_path / "0_lightglue" / "checkpoints" / "last.ckpt")
    last_only = _touch(tmp_path / "1_dynamicglue" / "checkpoints" / "last.ckpt")
    assert resolve_checkpoint(tmp_path, "lightglue") == best
    assert resolve_checkpoint(tmp_path, "dynamicglue") == last_only
    assert resolve_checkpoint(tmp_path / "0_lightglue", "anything") == best
    assert resolve_checkpoint(best, "lightglue") == best
    with pytest.raises(FileNotFoundError, match=r"<n>_superglue/checkpoints"):
        resolve_checkpoint(tmp_path, "superglue")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resolve_checkpoint(tmp_path / "nowhere.ckpt", "lightglue")


def test_ckpts_mapping_names_each_models_checkpoint(tmp_path):
    mapping = ["ckpts.dynamicglue=/weights/dg.ckpt", "ckpts.lightglue=/weights/lg.ckpt"]
    assert compose_eval(["model=dynamicglue"] + mapping, tmp_path).ckpt_path == "/weights/dg.ckpt"
    assert compose_eval(["model=lightglue"] + mapping, tmp_path).ckpt_path == "/weights/lg.ckpt"
    assert compose_eval(["model=mnn"] + mapping, tmp_path).ckpt_path is None
    # An explicit ckpt_path wins over the mapping.
    cfg = compose_eval(["model=lightglue", "ckpt_path=/x.ckpt"] + mapping, tmp_path)
    assert cfg.ckpt_path == "/x.ckpt"


def test_multirun_writes_the_comparison_of_its_jobs(tmp_path):
    sweep = tmp_path / "sweep"
    command = [sys.executable, "eval.py", "-m", "model=mnn_ratio,mnn", "data=points",
               "data.num_test=4", "data.batch_size=4", "data.num_points=60",
               "callbacks.match_visualizer.num_test_pairs=1", f"hydra.sweep.dir={sweep}"]
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    with open(sweep / "comparison.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["model"] for r in rows] == ["mnn", "mnn_ratio"]  # paper order, not job order
    for row in rows:
        job = json.loads((Path(row["run_dir"]) / "metrics.json").read_text())
        assert float(row["AUC@10"]) == pytest.approx(100 * job["test/auc@10"])
        assert float(row["K_mov"]) == pytest.approx(100 * job["test/k_mov"])
        assert float(row["ms/pair"]) == pytest.approx(job["test/ms_per_pair"])
    table = (sweep / "comparison.md").read_text()
    assert "| mnn |" in table and "| mnn_ratio |" in table
    assert (sweep / "pose_error_curves.png").stat().st_size > 0
    assert (sweep / "moving_bars.png").stat().st_size > 0


def test_a_baseline_ignores_a_checkpoint_folder_made_for_the_learned_models(tmp_path):
    sweep = tmp_path / "train_sweep"
    _touch(sweep / "0_lightglue" / "checkpoints" / "last.ckpt")  # no job of mnn in it
    cfg = compose_eval(["model=mnn", f"ckpt_path={sweep}"] + EVAL_DATA, tmp_path)
    module = load_module(cfg, cfg.ckpt_path)
    assert module.hparams.matcher == "mnn"
