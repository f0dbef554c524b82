"""MatchVisualizer and dg_plugin.viz.draw_predictions: colours at the pixels that matter."""

from __future__ import annotations

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from callbacks.match_visualizer import MatchVisualizer, pair_picture
from dg_plugin import viz
from dg_plugin.batching import collate_pairs

WIDTH, HEIGHT = 120, 80
K = torch.tensor([[100.0, 0.0, 60.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]])
MATCHES0 = torch.tensor([0, 1, -1])  # the predicted matches of every pair of _pair()


def _pred(batch: dict) -> dict:
    return {"matches0": MATCHES0.repeat(int(batch["num_pairs"]))}


def _pair(index: int = 0) -> dict:
    """Camera 1 moves sideways (t = (1, 0, 0)): epipolar lines are rows, so a match is correct
    exactly when both keypoints lie on the same row.

    Image 0 keypoints: 0 (20, 30), 1 (50, 60), 2 (90, 15, moving); image 1: 0 (40, 30),
    1 (70, 20), 2 (10, 70). Predicted: 0 <-> 0 (same row: correct), 1 <-> 1 (wrong), 2 unmatched.
    """
    T = torch.eye(4)
    T[0, 3] = 1.0
    return {
        "keypoints0": torch.tensor([[20.0, 30.0], [50.0, 60.0], [90.0, 15.0]]),
        "keypoints1": torch.tensor([[40.0, 30.0], [70.0, 20.0], [10.0, 70.0]]),
        "moving0": torch.tensor([False, False, True]), "moving1": torch.zeros(3, dtype=bool),
        "image_size0": torch.tensor([WIDTH, HEIGHT]), "image_size1": torch.tensor([WIDTH, HEIGHT]),
        "K0": K, "K1": K, "T_0to1": T, "index": index,
    }


def _colour(image: np.ndarray, x: float, y: float) -> tuple[int, ...]:
    return tuple(int(v) for v in image[int(round(y)), int(round(x))])


def _near(image: np.ndarray, x: float, y: float, colour: tuple[int, ...]) -> bool:
    """An anti-aliased line of ``colour`` passes within a pixel of (x, y)."""
    patch = image[int(y) - 1:int(y) + 2, int(x) - 1:int(x) + 2].reshape(-1, 3).astype(int)
    return int(np.abs(patch - np.array(colour)).sum(1).min()) < 60


def test_picture_colours_keypoints_lines_and_moving_points():
    batch = collate_pairs([_pair()])
    image = pair_picture(_pred(batch), batch, 0)
    assert image.shape == (HEIGHT, 2 * WIDTH + viz.GAP, 3)
    offset = WIDTH + viz.GAP
    assert _colour(image, 20, 30) == viz.MATCHED and _colour(image, 50, 60) == viz.MATCHED
    assert _colour(image, 90, 15) == viz.NON_MATCHABLE  # unmatched in image 0
    assert _colour(image, offset + 40, 30) == viz.MATCHED
    assert _colour(image, offset + 10, 70) == viz.NON_MATCHABLE  # unmatched in image 1
    # The correct match runs along row 30: green in the gap between the images.
    assert _near(image, WIDTH + viz.GAP // 2, 30, viz.CORRECT_LINE)
    assert not _near(image, WIDTH + viz.GAP // 2, 30, viz.WRONG_LINE)
    # The wrong match (50, 60) -> (offset + 70, 20): its midpoint carries the wrong colour.
    mid_x, mid_y = (50 + offset + 70) / 2, (60 + 20) / 2
    assert _near(image, mid_x, mid_y, viz.WRONG_LINE)
    assert not _near(image, mid_x, mid_y, viz.CORRECT_LINE)
    # Without instance masks, the moving keypoint gets a magenta ring (radius 5).
    assert _near(image, 95, 15, viz.MOVING_OUTLINE)
    assert not _near(image, 25, 30, viz.MOVING_OUTLINE)


def test_correctness_falls_back_to_labels_without_poses():
    pair = _pair()
    for key in ("K0", "K1", "T_0to1"):
        del pair[key]
    pair["gt_matches0"] = torch.tensor([0, -1, -2])
    batch = collate_pairs([pair])
    image = pair_picture(_pred(batch), batch, 0)
    # Label 0 -> 0 agrees: correct; 1 -> 1 is labelled non-matchable (-1): wrong.
    assert _near(image, WIDTH + viz.GAP // 2, 30, viz.CORRECT_LINE)
    assert _near(image, (50 + WIDTH + viz.GAP + 70) / 2, 40, viz.WRONG_LINE)


class _Replay(pl.LightningModule):
    """Predicts MATCHES0 for every pair."""

    def __init__(self) -> None:
        super().__init__()
        self.anchor = torch.nn.Parameter(torch.zeros(()))

    def test_step(self, batch: dict, batch_idx: int) -> dict:
        return {"pred": _pred(batch), "batch": batch}

    def validation_step(self, batch: dict, batch_idx: int) -> dict:
        return self.test_step(batch, batch_idx)


def test_callback_draws_the_first_test_pairs_and_logs_them_to_tensorboard(tmp_path):
    from lightning.pytorch.loggers import TensorBoardLogger
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logger = TensorBoardLogger(str(tmp_path / "tb"), name=None)
    callback = MatchVisualizer(output_dir=str(tmp_path / "matches"), num_test_pairs=3)
    trainer = pl.Trainer(accelerator="cpu", logger=logger, callbacks=[callback],
                         enable_progress_bar=False, enable_model_summary=False)
    pairs = [_pair(i) for i in range(5)]
    trainer.test(_Replay(), DataLoader(pairs, batch_size=2, collate_fn=collate_pairs),
                 verbose=False)
    written = sorted(p.name for p in (tmp_path / "matches" / "test").iterdir())
    assert written == ["pair_00.png", "pair_01.png", "pair_02.png"]  # across the batch boundary
    import cv2

    drawn = cv2.imread(str(tmp_path / "matches" / "test" / "pair_02.png"))
    assert _colour(drawn, 20, 30) == viz.MATCHED
    events = EventAccumulator(logger.log_dir, size_guidance={"images": 0})
    events.Reload()
    tags = events.Tags()["images"]
    assert sorted(tags) == [f"test/matches/pair_{i:02d}" for i in range(3)]
    image = events.Images("test/matches/pair_00")[0]
    assert (image.width, image.height) == (2 * WIDTH + viz.GAP, HEIGHT)


def test_negative_pair_counts_are_refused(tmp_path):
    with pytest.raises(ValueError, match="num_val_pairs"):
        MatchVisualizer(str(tmp_path), num_val_pairs=-1)
