"""DynamicGlue's assignment head after the similarity GEMM, by the C kernel ``head.c``.

``log_assignment_matrix`` followed by ``mutual_matches`` in PyTorch passes over ``(N, M)``
matrices about ten times (two logsumexps with their ``exp`` intermediates, a strided column
reduction, the broadcast sum, two argmaxes). The kernel reads ``S`` twice and writes the output
once: pass 1 takes both logsumexps (the column ones as running per-thread partials), pass 2
writes ``log P`` together with its row argmax and per-thread column argmax, and the mutual
filter is ``O(N + M)`` on top. It runs on PyTorch's OpenMP threads (``native/parallel.h``).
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
                               threshold: float, out: Tensor | None = None
                               ) -> tuple[Tensor, Matches] | None:
    """``log_assignment_matrix(scores, logits0, logits1)`` and ``mutual_matches`` of its
    ``[:-1, :-1]`` block, in two passes over ``scores``.

    Args:
        scores: ``(N, M)`` similarity ``S``, float32; either contiguous, or ``out[:N, :M]``.
        out: ``(N + 1, M + 1)`` float32 to write the log assignment into, or None for a new
            tensor. With ``scores = out[:N, :M]`` (a similarity GEMM written there with
            ``torch.mm(..., out=out[:N, :M])``) the head runs in place: the only ``(N, M)``
            memory of the head is then its output, whose first touch (page faults) is the
            GEMM's, instead of a second fresh matrix (about 25 ms at 4096 x 4096 here).
        logits0: ``(N,)`` matchability logits of image 0; ``logits1`` ``(M,)`` of image 1.
        threshold: minimum ``P_ij`` of a match (compared in float32, as torch does).

    Returns:
        The ``(N + 1, M + 1)`` log assignment and ``(matches0 (N,), matches1 (M,),
        matching_scores0 (N,), matching_scores1 (M,))``; None when the kernel cannot take these
        inputs, so that the caller runs the PyTorch functions: disabled or not built, not CPU
        float32, recording autograd, ``N`` or ``M`` beyond int32, out of memory, or ``scores``
        holding NaN, inf or ``|S| > FLT_MAX / 4``, or NaN logits.

    Raises:
        ValueError: when the shapes of ``scores``, ``logits0`` and ``logits1`` disagree.
    """
    _check(scores, logits0, logits1)
    library = native.library("head")
    tensors = (scores, logits0, logits1)
    if library is None or any(t.dtype != torch.float32 or t.device.type != "cpu"
                              for t in tensors):
        return None
    n, m = scores.shape
    in_place = (out is not None and scores.numel() > 0 and scores.data_ptr() == out.data_ptr()
                and scores.stride() == (m + 1, 1))
    if out is not None and (out.shape != (n + 1, m + 1) or out.dtype != torch.float32
                            or not out.is_contiguous()):
        raise ValueError(f"out must be a contiguous float32 ({n + 1}, {m + 1}) tensor, got "
                         f"{out.dtype} {tuple(out.shape)}")
    if not in_place:
        scores = scores.contiguous()
    logits0, logits1 = logits0.contiguous(), logits1.contiguous()
    if not native.usable(scores if not in_place else out, logits0, logits1):
        return None
    if out is None:
        out = scores.new_empty(n + 1, m + 1)
    matches0, matches1 = torch.empty(n, dtype=torch.int64), torch.empty(m, dtype=torch.int64)
    scores0, scores1 = scores.new_empty(n), scores.new_empty(m)
    status = library.dg_head(
        native.pointer(scores), ctypes.c_int64(m + 1 if in_place else m),
        *(native.pointer(t) for t in (logits0, logits1)), ctypes.c_float(threshold),
        *(native.pointer(t) for t in (out, matches0, matches1, scores0, scores1)),
        ctypes.c_int64(n), ctypes.c_int64(m), native.threads())
    if status:
        return None  # inputs the kernel does not take (docstring), or out of memory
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
