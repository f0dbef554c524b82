"""CPU latency of DynamicGlue in PyTorch and in onnxruntime and their agreement, per keypoint count.

::

    python bench/bench_onnx.py [--keypoints 1024 2048] [--repeats 10] [--threads 2]
    python bench/bench_onnx.py --street     # agreement only, on rendered street pairs (SIFT)

The model has the default architecture (``conf/model/dynamicglue.yaml``: width 256, 9 layers,
4 heads, k = 10) with 128-D (SIFT-sized) input descriptors and a fixed random initialisation
(latency does not depend on the weights), with filter threshold 0 so that the untrained model
returns matches to compare. Each pair has uniformly random keypoints in a
1280x640 image and random unit descriptors, image 1 a noisy copy of image 0's. PyTorch runs
:func:`dg_plugin.load_matcher` (``fast_path="auto"``, the dense fast path) under
``torch.no_grad``; onnxruntime runs the graph of ``python -m dg_plugin.export --onnx``. Both get
``--threads`` threads. Also timed: the exported module (:class:`dg_plugin.onnx.DynamicGlueOnnx`)
run eagerly in PyTorch ("eager"). Prints the median and min of ``--repeats`` timed calls after
one warm-up, the onnxruntime / PyTorch ratio, and whether the matches agree.

``--street`` instead compares the two on SIFT features of rendered street frames
(:mod:`dg_plugin.sim`, 800x400, moving cars) for pairs of different keypoint counts, with
intrinsics and timestamps: equal matches, and the largest score and log-assignment differences.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Callable, Sequence

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import dg_plugin  # noqa: E402
from dg_plugin.onnx import INPUT_NAMES, DynamicGlueOnnx, OnnxMatcher  # noqa: E402

DEFAULT_CONF = {"descriptor_dim": 256, "input_dim": 128, "n_layers": 9, "num_heads": 4,
                "k_self": 10, "k_cross": 10, "filter_threshold": 0.0}


def random_pair(num_keypoints: int, seed: int = 0) -> dict:
    generator = torch.Generator().manual_seed(seed)
    size = torch.tensor([1280.0, 640.0])
    descriptors0 = torch.nn.functional.normalize(
        torch.randn(num_keypoints, 128, generator=generator), dim=-1)
    descriptors1 = torch.nn.functional.normalize(
        descriptors0 + 0.3 * torch.randn(num_keypoints, 128, generator=generator)
        / 128 ** 0.5, dim=-1)
    return {f"image{side}": {"keypoints": torch.rand(num_keypoints, 2, generator=generator) * size,
                             "descriptors": descriptors, "image_size": (1280.0, 640.0),
                             "timestamp": 0.1 * int(side)}
            for side, descriptors in (("0", descriptors0), ("1", descriptors1))}


def street_pairs() -> list[dict]:
    """SIFT pairs of frames (0, 2) and (1, 2) of a rendered street, of unequal sizes."""
    from dg_plugin.sim import StreetConfig, render_sequence

    sequence = render_sequence(StreetConfig(seed=0, num_frames=3))
    frames = [sequence.frame(i) for i in range(3)]
    K = torch.tensor(sequence.K, dtype=torch.float32)
    pairs = []
    for (index0, count0), (index1, count1) in (((0, 1024), (2, 700)), ((1, 512), (2, 2048))):
        pairs.append({f"image{side}": {
            **dg_plugin.extract(frames[index].image_left, max_keypoints=count),
            "timestamp": frames[index].timestamp, "K": K}
            for side, index, count in (("0", index0, count0), ("1", index1, count1))})
    return pairs


def street_agreement(matcher, onnx_matcher) -> list[dict]:
    from dg_plugin.api import _side_to_flat
    from dg_plugin.batching import collate_pairs

    rows = []
    for pair in street_pairs():
        flat = _side_to_flat(pair["image0"], "0", torch.device("cpu"))
        flat.update(_side_to_flat(pair["image1"], "1", torch.device("cpu")))
        with torch.no_grad():
            pred = matcher.matcher(collate_pairs([flat]))
        out = onnx_matcher(pair)
        rows.append({
            "keypoints": [len(pair["image0"]["keypoints"]), len(pair["image1"]["keypoints"])],
            "num_matches": int((pred["matches0"] > -1).sum()),
            "same_matches0": bool(torch.equal(pred["matches0"], out["matches0"])),
            "same_matches1": bool(torch.equal(pred["matches1"], out["matches1"])),
            "max_score_difference": float(max(
                (pred["matching_scores0"] - out["matching_scores0"]).abs().max(),
                (pred["matching_scores1"] - out["matching_scores1"]).abs().max())),
            "max_log_assignment_difference": float(
                (pred["log_assignment"][0] - out["log_assignment"]).abs().max()),
        })
        print(json.dumps(rows[-1]))
    return rows


def timed(function: Callable[[], object], repeats: int) -> list[float]:
    function()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return times


def main(argv: Sequence[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keypoints", type=int, nargs="+", default=[1024, 2048])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--street", action="store_true",
                        help="agreement on rendered street pairs instead of latency")
    args = parser.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    matcher = dg_plugin.load_matcher("dynamicglue", **DEFAULT_CONF)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        dg_plugin.export_matcher(matcher, folder, onnx=True)
        onnx_matcher = OnnxMatcher(Path(folder) / "dynamicglue.onnx", threads=args.threads)
        if args.street:
            return street_agreement(matcher, onnx_matcher)
        for num_keypoints in args.keypoints:
            pair = random_pair(num_keypoints)
            torch_out, onnx_out = matcher(pair), onnx_matcher(pair)
            torch_times = timed(lambda: matcher(pair), args.repeats)
            onnx_times = timed(lambda: onnx_matcher(pair), args.repeats)
            # The exported module itself, run eagerly: PyTorch on the same operators.
            module, graph_inputs = DynamicGlueOnnx(matcher.matcher), onnx_matcher.inputs(pair)
            graph_inputs = [torch.from_numpy(graph_inputs[name]) for name in INPUT_NAMES]
            with torch.no_grad():
                eager_times = timed(lambda: module(*graph_inputs), args.repeats)
            row = {
                "keypoints": num_keypoints,
                "torch_median_ms": 1e3 * statistics.median(torch_times),
                "torch_min_ms": 1e3 * min(torch_times),
                "eager_export_module_median_ms": 1e3 * statistics.median(eager_times),
                "onnx_median_ms": 1e3 * statistics.median(onnx_times),
                "onnx_min_ms": 1e3 * min(onnx_times),
                "same_matches": bool(torch.equal(torch_out["matches0"], onnx_out["matches0"])),
                "max_score_difference": float((torch_out["matching_scores0"]
                                               - onnx_out["matching_scores0"]).abs().max()),
                "num_matches": int(len(torch_out["matches"])),
            }
            row["onnx_over_torch"] = row["onnx_median_ms"] / row["torch_median_ms"]
            rows.append(row)
    print(f"{'keypoints':>9} {'torch ms':>10} {'eager ms':>10} {'onnxrt ms':>10} {'ratio':>6} "
          f"{'same matches':>12} {'max |dscore|':>12}")
    for row in rows:
        print(f"{row['keypoints']:>9} {row['torch_median_ms']:>10.1f} "
              f"{row['eager_export_module_median_ms']:>10.1f} "
              f"{row['onnx_median_ms']:>10.1f} {row['onnx_over_torch']:>6.2f} "
              f"{str(row['same_matches']):>12} {row['max_score_difference']:>12.2e}")
    print(json.dumps(rows))
    return rows


if __name__ == "__main__":
    main()
