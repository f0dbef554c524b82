"""MatchingMetrics in a real (tiny, CPU) Lightning run on a hand-made dataset with known metrics."""

from __future__ import annotations

import csv
import json
import math

import cv2
import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from callbacks.matching_metrics import MatchingMetrics
from dg_plugin.batching import collate_pairs, split_pairs

K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
R = torch.from_numpy(cv2.Rodrigues(np.array([0.0, 0.17, 0.03]))[0]).float()
T_VEC = torch.tensor([1.0, 0.1, 0.2])


def scene(num_points: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Projections of the same random points into image 0 (identity pose) and image 1 (R, T_VEC)."""
    generator = torch.Generator().manual_seed(seed)
    points = torch.tensor([-2.0, -1.5, 4.0]) + torch.tensor([4.0, 3.0, 4.0]) * torch.rand(
        num_points, 3, generator=generator)
    pixels0 = points @ K.T
    pixels1 = (points @ R.T + T_VEC) @ K.T
    return pixels0[:, :2] / pixels0[:, 2:], pixels1[:, :2] / pixels1[:, 2:]


def dataset() -> tuple[list[dict], list[torch.Tensor]]:
    """Three pairs and their predicted matches0.

    A: 16 keypoints seen in both images + 4 only in image 0; matches 0..13 exact, 14 <-> 15 swapped,
       16..19 unmatched. Moving: image 0 {0, 16}, image 1 {2, 14}.
    B: 4 + 4 keypoints, 3 exact matches (too few for a pose). Moving: image 0 {3}.
    C: 2 + 3 keypoints, no match. Moving: image 1 {0}.
    """
    T = torch.eye(4)
    T[:3, :3], T[:3, 3] = R, T_VEC
    kpts0_a, kpts1_a = scene(16, seed=21)
    extra = torch.tensor([[5.0, 5.0], [630.0, 10.0], [320.0, 470.0], [15.0, 400.0]])
    pairs = [
        dict(keypoints0=torch.cat([kpts0_a, extra]), keypoints1=kpts1_a,
             moving0=torch.isin(torch.arange(20), torch.tensor([0, 16])),
             moving1=torch.isin(torch.arange(16), torch.tensor([2, 14]))),
        dict(keypoints0=scene(4, seed=22)[0], keypoints1=scene(4, seed=22)[1],
             moving0=torch.tensor([False, False, False, True]), moving1=torch.zeros(4, dtype=bool)),
        dict(keypoints0=torch.tensor([[100.0, 100.0], [200.0, 200.0]]),
             keypoints1=torch.tensor([[100.0, 100.0], [200.0, 200.0], [300.0, 300.0]]),
             moving0=torch.zeros(2, dtype=bool), moving1=torch.tensor([True, False, False])),
    ]
    for index, pair in enumerate(pairs):
        pair.update(K0=K, K1=K, T_0to1=T, index=index)
    matches = [
        torch.cat([torch.arange(14), torch.tensor([15, 14]), torch.full((4,), -1)]),
        torch.tensor([0, 1, 2, -1]),
        torch.tensor([-1, -1]),
    ]
    return pairs, matches


# Hand counts from the docstring of dataset():
#   pose errors ~0, inf, inf            -> AUC@5/10/20 = 1/3 (the curve jumps to 1/3 at ~0)
#   correct/predicted A 14/16, B 3/3    -> P = (0.875 + 1) / 2 = 0.9375, C has no match
#   correct/keypoints0 A 14/20, B 3/4, C 0/2 -> MS = (0.7 + 0.75 + 0) / 3
#   moving-endpoint matches: A 0 (moving0), 2 (moving1), 15 -> 14 (moving1[14]) = 3 of 19 -> M_mov
#   matched moving keypoints: A 1 of {0, 16} + 2 of {2, 14}; B 0 of 1; C 0 of 1 -> K_mov = 3 / 6
EXPECTED = {
    "test/auc@5": 1 / 3,
    "test/auc@10": 1 / 3,
    "test/auc@20": 1 / 3,
    "test/precision": (14 / 16 + 1.0) / 2,
    "test/matching_score": (14 / 20 + 3 / 4 + 0.0) / 3,
    "test/m_mov": 3 / 19,
    "test/k_mov": 3 / 6,
    "test/num_pairs": 3.0,
    "test/num_matches": 19.0,
    "test/num_pairs_without_matches": 1.0,
}


class ReplayMatcher(pl.LightningModule):
    """Returns the precomputed matches of each pair in the batch, as a matcher's test_step would."""

    def __init__(self, matches: list[torch.Tensor]) -> None:
        super().__init__()
        self.matches = matches
        self.anchor = torch.nn.Parameter(torch.zeros(()))

    def _step(self, batch: dict) -> dict:
        pred = {"matches0": torch.cat([self.matches[int(i)] for i in batch["index"]])}
        return {"pred": pred, "batch": batch}

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        return self._step(batch)

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self._step(batch)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.0)


def make_trainer() -> pl.Trainer:
    return pl.Trainer(accelerator="cpu", devices=1, max_epochs=1, logger=False,
                      enable_checkpointing=False, enable_progress_bar=False,
                      enable_model_summary=False)


def loader(pairs: list[dict]) -> DataLoader:
    return DataLoader(pairs, batch_size=2, shuffle=False, collate_fn=collate_pairs)


def test_dataset_batches_keep_pairs_apart():
    # Precondition of the hand counts: batch 1 holds pairs A and B, batch 2 holds C.
    pairs, _ = dataset()
    first, second = list(loader(pairs))
    assert first["ptr0"].tolist() == [0, 20, 24] and second["ptr0"].tolist() == [0, 2]
    assert len(split_pairs(first)) == 2


def test_test_run_writes_hand_computed_metrics_json(tmp_path, capsys):
    pairs, matches = dataset()
    callback = MatchingMetrics(output_dir=str(tmp_path), model_name="replay", data_name="hand")
    trainer = make_trainer()
    trainer.callbacks.append(callback)
    trainer.test(ReplayMatcher(matches), dataloaders=loader(pairs), verbose=False)

    text = (tmp_path / "metrics.json").read_text()
    written = json.loads(text)  # raises on a partial or non-strict (NaN/inf) file
    assert written["model"] == "replay" and written["data"] == "hand"
    for key, value in EXPECTED.items():
        assert written[key] == pytest.approx(value, abs=1e-3), key
    assert sorted(p.name for p in tmp_path.iterdir()) == ["metrics.json", "test_pairs.csv"]
    with open(tmp_path / "test_pairs.csv") as f:
        rows = list(csv.DictReader(f))
    # One row per pair in loader order: A has an exact pose, B too few matches, C none.
    assert [int(r["num_matches"]) for r in rows] == [16, 3, 0]
    assert [int(r["num_correct"]) for r in rows] == [14, 3, 0]
    assert float(rows[0]["pose_error"]) < 0.1
    assert float(rows[1]["pose_error"]) == math.inf and float(rows[2]["pose_error"]) == math.inf
    assert [int(r["num_moving_matches"]) for r in rows] == [3, 0, 0]

    for key, value in EXPECTED.items():
        assert float(trainer.callback_metrics[key]) == pytest.approx(value, abs=1e-3), key
    assert callback.metrics["test"]["num_matches"] == 19.0
    printed = capsys.readouterr().out
    assert "AUC@5" in printed and "93.75" in printed  # P in %


def test_validation_logs_under_val_and_resets_each_epoch(tmp_path):
    pairs, matches = dataset()
    callback = MatchingMetrics()
    trainer = make_trainer()
    trainer.callbacks.append(callback)
    module = ReplayMatcher(matches)
    trainer.validate(module, dataloaders=loader(pairs), verbose=False)
    trainer.validate(module, dataloaders=loader(pairs), verbose=False)
    # A second epoch over the same 3 pairs must not pool with the first.
    assert callback.metrics["val"]["num_pairs"] == 3.0
    assert float(trainer.callback_metrics["val/k_mov"]) == pytest.approx(0.5)
    assert not (tmp_path / "metrics.json").exists()


def test_step_without_predictions_is_reported_clearly():
    class Silent(ReplayMatcher):
        def test_step(self, batch: dict, batch_idx: int) -> None:
            return None

    pairs, matches = dataset()
    trainer = make_trainer()
    trainer.callbacks.append(MatchingMetrics())
    with pytest.raises(TypeError, match="'pred'"):
        trainer.test(Silent(matches), dataloaders=loader(pairs), verbose=False)


def test_metrics_are_finite_for_a_split_without_matches(tmp_path):
    pairs, matches = dataset()
    callback = MatchingMetrics(output_dir=str(tmp_path))
    trainer = make_trainer()
    trainer.callbacks.append(callback)
    trainer.test(ReplayMatcher([torch.full_like(m, -1) for m in matches]),
                 dataloaders=loader(pairs), verbose=False)
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["test/num_matches"] == 0.0
    assert written["test/precision"] == 0.0 and written["test/m_mov"] == 0.0
    assert all(math.isfinite(v) for k, v in written.items() if k.startswith("test/"))
    assert written["model"] == "ReplayMatcher"


def test_ms_per_pair_is_the_summed_matcher_time_over_the_pairs(tmp_path):
    class Timed(ReplayMatcher):
        def test_step(self, batch: dict, batch_idx: int) -> dict:
            # Batches of 2 and 1 pairs "took" 0.03 s and 0.006 s: 36 ms over 3 pairs = 12 ms.
            return {**self._step(batch), "matcher_seconds": [0.03, 0.006][batch_idx]}

    pairs, matches = dataset()
    callback = MatchingMetrics(output_dir=str(tmp_path))
    trainer = make_trainer()
    trainer.callbacks.append(callback)
    trainer.test(Timed(matches), dataloaders=loader(pairs), verbose=False)
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["test/ms_per_pair"] == pytest.approx(12.0)
    assert float(trainer.callback_metrics["test/ms_per_pair"]) == pytest.approx(12.0)


def test_matcher_module_reports_its_forward_time():
    from dg_plugin.lit_module import MatcherModule

    pairs, _ = dataset()
    for pair in pairs:
        pair["descriptors0"] = torch.randn(len(pair["keypoints0"]), 8)
        pair["descriptors1"] = torch.randn(len(pair["keypoints1"]), 8)
    out = MatcherModule("mnn").test_step(collate_pairs(pairs), 0)
    assert 0.0 < out["matcher_seconds"] < 5.0
    assert out["pred"]["matches0"].shape == (26,)
