"""K_mov of matchers on the street test split, by how far each moving keypoint moves *in the image*.

::

    python tools/analysis/kmov_by_motion.py                         # dynamicglue-disk vs lightglue-disk
    python tools/analysis/kmov_by_motion.py --matchers dynamicglue-disk,lightglue-disk,mnn

The metric K_mov (``dg_plugin.metrics``) counts a keypoint as moving when its instance moved
more than 0.2 m in 3D between the two frames (renderer truth). Many such keypoints barely move
in the image: a car far ahead driving away, or moving along its viewing ray, stays within a
pixel of where a static point would be. No geometric test can tell those from static points
(their matches are epipolar-consistent), and neither can the pipeline's labels
(``docs/street.md``). This tool splits the moving keypoints of image 0 of every temporal test
pair by their image-space motion, the distance between

- where the keypoint's 3D point (exact renderer depth) lands in image 1 if it were static, and
- where it lands after its instance's true motion (renderer poses),

and prints, per bin, the share of those keypoints that each matcher matched. Uses the cached
DISK features of ``data=street features=disk`` (512 keypoints per image).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

BINS = (0.0, 1.0, 3.0, 10.0, float("inf"))


def street_test_pairs(overrides: Sequence[str]) -> list[tuple[Any, Any, Path]]:
    """``(sequence, pair, label file)`` of every temporal pair of the street test split."""
    import hydra

    from dg_plugin.runs import compose_config

    cfg = compose_config("eval", ["data=street", "features=disk", *overrides])
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    out = []
    for item in datamodule._prepare_split("test"):
        for pair in item.pairs:
            if pair.kind == "temporal":
                out.append((item.sequence, pair, item.label_dir / f"{pair.name}.npz"))
    return out


def true_landing(seq: Any, pair: Any, keypoints: np.ndarray,
                 instance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 2)`` where each keypoint's 3D point (renderer depth) lands in image 1 if static, and
    ``(N, 2)`` where its instance's true motion takes it (NaN on static keypoints or without
    depth)."""
    from dg_plugin.labels.projection import lift, project, sample_map, transform_points

    frame0, frame1 = seq.frame(pair.index0), seq.frame(pair.index1)
    K = np.asarray(seq.K, np.float64)
    depth = np.asarray(frame0.depth, np.float64)
    z = sample_map(depth, keypoints.astype(np.float64), "nearest")
    world = transform_points(np.asarray(frame0.T_world_cam, np.float64),
                             lift(keypoints.astype(np.float64), z, K))
    to_cam1 = np.linalg.inv(np.asarray(frame1.T_world_cam, np.float64))
    static, _ = project(K, transform_points(to_cam1, world))
    moved = np.full((len(keypoints), 2), np.nan)
    poses0, poses1 = frame0.instance_poses, frame1.instance_poses
    for key in np.unique(instance[instance > 0]).tolist():
        if key not in poses0 or key not in poses1:
            continue
        rows = np.flatnonzero(instance == key)
        move = np.asarray(poses1[key], np.float64) @ np.linalg.inv(np.asarray(poses0[key],
                                                                              np.float64))
        moved[rows], _ = project(K, transform_points(to_cam1, transform_points(move, world[rows])))
    return static, moved


def image_motion(seq: Any, pair: Any, keypoints: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """``(N,)`` pixels between a keypoint's static and true landing points in image 1 (NaN on
    static keypoints or without depth)."""
    static, moved = true_landing(seq, pair, keypoints, instance)
    return np.linalg.norm(moved - static, axis=1)


def epipolar_motion(seq: Any, pair: Any, keypoints: np.ndarray,
                    instance: np.ndarray) -> np.ndarray:
    """``(N,)`` pixels between a keypoint's true landing point in image 1 and its epipolar line
    (true camera poses; kornia's distance): the part of its motion that an epipolar test can
    see. NaN on static keypoints or without depth."""
    import torch
    from kornia.geometry.epipolar import essential_from_Rt, fundamental_from_essential, \
        left_to_right_epipolar_distance

    _, moved = true_landing(seq, pair, keypoints, instance)
    frame0, frame1 = seq.frame(pair.index0), seq.frame(pair.index1)
    T_0to1 = np.linalg.inv(np.asarray(frame1.T_world_cam, np.float64)) @ \
        np.asarray(frame0.T_world_cam, np.float64)
    K = torch.from_numpy(np.asarray(seq.K, np.float64))[None]
    R0, t0 = torch.eye(3, dtype=torch.float64)[None], torch.zeros(1, 3, 1, dtype=torch.float64)
    T = torch.from_numpy(T_0to1)
    essential = essential_from_Rt(R0, t0, T[None, :3, :3], T[None, :3, 3:])
    fundamental = fundamental_from_essential(essential, K, K)
    distance = left_to_right_epipolar_distance(
        torch.from_numpy(keypoints.astype(np.float64))[None],
        torch.from_numpy(np.nan_to_num(moved))[None], fundamental)[0].numpy()
    distance[~np.isfinite(moved).all(1)] = np.nan
    return distance


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    import torch

    from datamodules.street import read_pair
    from dg_plugin.api import load_matcher
    from dg_plugin.batching import collate_pairs

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--matchers", default="dynamicglue-disk,lightglue-disk")
    parser.add_argument("--arg", action="append", default=[], help="extra Hydra override")
    parser.add_argument("--max-pairs", type=int, default=None, help="first pairs only (a quick look)")
    parser.add_argument("--by", choices=("motion", "epipolar"), default="motion",
                        help="bin by the image motion, or by its distance to the epipolar line")
    args = parser.parse_args(argv)
    names = args.matchers.split(",")
    matchers = {name: load_matcher(name).eval() for name in names}
    motions: list[np.ndarray] = []
    matched: dict[str, list[np.ndarray]] = {name: [] for name in names}
    torch.set_grad_enabled(False)
    for seq, pair, path in street_test_pairs(args.arg)[:args.max_pairs]:
        data = read_pair(path, "gt")
        moving = data["moving_gt0"].numpy()
        if not moving.any():
            continue
        with np.load(path) as arrays:
            instance = arrays["instance0"]
        measure = image_motion if args.by == "motion" else epipolar_motion
        motion = measure(seq, pair, data["keypoints0"].numpy(), instance)
        motions.append(motion[moving])
        batch = collate_pairs([data])
        for name, matcher in matchers.items():
            pred = matcher.matcher(batch)
            matched[name].append(pred["matches0"].reshape(-1).numpy()[moving] > -1)
    motion = np.concatenate(motions)
    known = np.isfinite(motion)
    label = "image motion (px)" if args.by == "motion" else "distance to the epipolar line (px)"
    lines = [f"| {label} | moving keypoints | " + " | ".join(
        f"{n} K_mov (%)" for n in names) + " |", "|---|---:|" + "---:|" * len(names)]
    result: dict[str, Any] = {}
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        sel = known & (motion >= lo) & (motion < hi)
        shares = {n: 100.0 * np.concatenate(matched[n])[sel].mean() if sel.any() else float("nan")
                  for n in names}
        result[f"{lo:g}-{hi:g}"] = {"keypoints": int(sel.sum()), **shares}
        lines.append(f"| {lo:g} - {hi:g} | {int(sel.sum())} | " +
                     " | ".join(f"{shares[n]:.1f}" for n in names) + " |")
    everything = {n: 100.0 * np.concatenate(matched[n]).mean() for n in names}
    lines.append(f"| all (image 0) | {len(motion)} | " +
                 " | ".join(f"{everything[n]:.1f}" for n in names) + " |")
    print("\n".join(lines))
    result["all"] = {"keypoints": len(motion), **everything}
    return result


if __name__ == "__main__":
    main()
