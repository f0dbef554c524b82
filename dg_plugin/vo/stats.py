"""Paired comparisons of trajectories: per-scene ATE ratios and their bootstrap intervals.

Two matchers run on the same K scenes give K paired ATEs. The statistic is the mean of the
per-scene ratios ``ate_model / ate_reference``; its 95% interval is the percentile bootstrap over
scenes (resampling the scenes with replacement keeps each scene's pair together). A ranking is
stated only where the interval excludes 1: below 1 the model drifts less than the reference,
above 1 more; otherwise the scenes do not tell them apart.

Why not scipy.stats.bootstrap: it is used as the independent check in the tests; here the
resampling is a few lines of numpy with a seeded generator, so the reported interval is exactly
reproducible from the results file.
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Sequence

import numpy as np


def paired_samples(model: Sequence[float], reference: Sequence[float], unit: str,
                   what: str) -> tuple[np.ndarray, np.ndarray]:
    """``(K,)`` float64 arrays of two matchers' values on the same K samples (scenes, pairs).

    Raises:
        ValueError: the counts differ, or there is no sample; the message names ``unit`` (what
            a sample is) and ``what`` (the statistic that needs them).
    """
    model = np.asarray(model, np.float64).reshape(-1)
    reference = np.asarray(reference, np.float64).reshape(-1)
    if model.shape != reference.shape:
        raise ValueError(f"model has {model.size} {unit} but reference has {reference.size}; "
                         f"{what} need the same {unit}")
    if model.size == 0:
        raise ValueError(f"{what} need at least one of the {unit}, got none")
    return model, reference


def paired_ratio(model: Sequence[float], reference: Sequence[float], confidence: float = 0.95,
                 resamples: int = 10_000, seed: int = 0) -> dict[str, float | int | str | None]:
    """Mean per-scene ratio ``model / reference`` with a percentile bootstrap interval.

    Args:
        model, reference: (K,) ATEs of the same K scenes, metres, all finite and > 0.
        confidence: of the interval, in (0, 1).
        resamples: bootstrap resamples.
        seed: of the resampling generator.

    Returns:
        ``{"scenes", "mean", "low", "high", "verdict"}``: ``verdict`` is ``"lower"`` (the
        interval lies below 1), ``"higher"`` (above 1) or ``"undecided"``; with one scene the
        interval is None and the verdict undecided.
    """
    model, reference = paired_samples(model, reference, "scenes", "the ratios")
    for name, values in (("model", model), ("reference", reference)):
        if not (np.isfinite(values).all() and (values > 0).all()):
            raise ValueError(f"{name} ATEs must be finite and > 0, got {values.tolist()}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must lie in (0, 1), got {confidence}")
    ratios = model / reference
    out: dict[str, float | int | str | None] = {"scenes": int(ratios.size),
                                                "mean": float(ratios.mean()), "low": None,
                                                "high": None, "verdict": "undecided"}
    if ratios.size < 2:
        return out
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, ratios.size, size=(int(resamples), ratios.size))
    means = ratios[picks].mean(axis=1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    out["low"], out["high"] = float(low), float(high)
    out["verdict"] = "lower" if high < 1.0 else "higher" if low > 1.0 else "undecided"
    return out


def samples_to_exclude(gap: float, spread: float, z: float) -> int | None:
    """The sample count at which a normal-approximation interval of a mean, ``z * spread /
    sqrt(K)`` wide on each side, no longer reaches a value ``gap`` away from the mean:
    ``ceil((z * spread / |gap|)^2)``; None for ``gap == 0`` (no count does)."""
    if gap == 0.0:
        return None
    return math.ceil((z * spread / abs(gap)) ** 2)


def scenes_to_decide(model: Sequence[float], reference: Sequence[float],
                     confidence: float = 0.95) -> int | None:
    """How many scenes the ranking needs: the smallest ``K`` at which the normal-approximation
    interval of the mean ratio, ``z * s / sqrt(K)`` wide on each side (``s``: the standard
    deviation of the measured per-scene ratios), no longer reaches 1 from the measured mean
    (:func:`samples_to_exclude`).

    This is the rule by which the scene count is chosen: run a pilot of ``K`` scenes, and if its
    interval still contains 1, this number says how many more a decision would take at the
    pilot's spread (at least 2). None with fewer than two scenes or a mean ratio of exactly 1
    (no number of scenes decides).
    """
    ratios = np.asarray(model, np.float64).reshape(-1) / np.asarray(reference,
                                                                   np.float64).reshape(-1)
    if ratios.size < 2:
        return None
    z = NormalDist().inv_cdf(0.5 + confidence / 2.0)
    needed = samples_to_exclude(float(ratios.mean()) - 1.0, float(ratios.std(ddof=1)), z)
    return None if needed is None else max(2, needed)


__all__ = ["paired_ratio", "samples_to_exclude", "scenes_to_decide"]
