"""Lightning DDP (``trainer=ddp``) with 2 CPU processes over gloo, through train.py."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT, SMALL_DATA, SMALL_DG

# 8 test pairs over 2 ranks: 4 each, so the DistributedSampler pads nothing.
BASE = ["model=dynamicglue", "data=points", *SMALL_DG, *SMALL_DATA, "model.optimizer.lr=3e-3",
        "model.matcher_conf.filter_threshold=0.0",  # mutual maxima: non-trivial metrics
        "trainer.log_every_n_steps=1", "+trainer.enable_progress_bar=false"]


def run_train(overrides: list[str], run_dir: Path, timeout: float = 500) -> str:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "train.py", *overrides, f"hydra.run.dir={run_dir}"],
                            cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout + result.stderr


def logged(run_dir: Path, key: str) -> list[float]:
    values = []
    for path in sorted(run_dir.rglob("metrics.csv")):
        with open(path) as file:
            values += [float(row[key]) for row in csv.DictReader(file) if row.get(key)]
    return values


@pytest.mark.slow
def test_ddp_two_cpu_processes_train_and_gather_test_metrics(tmp_path):
    ddp_dir, single_dir = tmp_path / "ddp", tmp_path / "single"
    output = run_train([*BASE, "trainer=ddp", "trainer.devices=2", "trainer.max_epochs=3"],
                       ddp_dir)
    assert "distributed_backend=gloo" in output and "Starting with 2 processes" in output
    val_losses = logged(ddp_dir, "val/loss")
    assert len(val_losses) == 3 and val_losses[-1] < val_losses[0], val_losses
    checkpoints = sorted(p for p in (ddp_dir / "checkpoints").glob("*.ckpt")
                         if p.name != "last.ckpt")
    assert (ddp_dir / "checkpoints" / "last.ckpt").is_file() and len(checkpoints) == 1
    # 16 pairs / (2 ranks * batch 4) = 2 optimizer steps per epoch.
    ddp_metrics = json.loads((ddp_dir / "metrics.json").read_text())
    assert ddp_metrics["test/num_pairs"] == 8  # gathered from both ranks, no padding duplicates
    assert ddp_metrics["test/num_matches"] > 0

    run_train([*BASE, "train=false", f"ckpt_path={checkpoints[0]}"], single_dir)
    single_metrics = json.loads((single_dir / "metrics.json").read_text())
    assert set(single_metrics) == set(ddp_metrics)
    for key, value in single_metrics.items():
        if key.endswith("ms_per_pair"):  # a wall-clock timing, not a metric of the matches
            assert ddp_metrics[key] > 0, key
        elif isinstance(value, float):
            assert ddp_metrics[key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
        else:
            assert ddp_metrics[key] == value, key
