"""Match two images and recover their relative pose: features -> matches -> E -> (R, t) -> PNG.

::

    python examples/match_pair.py frame0.png frame1.png --K 500,500,320,240 \
        --matcher runs/.../checkpoints/last.ckpt --out matches.png

``--matcher`` is a zoo name (default ``mnn``), a checkpoint or an exported folder
(:func:`dg_plugin.load_matcher`). The essential matrix comes from ``cv2.findEssentialMat``
(RANSAC) on the matched pixels and ``cv2.recoverPose`` picks the (R, t) that puts the points
in front of both cameras; ``X_cam1 = R X_cam0 + t``, t up to scale.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

import dg_plugin


def intrinsics(text: str) -> np.ndarray:
    """``"fx,fy,cx,cy"`` -> ``K (3, 3)``."""
    values = [float(v) for v in text.split(",")]
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"--K needs fx,fy,cx,cy (4 numbers), got {text!r}")
    fx, fy, cx, cy = values
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)


def relative_pose(points0: np.ndarray, points1: np.ndarray, K: np.ndarray,
                  threshold_px: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``R (3, 3)``, unit ``t (3,)`` and the inlier mask ``(S,)`` from matched pixels ``(S, 2)``."""
    if len(points0) < 5:
        raise RuntimeError(f"only {len(points0)} matches; the essential matrix needs 5")
    E, mask = cv2.findEssentialMat(points0, points1, K, method=cv2.RANSAC, prob=0.99999,
                                   threshold=threshold_px)
    if E is None:
        raise RuntimeError("cv2.findEssentialMat found no essential matrix")
    E = E[:3]  # several solutions may come stacked; the first has the most inliers
    _, R, t, mask = cv2.recoverPose(E, points0, points1, K, mask=mask)
    return R, t[:, 0], mask[:, 0].astype(bool)


def draw_matches(image0: np.ndarray, image1: np.ndarray, points0: np.ndarray,
                 points1: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """Side-by-side BGR picture; inlier matches green, outliers red."""
    height = max(image0.shape[0], image1.shape[0])
    canvas = np.zeros((height, image0.shape[1] + image1.shape[1], 3), np.uint8)
    canvas[:image0.shape[0], :image0.shape[1]] = image0
    canvas[:image1.shape[0], image0.shape[1]:] = image1
    offset = np.array([image0.shape[1], 0.0])
    for keep, colour in ((~inliers, (0, 0, 255)), (inliers, (0, 255, 0))):
        for p0, p1 in zip(points0[keep], points1[keep] + offset):
            start, end = tuple(int(round(v)) for v in p0), tuple(int(round(v)) for v in p1)
            cv2.line(canvas, start, end, colour, 1, cv2.LINE_AA)
            cv2.circle(canvas, start, 2, colour, -1, cv2.LINE_AA)
            cv2.circle(canvas, end, 2, colour, -1, cv2.LINE_AA)
    return canvas


def match_pair(path0: str, path1: str, K: np.ndarray, matcher: str = "mnn",
               features: str = "sift", max_keypoints: int = 2048, weights: str | None = None,
               t0: float = 0.0, t1: float = 0.1, out: str | None = None) -> dict[str, Any]:
    """The whole pipeline; returns keypoints, matches, E-inliers, ``R`` and ``t``."""
    model = dg_plugin.load_matcher(matcher)
    images = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in (path0, path1)]
    for path, image in zip((path0, path1), images):
        if image is None:
            raise FileNotFoundError(f"could not read an image from {path}")
    feats = [dg_plugin.extract(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), features=features,
                               max_keypoints=max_keypoints, weights=weights) for image in images]
    pred = model({"image0": {**feats[0], "timestamp": t0, "K": K},
                  "image1": {**feats[1], "timestamp": t1, "K": K}})
    matches = pred["matches"].cpu().numpy()
    points0 = feats[0]["keypoints"].numpy()[matches[:, 0]].astype(np.float64)
    points1 = feats[1]["keypoints"].numpy()[matches[:, 1]].astype(np.float64)
    R, t, inliers = relative_pose(points0, points1, K)
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(out), draw_matches(images[0], images[1], points0, points1, inliers))
    return {"keypoints0": feats[0]["keypoints"], "keypoints1": feats[1]["keypoints"],
            "matches": matches, "inliers": inliers, "R": R, "t": t}


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("image0")
    parser.add_argument("image1")
    parser.add_argument("--K", type=intrinsics, required=True, help="fx,fy,cx,cy in pixels")
    parser.add_argument("--matcher", default="mnn", help="zoo name, checkpoint or export folder")
    parser.add_argument("--features", default="sift", choices=["sift", "superpoint"])
    parser.add_argument("--weights", default=None, help="local SuperPoint weights file")
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--t0", type=float, default=0.0, help="timestamp of image0 (s)")
    parser.add_argument("--t1", type=float, default=0.1, help="timestamp of image1 (s)")
    parser.add_argument("--out", default="matches.png", help="PNG with the matches drawn")
    args = parser.parse_args(argv)
    result = match_pair(args.image0, args.image1, args.K, matcher=args.matcher,
                        features=args.features, max_keypoints=args.max_keypoints,
                        weights=args.weights, t0=args.t0, t1=args.t1, out=args.out)
    print(json.dumps({"num_matches": int(len(result["matches"])),
                      "num_inliers": int(result["inliers"].sum()),
                      "R": result["R"].round(6).tolist(), "t": result["t"].round(6).tolist(),
                      "out": args.out}, indent=2))
    return result


if __name__ == "__main__":
    main()
