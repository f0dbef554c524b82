"""Hydra callback: after a multirun, the comparison table and plots of its jobs.

Registered in ``conf/hydra/default.yaml`` under ``hydra.callbacks``, so both
``python train.py -m ...`` and ``python eval.py -m ...`` write ``comparison.md``,
``comparison.csv``, ``moving_bars.png`` and the error curves (``pose_error_curves.png`` for jobs
with poses, ``homography_error_curves.png`` for jobs on homography data) into
``hydra.sweep.dir`` (see :mod:`dg_plugin.comparison`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig

from dg_plugin.comparison import write_comparison

log = logging.getLogger(__name__)


class ComparisonTable(Callback):
    """Write the comparison of every finished job of the sweep at ``on_multirun_end``.

    Args:
        title: heading of ``comparison.md``; None for none.
    """

    def __init__(self, title: str | None = None) -> None:
        self.title = title

    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(str(config.hydra.sweep.dir))
        outputs = write_comparison(sweep_dir, title=self.title)
        if not outputs:
            log.warning("No job of the sweep in %s wrote metrics.json; no comparison written",
                        sweep_dir)
            return
        log.info("Comparison of the sweep: %s", ", ".join(str(p) for p in outputs.values()))
        print(outputs["md"].read_text())
