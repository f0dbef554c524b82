"""Mutual nearest-neighbour matching on descriptors, with an optional ratio test (a baseline)."""

from __future__ import annotations

from typing import Any

import kornia.feature as KF
import torch
from torch import Tensor

from dg_plugin.batching import pair_slices
from dg_plugin.models.base import Matcher, check_pair_inputs


def mutual_nn_matches(desc0: Tensor, desc1: Tensor, ratio_threshold: float | None = None
                      ) -> tuple[Tensor, Tensor]:
    """Mutual nearest neighbours of ``desc0 (N, D)`` and ``desc1 (M, D)`` in L2 distance.

    Uses ``kornia.feature.match_mnn``, or ``match_smnn`` (mutual + Lowe's ratio test, threshold
    ``ratio_threshold``) when a ratio is given.

    Returns:
        ``indices (S, 2)`` of matched (i, j) pairs and their L2 ``distances (S,)``.
    """
    if len(desc0) == 0 or len(desc1) == 0:
        return desc0.new_zeros((0, 2), dtype=torch.long), desc0.new_zeros(0)
    if ratio_threshold is None:
        _, idxs = KF.match_mnn(desc0, desc1)
    elif len(desc0) < 2 or len(desc1) < 2:
        # the ratio test needs a second neighbour on both sides; without one it rejects all
        return desc0.new_zeros((0, 2), dtype=torch.long), desc0.new_zeros(0)
    else:
        _, idxs = KF.match_smnn(desc0, desc1, ratio_threshold)  # its distances are ratios
    idxs = idxs.long()
    return idxs, (desc0[idxs[:, 0]] - desc1[idxs[:, 1]]).norm(dim=-1)


class MutualNearestNeighbor(Matcher):
    """Mutual nearest neighbour (MNN) matcher, optionally with a ratio test.

    Args:
        ratio_threshold: Lowe's ratio (second / first neighbour distance), e.g. 0.8; None
            disables the ratio test.
        normalize: L2-normalise descriptors before matching.

    The matching score of a match is ``1 - d^2 / 2``, the cosine similarity for unit
    descriptors, clamped to [0, 1].
    """

    trainable = False

    def __init__(self, ratio_threshold: float | None = None, normalize: bool = True) -> None:
        super().__init__()
        if ratio_threshold is not None and not 0.0 < ratio_threshold <= 1.0:
            raise ValueError(f"ratio_threshold must be in (0, 1] or None, got {ratio_threshold}")
        self.ratio_threshold = ratio_threshold
        self.normalize = normalize

    def match(self, data: dict[str, Any]) -> dict[str, Any]:
        check_pair_inputs(data)
        desc0, desc1 = data["descriptors0"], data["descriptors1"]
        if self.normalize:
            desc0 = torch.nn.functional.normalize(desc0, dim=-1)
            desc1 = torch.nn.functional.normalize(desc1, dim=-1)
        matches0 = torch.full((len(desc0),), -1, dtype=torch.long, device=desc0.device)
        matches1 = torch.full((len(desc1),), -1, dtype=torch.long, device=desc1.device)
        scores0 = desc0.new_zeros(len(desc0))
        scores1 = desc1.new_zeros(len(desc1))
        for s0, s1 in zip(pair_slices(data["ptr0"]), pair_slices(data["ptr1"])):
            idxs, dists = mutual_nn_matches(desc0[s0], desc1[s1], self.ratio_threshold)
            i, j = idxs[:, 0] + s0.start, idxs[:, 1] + s1.start
            score = (1.0 - dists.square() / 2).clamp(0.0, 1.0)
            matches0[i], matches1[j] = idxs[:, 1], idxs[:, 0]
            scores0[i], scores1[j] = score, score
        return {"matches0": matches0, "matches1": matches1,
                "matching_scores0": scores0, "matching_scores1": scores1}
