"""A dense-neighbour fast path for PyG's ``TransformerConv`` on regular graphs.

In DynamicGlue's kNN graphs every node receives exactly ``k`` edges of each type, so the edge list
can be held as a ``(N, k)`` table of source nodes and the attention computed on dense
``(N, k, .)`` blocks instead of PyG's per-edge gather / scatter-softmax. With ``W_q, W_k, W_v,
W_e, W_s`` the weights of ``lin_query``, ``lin_key``, ``lin_value``, ``lin_edge`` and
``lin_skip`` (biases ``b_.``), head ``h`` of ``TransformerConv`` (``concat=True``, ``beta=False``,
``root_weight=True``, dropout off) is::

    alpha_ijh = softmax_j( q_ih . (k_jh + W_e,h a_ij) / sqrt(C) ),  q = W_q x + b_q, k = W_k x + b_k
    out_ih    = sum_j alpha_ijh (v_jh + W_e,h a_ij) + (W_s x_i + b_s)_h,  v = W_v x + b_v

which is computed here, exactly, as::

    [q / sqrt(C) | k | v | s] = x @ [W_q / sqrt(C) | W_k | W_v | W_s]^T + b    (one GEMM)
    alpha_ijh = softmax_j( q_ih . k_jh + (W_e,h^T q_ih) . a_ij )
    out_ih    = sum_j alpha_ijh v_jh + W_e,h (sum_j alpha_ijh a_ij) + s_ih

(the ``alpha`` sum to one). The edge term never forms a ``(E, heads, C)`` tensor: it enters as the
query pulled back through ``W_e`` (``edge_dim`` numbers per head) and as the ``alpha``-weighted sum
of the raw edge features, projected once per node. Keys and values are gathered once per layer as
one ``(k, 2 D)`` row block per target; the four node projections are one matrix product. The
parameters are the ``TransformerConv`` module's own, so state dicts are unchanged.

Memory: on these CPUs a freshly allocated large tensor costs more than the arithmetic done on
it (first-touch page faults), so without autograd the targets run ``chunk_size`` at a time
through small buffers that are allocated once per forward (:class:`Workspace`) and stay in
cache; nothing of size ``(E, .)`` is allocated. With autograd the layer runs on the whole graph
in a second, equal form (:func:`_pulled_back_attention`: the query pulled back through the key
projection, the value projection applied after the weighted sum of the raw ``x``), whose
backward is a few batched GEMMs. ``compiled=True`` (inference, CPU or CUDA) runs the inference
expression through ``torch.compile``, which fuses the gather, products and softmax.

On the CPU without autograd the chunked form is itself replaced by the fused C kernel of
``dg_plugin/native/attention.c`` where it can be built (:func:`_native_attention`): one pass
per target over its ``k`` source rows, the biases added in the kernel so that the projection is
a plain ``mm``. For one graph :func:`residual_update_` also gathers PairNorm's statistics in
that pass and applies ``x += PairNorm(message)`` in one more. The chunked PyTorch form remains
the CPU path without a C compiler (or with ``DG_NATIVE=0``).
"""

from __future__ import annotations

import ctypes
import math
from typing import Callable, NamedTuple

import torch
from torch import Tensor
from torch_geometric.nn import PairNorm, TransformerConv

from dg_plugin import native

# Targets per chunk of the CPU inference path. On an idle 2-core machine 64 targets (keys and
# values of 64 x k=10 neighbours: 1.3 MB, in a core's L2) were fastest, 256 about 20 % slower;
# with the cores shared by other jobs (load 11) every parallel op waits for descheduled threads
# and fewer, larger chunks won instead (4096 targets 4.7x faster than 64, 1024 2.7x). 512 (8
# chunks at 2 x 2048 keypoints) is the compromise.
CHUNK_SIZE = 512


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


def spatial_order(keypoints: Tensor, cell: float = 32.0) -> Tensor:
    """A node order ``(N,)`` of one image's ``keypoints (N, 2)`` (x, y) pixels: by rows of
    ``cell`` pixels, then by x. In that order a keypoint's nearest neighbours sit in nearby
    rows of the node tensors, so the self layers' gathers hit the cache."""
    if keypoints.shape[0] == 0:
        return torch.empty(0, dtype=torch.long, device=keypoints.device)
    return torch.argsort((keypoints[:, 1] // cell) * (keypoints[:, 0].abs().max() + 1)
                         + keypoints[:, 0], stable=True)


def reorder_table(table: NeighbourTable, order: Tensor, inverse: Tensor,
                  edge_attr: Tensor | None = None) -> tuple[NeighbourTable, Tensor | None]:
    """``table`` (and its ``edge_attr (E, F)``) for nodes renumbered so that new node ``p`` is
    old node ``order[p]`` (``inverse[order[p]] = p``): node ``p`` receives from
    ``inverse[sources[order[p]]]``; the edge features come back in table order."""
    sources = inverse[table.sources[order]]
    if edge_attr is None:
        return NeighbourTable(sources, None), None
    edges = table.edge_table(edge_attr)[order]
    return NeighbourTable(sources, None), edges.reshape(-1, edges.shape[-1])


def supports(conv: TransformerConv, edge_attr: Tensor | None = None) -> bool:
    """Whether :func:`transformer_conv` computes ``conv``'s function (else use ``conv`` itself)."""
    return (isinstance(conv, TransformerConv) and conv.concat and conv.root_weight
            and conv.lin_beta is None and isinstance(conv.in_channels, int)
            and (conv.dropout == 0 or not conv.training)
            and (edge_attr is None) == (conv.lin_edge is None))


class Workspace:
    """Scratch buffers reused by every :func:`transformer_conv` call of one forward pass.

    ``get(name, shape, like)`` returns a buffer of at least that many elements (grown when too
    small), viewed as ``shape``; the caller must be done with a buffer before asking for the same
    name again. Not shared between threads.
    """

    def __init__(self) -> None:
        self._buffers: dict[str, Tensor] = {}

    def get(self, name: str, shape: tuple[int, ...], like: Tensor) -> Tensor:
        size = math.prod(shape)
        buffer = self._buffers.get(name)
        if (buffer is None or buffer.numel() < size or buffer.dtype != like.dtype
                or buffer.device != like.device):
            buffer = like.new_empty(size)
            self._buffers[name] = buffer
        return buffer[:size].view(shape)


def _fused_projection(conv: TransformerConv) -> tuple[Tensor, Tensor]:
    """``[W_q / sqrt(C); W_k; W_v; W_s]`` ``(4 heads C, D)`` and the matching bias."""
    scale = 1.0 / math.sqrt(conv.out_channels)
    linears = (conv.lin_query, conv.lin_key, conv.lin_value, conv.lin_skip)
    weight = torch.cat([linear.weight for linear in linears])
    bias = torch.cat([linear.bias if linear.bias is not None
                      else linear.weight.new_zeros(linear.weight.shape[0]) for linear in linears])
    width = conv.heads * conv.out_channels
    weight[:width] *= scale  # a fresh tensor from cat (inference only)
    bias[:width] *= scale
    return weight, bias


def _dense_attention(projected: Tensor, sources: Tensor, edges: Tensor | None,
                     edge_weight: Tensor | None, heads: int) -> Tensor:
    """The inference layer on whole tensors (GPU, autocast, and what ``torch.compile`` fuses).

    Args:
        projected: ``(N, 4 heads C)`` = ``[q / sqrt(C) | k | v | s]``.
        sources: ``(N, k)``; ``edges`` ``(N, k, edge_dim)`` or None;
        edge_weight: ``(heads, C, edge_dim)`` or None.

    Returns:
        ``(N, heads C)``.
    """
    num_nodes, k = sources.shape
    width = projected.shape[1] // 4
    channels = width // heads
    query = projected[:, :width].reshape(num_nodes, 1, heads, channels)
    keys_values = projected[:, width:3 * width].index_select(0, sources.reshape(-1))
    keys_values = keys_values.view(num_nodes, k, 2, heads, channels)
    logits = (keys_values[:, :, 0] * query).sum(-1)  # (N, k, heads)
    if edges is not None:
        query_edge = torch.einsum("nhc,hce->nhe", query.squeeze(1), edge_weight)
        logits = logits + torch.einsum("nke,nhe->nkh", edges, query_edge)
    alpha = torch.softmax(logits, dim=1)
    out = (keys_values[:, :, 1] * alpha.unsqueeze(-1)).sum(1)  # (N, heads, C)
    if edges is not None:
        edge_sum = torch.einsum("nkh,nke->nhe", alpha, edges)
        out = out + torch.einsum("nhe,hce->nhc", edge_sum, edge_weight)
    return out.reshape(num_nodes, width) + projected[:, 3 * width:]


def _chunked_attention(projected: Tensor, sources: Tensor, edges: Tensor | None,
                       edge_weight: Tensor | None, heads: int, chunk_size: int,
                       workspace: Workspace) -> Tensor:
    """:func:`_dense_attention` without autograd, ``chunk_size`` targets at a time through
    ``workspace`` buffers (module docstring)."""
    num_nodes, k = sources.shape
    width = projected.shape[1] // 4
    channels = width // heads
    query = projected[:, :width]
    keys_values = projected[:, width:3 * width]
    out = projected.new_empty(num_nodes, heads, channels)
    chunk = min(chunk_size, num_nodes)
    gathered = workspace.get("gathered", (chunk * k, 2 * width), projected)
    products = workspace.get("products", (chunk, k, width), projected)
    logits = workspace.get("logits", (chunk, k, heads), projected)
    query_edge = edge_sum = None
    if edges is not None:
        query_edge = torch.einsum("nhc,hce->nhe", query.view(num_nodes, heads, channels),
                                  edge_weight)
        edge_sum = workspace.get("edge_sum", (num_nodes, heads, edges.shape[-1]), projected)
    for start in range(0, num_nodes, chunk):
        n = min(chunk, num_nodes - start)
        rows = slice(start, start + n)
        block = torch.index_select(keys_values, 0, sources[rows].reshape(-1),
                                   out=gathered[:n * k]).view(n, k, 2 * width)
        product = torch.mul(block[:, :, :width], query[rows].unsqueeze(1), out=products[:n])
        logit = torch.sum(product.view(n, k, heads, channels), -1, out=logits[:n])
        if edges is not None:
            logit.baddbmm_(edges[rows], query_edge[rows].transpose(1, 2))
        alpha = torch.softmax(logit, dim=1)  # (n, k, heads), small
        weighted = torch.mul(block[:, :, width:].view(n, k, heads, channels),
                             alpha.unsqueeze(-1), out=products[:n].view(n, k, heads, channels))
        torch.sum(weighted, 1, out=out[rows])
        if edges is not None:
            torch.bmm(alpha.transpose(1, 2), edges[rows], out=edge_sum[rows])
    if edges is not None:
        out += torch.einsum("nhe,hce->nhc", edge_sum, edge_weight)
    out = out.view(num_nodes, width)
    out += projected[:, 3 * width:]
    return out


def _pulled_back_attention(conv: TransformerConv, x: Tensor, sources: Tensor,
                           edges: Tensor | None) -> Tensor:
    """The layer for autograd, in the algebraically equal form that gathers the raw ``x`` once::

        alpha_ijh = softmax_j( (W_k,h^T q_ih) . x_j + (W_e,h^T q_ih) . a_ij )
        out_ih    = W_v,h (sum_j alpha_ijh x_j) + b_v,h + W_e,h (sum_j alpha_ijh a_ij) + s_ih

    (``q_ih . b_k,h`` is the same for every ``j`` and cancels.) Its backward is a few batched
    GEMMs; the broadcast products of :func:`_dense_attention` were 3x slower to train on 2 CPU
    cores (training step, 512 keypoints, batch 2: 8.6 s against 3.0 s; PyG 3.2 s).
    """
    heads, channels = conv.heads, conv.out_channels
    num_nodes, dim = x.shape
    k = sources.shape[1]
    query = (conv.lin_query(x) * (1.0 / math.sqrt(channels))).view(num_nodes, heads, channels)
    query_key = torch.einsum("nhc,hcd->nhd", query,
                             conv.lin_key.weight.view(heads, channels, dim))
    neighbours = x.index_select(0, sources.reshape(-1)).view(num_nodes, k, dim)
    logits = torch.bmm(query_key, neighbours.transpose(1, 2))  # (N, heads, k)
    edge_weight = None
    if edges is not None:
        edge_weight = conv.lin_edge.weight.view(heads, channels, -1)
        query_edge = torch.einsum("nhc,hce->nhe", query, edge_weight)
        logits = logits.baddbmm(query_edge, edges.transpose(1, 2))
    alpha = torch.softmax(logits, dim=-1)
    out = torch.einsum("nhd,hcd->nhc", torch.bmm(alpha, neighbours),
                       conv.lin_value.weight.view(heads, channels, dim))
    if conv.lin_value.bias is not None:
        out = out + conv.lin_value.bias.view(heads, channels)
    if edges is not None:
        out = out + torch.einsum("nhe,hce->nhc", torch.bmm(alpha, edges), edge_weight)
    out = out.reshape(num_nodes, heads * channels) + conv.lin_skip(x)
    if conv.lin_key.bias is not None:
        # b_k cancels in the softmax, so its gradient is exactly zero; keeping it in the graph
        # gives it that zero instead of None, which DDP's reducer needs (no unused parameters).
        out = out + 0.0 * conv.lin_key.bias.sum()
    return out


def _native_attention(projected: Tensor, sources: Tensor, edges: Tensor | None,
                      edge_weight: Tensor | None, heads: int, statistics: bool = False,
                      bias: Tensor | None = None, out: Tensor | None = None
                      ) -> Tensor | tuple[Tensor, Tensor] | None:
    """:func:`_dense_attention` by the fused C kernel (``dg_plugin/native/attention.c``): one
    pass per target over its ``k`` source rows, nothing of size ``(N k, .)`` written.

    ``bias`` (``(4W,)``, :func:`_fused_projection`'s) is added by the kernel when given, so that
    ``projected`` may come from a plain ``mm`` (``addmm`` spends a pass copying the broadcast
    bias into its output first). ``out`` (``(N, W)``, contiguous) receives the result when
    given, else a new tensor.

    With ``statistics`` also returns ``(W + 1,)`` float64: the column sums of the output and the
    sum of its squared row norms (what PairNorm needs). None when the kernel is unavailable or
    cannot take these tensors.
    """
    library = native.library("attention")
    edges = None if edges is None else edges.contiguous()
    # (heads, edge_dim, C): the kernel's edge terms become dot products / axpys over C.
    edge_weight = None if edge_weight is None else edge_weight.transpose(1, 2).contiguous()
    if (library is None or projected.dtype != torch.float32
            or not native.usable(projected, sources, edges, edge_weight, bias)):
        return None
    num_nodes, k = sources.shape
    width = projected.shape[1] // 4
    if out is None:
        out = projected.new_empty(num_nodes, width)
    elif out.shape != (num_nodes, width) or not native.usable(out):
        raise ValueError(f"out must be a contiguous ({num_nodes}, {width}) float32 tensor, "
                         f"got {tuple(out.shape)}")
    edge_dim = 0 if edges is None else edges.shape[-1]
    arguments = [native.pointer(t) for t in (projected, bias, sources, edges, edge_weight, out)]
    sizes = [ctypes.c_int64(v) for v in (num_nodes, k, heads, width // heads, edge_dim)]
    sums = torch.empty(width + 1, dtype=torch.float64) if statistics else None
    status = library.dg_attention_forward(*arguments, native.pointer(sums), *sizes,
                                          native.threads())
    if status == 2:
        raise IndexError(f"neighbour table holds a source outside [0, {num_nodes})")
    if status:
        return None  # sizes beyond the kernel's fixed limits (k, heads, edge_dim), or no memory
    return (out, sums) if statistics else out


def _native_pair_norm_update(x: Tensor, message: Tensor, sums: Tensor, norm: PairNorm) -> bool:
    """``x += PairNorm(message)`` of one graph from the kernel's ``sums`` (``(W + 1,)``
    float64, :func:`_native_attention`), in one pass; False when the kernel is unavailable.

    PairNorm (``scale_individually=False``) is ``scale (m - mean) / sqrt(eps + mean_i |m_i -
    mean|^2)``; the kernel takes the centred mean square as ``sum_i |m_i|^2 / N - |mean|^2``,
    in float64.
    """
    library = native.library("attention")
    if library is None or not native.usable(x, message):
        return False
    num_nodes, width = x.shape
    status = library.dg_pair_norm_update(
        native.pointer(x), native.pointer(message), native.pointer(sums),
        ctypes.c_double(float(norm.scale)), ctypes.c_double(float(norm.eps)),
        ctypes.c_int64(num_nodes), ctypes.c_int64(width), native.threads())
    return status == 0


def residual_update_(conv: TransformerConv, x: Tensor, table: NeighbourTable,
                     edge_attr: Tensor | None, norm: PairNorm | None,
                     workspace: Workspace | None = None) -> Tensor:
    """``x + PairNorm(conv(x))`` (``x + conv(x)`` without ``norm``) for ONE graph (PairNorm
    over all nodes), written into ``x`` where the native kernel runs (inference, CPU float32;
    also without ``norm`` on the chunked CPU path), otherwise a new tensor. Returns the
    updated ``x``.

    The kernel gathers PairNorm's statistics while it writes the messages, so the normalisation
    and the residual add are one more pass instead of PairNorm's five.
    """
    fused = ((norm is None or not norm.scale_individually) and not torch.is_grad_enabled()
             and x.device.type == "cpu" and x.dtype == torch.float32
             and not torch.is_autocast_enabled("cpu"))
    if not fused:
        message = transformer_conv(conv, x, table, edge_attr, workspace=workspace)
        return x + (message if norm is None else norm(message))
    workspace = Workspace() if workspace is None else workspace
    # The message lives only until the update below: one buffer serves every layer.
    message, sums = _cpu_message(conv, x, table, edge_attr, workspace, statistics=norm is not None,
                                 out=workspace.get("message", (x.shape[0], conv.heads
                                                               * conv.out_channels), x))
    if norm is None:
        return x.add_(message)
    if sums is not None and _native_pair_norm_update(x, message, sums, norm):
        return x
    return x + norm(message)


def _cpu_message(conv: TransformerConv, x: Tensor, table: NeighbourTable,
                 edge_attr: Tensor | None, workspace: Workspace,
                 chunk_size: int = CHUNK_SIZE, use_native: bool = True,
                 statistics: bool = False, out: Tensor | None = None
                 ) -> tuple[Tensor, Tensor | None]:
    """The layer's message on the CPU without autograd: one projection GEMM into the
    workspace, then the fused kernel (:func:`_native_attention`, into ``out`` when given) or,
    where it does not run, the chunked form. Also returns the kernel's PairNorm sums when
    ``statistics`` and the kernel ran, else None."""
    edges = None if edge_attr is None else table.edge_table(edge_attr)
    edge_weight = (None if edge_attr is None
                   else conv.lin_edge.weight.view(conv.heads, conv.out_channels, -1))
    weight, bias = _fused_projection(conv)
    projected = torch.mm(x, weight.T,
                         out=workspace.get("projected", (x.shape[0], weight.shape[0]), x))
    if use_native:
        result = _native_attention(projected, table.sources, edges, edge_weight, conv.heads,
                                   statistics=statistics, bias=bias, out=out)
        if result is not None:
            return result if statistics else (result, None)
    projected += bias
    return _chunked_attention(projected, table.sources, edges, edge_weight, conv.heads,
                              chunk_size, workspace), None


_compiled: dict[str, Callable[..., Tensor]] = {}


def _compiled_attention() -> Callable[..., Tensor]:
    """:func:`_dense_attention` through ``torch.compile`` (built on first use, dynamic shapes)."""
    if "dense" not in _compiled:
        _compiled["dense"] = torch.compile(_dense_attention, dynamic=True)
    return _compiled["dense"]


def transformer_conv(conv: TransformerConv, x: Tensor, table: NeighbourTable,
                     edge_attr: Tensor | None = None, chunk_size: int = CHUNK_SIZE,
                     workspace: Workspace | None = None, compiled: bool = False,
                     use_native: bool = True) -> Tensor:
    """``conv(x, edge_index, edge_attr)`` for the regular graph ``table`` (module docstring).

    Args:
        conv: a ``TransformerConv`` for which :func:`supports` holds; its weights are used.
        x: ``(N, D)`` node features.
        table: the graph, every node with ``k >= 1`` sources.
        edge_attr: ``(E, edge_dim)`` edge features in ``edge_index`` order, or None.
        chunk_size: targets per chunk of the CPU inference path.
        workspace: buffers to reuse across calls (one per forward); None allocates them here.
        compiled: without autograd, run the layer through ``torch.compile``.
        use_native: on CPU without autograd, use the fused C kernel when it is available
            (:mod:`dg_plugin.native`); False runs the chunked PyTorch form.

    Returns:
        ``(N, heads * C)``, as ``conv`` returns.
    """
    edges = None if edge_attr is None else table.edge_table(edge_attr)  # (N, k, edge_dim)
    if torch.is_grad_enabled():
        return _pulled_back_attention(conv, x, table.sources, edges)
    weight, bias = _fused_projection(conv)
    edge_weight = (None if edge_attr is None
                   else conv.lin_edge.weight.view(conv.heads, conv.out_channels, -1))
    if compiled:
        return _compiled_attention()(torch.addmm(bias, x, weight.T), table.sources, edges,
                                     edge_weight, conv.heads)
    # The chunked path writes into out= buffers, which autocast's mixed dtypes would break.
    if x.device.type != "cpu" or torch.is_autocast_enabled("cpu"):
        return _dense_attention(torch.addmm(bias, x, weight.T), table.sources, edges,
                                edge_weight, conv.heads)
    workspace = Workspace() if workspace is None else workspace
    return _cpu_message(conv, x, table, edge_attr, workspace, chunk_size, use_native)[0]
