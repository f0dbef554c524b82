"""Training losses on the assignment of a matcher (LightGlue layout of ``log_assignment``)."""

from __future__ import annotations

import torch
from torch import Tensor

from dg_plugin.batching import ensure_batched, pair_slices


def _check_labels(labels: Tensor, size: int, name: str) -> None:
    if labels.numel() and (labels.min() < -2 or labels.max() >= size):
        raise ValueError(f"{name} must hold indices in [0, {size}) or -1 / -2, "
                         f"got values in [{int(labels.min())}, {int(labels.max())}]")


def nll_loss(log_assignment: list[Tensor], gt_matches0: Tensor, gt_matches1: Tensor, ptr0: Tensor,
             ptr1: Tensor, moving0: Tensor | None = None, moving1: Tensor | None = None,
             moving_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """Negative log-likelihood of the ground-truth assignment, ``-(L_M + L_N^A + L_N^B)``.

    Per pair: ``L_M`` is the mean of ``log P_ij`` over the ground-truth matches
    ``gt_matches0[i] = j >= 0``; ``L_N^A = 1 / (2 |N_A|) * sum_{i in N_A} log(1 - sigma_i)`` over
    the non-matchable keypoints ``N_A`` of image 0 (``gt_matches0 == -1``), read from the last
    column of ``log_assignment``; ``L_N^B`` the same for image 1 (``gt_matches1 == -1``, last row).
    A term with an empty set is 0. Unlabelled keypoints (-2) are ignored. The loss is the mean
    over the pairs with at least one labelled keypoint; a batch without any returns a zero that
    is still connected to ``log_assignment`` (so ``backward`` works and gives zero gradients).

    Args:
        log_assignment: B tensors ``(N_b + 1, M_b + 1)``: ``log P`` in the top-left block,
            ``log(1 - sigma)`` of image 0 in ``[:-1, -1]`` and of image 1 in ``[-1, :-1]``.
        gt_matches0: ``(N_total,)`` local index into image 1, -1 non-matchable, -2 unlabelled.
        gt_matches1: ``(M_total,)`` local index into image 0, same codes.
        ptr0: ``(B+1,)`` offsets of image 0; ``ptr1`` of image 1.
        moving0, moving1: ``(N_total,)`` / ``(M_total,)`` bool, keypoints labelled as on a
            moving object (a street pair's ``moving0/1``); None: none.
        moving_weight: weight of a non-matchable moving keypoint in ``L_N^A`` / ``L_N^B``
            (the others weigh 1; the term is then the weighted mean). 1 = the plain loss.
            Moving keypoints are a few percent of the non-matchable ones, so without it their
            refusal is a small share of the loss.

    Returns:
        The scalar loss and the batch means of its terms, as positive NLLs, for logging:
        ``loss/total``, ``loss/match``, ``loss/unmatchable0``, ``loss/unmatchable1``.
    """
    if len(log_assignment) != ptr0.numel() - 1:
        raise ValueError(f"log_assignment has {len(log_assignment)} pairs but ptr0 has "
                         f"{ptr0.numel() - 1}")
    if not moving_weight > 0:
        raise ValueError(f"moving_weight must be > 0, got {moving_weight}")
    for name, flags, labels in (("moving0", moving0, gt_matches0), ("moving1", moving1,
                                                                       gt_matches1)):
        if flags is not None and flags.shape != labels.shape:
            raise ValueError(f"{name} has shape {tuple(flags.shape)} but its labels "
                             f"{tuple(labels.shape)}")
    zero = sum(scores.sum() * 0.0 for scores in log_assignment)
    match_terms, unmatchable0_terms, unmatchable1_terms = [], [], []
    for scores, pair0, pair1 in zip(log_assignment, pair_slices(ptr0), pair_slices(ptr1)):
        labels0, labels1 = gt_matches0[pair0].long(), gt_matches1[pair1].long()
        n, m = labels0.shape[0], labels1.shape[0]
        if scores.shape != (n + 1, m + 1):
            raise ValueError(f"log_assignment entry has shape {tuple(scores.shape)} but the pair "
                             f"has {n} x {m} keypoints, expected {(n + 1, m + 1)}")
        _check_labels(labels0, m, "gt_matches0")
        _check_labels(labels1, n, "gt_matches1")
        if not ((labels0 != -2).any() or (labels1 != -2).any()):
            continue
        matched = labels0 >= 0
        if matched.any():
            rows = matched.nonzero().squeeze(1)
            match_terms.append(-scores[rows, labels0[rows]].mean())
        else:
            match_terms.append(zero)
        for labels, flags, part, values, terms in (
                (labels0, moving0, pair0, scores[:-1, -1], unmatchable0_terms),
                (labels1, moving1, pair1, scores[-1, :-1], unmatchable1_terms)):
            unmatchable = labels == -1
            if not unmatchable.any():
                terms.append(zero)
                continue
            if flags is None or moving_weight == 1.0:
                terms.append(-values[unmatchable].mean() / 2)
                continue
            weights = 1.0 + (moving_weight - 1.0) * flags[part][unmatchable].to(values.dtype)
            terms.append(-(weights * values[unmatchable]).sum() / weights.sum() / 2)
    if not match_terms:
        terms = {"loss/match": zero, "loss/unmatchable0": zero, "loss/unmatchable1": zero}
        return zero, {"loss/total": zero.detach(), **{k: v.detach() for k, v in terms.items()}}
    match = torch.stack(match_terms).mean()
    unmatchable0 = torch.stack(unmatchable0_terms).mean()
    unmatchable1 = torch.stack(unmatchable1_terms).mean()
    total = match + unmatchable0 + unmatchable1
    logs = {"loss/total": total.detach(), "loss/match": match.detach(),
            "loss/unmatchable0": unmatchable0.detach(), "loss/unmatchable1": unmatchable1.detach()}
    return total, logs


def deep_supervision_nll_loss(layer_log_assignments: list[list[Tensor]], gt_matches0: Tensor,
                              gt_matches1: Tensor, ptr0: Tensor,
                              ptr1: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
    """:func:`nll_loss` of the assignment after every layer, averaged over the layers (LightGlue).

    Args:
        layer_log_assignments: one list per layer of B tensors ``(N_b + 1, M_b + 1)`` in the
            layout of :func:`nll_loss`.
        gt_matches0, gt_matches1, ptr0, ptr1: as for :func:`nll_loss`.

    Returns:
        The scalar mean over layers, and for logging the layer means of the :func:`nll_loss`
        terms plus ``loss/last_layer``, the total of the last layer alone.
    """
    if len(layer_log_assignments) == 0:
        raise ValueError("layer_log_assignments is empty; expected one entry per layer")
    totals, logs = [], []
    for log_assignment in layer_log_assignments:
        total, terms = nll_loss(log_assignment, gt_matches0, gt_matches1, ptr0, ptr1)
        totals.append(total)
        logs.append(terms)
    mean = torch.stack(totals).mean()
    out = {key: torch.stack([terms[key] for terms in logs]).mean() for key in logs[0]}
    out["loss/total"] = mean.detach()
    out["loss/last_layer"] = logs[-1]["loss/total"]
    return mean, out


def batch_nll_loss(log_assignment: list[Tensor], data: dict, moving_weight: float = 1.0
                   ) -> tuple[Tensor, dict[str, Tensor]]:
    """:func:`nll_loss` with the labels, offsets and (when ``moving_weight != 1``) the moving
    labels ``moving0/1`` of a batch (or single pair) ``data``."""
    data = ensure_batched(data)
    for key in ("gt_matches0", "gt_matches1"):
        if key not in data:
            raise ValueError(f"{key} is needed for the loss but missing from the batch")
    moving = [data.get(f"moving{side}") if moving_weight != 1.0 else None for side in "01"]
    return nll_loss(log_assignment, data["gt_matches0"], data["gt_matches1"], data["ptr0"],
                    data["ptr1"], moving[0], moving[1], moving_weight)


def token_confidence_loss(confidences: list[Tensor], agreements: list[Tensor]) -> Tensor:
    """Binary cross-entropy of confidence tokens against "this layer already gives the final
    answer for this point" (LightGlue's confidence classifier).

    Args:
        confidences: per (pair, layer) the tokens ``(N,)`` in (0, 1) of the points of one image.
        agreements: matching ``(N,)`` bool targets, True where the point's match (or its being
            unmatched) after that layer equals the one after the last layer.

    Returns:
        The mean over all points of all entries; a zero connected to ``confidences`` when there
        are no points.
    """
    if len(confidences) != len(agreements):
        raise ValueError(f"{len(confidences)} confidence entries but {len(agreements)} targets")
    values = [c.reshape(-1) for c in confidences]
    targets = [a.reshape(-1).to(c.dtype) for a, c in zip(agreements, values)]
    for value, target in zip(values, targets):
        if value.shape != target.shape:
            raise ValueError(f"confidences of shape {tuple(value.shape)} but targets of shape "
                             f"{tuple(target.shape)}")
    if not values or sum(v.numel() for v in values) == 0:
        return sum((v.sum() * 0.0 for v in values), torch.zeros(()))
    value, target = torch.cat(values), torch.cat(targets)
    # Tokens are probabilities; clamping keeps log() finite for saturated tokens.
    return torch.nn.functional.binary_cross_entropy(value.clamp(1e-6, 1 - 1e-6), target)


def refuse_moving(teacher: list[Tensor], moving0: Tensor, moving1: Tensor, ptr0: Tensor,
                  ptr1: Tensor) -> list[Tensor]:
    """A teacher's log assignments with every keypoint labelled moving sent to its dustbin.

    For distilling a teacher that matches moving objects (a matcher trained on static scenes)
    on pairs whose labels say where they are: a moving keypoint's row (or column) of the
    ``(N, M)`` block becomes ``-inf`` (probability 0, so :func:`distillation_loss` ignores
    it) and its dustbin entry ``0`` (probability 1); its partners keep the rest of their row.
    Everything else is the teacher's.

    Args:
        teacher: B tensors ``(N_b + 1, M_b + 1)``, the teacher's log assignment.
        moving0, moving1: ``(N_total,)`` / ``(M_total,)`` bool, the batch's moving labels.
        ptr0, ptr1: ``(B + 1,)`` offsets of each pair's keypoints in the batch.

    Raises:
        ValueError: the labels do not cover the batch's keypoints (names the side).
    """
    for side, flags, ptr in (("moving0", moving0, ptr0), ("moving1", moving1, ptr1)):
        if flags.dim() != 1 or flags.shape[0] != int(ptr[-1]) or len(ptr) != len(teacher) + 1:
            raise ValueError(f"{side} must have one flag per keypoint of the batch's "
                             f"{len(teacher)} pairs ({int(ptr[-1])}), got shape "
                             f"{tuple(flags.shape)}")
    out = []
    for b, log_t in enumerate(teacher):
        rows = moving0[int(ptr0[b]):int(ptr0[b + 1])].to(log_t.device).bool()
        cols = moving1[int(ptr1[b]):int(ptr1[b + 1])].to(log_t.device).bool()
        log_t = log_t.clone()
        block = log_t[:-1, :-1]
        block[rows] = float("-inf")
        block[:, cols] = float("-inf")
        log_t[:-1, -1][rows] = 0.0
        log_t[-1, :-1][cols] = 0.0
        out.append(log_t)
    return out


def distillation_loss(student: list[Tensor], teacher: list[Tensor]
                      ) -> tuple[Tensor, dict[str, Tensor]]:
    """:func:`nll_loss` with a teacher's soft assignment in place of the labels.

    Per pair, with ``P^T = exp(teacher)`` (the teacher's assignment probabilities, its dustbins
    ``1 - sigma^T``) and ``log P^S = student``: the match term is the ``P^T``-weighted mean of
    ``log P^S_ij`` over the ``(N, M)`` block, each unmatchable term half the
    ``(1 - sigma^T)``-weighted mean of the student's dustbin column / row. With a hard teacher
    (``P^T`` in {0, 1}) this is :func:`nll_loss` of the teacher's matches as labels; a soft one
    also passes on how sure it is. Entries the teacher puts at probability 0 (``-inf``: pruned
    points) do not count, whatever the student gives them. The loss is the mean over pairs.

    Args:
        student: B tensors ``(N_b + 1, M_b + 1)``, the student's log assignment (with grad).
        teacher: B tensors of the same shapes, the teacher's (no grad needed).

    Raises:
        ValueError: the lists or a pair's shapes disagree (names the pair).
    """
    if len(student) != len(teacher):
        raise ValueError(f"student has {len(student)} pairs but teacher {len(teacher)}")
    # a zero connected to the student (its -inf entries, if any, must not make it NaN)
    zero = sum(torch.where(torch.isfinite(scores), scores, 0.0).sum() * 0.0 for scores in student)
    match_terms, unmatchable_terms = [], []

    def weighted_mean(log_student: Tensor, log_teacher: Tensor) -> Tensor:
        weights = log_teacher.detach().exp()
        total = weights.sum()
        if not total > 0:
            return zero
        # 0 * log P^S where the teacher gives 0, even if the student gives -inf there
        products = torch.where(weights > 0, weights * log_student, torch.zeros_like(weights))
        return -products.sum() / total

    for index, (log_s, log_t) in enumerate(zip(student, teacher)):
        if log_s.shape != log_t.shape:
            raise ValueError(f"pair {index}: student log assignment {tuple(log_s.shape)} but "
                             f"teacher {tuple(log_t.shape)}")
        match_terms.append(weighted_mean(log_s[:-1, :-1], log_t[:-1, :-1]))
        unmatchable_terms.append((weighted_mean(log_s[:-1, -1], log_t[:-1, -1])
                                  + weighted_mean(log_s[-1, :-1], log_t[-1, :-1])) / 2)
    if not match_terms:
        return zero, {"distill/total": zero.detach()}
    match = torch.stack(match_terms).mean()
    unmatchable = torch.stack(unmatchable_terms).mean()
    total = match + unmatchable
    return total, {"distill/total": total.detach(), "distill/match": match.detach(),
                   "distill/unmatchable": unmatchable.detach()}
