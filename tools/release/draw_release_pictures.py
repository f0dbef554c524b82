"""The README's pictures of the release model next to the authors' LightGlue (both on DISK).

::

    python tools/release/draw_release_pictures.py [--out docs/img]

- ``release_street.png``: the street test pair (``data=street``, DISK 512 keypoints) with the most
  keypoints on moving objects; truly moving instances outlined in magenta; a match line is
  green when its epipolar error under the ground-truth pose is small (the precision's rule).
- ``release_photo.png``: OpenCV's ``graf1.png`` -> ``graf3.png`` (two real photographs of a
  painted wall from two viewpoints; Debian ``opencv-doc``, used for evaluation only) with its
  ground-truth homography ``H1to3p.xml``; green: within 3 px of it. Without opencv-doc, the first
  real homography test pair of ``data=homography`` (a photograph never trained on).

Top row: ``load_matcher("lightglue-disk")`` (adaptive, as shipped); bottom row:
``load_matcher("dynamicglue-disk")``. Each row's caption gives its match counts.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[2]
OPENCV_DATA = Path("/usr/share/doc/opencv-doc/examples/data")
MATCHERS = (("LightGlue (authors' DISK weights)", "lightglue-disk"),
            ("DynamicGlue release (dynamicglue-disk)", "dynamicglue-disk"))


def compose(overrides: Sequence[str]) -> Any:
    import sys

    sys.path.insert(0, str(ROOT))
    from dg_plugin.runs import compose_config

    return compose_config("eval", list(overrides))


def caption(picture: np.ndarray, text: str) -> np.ndarray:
    band = np.full((28, picture.shape[1], 3), 255, np.uint8)
    cv2.putText(band, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([band, picture], 0)


def street_picture() -> np.ndarray:
    import hydra

    from callbacks.match_visualizer import pair_picture
    from dg_plugin import load_matcher
    from dg_plugin.batching import collate_pairs

    # the release recipe's street config (its features are cached after training)
    cfg = compose(["data=street", "features=disk", "data.num_train_sequences=5",
                   f"paths.root_dir={ROOT}"])
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    datamodule.prepare_data()
    datamodule.setup("test")
    dataset = datamodule.data_test
    counts = [int(dataset[i]["moving_gt0"].sum()) for i in range(len(dataset))]  # one read each
    batch = collate_pairs([dataset[int(np.argmax(counts))]])
    rows = []
    for label, name in MATCHERS:
        matcher = load_matcher(name)
        with torch.inference_mode():
            pred = matcher.matcher(batch)
        moving = batch["moving_gt0"].bool()
        matched = pred["matches0"] >= 0
        rows.append(caption(pair_picture(pred, batch, 0),
                            f"{label}: {int(matched.sum())} matches, "
                            f"{int((matched & moving).sum())} on moving objects"))
    return np.concatenate(rows, 0)


def photo_inputs() -> tuple[list[np.ndarray], np.ndarray, str]:
    """Two grey images, the homography 0 -> 1 and a name."""
    if all((OPENCV_DATA / n).is_file() for n in ("graf1.png", "graf3.png", "H1to3p.xml")):
        images = [cv2.imread(str(OPENCV_DATA / n), cv2.IMREAD_GRAYSCALE)
                  for n in ("graf1.png", "graf3.png")]
        storage = cv2.FileStorage(str(OPENCV_DATA / "H1to3p.xml"), cv2.FILE_STORAGE_READ)
        H = storage.getFirstTopLevelNode().mat()
        return images, np.asarray(H, np.float64), "graf1 -> graf3"
    import hydra

    cfg = compose(["data=homography", "features=disk", f"paths.root_dir={ROOT}"])
    datamodule = hydra.utils.instantiate(cfg.data, _convert_="all")
    pair = datamodule.make_pair("test", 0)
    images = [cv2.cvtColor(pair[f"image{s}"], cv2.COLOR_RGB2GRAY) for s in "01"]
    return images, pair["H_0to1"], f"{pair['photo'].stem} (homography test pair 0)"


def photo_picture() -> np.ndarray:
    from dg_plugin import extract, load_matcher
    from dg_plugin.homography import warp_points
    from dg_plugin.viz import draw_predictions

    images, H, name = photo_inputs()
    feats = [extract(image, features="disk", max_keypoints=2048) for image in images]
    rows = []
    for label, matcher_name in MATCHERS:
        matcher = load_matcher(matcher_name)
        with torch.inference_mode():
            out = matcher({f"image{s}": {**feats[i], "image_size": images[i].shape[1::-1],
                                         "timestamp": 0.0}  # two views, no motion to time
                           for i, s in enumerate("01")})
        matches0 = out["matches0"].numpy()
        index0 = np.nonzero(matches0 >= 0)[0]
        kp0 = feats[0]["keypoints"].numpy()
        kp1 = feats[1]["keypoints"].numpy()
        projected, valid = warp_points(H, kp0[index0].astype(np.float64))
        correct = valid & (np.linalg.norm(projected - kp1[matches0[index0]], axis=1) < 3.0)
        picture = draw_predictions(images[0], images[1], kp0, kp1,
                                   np.stack([index0, matches0[index0]], 1), correct)
        rows.append(caption(picture, f"{label}, {name}: {len(index0)} matches, "
                                     f"{int(correct.sum())} within 3 px"))
    return np.concatenate(rows, 0)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(ROOT / "docs" / "img"))
    parser.add_argument("--only", choices=("street", "photo"), default=None)
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from dg_plugin.io import write_atomic

    for name, draw in (("street", street_picture), ("photo", photo_picture)):
        if args.only not in (None, name):
            continue
        picture = draw()
        ok, png = cv2.imencode(".png", picture)
        if not ok:
            raise RuntimeError(f"could not encode the {name} picture")
        path = out / f"release_{name}.png"
        write_atomic(path, png.tobytes())
        print(f"wrote {path} ({picture.shape[1]}x{picture.shape[0]})")


if __name__ == "__main__":
    main()
