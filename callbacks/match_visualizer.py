"""Lightning callback that draws a matcher's predictions on fixed validation and test pairs."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_only

from dg_plugin.batching import pair_slices
from dg_plugin.io import write_atomic
from dg_plugin.metrics import EPIPOLAR_THRESHOLD, match_errors
from dg_plugin.viz import draw_predictions, moving_mask, read_gray_or_blank

log = logging.getLogger(__name__)


def _text(value: Any) -> str:
    """A path or kind stored as str, numpy 0-d string array or bytes -> str."""
    if isinstance(value, np.ndarray):
        value = value.item() if value.ndim == 0 else str(value)
    if isinstance(value, bytes):
        value = value.decode()
    return "" if value is None else str(value)


def _entry(batch: Mapping[str, Any], key: str, b: int) -> Any:
    values = batch.get(key)
    if isinstance(values, (list, tuple)) and b < len(values):
        return values[b]
    return None


def pair_picture(pred: Mapping[str, Any], batch: Mapping[str, Any], b: int) -> np.ndarray:
    """The picture (BGR) of pair ``b`` of a batch with the matcher output ``pred``.

    Images come from the batch's ``image_path0/1`` (street pairs); without them the keypoints
    are drawn on a grey canvas of ``image_size0/1``. A match is correct when its squared
    epipolar error under the ground truth is below :data:`dg_plugin.metrics.EPIPOLAR_THRESHOLD`
    (the definition of the precision P), else, without poses, when it agrees with
    ``gt_matches0``.
    """
    slice0, slice1 = pair_slices(batch["ptr0"])[b], pair_slices(batch["ptr1"])[b]
    keypoints0 = batch["keypoints0"][slice0].detach().cpu()
    keypoints1 = batch["keypoints1"][slice1].detach().cpu()
    matches0 = pred["matches0"][slice0].detach().cpu().long()
    index0 = torch.nonzero(matches0 >= 0).flatten()
    index1 = matches0[index0]
    correct = None
    if all(k in batch for k in ("K0", "K1", "T_0to1")):
        errors = match_errors(keypoints0[index0], keypoints1[index1], batch["K0"][b].cpu(),
                              batch["K1"][b].cpu(), batch["T_0to1"][b].cpu())
        correct = (errors < EPIPOLAR_THRESHOLD).numpy()
    elif "gt_matches0" in batch:
        correct = (batch["gt_matches0"][slice0].cpu()[index0] == index1).numpy()
    kind = _text(_entry(batch, "pair_kind", b)) or "temporal"
    images, masks, flags = [], [], []
    for side, part in (("0", slice0), ("1", slice1)):
        path = _text(_entry(batch, f"image_path{side}", b))
        size = batch[f"image_size{side}"][b].tolist() if f"image_size{side}" in batch else (
            640, 480)
        images.append(read_gray_or_blank(path, size))
        masks.append(moving_mask(path, kind))
        moving = batch.get(f"moving_gt{side}", batch.get(f"moving{side}"))
        flags.append(None if moving is None else moving[part].detach().cpu().numpy())
    return draw_predictions(images[0], images[1], keypoints0.numpy(), keypoints1.numpy(),
                            torch.stack([index0, index1], 1).numpy(), correct, masks[0],
                            masks[1], flags[0], flags[1])


class MatchVisualizer(pl.Callback):
    """Draw the first ``num_val_pairs`` validation pairs every epoch and the first
    ``num_test_pairs`` test pairs (:func:`dg_plugin.viz.draw_predictions`).

    PNGs go to ``{output_dir}/val/epoch_{epoch:03d}_pair_{i:02d}.png`` and
    ``{output_dir}/test/pair_{i:02d}.png`` (loader order, so the same pairs every epoch), and
    to every active logger that takes images: a TensorBoard image or a wandb image under
    ``{stage}/matches/pair_{i:02d}``. The sanity check draws nothing.

    Args:
        output_dir: folder of the PNGs.
        num_val_pairs: validation pairs drawn per epoch (0: none).
        num_test_pairs: test pairs drawn (0: none).
    """

    def __init__(self, output_dir: str, num_val_pairs: int = 2, num_test_pairs: int = 4) -> None:
        super().__init__()
        if num_val_pairs < 0 or num_test_pairs < 0:
            raise ValueError(f"num_val_pairs and num_test_pairs must be >= 0, got "
                             f"{num_val_pairs} and {num_test_pairs}")
        self.output_dir = Path(output_dir)
        self.limits = {"val": int(num_val_pairs), "test": int(num_test_pairs)}
        self._seen = {"val": 0, "test": 0}
        self.written: list[Path] = []

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._seen["val"] = 0

    def on_test_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._seen["test"] = 0

    def on_validation_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule,
                                outputs: Any, batch: Any, batch_idx: int,
                                dataloader_idx: int = 0) -> None:
        if not trainer.sanity_checking:
            self._draw(trainer, "val", outputs, batch)

    def on_test_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule,
                          outputs: Any, batch: Any, batch_idx: int,
                          dataloader_idx: int = 0) -> None:
        self._draw(trainer, "test", outputs, batch)

    @rank_zero_only
    def _draw(self, trainer: pl.Trainer, stage: str, outputs: Any, batch: Any) -> None:
        if self._seen[stage] >= self.limits[stage]:
            return
        if not isinstance(outputs, Mapping) or "pred" not in outputs:
            raise TypeError(f"MatchVisualizer needs the {stage} step to return a dict with "
                            f"'pred', got {type(outputs).__name__}")
        pair_batch = outputs.get("batch", batch)
        num_pairs = pair_batch["ptr0"].numel() - 1
        for b in range(num_pairs):
            index = self._seen[stage]
            if index >= self.limits[stage]:
                break
            self._seen[stage] += 1
            picture = pair_picture(outputs["pred"], pair_batch, b)
            name = (f"epoch_{trainer.current_epoch:03d}_pair_{index:02d}.png" if stage == "val"
                    else f"pair_{index:02d}.png")
            self._save(self.output_dir / stage / name, picture)
            self._log(trainer, f"{stage}/matches/pair_{index:02d}", picture)

    def _save(self, path: Path, picture: np.ndarray) -> None:
        import cv2

        ok, encoded = cv2.imencode(".png", picture)
        if not ok:
            raise OSError(f"could not encode the match picture {path}")
        write_atomic(path, encoded.tobytes())
        self.written.append(path)

    @staticmethod
    def _log(trainer: pl.Trainer, key: str, picture: np.ndarray) -> None:
        from lightning.pytorch.loggers import TensorBoardLogger, WandbLogger

        rgb = np.ascontiguousarray(picture[..., ::-1])
        for logger in trainer.loggers:
            if isinstance(logger, TensorBoardLogger):
                logger.experiment.add_image(key, rgb, trainer.global_step, dataformats="HWC")
            elif isinstance(logger, WandbLogger):
                logger.log_image(key=key, images=[rgb], step=trainer.global_step)
