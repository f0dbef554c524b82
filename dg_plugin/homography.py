"""Image pairs related by a known homography: sampling, warping, photometry and exact labels.

Pure numpy / OpenCV functions behind ``data=homography`` and ``data=hpatches``; no files, no
Hydra. Pixel coordinates are (x, y) with pixel centres on integers (OpenCV's convention, which
``cv2.warpPerspective`` and the SIFT keypoints share); image sizes are (W, H).

How a pair is made (:func:`make_homography_pair`), in the spirit of SuperGlue's and LightGlue's
homography pre-training:

1. ``image0`` is a random crop of the photograph with the aspect ratio of ``image_size``,
   resized to it.
2. A quadrilateral inside ``image0`` is sampled: a centred rectangle covering ``patch_ratio`` of
   the image, scaled about its centre, rotated, each corner pushed by a perspective jitter, then
   translated, and finally shrunk about its centre as much as needed to lie inside the image.
   ``H_0to1`` maps that quadrilateral onto the full frame of ``image1``, so ``image1`` shows only
   real content (no black borders) while parts of ``image0`` fall outside ``image1``.
3. ``image1 = cv2.warpPerspective(image0, H_0to1)``; both images then get independent
   photometric changes (brightness, contrast, gamma, Gaussian noise, Gaussian blur).

Everything random is drawn from one ``numpy.random.Generator``, so a pair is a function of its
seed.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from dg_plugin.labels.projection import directional_labels, mutual_labels


@dataclasses.dataclass(frozen=True)
class HomographyConfig:
    """Ranges of the random homography (module docstring, step 2).

    Attributes:
        patch_ratio: side of the starting rectangle relative to the image, in (0, 1].
        scale: ``(min, max)`` factor applied to the rectangle (log-uniform); < 1 zooms in.
        rotation_deg: largest in-plane rotation, degrees (uniform in ``[-r, r]``).
        perspective: largest independent corner jitter, as a fraction of the rectangle's side.
        translation: largest shift of the rectangle's centre, as a fraction of the image side.
    """

    patch_ratio: float = 0.85
    scale: tuple[float, float] = (0.85, 1.25)
    rotation_deg: float = 20.0
    perspective: float = 0.15
    translation: float = 0.15

    def __post_init__(self) -> None:
        if not 0.0 < self.patch_ratio <= 1.0:
            raise ValueError(f"patch_ratio must be in (0, 1], got {self.patch_ratio}")
        if len(self.scale) != 2 or not 0.0 < self.scale[0] <= self.scale[1]:
            raise ValueError(f"scale must be (min, max) with 0 < min <= max, got {self.scale}")
        for name in ("rotation_deg", "perspective", "translation"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class PhotometricConfig:
    """Ranges of the photometric changes, applied to each image independently.

    Attributes:
        brightness: largest additive change, fraction of the intensity range.
        contrast: largest relative change of the contrast about the image mean.
        gamma: ``g``: the gamma is log-uniform in ``[1/g, g]`` (1 = off).
        noise_std: largest standard deviation of additive Gaussian noise, grey levels.
        blur_probability: chance of a Gaussian blur.
        blur_sigma: largest blur sigma, pixels.
    """

    brightness: float = 0.2
    contrast: float = 0.3
    gamma: float = 1.5
    noise_std: float = 8.0
    blur_probability: float = 0.3
    blur_sigma: float = 1.5

    def __post_init__(self) -> None:
        if self.gamma < 1.0:
            raise ValueError(f"gamma must be >= 1 (the range is [1/gamma, gamma]), got "
                             f"{self.gamma}")
        if not 0.0 <= self.blur_probability <= 1.0:
            raise ValueError(f"blur_probability must be in [0, 1], got {self.blur_probability}")


def image_corners(image_size: Sequence[float]) -> np.ndarray:
    """The four corners ``(4, 2)`` of an image of size (W, H): (0, 0), (W, 0), (W, H), (0, H)."""
    width, height = float(image_size[0]), float(image_size[1])
    return np.array([[0.0, 0.0], [width, 0.0], [width, height], [0.0, height]])


def warp_points(H: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``H (3, 3)`` applied to ``points (N, 2)``: the ``(N, 2)`` images and ``(N,)`` valid flags
    (the homogeneous coordinate is positive, i.e. the point does not cross the horizon)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    homogeneous = np.concatenate([points, np.ones((len(points), 1))], 1) @ np.asarray(
        H, dtype=np.float64).T
    w = homogeneous[:, 2]
    valid = w > 1e-12
    with np.errstate(divide="ignore", invalid="ignore"):
        warped = homogeneous[:, :2] / w[:, None]
    warped[~valid] = np.nan
    return warped, valid


def sample_homography(image_size: Sequence[int], config: HomographyConfig,
                      rng: np.random.Generator) -> np.ndarray:
    """A random ``H_0to1 (3, 3)`` mapping a quadrilateral inside image 0 onto all of image 1.

    Both images have size ``image_size`` (W, H); see the module docstring for the recipe.
    """
    width, height = float(image_size[0]), float(image_size[1])
    center = np.array([width, height]) / 2.0
    half = np.array([width, height]) * config.patch_ratio / 2.0
    rectangle = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * half
    low, high = math.log(config.scale[0]), math.log(config.scale[1])
    scale = math.exp(rng.uniform(low, high))
    angle = math.radians(rng.uniform(-config.rotation_deg, config.rotation_deg))
    rotation = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    jitter = rng.uniform(-config.perspective, config.perspective, size=(4, 2)) * half
    quad = (rectangle * scale + jitter) @ rotation.T
    shift = rng.uniform(-config.translation, config.translation, size=2) * np.array(
        [width, height])
    centroid = np.clip(center + shift, [0.1 * width, 0.1 * height], [0.9 * width, 0.9 * height])
    # Shrink about the centroid just enough for every corner to lie inside image 0, so that
    # image 1 shows no border.
    factor = 1.0
    for offset in quad:
        for axis, size in ((0, width), (1, height)):
            if offset[axis] > 0:
                factor = min(factor, (size - centroid[axis]) / offset[axis])
            elif offset[axis] < 0:
                factor = min(factor, -centroid[axis] / offset[axis])
    quad = centroid + quad * factor
    return cv2.getPerspectiveTransform(quad.astype(np.float32),
                                       image_corners(image_size).astype(np.float32)
                                       ).astype(np.float64)


def random_crop(image: np.ndarray, image_size: Sequence[int], rng: np.random.Generator,
                min_scale: float = 0.6) -> np.ndarray:
    """A random window of ``image`` with the aspect ratio of ``image_size`` (W, H), resized to it.

    The window's side is uniform in ``[min_scale, 1]`` of the largest such window; ``min_scale
    = 1`` gives the largest window at a random position (the centre for an exact fit).
    """
    width, height = int(image_size[0]), int(image_size[1])
    rows, cols = image.shape[:2]
    largest = min(cols / width, rows / height)
    window = largest * rng.uniform(min(min_scale, 1.0), 1.0)
    crop_w, crop_h = min(cols, round(width * window)), min(rows, round(height * window))
    x0 = int(rng.integers(0, cols - crop_w + 1))
    y0 = int(rng.integers(0, rows - crop_h + 1))
    crop = image[y0:y0 + crop_h, x0:x0 + crop_w]
    interpolation = cv2.INTER_AREA if crop_w > width else cv2.INTER_LINEAR
    return cv2.resize(crop, (width, height), interpolation=interpolation)


def photometric_augment(image: np.ndarray, config: PhotometricConfig,
                        rng: np.random.Generator) -> np.ndarray:
    """``image`` (uint8, grey or RGB) with random brightness, contrast, gamma, noise and blur."""
    values = image.astype(np.float64) / 255.0
    gamma = math.exp(rng.uniform(-math.log(config.gamma), math.log(config.gamma)))
    values = values ** gamma
    contrast = 1.0 + rng.uniform(-config.contrast, config.contrast)
    values = (values - values.mean()) * contrast + values.mean()
    values = values + rng.uniform(-config.brightness, config.brightness)
    if rng.uniform() < config.blur_probability:
        sigma = rng.uniform(0.1, max(config.blur_sigma, 0.1))
        values = cv2.GaussianBlur(values, (0, 0), sigma)
    noise_std = rng.uniform(0.0, config.noise_std) / 255.0
    values = values + rng.normal(0.0, 1.0, size=values.shape) * noise_std
    return np.clip(np.round(values * 255.0), 0, 255).astype(np.uint8)


def make_homography_pair(photo: np.ndarray, image_size: Sequence[int], seed: Sequence[int] | int,
                         homography: HomographyConfig = HomographyConfig(),
                         photometric: PhotometricConfig | None = PhotometricConfig(),
                         crop_min_scale: float = 0.6) -> dict[str, Any]:
    """One pair from a photograph (module docstring), a pure function of ``seed``.

    Args:
        photo: ``(h, w)`` or ``(h, w, 3)`` uint8, RGB.
        image_size: (W, H) of both images.
        seed: seed (or seed sequence) of the ``numpy.random.Generator``.
        homography: ranges of the homography.
        photometric: ranges of the photometric changes; None keeps the pixels as warped.
        crop_min_scale: see :func:`random_crop`.

    Returns:
        ``{"image0", "image1"}`` uint8 arrays of size ``image_size`` and ``"H_0to1" (3, 3)``
        float64 with ``x1 ~ H_0to1 x0``.
    """
    rng = np.random.default_rng(seed)
    size = (int(image_size[0]), int(image_size[1]))
    image0 = random_crop(np.asarray(photo), size, rng, crop_min_scale)
    H_0to1 = sample_homography(size, homography, rng)
    image1 = cv2.warpPerspective(image0, H_0to1, size, flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_REPLICATE)
    if photometric is not None:
        image0 = photometric_augment(image0, photometric, rng)
        image1 = photometric_augment(image1, photometric, rng)
    return {"image0": image0, "image1": image1, "H_0to1": H_0to1}


def make_homography_views(photo: np.ndarray, image_size: Sequence[int],
                          seed: Sequence[int] | int, num_views: int,
                          homography: HomographyConfig = HomographyConfig(),
                          photometric: PhotometricConfig | None = PhotometricConfig(),
                          crop_min_scale: float = 0.6) -> dict[str, Any]:
    """``num_views`` homographic views of one random crop of a photograph, a pure function of
    ``seed``: view 0 is the crop itself, view ``k`` the crop warped by its own sampled homography,
    each with independent photometric changes. Any two views ``a``, ``b`` form a pair with
    ``H_a_to_b = H[b] @ inv(H[a])``, so ``V`` extracted views give ``V (V - 1) / 2`` pairs.

    Returns:
        ``{"images": [uint8 arrays of size image_size], "H": (V, 3, 3) float64}`` with
        ``x_k ~ H[k] x_crop``.
    """
    if int(num_views) < 2:
        raise ValueError(f"num_views must be >= 2 to form a pair, got {num_views}")
    rng = np.random.default_rng(seed)
    size = (int(image_size[0]), int(image_size[1]))
    crop = random_crop(np.asarray(photo), size, rng, crop_min_scale)
    images, Hs = [], []
    for view in range(int(num_views)):
        H = np.eye(3) if view == 0 else sample_homography(size, homography, rng)
        image = crop if view == 0 else cv2.warpPerspective(
            crop, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if photometric is not None:
            image = photometric_augment(image, photometric, rng)
        images.append(image)
        Hs.append(H)
    return {"images": images, "H": np.stack(Hs)}


def relative_homography(H_a: np.ndarray, H_b: np.ndarray) -> np.ndarray:
    """``H_a_to_b`` from two views' homographies of a common frame, normalised to ``H[2, 2] = 1``."""
    H = np.asarray(H_b, dtype=np.float64) @ np.linalg.inv(np.asarray(H_a, dtype=np.float64))
    return H / H[2, 2]


def inside_image(points: np.ndarray, valid: np.ndarray, image_size: Sequence[float]
                 ) -> np.ndarray:
    """``(N,)``: each of ``points (N, 2)`` is ``valid`` (:func:`warp_points`) and lies inside an
    image of ``image_size`` (W, H). Pixel centres are integers, so the image spans
    ``[-0.5, W - 0.5] x [-0.5, H - 0.5]``; a keypoint that warps outside is non-matchable."""
    with np.errstate(invalid="ignore"):
        return valid & (points[:, 0] >= -0.5) & (points[:, 0] <= image_size[0] - 0.5) & \
            (points[:, 1] >= -0.5) & (points[:, 1] <= image_size[1] - 0.5)


def homography_gt_matches(keypoints0: np.ndarray, keypoints1: np.ndarray, H_0to1: np.ndarray,
                          image_size0: Sequence[float], image_size1: Sequence[float],
                          match_px: float = 3.0, unmatchable_px: float = 5.0
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Exact ground-truth matches of a homography pair.

    Keypoints of image 0 are moved by ``H_0to1`` (those of image 1 by its inverse). A keypoint
    whose projection falls outside the other image is non-matchable (-1). Otherwise its nearest
    keypoint in the other image is a candidate within ``match_px``; beyond ``unmatchable_px``
    the keypoint is non-matchable, in between unlabelled (-2). A match needs both directions to
    pick each other; -1 also needs no keypoint of the other image to have picked this one
    (:func:`dg_plugin.labels.projection.mutual_labels`); everything else is -2.

    Args:
        keypoints0: ``(N, 2)`` pixels (x, y) of image 0; ``keypoints1`` ``(M, 2)`` of image 1.
        H_0to1: ``(3, 3)``, ``x1 ~ H_0to1 x0``.
        image_size0, image_size1: (W, H).
        match_px, unmatchable_px: pixel radii above, ``match_px <= unmatchable_px``.

    Returns:
        ``gt_matches0 (N,)`` (index into keypoints1, -1 or -2) and ``gt_matches1 (M,)``, int64.
    """
    if match_px > unmatchable_px:
        raise ValueError(f"match_px ({match_px}) must not exceed unmatchable_px "
                         f"({unmatchable_px})")
    keypoints0 = np.asarray(keypoints0, dtype=np.float64).reshape(-1, 2)
    keypoints1 = np.asarray(keypoints1, dtype=np.float64).reshape(-1, 2)
    H_0to1 = np.asarray(H_0to1, dtype=np.float64)
    if H_0to1.shape != (3, 3):
        raise ValueError(f"H_0to1 has shape {H_0to1.shape} but (3, 3) is expected")
    candidates = []
    for points, other, H, size in ((keypoints0, keypoints1, H_0to1, image_size1),
                                   (keypoints1, keypoints0, np.linalg.inv(H_0to1), image_size0)):
        projected, valid = warp_points(H, points)
        inside = inside_image(projected, valid, size)
        candidates.append(directional_labels(projected, np.ones(len(points), dtype=bool),
                                             inside, other, match_px, unmatchable_px))
    return mutual_labels(candidates[0], candidates[1])


def scale_homography(H_0to1: np.ndarray, scale0: Sequence[float],
                     scale1: Sequence[float]) -> np.ndarray:
    """``H' = S1 H S0^-1`` for images resized by ``scale0`` / ``scale1`` = (sx, sy).

    Uses the pixel-centre convention: a pixel centre x of the original lands on
    ``(x + 0.5) * s - 0.5`` in the resized image, which is how ``cv2.resize`` samples.
    """
    def matrix(scale: Sequence[float]) -> np.ndarray:
        sx, sy = float(scale[0]), float(scale[1])
        return np.array([[sx, 0.0, 0.5 * sx - 0.5], [0.0, sy, 0.5 * sy - 0.5], [0.0, 0.0, 1.0]])

    H = matrix(scale1) @ np.asarray(H_0to1, dtype=np.float64) @ np.linalg.inv(matrix(scale0))
    return H / H[2, 2]


def read_homography_file(path: str | Path) -> np.ndarray:
    """A ``(3, 3)`` homography from a text file of 3 rows of 3 numbers (HPatches ``H_1_k``).

    Raises:
        FileNotFoundError / ValueError: the file is missing or not a finite, invertible 3x3
            matrix (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"homography file {path} does not exist")
    try:
        H = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as error:
        raise ValueError(f"homography file {path} is not a 3x3 matrix of numbers "
                         f"({error})") from error
    if H.shape != (3, 3) or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-12:
        raise ValueError(f"homography file {path} must hold a finite invertible 3x3 matrix, got "
                         f"shape {H.shape}")
    return H
