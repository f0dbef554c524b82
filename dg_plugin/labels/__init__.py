"""Pseudo ground truth for training DynamicGlue on image sequences, as in the paper.

Pipeline: choose pairs (:mod:`~dg_plugin.labels.pairs`: temporal pairs by co-visibility, stereo
pairs at one timestamp), get depth (:mod:`dg_plugin.depth`), project keypoints both ways and
keep mutual labels (:mod:`~dg_plugin.labels.projection`), find moving instances by the Chamfer
distance of their world point clouds (:mod:`~dg_plugin.labels.moving`), write one ``.npz`` per
pair, resumably and in parallel (:mod:`~dg_plugin.labels.pipeline`), and measure the labels
against exact geometry (:mod:`~dg_plugin.labels.quality`)::

    from functools import partial
    from dg_plugin.features import extract
    from dg_plugin import labels

    features = partial(extract, features="sift", max_keypoints=1024)
    pairs, stats = labels.temporal_pairs(seq, stride=13, min_covisible=10, features_fn=features)
    pairs += labels.stereo_pairs(seq)
    labels.make_pair_labels(seq, pairs, "data/labels/seq0", features, num_workers=4)
    pair = labels.load_pair("data/labels/seq0/temporal_000000_000013.npz")

``seq`` is anything with the attributes of :class:`~dg_plugin.labels.protocol.LabelSequence`.
"""

from dg_plugin.labels.moving import MovingConfig, chamfer_distance, detect_moving_instances
from dg_plugin.labels.pairs import Pair, stereo_pairs, temporal_pairs
from dg_plugin.labels.pipeline import NPZ_KEYS, LabelConfig, compute_pair_labels, load_pair, \
    load_pair_arrays, make_pair_labels, save_npz_atomic
from dg_plugin.labels.projection import project_labels
from dg_plugin.labels.protocol import LabelFrame, LabelSequence
from dg_plugin.labels.quality import evaluate_labels, label_quality, reference_labels

__all__ = [
    "LabelConfig", "LabelFrame", "LabelSequence", "MovingConfig", "NPZ_KEYS", "Pair",
    "chamfer_distance", "compute_pair_labels", "detect_moving_instances", "evaluate_labels",
    "label_quality", "load_pair", "load_pair_arrays", "make_pair_labels", "project_labels",
    "reference_labels", "save_npz_atomic", "stereo_pairs", "temporal_pairs",
]
