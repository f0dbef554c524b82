"""Inference (and training-step) timings of the zoo's matchers, end to end from keypoints and
descriptors to matches.

    python bench/bench.py                                   # everything, into logs/bench/<timestamp>
    python bench/bench.py --sizes 512 1024 --repeats 3 --matchers dynamicglue kornia_lightglue
    python bench/bench.py --inputs random --allocator default   # synthetic inputs, one allocator

Method: one process, a fixed thread count (``torch.set_num_threads``), matchers interleaved per
size, ``--warmup`` untimed calls (they also absorb ``torch.compile``), then ``--repeats`` timed
calls per matcher (median, p10, p90). Weights are random (untrained): the timings are those of
the published sizes (9 layers, d = 256, 4 heads), not of trained models; for kornia's adaptive
LightGlue random weights make early stopping and pruning meaningless (its confidences are
arbitrary), so that row is only indicative. DynamicGlue runs as ``fast`` (the dense fast path
with the native C kernels of ``dg_plugin.native``: attention, graph formation, head), ``torch``
(the same fast path in PyTorch operators only, as on a machine without a C compiler),
``compiled`` (the layers through ``torch.compile``) and ``pyg`` (PyG's ``TransformerConv``, the
reference).

Inputs (``--inputs``): ``street`` (default): three frames of a ``dg_plugin.sim`` street scene at
1920x960 (SIFT finds about 4900 keypoints there), 128-D RootSIFT from
``dg_plugin.features.extract``, the ``N`` strongest keypoints per image (as a detector's
``max_keypoints=N``; padded with the right stereo view's strongest if a view has fewer), with
static-scene projection labels for the training-step loss. Every learned matcher, kornia's
LightGlue included, gets ``input_dim=128`` (a linear projection to d = 256). Rendered and
extracted once into ``--cache`` (atomic write), so reruns start at once. ``random``:
``dg_plugin.synthetic`` pairs with 256-D descriptors, cut or padded to ``N``.

Allocator (``--allocator``, default ``both``): the run in this process with glibc's defaults,
then a fresh process (the variables are read at start-up only) with ``MALLOC_MMAP_THRESHOLD_``
and ``MALLOC_TRIM_THRESHOLD_`` raised so freed memory stays in the heap, for
``--tuned-matchers`` (default DynamicGlue and kornia's LightGlue, no training table).

Peak memory: the resident set size above the one before the call, sampled every millisecond by a
thread (``psutil``) during one extra, untimed call, after ``malloc_trim(0)`` has returned the
allocator's cached free memory (else reused pages hide the growth); on CUDA
``torch.cuda.max_memory_allocated``. CUDA, when present (and not ``--no-cuda``): the same
inference table in fp32 and bf16 autocast, and the training step in fp32.

Outputs in ``--out``: ``bench.csv`` (``model, variant, device, threads, num_keypoints, median_ms,
p10_ms, p90_ms, peak_mem_mb, allocator``), ``train.csv`` (the same columns), ``bench.md``
(tables; the ratio column is kornia LightGlue full depth's median over the row's median at the
same N, device and allocator: > 1 is faster), ``bench.png`` (log-log time against keypoints).
Defaults skip SuperGlue, our LightGlue and kornia's adaptive LightGlue at 4096 keypoints
(``--skip``) so that ``make bench`` fits in about 10 minutes on 2 idle cores.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import csv
import datetime
import math
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
import psutil
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repo root, as for bench/*.py

from dg_plugin.batching import collate_pairs  # noqa: E402
from dg_plugin.io import atomic_open  # noqa: E402
from dg_plugin.synthetic import SceneConfig, generate_pair  # noqa: E402

DESCRIPTOR_DIM = 256  # every matcher's node width (the published size)
SIFT_DIM = 128
# Street frames large enough for SIFT to find more than 4096 keypoints per image (about 4900 at
# this size, 2700 at 1280x640); three consecutive frames at 10 Hz give the pairs (0, 1), (1, 2).
STREET_SEED, STREET_FRAMES, STREET_SIZE, STREET_FOCAL = 0, 3, (1920, 960), 1200.0
STREET_CACHE_VERSION = 1
# glibc: keep freed memory in the heap instead of returning it to the OS after every large free.
# 32 MiB is the largest mmap threshold glibc accepts on 64-bit (larger values are ignored).
TUNED_ALLOCATOR_ENV = {"MALLOC_MMAP_THRESHOLD_": str(32 * 1024 * 1024),
                       "MALLOC_TRIM_THRESHOLD_": str(8 * 1024 ** 3)}
MATCHERS = ("dynamicglue", "lightglue", "kornia_lightglue", "superglue", "mnn")
VARIANTS = {"dynamicglue": ("fast", "torch", "compiled", "pyg"), "lightglue": ("full",),
            "kornia_lightglue": ("full", "adaptive"), "superglue": ("default",),
            "mnn": ("default",)}
TRAIN_MATCHERS = (("dynamicglue", "fast"), ("dynamicglue", "pyg"), ("lightglue", "full"))
# The slowest entries at 4096 (SuperGlue about a minute per call on 2 cores); kornia's LightGlue at
# full depth, the reference of the ratio column, stays.
DEFAULT_SKIP = ("superglue:default@4096", "lightglue:full@4096", "kornia_lightglue:adaptive@4096")
# The tuned-allocator rerun times these by default (the whole zoo twice would not fit 10 min).
TUNED_MATCHERS = ("dynamicglue", "kornia_lightglue")
# ... and not these variants (the reference and compiled paths are not what the allocator is
# about, and the rerun must keep make bench near 10 minutes).
TUNED_SKIP = ("dynamicglue:compiled", "dynamicglue:pyg", "kornia_lightglue:adaptive")
COLUMNS = ("model", "variant", "device", "threads", "num_keypoints", "median_ms", "p10_ms",
           "p90_ms", "peak_mem_mb", "allocator")


# Inputs -------------------------------------------------------------------------------------

def _resize_side(pair: dict[str, Any], side: str, n: int, rng: np.random.Generator) -> None:
    """Keep the first ``n`` keypoints of one image or pad with random ones (unmatchable)."""
    other = "1" if side == "0" else "0"
    count = pair[f"keypoints{side}"].shape[0]
    if count >= n:
        for key in ("keypoints", "descriptors", "gt_matches", "moving"):
            pair[f"{key}{side}"] = pair[f"{key}{side}"][:n]
        # Matches into the dropped keypoints of this side become non-matchable.
        gt_other = pair[f"gt_matches{other}"]
        pair[f"gt_matches{other}"] = torch.where(gt_other >= n, torch.full_like(gt_other, -1),
                                                 gt_other)
        return
    extra = n - count
    size = pair[f"image_size{side}"].numpy()
    keypoints = torch.from_numpy(rng.uniform(0, size - 1e-3, (extra, 2))).float()
    descriptors = torch.nn.functional.normalize(
        torch.from_numpy(rng.standard_normal((extra, DESCRIPTOR_DIM))).float(), dim=1)
    pair[f"keypoints{side}"] = torch.cat([pair[f"keypoints{side}"], keypoints])
    pair[f"descriptors{side}"] = torch.cat([pair[f"descriptors{side}"], descriptors])
    pair[f"gt_matches{side}"] = torch.cat([pair[f"gt_matches{side}"],
                                           torch.full((extra,), -1, dtype=torch.long)])
    pair[f"moving{side}"] = torch.cat([pair[f"moving{side}"], torch.zeros(extra, dtype=bool)])


def make_random_pair(n: int, index: int = 0) -> dict[str, Any]:
    """A temporal synthetic pair with exactly ``n`` keypoints per image (module docstring)."""
    # About 0.8 keypoints per 3D point are seen per image (plus 20 % extras) in these scenes.
    cfg = SceneConfig(num_points=int(n * 1.3), num_points_jitter=0.0, stereo_fraction=0.0,
                      descriptor_dim=DESCRIPTOR_DIM)
    pair = generate_pair(0, "test", index, cfg)
    pair.pop("name")
    rng = np.random.default_rng(index)
    for side in "01":
        _resize_side(pair, side, n, rng)
    return pair


def street_cache_path(cache_dir: Path) -> Path:
    width, height = STREET_SIZE
    return cache_dir / (f"street_seed{STREET_SEED}_{width}x{height}_{STREET_FRAMES}frames_sift"
                        f"_v{STREET_CACHE_VERSION}.npz")


def street_features(cache_dir: Path) -> dict[str, np.ndarray]:
    """RootSIFT of the left (and, for padding, right) views of the street frames, with depth and
    poses; rendered and extracted once, then read from ``cache_dir`` (written atomically)."""
    path = street_cache_path(cache_dir)
    if path.exists():
        try:
            with np.load(path) as cached:
                return dict(cached)
        except (OSError, ValueError) as error:  # a damaged cache is rebuilt, not trusted
            print(f"bench.py: rebuilding unreadable input cache {path}: {error}", flush=True)
    from dg_plugin.features import extract
    from dg_plugin.sim import StreetConfig, render_sequence

    print(f"bench.py: rendering {STREET_FRAMES} street frames {STREET_SIZE} and extracting "
          f"SIFT (once; cached in {path})", flush=True)
    seq = render_sequence(StreetConfig(seed=STREET_SEED, num_frames=STREET_FRAMES,
                                       image_size=STREET_SIZE, focal_length=STREET_FOCAL))
    arrays: dict[str, np.ndarray] = {"K": seq.K.astype(np.float64),
                                     "image_size": np.asarray(STREET_SIZE, np.float32)}
    for index in range(STREET_FRAMES):
        frame = seq.frame(index)
        for view, image in (("left", frame.image_left), ("right", frame.image_right)):
            features = extract(image, "sift", max_keypoints=None)  # strongest first
            arrays[f"keypoints_{view}{index}"] = features["keypoints"].numpy()
            arrays[f"descriptors_{view}{index}"] = features["descriptors"].numpy()
        arrays[f"depth{index}"] = frame.depth.astype(np.float32)
        arrays[f"T_world_cam{index}"] = frame.T_world_cam
        arrays[f"timestamp{index}"] = np.float64(frame.timestamp)
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **arrays)
    return arrays


def _street_side(features: dict[str, np.ndarray], frame: int, n: int
                 ) -> tuple[np.ndarray, np.ndarray, int]:
    """The ``n`` strongest left-view keypoints of ``frame`` (a detector's ``max_keypoints=n``),
    padded with the strongest right-view ones when the left view has fewer; and the count of
    left-view keypoints used."""
    keypoints = features[f"keypoints_left{frame}"][:n]
    descriptors = features[f"descriptors_left{frame}"][:n]
    real = keypoints.shape[0]
    if real < n:
        keypoints = np.concatenate([keypoints, features[f"keypoints_right{frame}"][:n - real]])
        descriptors = np.concatenate([descriptors,
                                      features[f"descriptors_right{frame}"][:n - real]])
    if keypoints.shape[0] < n:
        raise ValueError(f"the street frames have {keypoints.shape[0]} SIFT keypoints in frame "
                         f"{frame}, fewer than the {n} asked for; use --inputs random")
    return keypoints, descriptors, real


def make_street_pair(n: int, index: int, cache_dir: Path) -> dict[str, Any]:
    """Frames ``(index, index + 1)`` of the street sequence, ``n`` SIFT keypoints per image,
    128-D RootSIFT, with static-scene projection labels (for the training-step loss)."""
    from dg_plugin.labels.projection import project_labels

    features = street_features(cache_dir)
    if not 0 <= index < STREET_FRAMES - 1:
        raise ValueError(f"street pair index {index} out of range 0..{STREET_FRAMES - 2}")
    K = features["K"]
    size = tuple(int(v) for v in features["image_size"])
    pair: dict[str, Any] = {}
    sides = []
    for side, frame in (("0", index), ("1", index + 1)):
        keypoints, descriptors, real = _street_side(features, frame, n)
        sides.append((keypoints, real, frame))
        pair[f"keypoints{side}"] = torch.from_numpy(keypoints.astype(np.float32))
        pair[f"descriptors{side}"] = torch.from_numpy(descriptors.astype(np.float32))
        pair[f"image_size{side}"] = torch.tensor(size, dtype=torch.float32)
        pair[f"K{side}"] = torch.from_numpy(K.astype(np.float32))
        pair[f"t{side}"] = torch.tensor(float(features[f"timestamp{frame}"]), dtype=torch.float64)
        pair[f"moving{side}"] = torch.zeros(n, dtype=torch.bool)
    (keypoints0, real0, frame0), (keypoints1, real1, frame1) = sides
    T_0to1 = np.linalg.inv(features[f"T_world_cam{frame1}"]) @ features[f"T_world_cam{frame0}"]
    gt0, gt1 = project_labels(keypoints0[:real0], keypoints1[:real1], features[f"depth{frame0}"],
                              features[f"depth{frame1}"], K, K, T_0to1, size, size)
    # Padding (right-view) keypoints are not labelled.
    pair["gt_matches0"] = torch.from_numpy(np.concatenate([gt0, np.full(n - real0, -2)])).long()
    pair["gt_matches1"] = torch.from_numpy(np.concatenate([gt1, np.full(n - real1, -2)])).long()
    pair["T_0to1"] = torch.from_numpy(T_0to1.astype(np.float32))
    return pair


def make_pair(n: int, index: int = 0, inputs: str = "street",
              cache_dir: Path = Path("logs/bench/cache")) -> dict[str, Any]:
    """A pair with ``n`` keypoints per image: ``inputs`` ``"street"`` (rendered frames, SIFT,
    D = 128) or ``"random"`` (:func:`make_random_pair`, D = 256)."""
    if inputs == "street":
        return make_street_pair(n, index, cache_dir)
    if inputs == "random":
        return make_random_pair(n, index)
    raise ValueError(f"inputs must be 'street' or 'random', got {inputs!r}")


def to_device(data: Any, device: str) -> Any:
    if isinstance(data, torch.Tensor):
        return data.to(device)
    if isinstance(data, dict):
        return {key: to_device(value, device) for key, value in data.items()}
    return data


# Matchers -----------------------------------------------------------------------------------

def build_matcher(model: str, variant: str, input_dim: int = DESCRIPTOR_DIM
                  ) -> tuple[torch.nn.Module, Callable[[dict], Any]]:
    """The matcher at its published default size (``d = 256``) and a function ``pair -> output``.

    ``input_dim`` other than 256 gives the learned matchers (kornia's LightGlue included) their
    linear input projection ``input_dim -> 256``.
    """
    torch.manual_seed(0)
    projection = None if input_dim == DESCRIPTOR_DIM else input_dim
    if model == "dynamicglue":
        from dg_plugin import native
        from dg_plugin.models.dynamicglue import DynamicGlue
        matcher = DynamicGlue(fast_path="fast" if variant == "torch" else variant,
                              input_dim=projection)
        if variant != "torch":
            return matcher, matcher

        def run_without_kernels(pair: dict[str, Any]) -> Any:
            with native.disabled():
                return matcher(pair)
        return matcher, run_without_kernels
    if model == "lightglue":
        from dg_plugin.models.lightglue import LightGlue
        matcher = LightGlue(depth_confidence=-1.0, width_confidence=-1.0, input_dim=projection)
        return matcher, matcher
    if model == "kornia_lightglue":
        from kornia.feature import LightGlue as KorniaLightGlue
        adaptive = {"full": dict(depth_confidence=-1.0, width_confidence=-1.0),
                    "adaptive": {}}[variant]
        # features=None builds random weights and downloads nothing (tests/test_lightglue.py).
        matcher = KorniaLightGlue(features=None, input_dim=input_dim, **adaptive)

        def run(pair: dict[str, Any]) -> Any:
            return matcher({f"image{side}": {
                "keypoints": pair[f"keypoints{side}"][None],
                "descriptors": pair[f"descriptors{side}"][None],
                "image_size": pair[f"image_size{side}"][None]} for side in "01"})
        return matcher, run
    if model == "superglue":
        from dg_plugin.models.superglue import SuperGlue
        matcher = SuperGlue(input_dim=projection)
        return matcher, matcher
    if model == "mnn":
        from dg_plugin.models.mnn import MutualNearestNeighbor
        matcher = MutualNearestNeighbor()
        return matcher, matcher
    raise ValueError(f"unknown matcher {model!r}; choose from {MATCHERS}")


# Measurement --------------------------------------------------------------------------------

def _synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _release_free_memory() -> None:
    """Give glibc's cached free memory back to the OS, so the next call's growth shows in RSS."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


def peak_memory_mb(call: Callable[[], Any], device: str) -> float:
    """Peak memory of one call above the memory before it (module docstring)."""
    if device.startswith("cuda"):
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        call()
        torch.cuda.synchronize()
        return (torch.cuda.max_memory_allocated() - before) / 2 ** 20
    process = psutil.Process()
    _release_free_memory()
    before = process.memory_info().rss
    peak = [before]
    done = threading.Event()

    def sample() -> None:
        while not done.is_set():
            peak[0] = max(peak[0], process.memory_info().rss)
            time.sleep(0.001)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        call()
    finally:
        done.set()
        sampler.join()
    return (max(peak[0], process.memory_info().rss) - before) / 2 ** 20


def summarize(times_s: list[float]) -> dict[str, float]:
    values = np.asarray(times_s) * 1e3
    return {"median_ms": float(np.median(values)), "p10_ms": float(np.percentile(values, 10)),
            "p90_ms": float(np.percentile(values, 90))}


def _autocast(device: str, precision: str):
    if precision == "bf16":
        return torch.autocast(device_type=device.split(":")[0], dtype=torch.bfloat16)
    return contextlib.nullcontext()


def input_dim(args: argparse.Namespace) -> int:
    return SIFT_DIM if args.inputs == "street" else DESCRIPTOR_DIM


def skipped(args: argparse.Namespace, model: str, variant: str, n: int | None = None) -> bool:
    """``--skip`` entries ``model:variant`` (every size) or ``model:variant@N``."""
    return (f"{model}:{variant}" in args.skip
            or (n is not None and f"{model}:{variant}@{n}" in args.skip))


def bench_inference(args: argparse.Namespace, device: str, precision: str,
                    allocator: str) -> list[dict[str, Any]]:
    """Median / p10 / p90 / peak memory of every (matcher, variant) at every size."""
    entries = [(model, variant) for model in args.matchers for variant in VARIANTS[model]
               if not skipped(args, model, variant)]
    built = {}
    for model, variant in entries:
        matcher, run = build_matcher(model, variant, input_dim(args))
        built[model, variant] = (matcher.to(device).eval(), run)
    rows = []
    for n in args.sizes:
        pair = to_device(make_pair(n, 0, args.inputs, args.cache), device)
        calls = {}
        for entry, (matcher, run) in built.items():
            if skipped(args, *entry, n):
                continue
            def call(run=run) -> Any:
                with torch.inference_mode(), _autocast(device, precision):
                    out = run(pair)
                _synchronize(device)
                return out
            calls[entry] = call
        for _ in range(args.warmup):
            for call in calls.values():
                call()
        times: dict[tuple[str, str], list[float]] = {entry: [] for entry in calls}
        for _ in range(args.repeats):  # interleaved: every matcher once per round
            for entry, call in calls.items():
                start = time.perf_counter()
                call()
                times[entry].append(time.perf_counter() - start)
        for entry, call in calls.items():
            row = {"model": entry[0], "variant": entry[1] + ("+bf16" if precision == "bf16"
                                                             else ""),
                   "device": device, "threads": torch.get_num_threads(), "num_keypoints": n,
                   **summarize(times[entry]), "peak_mem_mb": peak_memory_mb(call, device),
                   "allocator": allocator}
            rows.append(row)
            print(f"{row['model']:>17s} {row['variant']:>10s} {device:>5s} N={n:5d} "
                  f"{row['median_ms']:9.1f} ms  [{row['p10_ms']:.1f}, {row['p90_ms']:.1f}]  "
                  f"{row['peak_mem_mb']:8.1f} MB", flush=True)
    return rows


def bench_training(args: argparse.Namespace, device: str, allocator: str
                   ) -> list[dict[str, Any]]:
    """Forward + loss + backward of a batch of ``--train-batch`` pairs."""
    rows = []
    matchers = [(m, v) for m, v in TRAIN_MATCHERS
                if m in args.matchers and f"{m}:{v}" not in args.skip]
    built = {}
    for model, variant in matchers:
        matcher, _ = build_matcher(model, variant, input_dim(args))
        built[model, variant] = matcher.to(device).train()
    for n in args.train_sizes:
        batch = to_device(collate_pairs([make_pair(n, index % (STREET_FRAMES - 1), args.inputs,
                                                   args.cache)
                                         for index in range(args.train_batch)]), device)
        calls = {}
        for entry, matcher in built.items():
            def step(matcher=matcher) -> None:
                matcher.zero_grad(set_to_none=True)
                loss = matcher.loss(matcher(batch), batch)[0]
                loss.backward()
                _synchronize(device)
            calls[entry] = step
        for _ in range(args.warmup):
            for step in calls.values():
                step()
        times: dict[tuple[str, str], list[float]] = {entry: [] for entry in calls}
        for _ in range(args.repeats):
            for entry, step in calls.items():
                start = time.perf_counter()
                step()
                times[entry].append(time.perf_counter() - start)
        for entry, step in calls.items():
            row = {"model": entry[0], "variant": entry[1], "device": device,
                   "threads": torch.get_num_threads(), "num_keypoints": n,
                   "batch": args.train_batch, **summarize(times[entry]),
                   "peak_mem_mb": peak_memory_mb(step, device), "allocator": allocator}
            rows.append(row)
            print(f"train {row['model']:>11s} {row['variant']:>5s} {device:>5s} N={n:5d} "
                  f"B={args.train_batch} {row['median_ms']:9.1f} ms", flush=True)
    return rows


# Reports ------------------------------------------------------------------------------------

def _markdown_table(rows: list[dict[str, Any]], with_ratio: bool) -> list[str]:
    header = ["model", "variant", "N", "median ms", "p10 ms", "p90 ms", "peak MB"]
    if with_ratio:
        header.append("x kornia LG full")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    # bf16 rows are compared with kornia's bf16 row, fp32 rows with its fp32 row.
    reference = {(r["device"], r["num_keypoints"], r["variant"].endswith("bf16")): r["median_ms"]
                 for r in rows
                 if r["model"] == "kornia_lightglue" and r["variant"].startswith("full")}
    for row in sorted(rows, key=lambda r: (r["num_keypoints"], r["median_ms"])):
        cells = [row["model"], row["variant"], str(row["num_keypoints"]),
                 f"{row['median_ms']:.1f}", f"{row['p10_ms']:.1f}", f"{row['p90_ms']:.1f}",
                 f"{row['peak_mem_mb']:.0f}"]
        if with_ratio:
            ref = reference.get((row["device"], row["num_keypoints"],
                                 row["variant"].endswith("bf16")))
            cells.append(f"{ref / row['median_ms']:.2f}" if ref else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


INPUT_NOTES = {
    "street": (f"street frames rendered by dg_plugin.sim ({STREET_SIZE[0]}x{STREET_SIZE[1]}, "
               "seed 0, consecutive frames at 10 Hz), OpenCV SIFT with 128-D RootSIFT "
               "(dg_plugin.features.extract), the N strongest keypoints per image (padded with "
               "the right view's strongest where the left view has fewer); D=128 for every "
               "matcher, the learned ones (kornia's LightGlue included) with their linear "
               "input projection 128 -> 256, so the layers run at d=256."),
    "random": "dg_plugin.synthetic temporal pairs cut or padded to N keypoints per image, D=256.",
}


def growth_table(rows: list[dict[str, Any]]) -> list[str]:
    """Median time ratio between consecutive sizes, and peak MB per 1000 keypoints, per matcher."""
    series: dict[tuple[str, str], dict[int, dict]] = {}
    for row in rows:
        series.setdefault((row["model"], row["variant"]), {})[row["num_keypoints"]] = row
    sizes = sorted({row["num_keypoints"] for row in rows})
    steps = list(zip(sizes, sizes[1:]))
    header = (["model", "variant"] + [f"time {b}/{a}" for a, b in steps]
              + [f"peak MB/1k kp at {n}" for n in sizes])
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for (model, variant), by_size in sorted(series.items()):
        cells = [model, variant]
        for a, b in steps:
            cells.append(f"{by_size[b]['median_ms'] / by_size[a]['median_ms']:.2f}"
                         if a in by_size and b in by_size else "-")
        for n in sizes:
            cells.append(f"{by_size[n]['peak_mem_mb'] / n * 1000:.0f}" if n in by_size else "-")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def write_markdown(path: Path, rows: list[dict], train_rows: list[dict],
                   args: argparse.Namespace) -> None:
    lines = [f"# Matcher benchmark ({datetime.datetime.now():%Y-%m-%d %H:%M})", "",
             f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs visible, "
             f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
             f"load average {' '.join(f'{v:.1f}' for v in os.getloadavg())} at the end, "
             f"median of {args.repeats} interleaved repeats after {args.warmup} warm-up(s). "
             "Random (untrained) weights at the published sizes (9 layers, d=256, 4 heads; "
             "SuperGlue 100 Sinkhorn iterations); kornia's adaptive LightGlue with random "
             "weights stops and prunes arbitrarily, so its row means little. "
             f"Inputs: {INPUT_NOTES[args.inputs]} "
             "Peak MB: RSS above the pre-call RSS after malloc_trim (psutil, 1 ms sampling), CUDA: "
             "max_memory_allocated. 'x kornia LG full': kornia full-depth median / row median "
             "(> 1 is faster).", ""]
    for (device, allocator) in sorted({(r["device"], r["allocator"]) for r in rows}):
        lines += [f"## Inference, {device}, {allocator} allocator", ""]
        subset = [r for r in rows if r["device"] == device and r["allocator"] == allocator]
        lines += _markdown_table(subset, with_ratio=True)
        lines += ["", f"Growth per size step (median time ratio; linear = 2.0 per doubling) and "
                      f"peak memory per 1000 keypoints, {device}, {allocator} allocator:", ""]
        lines += growth_table(subset)
        lines.append("")
    for (device, allocator) in sorted({(r["device"], r["allocator"]) for r in train_rows}):
        lines += [f"## Training step (forward + loss + backward, batch of "
                  f"{args.train_batch} pairs), {device}, {allocator} allocator", ""]
        lines += _markdown_table([r for r in train_rows if r["device"] == device
                                  and r["allocator"] == allocator], with_ratio=False)
        lines.append("")
    path.write_text("\n".join(lines))


def _series(rows: list[dict]) -> dict[str, list[tuple[int, float]]]:
    series: dict[str, list[tuple[int, float]]] = {}
    for row in rows:
        label = f"{row['model']} {row['variant']} ({row['device']}, {row['allocator']})"
        series.setdefault(label, []).append((row["num_keypoints"], row["median_ms"]))
    return {label: sorted(points) for label, points in series.items()}


def write_plot(path: Path, rows: list[dict]) -> None:
    """Log-log median time against keypoints; matplotlib when installed, else OpenCV drawing."""
    series = _series(rows)
    if not series:
        return
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        _write_plot_cv2(path, series)
        return
    figure, axis = plt.subplots(figsize=(8, 5.5))
    for label, points in series.items():
        axis.plot(*zip(*points), marker="o", label=label)
    axis.set_xscale("log", base=2)
    axis.set_yscale("log")
    axis.set_xlabel("keypoints per image")
    axis.set_ylabel("median forward time (ms)")
    axis.grid(True, which="both", alpha=0.3)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def _write_plot_cv2(path: Path, series: dict[str, list[tuple[int, float]]]) -> None:
    import cv2
    width, height, left, right, top, bottom = 1100, 700, 90, 380, 30, 60
    image = np.full((height, width, 3), 255, np.uint8)
    xs = [math.log2(x) for points in series.values() for x, _ in points]
    ys = [math.log10(max(y, 1e-3)) for points in series.values() for _, y in points]
    x_low, x_high = min(xs) - 0.2, max(xs) + 0.2
    y_low, y_high = math.floor(min(ys)), math.ceil(max(ys))

    def to_pixel(x: float, y: float) -> tuple[int, int]:
        u = left + (math.log2(x) - x_low) / max(x_high - x_low, 1e-9) * (width - left - right)
        v = (height - bottom - (math.log10(max(y, 1e-3)) - y_low) / max(y_high - y_low, 1e-9)
             * (height - top - bottom))
        return int(round(u)), int(round(v))

    font = cv2.FONT_HERSHEY_SIMPLEX
    for decade in range(y_low, y_high + 1):
        _, v = to_pixel(2 ** x_low, 10 ** decade)
        cv2.line(image, (left, v), (width - right, v), (220, 220, 220), 1)
        cv2.putText(image, f"1e{decade} ms", (5, v + 5), font, 0.45, (0, 0, 0), 1)
    for x in sorted({x for points in series.values() for x, _ in points}):
        u, _ = to_pixel(x, 10 ** y_low)
        cv2.line(image, (u, top), (u, height - bottom), (220, 220, 220), 1)
        cv2.putText(image, str(x), (u - 15, height - bottom + 20), font, 0.45, (0, 0, 0), 1)
    cv2.putText(image, "keypoints per image (log2)", (left + 200, height - 15), font, 0.55,
                (0, 0, 0), 1)
    colours = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
               (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
               (0, 0, 0), (174, 199, 232), (255, 187, 120), (152, 223, 138), (255, 152, 150),
               (197, 176, 213), (196, 156, 148), (219, 219, 141)]
    for index, (label, points) in enumerate(series.items()):
        colour = colours[index % len(colours)][::-1]  # RGB -> BGR
        pixels = [to_pixel(x, y) for x, y in points]
        for a, b in zip(pixels, pixels[1:]):
            cv2.line(image, a, b, colour, 2, cv2.LINE_AA)
        for p in pixels:
            cv2.circle(image, p, 4, colour, -1, cv2.LINE_AA)
        y_text = top + 20 + 22 * index
        cv2.line(image, (width - right + 15, y_text - 4), (width - right + 40, y_text - 4),
                 colour, 3)
        cv2.putText(image, label, (width - right + 45, y_text), font, 0.42, (0, 0, 0), 1)
    cv2.imwrite(str(path), image)


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.3f}" if isinstance(v, float) else v)
                             for k, v in row.items()})


def read_csv(path: Path) -> list[dict]:
    rows = []
    with path.open() as handle:
        for row in csv.DictReader(handle):
            for key in ("threads", "num_keypoints"):
                row[key] = int(row[key])
            for key in ("median_ms", "p10_ms", "p90_ms", "peak_mem_mb"):
                row[key] = float(row[key])
            rows.append(row)
    return rows


# Entry point --------------------------------------------------------------------------------

def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[512, 1024, 2048, 4096],
                        help="keypoints per image (N = M); none: only the training table")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per matcher")
    parser.add_argument("--warmup", type=int, default=1, help="untimed calls per matcher")
    parser.add_argument("--threads", type=int, default=2, help="torch.set_num_threads")
    parser.add_argument("--matchers", nargs="+", default=list(MATCHERS), choices=MATCHERS)
    parser.add_argument("--skip", nargs="*", default=list(DEFAULT_SKIP),
                        help="model:variant entries to leave out at every size, or "
                             "model:variant@N at one size (default: SuperGlue, our LightGlue "
                             "and kornia's adaptive LightGlue at 4096, to fit 10 minutes)")
    parser.add_argument("--inputs", choices=("street", "random"), default="street",
                        help="street: SIFT (128-D RootSIFT) of rendered street frames, every "
                             "learned matcher with a 128 -> 256 input projection; random: "
                             "synthetic points pairs with 256-D descriptors")
    parser.add_argument("--cache", type=Path, default=Path("logs/bench/cache"),
                        help="folder of the cached street features")
    parser.add_argument("--train-sizes", type=int, nargs="*", default=[512, 1024],
                        help="keypoints per image of the training-step table; none to skip")
    parser.add_argument("--train-batch", type=int, default=2, help="pairs per training batch")
    parser.add_argument("--allocator", choices=("default", "tuned", "both"), default="both",
                        help="tuned: run with glibc's mmap / trim thresholds raised (a fresh "
                             "process); both: default, then a tuned rerun of --tuned-matchers")
    parser.add_argument("--tuned-matchers", nargs="+", default=list(TUNED_MATCHERS),
                        choices=MATCHERS, help="matchers of the tuned rerun of --allocator both")
    parser.add_argument("--omp-wait-policy", choices=("inherit", "passive", "active"),
                        default="inherit",
                        help="OpenMP threads between parallel regions: passive (sleep) or "
                             "active (spin); set in a fresh process. On a machine shared with "
                             "other jobs spinning threads made a DynamicGlue layer 10x slower "
                             "(docs/benchmark.md)")
    parser.add_argument("--no-cuda", action="store_true", help="skip CUDA even when present")
    parser.add_argument("--out", type=Path, default=None,
                        help="run folder, default logs/bench/<timestamp>")
    return parser.parse_args(argv)


def _tuned_env_active() -> bool:
    return all(os.environ.get(key) == value for key, value in TUNED_ALLOCATOR_ENV.items())


def bench(args: argparse.Namespace) -> tuple[list[dict], list[dict]]:
    """Run the benchmark in this process (its allocator is whatever the environment set)."""
    torch.set_num_threads(args.threads)
    allocator = "tuned" if _tuned_env_active() else "default"
    rows, train_rows = [], []
    runs = [("cpu", "fp32")]
    if torch.cuda.is_available() and not args.no_cuda:
        runs += [("cuda", "fp32"), ("cuda", "bf16")]
    for device, precision in runs:
        rows += bench_inference(args, device, precision, allocator)
    for device in ["cpu"] + (["cuda"] if len(runs) > 1 else []):
        if args.train_sizes:
            train_rows += bench_training(args, device, allocator)
    return rows, train_rows


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    args = parse_args(argv)
    out = args.out or Path("logs/bench") / datetime.datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    train_rows: list[dict] = []
    policy = args.omp_wait_policy.upper()
    if args.omp_wait_policy != "inherit" and os.environ.get("OMP_WAIT_POLICY") != policy:
        # OpenMP reads the variable when it starts, before torch is imported: a fresh process.
        subprocess.run([sys.executable, __file__, *argv],
                       env={**os.environ, "OMP_WAIT_POLICY": policy}, check=True)
        return
    if args.allocator == "tuned" and not _tuned_env_active():
        # glibc reads the MALLOC_* variables at start-up only: re-run in a fresh process.
        env = {**os.environ, **TUNED_ALLOCATOR_ENV}
        subprocess.run([sys.executable, __file__, *argv, "--out", str(out)], env=env,
                       check=True)
        return
    if args.inputs == "street":
        street_features(args.cache)  # render and extract once, before any timing
    if args.allocator in ("default", "both") or _tuned_env_active():
        rows, train_rows = bench(args)
    if args.allocator == "both":
        tuned_out = out / "tuned"
        child_args = [*argv, "--allocator", "tuned", "--matchers", *args.tuned_matchers,
                      "--skip", *args.skip, *TUNED_SKIP,
                      "--train-sizes", "--out", str(tuned_out)]  # later options win
        subprocess.run([sys.executable, __file__, *child_args],
                       env={**os.environ, **TUNED_ALLOCATOR_ENV}, check=True)
        rows += read_csv(tuned_out / "bench.csv")
        if (tuned_out / "train.csv").exists():
            train_rows += read_csv(tuned_out / "train.csv")
    write_csv(out / "bench.csv", rows)
    write_csv(out / "train.csv", train_rows)
    write_markdown(out / "bench.md", rows, train_rows, args)
    write_plot(out / "bench.png", rows)
    print(f"wrote {out}/bench.csv, train.csv, bench.md, bench.png", flush=True)


if __name__ == "__main__":
    main()
