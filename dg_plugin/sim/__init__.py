"""A procedural street-scene renderer: stereo grey images with exact depth, instances and poses.

    from dg_plugin.sim import StreetConfig, render_sequence, save_sequence, load_sequence
    seq = render_sequence(StreetConfig(seed=0, num_frames=20, fps=10.0))
    frame = seq.frame(0)   # images, depth, instance / semantic maps, camera and object poses

Scenes (:mod:`dg_plugin.sim.scene`): a road with lanes, parking strips and sidewalks, facades at
varied setbacks and heights, poles, boxes and trees; parked and moving cars drawn from the same
distribution (moving ones drive both ways, cross at intersections, some brake to a stop);
standing and walking pedestrians. The ego car drives at 5-15 m/s with gentle sway, pitch and
roll jitter, carrying a rectified stereo rig. Rendering (:mod:`dg_plugin.sim.render`) is
analytic ray casting against boxes and the ground plane, textured with scikit-image photos.
"""

from dg_plugin.sim.scene import CLASSES, StreetConfig
from dg_plugin.sim.sequence import (Frame, InstanceInfo, StreetSequence, load_sequence,
                                    render_sequence, save_sequence)

__all__ = ["CLASSES", "StreetConfig", "StreetSequence", "Frame", "InstanceInfo",
           "render_sequence", "save_sequence", "load_sequence"]
