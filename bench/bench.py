"""Inference (and training-step) timings of the zoo's matchers, end to end from keypoints and
descriptors to matches.

    python bench/bench.py                             # everything, into logs/bench/<timestamp>
    python bench/bench.py --inputs real --sizes 512 1024 --repeats 3   # pretrained comparison
    python bench/bench.py --inputs street --sizes 512 1024 --matchers dynamicglue kornia_lightglue
    python bench/bench.py --inputs random --allocator default   # synthetic inputs, one allocator

Two parts, chosen by ``--inputs`` (default ``street real``):

**Random-weight tables** (``street`` or ``random``): they measure the architecture. Method: one
process, a fixed thread count (``torch.set_num_threads``), matchers interleaved per size,
``--warmup`` untimed calls (they also absorb ``torch.compile``), then ``--repeats`` timed calls
per matcher (median, p10, p90). Weights are random (untrained): the timings are those of the
published sizes (9 layers, d = 256, 4 heads), not of trained models; for kornia's adaptive
LightGlue random weights make early stopping and pruning meaningless (its confidences are
arbitrary), so that row is only indicative. DynamicGlue runs as ``fast`` (the dense fast path
with the native C kernels of ``dg_plugin.native``: attention, graph formation, head), ``torch``
(the same fast path in PyTorch operators only, as on a machine without a C compiler),
``compiled`` (the layers through ``torch.compile``) and ``pyg`` (PyG's ``TransformerConv``, the
reference). ``street``: three frames of a ``dg_plugin.sim`` street scene at 1920x960 (SIFT finds
about 4900 keypoints there), 128-D RootSIFT from ``dg_plugin.features.extract``, the ``N``
strongest keypoints per image (as a detector's ``max_keypoints=N``; padded with the right stereo
view's strongest if a view has fewer), with static-scene projection labels for the training-step
loss. Every learned matcher, kornia's LightGlue included, gets ``input_dim=128`` (a linear
projection to d = 256). Rendered and extracted once into ``--cache`` (atomic write), so reruns
start at once. ``random``: ``dg_plugin.synthetic`` pairs with 256-D descriptors, cut or padded
to ``N``.

**Against the pretrained LightGlue** (``real``): DISK keypoints (the authors' weights) of real
photographs, an easy pair and a viewpoint change: with Debian's ``opencv-doc``, two frames of
``vtest.avi`` 0.2 s apart and ``graf1.png`` -> ``graf3.png``; otherwise (or ``--real-images
skimage``) scikit-image's motorcycle stereo pair and ``astronaut`` -> a fixed homography warp of
it. Upscaled to a longer side of 1280 px, DISK detects 4096 keypoints once (cached in
``--cache``), each size keeps the ``N`` strongest (fewer where a view has fewer: no padding, the
table gives the counts). Timed: the authors' LightGlue on DISK (``lightglue-disk``) in kornia
(always) and ours (``load_matcher("lightglue-disk")``, when the zoo has it), each in its shipped
adaptive mode (depth_confidence 0.95, width_confidence 0.99) and at full depth (both -1), with
its ``stop`` layer and keypoints kept; and DynamicGlue ``fast``: the shipped release model
``dynamicglue-disk`` (128-d, 5 layer pairs, docs/models/dynamicglue-disk.md) unless ``--dynamicglue-weights``
names other weights (``random``: the paper-size default architecture, random weights). A row
whose first call takes more than ``--slow-call-s`` gets at most ``--slow-repeats`` timed
calls. Ratios: LightGlue ms / DynamicGlue ms (kornia's LightGlue; > 1: DynamicGlue is faster).

Allocator (``--allocator``, default ``both``): the random-weight run in this process with
glibc's defaults, then a fresh process (the variables are read at start-up only) with
``MALLOC_MMAP_THRESHOLD_`` and ``MALLOC_TRIM_THRESHOLD_`` raised so freed memory stays in the
heap, for ``--tuned-matchers`` (default DynamicGlue and kornia's LightGlue, no training table,
no real inputs).

Peak memory (random-weight tables): the resident set size above the one before the call,
sampled every millisecond by a thread (``psutil``) during one extra, untimed call, after
``malloc_trim(0)`` has returned the allocator's cached free memory (else reused pages hide the
growth); on CUDA ``torch.cuda.max_memory_allocated``. CUDA, when present (and not
``--no-cuda``): the same inference table in fp32 and bf16 autocast, the training step and the
real inputs in fp32.

Outputs in ``--out``: ``bench.csv`` (``model, variant, device, threads, num_keypoints, median_ms,
p10_ms, p90_ms, peak_mem_mb, allocator``), ``train.csv`` (the same columns), ``real.csv``
(:data:`REAL_COLUMNS`: ``pair, image_set, model, variant, weights, ..., keypoints0,
keypoints1, repeats, median_ms, p10_ms, p90_ms, stop, kept, matches, allocator``), ``bench.md``
(tables; the random-weight ratio column is kornia LightGlue full depth's median over the row's
median at the same N, device and allocator: > 1 is faster), ``bench.png`` (log-log time against
keypoints, random-weight rows). Defaults skip SuperGlue, our LightGlue and kornia's adaptive
LightGlue at 4096 keypoints in the random-weight tables (``--skip``) and our pretrained
LightGlue at 4096 in the comparison (``--real-skip``) so that ``make bench`` fits in about 10
minutes on 2 idle cores.
"""

from __future__ import annotations

import argparse
import datetime
import os
import subprocess
import sys
from pathlib import Path

import torch

# The repo root (dg_plugin from a checkout) and this folder (the bench_* modules).
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(1, str(Path(__file__).resolve().parent))

from bench_inputs import (REAL_IMAGE_SETS, real_features, real_image_set,  # noqa: E402
                          street_features)
from bench_matchers import (DEFAULT_REAL_SKIP, DEFAULT_SKIP, MATCHERS, REAL_COLUMNS,  # noqa: E402
                            TUNED_MATCHERS, TUNED_SKIP)
from bench_timing import TUNED_ALLOCATOR_ENV, tuned_env_active, bench, bench_real  # noqa: E402
from bench_report import (read_csv, real_inputs_note, write_csv, write_markdown,  # noqa: E402
                          write_plot)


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
    parser.add_argument("--inputs", nargs="+", choices=("street", "random", "real"),
                        default=["street", "real"],
                        help="street / random (at most one): the random-weight tables of the "
                             "architecture, on SIFT (128-D RootSIFT) of rendered street frames "
                             "(every learned matcher with a 128 -> 256 input projection) or on "
                             "synthetic pairs with 256-D descriptors; real: the comparison with "
                             "the pretrained LightGlue on DISK keypoints of real photographs. "
                             "Default: street real")
    parser.add_argument("--cache", type=Path, default=Path("logs/bench/cache"),
                        help="folder of the cached street and real-photograph features")
    parser.add_argument("--real-images", choices=("auto",) + REAL_IMAGE_SETS, default="auto",
                        help="photographs of --inputs real: opencv (Debian's opencv-doc: "
                             "vtest.avi frames 0.2 s apart, graf1 -> graf3), skimage (its "
                             "bundled motorcycle stereo pair, astronaut and a homography warp), "
                             "auto: opencv when installed")
    parser.add_argument("--dynamicglue-weights", default="dynamicglue-disk",
                        help="--inputs real: DynamicGlue checkpoint, exported folder or zoo "
                             "name to load (input_dim 128); default the shipped release model; "
                             "'random': the paper-size architecture with random weights")
    parser.add_argument("--slow-call-s", type=float, default=3.0,
                        help="--inputs real: a row whose first call takes longer gets at most "
                             "--slow-repeats timed calls")
    parser.add_argument("--slow-repeats", type=int, default=3,
                        help="timed calls of the slow rows of --inputs real")
    parser.add_argument("--real-skip", nargs="*", default=list(DEFAULT_REAL_SKIP),
                        help="--inputs real: model:variant or model:variant@N entries to leave "
                             "out (models lightglue, kornia_lightglue: adaptive / full; "
                             "dynamicglue: fast); default: our LightGlue at 4096")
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
    args = parser.parse_args(argv)
    architecture = [inputs for inputs in args.inputs if inputs != "real"]
    if len(set(architecture)) > 1:
        parser.error("--inputs takes at most one of street and random")
    args.arch_inputs = architecture[0] if architecture else None
    args.real = "real" in args.inputs
    return args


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
    if args.allocator == "tuned" and not tuned_env_active():
        # glibc reads the MALLOC_* variables at start-up only: re-run in a fresh process.
        env = {**os.environ, **TUNED_ALLOCATOR_ENV}
        subprocess.run([sys.executable, __file__, *argv, "--out", str(out)], env=env,
                       check=True)
        return
    if args.arch_inputs == "street":
        street_features(args.cache)  # render and extract once, before any timing
    real_rows: list[dict] = []
    real_note = ""
    if args.real:
        image_set = real_image_set(args.real_images)
        print(f"bench.py: real photographs: the {image_set} set", flush=True)
        real_note = real_inputs_note(real_features(args.cache, image_set), args)  # before timing
    if args.allocator in ("default", "both") or tuned_env_active():
        if args.arch_inputs is not None:
            rows, train_rows = bench(args)
        if args.real:
            for device in ["cpu"] + (["cuda"] if torch.cuda.is_available()
                                     and not args.no_cuda else []):
                real_rows += bench_real(args, device)
    if args.allocator == "both" and args.arch_inputs is not None:
        tuned_out = out / "tuned"
        child_args = [*argv, "--allocator", "tuned", "--matchers", *args.tuned_matchers,
                      "--skip", *args.skip, *TUNED_SKIP, "--inputs", args.arch_inputs,
                      "--train-sizes", "--out", str(tuned_out)]  # later options win
        subprocess.run([sys.executable, __file__, *child_args],
                       env={**os.environ, **TUNED_ALLOCATOR_ENV}, check=True)
        rows += read_csv(tuned_out / "bench.csv")
        if (tuned_out / "train.csv").exists():
            train_rows += read_csv(tuned_out / "train.csv")
    written = []
    if args.arch_inputs is not None:
        write_csv(out / "bench.csv", rows)
        write_csv(out / "train.csv", train_rows)
        written += ["bench.csv", "train.csv"]
    if args.real:
        write_csv(out / "real.csv", real_rows, REAL_COLUMNS)
        written.append("real.csv")
    write_markdown(out / "bench.md", rows, train_rows, args, real_rows, real_note)
    written.append("bench.md")
    if rows:
        write_plot(out / "bench.png", rows)
        written.append("bench.png")
    print(f"wrote {', '.join(f'{out}/{name}' for name in written)}", flush=True)


if __name__ == "__main__":
    main()
