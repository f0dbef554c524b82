"""Save a checkpoint when the job is pre-empted (SIGTERM), so ``ckpt_path=last`` can resume it."""

from __future__ import annotations

import os
import lightning.pytorch as pl
from lightning.pytorch.trainer.states import TrainerFn
from lightning.pytorch.utilities import rank_zero_info
from lightning.pytorch.utilities.exceptions import SIGTERMException


class PreemptionCheckpoint(pl.Callback):
    """On SIGTERM, write ``{dirpath}/{filename}`` atomically before the process exits.

    Lightning's signal connector turns SIGTERM into a ``SIGTERMException`` once the running
    training batch has finished (broadcast to every rank under DDP); this callback's
    ``on_exception`` then saves a full checkpoint (weights, optimizer, loop state) with
    ``trainer.save_checkpoint``, to a temporary file that replaces the target, so a second
    signal during the write never leaves a truncated ``last.ckpt``. Resume with
    ``ckpt_path=last``: the run continues from the last finished batch (the interrupted epoch
    is restarted from that batch count, see Lightning's notes on mid-epoch resuming).

    Args:
        dirpath: folder of the checkpoint, usually ``${paths.output_dir}/checkpoints``.
        filename: its file name; ``last.ckpt`` is what ``ckpt_path=last`` finds.
    """

    def __init__(self, dirpath: str, filename: str = "last.ckpt") -> None:
        super().__init__()
        self.dirpath = str(dirpath)
        self.filename = filename

    @property
    def path(self) -> str:
        return os.path.join(self.dirpath, self.filename)

    def on_exception(self, trainer: pl.Trainer, pl_module: pl.LightningModule,
                     exception: BaseException) -> None:
        if not isinstance(exception, SIGTERMException) or trainer.state.fn != TrainerFn.FITTING:
            return
        temporary = os.path.join(self.dirpath, f".{self.filename}.preempted.tmp")
        if trainer.is_global_zero:
            os.makedirs(self.dirpath, exist_ok=True)
        # Collective under DDP: every rank reaches here, rank 0 writes.
        trainer.save_checkpoint(temporary)
        if trainer.is_global_zero:
            os.replace(temporary, self.path)
            rank_zero_info(f"Pre-empted (SIGTERM): saved {self.path}")
