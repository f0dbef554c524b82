"""Write ``tests/fixtures/release/motorcycle_disk.npz``: a fixed real input and the shipped
model's matches on it, for ``tests/test_release_model.py``.

::

    python tools/make_release_fixture.py

Input: scikit-image's Middlebury ``motorcycle_left`` / ``motorcycle_right`` (a rectified stereo
pair, a validation photograph of ``data=homography``, never trained on), the longer side resized
to 640 px, 512 DISK keypoints each (the shipped authors' DISK weights). Descriptors are stored as
fp16 and matched after a cast to fp32, so the test matches exactly the stored input. Output:
``matches0`` and ``matching_scores0`` of ``load_matcher("dynamicglue-disk")``; rerun after the
shipped weights change.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "fixtures" / "release" / "motorcycle_disk.npz"


def fixed_input() -> dict[str, np.ndarray]:
    from datamodules.homography import read_photo, skimage_data_dir
    from dg_plugin.features import extract, resize_longer_side

    out: dict[str, np.ndarray] = {}
    for side, name in (("0", "motorcycle_left.png"), ("1", "motorcycle_right.png")):
        image, _ = resize_longer_side(read_photo(skimage_data_dir() / name), 640)
        feats = extract(image, features="disk", max_keypoints=512)
        out[f"keypoints{side}"] = np.asarray(feats["keypoints"], np.float32)
        out[f"descriptors{side}"] = np.asarray(feats["descriptors"], np.float16)
        out[f"image_size{side}"] = np.array(image.shape[1::-1], np.float32)
    return out


def match(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    from dg_plugin import load_matcher

    matcher = load_matcher("dynamicglue-disk")
    with torch.inference_mode():
        out = matcher({f"image{s}": {
            "keypoints": torch.from_numpy(data[f"keypoints{s}"]),
            "descriptors": torch.from_numpy(data[f"descriptors{s}"].astype(np.float32)),
            "image_size": torch.from_numpy(data[f"image_size{s}"]),
            "timestamp": 0.0} for s in "01"})  # a stereo pair: t0 = t1
    return {"matches0": out["matches0"].numpy(), "matching_scores0": out["matching_scores0"].numpy()}


def main() -> None:
    data = fixed_input()
    data.update(match(data))
    OUT.parent.mkdir(parents=True, exist_ok=True)
    tmp = OUT.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **data)
    tmp.replace(OUT)
    print(f"wrote {OUT}: {int((data['matches0'] >= 0).sum())} matches")


if __name__ == "__main__":
    main()
