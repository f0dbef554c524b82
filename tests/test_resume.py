"""Resume and pre-emption with real processes: SIGKILL + ``ckpt_path=last``, and SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import pytest
import torch
from lightning.fabric.utilities.data import _set_sampler_epoch

from datamodules.points import EpochSeededSampler, PointsDataModule
from tests.conftest import ROOT, SMALL_DATA, SMALL_DG

BASE = ["data=points", "model=dynamicglue", *SMALL_DG, *SMALL_DATA, "test=false",
        "trainer.deterministic=true",
        "+trainer.enable_progress_bar=false"]


class Stall(L.Callback):
    """Test helper: at a chosen point of training, write ``marker`` and wait for a signal.

    ``at_epoch_start=e`` waits when epoch ``e`` starts (the checkpoints of epoch ``e - 1`` are on
    disk); ``after_step=s`` waits after the training batch that makes ``global_step == s``.
    The wait ends after ``seconds`` or as soon as Lightning has seen a SIGTERM.
    """

    def __init__(self, marker: str, at_epoch_start: int | None = None,
                 after_step: int | None = None, seconds: float = 300.0) -> None:
        self.marker = marker
        self.at_epoch_start = at_epoch_start
        self.after_step = after_step
        self.seconds = seconds

    def _wait(self, trainer: L.Trainer) -> None:
        Path(self.marker).write_text(str(trainer.global_step))
        deadline = time.monotonic() + self.seconds
        while time.monotonic() < deadline and not trainer.received_sigterm:
            time.sleep(0.05)

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if trainer.current_epoch == self.at_epoch_start:
            self._wait(trainer)

    def on_train_batch_end(self, trainer: L.Trainer, *args) -> None:
        if trainer.global_step == self.after_step:
            self._wait(trainer)


def start_train(overrides: list[str], run_dir: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    log = open(run_dir.parent / f"{run_dir.name}.log", "w")
    return subprocess.Popen([sys.executable, "train.py", *overrides, f"hydra.run.dir={run_dir}"],
                            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def wait_for(path: Path, process: subprocess.Popen, timeout: float = 240.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if process.poll() is not None:
            raise AssertionError(f"train.py exited with {process.returncode} before {path} "
                                 f"appeared; see the .log next to the run folder")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"{path} did not appear within {timeout} s")
        time.sleep(0.1)


def finish(process: subprocess.Popen, timeout: float = 300.0) -> int:
    try:
        return process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        raise


def stall_overrides(marker: Path, **where: int) -> list[str]:
    return ["+callbacks.stall._target_=tests.test_resume.Stall",
            f"+callbacks.stall.marker={marker}",
            *(f"+callbacks.stall.{key}={value}" for key, value in where.items())]


def load(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


def test_shuffle_order_depends_only_on_seed_and_epoch():
    orders = {}
    for epoch in (0, 1, 0):
        sampler = EpochSeededSampler(16, seed=3)
        sampler.set_epoch(epoch)
        orders.setdefault(epoch, []).append(list(sampler))
    assert orders[0][0] == orders[0][1] and sorted(orders[0][0]) == list(range(16))
    assert orders[1][0] != orders[0][0]
    # What a resumed run sees: a fresh datamodule, told the epoch by Lightning.
    names = []
    for _ in range(2):
        datamodule = PointsDataModule(num_train=8, batch_size=8, num_points=20, seed=5)
        datamodule.setup("fit")
        loader = datamodule.train_dataloader()
        _set_sampler_epoch(loader, 1)
        names.append(next(iter(loader))["name"])
    assert names[0] == names[1]


@pytest.mark.slow
def test_killed_run_resumed_from_last_matches_an_uninterrupted_run(tmp_path):
    straight_dir, killed_dir = tmp_path / "straight", tmp_path / "killed"
    marker = tmp_path / "epoch1.started"
    straight = start_train([*BASE, "trainer.max_epochs=2"], straight_dir)
    killed = start_train([*BASE, "trainer.max_epochs=2",
                          *stall_overrides(marker, at_epoch_start=1)], killed_dir)
    wait_for(marker, killed)
    killed.send_signal(signal.SIGKILL)
    assert killed.wait(timeout=30) == -signal.SIGKILL
    at_kill = load(killed_dir / "checkpoints" / "last.ckpt")
    assert at_kill["epoch"] == 0 and at_kill["global_step"] == 4
    resumed = start_train([*BASE, "trainer.max_epochs=2", "ckpt_path=last"], killed_dir)
    assert finish(straight) == 0 and finish(resumed) == 0
    final_straight = load(straight_dir / "checkpoints" / "last.ckpt")
    final_resumed = load(killed_dir / "checkpoints" / "last.ckpt")
    assert final_straight["global_step"] == final_resumed["global_step"] == 8
    for key, value in final_straight["state_dict"].items():
        assert torch.allclose(final_resumed["state_dict"][key], value, rtol=0, atol=1e-6), key
    # Epoch 1 moved the weights, so this compares two trainings, not two epoch-0 checkpoints.
    assert any(not torch.equal(at_kill["state_dict"][key], value)
               for key, value in final_straight["state_dict"].items())


def test_sigterm_saves_a_checkpoint_before_exit(tmp_path):
    run_dir, marker = tmp_path / "run", tmp_path / "step2.done"
    process = start_train([*BASE, "trainer.max_epochs=1", "data.num_val=4", "data.num_points=30",
                           *stall_overrides(marker, after_step=2)], run_dir)
    wait_for(marker, process)
    assert not (run_dir / "checkpoints" / "last.ckpt").exists()  # nothing saved before epoch end
    process.send_signal(signal.SIGTERM)
    finish(process, timeout=120)
    checkpoint = load(run_dir / "checkpoints" / "last.ckpt")
    assert checkpoint["global_step"] == 2 and checkpoint["matcher"] == "dynamicglue"
    assert "optimizer_states" in checkpoint and "loops" in checkpoint
    assert not list((run_dir / "checkpoints").glob(".*tmp"))  # the atomic write left no temp file
