"""Edge construction of dg_plugin.graph against brute-force numpy computations."""

import numpy as np
import pytest
import torch

from dg_plugin.graph import (cross_topk_edges, mutual_nearest_matches, self_knn_edges,
                             to_node_edges)


def _ptr(sizes):
    return torch.tensor([0, *np.cumsum(sizes).tolist()])


def _sources_by_target(edges):
    """{target: set(sources)} of an edge_index (2, E)."""
    out = {}
    for source, target in edges.T.tolist():
        out.setdefault(target, set()).add(source)
    return out


def test_self_edges_link_k_nearest_brute_force():
    generator = torch.Generator().manual_seed(0)
    sizes, k = [7, 15, 12], 4
    keypoints = torch.rand(sum(sizes), 2, generator=generator, dtype=torch.float64) * 100
    edges = self_knn_edges(keypoints, _ptr(sizes), k)
    assert edges.shape == (2, sum(sizes) * k)
    by_target = _sources_by_target(edges)
    points = keypoints.numpy()
    start = 0
    for size in sizes:
        for i in range(start, start + size):
            others = [j for j in range(start, start + size) if j != i]
            distance = [np.linalg.norm(points[i] - points[j]) for j in others]
            expected = {others[j] for j in np.argsort(distance)[:k]}
            assert by_target[i] == expected
        start += size


def test_self_edges_cap_k_and_skip_single_keypoints():
    keypoints = torch.tensor([[0.0, 0.0], [5.0, 5.0], [1.0, 0.0], [3.0, 3.0], [9.0, 9.0]])
    # Pairs of 1, 0 and 4 keypoints: the single keypoint has no neighbour, the pair of 4 has 3.
    edges = self_knn_edges(keypoints, _ptr([1, 0, 4]), k=10)
    assert edges.shape == (2, 4 * 3)
    by_target = _sources_by_target(edges)
    assert 0 not in by_target and 0 not in edges[0].tolist()
    for i in range(1, 5):
        assert by_target[i] == set(range(1, 5)) - {i}


def test_cross_edges_link_top_k_similar():
    generator = torch.Generator().manual_seed(1)
    sizes0, sizes1, k = [6, 11], [9, 5], 3
    descriptors0 = torch.randn(sum(sizes0), 8, generator=generator, dtype=torch.float64)
    descriptors1 = torch.randn(sum(sizes1), 8, generator=generator, dtype=torch.float64)
    edges_0to1, edges_1to0 = cross_topk_edges(descriptors0, descriptors1, _ptr(sizes0),
                                              _ptr(sizes1), k)
    assert edges_0to1.shape == (2, sum(sizes1) * k)
    assert edges_1to0.shape == (2, sum(sizes0) * k)
    d0 = descriptors0.numpy() / np.linalg.norm(descriptors0.numpy(), axis=1, keepdims=True)
    d1 = descriptors1.numpy() / np.linalg.norm(descriptors1.numpy(), axis=1, keepdims=True)
    from_0, from_1 = _sources_by_target(edges_0to1), _sources_by_target(edges_1to0)
    starts0, starts1 = np.cumsum([0] + sizes0), np.cumsum([0] + sizes1)
    for b in range(2):
        block0 = range(starts0[b], starts0[b + 1])
        block1 = range(starts1[b], starts1[b + 1])
        similarity = d0[list(block0)] @ d1[list(block1)].T
        for row, i in enumerate(block0):
            expected = {block1[j] for j in np.argsort(-similarity[row])[:k]}
            assert from_1[i] == expected
        for column, j in enumerate(block1):
            expected = {block0[i] for i in np.argsort(-similarity[:, column])[:k]}
            assert from_0[j] == expected


def test_cross_edges_cap_k_and_skip_empty_images():
    generator = torch.Generator().manual_seed(2)
    descriptors0 = torch.randn(5 + 3, 4, generator=generator)
    descriptors1 = torch.randn(2 + 0, 4, generator=generator)
    edges_0to1, edges_1to0 = cross_topk_edges(descriptors0, descriptors1, _ptr([5, 3]),
                                              _ptr([2, 0]), k=10)
    # Pair 0: 5 x 2 keypoints -> every image-0 keypoint gets both, every image-1 keypoint all 5.
    # Pair 1 has no image-1 keypoint -> no cross edge at all.
    assert edges_1to0.shape == (2, 5 * 2)
    assert edges_0to1.shape == (2, 2 * 5)
    assert _sources_by_target(edges_1to0) == {i: {0, 1} for i in range(5)}
    assert _sources_by_target(edges_0to1) == {j: set(range(5)) for j in range(2)}


def test_edges_never_cross_pairs():
    generator = torch.Generator().manual_seed(3)
    sizes0, sizes1 = [4, 9, 1, 13], [8, 2, 6, 13]
    keypoints0 = torch.rand(sum(sizes0), 2, generator=generator)
    keypoints1 = torch.rand(sum(sizes1), 2, generator=generator)
    batch0 = torch.repeat_interleave(torch.arange(4), torch.tensor(sizes0))
    batch1 = torch.repeat_interleave(torch.arange(4), torch.tensor(sizes1))
    for keypoints, sizes, batch in ((keypoints0, sizes0, batch0), (keypoints1, sizes1, batch1)):
        edges = self_knn_edges(keypoints, _ptr(sizes), k=5)
        assert torch.equal(batch[edges[0]], batch[edges[1]])
        assert (edges[0] != edges[1]).all()
    edges_0to1, edges_1to0 = cross_topk_edges(torch.randn(sum(sizes0), 4, generator=generator),
                                              torch.randn(sum(sizes1), 4, generator=generator),
                                              _ptr(sizes0), _ptr(sizes1), k=5)
    assert torch.equal(batch0[edges_0to1[0]], batch1[edges_0to1[1]])
    assert torch.equal(batch1[edges_1to0[0]], batch0[edges_1to0[1]])


def test_mutual_nearest_matches_hand_made():
    similarity = torch.tensor([[0.9, 0.1, 0.0],
                               [0.8, 0.2, 0.3],
                               [0.0, -0.5, -0.4]])
    # Row 0 <-> column 0 mutual; row 1's best is column 0 (taken by row 0): no match;
    # row 2's best is column 0 too. Column 2's best is row 1 but row 1 prefers column 0.
    index0, index1, weights = mutual_nearest_matches(similarity)
    assert index0.tolist() == [0] and index1.tolist() == [0]
    assert weights.tolist() == pytest.approx([0.9])
    # Negative similarity is clamped to zero weight.
    index0, index1, weights = mutual_nearest_matches(torch.tensor([[-0.3, -0.9], [-0.8, -0.2]]))
    assert index0.tolist() == [0, 1] and index1.tolist() == [0, 1]
    assert weights.tolist() == [0.0, 0.0]


def test_to_node_edges_shifts_image1_indices():
    edges = torch.tensor([[0, 2], [1, 0]])
    assert to_node_edges(edges, 0, 10).tolist() == [[0, 2], [11, 10]]
    assert to_node_edges(edges, 10, 0).tolist() == [[10, 12], [1, 0]]
