"""Render speed of the street simulator (dg_plugin.sim), stereo frames per second.

    python bench/render_speed.py                       # 800x400 at 10 and 30 Hz, 3 seeds
    python bench/render_speed.py --sizes 800x400 1600x800 --frames 10 --repeats 5

A stereo frame is both views plus ground truth (depth, instance and class maps). Each row is the
median over repeats of (frames rendered / wall time), one fresh sequence per repeat; scene
generation is timed separately.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dg_plugin.sim import StreetConfig, render_sequence  # noqa: E402
from dg_plugin.sim.textures import texture_bank  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", nargs="+", default=["800x400"], help="WxH image sizes")
    parser.add_argument("--fps", nargs="+", type=float, default=[10.0, 30.0])
    parser.add_argument("--frames", type=int, default=8, help="frames rendered per repeat")
    parser.add_argument("--repeats", type=int, default=3, help="repeats (seeds 0..n-1)")
    args = parser.parse_args()

    start = time.perf_counter()
    texture_bank()
    print(f"texture bank (once per process): {time.perf_counter() - start:.2f} s")
    print(f"{'size':>10} {'fps':>5} {'scene s':>8} {'stereo frames/s':>16} {'ms/frame':>9}")
    for size in args.sizes:
        width, height = (int(v) for v in size.split("x"))
        focal = 500.0 * width / 800
        for fps in args.fps:
            rates, scene_times = [], []
            for seed in range(args.repeats):
                cfg = StreetConfig(seed=seed, num_frames=args.frames, fps=fps,
                                   image_size=(width, height), focal_length=focal)
                start = time.perf_counter()
                seq = render_sequence(cfg)
                scene_times.append(time.perf_counter() - start)
                start = time.perf_counter()
                for i in range(args.frames):
                    seq.frame(i)
                rates.append(args.frames / (time.perf_counter() - start))
            rate = statistics.median(rates)
            print(f"{size:>10} {fps:>5.0f} {statistics.median(scene_times):>8.3f} "
                  f"{rate:>16.2f} {1000 / rate:>9.0f}")


if __name__ == "__main__":
    main()
