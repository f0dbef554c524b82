"""``data=homography``: real photographs warped by random homographies, exact ground truth.

Each pair is a random crop of a photograph (``image0``) and a homographic view of it
(``image1``), both with independent photometric changes (:func:`dg_plugin.homography.
make_homography_pair`); the ground-truth matches follow exactly from ``H_0to1``
(:func:`dg_plugin.homography.homography_gt_matches`). Pairs carry ``H_0to1 (3, 3)`` instead of
``K`` / ``T_0to1``, so the metrics report homography AUCs (:mod:`dg_plugin.metrics`).

Photographs: every ``.png/.jpg/.jpeg/.ppm/.bmp/.tif`` below ``root`` (searched recursively), or
by default :data:`DEFAULT_PHOTOS` from the scikit-image wheel (``skimage/data/``), real
photographs whose licences its ``skimage.data`` docstrings give (``skimage/data/README.txt``
names none):

=====================  =============================================================
astronaut              NASA Great Images, public domain
brick, grass, gravel   CC0 (CC0Textures, DeviantArt)
camera                 CC0 (Lav Varshney)
chelsea                CC0 (Stefan van der Walt)
clock_motion           public domain (Stefan van der Walt), motion blurred
coffee                 CC0 (Rachel Michetti)
coins                  Brooklyn Museum, no known copyright restrictions
hubble_deep_field      NASA, public domain
ihc                    CMMI, no known copyright restrictions (microscopy)
motorcycle_left/right  Middlebury 2014 stereo (Scharstein et al.); no licence stated in
                       scikit-image, research benchmark: cite the dataset
retina                 Wikimedia, CC0
rocket                 SpaceX, public domain
=====================  =============================================================

Left out: synthetic or tiny images (chessboard, phantom, horse, text, logo, color wheel,
microaneurysms, multipage) and photographs without a stated licence (moon, page, cell is CC0
but nearly textureless). OpenCV's sample images (``/usr/share/doc/opencv-doc``) are kept for
evaluation: point ``data.root`` there for a test run, never for training.

Splits: photographs are split, not pairs, so test pairs show scenes never seen in training.
Views of one scene (``<name>_left`` / ``<name>_right``) form one group. Without explicit
``val_photos`` / ``test_photos`` the groups are ordered by the SHA-1 of their name; the first
``ceil(test_fraction * groups)`` are test, the next ``ceil(val_fraction * groups)`` val, the
rest train (stable when photographs are added). Pair ``i`` of a split uses photograph
``i mod n`` of that split and the seed ``(seed, split, i)``, so every split is fixed.

Cache (``cache_dir``, every file written to a temporary name and renamed)::

    homography/features/<features key>/<sha1>.npz    CachedFeatures, one per generated image
    homography/pairs/<pairs key>/<split>.json        H_0to1 and the two feature files per pair

The pairs key hashes the photographs (names and sizes), image size, homography, photometric,
seed and pair counts, and the features key; labels are computed when a pair is read, so
``match_px`` / ``unmatchable_px`` changes need no new cache.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import importlib.util
import json
import logging
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from datamodules.base import PairDataModule
from datamodules.street import CachedFeatures, config_key, features_config, read_features
from dg_plugin.homography import HomographyConfig, PhotometricConfig, homography_gt_matches, \
    make_homography_pair, make_homography_views, relative_homography
from dg_plugin.io import write_atomic

log = logging.getLogger(__name__)

SPLITS = ("train", "val", "test")
PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")
DEFAULT_PHOTOS = ("astronaut.png", "brick.png", "camera.png", "chelsea.png", "clock_motion.png",
                  "coffee.png", "coins.png", "grass.png", "gravel.png", "hubble_deep_field.jpg",
                  "ihc.png", "motorcycle_left.png", "motorcycle_right.png", "retina.jpg",
                  "rocket.jpg")
"""The default photographs, files of ``skimage/data/`` (licences in the module docstring)."""
SCENE_SUFFIXES = ("_left", "_right")


# Photographs ----------------------------------------------------------------------------------

def skimage_data_dir() -> Path:
    """``skimage/data/`` of the installed scikit-image (found without importing it)."""
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("scikit-image is not installed; pip install scikit-image or set "
                                "data.root to a folder of photographs")
    return Path(list(spec.submodule_search_locations)[0]) / "data"


def list_photos(root: str | Path | None) -> list[Path]:
    """The photographs below ``root`` (sorted), or :data:`DEFAULT_PHOTOS` when ``root`` is None."""
    if root is None:
        folder = skimage_data_dir()
        paths = [folder / name for name in DEFAULT_PHOTOS]
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            raise FileNotFoundError(f"scikit-image's bundled photographs are missing: "
                                    f"{', '.join(missing)}; set data.root to a photo folder")
        return paths
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"data.root {root} is not a folder of photographs")
    paths = sorted(p for p in root.rglob("*") if p.suffix.lower() in PHOTO_SUFFIXES
                   and p.is_file())
    if not paths:
        raise FileNotFoundError(f"data.root {root} holds no {'/'.join(PHOTO_SUFFIXES)} files")
    return paths


def photo_group(path: str | Path) -> str:
    """The scene of a photograph: its stem without a ``_left`` / ``_right`` suffix."""
    stem = Path(path).stem
    for suffix in SCENE_SUFFIXES:
        if stem.endswith(suffix):
            return stem[: -len(suffix)]
    return stem


def split_photos(paths: Sequence[Path], val_fraction: float = 0.1, test_fraction: float = 0.2,
                 val_photos: Sequence[str] | None = None,
                 test_photos: Sequence[str] | None = None) -> dict[str, list[Path]]:
    """Photographs per split by the rule of the module docstring.

    Args:
        paths: the photographs.
        val_fraction, test_fraction: shares of scene groups for val / test (used when the
            explicit lists are None).
        val_photos, test_photos: stems (or scene groups) of the val / test photographs; the
            rest is train. A name that matches no photograph is an error.
    """
    if val_photos is not None or test_photos is not None:
        out: dict[str, list[Path]] = {"train": [], "val": [], "test": []}
        chosen = {"val": set(val_photos or ()), "test": set(test_photos or ())}
        known = {p.stem for p in paths} | {photo_group(p) for p in paths}
        for split, names in chosen.items():
            unknown = sorted(names - known)
            if unknown:
                raise ValueError(f"{split}_photos names {unknown}, which match no photograph "
                                 f"(known: {sorted(known)})")
        for path in paths:
            names = {path.stem, photo_group(path)}
            split = "test" if names & chosen["test"] else "val" if names & chosen["val"] \
                else "train"
            out[split].append(path)
        return out
    if not (0.0 <= val_fraction and 0.0 <= test_fraction and val_fraction + test_fraction < 1.0):
        raise ValueError(f"val_fraction ({val_fraction}) and test_fraction ({test_fraction}) "
                         f"must be >= 0 and sum to less than 1")
    groups = sorted({photo_group(p) for p in paths},
                    key=lambda g: hashlib.sha1(g.encode()).hexdigest())
    num_test = math.ceil(test_fraction * len(groups))
    num_val = math.ceil(val_fraction * len(groups))
    group_split = {g: "test" for g in groups[:num_test]}
    group_split.update({g: "val" for g in groups[num_test:num_test + num_val]})
    out = {split: [] for split in SPLITS}
    for path in paths:
        out[group_split.get(photo_group(path), "train")].append(path)
    return out


def read_photo(path: str | Path) -> np.ndarray:
    """A photograph as ``(h, w, 3)`` uint8 RGB; an unreadable file raises naming it."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"could not read an image from {path}")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


# Pairs ----------------------------------------------------------------------------------------

class HomographyPairs(Dataset):
    """Pairs described by records, labelled from their homography in ``__getitem__``.

    A record holds ``name``, ``H_0to1`` (3x3 nested list), ``image_size0/1`` (W, H) and
    ``features0/1`` (feature files of :class:`~datamodules.street.CachedFeatures`).
    ``data=hpatches`` shares it.

    Args:
        records: one per pair.
        match_px, unmatchable_px: see :func:`dg_plugin.homography.homography_gt_matches`.
    """

    def __init__(self, records: Sequence[Mapping[str, Any]], match_px: float = 3.0,
                 unmatchable_px: float = 5.0) -> None:
        self.records = list(records)
        self.match_px = float(match_px)
        self.unmatchable_px = float(unmatchable_px)

    def __len__(self) -> int:
        return len(self.records)

    def __getitem__(self, index: int) -> dict[str, Any]:
        record = self.records[index]
        features = [read_features(record["features0"]), read_features(record["features1"])]
        H_0to1 = np.asarray(record["H_0to1"], dtype=np.float64)
        gt0, gt1 = homography_gt_matches(
            features[0]["keypoints"], features[1]["keypoints"], H_0to1, record["image_size0"],
            record["image_size1"], self.match_px, self.unmatchable_px)
        pair: dict[str, Any] = {"name": record["name"]}
        for side, feats, gt in (("0", features[0], gt0), ("1", features[1], gt1)):
            pair[f"keypoints{side}"] = torch.from_numpy(feats["keypoints"]).float()
            pair[f"descriptors{side}"] = torch.from_numpy(feats["descriptors"]).float()
            pair[f"scores{side}"] = torch.from_numpy(feats["keypoint_scores"]).float()
            pair[f"gt_matches{side}"] = torch.from_numpy(gt).long()
            pair[f"moving{side}"] = torch.zeros(len(gt), dtype=torch.bool)
            pair[f"image_size{side}"] = torch.tensor(record[f"image_size{side}"],
                                                     dtype=torch.float32)
            pair[f"t{side}"] = torch.tensor(0.0)
        pair["H_0to1"] = torch.from_numpy(H_0to1).float()
        return pair


# Datamodule -----------------------------------------------------------------------------------

class HomographyDataModule(PairDataModule):
    """Synthetic homography pairs of real photographs (module docstring).

    Args:
        cache_dir: root of the cache.
        root: folder of photographs; None = :data:`DEFAULT_PHOTOS` of scikit-image.
        features: the features config (``name`` + :func:`dg_plugin.features.extract` kwargs).
        descriptor_dim: the descriptor size of the features (``${features.descriptor_dim}``).
        image_size: (W, H) of both images.
        num_train_pairs, num_val_pairs, num_test_pairs: pairs per split (0 = none).
        val_fraction, test_fraction, val_photos, test_photos: see :func:`split_photos`.
        crop_min_scale: see :func:`dg_plugin.homography.random_crop`.
        homography: fields of :class:`~dg_plugin.homography.HomographyConfig`.
        photometric: fields of :class:`~dg_plugin.homography.PhotometricConfig` (unset fields
            keep their defaults); True = all defaults, False / None = no photometric change.
        match_px, unmatchable_px: ground-truth radii, pixels.
        seed: base seed of the pairs and of the training shuffle.
        batch_size, num_workers, pin_memory: DataLoader settings.
        train_views: 0 = every training pair is two new images (as val / test); ``V >= 2`` =
            training pairs are all pairs of ``V`` views of one crop
            (:func:`~dg_plugin.homography.make_homography_views`), ``V (V - 1) / 2`` pairs per
            ``V`` extractions; view group ``g`` uses training photograph ``g mod n``.
        train_roots: more folders of photographs (searched recursively), added to the train
            split only, after the train photographs of ``root``: val and test stay those of
            ``root``, so adding photographs for training never changes an evaluation.
    """

    def __init__(self, cache_dir: str, root: str | None = None,
                 features: Mapping[str, Any] | None = None, descriptor_dim: int | None = None,
                 image_size: Sequence[int] = (640, 480), num_train_pairs: int = 300,
                 num_val_pairs: int = 20, num_test_pairs: int = 60, val_fraction: float = 0.1,
                 test_fraction: float = 0.2, val_photos: Sequence[str] | None = None,
                 test_photos: Sequence[str] | None = None, crop_min_scale: float = 0.6,
                 homography: Mapping[str, Any] | None = None,
                 photometric: Mapping[str, Any] | bool | None = True, match_px: float = 3.0,
                 unmatchable_px: float = 5.0, seed: int = 0, batch_size: int = 8,
                 num_workers: int = 0, pin_memory: bool = False, train_views: int = 0,
                 train_roots: Sequence[str] | None = None) -> None:
        super().__init__()
        self.save_hyperparameters(logger=False)
        if len(image_size) != 2 or min(int(v) for v in image_size) <= 0:
            raise ValueError(f"image_size must be (W, H) with positive sides, got {image_size}")
        if match_px > unmatchable_px:
            raise ValueError(f"match_px ({match_px}) must not exceed unmatchable_px "
                             f"({unmatchable_px})")
        if int(train_views) == 1 or int(train_views) < 0:
            raise ValueError(f"train_views must be 0 (two images per pair) or >= 2, got "
                             f"{train_views}")
        self.train_views = int(train_views)
        self.num_pairs = {"train": int(num_train_pairs), "val": int(num_val_pairs),
                          "test": int(num_test_pairs)}
        for split, count in self.num_pairs.items():
            if count < 0:
                raise ValueError(f"num_{split}_pairs must be >= 0, got {count}")
        self.image_size = (int(image_size[0]), int(image_size[1]))
        homography = dict(homography or {})
        if "scale" in homography:
            homography["scale"] = tuple(homography["scale"])
        self.homography_config = HomographyConfig(**homography)
        if photometric is True:
            photometric = {}
        self.photometric_config = None if photometric in (None, False) else \
            PhotometricConfig(**dict(photometric))
        self.cache_root = Path(cache_dir) / "homography"
        self.features_fn = CachedFeatures(features_config(features, descriptor_dim),
                                          self.cache_root / "features")
        self._photos: dict[str, list[Path]] | None = None

    # -- photographs and pairs -------------------------------------------------------------------

    def photos(self) -> dict[str, list[Path]]:
        """The photographs of each split."""
        if self._photos is None:
            hp = self.hparams
            photos = split_photos(list_photos(hp.root), hp.val_fraction, hp.test_fraction,
                                  hp.val_photos, hp.test_photos)
            for extra in hp.train_roots or ():
                if not Path(extra).is_dir():
                    raise FileNotFoundError(
                        f"data.train_roots: {extra} is not a folder of photographs (the release "
                        f"recipe's wallpapers: python tools/release/fetch_photos.py)")
                photos["train"].extend(list_photos(extra))
            self._photos = photos
        return self._photos

    def pair_seed(self, split: str, index: int) -> list[int]:
        """The seed sequence of pair ``index`` of ``split``."""
        return [int(self.hparams.seed), SPLITS.index(split), int(index)]

    def _photo(self, split: str, index: int) -> Path:
        photos = self.photos()[split]
        if not photos:
            raise ValueError(f"the {split} split has no photographs (data.root "
                             f"{self.hparams.root}); lower num_{split}_pairs to 0 or change "
                             f"val_fraction / test_fraction / {split}_photos")
        return photos[index % len(photos)]

    def make_pair(self, split: str, index: int, photo: np.ndarray | None = None
                  ) -> dict[str, Any]:
        """Pair ``index`` of ``split`` as images: ``image0``, ``image1``, ``H_0to1``, ``photo``."""
        path = self._photo(split, index)
        pair = make_homography_pair(read_photo(path) if photo is None else photo,
                                    self.image_size, self.pair_seed(split, index),
                                    self.homography_config, self.photometric_config,
                                    self.hparams.crop_min_scale)
        pair["photo"] = path
        return pair

    def pairs_key(self, split: str) -> str:
        """Hash of everything that fixes the pairs of ``split`` and their features (the other
        splits' sizes are not part of it: more training pairs keep the test cache)."""
        photos = [[p.name, p.stat().st_size] for p in self.photos()[split]]
        return config_key([split, photos, self.image_size,
                           dataclasses.asdict(self.homography_config),
                           None if self.photometric_config is None
                           else dataclasses.asdict(self.photometric_config),
                           self.hparams.crop_min_scale, self.hparams.seed, self.num_pairs[split],
                           self.features_fn.key]
                          + ([self.train_views] if split == "train" and self.train_views else []))

    def index_path(self, split: str) -> Path:
        return self.cache_root / "pairs" / self.pairs_key(split) / f"{split}.json"

    def _records(self, split: str) -> list[dict[str, Any]]:
        """The split's pair records, generated (features extracted) on first use."""
        path = self.index_path(split)
        if path.is_file():
            try:
                records = json.loads(path.read_text())
                if all(Path(r[f"features{s}"]).is_file() for r in records for s in "01"):
                    return records
            except (ValueError, KeyError, TypeError):
                log.warning("pair index %s is unreadable; generating it again", path)
        log.info("Generating %d %s homography pairs into %s", self.num_pairs[split], split,
                 path.parent)
        records = self._view_records(split) if split == "train" and self.train_views \
            else self._pair_records(split)
        write_atomic(path, json.dumps(records, indent=1))
        return records

    def _pair_records(self, split: str) -> list[dict[str, Any]]:
        """Records of pairs of two new images each (features extracted and cached)."""
        records, photos = [], {}
        for index in range(self.num_pairs[split]):
            photo_path = self._photo(split, index)
            if photo_path not in photos:
                photos[photo_path] = read_photo(photo_path)
            pair = self.make_pair(split, index, photos[photo_path])
            files = []
            for side in "01":
                self.features_fn(pair[f"image{side}"])
                files.append(str(self.features_fn.path(pair[f"image{side}"])))
            records.append({"name": f"{split}_{index:06d}_{photo_path.stem}",
                            "photo": str(photo_path), "H_0to1": pair["H_0to1"].tolist(),
                            "image_size0": list(self.image_size),
                            "image_size1": list(self.image_size),
                            "features0": files[0], "features1": files[1]})
        return records

    def _view_records(self, split: str) -> list[dict[str, Any]]:
        """Records of the pairs of view groups (``train_views``), each view extracted once."""
        views = self.train_views
        combos = list(itertools.combinations(range(views), 2))
        records: list[dict[str, Any]] = []
        photos: dict[Path, np.ndarray] = {}
        group = 0
        while len(records) < self.num_pairs[split]:
            photo_path = self._photo(split, group)
            if photo_path not in photos:
                photos[photo_path] = read_photo(photo_path)
            made = make_homography_views(photos[photo_path], self.image_size,
                                         [*self.pair_seed(split, group), views], views,
                                         self.homography_config, self.photometric_config,
                                         self.hparams.crop_min_scale)
            files = []
            for image in made["images"]:
                self.features_fn(image)
                files.append(str(self.features_fn.path(image)))
            for a, b in combos[: self.num_pairs[split] - len(records)]:
                records.append({"name": f"{split}_g{group:05d}_{a:02d}_{b:02d}_{photo_path.stem}",
                                "photo": str(photo_path),
                                "H_0to1": relative_homography(made["H"][a], made["H"][b]).tolist(),
                                "image_size0": list(self.image_size),
                                "image_size1": list(self.image_size),
                                "features0": files[a], "features1": files[b]})
            group += 1
        return records

    # -- Lightning -------------------------------------------------------------------------------

    def prepare_data(self) -> None:
        """Nothing: each split's pairs are generated (features extracted, atomically cached) in
        :meth:`setup` for the stage that needs them, so ``eval.py`` extracts the test split only."""

    def _dataset(self, split: str) -> HomographyPairs:
        return HomographyPairs(self._records(split), self.hparams.match_px,
                               self.hparams.unmatchable_px)

