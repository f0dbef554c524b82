"""Textures for the street renderer: scikit-image's bundled photos as mip-mapped grey tiles.

Every photo becomes a zero-mean, unit-variance grey image (objects tint it with their own
brightness and contrast) and a mip pyramid (``cv2.pyrDown``), so that distant surfaces are
sampled from a pre-filtered level instead of aliasing; SIFT keypoints then stay put from frame
to frame. Photos are mirror-tiled, so coordinates wrap without seams. The bank is built on
first use, never at import time.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

# Order matters: texture ids in a scene index into this tuple.
TEXTURE_NAMES = ("brick", "grass", "gravel", "camera", "astronaut", "coffee", "chelsea",
                 "rocket", "text", "moon", "coins", "page", "immunohistochemistry")


def texture_id(name: str) -> int:
    """Index of a texture in :data:`TEXTURE_NAMES`."""
    if name not in TEXTURE_NAMES:
        raise ValueError(f"unknown texture {name!r}; valid: {', '.join(TEXTURE_NAMES)}")
    return TEXTURE_NAMES.index(name)


TILE = 512  # photos are resized to TILE x TILE, then mirror-tiled to a (2 TILE)^2 period


@lru_cache(maxsize=1)
def texture_bank() -> tuple[tuple[np.ndarray, ...], ...]:
    """One mip pyramid per name of :data:`TEXTURE_NAMES`: level 0 first, float32 ``(S_l, S_l)``.

    Level 0 is the photo mirror-tiled to ``2 TILE`` squared, so lookups wrap seamlessly with a
    bit mask (sizes are powers of two).
    """
    import cv2
    from skimage import data

    bank = []
    for name in TEXTURE_NAMES:
        image = np.asarray(getattr(data, name)())
        if image.ndim == 3:
            image = cv2.cvtColor(np.ascontiguousarray(image[..., :3]), cv2.COLOR_RGB2GRAY)
        grey = cv2.resize(image.astype(np.float32), (TILE, TILE), interpolation=cv2.INTER_AREA)
        grey = (grey - grey.mean()) / max(float(grey.std()), 1e-3)
        grey = np.clip(grey, -3.0, 3.0)
        grey = np.block([[grey, grey[:, ::-1]], [grey[::-1], grey[::-1, ::-1]]])
        levels = [np.ascontiguousarray(grey, np.float32)]
        while levels[-1].shape[0] > 8:
            levels.append(cv2.pyrDown(levels[-1], borderType=cv2.BORDER_WRAP))
        bank.append(tuple(levels))
    return tuple(bank)


def _bilinear(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear lookup at texel coordinates ``u`` (column), ``v`` (row); periodic wrap."""
    size = image.shape[0]
    mask = size - 1
    u0 = np.floor(u)
    v0 = np.floor(v)
    fu = (u - u0).astype(np.float32)
    fv = (v - v0).astype(np.float32)
    u0 = u0.astype(np.int64)
    v0 = v0.astype(np.int64)
    ua, ub = u0 & mask, (u0 + 1) & mask
    va, vb = (v0 & mask) * size, ((v0 + 1) & mask) * size
    flat = image.ravel()
    top = flat[va + ua] * (1 - fu) + flat[va + ub] * fu
    bottom = flat[vb + ua] * (1 - fu) + flat[vb + ub] * fu
    return top * (1 - fv) + bottom * fv


def sample_texture(pyramid: tuple[np.ndarray, ...], u: np.ndarray, v: np.ndarray,
                   lod: np.ndarray) -> np.ndarray:
    """Trilinear (mip-mapped) lookup.

    Args:
        pyramid: levels of one texture, from :func:`texture_bank`.
        u, v: ``(N,)`` texel coordinates at level 0 (column, row).
        lod: ``(N,)`` level of detail, log2 of the pixel footprint in level-0 texels.

    Returns:
        ``(N,)`` float32 values.
    """
    top = len(pyramid) - 1
    lod = np.clip(lod, 0.0, top)
    level = np.minimum(np.floor(lod).astype(np.int64), max(top - 1, 0))
    frac = (lod - level).astype(np.float32)
    out = np.empty(u.shape, np.float32)
    for lev in np.nonzero(np.bincount(level, minlength=1))[0]:
        sel = np.nonzero(level == lev)[0]
        values = []
        for k in (lev, min(lev + 1, top)):
            # Level k texel i covers level-0 texels [2^k i, 2^k (i + 1)).
            scale = 0.5 ** k
            values.append(_bilinear(pyramid[k], (u[sel] + 0.5) * scale - 0.5,
                                    (v[sel] + 0.5) * scale - 0.5))
        out[sel] = values[0] + frac[sel] * (values[1] - values[0])
    return out
