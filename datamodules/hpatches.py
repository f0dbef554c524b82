"""``data=hpatches``: the HPatches sequences, an evaluation set with exact homographies.

``data.root`` is the published ``hpatches-sequences-release`` folder::

    <root>/<sequence>/1.ppm ... 6.ppm     the reference image and five others
    <root>/<sequence>/H_1_2 ... H_1_6      3x3 text homographies, x_k ~ H_1_k x_1 (pixels)

Sequence names start with ``i_`` (illumination changes, fixed viewpoint) or ``v_`` (viewpoint
changes). Each sequence gives the pairs (1, k), k = 2..6. With ``resize`` the longer side of
every image is scaled to that many pixels and the homographies follow (``H' = S_k H S_1^-1``,
:func:`dg_plugin.homography.scale_homography`). Features are extracted once per (resized)
image into ``<cache_dir>/hpatches/features/`` (:class:`~datamodules.street.CachedFeatures`);
the ground truth comes from the homography when a pair is read. There is only a test split.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, Mapping

import cv2
import numpy as np

from datamodules.base import PairDataModule
from datamodules.homography import HomographyPairs
from datamodules.street import CachedFeatures, features_config
from dg_plugin.homography import read_homography_file, scale_homography

log = logging.getLogger(__name__)

SUBSETS = ("all", "i", "v")
NUM_IMAGES = 6


def hpatches_sequences(root: str | Path, subset: str = "all") -> list[Path]:
    """The sequence folders of ``root`` (sorted) in ``subset`` (``all``, ``i`` or ``v``).

    Raises:
        FileNotFoundError: ``root`` is missing or holds no ``i_*`` / ``v_*`` folder.
    """
    if subset not in SUBSETS:
        raise ValueError(f"subset must be one of {', '.join(SUBSETS)}, got {subset!r}")
    if root is None:
        raise FileNotFoundError("data=hpatches needs data.root: the hpatches-sequences-release "
                                "folder (<seq>/{1..6}.ppm, H_1_2..H_1_6)")
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"HPatches root {root} does not exist (data.root must be the "
                                f"hpatches-sequences-release folder)")
    prefixes = ("i_", "v_") if subset == "all" else (f"{subset}_",)
    folders = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith(prefixes))
    if not folders:
        raise FileNotFoundError(f"HPatches root {root} holds no sequence folder starting with "
                                f"{' or '.join(prefixes)}")
    return folders


def read_hpatches_image(path: Path, resize: int | None) -> tuple[np.ndarray, tuple[float, float]]:
    """Image ``path`` as RGB uint8, resized so that its longer side is ``resize`` (None: as is),
    and the (sx, sy) scale applied."""
    if not path.is_file():
        raise FileNotFoundError(f"HPatches image {path} does not exist")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"HPatches image {path} is unreadable")
    image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if resize is None:
        return image, (1.0, 1.0)
    rows, cols = image.shape[:2]
    factor = float(resize) / max(rows, cols)
    size = (max(1, round(cols * factor)), max(1, round(rows * factor)))
    interpolation = cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, size, interpolation=interpolation)
    return resized, (size[0] / cols, size[1] / rows)


class HPatchesDataModule(PairDataModule):
    """HPatches pairs (1, k) with exact homography ground truth; test split only.

    Args:
        root: the ``hpatches-sequences-release`` folder (module docstring).
        cache_dir: features land in ``<cache_dir>/hpatches/features/``.
        features: the features config; ``descriptor_dim`` as in ``data=street``.
        subset: ``all``, ``i`` (illumination) or ``v`` (viewpoint) sequences.
        resize: longer image side in pixels after resizing; None keeps the originals.
        match_px, unmatchable_px: ground-truth radii, pixels.
        batch_size, num_workers, pin_memory, seed: DataLoader settings.
    """

    def __init__(self, root: str | None, cache_dir: str,
                 features: Mapping[str, Any] | None = None, descriptor_dim: int | None = None,
                 subset: str = "all", resize: int | None = 640, match_px: float = 3.0,
                 unmatchable_px: float = 5.0, batch_size: int = 1, num_workers: int = 0,
                 pin_memory: bool = False, seed: int = 0) -> None:
        super().__init__()
        self.save_hyperparameters(logger=False)
        if subset not in SUBSETS:
            raise ValueError(f"subset must be one of {', '.join(SUBSETS)}, got {subset!r}")
        if resize is not None and int(resize) <= 0:
            raise ValueError(f"resize must be a positive number of pixels or null, got {resize}")
        self.features_fn = CachedFeatures(features_config(features, descriptor_dim),
                                          Path(cache_dir) / "hpatches" / "features")

    def records(self) -> list[dict[str, Any]]:
        """One record per pair (see :class:`~datamodules.homography.HomographyPairs`), features
        extracted on first use."""
        resize = None if self.hparams.resize is None else int(self.hparams.resize)
        records = []
        for folder in hpatches_sequences(self.hparams.root, self.hparams.subset):
            images = [read_hpatches_image(folder / f"{k}.ppm", resize)
                      for k in range(1, NUM_IMAGES + 1)]
            files = []
            for image, _ in images:
                self.features_fn(image)
                files.append(str(self.features_fn.path(image)))
            reference, scale0 = images[0]
            for k in range(2, NUM_IMAGES + 1):
                image, scale1 = images[k - 1]
                H = scale_homography(read_homography_file(folder / f"H_1_{k}"), scale0, scale1)
                records.append({
                    "name": f"{folder.name}/1_{k}", "H_0to1": H.tolist(),
                    "image_size0": [reference.shape[1], reference.shape[0]],
                    "image_size1": [image.shape[1], image.shape[0]],
                    "image_path0": str(folder / "1.ppm"), "image_path1": str(folder / f"{k}.ppm"),
                    "features0": files[0], "features1": files[k - 1]})
        return records

    def prepare_data(self) -> None:
        self.records()

    def setup(self, stage: str | None = None) -> None:
        if stage in ("fit", "validate"):
            raise ValueError(f"data=hpatches is an evaluation set with a test split only; it "
                             f"cannot be used to {stage} (train on data=homography, test with "
                             f"eval.py data=hpatches)")
        if self.data_test is None:
            self.data_test = HomographyPairs(self.records(), self.hparams.match_px,
                                             self.hparams.unmatchable_px)
