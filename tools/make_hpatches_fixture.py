"""Write the tiny HPatches-layout fixture of tests/test_homography_data.py.

Two sequences, ``v_fixture`` (viewpoint: five known homographies) and ``i_fixture``
(illumination: identity homographies, brightness / contrast / gamma changes), each with
``1.ppm .. 6.ppm`` (160x120 grey, from scikit-image's CC0 ``coffee.png``; image 1 of v_fixture is
larger, 200x150, so that the reader's per-image resize is exercised) and ``H_1_2 .. H_1_6``::

    python tools/make_hpatches_fixture.py [tests/fixtures/hpatches]
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from datamodules.homography import read_photo, skimage_data_dir
from dg_plugin.homography import image_corners

SIZE = (160, 120)
REFERENCE_SIZE = (200, 150)  # image 1 of v_fixture: other images have SIZE


def viewpoint_homographies(reference_size: tuple[int, int]) -> list[np.ndarray]:
    """Five fixed homographies mapping the reference image onto SIZE frames."""
    corners = image_corners(reference_size)
    target = image_corners(SIZE).astype(np.float32)
    jitters = [((10, 5), (-8, 6), (-5, -7), (6, -4)), ((20, 0), (-20, 10), (-10, -5), (15, -10)),
               ((0, 15), (-15, 0), (-25, -10), (5, -20)),
               ((30, 10), (-10, 20), (-20, -20), (25, -5)),
               ((15, 25), (-30, 5), (-5, -25), (35, -15))]
    out = []
    for jitter in jitters:
        quad = (corners + np.asarray(jitter, dtype=np.float64) * reference_size[0] / SIZE[0])
        H = cv2.getPerspectiveTransform(quad.astype(np.float32), target)
        out.append(H.astype(np.float64))
    return out


def write_sequence(folder: Path, images: list[np.ndarray], homographies: list[np.ndarray]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(images, start=1):
        # Grey (binary PGM content under the .ppm name; OpenCV reads either) keeps the fixture small.
        ok, data = cv2.imencode(".pgm", cv2.cvtColor(image, cv2.COLOR_RGB2GRAY))
        if not ok:
            raise RuntimeError(f"could not encode image {k} of {folder}")
        (folder / f"{k}.ppm").write_bytes(data.tobytes())
    for k, H in enumerate(homographies, start=2):
        np.savetxt(folder / f"H_1_{k}", H / H[2, 2], fmt="%.10e")


def main(out: Path) -> None:
    photo = read_photo(skimage_data_dir() / "coffee.png")  # 600x400
    reference = cv2.resize(photo[50:350, 100:500], REFERENCE_SIZE, interpolation=cv2.INTER_AREA)
    homographies = viewpoint_homographies(REFERENCE_SIZE)
    views = [cv2.warpPerspective(reference, H, SIZE, flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE) for H in homographies]
    write_sequence(out / "v_fixture", [reference] + views, homographies)

    base = cv2.resize(photo[0:400, 0:533], SIZE, interpolation=cv2.INTER_AREA).astype(np.float64)
    changes = [(1.0, 1.0, 0.0), (0.7, 1.0, 0.0), (1.2, 0.9, 10.0), (1.0, 1.5, -20.0),
               (0.8, 0.7, 30.0), (1.1, 1.2, -30.0)]  # (gamma, contrast, brightness)
    lit = []
    for gamma, contrast, brightness in changes:
        values = 255.0 * (base / 255.0) ** gamma
        values = (values - values.mean()) * contrast + values.mean() + brightness
        lit.append(np.clip(np.round(values), 0, 255).astype(np.uint8))
    write_sequence(out / "i_fixture", lit, [np.eye(3)] * 5)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("tests/fixtures/hpatches"))
