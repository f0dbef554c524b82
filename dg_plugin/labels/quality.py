"""How good are the pseudo-labels? Compare them with labels from exact geometry.

:func:`reference_labels` labels a pair the way the pipeline would if it knew everything: the
renderer's exact depth (``frame.depth``), camera poses, and per-instance object poses
(``frame.instance_poses``), so a keypoint on a car is carried with the car; a keypoint counts
as truly non-matchable when no keypoint of the other image lies within ``match_px`` of its true
projection (or it is out of view, occluded, or on an instance that truly moves in a ``Δt != 0``
pair). :func:`label_quality` pools the comparison into a JSON-able dict; :func:`evaluate_labels`
runs both for a list of depth sources (e.g. ground truth and SGBM).
"""

from __future__ import annotations

from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np

from dg_plugin.depth import sanitize_depth, warp_depth_left_to_right
from dg_plugin.labels.pairs import Pair
from dg_plugin.labels.pipeline import FeaturesFn, FrameCache, LabelConfig, compute_pair_labels, \
    stereo_transform
from dg_plugin.labels.projection import exclude_keypoints, project_labels, sample_map
from dg_plugin.labels.protocol import instance_moved, valid_pose

TRUTH_OCCLUSION_TOLERANCE = 0.05
"""Relative depth margin of the occlusion test on exact depth (pixel-centre vs sub-pixel z)."""


def _per_keypoint_transforms(instances: np.ndarray, T_static: np.ndarray,
                             pose_a: np.ndarray, pose_b: np.ndarray,
                             object_poses_a: Mapping[int, np.ndarray],
                             object_poses_b: Mapping[int, np.ndarray]) -> np.ndarray:
    """``(N, 4, 4)`` camera-a to camera-b transforms that carry each keypoint with its object."""
    transforms = np.repeat(T_static[None], len(instances), 0)
    for instance_id in np.unique(instances[instances > 0]).tolist():
        if instance_id in object_poses_a and instance_id in object_poses_b:
            motion = (np.asarray(object_poses_b[instance_id], np.float64)
                      @ np.linalg.inv(np.asarray(object_poses_a[instance_id], np.float64)))
            transforms[instances == instance_id] = np.linalg.inv(pose_b) @ motion @ pose_a
    return transforms


def reference_labels(seq: Any, pair: Pair, keypoints0: np.ndarray, keypoints1: np.ndarray,
                     config: LabelConfig = LabelConfig()) -> dict[str, Any] | None:
    """Labels from exact depth, camera poses and object poses (module docstring).

    Returns:
        ``gt_matches0/1``, ``moving_gt0/1`` (per keypoint), ``instance_ids`` and
        ``instance_moving_gt`` (instances in both frames' masks that moved more than
        :data:`~dg_plugin.labels.protocol.MIN_TRUE_MOTION` between the two frames), or None when
        a pose is missing.
    """
    K = np.asarray(seq.K, dtype=np.float64)
    size = tuple(int(v) for v in seq.image_size)
    frame0, frame1 = seq.frame(pair.index0), seq.frame(pair.index1)
    keypoints0 = np.asarray(keypoints0, np.float64).reshape(-1, 2)
    keypoints1 = np.asarray(keypoints1, np.float64).reshape(-1, 2)
    depth0 = sanitize_depth(frame0.depth)
    stereo = pair.kind == "stereo"
    truth = {} if stereo else (instance_moved(seq, frame0, frame1) or {})
    if stereo:
        depth1 = warp_depth_left_to_right(depth0, float(K[0, 0]), float(seq.baseline))
        T_0to1 = stereo_transform(seq.baseline)
        transforms0 = transforms1 = None
        instance0 = sample_map(frame0.instance, keypoints0, fill=0).astype(np.int64)
        instance1 = np.zeros(len(keypoints1), np.int64)
        ids = np.zeros(0, np.int64)  # Δt = 0: no instance can move, none is tested
    else:
        pose0, pose1 = valid_pose(frame0), valid_pose(frame1)
        if pose0 is None or pose1 is None:
            return None
        depth1 = sanitize_depth(frame1.depth)
        T_0to1 = np.linalg.inv(pose1) @ pose0
        instance0 = sample_map(frame0.instance, keypoints0, fill=0).astype(np.int64)
        instance1 = sample_map(frame1.instance, keypoints1, fill=0).astype(np.int64)
        object_poses0 = getattr(frame0, "instance_poses", None) or {}
        object_poses1 = getattr(frame1, "instance_poses", None) or {}
        transforms0 = _per_keypoint_transforms(instance0, T_0to1, pose0, pose1,
                                               object_poses0, object_poses1)
        transforms1 = _per_keypoint_transforms(instance1, np.linalg.inv(T_0to1), pose1, pose0,
                                               object_poses1, object_poses0)
        # Only instances seen in both frames: the Chamfer test can judge no others.
        ids = np.intersect1d(np.unique(frame0.instance[frame0.instance > 0]),
                             np.unique(frame1.instance[frame1.instance > 0])).astype(np.int64)
    gt0, gt1 = project_labels(keypoints0, keypoints1, depth0, depth1, K, K, T_0to1, size, size,
                              config.match_px, config.match_px, "nearest",
                              TRUTH_OCCLUSION_TOLERANCE, transforms0, transforms1)
    truly_moving = [k for k, moved in truth.items() if moved]
    moving_gt0, moving_gt1 = np.isin(instance0, truly_moving), np.isin(instance1, truly_moving)
    gt0, gt1 = exclude_keypoints(gt0, gt1, moving_gt0, moving_gt1, -1)
    return {"gt_matches0": gt0, "gt_matches1": gt1, "moving_gt0": moving_gt0,
            "moving_gt1": moving_gt1, "instance_ids": ids,
            "instance_moving_gt": np.isin(ids, truly_moving)}


def _ratio(numerator: int, denominator: int) -> float | None:
    return float(numerator) / denominator if denominator else None


def label_quality(labels: Sequence[Mapping[str, Any]], truths: Sequence[Mapping[str, Any]]
                  ) -> dict[str, Any]:
    """Pooled comparison of pipeline labels with reference labels, pair by pair.

    Args:
        labels: per pair, ``gt_matches0/1``, ``moving0/1`` and optionally ``instance_ids`` /
            ``instance_moving`` (as written by the pipeline).
        truths: per pair, ``gt_matches0/1``, ``moving_gt0/1`` and optionally ``instance_ids`` /
            ``instance_moving_gt`` (e.g. from :func:`reference_labels`).

    Returns:
        ``match_precision`` (label matches that are true matches), ``match_recall`` (true matches
        found), ``nonmatchable_precision`` (-1 labels that are truly non-matchable, both images),
        ``nonmatchable_recall``, ``unlabelled_share``, keypoint-level ``moving_precision`` /
        ``moving_recall``, instance-level ``moving_instance_precision`` / ``_recall`` over the
        instances the Chamfer test decided (in both masks, enough depth, within range),
        ``moving_instance_recall_all`` over every instance in both masks (undecided ones count
        as missed), ``instance_decided_share`` (None where the denominator is 0) and the raw
        counts.
    """
    if len(labels) != len(truths):
        raise ValueError(f"{len(labels)} label pairs but {len(truths)} truth pairs")
    counts = dict.fromkeys(("label_matches", "true_matches", "correct_matches",
                            "label_nonmatchable", "true_nonmatchable", "correct_nonmatchable",
                            "keypoints", "unlabelled", "moving_predicted", "moving_true",
                            "moving_correct", "instances_predicted", "instances_true",
                            "instances_correct", "instances", "instances_decided",
                            "instances_true_decided"), 0)
    for label, truth in zip(labels, truths):
        l0, t0 = np.asarray(label["gt_matches0"]), np.asarray(truth["gt_matches0"])
        counts["label_matches"] += int((l0 >= 0).sum())
        counts["true_matches"] += int((t0 >= 0).sum())
        counts["correct_matches"] += int(((l0 >= 0) & (l0 == t0)).sum())
        for side in "01":
            lab = np.asarray(label[f"gt_matches{side}"])
            tru = np.asarray(truth[f"gt_matches{side}"])
            counts["label_nonmatchable"] += int((lab == -1).sum())
            counts["true_nonmatchable"] += int((tru == -1).sum())
            counts["correct_nonmatchable"] += int(((lab == -1) & (tru == -1)).sum())
            counts["keypoints"] += len(lab)
            counts["unlabelled"] += int((lab == -2).sum())
            pred = np.asarray(label[f"moving{side}"], bool)
            true = np.asarray(truth[f"moving_gt{side}"], bool)
            counts["moving_predicted"] += int(pred.sum())
            counts["moving_true"] += int(true.sum())
            counts["moving_correct"] += int((pred & true).sum())
        if "instance_moving_gt" in truth:
            truth_ids = np.asarray(truth["instance_ids"])
            true_ids = set(truth_ids[np.asarray(truth["instance_moving_gt"], bool)].tolist())
            label_ids = np.asarray(label.get("instance_ids", []))
            pred_ids = set(label_ids[np.asarray(label.get("instance_moving", []), bool)].tolist())
            chamfer = np.asarray(label.get("instance_chamfer", np.full(len(label_ids), 0.0)))
            decided = set(label_ids[np.isfinite(chamfer)].tolist()) & set(truth_ids.tolist())
            counts["instances_predicted"] += len(pred_ids)
            counts["instances_true"] += len(true_ids)
            counts["instances_correct"] += len(pred_ids & true_ids)
            counts["instances"] += len(truth_ids)
            counts["instances_decided"] += len(decided)
            counts["instances_true_decided"] += len(true_ids & decided)
    c = counts
    return {
        "num_pairs": len(labels),
        "match_precision": _ratio(c["correct_matches"], c["label_matches"]),
        "match_recall": _ratio(c["correct_matches"], c["true_matches"]),
        "nonmatchable_precision": _ratio(c["correct_nonmatchable"], c["label_nonmatchable"]),
        "nonmatchable_recall": _ratio(c["correct_nonmatchable"], c["true_nonmatchable"]),
        "unlabelled_share": _ratio(c["unlabelled"], c["keypoints"]),
        "moving_precision": _ratio(c["moving_correct"], c["moving_predicted"]),
        "moving_recall": _ratio(c["moving_correct"], c["moving_true"]),
        "moving_instance_precision": _ratio(c["instances_correct"], c["instances_predicted"]),
        "moving_instance_recall": _ratio(c["instances_correct"], c["instances_true_decided"]),
        "moving_instance_recall_all": _ratio(c["instances_correct"], c["instances_true"]),
        "instance_decided_share": _ratio(c["instances_decided"], c["instances"]),
        "counts": counts,
    }


def evaluate_labels(seq: Any, pairs: Iterable[Pair], features_fn: FeaturesFn,
                    depth_sources: Mapping[str, Callable[..., np.ndarray]],
                    config: LabelConfig = LabelConfig()) -> dict[str, dict[str, Any]]:
    """:func:`label_quality` of the pipeline's labels with each depth source, in memory.

    Args:
        seq: a sequence with ground truth (``depth``, ``instance``, ``instance_poses``,
            ``seq.instances``).
        pairs: the pairs; those with a missing pose are left out (``num_pairs`` says how many
            were used).
        features_fn: as in :func:`~dg_plugin.labels.pipeline.compute_pair_labels`.
        depth_sources: name -> depth source, e.g. ``{"gt": GroundTruthDepth(), "sgbm":
            SGBMDepth()}``.

    Returns:
        ``{name: label_quality dict}``, JSON-able (``json.dump`` it as the report).
    """
    pairs = list(pairs)
    report = {}
    for name, source in depth_sources.items():
        cache = FrameCache(seq, features_fn, source)
        labels, truths = [], []
        for pair in pairs:
            label = compute_pair_labels(seq, pair, features_fn, source, config, cache)
            if label is None:
                continue
            truth = reference_labels(seq, pair, label["keypoints0"], label["keypoints1"], config)
            if truth is None:
                continue
            labels.append(label)
            truths.append(truth)
        report[name] = label_quality(labels, truths)
    return report
