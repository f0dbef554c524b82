"""Cost of each feature extractor on street frames: the measurement behind `make train`'s default.

    python bench/features.py                                  # rendered street frames, 2 threads
    python bench/features.py --frames 8 --features sift disk --max-keypoints 512

For every extractor of :mod:`dg_plugin.features` (SuperPoint only with ``--superpoint``, it
needs local weights) it runs ``dg_plugin.extract`` on the same grey 640x320 frames rendered by
:mod:`dg_plugin.sim` (the frames of ``data=street``), one untimed warm-up call (network build,
weights check), then one timed call per frame, and prints a Markdown table: median and p90
milliseconds per frame, keypoints found, and the extraction time of the default street data
(``num_frames * num_sequences * 2`` views) extrapolated from the median.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from dg_plugin.features import FEATURES, extract


def street_frames(count: int, image_size: tuple[int, int], seed: int) -> list[np.ndarray]:
    """``count`` grey ``(H, W)`` uint8 left frames of one rendered street sequence."""
    from dg_plugin.sim import StreetConfig, render_sequence

    config = StreetConfig(image_size=tuple(image_size), num_frames=count, seed=seed)
    return [frame.image_left for frame in render_sequence(config)]


def time_extractor(name: str, frames: list[np.ndarray], max_keypoints: int,
                   **kwargs: object) -> dict[str, float]:
    """Median / p90 ms per frame and mean keypoints of ``extract(features=name)``."""
    extract(frames[0], features=name, max_keypoints=max_keypoints, **kwargs)  # warm-up
    times, counts = [], []
    for frame in frames:
        start = time.perf_counter()
        out = extract(frame, features=name, max_keypoints=max_keypoints, **kwargs)
        times.append(1000.0 * (time.perf_counter() - start))
        counts.append(out["keypoints"].shape[0])
    times.sort()
    return {"median_ms": statistics.median(times),
            "p90_ms": times[min(len(times) - 1, int(round(0.9 * (len(times) - 1))))],
            "keypoints": float(np.mean(counts))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--features", nargs="+", default=["sift", "disk", "aliked", "xfeat"],
                        choices=FEATURES)
    parser.add_argument("--frames", type=int, default=6, help="timed frames per extractor")
    parser.add_argument("--max-keypoints", type=int, default=512)
    parser.add_argument("--image-size", type=int, nargs=2, default=[640, 320], metavar=("W", "H"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--street-frames", type=int, default=920,
                        help="frames of the default street data (23 sequences x 20 x 2 views)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    torch.set_num_threads(args.threads)
    frames = street_frames(args.frames, tuple(args.image_size), args.seed)
    print(f"{len(frames)} street frames {args.image_size[0]}x{args.image_size[1]}, "
          f"max_keypoints {args.max_keypoints}, {args.threads} threads\n")
    print("| features | ms / frame (median) | p90 | keypoints | default street data |")
    print("|---|---:|---:|---:|---:|")
    for name in args.features:
        if name == "superpoint":
            continue  # needs a local weights file
        row = time_extractor(name, frames, args.max_keypoints)
        minutes = row["median_ms"] * args.street_frames / 60000.0
        print(f"| {name} | {row['median_ms']:.0f} | {row['p90_ms']:.0f} | "
              f"{row['keypoints']:.0f} | {minutes:.1f} min |")


if __name__ == "__main__":
    main()
