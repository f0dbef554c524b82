"""Evaluate a zoo matcher on the test split: ``python eval.py model=<name> data=<name> [ckpt_path=...]``.

The code is :func:`dg_plugin.runs.evaluate`; installed, the same command is ``dg-eval``. A
learned matcher needs its weights: ``ckpt_path`` (a ``.ckpt``, a training run folder or a
training multirun folder) or ``ckpts.<model>``; a baseline (``mnn``) needs none. The run folder
gets ``metrics.json``, ``test_pairs.csv`` and match pictures; a multirun
(``python eval.py -m model=mnn,lightglue,dynamicglue ckpt_path=<train multirun>``) also gets
``comparison.md`` / ``.csv`` and plots in its sweep folder (``callbacks/comparison.py``).
"""

from dg_plugin.cli import eval_main

if __name__ == "__main__":
    eval_main()
