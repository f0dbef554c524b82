"""Loggers, progress bar and checkpoint selection: CSV default, wandb offline, TensorBoard images,
MatchingCheckpoint's monitor and last.ckpt, early stopping."""

from __future__ import annotations

from pathlib import Path

import hydra
import lightning.pytorch as pl
import pytest
import torch
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint, RichProgressBar
from torch.utils.data import DataLoader

from callbacks.checkpoint import MatchingCheckpoint
from callbacks.matching_metrics import MatchingMetrics
from tests.conftest import SMALL_DATA
from tests.test_eval import compose_eval
from dg_plugin.runs import instantiate_group, train


def test_csv_is_the_default_logger_and_rich_shows_progress(compose_cfg, tmp_path):
    for cfg in (compose_cfg([]), compose_eval([], tmp_path)):
        assert list(cfg.logger) == ["csv"]
        callbacks = instantiate_group(cfg.callbacks)
        assert sum(isinstance(c, RichProgressBar) for c in callbacks) == 1


def test_wandb_runs_offline_without_an_account(compose_cfg, monkeypatch, tmp_path: Path):
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.delenv("WANDB_MODE", raising=False)
    monkeypatch.setenv("WANDB_DIR", str(tmp_path))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "config"))
    monkeypatch.setenv("WANDB_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.netrc with credentials
    monkeypatch.setenv("WANDB_BASE_URL", "http://127.0.0.1:9")  # any network call would fail
    monkeypatch.setenv("WANDB_SILENT", "true")
    cfg = compose_cfg(["model=mnn", "logger=wandb", "callbacks.match_visualizer.num_test_pairs=1"]
                      + SMALL_DATA)
    metrics = train(cfg)
    import wandb

    run = wandb.run
    assert run is not None and run.offline
    # The test metrics reached the run (its client-side summary) and the match picture its
    # media folder; the binary history is written asynchronously, so it is not read here.
    assert run.summary["test/auc@10"] == pytest.approx(metrics["test/auc@10"])
    wandb.finish()
    runs = list(tmp_path.rglob("offline-run-*"))
    assert len(runs) == 1, runs
    assert list(runs[0].rglob("test/matches/pair_00*.png"))


class _Scripted(pl.LightningModule):
    """Logs ``val/loss`` = ``losses[epoch]`` (and no pose metrics) and trains a dummy weight."""

    def __init__(self, losses: list[float]) -> None:
        super().__init__()
        self.losses = losses
        self.weight = torch.nn.Parameter(torch.zeros(()))

    def training_step(self, batch, batch_idx):
        return (self.weight - 1.0) ** 2

    def validation_step(self, batch, batch_idx):
        self.log("val/loss", self.losses[self.current_epoch])

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def _fit(module: pl.LightningModule, callbacks: list, epochs: int) -> pl.Trainer:
    trainer = pl.Trainer(accelerator="cpu", max_epochs=epochs, logger=False, callbacks=callbacks,
                         enable_progress_bar=False, enable_model_summary=False,
                         num_sanity_val_steps=0)
    data = DataLoader(torch.zeros(2, 1), batch_size=1)
    trainer.fit(module, train_dataloaders=data, val_dataloaders=data)
    return trainer


def test_checkpoint_monitors_pose_auc_with_matching_metrics_else_the_loss(tmp_path):
    with_metrics = MatchingCheckpoint(dirpath=str(tmp_path / "a"), monitor="val/auc@20",
                                      mode="max")
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False,
                         callbacks=[with_metrics, MatchingMetrics()])
    with_metrics.setup(trainer, _Scripted([1.0]), "fit")
    assert (with_metrics.monitor, with_metrics.mode) == ("val/auc@20", "max")

    alone = MatchingCheckpoint(dirpath=str(tmp_path / "b"), monitor="val/auc@20", mode="max")
    _fit(_Scripted([3.0, 1.0, 2.0]), [alone], epochs=3)
    assert (alone.monitor, alone.mode) == ("val/loss", "min")
    assert Path(alone.best_model_path).name == "epoch=1-step=4.ckpt"  # the lowest loss
    assert float(alone.best_model_score) == 1.0


class _ScriptedHomography(pl.LightningModule):
    """Validation on one hand-built homography pair (a shift by (5, 3) px): epochs listed in
    ``perfect`` predict every true match (corner error 0, ``val/h_auc@5`` = 1), the others none
    (a failed estimate, ``val/h_auc@5`` = 0); ``val/loss`` = ``losses[epoch]``."""

    def __init__(self, perfect: set[int], losses: list[float]) -> None:
        super().__init__()
        self.perfect, self.losses = perfect, losses
        self.weight = torch.nn.Parameter(torch.zeros(()))

    def training_step(self, batch, batch_idx):
        return (self.weight - 1.0) ** 2

    def validation_step(self, batch, batch_idx):
        keypoints0 = torch.tensor([[x, y] for x in (20.0, 90.0, 160.0, 230.0)
                                   for y in (30.0, 120.0, 200.0)])
        shift = torch.tensor([5.0, 3.0])
        pair = {"keypoints0": keypoints0, "keypoints1": keypoints0 + shift,
                "ptr0": torch.tensor([0, 12]), "ptr1": torch.tensor([0, 12]),
                "H_0to1": torch.tensor([[[1.0, 0.0, 5.0], [0.0, 1.0, 3.0], [0.0, 0.0, 1.0]]]),
                "image_size0": torch.tensor([[320.0, 240.0]])}
        matched = self.current_epoch in self.perfect
        matches0 = torch.arange(12) if matched else torch.full((12,), -1)
        self.log("val/loss", self.losses[self.current_epoch])
        return {"pred": {"matches0": matches0}, "batch": pair}

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_checkpoint_monitors_homography_auc_when_validation_logs_no_pose_auc(tmp_path):
    # The loss is lowest at epoch 2, the homography AUC highest at epoch 1.
    losses = [1.0, 3.0, 0.5]
    first = MatchingCheckpoint(dirpath=str(tmp_path), monitor="val/auc@20", mode="max",
                               save_last=True)
    trainer = _fit(_ScriptedHomography({1}, losses), [first, MatchingMetrics()], epochs=2)
    assert float(trainer.callback_metrics["val/h_auc@5"]) == 1.0  # epoch 1, scored for real
    assert "val/auc@20" not in trainer.callback_metrics
    assert (first.monitor, first.mode) == ("val/h_auc@5", "max")
    assert Path(first.best_model_path).name == "epoch=1-step=4.ckpt"
    assert float(first.best_model_score) == 1.0
    # Resumed for a worse third epoch: the saved monitor and best score are taken up (a lost
    # state would restart from -inf and make epoch 2 the best).
    resumed = MatchingCheckpoint(dirpath=str(tmp_path), monitor="val/auc@20", mode="max",
                                 save_last=True)
    trainer = pl.Trainer(accelerator="cpu", max_epochs=3, logger=False,
                         callbacks=[resumed, MatchingMetrics()], enable_progress_bar=False,
                         enable_model_summary=False, num_sanity_val_steps=0)
    data = DataLoader(torch.zeros(2, 1), batch_size=1)
    trainer.fit(_ScriptedHomography({1}, losses), train_dataloaders=data, val_dataloaders=data,
                ckpt_path=str(tmp_path / "last.ckpt"))
    assert trainer.current_epoch == 3 and float(trainer.callback_metrics["val/h_auc@5"]) == 0.0
    assert (resumed.monitor, resumed.mode) == ("val/h_auc@5", "max")
    assert Path(resumed.best_model_path).name == "epoch=1-step=4.ckpt"
    assert float(resumed.best_model_score) == 1.0


def test_default_callbacks_train_on_homography_data_without_overrides(compose_cfg):
    cfg = compose_cfg([])
    checkpoint = hydra.utils.instantiate(cfg.callbacks.model_checkpoint)
    metrics = hydra.utils.instantiate(cfg.callbacks.matching_metrics)
    assert (checkpoint.homography_monitor, checkpoint.homography_mode) == ("val/h_auc@5", "max")
    assert metrics.homography_ransac_px == 3.0
    trainer = _fit(_ScriptedHomography({0}, [2.0, 1.0]), [checkpoint, metrics], epochs=2)
    assert trainer.current_epoch == 2 and checkpoint.monitor == "val/h_auc@5"
    assert Path(checkpoint.best_model_path).name == "epoch_000.ckpt"  # not the lower loss


def test_last_checkpoint_is_the_last_epoch_even_when_it_is_not_the_best(tmp_path):
    losses = [1.0, 2.0, 3.0]  # only epoch 0 is ever the best
    ours = MatchingCheckpoint(dirpath=str(tmp_path / "ours"), filename="epoch_{epoch:03d}",
                              monitor="val/loss", mode="min", save_last=True)
    _fit(_Scripted(losses), [ours], epochs=3)
    last = torch.load(tmp_path / "ours" / "last.ckpt", weights_only=True)
    assert last["epoch"] == 2 and last["global_step"] == 6
    assert last["state_dict"]["weight"] != 0.0
    # Lightning's own ModelCheckpoint leaves last.ckpt at the best epoch here (the reason for
    # MatchingCheckpoint): resuming from it would silently repeat two epochs.
    stock = ModelCheckpoint(dirpath=str(tmp_path / "stock"), monitor="val/loss", mode="min",
                            save_last=True)
    _fit(_Scripted(losses), [stock], epochs=3)
    assert torch.load(tmp_path / "stock" / "last.ckpt", weights_only=True)["epoch"] == 0


def test_early_stopping_is_available_through_config(compose_cfg):
    cfg = compose_cfg(["callbacks=early_stopping"])
    callbacks = instantiate_group(cfg.callbacks)
    stopping = [c for c in callbacks if isinstance(c, EarlyStopping)]
    assert len(stopping) == 1
    assert stopping[0].monitor == "val/auc@20" and stopping[0].patience == 3
    assert any(isinstance(c, MatchingCheckpoint) for c in callbacks)  # the defaults stay
    module = _Scripted([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    es = hydra.utils.instantiate(cfg.callbacks.early_stopping, monitor="val/loss", mode="min",
                                 patience=1)
    trainer = _fit(module, [es], epochs=6)
    assert trainer.current_epoch == 2  # epoch 1 worse than 0: stop after patience 1


def test_disabling_the_progress_bar_drops_the_rich_callback(compose_cfg):
    from dg_plugin.runs import make_trainer

    cfg = compose_cfg(["+trainer.enable_progress_bar=false"])
    trainer = make_trainer(cfg, instantiate_group(cfg.callbacks), [])
    assert not any(isinstance(c, RichProgressBar) for c in trainer.callbacks)
    assert any(isinstance(c, MatchingCheckpoint) for c in trainer.callbacks)
