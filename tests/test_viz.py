"""python -m dg_plugin.viz: label colours at keypoint pixels, matcher lines, moving outlines."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from dg_plugin import viz
from dg_plugin.labels import save_npz_atomic

WIDTH, HEIGHT = 120, 80


def _pair_file(folder: Path, moving_box: tuple[int, int, int, int] | None = None) -> Path:
    """A temporal label file over a fake sequence folder (left/, instance/, instances.json)."""
    rng = np.random.default_rng(0)
    for sub in ("left", "instance"):
        (folder / "seq" / sub).mkdir(parents=True)
    for index in (0, 1):
        image = rng.integers(0, 100, (HEIGHT, WIDTH), dtype=np.uint8)  # dark: no false yellow
        cv2.imwrite(str(folder / "seq" / "left" / f"{index:06d}.png"), image)
        instance = np.zeros((HEIGHT, WIDTH), np.uint16)
        if moving_box is not None:
            x0, y0, x1, y1 = moving_box
            instance[y0:y1, x0:x1] = 7
        cv2.imwrite(str(folder / "seq" / "instance" / f"{index:06d}.png"), instance)
    (folder / "seq" / "instances.json").write_text(json.dumps(
        [{"id": 7, "cls": "car", "is_moving": True, "boxes": []}]))
    eye = np.eye(3)
    arrays = {
        # keypoint 0 <-> 0 matched, 1 non-matchable, 2 unlabelled (both images)
        "keypoints0": np.array([[20.0, 30.0], [50.0, 60.0], [90.0, 15.0]], np.float32),
        "keypoints1": np.array([[40.0, 30.0], [70.0, 50.0], [10.0, 70.0]], np.float32),
        "descriptors0": eye.astype(np.float32), "descriptors1": eye.astype(np.float32),
        "gt_matches0": np.array([0, -1, -2]), "gt_matches1": np.array([0, -1, -2]),
        "image_size0": np.array([WIDTH, HEIGHT]), "image_size1": np.array([WIDTH, HEIGHT]),
        "t0": np.array(0.0), "t1": np.array(0.1), "K0": np.eye(3), "K1": np.eye(3),
        "image_path0": np.array(str(folder / "seq" / "left" / "000000.png")),
        "image_path1": np.array(str(folder / "seq" / "left" / "000001.png")),
        "pair_kind": np.array("temporal"),
    }
    path = folder / "temporal_000000_000001.npz"
    save_npz_atomic(path, arrays)
    return path


def _bgr(image: np.ndarray, x: float, y: float) -> tuple[int, ...]:
    return tuple(int(v) for v in image[int(round(y)), int(round(x))])


def test_keypoint_pixels_carry_their_label_colour(tmp_path):
    out = tmp_path / "pair.png"
    viz.main([str(_pair_file(tmp_path)), "--out", str(out)])
    image = cv2.imread(str(out), cv2.IMREAD_COLOR)
    assert image.shape == (HEIGHT, 2 * WIDTH + viz.GAP, 3)
    offset = WIDTH + viz.GAP
    yellow, red, grey = (0, 255, 255), (0, 0, 255), (160, 160, 160)  # BGR
    assert _bgr(image, 20, 30) == yellow
    assert _bgr(image, 40 + offset, 30) == yellow
    assert _bgr(image, 50, 60) == red and _bgr(image, 70 + offset, 50) == red
    assert _bgr(image, 90, 15) == grey and _bgr(image, 10 + offset, 70) == grey
    # Away from every keypoint the image stays grey-level (dark, R = G = B).
    b, g, r = _bgr(image, 5, 5)
    assert b == g == r < 100


def test_matcher_predictions_are_drawn_as_lines(tmp_path):
    out = tmp_path / "pair.png"
    viz.main([str(_pair_file(tmp_path)), "--matcher", "mnn", "--out", str(out)])
    image = cv2.imread(str(out), cv2.IMREAD_COLOR)
    # The identity descriptors make MNN match 0 <-> 0, which the label confirms: a green line
    # along y = 30 from x = 20 to 40 + offset.
    middle = (20 + 40 + WIDTH + viz.GAP) // 2
    b, g, r = _bgr(image, middle, 30)
    assert g > 150 and b < 60 and r < 60


def test_moving_instances_are_outlined(tmp_path):
    out = tmp_path / "pair.png"
    viz.visualize(_pair_file(tmp_path, moving_box=(60, 10, 100, 40)), out)
    image = cv2.imread(str(out), cv2.IMREAD_COLOR).astype(int)
    magenta = (np.abs(image - np.array(viz.MOVING_OUTLINE)).sum(-1) < 30)
    assert magenta[:, :WIDTH].any() and magenta[:, WIDTH + viz.GAP:].any()
    rows, cols = np.nonzero(magenta[:, :WIDTH])
    assert 58 <= cols.min() and cols.max() <= 101 and 8 <= rows.min() and rows.max() <= 41
