"""Pseudo-labels for one pair, the resumable parallel writer, and the loader.

Per pair (:func:`compute_pair_labels`):

1. keypoints, descriptors and scores of both images from ``features_fn``;
2. depth of both images from the depth source. Image 1 of a *stereo* pair is the right image,
   which has no depth of its own: its depth is the left depth forward-warped along the rows by
   the disparity ``f b / z`` (:func:`dg_plugin.depth.warp_depth_left_to_right`), so B->A works
   like any other direction; right pixels the left camera does not see stay NaN and their
   keypoints unlabelled;
3. mutual projection labels (:func:`dg_plugin.labels.projection.project_labels`);
4. temporal pairs with ``t1 != t0`` only: the Chamfer test of every instance
   (:mod:`dg_plugin.labels.moving`). Keypoints on moving instances become non-matchable (-1)
   and leave their partners unlabelled; keypoints on an instance absent from the other frame's
   mask cannot be seen there (-1); on an undecided instance (too few depth points) they are
   unlabelled (-2). With ``MovingConfig.epipolar_px`` set, the undecided instances get the
   epipolar test of their own keypoints (:func:`dg_plugin.labels.moving.
   epipolar_moving_instances`); those it finds moving are non-matchable (-1) like the others.
   Stereo pairs (``Δt = 0``) keep everything matchable.

A temporal pair with a frame without a valid pose is skipped and counted.

Files: ``<out_dir>/<pair.name>.npz`` (see :data:`NPZ_KEYS`), written to a temporary file in the
same folder and renamed with ``os.replace``, so a file that exists is complete; a rerun skips
them. One run per folder at a time: a run deletes leftover temporaries (``.*.tmp``) first.
"""

from __future__ import annotations

import json
import multiprocessing
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from dg_plugin.depth import SGBMDepth, warp_depth_left_to_right
from dg_plugin.io import TEMP_SUFFIX, atomic_open
from dg_plugin.labels.moving import MovingConfig, detect_moving_instances, \
    epipolar_moving_instances, mask_moving_instances
from dg_plugin.labels.pairs import Pair
from dg_plugin.labels.projection import INTERPOLATIONS, exclude_keypoints, project_labels, \
    sample_map
from dg_plugin.labels.protocol import instance_is_moving, instance_moved, valid_pose

FeaturesFn = Callable[[np.ndarray], Mapping[str, Any]]

NPZ_KEYS = (
    "keypoints0", "keypoints1",  # (N, 2) float32 pixels (x, y)
    "descriptors0", "descriptors1",  # (N, D) float32
    "scores0", "scores1",  # (N,) float32 detector scores
    "gt_matches0", "gt_matches1",  # (N,) int64: partner, -1 non-matchable, -2 unlabelled
    "moving0", "moving1",  # (N,) bool: on an instance the Chamfer test found moving
    "moving_gt0", "moving_gt1",  # (N,) bool: renderer truth, moved > MIN_TRUE_MOTION in the pair
    "has_moving_gt",  # () bool: the moving_gt arrays come from truth (else all False)
    "instance0", "instance1",  # (N,) int32 instance id under the keypoint, 0 static, -1 unknown
    "K0", "K1",  # (3, 3) float64
    "T_0to1",  # (4, 4) float64, X_cam1 = T_0to1 X_cam0
    "t0", "t1",  # () float64 seconds
    "image_size0", "image_size1",  # (2,) int64 (W, H)
    "image_path0", "image_path1", "image_id0", "image_id1",  # () str
    "index0", "index1", "pair_kind", "depth_source",  # frame indices, "temporal"/"stereo"
    "instance_ids", "instance_chamfer", "instance_moving", "instance_undecided",  # (I,)
    "instance_epipolar",  # (I,) float64 median epipolar residual, px (NaN: not tested)
    "instance_mask",  # (I,) float64 mask-test residual, px (NaN: not tested)
    "label_config",  # () str, JSON of the LabelConfig
)


@dataclass(frozen=True)
class LabelConfig:
    """Attributes:
        match_px: a projection within this many pixels of a keypoint makes a candidate match.
        unmatchable_px: no keypoint within this many pixels makes the keypoint non-matchable.
        interpolation: depth lookup at a keypoint, ``"nearest"`` or ``"bilinear"``
            (see :mod:`dg_plugin.labels.projection`).
        occlusion_tolerance: a projected point farther than the other image's depth by this
            share is occluded (non-matchable).
        moving: the Chamfer test.
    """

    match_px: float = 3.0
    unmatchable_px: float = 50.0
    interpolation: str = "nearest"
    occlusion_tolerance: float = 0.1
    moving: MovingConfig = field(default_factory=MovingConfig)

    def __post_init__(self) -> None:
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"unknown interpolation {self.interpolation!r}; valid: "
                             f"{', '.join(INTERPOLATIONS)}")
        if not 0 < self.match_px <= self.unmatchable_px:
            raise ValueError(f"need 0 < match_px ({self.match_px}) <= unmatchable_px "
                             f"({self.unmatchable_px})")


def stereo_transform(baseline: float) -> np.ndarray:
    """``(4, 4)`` left-camera to right-camera transform of a rig with the right camera at +x."""
    T = np.eye(4)
    T[0, 3] = -float(baseline)
    return T


def _numpy(value: Any, dtype: Any) -> np.ndarray:
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(np.asarray(value), dtype=dtype)


def _features(features_fn: FeaturesFn, image: np.ndarray) -> dict[str, np.ndarray]:
    out = features_fn(image)
    keypoints = _numpy(out["keypoints"], np.float32).reshape(-1, 2)
    descriptors = _numpy(out["descriptors"], np.float32).reshape(len(keypoints), -1)
    scores = out.get("keypoint_scores", out.get("scores"))
    scores = (np.ones(len(keypoints), np.float32) if scores is None
              else _numpy(scores, np.float32).reshape(-1))
    return {"keypoints": keypoints, "descriptors": descriptors, "scores": scores}


class FrameCache:
    """Frames, features and depth of the last few frames a worker touched (pairs share frames).

    Args:
        seq: the sequence; ``features_fn`` and ``depth_source`` as in :func:`compute_pair_labels`.
        size: frames kept.
    """

    def __init__(self, seq: Any, features_fn: FeaturesFn, depth_source: Callable[..., np.ndarray],
                 size: int = 4) -> None:
        self.seq, self.features_fn, self.size = seq, features_fn, size
        self.depth_source = depth_source
        self._entries: dict[int, dict[str, Any]] = {}

    def _entry(self, index: int) -> dict[str, Any]:
        if index not in self._entries:
            if len(self._entries) >= self.size:
                self._entries.pop(next(iter(self._entries)))
            self._entries[index] = {"frame": self.seq.frame(index)}
        return self._entries[index]

    def frame(self, index: int) -> Any:
        return self._entry(index)["frame"]

    def features(self, index: int, side: str) -> dict[str, np.ndarray]:
        entry = self._entry(index)
        if side not in entry:
            image = getattr(entry["frame"], f"image_{side}", None)
            if image is None:
                raise ValueError(f"frame {index} has no image_{side}")
            entry[side] = _features(self.features_fn, image)
        return entry[side]

    def depth(self, index: int) -> np.ndarray:
        entry = self._entry(index)
        if "depth" not in entry:
            entry["depth"] = self.depth_source(entry["frame"], np.asarray(self.seq.K, np.float64),
                                               float(self.seq.baseline))
        return entry["depth"]


def _instance_at(instance: np.ndarray | None, keypoints: np.ndarray) -> np.ndarray:
    if instance is None:
        return np.zeros(len(keypoints), np.int32)
    return sample_map(np.asarray(instance), keypoints, "nearest", fill=0).astype(np.int32)


def compute_pair_labels(seq: Any, pair: Pair, features_fn: FeaturesFn,
                        depth_source: Callable[..., np.ndarray] | None = None,
                        config: LabelConfig = LabelConfig(),
                        cache: FrameCache | None = None) -> dict[str, np.ndarray] | None:
    """All arrays of one pair's label file (:data:`NPZ_KEYS`), or None when a temporal pair has
    a frame without a valid pose.

    Args:
        seq: a :class:`~dg_plugin.labels.protocol.LabelSequence`.
        pair: which images.
        features_fn: ``(H, W)`` uint8 image -> dict with ``keypoints (N, 2)``, ``descriptors
            (N, D)`` and optionally ``keypoint_scores (N,)`` (numpy or torch), e.g.
            ``functools.partial(dg_plugin.features.extract, features="sift")``.
        depth_source: ``source(frame, K, baseline) -> (H, W)`` metres, NaN = none; default
            :class:`~dg_plugin.depth.SGBMDepth`.
        config: label parameters.
        cache: reuse frames, features and depth across pairs.
    """
    depth_source = SGBMDepth() if depth_source is None else depth_source
    cache = FrameCache(seq, features_fn, depth_source) if cache is None else cache
    K = np.asarray(seq.K, dtype=np.float64)
    baseline = float(seq.baseline)
    width, height = (int(v) for v in seq.image_size)
    frame0, frame1 = cache.frame(pair.index0), cache.frame(pair.index1)
    stereo = pair.kind == "stereo"
    side1 = "right" if stereo else "left"
    feats0, feats1 = cache.features(pair.index0, "left"), cache.features(pair.index1, side1)
    kp0, kp1 = feats0["keypoints"], feats1["keypoints"]
    depth0 = cache.depth(pair.index0)
    if stereo:
        depth1 = warp_depth_left_to_right(depth0, float(K[0, 0]), baseline)
        T_0to1 = stereo_transform(baseline)
    else:
        pose0, pose1 = valid_pose(frame0), valid_pose(frame1)
        if pose0 is None or pose1 is None:
            return None
        depth1 = cache.depth(pair.index1)
        T_0to1 = np.linalg.inv(pose1) @ pose0
    gt0, gt1 = project_labels(kp0, kp1, depth0, depth1, K, K, T_0to1, (width, height),
                              (width, height), config.match_px, config.unmatchable_px,
                              config.interpolation, config.occlusion_tolerance)

    t0, t1 = float(frame0.timestamp), float(frame1.timestamp)
    instance_map0 = getattr(frame0, "instance", None)
    instance_map1 = None if stereo else getattr(frame1, "instance", None)
    instance0 = _instance_at(instance_map0, kp0)
    instance1 = (np.full(len(kp1), -1, np.int32) if stereo
                 else _instance_at(instance_map1, kp1))
    moving0, moving1 = np.zeros(len(kp0), bool), np.zeros(len(kp1), bool)
    ids = np.zeros(0, np.int64)
    chamfer, instance_moving, undecided = np.zeros(0), np.zeros(0, bool), np.zeros(0, bool)
    epipolar, mask = np.zeros(0), np.zeros(0)
    if not stereo and t1 != t0 and instance_map0 is not None and instance_map1 is not None:
        result = detect_moving_instances(np.asarray(instance_map0), depth0, pose0,
                                         np.asarray(instance_map1), depth1, pose1, K,
                                         config.moving)
        ids, chamfer = result.instance_ids, result.chamfer
        instance_moving, undecided = result.moving.copy(), result.undecided.copy()
        epipolar = np.full(len(ids), np.nan)
        if config.moving.epipolar_px is not None and undecided.any():
            tested = np.flatnonzero(undecided)
            epipolar[tested], found = epipolar_moving_instances(
                ids[tested], kp0, feats0["descriptors"], instance0, kp1, feats1["descriptors"],
                instance1, depth0, K, T_0to1, baseline, config.moving)
            instance_moving[tested[found]] = True
            undecided[tested[found]] = False
        mask = np.full(len(ids), np.nan)
        if config.moving.mask_px is not None and undecided.any():
            tested = np.flatnonzero(undecided)
            mask[tested], found = mask_moving_instances(
                ids[tested], np.asarray(instance_map0), depth0, np.asarray(instance_map1),
                depth1, K, T_0to1, baseline, config.moving)
            instance_moving[tested[found]] = True
            undecided[tested[found]] = False
        moving0, moving1 = np.isin(instance0, ids[instance_moving]), np.isin(
            instance1, ids[instance_moving])
        gt0, gt1 = exclude_keypoints(gt0, gt1, moving0, moving1, -1)
        gt0, gt1 = exclude_keypoints(gt0, gt1, np.isin(instance0, ids[result.only_in0]),
                                     np.isin(instance1, ids[result.only_in1]), -1)
        gt0, gt1 = exclude_keypoints(gt0, gt1, np.isin(instance0, ids[undecided]),
                                     np.isin(instance1, ids[undecided]), -2)

    truth = None if stereo else instance_moved(seq, frame0, frame1)
    has_moving_gt = instance_map0 is not None and (
        (stereo and instance_is_moving(seq) is not None) or
        (truth is not None and instance_map1 is not None))
    moving_gt0, moving_gt1 = np.zeros(len(kp0), bool), np.zeros(len(kp1), bool)
    if has_moving_gt and not stereo and t1 != t0:
        truly_moving = [k for k, moved in truth.items() if moved]
        moving_gt0, moving_gt1 = np.isin(instance0, truly_moving), np.isin(instance1,
                                                                           truly_moving)

    name = str(getattr(seq, "name", ""))
    return {
        "keypoints0": kp0, "keypoints1": kp1,
        "descriptors0": feats0["descriptors"], "descriptors1": feats1["descriptors"],
        "scores0": feats0["scores"], "scores1": feats1["scores"],
        "gt_matches0": gt0, "gt_matches1": gt1,
        "moving0": moving0, "moving1": moving1,
        "moving_gt0": moving_gt0, "moving_gt1": moving_gt1,
        "has_moving_gt": np.array(bool(has_moving_gt)),
        "instance0": instance0, "instance1": instance1,
        "K0": K, "K1": K.copy(), "T_0to1": T_0to1,
        "t0": np.array(t0), "t1": np.array(t1),
        "image_size0": np.array([width, height], np.int64),
        "image_size1": np.array([width, height], np.int64),
        "image_path0": np.array(str(getattr(frame0, "image_left_path", "") or "")),
        "image_path1": np.array(str(getattr(frame1, f"image_{side1}_path", "") or "")),
        "image_id0": np.array(f"{name}:{pair.index0:06d}:left"),
        "image_id1": np.array(f"{name}:{pair.index1:06d}:{side1}"),
        "index0": np.array(pair.index0, np.int64), "index1": np.array(pair.index1, np.int64),
        "pair_kind": np.array(pair.kind),
        "depth_source": np.array(str(getattr(depth_source, "name", type(depth_source).__name__))),
        "instance_ids": ids, "instance_chamfer": chamfer,
        "instance_moving": instance_moving, "instance_undecided": undecided,
        "instance_epipolar": epipolar, "instance_mask": mask,
        "label_config": np.array(json.dumps(asdict(config), sort_keys=True)),
    }


# Writing --------------------------------------------------------------------------------------

def save_npz_atomic(path: str | Path, arrays: Mapping[str, np.ndarray]) -> None:
    """``np.savez`` into a temporary file next to ``path``, fsync, then ``os.replace``."""
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **arrays)


class _Worker:
    """Labels and writes pairs; one per process."""

    def __init__(self, seq: Any, features_fn: FeaturesFn, depth_source: Any, config: LabelConfig,
                 out_dir: str) -> None:
        self.seq, self.features_fn, self.config = seq, features_fn, config
        self.depth_source, self.out_dir = depth_source, Path(out_dir)
        self.cache = FrameCache(seq, features_fn, depth_source)

    def __call__(self, pair: Pair) -> str:
        arrays = compute_pair_labels(self.seq, pair, self.features_fn, self.depth_source,
                                     self.config, self.cache)
        if arrays is None:
            return "skipped_no_pose"
        save_npz_atomic(self.out_dir / f"{pair.name}.npz", arrays)
        return "written"


_WORKER: _Worker | None = None


def _init_worker(*args: Any) -> None:
    global _WORKER
    _WORKER = _Worker(*args)


def _run_worker(pair: Pair) -> str:
    assert _WORKER is not None, "label worker used before _init_worker"
    return _WORKER(pair)


def make_pair_labels(seq: Any, pairs: Iterable[Pair], out_dir: str | Path,
                     features_fn: FeaturesFn, num_workers: int = 0,
                     depth_source: Callable[..., np.ndarray] | None = None,
                     config: LabelConfig = LabelConfig(), progress: bool = True
                     ) -> dict[str, int]:
    """Write one label file per pair into ``out_dir``; resumable (module docstring).

    Args:
        seq, features_fn, depth_source, config: as in :func:`compute_pair_labels`. With
            ``num_workers > 0`` they are pickled into ``spawn``-ed processes, so they must be
            picklable (module-level functions, ``functools.partial``, dataclasses); frames are
            read through ``seq.frame`` in the workers.
        pairs: the pairs; repeats are labelled once.
        out_dir: the folder (created).
        num_workers: processes; 0 labels in this process.
        progress: show a tqdm bar (pairs done, pairs/s, ETA).

    Returns:
        Counts: ``pairs`` (distinct), ``existing`` (skipped, already written), ``written``,
        ``skipped_no_pose``.
    """
    from tqdm.auto import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob(f".*{TEMP_SUFFIX}"):
        stale.unlink()
    unique = list(dict.fromkeys(pairs))
    todo = [p for p in unique if not (out / f"{p.name}.npz").exists()]
    summary = {"pairs": len(unique), "existing": len(unique) - len(todo), "written": 0,
               "skipped_no_pose": 0}
    depth_source = SGBMDepth() if depth_source is None else depth_source
    args = (seq, features_fn, depth_source, config, str(out))
    with tqdm(total=len(unique), initial=summary["existing"], unit="pair", desc="labels",
              disable=not progress, dynamic_ncols=True) as bar:
        def done(status: str) -> None:
            summary[status] += 1
            bar.update(1)
            bar.set_postfix(written=summary["written"], no_pose=summary["skipped_no_pose"],
                            refresh=False)

        if num_workers <= 0 or not todo:
            worker = _Worker(*args)
            for pair in todo:
                done(worker(pair))
        else:
            context = multiprocessing.get_context("spawn")
            with context.Pool(min(num_workers, len(todo)), initializer=_init_worker,
                              initargs=args) as pool:
                for status in pool.imap_unordered(_run_worker, todo):
                    done(status)
    return summary


# Reading --------------------------------------------------------------------------------------

def load_pair_arrays(path: str | Path) -> dict[str, Any]:
    """Every array of a label file as numpy (0-d strings as ``str``), both moving flags included."""
    with np.load(path, allow_pickle=False) as data:
        out: dict[str, Any] = {}
        for key in data.files:
            value = data[key]
            out[key] = str(value) if value.dtype.kind == "U" else value
    return out


MOVING_CHOICES = ("auto", "gt", "pipeline")


def load_pair(path: str | Path, moving: str = "auto") -> dict[str, Any]:
    """A label file as the per-pair dict of :mod:`dg_plugin.batching` (torch tensors).

    Args:
        path: a ``.npz`` from :func:`make_pair_labels`.
        moving: what ``moving0/1`` holds: ``"gt"`` (renderer truth, for evaluation),
            ``"pipeline"`` (the Chamfer test) or ``"auto"`` (truth when the file has it).
            Both stay available through :func:`load_pair_arrays`; ``moving_source`` says which
            one this dict holds. They are not added as extra per-keypoint keys because
            :func:`dg_plugin.batching.collate_pairs` would stack them as per-pair tensors.

    Returns:
        ``keypoints0/1``, ``descriptors0/1``, ``scores0/1`` float32, ``gt_matches0/1`` long,
        ``moving0/1`` bool, ``image_size0/1`` (W, H), ``t0/1``, ``K0/1``, ``T_0to1``,
        ``T_1to0`` float32, and ``name``, ``image_path0/1``, ``pair_kind``, ``moving_source``.
    """
    import torch

    if moving not in MOVING_CHOICES:
        raise ValueError(f"unknown moving {moving!r}; valid: {', '.join(MOVING_CHOICES)}")
    data = load_pair_arrays(path)
    source = moving
    if moving == "auto":
        source = "gt" if bool(data["has_moving_gt"]) else "pipeline"
    if source == "gt" and not bool(data["has_moving_gt"]):
        raise ValueError(f"{path} has no ground-truth moving flags (has_moving_gt is False)")
    flag = "moving_gt" if source == "gt" else "moving"
    pair: dict[str, Any] = {"name": Path(path).stem}
    for side in "01":
        pair[f"keypoints{side}"] = torch.from_numpy(data[f"keypoints{side}"]).float()
        pair[f"descriptors{side}"] = torch.from_numpy(data[f"descriptors{side}"]).float()
        pair[f"scores{side}"] = torch.from_numpy(data[f"scores{side}"]).float()
        pair[f"gt_matches{side}"] = torch.from_numpy(data[f"gt_matches{side}"]).long()
        pair[f"moving{side}"] = torch.from_numpy(data[f"{flag}{side}"]).bool()
        pair[f"image_size{side}"] = torch.from_numpy(data[f"image_size{side}"]).float()
        pair[f"t{side}"] = torch.tensor(float(data[f"t{side}"]), dtype=torch.float32)
        pair[f"K{side}"] = torch.from_numpy(data[f"K{side}"]).float()
        pair[f"image_path{side}"] = data[f"image_path{side}"]
    T_0to1 = data["T_0to1"]
    pair["T_0to1"] = torch.from_numpy(T_0to1).float()
    pair["T_1to0"] = torch.from_numpy(np.linalg.inv(T_0to1)).float()
    pair["pair_kind"] = data["pair_kind"]
    pair["moving_source"] = source
    return pair
