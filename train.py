"""Train and test a zoo matcher: ``python train.py model=dynamicglue data=points``.

The code is :func:`dg_plugin.runs.train`; installed, the same command is ``dg-train``.
Multirun comparisons: ``python train.py -m model=mnn,dynamicglue``.
"""

from dg_plugin.cli import train_main

if __name__ == "__main__":
    train_main()
