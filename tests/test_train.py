"""train(cfg) end to end on the synthetic points data, composed from conf/ like the CLI does."""

import csv
import json
from pathlib import Path

import pytest

from tests.conftest import CONF_DIR, SMALL_DATA, SMALL_DG, small_model_overrides
from dg_plugin.runs import train

# Full-size pretrained architectures (they cannot shrink): lightglue_pretrained runs in the
# default suite; lightglue_finetune is the same config under another name and LighterGlue the
# same class with other weights, so they run with the slow tests only.
_SLOW_CONFIGS = {"lightglue_finetune", "lighterglue_pretrained"}
MODEL_CONFIGS = [pytest.param(name, marks=pytest.mark.slow) if name in _SLOW_CONFIGS else name
                 for name in sorted(p.stem for p in (CONF_DIR / "model").glob("*.yaml"))]


@pytest.mark.parametrize("name", MODEL_CONFIGS)
def test_fast_dev_run_for_each_model(compose_cfg, name):
    cfg = compose_cfg(small_model_overrides(name) + SMALL_DATA + ["debug=fast_dev_run"])
    metrics = train(cfg)
    assert 0.0 <= metrics["test/auc@10"] <= 1.0
    assert metrics["test/num_pairs"] == 4  # fast_dev_run tests one batch of 4 pairs
    if not name.startswith("mnn"):
        assert metrics["train/loss"] > 0


def _logged(csv_path: Path, key: str) -> list[float]:
    with open(csv_path) as f:
        return [float(row[key]) for row in csv.DictReader(f) if row.get(key)]


def test_overfit_one_batch_loss_falls(compose_cfg, tmp_path):
    cfg = compose_cfg(["model=dynamicglue"] + SMALL_DG + SMALL_DATA +
                      ["debug=overfit", "trainer.max_epochs=40", "trainer.log_every_n_steps=1",
                       "model.optimizer.lr=3e-3", "callbacks=none"])
    train(cfg)
    losses = _logged(next(tmp_path.rglob("metrics.csv")), "train/loss")
    assert len(losses) == 40
    assert losses[-1] < 0.5 * losses[0], losses


def test_train_then_test_writes_metrics_json_and_checkpoints(compose_cfg, tmp_path):
    cfg = compose_cfg(["model=dynamicglue"] + SMALL_DG + SMALL_DATA + ["trainer.max_epochs=2"])
    metrics = train(cfg)
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["model"] == "dynamicglue" and written["data"] == "points"
    for key in ("auc@5", "auc@10", "auc@20", "precision", "matching_score", "m_mov", "k_mov",
                "num_pairs", "num_matches"):
        assert written[f"test/{key}"] == pytest.approx(metrics[f"test/{key}"], abs=1e-6)
    assert written["test/num_pairs"] == 8
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    assert "val/loss" in metrics


def test_resume_from_last_checkpoint_continues_training(compose_cfg, tmp_path):
    cfg = compose_cfg(["model=dynamicglue"] + SMALL_DG + SMALL_DATA +
                      ["trainer.max_epochs=1", "test=false"])
    train(cfg)
    cfg = compose_cfg(["model=dynamicglue"] + SMALL_DG + SMALL_DATA +
                      ["trainer.max_epochs=2", "test=false", "ckpt_path=last"])
    train(cfg)
    import torch

    ckpt = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["epoch"] == 1 and ckpt["global_step"] == 2 * 4  # 16 pairs / batch 4, 2 epochs
    assert ckpt["matcher"] == "dynamicglue"


def test_mnn_skips_fit_and_tests(compose_cfg, tmp_path):
    metrics = train(compose_cfg(["model=mnn"] + SMALL_DATA))
    assert "train/loss" not in metrics
    assert not (tmp_path / "checkpoints").exists()
    assert metrics["test/num_pairs"] == 8


def test_short_training_rejects_moving_keypoints_better_than_mnn(compose_cfg, tmp_path):
    """~2 minutes of CPU training: DynamicGlue already matches far fewer moving keypoints."""
    data = ["data.num_train=1200", "data.num_val=8", "data.num_test=32", "data.batch_size=8",
            "data.num_points=150"]
    dg = train(compose_cfg(["model=dynamicglue", "model.matcher_conf.descriptor_dim=64",
                            "model.matcher_conf.n_layers=3", "model.matcher_conf.num_heads=2",
                            "model.matcher_conf.input_dim=256", "model.optimizer.lr=1e-3",
                            "trainer.max_epochs=1", "logger=csv"] + data))
    mnn = train(compose_cfg(["model=mnn"] + data))
    assert mnn["test/k_mov"] > 0.8  # appearance alone cannot tell moving from static
    assert dg["test/k_mov"] < 0.5 * mnn["test/k_mov"], (dg, mnn)
    assert dg["test/m_mov"] < mnn["test/m_mov"]
    # ... while still matching the static scene, not by refusing to match at all.
    assert dg["test/matching_score"] > 0.2 and dg["test/precision"] > 0.7


def test_init_from_copies_weights_and_starts_a_new_run(compose_cfg, tmp_path):
    import hydra
    import torch

    from dg_plugin.api import ArchitectureMismatchError
    from dg_plugin.runs import init_weights

    overrides = ["model=dynamicglue"] + SMALL_DG + SMALL_DATA + ["test=false"]
    train(compose_cfg(overrides + ["trainer.max_epochs=1"]))
    source = tmp_path / "checkpoints" / "last.ckpt"
    trained = torch.load(source, weights_only=True)["state_dict"]
    cfg = compose_cfg(overrides)
    module = hydra.utils.instantiate(cfg.model, _convert_="all")
    init_weights(module, str(source))
    for key, value in module.state_dict().items():
        assert torch.equal(value, trained[key]), key
    # through train(): the weights are copied, the step count and optimizer start afresh
    copy = tmp_path / "source.ckpt"
    source.rename(copy)
    train(compose_cfg(overrides + ["trainer.max_epochs=1", f"init_from={copy}"]))
    resumed = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)
    assert resumed["global_step"] == 4  # one epoch of 16 pairs / batch 4, not 8
    # another architecture is refused, naming the shapes
    tiny = Path(__file__).parent / "fixtures" / "tiny_dynamicglue"  # 16-d, input_dim 32
    with pytest.raises(ArchitectureMismatchError, match="shape"):
        init_weights(module, str(tiny))
    with pytest.raises(FileNotFoundError, match="init_from"):
        init_weights(module, str(tmp_path / "missing.ckpt"))
