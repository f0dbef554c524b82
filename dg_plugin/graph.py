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

import ctypes

import torch
import torch.nn.functional as F
from torch import Tensor

from dg_plugin import native
from dg_plugin.batching import pair_slices


def _empty_edges(device: torch.device) -> Tensor:
    return torch.empty(2, 0, dtype=torch.long, device=device)


def topk_indices(values: Tensor, k: int, dim: int = 1, largest: bool = True) -> Tensor:
    """``values.topk(k, dim, largest).indices`` with exact ties broken towards the lower index.

    ``torch.topk`` leaves the choice among equal values at the k-th place unspecified (on CPU it
    depends on whether it partially sorts or selects), and SIFT returns one location several
    times, once per orientation, so equal distances are common. Taking the lower index, as
    ONNX's ``TopK`` does, makes the graph a function of the input (and the exported model,
    :mod:`dg_plugin.onnx`, equal to this one). The result is the first ``k`` of
    ``values.argsort(dim, descending=largest, stable=True)``: ordered by value, equal values by
    index (``torch.topk`` orders equal values inside the ``k`` arbitrarily too). Only rows with a
    tie at the k-th place are sorted (stable) again.
    """
    if dim == 0:
        # topk along rows of a contiguous copy: 2.4x faster than along the strided dim (4096^2).
        return topk_indices(values.T.contiguous(), k, 1, largest).T
    if k >= values.shape[1]:
        return values.argsort(dim=1, descending=largest, stable=True)[:, :k]
    top = values.topk(k + 1, dim=1, largest=largest)
    indices = _order_ties_by_index(values, top.indices[:, :k], largest)
    tied = top.values[:, k - 1] == top.values[:, k]
    if bool(tied.any()):
        rows = torch.nonzero(tied).squeeze(1)
        indices[rows] = _lowest_index_topk(values[rows], top.values[rows, k - 1:k], k, largest)
    return indices


def _order_ties_by_index(values: Tensor, indices: Tensor, largest: bool) -> Tensor:
    """``indices (R, k)`` of the best ``k`` of each row of ``values`` reordered by value, equal
    values by index: a stable sort by value of the indices sorted first (``(R, k)`` only)."""
    indices = indices.sort(dim=1).values
    order = values.gather(1, indices).argsort(dim=1, descending=largest, stable=True)
    return indices.gather(1, order)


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


def squared_pixel_distance(points0: Tensor, points1: Tensor) -> Tensor:
    """``(N, M)`` squared distances ``(x0 - x1)^2 + (y0 - y1)^2`` of ``(N, 2)`` and ``(M, 2)``.

    Written out as separate subtractions, products and one sum (no matrix product, no ``pow``):
    each rounds once, so this, its ONNX export (:func:`dg_plugin.onnx.pixel_distance`) and the
    native kernel give the same bits, and near ties order the same way everywhere.
    """
    dx = points0[:, None, 0] - points1[None, :, 0]
    dy = points0[:, None, 1] - points1[None, :, 1]
    return dx * dx + dy * dy


def _native_self_knn(points: Tensor, k: int) -> Tensor | None:
    """The first ``k`` of each row of ``squared_pixel_distance(points, points)`` with an
    infinite diagonal, as :func:`topk_indices` (smallest) returns them, by the C kernel
    (``dg_plugin/native/graph.c``): distances computed on the fly, no ``(n, n)`` matrix.
    ``(n, k)``, or None where the kernel is unavailable or cannot take ``points (n, 2)``
    (not CPU float32, autograd, or not finite: the reference decides those orders)."""
    library = native.library("graph")
    if library is None or points.dtype != torch.float32:
        return None
    xs, ys = points[:, 0].contiguous(), points[:, 1].contiguous()
    if not native.usable(xs, ys) or not bool(torch.isfinite(points).all()):
        return None
    n = points.shape[0]
    neighbours = torch.empty(n, k, dtype=torch.long)
    status = library.dg_self_knn(native.pointer(xs), native.pointer(ys), ctypes.c_int64(n),
                                 ctypes.c_int64(k), native.pointer(neighbours), native.threads())
    if status == 2:
        raise MemoryError(f"self kNN kernel: no memory for rows of {n} distances")
    if status:
        raise ValueError(f"self kNN kernel got k={k} for {n} keypoints")
    return neighbours


def self_knn_edges(keypoints: Tensor, ptr: Tensor, k: int) -> Tensor:
    """Link every keypoint to its ``k`` nearest keypoints of the same image (itself excluded).

    Distances are :func:`squared_pixel_distance`; on CPU float32 without autograd a C kernel
    (:mod:`dg_plugin.native`) computes the same edges without the ``(N_b, N_b)`` matrix.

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
        neighbours = _native_self_knn(points, k_pair)  # (n, k_pair)
        if neighbours is None:
            distance = squared_pixel_distance(points, points)
            distance.fill_diagonal_(float("inf"))
            neighbours = topk_indices(distance, k_pair, largest=False)
        targets = torch.arange(n, device=points.device).repeat_interleave(k_pair)
        edges.append(torch.stack([neighbours.reshape(-1), targets]) + pair.start)
    return torch.cat(edges, 1) if edges else _empty_edges(keypoints.device)


def descriptor_similarity(descriptors0: Tensor, descriptors1: Tensor,
                          out: Tensor | None = None) -> Tensor:
    """Cosine similarity ``(N, M)``: the dot product of the L2-normalised descriptors
    (written into ``out``, an ``(N, M)`` matrix or block of one, when given; 2-D inputs)."""
    normalized0 = F.normalize(descriptors0, dim=-1)
    normalized1 = F.normalize(descriptors1, dim=-1).transpose(-1, -2)
    if out is None:
        return normalized0 @ normalized1
    return torch.mm(normalized0, normalized1, out=out)


def _native_cross_topk(similarity: Tensor, k_row: int, k_col: int
                       ) -> tuple[Tensor, Tensor] | None:
    """``topk_indices(similarity, k_row)`` ``(n, k_row)`` and ``topk_indices(similarity, k_col,
    dim=0).T`` ``(m, k_col)`` in one pass over ``similarity (n, m)`` by the C kernel
    (``dg_plugin/native/graph.c``), without the transposed copy. None where the kernel is
    unavailable or cannot take ``similarity``, and when it holds a NaN (torch's NaN order is the
    reference's business; the kernel notices NaN in its pass, no extra check)."""
    library = native.library("graph")
    n, m = similarity.shape
    # contiguous, or the (n, m) block of a wider matrix (DynamicGlue's output buffer)
    rows_ok = similarity.stride(1) == 1 and similarity.stride(0) >= m
    if (library is None or similarity.dtype != torch.float32 or similarity.device.type != "cpu"
            or not rows_ok or (torch.is_grad_enabled() and similarity.requires_grad)):
        return None
    sources1 = torch.empty(n, k_row, dtype=torch.long)
    sources0 = torch.empty(m, k_col, dtype=torch.long)
    status = library.dg_cross_topk(native.pointer(similarity), ctypes.c_int64(similarity.stride(0)),
                                   ctypes.c_int64(n),
                                   ctypes.c_int64(m), ctypes.c_int64(k_row), ctypes.c_int64(k_col),
                                   native.pointer(sources1), native.pointer(sources0),
                                   native.threads())
    if status == 3:
        return None
    if status == 2:
        raise MemoryError(f"cross top-k kernel: no memory for a {n} x {m} similarity")
    if status:
        raise ValueError(f"cross top-k kernel got k={k_row}, {k_col} for a {n} x {m} similarity")
    return sources1, sources0


def _row_and_column_argmax(similarity: Tensor) -> tuple[Tensor, Tensor]:
    """``best1 (n,)``, ``best0 (m,)``: the first index of each row's / column's maximum."""
    # argmax along rows of a contiguous copy: 1.9x faster than dim=0 at 4096^2.
    return similarity.argmax(dim=1), similarity.T.contiguous().argmax(dim=1)


def cross_topk_edges(descriptors0: Tensor, descriptors1: Tensor, ptr0: Tensor, ptr1: Tensor,
                     k: int, similarities: list[Tensor] | None = None,
                     argmaxes: list[tuple[Tensor, Tensor]] | None = None,
                     buffers: list[Tensor] | None = None) -> tuple[Tensor, Tensor]:
    """Link every keypoint to the ``k`` most similar descriptors of the other image of its pair.

    Similarity is :func:`descriptor_similarity` (cosine), per pair. On CPU float32 without
    autograd a C kernel (:mod:`dg_plugin.native`) takes the top-k along rows and columns (and
    so the argmaxes) in one pass over the similarity.

    Args:
        descriptors0: ``(N_total, D)`` descriptors (or embeddings) of image 0.
        descriptors1: ``(M_total, D)`` of image 1.
        ptr0: ``(B+1,)`` offsets of image 0; ``ptr1`` the same for image 1.
        k: sources per target, capped at the other image's keypoint count.
        similarities: when a list is given, each pair's ``(N_b, M_b)`` similarity is appended
            to it (so a caller reuses the one matrix product instead of computing it again).
        argmaxes: when a list is given, each pair's ``(best1 (N_b,), best0 (M_b,))`` is appended:
            the first index of the maximum of each row / column of the similarity, as
            :func:`mutual_nearest_matches` takes them (-1 where the other image is empty).
        buffers: optional, one float tensor per pair with at least ``(N_b, M_b)`` elements in
            its leading block (DynamicGlue passes its ``(N_b + 1, M_b + 1)`` log-assignment
            outputs): each similarity is written into ``buffer[:N_b, :M_b]`` instead of a new
            matrix, which saves a fresh ``(N, M)`` allocation (its page faults cost as much as
            the product at 4096 x 4096 on these CPUs). The ``similarities`` are then those views.

    Returns:
        ``edges_0to1 (2, E01)``: row 0 indexes ``descriptors0`` (source), row 1 ``descriptors1``
        (target), ``min(k, N_b)`` sources per keypoint of image 1; and ``edges_1to0 (2, E10)``:
        row 0 indexes ``descriptors1`` (source), row 1 ``descriptors0`` (target). Each target's
        sources are ordered by decreasing similarity, equal values by index
        (:func:`topk_indices`).
    """
    device = descriptors0.device
    edges_0to1, edges_1to0 = [], []
    for b, (pair0, pair1) in enumerate(zip(pair_slices(ptr0), pair_slices(ptr1))):
        n, m = pair0.stop - pair0.start, pair1.stop - pair1.start
        if n == 0 or m == 0:
            if similarities is not None:
                similarities.append(descriptors0.new_empty(n, m))
            if argmaxes is not None:
                argmaxes.append((torch.full((n,), -1, device=device),
                                 torch.full((m,), -1, device=device)))
            continue
        out = None if buffers is None else buffers[b][:n, :m]
        similarity = descriptor_similarity(descriptors0[pair0], descriptors1[pair1],
                                           out=out)  # (n, m)
        if similarities is not None:
            similarities.append(similarity)
        k_from1, k_from0 = min(k, m), min(k, n)
        native_sources = _native_cross_topk(similarity, k_from1, k_from0)
        if native_sources is not None:
            sources1, sources0 = native_sources  # (n, k_from1), (m, k_from0)
            if argmaxes is not None:
                argmaxes.append((sources1[:, 0], sources0[:, 0]))  # top-1 = first maximum
        else:
            sources1 = topk_indices(similarity, k_from1)  # (n, k): image-1 sources of each i
            sources0 = topk_indices(similarity, k_from0, dim=0).T  # (m, k): image-0 sources of j
            if argmaxes is not None:
                argmaxes.append(_row_and_column_argmax(similarity))
        targets0 = torch.arange(n, device=device).repeat_interleave(k_from1)
        edges_1to0.append(torch.stack([sources1.reshape(-1) + pair1.start,
                                       targets0 + pair0.start]))
        targets1 = torch.arange(m, device=device).repeat_interleave(k_from0)
        edges_0to1.append(torch.stack([sources0.reshape(-1) + pair0.start,
                                       targets1 + pair1.start]))
    edges_0to1_t = torch.cat(edges_0to1, 1) if edges_0to1 else _empty_edges(device)
    edges_1to0_t = torch.cat(edges_1to0, 1) if edges_1to0 else _empty_edges(device)
    return edges_0to1_t, edges_1to0_t


def mutual_nearest_matches(similarity: Tensor, best1: Tensor | None = None,
                           best0: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Mutual nearest neighbours of one pair's similarity matrix.

    Args:
        similarity: ``(N, M)`` cosine similarities.
        best1: ``(N,)`` the first index of each row's maximum, when already known (the
            ``argmaxes`` of :func:`cross_topk_edges`); computed here when None.
        best0: ``(M,)`` the same for each column; given together with ``best1``.

    Returns:
        ``index0 (K,)``, ``index1 (K,)`` of the mutual row/column maxima and their ``weights (K,)``,
        the similarity clamped to ``[0, 1]`` (anti-correlated descriptors give no support).
    """
    n, m = similarity.shape
    if (best1 is None) != (best0 is None):
        raise ValueError("best1 and best0 are given together or not at all")
    if best1 is not None and (tuple(best1.shape) != (n,) or tuple(best0.shape) != (m,)):
        raise ValueError(f"best1 of shape {tuple(best1.shape)} and best0 of shape "
                         f"{tuple(best0.shape)} do not fit a similarity of shape {(n, m)}")
    if n == 0 or m == 0:
        empty = torch.empty(0, dtype=torch.long, device=similarity.device)
        return empty, empty, similarity.new_empty(0)
    if best1 is None:
        best1, best0 = _row_and_column_argmax(similarity)
    index0 = torch.arange(n, device=similarity.device)
    mutual = best0[best1] == index0
    index0, index1 = index0[mutual], best1[mutual]
    return index0, index1, similarity[index0, index1].clamp(0.0, 1.0)


def to_node_edges(edges: Tensor, source_offset: int, target_offset: int) -> Tensor:
    """Shift ``edge_index (2, E)`` from per-image keypoint indices to node indices."""
    offsets = torch.tensor([[source_offset], [target_offset]], device=edges.device)
    return edges + offsets
