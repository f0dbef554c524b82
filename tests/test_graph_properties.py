"""Property-based tests of graph formation (dg_plugin.graph) and of the model on random batches.

Random pair sizes including 0 and 1, and random duplicated keypoints and descriptors, must give
finite outputs with consistent shapes. Metrics have their own properties in test_metrics.py.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from dg_plugin.batching import collate_pairs
from dg_plugin.geometry import cross_edge_features, normalize_keypoints, weighted_fundamental
from dg_plugin.graph import (cross_topk_edges, descriptor_similarity, mutual_nearest_matches,
                             self_knn_edges, to_node_edges)
from dg_plugin.models.dynamicglue import DynamicGlue

DIM = 8
W, H = 64.0, 48.0


@st.composite
def side(draw, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` keypoints and descriptors on a coarse grid, with some rows copied (duplicates)."""
    generator = torch.Generator().manual_seed(seed)
    keypoints = torch.randint(0, 4, (n, 2), generator=generator).float() * torch.tensor([W, H]) / 4
    descriptors = torch.randn(n, DIM, generator=generator)
    if n > 1:
        copies = draw(st.lists(st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)),
                               max_size=n))
        for source, target in copies:
            keypoints[target] = keypoints[source]
            descriptors[target] = descriptors[source]
    return keypoints, descriptors


@st.composite
def batches(draw) -> tuple[list[int], list[int], dict]:
    sizes0 = draw(st.lists(st.integers(0, 7), min_size=1, max_size=3))
    sizes1 = draw(st.lists(st.integers(0, 7), min_size=len(sizes0), max_size=len(sizes0)))
    seed = draw(st.integers(0, 2**16))
    pairs = []
    for b, (n, m) in enumerate(zip(sizes0, sizes1)):
        keypoints0, descriptors0 = draw(side(n, seed + 2 * b))
        keypoints1, descriptors1 = draw(side(m, seed + 2 * b + 1))
        dt = draw(st.sampled_from([0.0, 0.1, -0.2]))
        pairs.append({"keypoints0": keypoints0, "keypoints1": keypoints1,
                      "descriptors0": descriptors0, "descriptors1": descriptors1,
                      "image_size0": torch.tensor([W, H]), "image_size1": torch.tensor([W, H]),
                      "t0": torch.tensor(1.0, dtype=torch.float64),
                      "t1": torch.tensor(1.0 + dt, dtype=torch.float64),
                      "gt_matches0": torch.full((n,), -1), "gt_matches1": torch.full((m,), -1)})
    return sizes0, sizes1, collate_pairs(pairs)


def _pair_of(index: torch.Tensor, ptr: torch.Tensor) -> torch.Tensor:
    return torch.searchsorted(ptr, index, right=True) - 1


@settings(max_examples=25, deadline=None)
@given(batches(), st.integers(1, 12))
def test_self_edges_stay_in_their_pair_without_loops(sample, k):
    sizes0, _, batch = sample
    edges = self_knn_edges(batch["keypoints0"], batch["ptr0"], k)
    assert edges.dtype == torch.long and edges.shape == (2, sum(n * min(k, n - 1) for n in sizes0
                                                            if n > 1))
    assert (edges[0] != edges[1]).all()
    assert torch.equal(_pair_of(edges[0], batch["ptr0"]), _pair_of(edges[1], batch["ptr0"]))
    # Every keypoint of a pair with n > 1 receives exactly min(k, n - 1) distinct messages.
    counts = torch.bincount(edges[1], minlength=sum(sizes0))
    expected = torch.cat([torch.full((n,), min(k, n - 1)).clamp_min(0) for n in sizes0])
    assert torch.equal(counts, expected)
    assert len(set(map(tuple, edges.T.tolist()))) == edges.shape[1]


@settings(max_examples=25, deadline=None)
@given(batches(), st.integers(1, 12))
def test_cross_edges_stay_in_their_pair_with_k_capped(sample, k):
    sizes0, sizes1, batch = sample
    edges_0to1, edges_1to0 = cross_topk_edges(batch["descriptors0"], batch["descriptors1"],
                                              batch["ptr0"], batch["ptr1"], k)
    assert edges_0to1.shape == (2, sum(m * min(k, n) for n, m in zip(sizes0, sizes1)))
    assert edges_1to0.shape == (2, sum(n * min(k, m) for n, m in zip(sizes0, sizes1)))
    assert torch.equal(_pair_of(edges_0to1[0], batch["ptr0"]),
                       _pair_of(edges_0to1[1], batch["ptr1"]))
    assert torch.equal(_pair_of(edges_1to0[0], batch["ptr1"]),
                       _pair_of(edges_1to0[1], batch["ptr0"]))
    num_nodes0 = sum(sizes0)
    nodes = torch.cat([to_node_edges(edges_0to1, 0, num_nodes0),
                       to_node_edges(edges_1to0, num_nodes0, 0)], 1)
    assert nodes.numel() == 0 or (nodes[:, :edges_0to1.shape[1]][1] >= num_nodes0).all()


@settings(max_examples=25, deadline=None)
@given(batches())
def test_lightweight_matching_and_edge_features_are_finite(sample):
    sizes0, sizes1, batch = sample
    for b, (n, m) in enumerate(zip(sizes0, sizes1)):
        s0 = slice(int(batch["ptr0"][b]), int(batch["ptr0"][b + 1]))
        s1 = slice(int(batch["ptr1"][b]), int(batch["ptr1"][b + 1]))
        similarity = descriptor_similarity(batch["descriptors0"][s0], batch["descriptors1"][s1])
        assert similarity.shape == (n, m) and torch.isfinite(similarity).all()
        index0, index1, weights = mutual_nearest_matches(similarity)
        assert len(set(index0.tolist())) == len(index0) and len(set(index1.tolist())) == len(index1)
        assert ((weights >= 0) & (weights <= 1)).all()
        points0 = normalize_keypoints(batch["keypoints0"][s0], batch["image_size0"][b])
        points1 = normalize_keypoints(batch["keypoints1"][s1], batch["image_size1"][b])
        fundamental = weighted_fundamental(points0[index0], points1[index1], weights)
        assert fundamental is None or torch.isfinite(fundamental).all()
        edges = cross_topk_edges(batch["descriptors0"][s0], batch["descriptors1"][s1],
                                 torch.tensor([0, n]), torch.tensor([0, m]), 4)
        features = cross_edge_features(points0, points1, *edges, fundamental,
                                       weights.sum() if fundamental is not None else 0.0, 0.1)
        assert features[0].shape == (edges[0].shape[1], 5)
        assert features[1].shape == (edges[1].shape[1], 5)
        assert all(torch.isfinite(f).all() for f in features)


MODEL = None


def _model() -> DynamicGlue:
    global MODEL
    if MODEL is None:
        torch.manual_seed(0)
        MODEL = DynamicGlue(descriptor_dim=8, n_layers=1, num_heads=2, k_self=3, k_cross=3,
                            filter_threshold=0.0).eval()
    return MODEL


@settings(max_examples=15, deadline=None)
@given(batches())
def test_dynamicglue_on_random_batches_gives_finite_outputs_and_loss(sample):
    sizes0, sizes1, batch = sample
    model = _model()
    pred = model(batch)
    assert pred["matches0"].shape == (sum(sizes0),) and pred["matches1"].shape == (sum(sizes1),)
    assert [tuple(a.shape) for a in pred["log_assignment"]] == [
        (n + 1, m + 1) for n, m in zip(sizes0, sizes1)]
    for key in ("matching_scores0", "matching_scores1", "matchability0", "matchability1"):
        assert torch.isfinite(pred[key]).all(), key
    assert all(torch.isfinite(a).all() for a in pred["log_assignment"])
    loss, _ = model.loss(pred, batch)
    assert torch.isfinite(loss)


@pytest.mark.parametrize("largest", [True, False])
def test_topk_indices_equals_a_stable_sort_on_tied_rows(largest):
    """Rows tied at the k-th place get exactly the first k of a stable sort (lower index first);
    the others the same values as the stable sort."""
    from dg_plugin.graph import topk_indices

    generator = torch.Generator().manual_seed(5)
    for _ in range(50):
        n, m = torch.randint(2, 40, (2,), generator=generator).tolist()
        k = int(torch.randint(1, m, (1,), generator=generator))
        values = torch.randint(0, 4, (n, m), generator=generator).float()
        got = topk_indices(values, k, largest=largest)
        expected = values.argsort(dim=1, descending=largest, stable=True)[:, :k]
        kth = values.gather(1, expected[:, k - 1:k])
        following = values.gather(1, values.argsort(dim=1, descending=largest,
                                                    stable=True)[:, k:k + 1])
        tied = (kth == following).squeeze(1)
        assert torch.equal(got[tied], expected[tied])
        torch.testing.assert_close(values.gather(1, got).sort(1).values,
                                   values.gather(1, expected).sort(1).values)
