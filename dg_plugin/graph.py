"""The sparse graph DynamicGlue attends over, built from tensors without torch_cluster.

Indices here follow the batch layout of :mod:`dg_plugin.batching`: keypoints of image 0 of all
pairs are concatenated into ``(N_total, .)`` tensors with offsets ``ptr0 (B+1,)``, and the same for
image 1. The functions work one pair at a time (a dense ``(N_b, M_b)`` distance or similarity
matrix per pair at most), so edges never join keypoints of two different pairs.

Edges use the PyG convention: ``edge_index[0]`` is the source (the neighbour whose message is
sent), ``edge_index[1]`` the target (the node that aggregates). Each node *receives* from its
``k`` neighbours. ``k`` is capped by the number of candidates, so small images work.

The model's node layout (:func:`to_node_edges`) stacks all image-0 nodes of the batch
first and all image-1 nodes after them: node ``n`` of image 0 is ``n`` and node ``m`` of image 1
is ``N_total + m``, with ``batch = cat(batch0, batch1)`` giving the pair (= the PyG graph).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from dg_plugin.batching import pair_slices


def _empty_edges(device: torch.device) -> Tensor:
    return torch.empty(2, 0, dtype=torch.long, device=device)


def topk_indices(values: Tensor, k: int, dim: int = 1, largest: bool = True) -> Tensor:
    """``values.topk(k, dim, largest).indices`` with exact ties broken towards the lower index.

    ``torch.topk`` leaves the choice among equal values at the k-th place unspecified (on CPU it
    depends on whether it partially sorts or selects), and SIFT returns one location several
    times, once per orientation, so equal distances are common. Taking the lower index, as
    ONNX's ``TopK`` does, makes the graph a function of the input (and the exported model,
    :mod:`dg_plugin.onnx`, equal to this one). Only rows with a tie at the k-th place are
    sorted (stable) again.
    """
    if dim == 0:
        # topk along rows of a contiguous copy: 2.4x faster than along the strided dim (4096^2).
        return topk_indices(values.T.contiguous(), k, 1, largest).T
    if k >= values.shape[1]:
        return values.topk(k, dim=1, largest=largest).indices
    top = values.topk(k + 1, dim=1, largest=largest)
    indices = top.indices[:, :k]
    tied = top.values[:, k - 1] == top.values[:, k]
    if bool(tied.any()):
        rows = torch.nonzero(tied).squeeze(1)
        indices = indices.clone()
        indices[rows] = _lowest_index_topk(values[rows], top.values[rows, k - 1:k], k, largest)
    return indices


def _lowest_index_topk(values: Tensor, kth: Tensor, k: int, largest: bool) -> Tensor:
    """The first ``k`` of ``values.argsort(dim=1, descending=largest, stable=True)`` for rows
    whose k-th best value is ``kth (R, 1)``, without sorting whole rows.

    Every value better than ``kth`` is kept, then the lowest-index values equal to it up to
    ``k``; the ``k`` kept are ordered by value, ties by index (as the stable sort orders them).
    Sorting the rows of 4096 distances was 8 % of DynamicGlue's forward on SIFT at 4096
    keypoints, where repeated locations make many rows tie.
    """
    if bool(torch.isnan(values).any()):  # NaN order is the sort's business
        return values.argsort(dim=1, descending=largest, stable=True)[:, :k]
    better = values > kth if largest else values < kth
    equal = values == kth
    needed = k - better.sum(dim=1, keepdim=True)
    keep = better | (equal & (equal.cumsum(dim=1) <= needed))
    kept = torch.nonzero(keep)[:, 1].view(values.shape[0], k)  # row-major: by index per row
    order = values.gather(1, kept).argsort(dim=1, descending=largest, stable=True)
    return kept.gather(1, order)


def self_knn_edges(keypoints: Tensor, ptr: Tensor, k: int) -> Tensor:
    """Link every keypoint to its ``k`` nearest keypoints of the same image (itself excluded).

    Args:
        keypoints: ``(N_total, 2)`` pixel coordinates (x, y) of one image side of a batch.
        ptr: ``(B+1,)`` pair offsets into ``keypoints``.
        k: neighbours per keypoint; capped at ``N_b - 1`` for a pair with ``N_b`` keypoints.

    Returns:
        ``edge_index (2, E)`` into ``keypoints`` with ``E = sum_b N_b * min(k, N_b - 1)``;
        ``edge_index[0]`` is the neighbour, ``edge_index[1]`` the keypoint it links to. Each
        target's sources are sorted by increasing distance (exact ties: lower index first,
        :func:`topk_indices`).
    """
    edges = []
    for pair in pair_slices(ptr):
        points = keypoints[pair]
        n = points.shape[0]
        k_pair = min(k, n - 1)
        if k_pair <= 0:
            continue
        distance = torch.cdist(points, points)
        distance.fill_diagonal_(float("inf"))
        neighbours = topk_indices(distance, k_pair, largest=False)  # (n, k_pair)
        targets = torch.arange(n, device=points.device).repeat_interleave(k_pair)
        edges.append(torch.stack([neighbours.reshape(-1), targets]) + pair.start)
    return torch.cat(edges, 1) if edges else _empty_edges(keypoints.device)


def descriptor_similarity(descriptors0: Tensor, descriptors1: Tensor) -> Tensor:
    """Cosine similarity ``(N, M)``: the dot product of the L2-normalised descriptors."""
    return F.normalize(descriptors0, dim=-1) @ F.normalize(descriptors1, dim=-1).transpose(-1, -2)


def cross_topk_edges(descriptors0: Tensor, descriptors1: Tensor, ptr0: Tensor, ptr1: Tensor,
                     k: int, similarities: list[Tensor] | None = None) -> tuple[Tensor, Tensor]:
    """Link every keypoint to the ``k`` most similar descriptors of the other image of its pair.

    Similarity is :func:`descriptor_similarity` (cosine), per pair.

    Args:
        descriptors0: ``(N_total, D)`` descriptors (or embeddings) of image 0.
        descriptors1: ``(M_total, D)`` of image 1.
        ptr0: ``(B+1,)`` offsets of image 0; ``ptr1`` the same for image 1.
        k: sources per target, capped at the other image's keypoint count.
        similarities: when a list is given, each pair's ``(N_b, M_b)`` similarity is appended
            to it (so a caller reuses the one matrix product instead of computing it again).

    Returns:
        ``edges_0to1 (2, E01)``: row 0 indexes ``descriptors0`` (source), row 1 ``descriptors1``
        (target), ``min(k, N_b)`` sources per keypoint of image 1; and ``edges_1to0 (2, E10)``:
        row 0 indexes ``descriptors1`` (source), row 1 ``descriptors0`` (target).
    """
    device = descriptors0.device
    edges_0to1, edges_1to0 = [], []
    for pair0, pair1 in zip(pair_slices(ptr0), pair_slices(ptr1)):
        n, m = pair0.stop - pair0.start, pair1.stop - pair1.start
        if n == 0 or m == 0:
            if similarities is not None:
                similarities.append(descriptors0.new_empty(n, m))
            continue
        similarity = descriptor_similarity(descriptors0[pair0], descriptors1[pair1])  # (n, m)
        if similarities is not None:
            similarities.append(similarity)
        k_from1 = min(k, m)
        sources1 = topk_indices(similarity, k_from1)  # (n, k): image-1 sources of each i
        targets0 = torch.arange(n, device=device).repeat_interleave(k_from1)
        edges_1to0.append(torch.stack([sources1.reshape(-1) + pair1.start,
                                       targets0 + pair0.start]))
        k_from0 = min(k, n)
        sources0 = topk_indices(similarity, k_from0, dim=0).T  # (m, k): image-0 sources of j
        targets1 = torch.arange(m, device=device).repeat_interleave(k_from0)
        edges_0to1.append(torch.stack([sources0.reshape(-1) + pair0.start,
                                       targets1 + pair1.start]))
    edges_0to1_t = torch.cat(edges_0to1, 1) if edges_0to1 else _empty_edges(device)
    edges_1to0_t = torch.cat(edges_1to0, 1) if edges_1to0 else _empty_edges(device)
    return edges_0to1_t, edges_1to0_t


def mutual_nearest_matches(similarity: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours of one pair's similarity matrix.

    Args:
        similarity: ``(N, M)`` cosine similarities.

    Returns:
        ``index0 (K,)``, ``index1 (K,)`` of the mutual row/column maxima and their ``weights (K,)``,
        the similarity clamped to ``[0, 1]`` (anti-correlated descriptors give no support).
    """
    n, m = similarity.shape
    if n == 0 or m == 0:
        empty = torch.empty(0, dtype=torch.long, device=similarity.device)
        return empty, empty, similarity.new_empty(0)
    best1 = similarity.argmax(dim=1)  # (n,)
    best0 = similarity.T.contiguous().argmax(dim=1)  # (m,); 1.9x faster than dim=0 at 4096^2
    index0 = torch.arange(n, device=similarity.device)
    mutual = best0[best1] == index0
    index0, index1 = index0[mutual], best1[mutual]
    return index0, index1, similarity[index0, index1].clamp(0.0, 1.0)


def to_node_edges(edges: Tensor, source_offset: int, target_offset: int) -> Tensor:
    """Shift ``edge_index (2, E)`` from per-image keypoint indices to node indices."""
    offsets = torch.tensor([[source_offset], [target_offset]], device=edges.device)
    return edges + offsets
