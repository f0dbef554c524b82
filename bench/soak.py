"""Soak test (not in CI): train a small DynamicGlue on ``points`` and watch memory.

    python bench/soak.py                     # 2000 steps, a row every 200
    python bench/soak.py --steps 100 --every 20

Prints a table of step, current RSS, peak RSS (``resource.getrusage``) and the last loss; a
steadily growing RSS after the first epochs points at a leak (e.g. tensors kept across steps).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import lightning as L
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datamodules.points import PointsDataModule  # noqa: E402
from dg_plugin.lit_module import MatcherModule  # noqa: E402


def current_rss_mib() -> float:
    """Resident set size now, from /proc (Linux), in MiB; NaN elsewhere."""
    try:
        with open("/proc/self/statm") as file:
            return int(file.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return float("nan")


def peak_rss_mib() -> float:
    """Peak resident set size of this process in MiB (ru_maxrss is KiB on Linux)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**20 if sys.platform == "darwin" else peak / 2**10


class MemoryReport(L.Callback):
    """Print one table row every ``every`` optimizer steps."""

    def __init__(self, every: int) -> None:
        self.every = every
        self.start = time.perf_counter()
        self.rows: list[tuple[int, float, float, float]] = []

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        print(f"{'step':>6} {'rss MiB':>9} {'peak MiB':>9} {'loss':>8} {'s':>7}", flush=True)
        self._row(trainer, float("nan"))

    def on_train_batch_end(self, trainer: L.Trainer, pl_module: L.LightningModule,
                           outputs, batch, batch_idx: int) -> None:
        if trainer.global_step % self.every == 0:
            loss = outputs["loss"].item() if isinstance(outputs, dict) else float("nan")
            self._row(trainer, loss)

    def _row(self, trainer: L.Trainer, loss: float) -> None:
        row = (trainer.global_step, current_rss_mib(), peak_rss_mib(), loss)
        self.rows.append(row)
        print(f"{row[0]:>6} {row[1]:>9.1f} {row[2]:>9.1f} {row[3]:>8.3f} "
              f"{time.perf_counter() - self.start:>7.1f}", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="optimizer steps")
    parser.add_argument("--every", type=int, default=200, help="steps between table rows")
    parser.add_argument("--num-train", type=int, default=200, help="training pairs (epochs repeat)")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--num-points", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    L.seed_everything(args.seed, workers=True)
    datamodule = PointsDataModule(num_train=args.num_train, num_val=0, num_test=0,
                                  batch_size=args.batch_size, num_points=args.num_points,
                                  seed=args.seed)
    module = MatcherModule("dynamicglue", {"descriptor_dim": 32, "n_layers": 2, "num_heads": 2,
                                           "input_dim": 256},
                           optimizer=lambda p: torch.optim.Adam(p, lr=1e-3))
    report = MemoryReport(args.every)
    trainer = L.Trainer(max_steps=args.steps, accelerator="cpu", devices=1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, limit_val_batches=0, callbacks=[report])
    trainer.fit(module, datamodule=datamodule)
    first, last = report.rows[1] if len(report.rows) > 1 else report.rows[0], report.rows[-1]
    print(f"RSS growth from step {first[0]} to {last[0]}: {last[1] - first[1]:+.1f} MiB; "
          f"peak {last[2]:.1f} MiB; skipped batches {module.skipped_batches}")


if __name__ == "__main__":
    main()
