"""Metric depth for the pseudo-label pipeline: stereo SGBM, precomputed maps, or a renderer's truth.

Every depth map here is ``(H, W) float32`` z-depth in metres, NaN where there is none (never 0 or
inf). Three sources share one call signature, ``source(frame, K, baseline) -> (H, W)``, so the
label pipeline does not care where depth comes from:

- :class:`SGBMDepth` (the default): OpenCV semi-global block matching on the rectified pair
  ``frame.image_left`` / ``frame.image_right``, then ``z = f_x * baseline / disparity``.
- :class:`FolderDepth`: precomputed maps (e.g. IGEV-Stereo output) from a folder, ``.npy`` in
  metres or 16-bit ``.png`` divided by ``scale``.
- :class:`GroundTruthDepth`: ``frame.depth`` as given (a renderer's exact depth).

All three are plain dataclasses, so they pickle into spawned label workers.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np


def sanitize_depth(depth: Any) -> np.ndarray:
    """``(H, W)`` depth -> float32 with every non-finite or non-positive value set to NaN."""
    depth = np.array(depth, dtype=np.float32, copy=True)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got shape {depth.shape}")
    depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    return depth


# Stereo ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SGBMParams:
    """Parameters of ``cv2.StereoSGBM_create``, defaults tuned for ~VGA street scenes.

    Attributes:
        min_disparity: smallest disparity searched (pixels); 0 for a rectified pair with
            parallel optical axes.
        num_disparities: search range in pixels, a multiple of 16. The nearest measurable depth
            is ``f_x * baseline / (min_disparity + num_disparities)``; the leftmost
            ``num_disparities`` columns of the left image get no depth.
        block_size: odd matching window side (pixels); 5 keeps thin structures, larger is smoother.
        p1_factor, p2_factor: smoothness penalties ``P1 = p1_factor * block_size**2`` for
            disparity changes of 1, ``P2 = p2_factor * block_size**2`` for larger jumps (OpenCV's
            recommended 8 and 32 for one channel).
        disp12_max_diff: left-right consistency tolerance (pixels); rejects occlusions.
        uniqueness_ratio: the best cost must beat the second best by this percentage.
        speckle_window_size: connected components of fewer pixels are removed (0 disables).
        speckle_range: disparity spread allowed inside a component (OpenCV multiplies by 16).
        pre_filter_cap: clip of the x-derivative pre-filter.
        mode: ``"sgbm_3way"`` (fast, 5 directions), ``"sgbm"`` or ``"hh"`` (full 8 directions).
        max_disparity_step: pixels whose ``(2 edge_radius + 1)^2`` neighbourhood spans more than
            this many pixels of disparity (a depth discontinuity, where SGBM fattens the nearer
            surface) or touches an invalid pixel become NaN; None keeps them.
        edge_radius: neighbourhood radius of that test, pixels.
    """

    min_disparity: int = 0
    num_disparities: int = 128
    block_size: int = 5
    p1_factor: int = 8
    p2_factor: int = 32
    disp12_max_diff: int = 1
    uniqueness_ratio: int = 10
    speckle_window_size: int = 100
    speckle_range: int = 2
    pre_filter_cap: int = 63
    mode: str = "sgbm_3way"
    max_disparity_step: float | None = 1.0
    edge_radius: int = 1


_SGBM_MODES = {"sgbm": 0, "hh": 1, "sgbm_3way": 2, "hh4": 3}


def sgbm_disparity(left: np.ndarray, right: np.ndarray,
                   params: SGBMParams = SGBMParams()) -> np.ndarray:
    """Left-image disparity of a rectified pair with OpenCV SGBM.

    Args:
        left: ``(H, W)`` uint8 left image.
        right: ``(H, W)`` uint8 right image (camera translated by +baseline along x).

    Returns:
        ``(H, W)`` float32 disparity in pixels (``x_left - x_right``); NaN where SGBM marks the
        pixel invalid or the disparity is not positive.
    """
    import cv2

    left, right = np.asarray(left), np.asarray(right)
    if left.shape != right.shape or left.ndim != 2:
        raise ValueError(f"left {left.shape} and right {right.shape} must be the same (H, W)")
    if params.num_disparities <= 0 or params.num_disparities % 16:
        raise ValueError(f"num_disparities must be a positive multiple of 16, "
                         f"got {params.num_disparities}")
    if params.mode not in _SGBM_MODES:
        raise ValueError(f"unknown SGBM mode {params.mode!r}; valid: {', '.join(_SGBM_MODES)}")
    area = params.block_size ** 2
    matcher = cv2.StereoSGBM_create(
        minDisparity=params.min_disparity, numDisparities=params.num_disparities,
        blockSize=params.block_size, P1=params.p1_factor * area, P2=params.p2_factor * area,
        disp12MaxDiff=params.disp12_max_diff, uniquenessRatio=params.uniqueness_ratio,
        speckleWindowSize=params.speckle_window_size, speckleRange=params.speckle_range,
        preFilterCap=params.pre_filter_cap, mode=_SGBM_MODES[params.mode])
    raw = matcher.compute(np.ascontiguousarray(left, np.uint8),
                          np.ascontiguousarray(right, np.uint8))
    # SGBM returns fixed-point disparity * 16; invalid pixels are (min_disparity - 1) * 16.
    disparity = raw.astype(np.float32) / 16.0
    disparity[(raw < params.min_disparity * 16) | (disparity <= 0)] = np.nan
    if params.max_disparity_step is not None:
        disparity[disparity_edges(disparity, params.max_disparity_step, params.edge_radius)] = \
            np.nan
    return disparity


def disparity_edges(disparity: np.ndarray, max_step: float, radius: int = 1) -> np.ndarray:
    """``(H, W)`` bool: the neighbourhood (radius ``radius``) spans more than ``max_step`` pixels
    of disparity or holds a NaN. OpenCV's edge-aware WLS filter lives in opencv-contrib, which
    this project does not depend on, so discontinuities are rejected with a min/max filter."""
    import cv2

    kernel = np.ones((2 * radius + 1,) * 2, np.uint8)
    finite = np.isfinite(disparity)
    high = cv2.dilate(np.where(finite, disparity, np.inf).astype(np.float32), kernel)
    low = cv2.erode(np.where(finite, disparity, -np.inf).astype(np.float32), kernel)
    with np.errstate(invalid="ignore"):
        return ~((high - low) <= max_step)


def disparity_to_depth(disparity: np.ndarray, focal: float, baseline: float) -> np.ndarray:
    """``z = focal * baseline / disparity``; NaN where the disparity is NaN or not positive."""
    disparity = np.asarray(disparity, dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.float32(focal * baseline) / disparity
    return sanitize_depth(depth)


def stereo_depth(left: np.ndarray, right: np.ndarray, K: np.ndarray, baseline: float,
                 params: SGBMParams = SGBMParams()) -> np.ndarray:
    """Metric ``(H, W)`` depth of the left image of a rectified pair (SGBM, NaN = none)."""
    if baseline <= 0:
        raise ValueError(f"baseline must be positive (right camera at +x), got {baseline}")
    return disparity_to_depth(sgbm_disparity(left, right, params), float(K[0, 0]), baseline)


def warp_depth_left_to_right(depth_left: np.ndarray, focal: float, baseline: float
                             ) -> np.ndarray:
    """Forward-warp left depth into the right camera of a rectified pair.

    Each left pixel with depth ``z`` lands at ``x_right = x_left - focal * baseline / z`` on the
    same row, written into the two nearest columns (which closes one-pixel cracks where a surface
    is stretched in the right view); where several land on one pixel the nearest wins
    (z-buffer). Pixels the left camera does not see stay NaN.

    Returns:
        ``(H, W)`` float32 right-image depth, NaN = none.
    """
    depth_left = sanitize_depth(depth_left)
    height, width = depth_left.shape
    rows, cols = np.nonzero(np.isfinite(depth_left))
    z = depth_left[rows, cols]
    x_right = cols - focal * baseline / z
    out = np.full(height * width, np.inf, np.float32)
    for column in (np.floor(x_right), np.floor(x_right) + 1):
        inside = (column >= 0) & (column < width)
        flat = rows[inside] * width + column[inside].astype(np.int64)
        np.minimum.at(out, flat, z[inside])
    out[~np.isfinite(out)] = np.nan
    return out.reshape(height, width)


# Precomputed maps -----------------------------------------------------------------------------

def load_depth_file(path: str | Path, scale: float = 1000.0) -> np.ndarray:
    """Read one depth map: ``.npy`` (metres) or 16-bit ``.png`` (value / ``scale`` metres).

    ``scale`` is 1000 for millimetre PNGs (TUM, many RGB-D sets) and 256 for KITTI-style maps.
    0, negative and non-finite values become NaN.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"depth file {path} does not exist")
    if path.suffix == ".npy":
        return sanitize_depth(np.load(path, allow_pickle=False))
    if path.suffix == ".png":
        import cv2

        raw = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
        if raw is None or raw.dtype != np.uint16:
            raise ValueError(f"{path} is not a 16-bit single-channel PNG")
        return sanitize_depth(raw.astype(np.float32) / np.float32(scale))
    raise ValueError(f"depth file {path} must be .npy or .png, not {path.suffix!r}")


def save_depth_png(path: str | Path, depth: np.ndarray, scale: float = 1000.0) -> None:
    """Write depth as a 16-bit PNG (``round(depth * scale)``, NaN -> 0), the inverse of
    :func:`load_depth_file`; values beyond 65535 / scale metres are dropped (0)."""
    import cv2

    scaled = np.round(np.nan_to_num(np.asarray(depth, np.float64), nan=0.0) * scale)
    scaled[(scaled < 0) | (scaled > 65535)] = 0
    if not cv2.imwrite(str(path), scaled.astype(np.uint16)):
        raise OSError(f"could not write {path}")


# Sources --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SGBMDepth:
    """Depth from the frame's rectified stereo pair with :func:`stereo_depth`."""

    params: SGBMParams = SGBMParams()
    name: str = "sgbm"

    def __call__(self, frame: Any, K: np.ndarray, baseline: float) -> np.ndarray:
        if getattr(frame, "image_right", None) is None:
            raise ValueError(f"frame {frame.index} has no image_right for stereo depth")
        return stereo_depth(frame.image_left, frame.image_right, K, baseline, self.params)


@dataclass(frozen=True)
class GroundTruthDepth:
    """The frame's own ``depth`` (e.g. a renderer's exact z-depth), sanitised."""

    name: str = "gt"

    def __call__(self, frame: Any, K: np.ndarray, baseline: float) -> np.ndarray:
        if getattr(frame, "depth", None) is None:
            raise ValueError(f"frame {frame.index} has no depth map")
        return sanitize_depth(frame.depth)


@dataclass(frozen=True)
class FolderDepth:
    """Precomputed left-image depth maps, one file per frame.

    Attributes:
        root: the folder.
        pattern: file name from the frame, formatted with ``index`` (and ``timestamp``), e.g.
            ``"{index:06d}.npy"`` or ``"{index:06d}.png"``.
        scale: 16-bit PNG units per metre (see :func:`load_depth_file`).
    """

    root: str
    pattern: str = "{index:06d}.npy"
    scale: float = 1000.0
    name: str = "folder"

    def __call__(self, frame: Any, K: np.ndarray, baseline: float) -> np.ndarray:
        name = self.pattern.format(index=frame.index, timestamp=frame.timestamp)
        return load_depth_file(Path(self.root) / name, self.scale)


DEPTH_SOURCES = {"sgbm": SGBMDepth, "gt": GroundTruthDepth, "folder": FolderDepth}


def make_depth_source(name: str, **kwargs: Any) -> Any:
    """``"sgbm"`` / ``"gt"`` / ``"folder"`` (+ its fields) -> a depth source."""
    if name not in DEPTH_SOURCES:
        raise ValueError(f"unknown depth source {name!r}; valid: {', '.join(DEPTH_SOURCES)}")
    return DEPTH_SOURCES[name](**kwargs)
