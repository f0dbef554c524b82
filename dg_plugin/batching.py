"""The per-pair dict layout shared by every datamodule and matcher, and its variable-size batching.

A *pair* is one flat dict (glue-factory style, 0/1 suffixes):

=================  ===============  ===========================================================
key                shape            meaning
=================  ===============  ===========================================================
keypoints0         (N, 2) float     pixel coordinates (x, y) in image 0
descriptors0       (N, D) float     one descriptor per keypoint
image_size0        (2,) float       (W, H) of image 0 in pixels
t0                 () float         timestamp of image 0 in seconds
K0                 (3, 3) float     optional pinhole intrinsics of image 0
T_0to1             (4, 4) float     optional relative pose: X_cam1 = T_0to1 @ X_cam0
gt_matches0        (N,) long        index into keypoints1, -1 non-matchable, -2 unlabelled
moving0            (N,) bool        the keypoint lies on an object that moved between t0, t1
=================  ===============  ===========================================================

and the same with suffix 1 (``gt_matches1`` indexes keypoints0). Extra keys (image paths,
names) are carried along as lists.

A *batch* concatenates the per-keypoint tensors of all pairs without padding, PyG style:
``keypoints0 (N_total, 2)`` with ``batch0 (N_total,)`` giving each keypoint's pair and
``ptr0 (B+1,)`` the offsets. Indices in ``gt_matches0`` / ``matches0`` stay *local* to the
pair (they index the pair's own keypoints1). Per-pair tensors are stacked: ``K0 (B, 3, 3)``,
``T_0to1 (B, 4, 4)``, ``t0 (B,)``, ``image_size0 (B, 2)``.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import Tensor

PER_KEYPOINT_KEYS = ("keypoints", "descriptors", "gt_matches", "moving", "scores", "moving_gt")
PER_PAIR_TENSOR_KEYS = ("image_size", "t", "K")
PAIR_KEYS = ("T_0to1", "T_1to0")


def _per_keypoint(key: str) -> bool:
    return key[:-1] in PER_KEYPOINT_KEYS and key[-1] in "01"


def collate_pairs(pairs: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch pairs with different keypoint counts into one flat dict (see module docstring).

    Args:
        pairs: per-pair dicts in the layout above.

    Returns:
        The batch, with ``batch0/1``, ``ptr0/1`` and ``num_pairs`` added.
    """
    if len(pairs) == 0:
        raise ValueError("collate_pairs got an empty list of pairs")
    out: dict[str, Any] = {"num_pairs": len(pairs)}
    keys = list(pairs[0].keys())
    for key in keys:
        values = [p[key] for p in pairs]
        if _per_keypoint(key):
            out[key] = torch.cat([torch.as_tensor(v) for v in values], 0)
        elif isinstance(values[0], (Tensor, float, int)) and not isinstance(values[0], bool):
            out[key] = torch.stack([torch.as_tensor(v) for v in values], 0)
        else:
            out[key] = list(values)
    for side in "01":
        counts = torch.tensor([len(p[f"keypoints{side}"]) for p in pairs], dtype=torch.long)
        out[f"ptr{side}"] = torch.cat([counts.new_zeros(1), counts.cumsum(0)])
        out[f"batch{side}"] = torch.repeat_interleave(torch.arange(len(pairs)), counts)
    return out


def is_batched(data: dict[str, Any]) -> bool:
    """True when ``data`` is a batch made by :func:`collate_pairs`."""
    return "ptr0" in data and "ptr1" in data


def ensure_batched(data: dict[str, Any]) -> dict[str, Any]:
    """Turn a single pair into a batch of one; leave a batch unchanged."""
    return data if is_batched(data) else collate_pairs([data])


def split_pairs(data: dict[str, Any]) -> list[dict[str, Any]]:
    """Inverse of :func:`collate_pairs`: the batch as a list of per-pair dicts."""
    num_pairs = int(data["ptr0"].numel() - 1)
    pairs: list[dict[str, Any]] = [{} for _ in range(num_pairs)]
    for key, value in data.items():
        if key in ("ptr0", "ptr1", "batch0", "batch1", "num_pairs"):
            continue
        for b in range(num_pairs):
            if _per_keypoint(key) or key in ("matches0", "matches1", "matching_scores0",
                                             "matching_scores1", "matchability0", "matchability1"):
                ptr = data[f"ptr{key[-1]}"]
                pairs[b][key] = value[ptr[b]: ptr[b + 1]]
            elif isinstance(value, (Tensor, list)) and len(value) == num_pairs:
                pairs[b][key] = value[b]
    return pairs


def pair_slices(ptr: Tensor) -> list[slice]:
    """``ptr (B+1,)`` -> one slice per pair into the concatenated tensors."""
    bounds = ptr.tolist()
    return [slice(bounds[b], bounds[b + 1]) for b in range(len(bounds) - 1)]
