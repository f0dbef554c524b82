"""Draw a label file: ``python -m dg_plugin.viz pair.npz [--matcher mnn] --out pair.png``.

The two images side by side (image 0 left), keypoints coloured by their label (yellow:
label-matched, red: non-matchable, grey: unlabelled), truly moving instances outlined in
magenta (contours of the instance masks), and optionally the predictions of a zoo matcher
(``--matcher mnn``) or a checkpoint (``--ckpt run/checkpoints/last.ckpt``) as lines: green
where the label agrees, blue where it disagrees, light grey from an unlabelled keypoint.

:func:`draw_predictions` draws a matcher's output instead of the labels (matched keypoints
yellow, unmatched red, lines by correctness); ``callbacks/match_visualizer.py`` uses it.

Images and instance masks are found from the file's ``image_path0/1`` (a street sequence
folder: ``<seq>/left/000012.png`` has its mask at ``<seq>/instance/000012.png``, its instances
in ``<seq>/instances.json``); ``--image0`` / ``--image1`` override the images.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Sequence

import numpy as np

# BGR, as OpenCV draws.
MATCHED = (0, 255, 255)
NON_MATCHABLE = (0, 0, 255)
UNLABELLED = (160, 160, 160)
MOVING_OUTLINE = (255, 0, 255)
CORRECT_LINE = (0, 200, 0)
WRONG_LINE = (255, 120, 0)
UNKNOWN_LINE = (200, 200, 200)
GAP = 10  # pixels between the two images


def _read_gray(path: str | Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if image is None:
        raise FileNotFoundError(f"could not read image {path}")
    return image


def _moving_mask(image_path: str, pair_kind: str) -> np.ndarray | None:
    """``(H, W)`` bool: pixels of truly moving instances of a left street image, or None."""
    import cv2

    path = Path(image_path)
    if pair_kind == "stereo" and path.parent.name == "right":
        return None  # Δt = 0: nothing moves, and the right view has no mask
    mask_path = path.parent.parent / "instance" / path.name
    info_path = path.parent.parent / "instances.json"
    if not mask_path.is_file() or not info_path.is_file() or pair_kind == "stereo":
        return None
    instance = cv2.imread(str(mask_path), cv2.IMREAD_UNCHANGED)
    if instance is None:
        raise FileNotFoundError(f"could not read instance mask {mask_path}")
    moving = [item["id"] for item in json.loads(info_path.read_text()) if item["is_moving"]]
    return np.isin(instance, moving)



def _side_by_side(image0: np.ndarray, image1: np.ndarray) -> tuple[np.ndarray, tuple]:
    """A white BGR canvas with the two grey images ``GAP`` apart, and each image's (x, y) shift."""
    height = max(image0.shape[0], image1.shape[0])
    offset = image0.shape[1] + GAP
    canvas = np.full((height, offset + image1.shape[1], 3), 255, np.uint8)
    canvas[:image0.shape[0], :image0.shape[1]] = image0[..., None]
    canvas[:image1.shape[0], offset:] = image1[..., None]
    return canvas, (np.zeros(2), np.array([offset, 0.0]))


def _outline(canvas: np.ndarray, mask: np.ndarray, shift: np.ndarray) -> None:
    """Draw the outer contours of ``mask`` (bool, image pixels) shifted by ``shift`` in place."""
    import cv2

    if not mask.any():
        return
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL,
                                   cv2.CHAIN_APPROX_SIMPLE)
    contours = [c + shift.astype(np.int32) for c in contours]
    cv2.drawContours(canvas, contours, -1, MOVING_OUTLINE, 2, cv2.LINE_AA)

def draw_pair(image0: np.ndarray, image1: np.ndarray, keypoints0: np.ndarray,
              keypoints1: np.ndarray, gt_matches0: np.ndarray, gt_matches1: np.ndarray,
              moving_mask0: np.ndarray | None = None, moving_mask1: np.ndarray | None = None,
              matches: np.ndarray | None = None) -> np.ndarray:
    """The picture as ``(H, W0 + GAP + W1, 3)`` uint8 BGR.

    Args:
        image0, image1: ``(H, W)`` uint8 grey.
        keypoints0, keypoints1: ``(N, 2)`` / ``(M, 2)`` pixels (x, y).
        gt_matches0, gt_matches1: labels, ``>= 0`` matched, -1 non-matchable, -2 unlabelled.
        moving_mask0, moving_mask1: ``(H, W)`` bool, outlined.
        matches: ``(K, 2)`` predicted index pairs (into keypoints0, keypoints1), drawn as lines.
    """
    import cv2

    canvas, shifts = _side_by_side(image0, image1)
    for mask, shift in zip((moving_mask0, moving_mask1), shifts):
        if mask is not None:
            _outline(canvas, mask, shift)
    if matches is not None:
        for i, j in np.asarray(matches, np.int64).reshape(-1, 2):
            colour = (UNKNOWN_LINE if gt_matches0[i] == -2 else
                      CORRECT_LINE if gt_matches0[i] == j else WRONG_LINE)
            start = tuple(int(v) for v in np.round(keypoints0[i]))
            end = tuple(int(v) for v in np.round(keypoints1[j] + shifts[1]))
            cv2.line(canvas, start, end, colour, 1, cv2.LINE_AA)
    # Matched last, so a label-matched keypoint is never hidden by another colour.
    for labels_value, colour in ((-2, UNLABELLED), (-1, NON_MATCHABLE), (0, MATCHED)):
        for keypoints, labels, shift in zip((keypoints0, keypoints1), (gt_matches0, gt_matches1),
                                            shifts):
            selected = labels >= 0 if labels_value == 0 else labels == labels_value
            for x, y in np.round(np.asarray(keypoints)[selected] + shift).astype(int):
                cv2.circle(canvas, (int(x), int(y)), 2, colour, -1)
    return canvas


def moving_mask(image_path: str | None, pair_kind: str = "temporal") -> np.ndarray | None:
    """``(H, W)`` bool pixels of truly moving instances of a street image, or None (no masks)."""
    if not image_path:
        return None
    return _moving_mask(str(image_path), pair_kind)


def read_gray_or_blank(image_path: str | None, image_size: Sequence[float]) -> np.ndarray:
    """The grey image at ``image_path``; a mid-grey canvas of ``image_size`` (W, H) without one
    (synthetic data has keypoints but no pixels)."""
    if image_path:
        return _read_gray(image_path)
    width, height = (max(int(round(float(v))), 1) for v in image_size)
    return np.full((height, width), 96, np.uint8)


def draw_predictions(image0: np.ndarray, image1: np.ndarray, keypoints0: np.ndarray,
                     keypoints1: np.ndarray, matches: np.ndarray,
                     correct: np.ndarray | None = None,
                     moving_mask0: np.ndarray | None = None,
                     moving_mask1: np.ndarray | None = None,
                     moving0: np.ndarray | None = None,
                     moving1: np.ndarray | None = None) -> np.ndarray:
    """A matcher's output as ``(H, W0 + GAP + W1, 3)`` uint8 BGR, as in the paper's figures.

    Keypoints the matcher matched are yellow, the others red; match lines are green where
    ``correct`` says so, blue where not, light grey where unknown. Ground-truth moving instances
    are outlined in magenta from their masks; without masks, keypoints flagged in
    ``moving0/1`` get a magenta ring instead.

    Args:
        image0, image1: ``(H, W)`` uint8 grey.
        keypoints0, keypoints1: ``(N, 2)`` / ``(M, 2)`` pixels (x, y).
        matches: ``(K, 2)`` predicted index pairs into keypoints0, keypoints1.
        correct: ``(K,)`` bool per match, or None.
        moving_mask0, moving_mask1: ``(H, W)`` bool, outlined.
        moving0, moving1: ``(N,)`` / ``(M,)`` bool, ringed where there is no mask.
    """
    import cv2

    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    keypoints0 = np.asarray(keypoints0, np.float64).reshape(-1, 2)
    keypoints1 = np.asarray(keypoints1, np.float64).reshape(-1, 2)
    canvas, shifts = _side_by_side(image0, image1)
    for mask, flags, keypoints, shift in zip((moving_mask0, moving_mask1), (moving0, moving1),
                                             (keypoints0, keypoints1), shifts):
        if mask is not None:
            _outline(canvas, mask, shift)
        elif flags is not None:
            for x, y in np.round(keypoints[np.asarray(flags, bool)] + shift).astype(int):
                cv2.circle(canvas, (int(x), int(y)), 5, MOVING_OUTLINE, 1, cv2.LINE_AA)
    for k, (i, j) in enumerate(matches):
        colour = (UNKNOWN_LINE if correct is None else
                  CORRECT_LINE if bool(correct[k]) else WRONG_LINE)
        start = tuple(int(v) for v in np.round(keypoints0[i]))
        end = tuple(int(v) for v in np.round(keypoints1[j] + shifts[1]))
        cv2.line(canvas, start, end, colour, 1, cv2.LINE_AA)
    matched = (np.zeros(len(keypoints0), bool), np.zeros(len(keypoints1), bool))
    matched[0][matches[:, 0]] = True
    matched[1][matches[:, 1]] = True
    # Matched last, so a yellow keypoint is never hidden under a red one.
    for want, colour in ((False, NON_MATCHABLE), (True, MATCHED)):
        for keypoints, is_matched, shift in zip((keypoints0, keypoints1), matched, shifts):
            for x, y in np.round(keypoints[is_matched == want] + shift).astype(int):
                cv2.circle(canvas, (int(x), int(y)), 2, colour, -1)
    return canvas


def draw_matches(image0: np.ndarray, image1: np.ndarray, keypoints0: np.ndarray,
                 keypoints1: np.ndarray, matches: np.ndarray,
                 scores: np.ndarray | None = None) -> np.ndarray:
    """Matches of a pair without labels as ``(H, W0 + GAP + W1, 3)`` uint8 BGR (``dg-match``).

    Every keypoint is a small dot; each match a line whose colour runs from red (score 0) to
    green (score 1), all green without ``scores``.

    Args:
        image0, image1: ``(H, W)`` uint8 grey.
        keypoints0, keypoints1: ``(N, 2)`` / ``(M, 2)`` pixels (x, y).
        matches: ``(K, 2)`` index pairs into keypoints0, keypoints1.
        scores: ``(K,)`` matching scores in [0, 1], or None.
    """
    import cv2

    matches = np.asarray(matches, np.int64).reshape(-1, 2)
    weights = np.ones(len(matches)) if scores is None else np.clip(np.asarray(scores, float),
                                                                   0.0, 1.0)
    canvas, shifts = _side_by_side(image0, image1)
    for keypoints, shift in zip((keypoints0, keypoints1), shifts):
        points = np.asarray(keypoints, np.float64).reshape(-1, 2) + shift
        for x, y in np.round(points).astype(int):
            cv2.circle(canvas, (int(x), int(y)), 1, UNLABELLED, -1)
    for (i, j), weight in zip(matches, weights):
        colour = (0, int(round(255 * weight)), int(round(255 * (1.0 - weight))))
        start = tuple(int(v) for v in np.round(np.asarray(keypoints0[i], float)))
        end = tuple(int(v) for v in np.round(np.asarray(keypoints1[j], float) + shifts[1]))
        cv2.line(canvas, start, end, colour, 1, cv2.LINE_AA)
        cv2.circle(canvas, start, 2, colour, -1)
        cv2.circle(canvas, end, 2, colour, -1)
    return canvas


def predict_matches(data: dict[str, Any], source: str) -> np.ndarray:
    """``(K, 2)`` matches of :func:`dg_plugin.load_matcher` (a name or a checkpoint) on a pair."""
    import torch

    from dg_plugin.api import load_matcher

    matcher = load_matcher(source)
    inputs = {f"image{side}": {
        "keypoints": torch.from_numpy(data[f"keypoints{side}"]).float(),
        "descriptors": torch.from_numpy(data[f"descriptors{side}"]).float(),
        "image_size": tuple(int(v) for v in data[f"image_size{side}"]),
        "timestamp": float(data[f"t{side}"]), "K": torch.from_numpy(data[f"K{side}"]).float()}
        for side in "01"}
    with torch.no_grad():
        out = matcher(inputs)
    return out["matches"].cpu().numpy().reshape(-1, 2)


def visualize(pair_path: str | Path, out: str | Path, matcher: str | None = None,
              image0: str | Path | None = None, image1: str | Path | None = None) -> Path:
    """Draw the label file ``pair_path`` into the PNG ``out`` (module docstring)."""
    import cv2

    from dg_plugin.labels import load_pair_arrays

    pair_path = Path(pair_path)
    if not pair_path.is_file():
        raise FileNotFoundError(f"label file {pair_path} does not exist")
    try:
        data = load_pair_arrays(pair_path)
    except Exception as error:
        raise ValueError(f"label file {pair_path} is corrupt ({error})") from error
    paths = [image0 or data.get("image_path0"), image1 or data.get("image_path1")]
    for side, path in enumerate(paths):
        if not path:
            raise ValueError(f"{pair_path} records no image_path{side}; pass image{side}")
    kind = str(data.get("pair_kind", "temporal"))
    canvas = draw_pair(_read_gray(paths[0]), _read_gray(paths[1]), data["keypoints0"],
                       data["keypoints1"], data["gt_matches0"], data["gt_matches1"],
                       _moving_mask(str(paths[0]), kind), _moving_mask(str(paths[1]), kind),
                       predict_matches(data, matcher) if matcher else None)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), canvas):
        raise OSError(f"could not write {out}")
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pair", help="a label .npz (dg_plugin.labels.make_pair_labels)")
    parser.add_argument("--out", required=True, help="the PNG to write")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--matcher", help="draw predictions of a zoo matcher, e.g. mnn")
    group.add_argument("--ckpt", help="draw predictions of a checkpoint / exported folder")
    parser.add_argument("--image0", help="image 0 instead of the file's image_path0")
    parser.add_argument("--image1", help="image 1 instead of the file's image_path1")
    args = parser.parse_args(argv)
    print(visualize(args.pair, args.out, args.matcher or args.ckpt, args.image0, args.image1))


if __name__ == "__main__":
    main()
