"""Pictures of VO runs drawn with OpenCV (matplotlib is not a dependency).

- :func:`draw_trajectories`: one top-view panel per sequence, ground truth against the aligned
  estimate, lost frames marked, with a metre scale bar.
- :func:`draw_rpe`: RPE translation error (%) against sub-trajectory length, one line per
  sequence, with labelled axes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from dg_plugin.io import write_atomic

GT_COLOR = (60, 160, 60)  # BGR
EST_COLOR = (40, 40, 220)
LOST_COLOR = (0, 160, 255)
PALETTE = [(220, 120, 40), (40, 40, 220), (60, 160, 60), (160, 60, 160), (0, 160, 255),
           (120, 120, 0), (90, 90, 90), (200, 0, 120)]


def _text(image: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.45,
          color: tuple[int, int, int] = (0, 0, 0)) -> None:
    import cv2

    cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _save_png(path: str | Path, image: np.ndarray) -> None:
    import cv2

    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"PNG encoding failed for {path}")
    write_atomic(path, encoded.tobytes())


def _panel(name: str, ground_truth: np.ndarray, estimate: np.ndarray, lost: Sequence[int],
           size: int, plane: tuple[int, int]) -> np.ndarray:
    import cv2

    panel = np.full((size, size, 3), 255, np.uint8)
    _text(panel, name, (8, 18), 0.5)
    tracks = [t[:, list(plane)] for t in (ground_truth, estimate)]
    finite = np.concatenate([t[np.isfinite(t).all(1)] for t in tracks])
    if len(finite) == 0:
        _text(panel, "no poses", (8, size // 2))
        return panel
    low, high = finite.min(0), finite.max(0)
    span = max(float((high - low).max()), 1.0)
    margin = 30
    metres_to_px = (size - 2 * margin) / span
    centre = (low + high) / 2

    def to_px(xy: np.ndarray) -> np.ndarray:
        # Image rows grow downwards: the second coordinate (e.g. world y, left) points up.
        u = (xy[:, 0] - centre[0]) * metres_to_px + size / 2
        v = size / 2 - (xy[:, 1] - centre[1]) * metres_to_px
        return np.stack([u, v], 1)

    for track, color in zip(tracks, (GT_COLOR, EST_COLOR)):
        ok = np.isfinite(track).all(1)
        pixels = np.rint(to_px(track[ok])).astype(np.int32)
        if len(pixels) > 1:
            cv2.polylines(panel, [pixels.reshape(-1, 1, 2)], False, color, 2, cv2.LINE_AA)
        if len(pixels):
            cv2.circle(panel, tuple(int(v) for v in pixels[0]), 4, color, -1)
    for index in lost:
        if np.isfinite(tracks[1][index]).all():
            u, v = np.rint(to_px(tracks[1][index][None])[0]).astype(int)
            cv2.drawMarker(panel, (int(u), int(v)), LOST_COLOR, cv2.MARKER_TILTED_CROSS, 9, 2)
    bar_m = float(10 ** np.floor(np.log10(span / 2)))
    bar_px = int(round(bar_m * metres_to_px))
    cv2.line(panel, (margin, size - 15), (margin + bar_px, size - 15), (0, 0, 0), 2)
    _text(panel, f"{bar_m:g} m", (margin + bar_px + 6, size - 10))
    return panel


def draw_trajectories(path: str | Path, runs: Mapping[str, tuple[np.ndarray, np.ndarray,
                                                                   Sequence[int]]],
                      plane: tuple[int, int] = (0, 1), panel_size: int = 420,
                      columns: int = 3) -> None:
    """Top views, one panel per sequence.

    Args:
        path: the PNG to write (atomically).
        runs: ``name -> (ground truth (N, 3), aligned estimate (N, 3), lost frame indices)``;
            NaN positions are skipped.
        plane: the world axes drawn (x right, y up in the picture): (0, 1) for z-up worlds.
        panel_size: pixels per panel side.
        columns: panels per row.
    """
    import cv2

    panels = [_panel(name, np.asarray(gt, float), np.asarray(est, float), lost, panel_size,
                     plane) for name, (gt, est, lost) in runs.items()]
    if not panels:
        panels = [np.full((panel_size, panel_size, 3), 255, np.uint8)]
    columns = max(1, min(columns, len(panels)))
    rows = -(-len(panels) // columns)
    blank = np.full_like(panels[0], 255)
    panels += [blank] * (rows * columns - len(panels))
    grid = np.vstack([np.hstack(panels[r * columns:(r + 1) * columns]) for r in range(rows)])
    legend = np.full((28, grid.shape[1], 3), 255, np.uint8)
    for k, (label, color) in enumerate((("ground truth", GT_COLOR), ("estimate (4-DoF aligned)",
                                                                     EST_COLOR),
                                        ("tracking lost", LOST_COLOR))):
        x = 10 + 230 * k
        cv2.line(legend, (x, 14), (x + 30, 14), color, 3)
        _text(legend, label, (x + 36, 19))
    _save_png(path, np.vstack([legend, grid]))


def draw_rpe(path: str | Path, curves: Mapping[str, Mapping[str, Mapping[str, float | None]]],
             size: tuple[int, int] = (640, 420)) -> None:
    """RPE translation error (%) against sub-trajectory length (m).

    Args:
        path: the PNG to write (atomically).
        curves: ``name -> {length: {"translation_pct": value or None, ...}}`` (the output of
            :func:`dg_plugin.vo.metrics.rpe`); lengths without pairs are skipped.
        size: (W, H) pixels.
    """
    import cv2

    width, height = size
    image = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 170, 20, 45
    points = {name: [(float(length), float(v["translation_pct"])) for length, v in rpe.items()
                     if v.get("translation_pct") is not None] for name, rpe in curves.items()}
    values = [p for pts in points.values() for p in pts]
    x_max = max([p[0] for p in values], default=1.0) * 1.05
    y_max = max([p[1] for p in values], default=1.0) * 1.15 or 1.0

    def to_px(x: float, y: float) -> tuple[int, int]:
        return (int(round(left + x / x_max * (width - left - right))),
                int(round(height - bottom - y / y_max * (height - top - bottom))))

    cv2.rectangle(image, to_px(0, y_max), to_px(x_max, 0), (0, 0, 0), 1)
    for k in range(6):
        x, y = x_max * k / 5, y_max * k / 5
        u, v = to_px(x, 0)
        cv2.line(image, (u, v), (u, v + 4), (0, 0, 0), 1)
        _text(image, f"{x:.0f}", (u - 8, v + 18), 0.4)
        u, v = to_px(0, y)
        cv2.line(image, (u - 4, v), (u, v), (0, 0, 0), 1)
        _text(image, f"{y:.2f}", (u - 44, v + 4), 0.4)
    _text(image, "sub-trajectory length (m)", (width // 2 - 120, height - 6))
    _text(image, "RPE translation (%)", (6, 14))
    for k, (name, pts) in enumerate(points.items()):
        color = PALETTE[k % len(PALETTE)]
        pixels = np.array([to_px(x, y) for x, y in sorted(pts)], np.int32)
        if len(pixels) > 1:
            cv2.polylines(image, [pixels.reshape(-1, 1, 2)], False, color, 2, cv2.LINE_AA)
        for u, v in pixels:
            cv2.circle(image, (int(u), int(v)), 4, color, -1)
        y_legend = top + 10 + 20 * k
        cv2.line(image, (width - right + 10, y_legend), (width - right + 35, y_legend), color, 3)
        _text(image, name[:18], (width - right + 40, y_legend + 5), 0.4)
    _save_png(path, image)


__all__ = ["draw_trajectories", "draw_rpe"]
