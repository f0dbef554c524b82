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
``dynamicglue-disk`` (128-d, 5 layer pairs, docs/models.md) unless ``--dynamicglue-weights``
names other weights (``random``: the paper-size default architecture, random weights). A row whose first call takes more than
``--slow-call-s`` gets at most ``--slow-repeats`` timed calls. Ratios: LightGlue ms /
DynamicGlue ms (kornia's LightGlue; > 1: DynamicGlue is faster).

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


def read_input_cache(path: Path) -> dict[str, np.ndarray] | None:
    """The arrays of an input cache file; None when it is missing or damaged (rebuilt then)."""
    if not path.exists():
        return None
    try:
        with np.load(path) as cached:
            return dict(cached)
    except (OSError, ValueError) as error:  # a damaged cache is rebuilt, not trusted
        print(f"bench.py: rebuilding unreadable input cache {path}: {error}", flush=True)
        return None


def street_features(cache_dir: Path) -> dict[str, np.ndarray]:
    """RootSIFT of the left (and, for padding, right) views of the street frames, with depth and
    poses; rendered and extracted once, then read from ``cache_dir`` (written atomically)."""
    path = street_cache_path(cache_dir)
    cached = read_input_cache(path)
    if cached is not None:
        return cached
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


# Real photographs (--inputs real) -----------------------------------------------------------

# Debian's opencv-doc: vtest.avi (a static camera over a street with walking people, 768x576,
# 10 fps) and graf1 / graf3 (a painted wall seen from two viewpoints, 800x640). Evaluation
# images, never used for training.
OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")
REAL_PAIRS = ("easy", "viewpoint")
REAL_IMAGE_SETS = ("opencv", "skimage")
DISK_DIM = 128
# Longer image side for DISK: at 1280 px it finds more than 4096 maxima (window 5, score > 0)
# in every view of both sets; the photographs are smaller, so they are upscaled.
REAL_LONGER_SIDE = 1280
REAL_MAX_KEYPOINTS = 4096  # detected once; each size keeps the N strongest
REAL_CACHE_VERSION = 1
EASY_INTERVAL_S = 0.2  # vtest.avi: two frames this far apart
EASY_FIRST_FRAME = 0
# The fallback viewpoint change: astronaut (512x512) warped by the homography taking its corners
# to these (strong foreshortening and about 13 degrees of rotation).
ASTRONAUT_WARPED_CORNERS = ((95, 30), (480, 120), (430, 395), (35, 485))


def real_image_set(choice: str = "auto") -> str:
    """``"opencv"`` when Debian's opencv-doc photographs are installed, else ``"skimage"``
    (``choice`` forces one; forcing ``"opencv"`` without them fails)."""
    available = all((OPENCV_DATA / name).is_file()
                    for name in ("vtest.avi", "graf1.png", "graf3.png"))
    if choice == "auto":
        return "opencv" if available else "skimage"
    if choice == "opencv" and not available:
        raise FileNotFoundError(f"--real-images opencv needs Debian's opencv-doc photographs in "
                                f"{OPENCV_DATA} (apt-get install opencv-doc); use skimage")
    if choice not in REAL_IMAGE_SETS:
        raise ValueError(f"real image set must be auto or one of {REAL_IMAGE_SETS}, got {choice!r}")
    return choice


def _video_frames(path: Path, first: int, interval_s: float
                  ) -> tuple[list[np.ndarray], list[float], list[int]]:
    """Two RGB frames of a video ``interval_s`` apart (rounded to whole frames), their times and
    indices."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    fps = capture.get(cv2.CAP_PROP_FPS)
    if not fps > 0:
        raise ValueError(f"{path}: the video reports no frame rate")
    indices = [first, first + max(1, round(interval_s * fps))]
    frames = []
    for index in range(indices[1] + 1):  # read in order: seeking is unreliable in some codecs
        ok, frame = capture.read()
        if not ok:
            raise ValueError(f"{path}: could not read frame {index}")
        if index in indices:
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    return frames, [index / fps for index in indices], indices


def real_photographs(image_set: str) -> dict[str, dict[str, Any]]:
    """``pair -> {"images": (rgb0, rgb1), "timestamps": (t0, t1), "names": (name0, name1)}`` of
    the easy pair and the viewpoint change; uint8 ``(H, W, 3)`` RGB."""
    import cv2

    def read_rgb(path: Path) -> np.ndarray:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise FileNotFoundError(f"cannot read {path}")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)

    if image_set == "opencv":
        frames, times, indices = _video_frames(OPENCV_DATA / "vtest.avi", EASY_FIRST_FRAME,
                                               EASY_INTERVAL_S)
        return {
            "easy": {"images": tuple(frames), "timestamps": tuple(times),
                     "names": tuple(f"vtest.avi frame {i} ({t:.1f} s)"
                                    for i, t in zip(indices, times))},
            # Not a sequence: no time between them (t0 = t1, as for a stereo pair).
            "viewpoint": {"images": (read_rgb(OPENCV_DATA / "graf1.png"),
                                     read_rgb(OPENCV_DATA / "graf3.png")),
                          "timestamps": (0.0, 0.0), "names": ("graf1.png", "graf3.png")}}
    import skimage.data

    data_dir = Path(skimage.data.__file__).parent
    astronaut = skimage.data.astronaut()
    height, width = astronaut.shape[:2]
    corners = np.float32([[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]])
    homography = cv2.getPerspectiveTransform(corners, np.float32(ASTRONAUT_WARPED_CORNERS))
    warped = cv2.warpPerspective(astronaut, homography, (width, height))
    return {
        "easy": {"images": (read_rgb(data_dir / "motorcycle_left.png"),
                            read_rgb(data_dir / "motorcycle_right.png")),
                 "timestamps": (0.0, 0.0),  # a stereo pair
                 "names": ("motorcycle_left.png", "motorcycle_right.png")},
        "viewpoint": {"images": (astronaut, warped), "timestamps": (0.0, 0.0),
                      "names": ("astronaut", "astronaut, fixed homography warp")}}


def _upscale(image: np.ndarray, longer_side: int) -> np.ndarray:
    import cv2

    height, width = image.shape[:2]
    scale = longer_side / max(height, width)
    return cv2.resize(image, (round(width * scale), round(height * scale)),
                      interpolation=cv2.INTER_LINEAR if scale > 1 else cv2.INTER_AREA)


def _disk_extractor() -> tuple[str, Callable[[np.ndarray], dict[str, np.ndarray]]]:
    """DISK through ``dg_plugin.extract`` when it offers ``features="disk"``, else kornia's DISK
    with the shipped weights; returns a name (part of the cache key) and
    ``rgb -> {keypoints, descriptors, scores}`` with the strongest first."""
    from dg_plugin import features as feature_module

    if "disk" in getattr(feature_module, "FEATURES", ()):
        import inspect

        # kornia's detection settings below, where extract takes them.
        accepted = inspect.signature(feature_module.extract).parameters
        options = {key: value for key, value in (("nms_window", 5), ("detection_threshold", 0.0))
                   if key in accepted}

        def extract_with_dg_plugin(image: np.ndarray) -> dict[str, np.ndarray]:
            out = feature_module.extract(image, features="disk",
                                         max_keypoints=REAL_MAX_KEYPOINTS, **options)
            scores = out["keypoint_scores"]
            order = torch.argsort(scores, descending=True, stable=True)
            return {"keypoints": out["keypoints"][order].numpy(),
                    "descriptors": out["descriptors"][order].numpy(),
                    "scores": scores[order].numpy()}
        return "dg-extract", extract_with_dg_plugin

    from kornia.feature import DISK

    from dg_plugin.weights import load_weights

    disk = DISK()
    disk.load_state_dict(load_weights("disk")["extractor"])
    disk.eval()

    def extract_with_kornia(image: np.ndarray) -> dict[str, np.ndarray]:
        tensor = torch.from_numpy(image).permute(2, 0, 1).float().div(255.0)[None]
        with torch.inference_mode():
            found = disk(tensor, n=REAL_MAX_KEYPOINTS, window_size=5, score_threshold=0.0,
                         pad_if_not_divisible=True)[0]
        order = torch.argsort(found.detection_scores, descending=True, stable=True)
        return {"keypoints": found.keypoints[order].numpy(),
                "descriptors": found.descriptors[order].numpy(),
                "scores": found.detection_scores[order].numpy()}
    return "kornia", extract_with_kornia


def real_cache_path(cache_dir: Path, image_set: str, extractor: str) -> Path:
    return cache_dir / (f"real_{image_set}_{REAL_LONGER_SIDE}px_disk{REAL_MAX_KEYPOINTS}_"
                        f"{extractor}_v{REAL_CACHE_VERSION}.npz")


def real_features(cache_dir: Path, image_set: str) -> dict[str, np.ndarray]:
    """DISK keypoints (strongest first), 128-D descriptors, image sizes, times and names of both
    views of both real pairs; extracted once, then read from ``cache_dir`` (atomic write).

    Keys: ``{keypoints,descriptors,scores,image_size,timestamp,name}_{pair}{side}`` and
    ``image_set``, ``extractor``.
    """
    from dg_plugin import features as feature_module

    extractor_name = "dg-extract" if "disk" in getattr(feature_module, "FEATURES", ()) else "kornia"
    path = real_cache_path(cache_dir, image_set, extractor_name)
    cached = read_input_cache(path)
    if cached is not None:
        return cached
    print(f"bench.py: DISK ({extractor_name}) on the {image_set} photographs at "
          f"{REAL_LONGER_SIDE} px (once; cached in {path})", flush=True)
    _, extract = _disk_extractor()
    arrays: dict[str, np.ndarray] = {"image_set": np.str_(image_set),
                                     "extractor": np.str_(extractor_name)}
    for pair, content in real_photographs(image_set).items():
        for side, image, timestamp, name in zip("01", content["images"], content["timestamps"],
                                                content["names"]):
            image = _upscale(image, REAL_LONGER_SIDE)
            for key, value in extract(image).items():
                arrays[f"{key}_{pair}{side}"] = value
            arrays[f"image_size_{pair}{side}"] = np.asarray(image.shape[1::-1], np.float32)
            arrays[f"timestamp_{pair}{side}"] = np.float64(timestamp)
            arrays[f"name_{pair}{side}"] = np.str_(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as handle:
        np.savez(handle, **arrays)
    return arrays


def make_real_pair(n: int, pair: str, features: dict[str, np.ndarray]) -> dict[str, Any]:
    """The ``n`` strongest DISK keypoints per view of real pair ``pair`` (fewer where the view
    has fewer: no padding), flat 0/1 layout, no intrinsics; ``t0 = t1`` unless a video."""
    if pair not in REAL_PAIRS:
        raise ValueError(f"real pair must be one of {REAL_PAIRS}, got {pair!r}")
    out: dict[str, Any] = {}
    for side in "01":
        out[f"keypoints{side}"] = torch.from_numpy(
            features[f"keypoints_{pair}{side}"][:n].astype(np.float32))
        out[f"descriptors{side}"] = torch.from_numpy(
            features[f"descriptors_{pair}{side}"][:n].astype(np.float32))
        out[f"image_size{side}"] = torch.from_numpy(features[f"image_size_{pair}{side}"])
        out[f"t{side}"] = torch.tensor(float(features[f"timestamp_{pair}{side}"]),
                                       dtype=torch.float64)
    return out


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
    return SIFT_DIM if args.arch_inputs == "street" else DESCRIPTOR_DIM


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
        pair = to_device(make_pair(n, 0, args.arch_inputs, args.cache), device)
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
        batch = to_device(collate_pairs([make_pair(n, index % (STREET_FRAMES - 1), args.arch_inputs,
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


# Against the pretrained LightGlue (--inputs real) -------------------------------------------

LIGHTGLUE_MODES = {"adaptive": dict(depth_confidence=0.95, width_confidence=0.99),  # shipped
                   "full": dict(depth_confidence=-1.0, width_confidence=-1.0)}
# model, variant: the pretrained LightGlue on DISK (ours through the zoo when it has it, and
# kornia's, the implementation users run) and DynamicGlue's native fast path.
REAL_MATCHERS = (("lightglue", "adaptive"), ("lightglue", "full"),
                 ("kornia_lightglue", "adaptive"), ("kornia_lightglue", "full"),
                 ("dynamicglue", "fast"))
REAL_REFERENCE = "kornia_lightglue"  # the LightGlue of the ratio columns
# Ours duplicates kornia's work with the same weights; at 4096 it would add about a minute to
# make bench (as in the random-weight tables, where it is skipped at 4096 too).
DEFAULT_REAL_SKIP = ("lightglue:adaptive@4096", "lightglue:full@4096")
REAL_COLUMNS = ("pair", "image_set", "model", "variant", "weights", "device", "threads",
                "num_keypoints", "keypoints0", "keypoints1", "repeats", "median_ms", "p10_ms",
                "p90_ms", "stop", "kept", "matches", "allocator")


def pretrained_kornia_lightglue(variant: str) -> torch.nn.Module:
    """``kornia.feature.LightGlue`` with the authors' DISK weights (``dg_plugin.weights``, no
    download) in mode ``variant`` (:data:`LIGHTGLUE_MODES`)."""
    from kornia.feature import LightGlue as KorniaLightGlue

    from dg_plugin.weights import load_weights

    matcher = KorniaLightGlue(features=None, input_dim=DISK_DIM, **LIGHTGLUE_MODES[variant])
    state_dict = load_weights("lightglue-disk")
    for layer in range(matcher.conf.n_layers):  # the renames of kornia's own loader
        for block in ("self_attn", "cross_attn"):
            state_dict = {key.replace(f"{block}.{layer}.", f"transformers.{layer}.{block}."):
                          value for key, value in state_dict.items()}
    # The checkpoint's scalar log_assignment.{i}.r (all 1) is used by no implementation.
    state_dict = {key: value for key, value in state_dict.items()
                  if not (key.startswith("log_assignment.") and key.endswith(".r"))}
    missing, unexpected = matcher.load_state_dict(state_dict, strict=False)
    buffers = {name for name, _ in matcher.named_buffers()}
    if unexpected or set(missing) - buffers:
        raise ValueError(f"lightglue-disk does not fit kornia's LightGlue: missing "
                         f"{sorted(set(missing) - buffers)}, unexpected {sorted(unexpected)}")
    return matcher.eval()


def pretrained_project_lightglue(variant: str) -> torch.nn.Module | None:
    """Our LightGlue with the authors' DISK weights from the zoo (``load_matcher(
    "lightglue-disk")``), or None while the zoo has no such entry."""
    from dg_plugin import load_matcher

    try:
        return load_matcher("lightglue-disk", **LIGHTGLUE_MODES[variant]).matcher
    except ValueError as error:
        if "lightglue-disk" not in str(error):
            raise
        return None


def build_dynamicglue(weights: str | None) -> tuple[torch.nn.Module, str]:
    """DynamicGlue (native fast path) at ``input_dim=128``: ``"random"`` / None = the default
    (paper-size) architecture with random weights, else those of a checkpoint / exported folder /
    zoo name (default ``dynamicglue-disk``); and a label of the weights."""
    if weights in (None, "random"):
        from dg_plugin.models.dynamicglue import DynamicGlue

        torch.manual_seed(0)
        return DynamicGlue(fast_path="fast", input_dim=DISK_DIM).eval(), "random"
    from dg_plugin import load_matcher

    matcher = load_matcher(weights, fast_path="fast").matcher
    if getattr(matcher, "input_dim", None) != DISK_DIM:
        raise ValueError(f"--dynamicglue-weights {weights}: the matcher takes descriptors of dim "
                         f"{getattr(matcher, 'input_dim', None)}, DISK's are {DISK_DIM}")
    return matcher.eval(), str(weights)


def build_real_matchers(args: argparse.Namespace) -> dict[
        tuple[str, str], tuple[torch.nn.Module, Callable[[dict], Any], str]]:
    """``(model, variant) -> (module, pair -> output, weights label)`` of
    :data:`REAL_MATCHERS`."""
    built: dict[tuple[str, str], tuple[torch.nn.Module, Callable[[dict], Any], str]] = {}
    for model, variant in REAL_MATCHERS:
        if f"{model}:{variant}" in args.real_skip:
            continue
        if model == "lightglue":
            matcher = pretrained_project_lightglue(variant)
            if matcher is None:
                print("bench.py: the zoo has no lightglue-disk yet; timing kornia's pretrained "
                      "LightGlue only", flush=True)
                continue
            built[model, variant] = (matcher, matcher, "lightglue-disk")
        elif model == "kornia_lightglue":
            matcher = pretrained_kornia_lightglue(variant)

            def run(pair: dict[str, Any], matcher: torch.nn.Module = matcher) -> Any:
                return matcher({f"image{side}": {
                    "keypoints": pair[f"keypoints{side}"][None],
                    "descriptors": pair[f"descriptors{side}"][None],
                    "image_size": pair[f"image_size{side}"][None]} for side in "01"})
            built[model, variant] = (matcher, run, "lightglue-disk")
        else:
            matcher, label = build_dynamicglue(args.dynamicglue_weights)
            built[model, variant] = (matcher, matcher, label)
    return built


def lightglue_diagnostics(out: dict[str, Any]) -> tuple[int | None, float | None]:
    """LightGlue's ``stop`` (layers run) and the mean over both images of the keypoints still in
    the last layer run (kornia: ``prune0/1``, ours: ``layers0/1``); None for other matchers."""
    if out.get("stop") is None:
        return None, None
    stop = int(torch.as_tensor(out["stop"]).max())
    for keys in (("prune0", "prune1"), ("layers0", "layers1")):
        if keys[0] in out:
            kept = []
            for key in keys:
                values = torch.as_tensor(out[key]).reshape(-1)
                # The survivors carry the largest count (every value when nothing is pruned).
                kept.append(int((values == values.max()).sum()) if values.numel() else 0)
            return stop, sum(kept) / 2
    return stop, None


def bench_real(args: argparse.Namespace, device: str = "cpu") -> list[dict[str, Any]]:
    """Median / p10 / p90 of the pretrained comparison on both real pairs at every size.

    Matchers are interleaved per (pair, N); a row whose first call took more than
    ``--slow-call-s`` gets at most ``--slow-repeats`` timed calls.
    """
    torch.set_num_threads(args.threads)
    image_set = real_image_set(args.real_images)
    features = real_features(args.cache, image_set)
    built = build_real_matchers(args)
    for module, _, _ in built.values():
        module.to(device)
    rows = []
    for pair_name in REAL_PAIRS:
        for n in args.sizes:
            pair = to_device(make_real_pair(n, pair_name, features), device)
            calls = {}
            for entry, (_, run, _) in built.items():
                if f"{entry[0]}:{entry[1]}@{n}" in args.real_skip:
                    continue

                def call(run: Callable[[dict], Any] = run) -> Any:
                    with torch.inference_mode():
                        out = run(pair)
                    _synchronize(device)
                    return out
                calls[entry] = call
            first_s: dict[tuple[str, str], float] = {}
            outputs: dict[tuple[str, str], Any] = {}
            times: dict[tuple[str, str], list[float]] = {entry: [] for entry in calls}
            rounds = [False] * args.warmup + [True] * args.repeats
            for index, timed in enumerate(rounds):
                for entry, call in calls.items():
                    slow = first_s.get(entry, 0.0) > args.slow_call_s
                    if timed and slow and len(times[entry]) >= args.slow_repeats:
                        continue
                    start = time.perf_counter()
                    outputs[entry] = call()
                    elapsed = time.perf_counter() - start
                    first_s.setdefault(entry, elapsed)
                    if timed:
                        times[entry].append(elapsed)
            for entry in calls:
                stop, kept = lightglue_diagnostics(outputs[entry])
                matches0 = torch.as_tensor(outputs[entry]["matches0"])
                row = {"pair": pair_name, "image_set": image_set, "model": entry[0],
                       "variant": entry[1], "weights": built[entry][2], "device": device,
                       "threads": torch.get_num_threads(), "num_keypoints": n,
                       "keypoints0": int(pair["keypoints0"].shape[0]),
                       "keypoints1": int(pair["keypoints1"].shape[0]),
                       "repeats": len(times[entry]), **summarize(times[entry]),
                       "stop": stop, "kept": kept, "matches": int((matches0 >= 0).sum()),
                       "allocator": "tuned" if _tuned_env_active() else "default"}
                rows.append(row)
                print(f"{pair_name:>9s} {row['model']:>16s} {row['variant']:>8s} N={n:5d} "
                      f"{row['median_ms']:9.1f} ms  [{row['p10_ms']:.1f}, {row['p90_ms']:.1f}]"
                      f"  stop={stop} kept={kept} matches={row['matches']}", flush=True)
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


def real_ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (pair, N, device): DynamicGlue's median, kornia's pretrained LightGlue's adaptive and
    full-depth medians and stops, and the ratios ``LightGlue ms / DynamicGlue ms`` (> 1:
    DynamicGlue is faster)."""
    by_key = {(r["pair"], r["num_keypoints"], r["device"], r["model"], r["variant"]): r
              for r in rows}
    ratios = []
    for pair, n, device in dict.fromkeys((r["pair"], r["num_keypoints"], r["device"])
                                         for r in rows):
        dynamicglue = by_key.get((pair, n, device, "dynamicglue", "fast"))
        if dynamicglue is None:
            continue
        entry = {"pair": pair, "num_keypoints": n, "device": device, "dynamicglue": dynamicglue}
        for variant in LIGHTGLUE_MODES:
            reference = by_key.get((pair, n, device, REAL_REFERENCE, variant))
            entry[variant] = reference
            entry[f"x_{variant}"] = (reference["median_ms"] / dynamicglue["median_ms"]
                                     if reference else None)
        ratios.append(entry)
    return ratios


def _ms(row: dict[str, Any] | None) -> str:
    if row is None:
        return "-"
    return f"{row['median_ms']:.1f} ({row['p10_ms']:.1f}-{row['p90_ms']:.1f})"


def _cell(value: Any, digits: int = 0) -> str:
    if value is None or value == "":
        return "-"
    return f"{float(value):.{digits}f}" if isinstance(value, float) else str(value)


def real_markdown(rows: list[dict[str, Any]], note: str) -> list[str]:
    """The section "Against the pretrained LightGlue (real DISK keypoints)" of ``bench.md``."""
    lines = ["## Against the pretrained LightGlue (real DISK keypoints)", "", note, "",
             "| pair | N | keypoints 0 / 1 | DynamicGlue fast ms (p10-p90) | LightGlue adaptive "
             "ms (p10-p90) | stop | kept | LightGlue full ms (p10-p90) | stop | x adaptive | "
             "x full |", "|" + "---|" * 11]
    for entry in real_ratios(rows):
        dynamicglue, adaptive, full = entry["dynamicglue"], entry["adaptive"], entry["full"]
        lines.append("| " + " | ".join([
            entry["pair"] + ("" if entry["device"] == "cpu" else f" ({entry['device']})"),
            str(entry["num_keypoints"]),
            f"{dynamicglue['keypoints0']} / {dynamicglue['keypoints1']}", _ms(dynamicglue),
            _ms(adaptive), _cell(adaptive and adaptive["stop"]),
            _cell(adaptive and adaptive["kept"]), _ms(full), _cell(full and full["stop"]),
            _cell(entry["x_adaptive"], 2), _cell(entry["x_full"], 2)]) + " |")
    lines += ["", "Every row (stop: layers run of 9; kept: keypoints per image in the last layer "
                  "run, mean of the two images; matches: mutual matches above the filter "
                  "threshold):", "",
              "| pair | model | variant | weights | N | keypoints 0 / 1 | repeats | median ms | "
              "p10 ms | p90 ms | stop | kept | matches |", "|" + "---|" * 13]
    for row in rows:
        lines.append("| " + " | ".join([
            row["pair"], row["model"], row["variant"] + ("" if row["device"] == "cpu"
                                                         else f" ({row['device']})"),
            row["weights"], str(row["num_keypoints"]),
            f"{row['keypoints0']} / {row['keypoints1']}", str(row["repeats"]),
            f"{row['median_ms']:.1f}", f"{row['p10_ms']:.1f}", f"{row['p90_ms']:.1f}",
            _cell(row["stop"]), _cell(row["kept"]), str(row["matches"])]) + " |")
    lines.append("")
    return lines


def real_inputs_note(features: dict[str, np.ndarray], args: argparse.Namespace) -> str:
    """What the real section measured: photographs, detector, weights, repeats."""
    pairs = "; ".join(f"{pair}: {features[f'name_{pair}0']} -> {features[f'name_{pair}1']}"
                      for pair in REAL_PAIRS)
    weights = ("random (its cost does not depend on them)"
               if args.dynamicglue_weights in (None, "random") else args.dynamicglue_weights)
    return (f"Photographs: {features['image_set']} set ({pairs}), upscaled to a longer side of "
            f"{REAL_LONGER_SIDE} px; DISK ({features['extractor']}, the authors' weights, "
            f"window 5, score > 0) detected up to {REAL_MAX_KEYPOINTS} keypoints once, the N "
            f"strongest per image are kept (a view with fewer keeps all: see 'keypoints'). "
            f"LightGlue: the authors' DISK weights (lightglue-disk), kornia's implementation for "
            f"the ratio columns, adaptive = the shipped depth_confidence 0.95 / width_confidence "
            f"0.99, full = both -1. DynamicGlue: native fast path, input_dim 128, weights "
            f"{weights}. Median of {args.repeats} interleaved repeats "
            f"after {args.warmup} warm-up(s); rows whose first call took more than "
            f"{args.slow_call_s:g} s: at most {args.slow_repeats} (see 'repeats'). "
            f"'x adaptive' / 'x full' = LightGlue ms / DynamicGlue ms (> 1: DynamicGlue is "
            f"faster).")


def write_markdown(path: Path, rows: list[dict], train_rows: list[dict],
                   args: argparse.Namespace, real_rows: list[dict] | None = None,
                   real_note: str = "") -> None:
    """``bench.md``: the random-weight tables of the architecture inputs (street / random) and,
    with real rows, the section against the pretrained LightGlue."""
    lines = [f"# Matcher benchmark ({datetime.datetime.now():%Y-%m-%d %H:%M})", "",
             f"torch {torch.__version__}, {args.threads} threads, {os.cpu_count()} CPUs visible, "
             f"OMP_WAIT_POLICY={os.environ.get('OMP_WAIT_POLICY', 'unset')}, "
             f"load average {' '.join(f'{v:.1f}' for v in os.getloadavg())} at the end.", ""]
    if rows or train_rows:
        lines += [
            "Random-weight tables: they measure the architecture, not trained models. "
            f"Median of {args.repeats} interleaved repeats after {args.warmup} warm-up(s). "
            "Random (untrained) weights at the published sizes (9 layers, d=256, 4 heads; "
            "SuperGlue 100 Sinkhorn iterations); kornia's adaptive LightGlue with random "
            "weights stops and prunes arbitrarily, so its row means little. "
            f"Inputs: {INPUT_NOTES[args.arch_inputs]} "
            "Peak MB: RSS above the pre-call RSS after malloc_trim (psutil, 1 ms sampling), "
            "CUDA: max_memory_allocated. 'x kornia LG full': kornia full-depth median / row "
            "median (> 1 is faster).", ""]
    for (device, allocator) in sorted({(r["device"], r["allocator"]) for r in rows}):
        lines += [f"## Inference, random weights, {device}, {allocator} allocator", ""]
        subset = [r for r in rows if r["device"] == device and r["allocator"] == allocator]
        lines += _markdown_table(subset, with_ratio=True)
        lines += ["", f"Growth per size step (median time ratio; linear = 2.0 per doubling) and "
                      f"peak memory per 1000 keypoints, {device}, {allocator} allocator:", ""]
        lines += growth_table(subset)
        lines.append("")
    for (device, allocator) in sorted({(r["device"], r["allocator"]) for r in train_rows}):
        lines += [f"## Training step, random weights (forward + loss + backward, batch of "
                  f"{args.train_batch} pairs), {device}, {allocator} allocator", ""]
        lines += _markdown_table([r for r in train_rows if r["device"] == device
                                  and r["allocator"] == allocator], with_ratio=False)
        lines.append("")
    if real_rows:
        lines += real_markdown(real_rows, real_note)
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


def write_csv(path: Path, rows: list[dict], columns: tuple[str, ...] = COLUMNS) -> None:
    """``rows`` as CSV with ``columns`` (floats with 3 decimals, None empty)."""
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: (f"{v:.3f}" if isinstance(v, float) else "" if v is None else v)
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


def read_real_csv(path: Path) -> list[dict]:
    """``real.csv`` back, with numbers as numbers (empty ``stop`` / ``kept``: None)."""
    rows = []
    with path.open() as handle:
        for row in csv.DictReader(handle):
            for key in ("threads", "num_keypoints", "keypoints0", "keypoints1", "repeats",
                        "matches"):
                row[key] = int(row[key])
            for key in ("median_ms", "p10_ms", "p90_ms"):
                row[key] = float(row[key])
            row["stop"] = int(row["stop"]) if row["stop"] else None
            row["kept"] = float(row["kept"]) if row["kept"] else None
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
    if args.arch_inputs == "street":
        street_features(args.cache)  # render and extract once, before any timing
    real_rows: list[dict] = []
    real_note = ""
    if args.real:
        image_set = real_image_set(args.real_images)
        print(f"bench.py: real photographs: the {image_set} set", flush=True)
        real_note = real_inputs_note(real_features(args.cache, image_set), args)  # before timing
    if args.allocator in ("default", "both") or _tuned_env_active():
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
