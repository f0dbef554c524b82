"""Native graph formation (dg_plugin/native/graph.c) against the PyTorch reference of
dg_plugin.graph, and the reference against brute force: equal edges, in equal order."""

from __future__ import annotations

import ctypes
import io

import numpy as np
import pytest
import torch

from dg_plugin import graph, native
from dg_plugin.graph import (cross_topk_edges, mutual_nearest_matches, self_knn_edges,
                             squared_pixel_distance, topk_indices)

needs_native = pytest.mark.skipif(native.library("graph") is None,
                                  reason="no C compiler for the native kernel here")


def _ptr(sizes: list[int]) -> torch.Tensor:
    return torch.tensor([0, *np.cumsum(sizes).tolist()])


def _integer_points(n: int, seed: int, side: int = 12) -> torch.Tensor:
    """Pixel coordinates on a ``side x side`` grid: many exact distance ties and duplicates."""
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(0, side, (n, 2), generator=generator).float()


def _float_points(n: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    points = torch.rand(n, 2, generator=generator) * torch.tensor([1920.0, 960.0])
    points[n // 2:n // 2 + n // 8] = points[:n // 8]  # SIFT repeats locations (orientations)
    return points


def _quantised_similarity(n: int, m: int, seed: int, levels: int = 7) -> torch.Tensor:
    """``(n, m)`` with few distinct values: ties inside and at the k-th place everywhere."""
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(-levels, levels + 1, (n, m), generator=generator).float() / levels


def _stable_topk(values: torch.Tensor, k: int, largest: bool) -> torch.Tensor:
    return values.argsort(dim=1, descending=largest, stable=True)[:, :k]


@pytest.fixture
def four_threads():
    """More row ranges than cores: the kernels' per-thread column lists and their merge run
    with ranges shorter than k."""
    threads = torch.get_num_threads()
    torch.set_num_threads(4)
    yield
    torch.set_num_threads(threads)


# Reference against brute force -------------------------------------------------------------


@pytest.mark.parametrize("largest", [True, False])
def test_reference_topk_is_a_stable_sort_including_ties_inside_k(largest):
    """Every row, not only those tied at the k-th place, in the order of a stable sort."""
    values = _quantised_similarity(40, 33, seed=0, levels=3)
    for k in (1, 5, 32, 33, 40):
        expected = _stable_topk(values, min(k, 33), largest)
        assert torch.equal(topk_indices(values, min(k, 33), largest=largest), expected)
        assert torch.equal(topk_indices(values.T, min(k, 33), dim=0, largest=largest).T,
                           expected)


def test_reference_self_knn_is_brute_force_by_distance_then_index():
    points = _integer_points(30, seed=1, side=5)
    k = 6
    with native.disabled():
        edges = self_knn_edges(points, _ptr([30]), k)
    for i in range(30):
        keys = sorted((float((points[i] - points[j]).square().sum()), j)
                      for j in range(30) if j != i)
        assert edges[0, edges[1] == i].tolist() == [j for _, j in keys[:k]]


def test_squared_pixel_distance_hand_computed():
    points = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.5, -1.0]])
    assert squared_pixel_distance(points, points).tolist() == [
        [0.0, 25.0, 1.25], [25.0, 0.0, 31.25], [1.25, 31.25, 0.0]]


# Distance bits: torch, numpy, ONNX Runtime and C ----------------------------------------------


def _numpy_squared_distance(points: torch.Tensor) -> np.ndarray:
    """Each operation rounded once in float32 (numpy never fuses a multiply-add)."""
    p = points.numpy()
    dx = p[:, None, 0] - p[None, :, 0]
    dy = p[:, None, 1] - p[None, :, 1]
    return dx * dx + dy * dy


def _distance_cases() -> list[torch.Tensor]:
    return [_float_points(97, seed=2), _integer_points(97, seed=3, side=40),
            torch.rand(97, 2, generator=torch.Generator().manual_seed(4)) * 3.0 + 1000.0]


@pytest.mark.parametrize("case", range(3))
def test_squared_distance_bits_match_numpy(case):
    points = _distance_cases()[case]
    assert np.array_equal(squared_pixel_distance(points, points).numpy(),
                          _numpy_squared_distance(points))


@needs_native
@pytest.mark.parametrize("case", range(3))
def test_kernel_distance_bits_match_torch(case):
    """The kernel's own distance row (no fused multiply-add) equals torch's bit for bit."""
    points = _distance_cases()[case]
    library = native.library("graph")
    xs, ys = points[:, 0].contiguous(), points[:, 1].contiguous()
    expected = squared_pixel_distance(points, points)
    row = torch.empty(points.shape[0])
    for i in range(points.shape[0]):
        library.dg_squared_distance_row(native.pointer(xs), native.pointer(ys),
                                        ctypes.c_int64(points.shape[0]), ctypes.c_int64(i),
                                        native.pointer(row))
        assert torch.equal(row.view(torch.int32), expected[i].view(torch.int32)), i


def test_onnx_pixel_distance_bits_match_torch():
    onnxruntime = pytest.importorskip("onnxruntime")
    from dg_plugin.onnx import pixel_distance

    class Distance(torch.nn.Module):
        def forward(self, points: torch.Tensor) -> torch.Tensor:
            return pixel_distance(points, points)

    buffer = io.BytesIO()
    torch.onnx.export(Distance(), (torch.rand(5, 2),), buffer, input_names=["points"],
                      output_names=["distance"], dynamic_axes={"points": {0: "n"}},
                      opset_version=17, dynamo=False)
    session = onnxruntime.InferenceSession(buffer.getvalue(),
                                           providers=["CPUExecutionProvider"])
    for points in _distance_cases():
        (got,) = session.run(None, {"points": points.numpy()})
        assert np.array_equal(got, squared_pixel_distance(points, points).numpy())


# Self kNN: native against the reference ------------------------------------------------------


def _self_knn_both(points: torch.Tensor, ptr: torch.Tensor, k: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    native_edges = self_knn_edges(points, ptr, k)
    with native.disabled():
        reference_edges = self_knn_edges(points, ptr, k)
    return native_edges, reference_edges


@needs_native
@pytest.mark.parametrize("points, k", [
    (_float_points(300, seed=5), 10),        # bounded scan (n >= 64 groups)
    (_integer_points(300, seed=6), 10),      # many exact ties and duplicates
    (_integer_points(500, seed=7, side=4), 10),  # more duplicates than k: all at distance 0
    (_integer_points(40, seed=8), 10),       # n < 64: no bound, plain scan
    (_integer_points(200, seed=9), 70),      # k > 64: no bound
    (_integer_points(7, seed=10), 10),       # k >= n: capped at n - 1
])
def test_native_self_knn_equals_reference(points, k):
    k_pair = min(k, points.shape[0] - 1)
    assert graph._native_self_knn(points, k_pair) is not None  # the kernel ran
    got, expected = _self_knn_both(points, _ptr([points.shape[0]]), k)
    assert torch.equal(got, expected)
    distance = squared_pixel_distance(points, points).fill_diagonal_(float("inf"))
    assert torch.equal(got[0].view(-1, k_pair), _stable_topk(distance, k_pair, largest=False))


@needs_native
def test_native_self_knn_batch_with_empty_and_single_images(four_threads):
    sizes = [0, 1, 2, 129, 3, 300]
    points = torch.cat([_integer_points(size, seed=size) for size in sizes])
    got, expected = _self_knn_both(points, _ptr(sizes), 10)
    assert torch.equal(got, expected)
    assert got.shape == (2, 2 * 1 + 129 * 10 + 3 * 2 + 300 * 10)  # n = 1: none, n = 2: one each
    assert self_knn_edges(points[:1], _ptr([1]), 10).shape == (2, 0)


def test_self_knn_reference_for_float64_and_non_finite_points():
    points = _integer_points(80, seed=11)
    assert graph._native_self_knn(points.double(), 5) is None
    assert torch.equal(self_knn_edges(points.double(), _ptr([80]), 5),
                       self_knn_edges(points, _ptr([80]), 5))
    points[3, 0] = float("inf")
    assert graph._native_self_knn(points, 5) is None
    with native.disabled():
        expected = self_knn_edges(points, _ptr([80]), 5)
    assert torch.equal(self_knn_edges(points, _ptr([80]), 5), expected)


def test_dg_native_0_runs_the_reference(monkeypatch):
    monkeypatch.setenv("DG_NATIVE", "0")
    assert native.library("graph") is None
    points = _integer_points(20, seed=12)
    distance = squared_pixel_distance(points, points).fill_diagonal_(float("inf"))
    edges = self_knn_edges(points, _ptr([20]), 4)
    assert torch.equal(edges[0].view(20, 4), _stable_topk(distance, 4, largest=False))


# Cross graph: native against the reference ---------------------------------------------------


@needs_native
@pytest.mark.parametrize("n, m, k", [
    (300, 257, 10),   # several row ranges, k < both
    (1000, 70, 10),
    (130, 200, 100),  # k above a range's rows: partial column lists merged
    (40, 50, 64),     # k >= n and k >= m
    (1, 33, 10), (33, 1, 10), (1, 1, 3),
])
def test_native_cross_topk_equals_reference(n, m, k, four_threads):
    similarity = _quantised_similarity(n, m, seed=n + m)
    k_row, k_col = min(k, m), min(k, n)
    result = graph._native_cross_topk(similarity, k_row, k_col)
    assert result is not None
    rows, columns = result
    with native.disabled():
        assert torch.equal(rows, topk_indices(similarity, k_row))
        assert torch.equal(columns, topk_indices(similarity, k_col, dim=0).T)
    assert torch.equal(rows, _stable_topk(similarity, k_row, largest=True))
    assert torch.equal(columns, _stable_topk(similarity.T, k_col, largest=True))


@needs_native
def test_native_cross_topk_on_continuous_similarities():
    generator = torch.Generator().manual_seed(13)
    descriptors0, descriptors1 = torch.randn(700, 16, generator=generator), torch.randn(
        600, 16, generator=generator)
    descriptors1[:50] = descriptors0[:50]  # exact duplicates across images
    similarity = graph.descriptor_similarity(descriptors0, descriptors1)
    rows, columns = graph._native_cross_topk(similarity, 10, 10)
    assert torch.equal(rows, _stable_topk(similarity, 10, largest=True))
    assert torch.equal(columns, _stable_topk(similarity.T, 10, largest=True))


def _cross_both(descriptors0, descriptors1, ptr0, ptr1, k):
    outputs = []
    for disable in (False, True):
        similarities, argmaxes = [], []
        if disable:
            with native.disabled():
                edges = cross_topk_edges(descriptors0, descriptors1, ptr0, ptr1, k,
                                         similarities, argmaxes)
        else:
            edges = cross_topk_edges(descriptors0, descriptors1, ptr0, ptr1, k, similarities,
                                     argmaxes)
        outputs.append((edges, similarities, argmaxes))
    return outputs


@needs_native
def test_native_cross_edges_and_argmaxes_equal_reference_on_a_batch(four_threads):
    """Pairs of sizes 0, 1 and a few hundred, quantised descriptors (tied similarities)."""
    sizes0, sizes1 = [150, 0, 1, 260, 5], [90, 4, 300, 1, 0]
    generator = torch.Generator().manual_seed(14)
    descriptors0 = torch.randint(-1, 2, (sum(sizes0), 6), generator=generator).float()
    descriptors1 = torch.randint(-1, 2, (sum(sizes1), 6), generator=generator).float()
    (edges, similarities, argmaxes), (edges_ref, similarities_ref, argmaxes_ref) = _cross_both(
        descriptors0, descriptors1, _ptr(sizes0), _ptr(sizes1), 10)
    assert all(torch.equal(a, b) for a, b in zip(edges, edges_ref))
    assert len(argmaxes) == len(argmaxes_ref) == 5
    for similarity, (best1, best0), (best1_ref, best0_ref) in zip(similarities, argmaxes,
                                                                   argmaxes_ref):
        assert torch.equal(best1, best1_ref) and torch.equal(best0, best0_ref)
        n, m = similarity.shape
        if n and m:  # argmax: the first index of the maximum
            assert torch.equal(best1, similarity.argmax(dim=1))
            assert torch.equal(best0, similarity.argmax(dim=0))
        matches = mutual_nearest_matches(similarity, best1, best0)
        matches_ref = mutual_nearest_matches(similarity)
        assert all(torch.equal(a, b) for a, b in zip(matches, matches_ref))


@pytest.mark.parametrize("nan_at", [(5, 7), (60, 79)])  # while the lists fill, and after
def test_cross_edges_fall_back_on_nan_float64_and_autograd(nan_at):
    generator = torch.Generator().manual_seed(15)
    descriptors0, descriptors1 = torch.randn(90, 8, generator=generator), torch.randn(
        80, 8, generator=generator)
    similarity = graph.descriptor_similarity(descriptors0, descriptors1)
    assert graph._native_cross_topk(similarity.double(), 10, 10) is None
    similarity[nan_at] = float("nan")
    assert graph._native_cross_topk(similarity, 10, 10) is None  # NaN order is torch's
    ptr0, ptr1 = _ptr([90]), _ptr([80])
    with native.disabled():
        expected = cross_topk_edges(descriptors0, descriptors1, ptr0, ptr1, 10)
    for d0, d1 in ((descriptors0.double(), descriptors1.double()),
                   (descriptors0.requires_grad_(), descriptors1)):
        edges = cross_topk_edges(d0, d1, ptr0, ptr1, 10)
        assert all(torch.equal(a, b) for a, b in zip(edges, expected))


def test_mutual_nearest_matches_checks_the_given_argmaxes():
    similarity = torch.tensor([[0.9, 0.1, 0.0], [0.2, 0.8, 0.7]])
    best1, best0 = torch.tensor([0, 1]), torch.tensor([0, 1, 1])
    index0, index1, weights = mutual_nearest_matches(similarity, best1, best0)
    assert index0.tolist() == [0, 1] and index1.tolist() == [0, 1]
    assert torch.allclose(weights, torch.tensor([0.9, 0.8]))
    with pytest.raises(ValueError, match="best1 and best0 are given together"):
        mutual_nearest_matches(similarity, best1)
    with pytest.raises(ValueError, match=r"best0 of shape \(2,\) do not fit a similarity of "
                                         r"shape \(2, 3\)"):
        mutual_nearest_matches(similarity, best1, best0[:2])
