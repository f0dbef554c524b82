"""Attention over a CSR graph by the C kernel ``sparse.c``: DynamicGlue-LG's inference path.

The PyTorch reference (:func:`dg_plugin.models.dynamicglue_lg.sparse_self_block` /
``sparse_cross_block``) gathers the key and value rows of every edge into ``(E, H, C)``
tensors, multiplies, runs a grouped softmax and scatters the weighted values back: five passes
over memory of the size of the graph, which dominate its time on a CPU. The kernel reads each
edge's rows once, with an online softmax (running maximum), and adds the edge-feature terms of
the cross blocks (a logit bias ``w_h . a_e`` and a value term ``U_h a_e``, summed as
``U_h (sum_e alpha_e a_e)``) without materialising them per edge. It runs on PyTorch's OpenMP
threads (``native/parallel.h``). Sources that every target shares (the self graph's anchors)
are cheaper as one dense attention block than as gathered edges: the kernel then returns each
softmax's log-sum-exp and :func:`merge_softmax` joins the two.
"""

from __future__ import annotations

import ctypes

import torch
from torch import Tensor

from dg_plugin import native


def rowptr_from_counts(counts: Tensor) -> Tensor:
    """``(N + 1,)`` offsets of rows holding ``counts (N,)`` edges each."""
    return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def csr_rowptr(targets: Tensor, num_targets: int) -> Tensor:
    """``(num_targets + 1,)`` int64 offsets of edges grouped by ``targets`` (sorted)."""
    return rowptr_from_counts(torch.bincount(targets, minlength=num_targets))


def csr_attention(query: Tensor, key: Tensor, value: Tensor, rowptr: Tensor, cols: Tensor,
                  scale: float, edge_attr: Tensor | None = None,
                  logit_weight: Tensor | None = None, value_weight: Tensor | None = None,
                  return_lse: bool = False) -> Tensor | tuple[Tensor, Tensor] | None:
    """Per target ``i`` and head ``h``: ``softmax_e(scale q_ih . k_{cols[e]}h + w_h . a_e)``
    over its edges ``e in [rowptr[i], rowptr[i + 1])``, applied to ``v_{cols[e]}h + U_h a_e``
    (module docstring); a target without edges gets 0.

    Args:
        query: ``(N, H, C)`` float32, contiguous; ``key``, ``value``: ``(M, H, C)``.
        rowptr: ``(N + 1,)`` int64; ``cols``: ``(E,)`` int64 sources in ``[0, M)``.
        scale: the factor of the dot products (``C ** -0.5``).
        edge_attr: ``(E, F)`` edge features or None; ``logit_weight``: ``(H, F)``;
            ``value_weight``: ``(H * C, F)`` (the weights of bias-free ``nn.Linear`` layers).
        return_lse: also return ``(N, H)``: the log of each softmax's denominator,
            ``log sum_e exp(logit_eh)`` (``-inf`` for a target without edges), with which the
            result can be merged with a softmax over other sources (:func:`merge_softmax`).

    Returns:
        ``(N, H, C)`` (with ``return_lse``: and the ``(N, H)`` log-sum-exp), or None when
        the kernel cannot take these inputs (disabled or not built, not CPU float32 /
        contiguous, recording autograd, sizes beyond its limits, or logits that are not
        finite), so that the caller runs the PyTorch reference.
    """
    library = native.library("sparse")
    tensors = (query, key, value, rowptr, cols, edge_attr, logit_weight, value_weight)
    if library is None or not native.usable(*tensors):
        return None
    n, heads, channels = query.shape
    if (key.shape[1:] != (heads, channels) or value.shape != key.shape
            or rowptr.shape != (n + 1,) or query.dtype != torch.float32
            or rowptr.dtype != torch.int64 or cols.dtype != torch.int64):
        return None
    edge_dim = 0
    if edge_attr is not None:
        edge_dim = edge_attr.shape[1]
        if (edge_attr.shape[0] != cols.shape[0]
                or (logit_weight is not None and logit_weight.shape != (heads, edge_dim))
                or (value_weight is not None
                    and value_weight.shape != (heads * channels, edge_dim))):
            return None
    out = query.new_empty(n, heads, channels)
    lse = query.new_empty(n, heads) if return_lse else None
    status = library.dg_csr_attention(
        *(native.pointer(t) for t in (query, key, value, rowptr, cols, edge_attr,
                                      logit_weight, value_weight, out, lse)),
        ctypes.c_int64(n), ctypes.c_int64(key.shape[0]), ctypes.c_int64(heads),
        ctypes.c_int64(channels), ctypes.c_int64(edge_dim), ctypes.c_float(scale),
        native.threads())
    if status:
        return None
    return (out, lse) if return_lse else out


def merge_softmax(context_a: Tensor, lse_a: Tensor, context_b: Tensor, lse_b: Tensor) -> Tensor:
    """The attention output over the union of two disjoint source sets from each set's own
    normalised output ``context (N, H, C)`` and log-sum-exp ``lse (N, H)``: the two are
    weighted by their share of the joint denominator, ``exp(lse - logaddexp(lse_a, lse_b))``.
    ``lse_b`` must be finite (``lse_a`` may be ``-inf``: no sources in ``a``)."""
    weight_a = torch.sigmoid(lse_a - lse_b).unsqueeze(-1)  # exp(lse_a) / (exp(lse_a) + exp(lse_b))
    return context_b + weight_a * (context_a - context_b)
