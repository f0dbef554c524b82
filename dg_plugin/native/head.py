"""DynamicGlue's assignment head after the similarity GEMM, by the C kernel ``head.c``.

``log_assignment_matrix`` followed by ``mutual_matches`` in PyTorch passes over ``(N, M)``
matrices about ten times (two logsumexps with their ``exp`` intermediates, a strided column
reduction, the broadcast sum, two argmaxes). The kernel reads ``S`` twice and writes the
output once: pass 1 takes both logsumexps (column ones as running per-range partials), pass 2
writes ``log P`` together with its row argmax and per-range column argmax, and the mutual filter
is ``O(N + M)`` on top.
"""

from __future__ import annotations

import ctypes

import torch
from torch import Tensor

from dg_plugin import native

Matches = tuple[Tensor, Tensor, Tensor, Tensor]


def _check(scores: Tensor, logits0: Tensor, logits1: Tensor) -> None:
    if scores.dim() != 2:
        raise ValueError(f"scores must be (N, M), got shape {tuple(scores.shape)}")
    n, m = scores.shape
    if logits0.shape != (n,):
        raise ValueError(f"logits0 must be ({n},) for scores {tuple(scores.shape)}, "
                         f"got {tuple(logits0.shape)}")
    if logits1.shape != (m,):
        raise ValueError(f"logits1 must be ({m},) for scores {tuple(scores.shape)}, "
                         f"got {tuple(logits1.shape)}")


def log_assignment_and_matches(scores: Tensor, logits0: Tensor, logits1: Tensor,
                               threshold: float) -> tuple[Tensor, Matches] | None:
    """``log_assignment_matrix(scores, logits0, logits1)`` and ``mutual_matches`` of its
    ``[:-1, :-1]`` block, in two passes over ``scores``.

    Args:
        scores: ``(N, M)`` similarity ``S``, float32.
        logits0: ``(N,)`` matchability logits of image 0; ``logits1`` ``(M,)`` of image 1.
        threshold: minimum ``P_ij`` of a match (compared in float32, as torch does).

    Returns:
        The ``(N + 1, M + 1)`` log assignment and ``(matches0 (N,), matches1 (M,),
        matching_scores0 (N,), matching_scores1 (M,))``; None when the kernel cannot take these
        inputs (disabled, not built, not CPU float32, under autograd, ``N`` or ``M`` beyond
        int32, or ``scores`` holding NaN, inf or ``|S| > FLT_MAX / 4``, or NaN logits), so
        that the caller runs the PyTorch functions.

    Raises:
        ValueError: when the shapes of ``scores``, ``logits0`` and ``logits1`` disagree.
    """
    _check(scores, logits0, logits1)
    library = native.library("head")
    tensors = (scores, logits0, logits1)
    if (library is None or any(t.dtype != torch.float32 for t in tensors)
            or not native.usable(*(t.contiguous() for t in tensors))
            or max(scores.shape) >= 2**31):
        return None
    scores, logits0, logits1 = (t.contiguous() for t in tensors)
    n, m = scores.shape
    row_terms, col_terms = scores.new_empty(n), scores.new_empty(m)
    sizes = (ctypes.c_int64(m),)
    pointers = [native.pointer(t) for t in (scores, logits0)]
    partials: dict[int, Tensor] = {}
    status: list[int] = []

    def reduce(begin: int, end: int) -> None:
        partials[begin] = partial = scores.new_empty(3 * m)
        status.append(library.dg_head_reduce(*pointers, native.pointer(row_terms),
                                             native.pointer(partial), *sizes,
                                             ctypes.c_int64(begin), ctypes.c_int64(end)))

    native.parallel_rows(n, reduce)
    if any(status):
        return None
    stacked = torch.stack([partials[begin] for begin in sorted(partials)])
    if library.dg_head_columns(native.pointer(stacked), ctypes.c_int64(stacked.shape[0]),
                               native.pointer(logits1), native.pointer(col_terms), *sizes):
        return None

    out = scores.new_empty(n + 1, m + 1)
    best1 = torch.empty(n, dtype=torch.int64)
    columns: dict[int, tuple[Tensor, Tensor]] = {}

    def write(begin: int, end: int) -> None:
        columns[begin] = best, arg = scores.new_empty(m), torch.empty(m, dtype=torch.int32)
        library.dg_head_write(*pointers, native.pointer(row_terms), native.pointer(col_terms),
                              native.pointer(out), native.pointer(best1), native.pointer(best),
                              native.pointer(arg), *sizes, ctypes.c_int64(begin),
                              ctypes.c_int64(end))

    native.parallel_rows(n, write)
    order = sorted(columns)
    col_best = torch.stack([columns[begin][0] for begin in order])
    col_arg = torch.stack([columns[begin][1] for begin in order])
    matches0, matches1 = torch.empty(n, dtype=torch.int64), torch.empty(m, dtype=torch.int64)
    scores0, scores1 = scores.new_empty(n), scores.new_empty(m)
    library.dg_head_finish(native.pointer(logits1), native.pointer(col_best),
                           native.pointer(col_arg), ctypes.c_int64(len(order)),
                           native.pointer(out), native.pointer(best1),
                           *(native.pointer(t) for t in (matches0, matches1, scores0, scores1)),
                           ctypes.c_int64(n), ctypes.c_int64(m), ctypes.c_float(threshold))
    return out, (matches0, matches1, scores0, scores1)


def exp_nonpositive(values: Tensor) -> Tensor | None:
    """The kernel's vectorised ``exp`` for ``values <= 0`` (results below ``1e-38`` flush to 0),
    exposed for its accuracy test; None when the kernel is unavailable.

    Args:
        values: float32 tensor of non-positive values, any shape.
    """
    library = native.library("head")
    if library is None:
        return None
    values = values.detach().to(torch.float32).contiguous()
    result = torch.empty_like(values)
    library.dg_head_exp(native.pointer(values), native.pointer(result),
                        ctypes.c_int64(values.numel()))
    return result
