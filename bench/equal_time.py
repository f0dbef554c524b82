"""Equal-time comparison: per matcher and keypoint count, ms per pair against quality.

::

    python bench/equal_time.py                           # 512 / 1024 / 2048 / 4096 keypoints
    python bench/equal_time.py --sizes 512,2048 --repeats 5
    python bench/equal_time.py --street logs/equal_time/street.json   # add street AUC@20 cells
    python bench/equal_time.py --matchers 'dynamicglue-lg-disk,dynamicglue-lg-disk@depth_confidence=0.9'

A user with a time budget picks the keypoint count too, so every matcher is measured at every
count: kornia's LightGlue with the authors' DISK weights (adaptive as shipped: early exit and
pruning; the reference of ``make bench``), the shipped DynamicGlue models and MNN; any zoo
name can be added (``--matchers``; ``name@key=value+key=value`` sets inference arguments of
``load_matcher``). Inputs are the real viewpoint pair of
``make bench`` (OpenCV's graf1 -> graf3 at 1280 px, DISK strongest-first, :mod:`bench_inputs`),
whose true homography ``H1to3p.xml`` gives the correct matches (within 3 px); ms per pair is
the matcher's forward, 2 torch threads, median of ``--repeats`` after a warm-up, matchers
interleaved. ``--street`` reads street test AUC@20 values (``{matcher: {N: auc}}``, from
``eval.py data=street features.max_keypoints=N``) into the table where they were measured.

Writes ``equal_time.md``, ``equal_time.json`` and ``equal_time.png`` (ms against correct
matches, one line per matcher through its keypoint counts) into ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

ROOT = Path(__file__).resolve().parents[1]
KORNIA_LIGHTGLUE = "kornia-lightglue-disk"
MATCHERS = ("mnn", KORNIA_LIGHTGLUE, "dynamicglue-disk", "dynamicglue-lg-disk")
CORRECT_PX = 3.0


def ground_truth_homography(image_sizes: dict[str, np.ndarray]) -> np.ndarray | None:
    """graf1 -> graf3's ``H1to3p`` in the pixels of the bench's (rescaled) images, or None
    without Debian's opencv-doc."""
    import cv2

    from bench_inputs import OPENCV_DATA

    path = OPENCV_DATA / "H1to3p.xml"
    if not path.is_file():
        return None
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    homography = storage.getFirstTopLevelNode().mat()
    storage.release()
    original = {side: np.asarray(cv2.imread(str(OPENCV_DATA / f"graf{index}.png")).shape[1::-1],
                                 np.float64) for side, index in (("0", 1), ("1", 3))}
    scale0 = np.diag([*(image_sizes["0"] / original["0"]), 1.0])
    scale1 = np.diag([*(image_sizes["1"] / original["1"]), 1.0])
    return scale1 @ homography @ np.linalg.inv(scale0)


def count_correct(matches0: torch.Tensor, keypoints0: torch.Tensor, keypoints1: torch.Tensor,
                  homography: np.ndarray) -> int:
    """Matches whose image-1 keypoint lies within :data:`CORRECT_PX` of the image-0 keypoint
    mapped by ``homography``."""
    valid = matches0 >= 0
    if not bool(valid.any()):
        return 0
    points = keypoints0[valid].double().numpy()
    mapped = np.c_[points, np.ones(len(points))] @ homography.T
    mapped = mapped[:, :2] / mapped[:, 2:]
    error = np.linalg.norm(mapped - keypoints1[matches0[valid]].double().numpy(), axis=1)
    return int((error <= CORRECT_PX).sum())


def matcher_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``"name"`` or ``"name@key=value+key=value"`` (inference arguments of
    :func:`dg_plugin.load_matcher`, values read as YAML scalars) -> ``(name, arguments)``."""
    import yaml

    name, _, settings = spec.partition("@")
    arguments: dict[str, Any] = {}
    for item in filter(None, settings.split("+")):
        key, equals, value = item.partition("=")
        if not equals or not key:
            raise ValueError(f"matcher {spec!r}: {item!r} is not key=value")
        arguments[key] = yaml.safe_load(value)
    return name, arguments


def build(spec: str) -> Any:
    """``inputs -> outputs`` of a zoo matcher (:func:`matcher_spec`: a name, optionally with
    inference arguments), or of :data:`KORNIA_LIGHTGLUE`: kornia's LightGlue with the authors'
    DISK weights, adaptive as shipped (the reference implementation of ``make bench``)."""
    name, arguments = matcher_spec(spec)
    if name != KORNIA_LIGHTGLUE:
        from dg_plugin import load_matcher

        return load_matcher(name, **arguments)
    if arguments:
        raise ValueError(f"matcher {spec!r}: {KORNIA_LIGHTGLUE} takes no arguments")
    from bench_matchers import pretrained_kornia_lightglue

    matcher = pretrained_kornia_lightglue("adaptive")

    def run(inputs: dict[str, Any]) -> dict[str, Any]:
        return matcher({key: {"keypoints": image["keypoints"][None],
                              "descriptors": image["descriptors"][None],
                              "image_size": image["image_size"][None]}
                        for key, image in inputs.items()})
    return run


def measure(names: Sequence[str], sizes: Sequence[int], repeats: int) -> list[dict[str, Any]]:
    from bench_inputs import make_real_pair, real_features, real_image_set

    torch.set_num_threads(2)
    image_set = real_image_set("auto")
    features = real_features(ROOT / ".cache" / "bench", image_set)
    sizes_px = {side: features[f"image_size_viewpoint{side}"].astype(np.float64) for side in "01"}
    homography = ground_truth_homography(sizes_px) if image_set == "opencv" else None
    matchers = {name: build(name) for name in names}
    rows = []
    for n in sizes:
        pair = make_real_pair(n, "viewpoint", features)
        inputs = {f"image{side}": {"keypoints": pair[f"keypoints{side}"],
                                   "descriptors": pair[f"descriptors{side}"],
                                   "image_size": pair[f"image_size{side}"],
                                   "timestamp": float(pair[f"t{side}"])} for side in "01"}
        outputs, times = {}, {name: [] for name in matchers}
        with torch.inference_mode():
            for name, matcher in matchers.items():
                outputs[name] = matcher(inputs)  # warm-up, and the matches counted
            for _ in range(repeats):
                for name, matcher in matchers.items():
                    start = time.perf_counter()
                    matcher(inputs)
                    times[name].append(time.perf_counter() - start)
        for name in matchers:
            matches0 = outputs[name]["matches0"].reshape(-1)
            row = {"matcher": name, "keypoints": n, "ms": 1000 * statistics.median(times[name]),
                   "matches": int((matches0 >= 0).sum())}
            if homography is not None:
                row["correct"] = count_correct(matches0, pair["keypoints0"], pair["keypoints1"],
                                               homography)
                row["P"] = row["correct"] / row["matches"] if row["matches"] else 0.0
            rows.append(row)
            print(f"[equal_time] {row}", flush=True)
    return rows


def markdown(rows: list[dict[str, Any]], street: dict[str, dict[str, float]]) -> str:
    lines = ["| matcher | keypoints | ms / pair | matches | correct | P | street AUC@20 |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        auc = street.get(row["matcher"], {}).get(str(row["keypoints"]))
        cells = [f"`{row['matcher']}`", str(row["keypoints"]), f"{row['ms']:.0f}",
                 str(row["matches"]), str(row.get("correct", "-")),
                 f"{100 * row['P']:.1f}" if "P" in row else "-",
                 "-" if auc is None else f"{auc:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_plot(path: Path, rows: list[dict[str, Any]]) -> None:
    """ms per pair (log x) against correct matches (y), one polyline per matcher, points
    labelled with the keypoint count (OpenCV drawing: no plotting dependency)."""
    import cv2

    rows = [row for row in rows if "correct" in row]
    if not rows:
        return
    font = cv2.FONT_HERSHEY_SIMPLEX
    names = list(dict.fromkeys(row["matcher"] for row in rows))
    legend = max(cv2.getTextSize(name, font, 0.55, 1)[0][0] for name in names)
    right = max(230, legend + 30)  # the legend's longest name fits
    width, height, left, top, bottom = 770 + right, 620, 80, 30, 60
    image = np.full((height, width, 3), 255, np.uint8)
    xs = [math.log10(max(row["ms"], 0.1)) for row in rows]
    x_low, x_high = math.floor(min(xs)), math.ceil(max(xs))
    y_high = max(row["correct"] for row in rows) * 1.1 or 1.0

    def to_pixel(ms: float, correct: float) -> tuple[int, int]:
        u = left + (math.log10(max(ms, 0.1)) - x_low) / max(x_high - x_low, 1e-9) * (
            width - left - right)
        v = height - bottom - correct / y_high * (height - top - bottom)
        return int(round(u)), int(round(v))

    cv2.rectangle(image, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    for exponent in range(x_low, x_high + 1):
        u, _ = to_pixel(10 ** exponent, 0)
        cv2.line(image, (u, height - bottom), (u, height - bottom + 5), (0, 0, 0), 1)
        cv2.putText(image, f"{10 ** exponent:g}", (u - 15, height - bottom + 22), font, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
    for fraction in (0.0, 0.25, 0.5, 0.75, 1.0):
        _, v = to_pixel(10 ** x_low, fraction * y_high)
        cv2.putText(image, f"{fraction * y_high:.0f}", (10, v + 5), font, 0.45, (0, 0, 0), 1,
                    cv2.LINE_AA)
    cv2.putText(image, "ms per pair (log)", (left + 250, height - 15), font, 0.55, (0, 0, 0), 1,
                cv2.LINE_AA)
    cv2.putText(image, "correct matches", (left + 5, top + 18), font, 0.5, (0, 0, 0), 1,
                cv2.LINE_AA)
    colours = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189), (255, 127, 14),
               (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
    for index, name in enumerate(names):
        colour = colours[index % len(colours)][::-1]
        points = [(to_pixel(row["ms"], row["correct"]), row["keypoints"])
                  for row in rows if row["matcher"] == name]
        for (a, _), (b, _) in zip(points, points[1:]):
            cv2.line(image, a, b, colour, 2, cv2.LINE_AA)
        for point, n in points:
            cv2.circle(image, point, 4, colour, -1, cv2.LINE_AA)
            cv2.putText(image, str(n), (point[0] + 5, point[1] - 5), font, 0.4, colour, 1,
                        cv2.LINE_AA)
        cv2.putText(image, name, (width - right + 15, top + 25 + 25 * index), font, 0.55, colour,
                    1, cv2.LINE_AA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), image)


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="512,1024,2048,4096",
                        help="keypoints per image (comma-separated)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--matchers", default=",".join(MATCHERS),
                        help="zoo names (comma-separated)")
    parser.add_argument("--street", type=Path, default=None,
                        help="JSON {matcher: {keypoints: street test AUC@20}} to tabulate")
    parser.add_argument("--out", type=Path, default=ROOT / "logs" / "equal_time")
    args = parser.parse_args(argv)
    try:
        sizes = [int(v) for v in args.sizes.split(",") if v]
    except ValueError:
        parser.error(f"--sizes: {args.sizes!r} is not a comma-separated list of integers")
    if not sizes or min(sizes) < 1:
        parser.error("--sizes: give positive keypoint counts")
    if args.repeats < 1:
        parser.error("--repeats must be >= 1")
    street = json.loads(args.street.read_text()) if args.street else {}
    rows = measure([m for m in args.matchers.split(",") if m], sizes, args.repeats)
    text = markdown(rows, street)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "equal_time.md").write_text(text)
    (args.out / "equal_time.json").write_text(json.dumps(rows, indent=1))
    write_plot(args.out / "equal_time.png", rows)
    return rows


if __name__ == "__main__":
    main()
