"""Stereo visual odometry driven by any zoo matcher, and its trajectory metrics.

- :mod:`dg_plugin.vo.odometry`: :class:`StereoVO` (keyframe-to-frame PnP, tracking-loss handling);
- :mod:`dg_plugin.vo.align`: Umeyama SE(3) / Sim(3) and position + yaw (4-DoF) alignment;
- :mod:`dg_plugin.vo.metrics`: ATE, RPE, the dynamic grade of a sequence, TUM output;
- :mod:`dg_plugin.vo.plots`: top-view trajectories and RPE curves (OpenCV).

``vo.py`` at the repository root runs it from Hydra configs (docs/vo.md).
"""

from dg_plugin.vo.align import align_position_yaw, apply_to_poses, umeyama
from dg_plugin.vo.metrics import (align_trajectory, ate, dynamic_label, mean_rpe,
                                  moving_pixel_share, rpe, write_trajectory)
from dg_plugin.vo.odometry import StereoVO, VOConfig, VOResult

__all__ = ["StereoVO", "VOConfig", "VOResult", "umeyama", "align_position_yaw", "apply_to_poses",
           "align_trajectory", "ate", "rpe", "mean_rpe", "moving_pixel_share", "dynamic_label",
           "write_trajectory"]
