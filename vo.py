"""Stereo visual odometry with a zoo matcher: ``python vo.py model=mnn data=street``.

The code is :mod:`dg_plugin.vo.run` (outputs and options there and in docs/vo.md); installed,
the same command is ``dg-vo``. Comparison of several matchers:
``python vo.py -m model=mnn,lightglue,dynamicglue ckpts.lightglue=... ckpts.dynamicglue=...``.
"""

from dg_plugin.cli import vo_main

if __name__ == "__main__":
    vo_main()
