"""The dense-neighbour fast path computes PyG's TransformerConv, and DynamicGlue's output."""

import pytest
import torch
from torch_geometric.nn import PairNorm, TransformerConv

from dg_plugin import native

from dg_plugin.batching import collate_pairs
from dg_plugin.models import sparse_attention
from dg_plugin.models.dynamicglue import DynamicGlue
from dg_plugin.models.sparse_attention import (Workspace, neighbour_table, supports,
                                                transformer_conv)
from dg_plugin.synthetic import SceneConfig, generate_pair

DIM, HEADS, EDGE_DIM = 32, 4, 5


def regular_graph(num_nodes, k, seed=0, shuffle=True):
    """``edge_index (2, N k)``: every node receives from ``k`` random other nodes."""
    generator = torch.Generator().manual_seed(seed)
    sources = torch.randint(0, num_nodes, (num_nodes, k), generator=generator)
    targets = torch.arange(num_nodes).repeat_interleave(k)
    edge_index = torch.stack([sources.reshape(-1), targets])
    if shuffle:
        edge_index = edge_index[:, torch.randperm(edge_index.shape[1], generator=generator)]
    return edge_index


def conv_on_graph(seed, num_nodes, k, graph_seed):
    """An eval-mode ``TransformerConv`` with edge features (weights from ``seed``), a random
    regular graph, node and edge features, and the graph's table."""
    torch.manual_seed(seed)
    conv = TransformerConv(DIM, DIM // HEADS, heads=HEADS, edge_dim=EDGE_DIM).eval()
    edge_index = regular_graph(num_nodes, k, seed=graph_seed)
    x, edge_attr = torch.randn(num_nodes, DIM), torch.randn(edge_index.shape[1], EDGE_DIM)
    return conv, edge_index, x, edge_attr, neighbour_table(edge_index, num_nodes)


@pytest.mark.parametrize("edge_dim", [None, EDGE_DIM])
@pytest.mark.parametrize("shuffle", [False, True])
def test_fast_conv_matches_pyg_outputs_and_gradients(edge_dim, shuffle):
    torch.manual_seed(0)
    conv = TransformerConv(DIM, DIM // HEADS, heads=HEADS, edge_dim=edge_dim)
    num_nodes, k = 57, 6
    edge_index = regular_graph(num_nodes, k, shuffle=shuffle)
    x = torch.randn(num_nodes, DIM, requires_grad=True)
    edge_attr = (None if edge_dim is None
                 else torch.randn(edge_index.shape[1], edge_dim, requires_grad=True))
    table = neighbour_table(edge_index, num_nodes)
    assert table is not None and table.sources.shape == (num_nodes, k)
    assert supports(conv, edge_attr)

    inputs = [x] + ([] if edge_attr is None else [edge_attr]) + list(conv.parameters())
    expected = conv(x, edge_index, edge_attr)
    upstream = torch.randn_like(expected)
    expected_grads = torch.autograd.grad(expected, inputs, upstream, allow_unused=True)
    out = transformer_conv(conv, x, table, edge_attr)
    grads = torch.autograd.grad(out, inputs, upstream, allow_unused=True)
    torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
    for grad, expected_grad in zip(grads, expected_grads):
        # Every parameter gets a gradient (DDP needs that); lin_key's bias cancels in the
        # softmax, so ours is exactly zero and PyG's zero up to rounding.
        assert grad is not None
        torch.testing.assert_close(grad, expected_grad, atol=1e-4, rtol=0)

    with torch.no_grad():  # the chunked inference path, chunks smaller than the graph
        chunked = transformer_conv(conv, x, table, edge_attr, chunk_size=10)
    torch.testing.assert_close(chunked, expected.detach(), atol=1e-5, rtol=0)


def test_one_workspace_serves_layers_of_different_shapes_without_bias():
    """The chunked inference path reuses its buffers across calls (self layer without edges,
    cross layer with them, a smaller graph after a larger one) and handles a skip without bias;
    chunks of 7 do not divide the node counts."""
    torch.manual_seed(1)
    plain = TransformerConv(DIM, DIM // HEADS, heads=HEADS, bias=False).eval()
    with_edges = TransformerConv(DIM, DIM // HEADS, heads=HEADS, edge_dim=EDGE_DIM).eval()
    workspace = Workspace()
    for conv, num_nodes, k, edge_dim in ((plain, 61, 5, None), (with_edges, 61, 4, EDGE_DIM),
                                         (plain, 23, 3, None), (with_edges, 40, 6, EDGE_DIM)):
        edge_index = regular_graph(num_nodes, k, seed=num_nodes + k)
        x = torch.randn(num_nodes, DIM)
        edge_attr = None if edge_dim is None else torch.randn(edge_index.shape[1], edge_dim)
        with torch.no_grad():
            expected = conv(x, edge_index, edge_attr)
            out = transformer_conv(conv, x, neighbour_table(edge_index, num_nodes), edge_attr,
                                   chunk_size=7, workspace=workspace)
        torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)


def test_unchunked_inference_form_matches_pyg():
    """The whole-graph inference form (CUDA, autocast and the compiled path use it)."""
    conv, edge_index, x, edge_attr, table = conv_on_graph(3, 45, 5, graph_seed=9)
    with torch.no_grad():
        weight, bias = sparse_attention._fused_projection(conv)
        out = sparse_attention._dense_attention(
            torch.addmm(bias, x, weight.T), table.sources, table.edge_table(edge_attr),
            conv.lin_edge.weight.view(HEADS, DIM // HEADS, EDGE_DIM), HEADS)
        torch.testing.assert_close(out, conv(x, edge_index, edge_attr), atol=1e-5, rtol=0)


@pytest.mark.slow
def test_compiled_conv_matches_pyg():
    """fast_path='compiled' (torch.compile of the same expression), inference; ~30 s compile."""
    torch.manual_seed(2)
    conv = TransformerConv(DIM, DIM // HEADS, heads=HEADS, edge_dim=EDGE_DIM).eval()
    for num_nodes in (50, 33):  # dynamic shapes: a second size must not need a new function
        edge_index = regular_graph(num_nodes, 5, seed=num_nodes)
        x = torch.randn(num_nodes, DIM)
        edge_attr = torch.randn(edge_index.shape[1], EDGE_DIM)
        with torch.no_grad():
            expected = conv(x, edge_index, edge_attr)
            out = transformer_conv(conv, x, neighbour_table(edge_index, num_nodes), edge_attr,
                                   compiled=True)
        torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)


def test_irregular_graph_has_no_table():
    edge_index = regular_graph(10, 3)
    assert neighbour_table(edge_index[:, 1:], 10) is None  # one node receives 2
    assert neighbour_table(edge_index, 11) is None  # node 10 receives nothing
    assert neighbour_table(torch.empty(2, 0, dtype=torch.long), 5) is None


def test_unsupported_conv_is_reported():
    assert not supports(TransformerConv(DIM, 8, heads=4, beta=True))
    assert not supports(TransformerConv(DIM, 8, heads=4, concat=False))
    assert not supports(TransformerConv(DIM, 8, heads=4, edge_dim=EDGE_DIM), edge_attr=None)


def points_pair(index, num_points=60):
    cfg = SceneConfig(num_points=num_points, descriptor_dim=DIM)
    return generate_pair(0, "test", index, cfg)


SMALL = dict(descriptor_dim=DIM, n_layers=2, num_heads=HEADS, k_self=4, k_cross=4)


def models(**kwargs):
    torch.manual_seed(0)
    reference = DynamicGlue(fast_path="pyg", **SMALL, **kwargs)
    fast = DynamicGlue(fast_path="fast", **SMALL, **kwargs)
    fast.load_state_dict(reference.state_dict())  # interchangeable state dicts
    assert reference.state_dict().keys() == fast.state_dict().keys()
    return reference, fast


@pytest.mark.parametrize("kwargs", [{}, {"iterative": True}, {"edge_features": False}])
def test_dynamicglue_fast_path_gives_pyg_log_assignment(kwargs):
    reference, fast = models(**kwargs)
    for data in (points_pair(1), collate_pairs([points_pair(2), points_pair(3, 90)])):
        expected = reference(data)
        pred = fast(data)
        for ours, theirs in zip(pred["log_assignment"], expected["log_assignment"]):
            torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0)
        assert torch.equal(pred["matches0"], expected["matches0"])
        loss_grads = []
        for model, out in ((reference, expected), (fast, pred)):
            loss = model.loss(out, data)[0]
            loss_grads.append(torch.autograd.grad(loss, list(model.parameters()),
                                                  allow_unused=True))
        for grad, expected_grad in zip(loss_grads[1], loss_grads[0]):
            if grad is not None:
                torch.testing.assert_close(grad, expected_grad, atol=1e-4, rtol=0)


def test_tiny_pair_falls_back_to_pyg_or_fails_when_forced():
    reference, fast = models()
    # Two pairs with k_self = 4 capped at 2 for the 3-keypoint pair: the graph is not regular.
    tiny = points_pair(4)
    for side in "01":
        tiny[f"keypoints{side}"] = tiny[f"keypoints{side}"][:3]
        tiny[f"descriptors{side}"] = tiny[f"descriptors{side}"][:3]
    data = collate_pairs([{key: value for key, value in pair.items()
                           if not key.startswith(("gt_matches", "moving"))}
                          for pair in (points_pair(5), tiny)])
    with pytest.raises(ValueError, match="regular"):
        fast(data)
    auto = DynamicGlue(fast_path="auto", **SMALL)
    auto.load_state_dict(reference.state_dict())
    torch.testing.assert_close(auto(data)["log_assignment"][0],
                               reference(data)["log_assignment"][0], atol=1e-5, rtol=0)


def test_unknown_fast_path_is_rejected():
    with pytest.raises(ValueError, match="fast_path"):
        DynamicGlue(fast_path="cuda", **SMALL)


@pytest.mark.slow
def test_dynamicglue_compiled_path_gives_pyg_log_assignment():
    reference, _ = models()
    compiled = DynamicGlue(fast_path="compiled", **SMALL)
    compiled.load_state_dict(reference.state_dict())
    data = points_pair(6)
    with torch.no_grad():
        expected = reference(data)["log_assignment"][0]
        torch.testing.assert_close(compiled(data)["log_assignment"][0], expected, atol=1e-5,
                                   rtol=0)


needs_native = pytest.mark.skipif(native.library("attention") is None,
                                  reason="no C compiler for the native kernel here")


@needs_native
@pytest.mark.parametrize("edge_dim", [None, EDGE_DIM])
@pytest.mark.parametrize("k", [1, 7])
def test_native_kernel_matches_pyg(edge_dim, k):
    torch.manual_seed(4)
    conv = TransformerConv(DIM, DIM // HEADS, heads=HEADS, edge_dim=edge_dim).eval()
    num_nodes = 131  # more than one thread's rows, not a multiple of anything
    edge_index = regular_graph(num_nodes, k, seed=k)
    x = torch.randn(num_nodes, DIM)
    edge_attr = None if edge_dim is None else torch.randn(edge_index.shape[1], edge_dim)
    table = neighbour_table(edge_index, num_nodes)
    with torch.no_grad():
        expected = conv(x, edge_index, edge_attr)
        weight, bias = sparse_attention._fused_projection(conv)
        edge_weight = (None if edge_dim is None
                       else conv.lin_edge.weight.view(HEADS, DIM // HEADS, edge_dim))
        with torch.no_grad():  # non-zero biases of every projection
            for linear in (conv.lin_query, conv.lin_key, conv.lin_value, conv.lin_skip):
                linear.bias.normal_()
        expected = conv(x, edge_index, edge_attr)
        weight, bias = sparse_attention._fused_projection(conv)
        edges = None if edge_attr is None else table.edge_table(edge_attr)
        # biases in the GEMM, or added by the kernel (b_k dropped: it cancels in the softmax)
        for projected, kernel_bias in ((torch.addmm(bias, x, weight.T), None),
                                       (x @ weight.T, bias)):
            out = sparse_attention._native_attention(projected, table.sources, edges,
                                                     edge_weight, HEADS, bias=kernel_bias)
            assert out is not None  # the kernel ran, not a fallback
            torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
        torch.testing.assert_close(transformer_conv(conv, x, table, edge_attr), expected,
                                   atol=1e-5, rtol=0)


@needs_native
@pytest.mark.parametrize("with_norm", [True, False])
@pytest.mark.parametrize("edge_dim", [None, EDGE_DIM])
def test_fused_residual_update_matches_pyg_pair_norm(with_norm, edge_dim, monkeypatch):
    """x + PairNorm(conv(x)) from the kernel's running statistics, against PyG's PairNorm,
    with a message far from zero mean (the centred variance must not cancel badly); the same
    with the kernels disabled."""
    torch.manual_seed(5)
    conv = TransformerConv(DIM, DIM // HEADS, heads=HEADS, edge_dim=edge_dim).eval()
    with torch.no_grad():
        conv.lin_skip.bias += 30.0  # message mean ~30, spread ~1
    norm = PairNorm() if with_norm else None
    edge_index = regular_graph(97, 5, seed=2)
    x = torch.randn(97, DIM)
    edge_attr = None if edge_dim is None else torch.randn(edge_index.shape[1], edge_dim)
    table = neighbour_table(edge_index, 97)
    with torch.no_grad():
        message = conv(x, edge_index, edge_attr)
        expected = x + (norm(message) if with_norm else message)
        updated = x.clone()
        out = sparse_attention.residual_update_(conv, updated, table, edge_attr, norm)
        assert out.data_ptr() == updated.data_ptr()  # in place: the kernel path ran
        torch.testing.assert_close(out, expected, atol=1e-5, rtol=0)
        monkeypatch.setattr(sparse_attention.native, "_libraries", {})
        monkeypatch.setenv("DG_NATIVE", "0")
        reference = sparse_attention.residual_update_(conv, x.clone(), table, edge_attr, norm)
        torch.testing.assert_close(reference, expected, atol=1e-5, rtol=0)


@needs_native
def test_native_kernel_rejects_sources_out_of_range():
    conv = TransformerConv(DIM, DIM // HEADS, heads=HEADS).eval()
    sources = torch.tensor([[1], [2], [7]])  # node 7 of 3
    table = sparse_attention.NeighbourTable(sources, None)
    with torch.no_grad(), pytest.raises(IndexError, match="outside"):
        transformer_conv(conv, torch.randn(3, DIM), table)


@pytest.mark.parametrize("edge_features", [True, False])
def test_dynamicglue_inference_kernels_give_pyg_matches(edge_features):
    """Inference (no autograd) runs the native kernels and the fused PairNorm update for one
    pair and the unfused path for a batch; both equal the PyG reference."""
    reference, fast = models(edge_features=edge_features)
    for data in (points_pair(6, 120), collate_pairs([points_pair(7), points_pair(8, 90)])):
        with torch.no_grad():
            expected, pred = reference(data), fast(data)
        for ours, theirs in zip(pred["log_assignment"], expected["log_assignment"]):
            torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=0)
        assert torch.equal(pred["matches0"], expected["matches0"])
        assert torch.equal(pred["matches1"], expected["matches1"])


def test_reordered_table_gives_the_permuted_layer():
    """Renumbering the nodes (spatial order) permutes the layer's output and nothing else."""
    conv, edge_index, x, edge_attr, table = conv_on_graph(6, 50, 4, graph_seed=5)
    keypoints = torch.rand(50, 2) * 300
    order = sparse_attention.spatial_order(keypoints, cell=50.0)
    assert sorted(order.tolist()) == list(range(50))
    rows = (keypoints[order, 1] // 50).tolist()
    assert rows == sorted(rows)  # by rows of cells, then by x within a row
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(50)
    reordered, reordered_attr = sparse_attention.reorder_table(table, order, inverse, edge_attr)
    with torch.no_grad():
        expected = conv(x, edge_index, edge_attr)
        out = transformer_conv(conv, x[order], reordered, reordered_attr)
    torch.testing.assert_close(out[inverse], expected, atol=1e-5, rtol=0)
    assert sparse_attention.spatial_order(torch.empty(0, 2)).shape == (0,)


@needs_native
def test_dynamicglue_inference_runs_every_native_kernel(monkeypatch):
    """One pair under no_grad takes the kernels everywhere (a silent fallback would keep the
    results and lose the speed): every layer, both self kNNs, the cross top-k and the head."""
    from dg_plugin import graph
    from dg_plugin.native import head

    calls = {"attention": [], "self_knn": [], "cross_topk": [], "head": []}

    def spy(name, function):
        def wrapped(*args, **kwargs):
            result = function(*args, **kwargs)
            calls[name].append(result is not None)
            return result
        return wrapped

    monkeypatch.setattr(sparse_attention, "_native_attention",
                        spy("attention", sparse_attention._native_attention))
    monkeypatch.setattr(graph, "_native_self_knn", spy("self_knn", graph._native_self_knn))
    monkeypatch.setattr(graph, "_native_cross_topk", spy("cross_topk", graph._native_cross_topk))
    monkeypatch.setattr(head, "log_assignment_and_matches",
                        spy("head", head.log_assignment_and_matches))
    _, fast = models()
    with torch.no_grad():
        fast(points_pair(9, 80))
    assert calls == {"attention": [True] * (2 * SMALL["n_layers"]), "self_knn": [True, True],
                     "cross_topk": [True], "head": [True]}
