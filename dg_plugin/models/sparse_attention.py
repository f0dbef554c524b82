"""A dense-neighbour fast path for PyG's ``TransformerConv`` on regular graphs.

In DynamicGlue's kNN graphs every node receives exactly ``k`` edges of each type, so the edge list
can be held as a ``(N, k)`` table of source nodes and the attention computed with batched matrix
products instead of PyG's per-edge gather / scatter. With ``W_q, W_k, W_v, W_e`` the weights of
``lin_query``, ``lin_key``, ``lin_value`` (biases ``b_q, b_k, b_v``) and ``lin_edge``, head ``h``
of ``TransformerConv`` (``concat=True``, ``beta=False``, ``root_weight=True``, dropout off) is::

    alpha_ijh = softmax_j( q_ih . (W_k,h x_j + b_k,h + W_e,h a_ij) / sqrt(C) ),  q = W_q x + b_q
    out_ih    = sum_j alpha_ijh (W_v,h x_j + b_v,h + W_e,h a_ij)  (+ W_skip x_i + b_skip)

which is computed here, exactly, as::

    alpha_ijh = softmax_j( ((W_k,h^T q_ih) . x_j + (W_e,h^T q_ih) . a_ij) / sqrt(C) )
    out_ih    = W_v,h (sum_j alpha_ijh x_j) + b_v,h + W_e,h (sum_j alpha_ijh a_ij)

(``q_ih . b_k,h`` is the same for every ``j`` and cancels in the softmax; the ``alpha`` sum to
one). Only the raw node features are gathered, once per layer, as a ``(N, k, D)`` tensor shared
by keys and values; no ``(E, heads, C)`` key, value or message tensor is formed. The parameters
are the ``TransformerConv`` module's own, so state dicts are unchanged.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor
from torch_geometric.nn import TransformerConv

# Targets per chunk of the inference path (1024 x k=10 x D=256 float32 neighbours: 10 MB). On
# the 2-core bench machine 256 to 1024 were as fast (3x the unchunked speed); fewer, larger
# chunks suffer less when the cores are shared.
CHUNK_SIZE = 1024


class NeighbourTable(NamedTuple):
    """A regular graph as a table: node ``i`` receives from ``sources[i, :]``.

    Attributes:
        sources: ``(N, k)`` source node of each incoming edge.
        edge_order: ``(N * k,)`` edge ids in table order (``edge_attr[edge_order]`` lines up with
            ``sources.reshape(-1)``), or None when the edges are already in that order.
    """

    sources: Tensor
    edge_order: Tensor | None

    def edge_table(self, edge_attr: Tensor) -> Tensor:
        """``edge_attr (E, F)`` -> ``(N, k, F)`` in table order."""
        if self.edge_order is not None:
            edge_attr = edge_attr.index_select(0, self.edge_order)
        return edge_attr.reshape(*self.sources.shape, edge_attr.shape[-1])


def neighbour_table(edge_index: Tensor, num_nodes: int) -> NeighbourTable | None:
    """The :class:`NeighbourTable` of ``edge_index (2, E)`` (PyG: row 1 is the target), or None
    when some node receives a different number of edges than another, or none at all."""
    if num_nodes == 0 or edge_index.shape[1] == 0 or edge_index.shape[1] % num_nodes != 0:
        return None
    targets = edge_index[1]
    counts = torch.bincount(targets, minlength=num_nodes)
    k = edge_index.shape[1] // num_nodes
    if counts.shape[0] != num_nodes or not bool((counts == k).all()):
        return None
    grouped = torch.arange(num_nodes, device=targets.device).repeat_interleave(k)
    if torch.equal(targets, grouped):
        return NeighbourTable(edge_index[0].reshape(num_nodes, k), None)
    order = torch.argsort(targets, stable=True)
    return NeighbourTable(edge_index[0].index_select(0, order).reshape(num_nodes, k), order)


def supports(conv: TransformerConv, edge_attr: Tensor | None = None) -> bool:
    """Whether :func:`transformer_conv` computes ``conv``'s function (else use ``conv`` itself)."""
    return (isinstance(conv, TransformerConv) and conv.concat and conv.root_weight
            and conv.lin_beta is None and isinstance(conv.in_channels, int)
            and (conv.dropout == 0 or not conv.training)
            and (edge_attr is None) == (conv.lin_edge is None))


def _attend(query_key: Tensor, query_edge: Tensor | None, x: Tensor, sources: Tensor,
            edges: Tensor | None, out: tuple[Tensor, Tensor | None] | None = None
            ) -> tuple[Tensor, Tensor | None]:
    """Attention of ``n`` target nodes over their ``k`` sources (module docstring).

    Args:
        query_key: ``(n, heads, D)``; ``query_edge`` ``(n, heads, edge_dim)`` or None.
        x: ``(N, D)`` all node features; ``sources`` ``(n, k)`` rows of ``x``.
        edges: ``(n, k, edge_dim)`` or None.
        out: buffers for the results, or None to allocate them.

    Returns:
        ``sum_j alpha_ijh x_j`` ``(n, heads, D)`` and ``sum_j alpha_ijh a_ij``
        ``(n, heads, edge_dim)`` (None without edges).
    """
    num_targets, k = sources.shape
    neighbours = x.index_select(0, sources.reshape(-1)).view(num_targets, k, x.shape[1])
    logits = torch.bmm(query_key, neighbours.transpose(1, 2))  # (n, heads, k)
    if edges is not None:
        logits = logits.baddbmm(query_edge, edges.transpose(1, 2))
    alpha = torch.softmax(logits, dim=-1)
    if out is None:
        return torch.bmm(alpha, neighbours), None if edges is None else torch.bmm(alpha, edges)
    torch.bmm(alpha, neighbours, out=out[0])
    if edges is not None:
        torch.bmm(alpha, edges, out=out[1])
    return out


def transformer_conv(conv: TransformerConv, x: Tensor, table: NeighbourTable,
                     edge_attr: Tensor | None = None, chunk_size: int = CHUNK_SIZE) -> Tensor:
    """``conv(x, edge_index, edge_attr)`` for the regular graph ``table`` (module docstring).

    Without autograd the targets are processed ``chunk_size`` at a time, so the gathered
    ``(chunk, k, D)`` neighbours stay in cache between the two products that read them.

    Args:
        conv: a ``TransformerConv`` for which :func:`supports` holds; its weights are used.
        x: ``(N, D)`` node features.
        table: the graph, every node with ``k >= 1`` sources.
        edge_attr: ``(E, edge_dim)`` edge features in ``edge_index`` order, or None.
        chunk_size: targets per chunk without autograd.

    Returns:
        ``(N, heads * C)``, as ``conv`` returns.
    """
    heads, channels = conv.heads, conv.out_channels
    num_nodes, dim = x.shape
    # Scaled once here rather than on the (N, heads, k) logits.
    query = (conv.lin_query(x) * (1.0 / math.sqrt(channels))).view(num_nodes, heads, channels)
    key_weight = conv.lin_key.weight.view(heads, channels, dim)
    value_weight = conv.lin_value.weight.view(heads, channels, dim)
    # (N, heads, D): the query pulled back through the key projection.
    query_key = torch.einsum("nhc,hcd->nhd", query, key_weight)
    query_edge = edges = edge_weight = None
    if edge_attr is not None:
        edge_weight = conv.lin_edge.weight.view(heads, channels, -1)
        edges = table.edge_table(edge_attr)  # (N, k, edge_dim)
        query_edge = torch.einsum("nhc,hce->nhe", query, edge_weight)
    if torch.is_grad_enabled():
        aggregated, edge_aggregated = _attend(query_key, query_edge, x, table.sources, edges)
    else:
        aggregated = x.new_empty(num_nodes, heads, dim)
        edge_aggregated = None if edges is None else x.new_empty(num_nodes, heads,
                                                                 edges.shape[-1])
        for start in range(0, num_nodes, chunk_size):
            rows = slice(start, start + chunk_size)
            _attend(query_key[rows], None if edges is None else query_edge[rows], x,
                    table.sources[rows], None if edges is None else edges[rows],
                    out=(aggregated[rows], None if edges is None else edge_aggregated[rows]))
    out = torch.einsum("nhd,hcd->nhc", aggregated, value_weight)
    if conv.lin_value.bias is not None:
        out = out + conv.lin_value.bias.view(heads, channels)
    if edge_aggregated is not None:
        out = out + torch.einsum("nhe,hce->nhc", edge_aggregated, edge_weight)
    out = out.reshape(num_nodes, heads * channels) + conv.lin_skip(x)
    if torch.is_grad_enabled() and conv.lin_key.bias is not None:
        # b_k cancels in the softmax, so its gradient is exactly zero; keeping it in the graph
        # gives it that zero instead of None, which DDP's reducer needs (no unused parameters).
        out = out + 0.0 * conv.lin_key.bias.sum()
    return out
