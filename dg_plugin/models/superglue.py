"""SuperGlue (Sarlin, DeTone, Malisiewicz, Rabinovich, CVPR 2020): attentional GNN and
optimal-transport assignment with a learned dustbin.

Read top to bottom: the log-space Sinkhorn, the MLPs and attention blocks, then the model.

Per pair, with keypoints normalised to ``(k - size / 2) / (0.7 max(size))`` and detection scores
``s`` (ones when the batch has no ``scores0/1``)::

    x_i = descriptor_i + KeypointEncoder([p_i, s_i])     MLP 3 -> 32 -> 64 -> 128 -> 256 -> d
    layer l (self or cross, alternating):
        m_i = MultiHeadAttention(x_i, sources)                       sources: same / other image
        x_i = x_i + MLP([x_i, m_i])                                   MLP 2d -> 2d -> d
    S_ij = <W x_i, W y_j> / sqrt(d)
    log P = log-Sinkhorn of [[S, z], [z, z]]  (z: the learned dustbin score)

The MLPs carry BatchNorm, as in the paper. They run on all keypoints of the batch at once (image 0
and image 1 separately, like the reference's ``(B, C, N)`` tensors), so in training their
statistics cover the batch; attention runs pair by pair. In ``eval()`` a pair's result does not
depend on the rest of the batch.

Sinkhorn marginals (SuperGlue's normalisation): for ``N`` keypoints in image 0 and ``M`` in
image 1, every real row and column has mass 1, the dustbin row ``M`` and the dustbin column ``N``;
the iteration runs on these marginals divided by ``N + M`` and the result is multiplied back.
The ``(N + 1, M + 1)`` output has :func:`dg_plugin.losses.nll_loss`'s layout: ``log P_ij`` top
left, ``log P_i,dustbin`` in the last column, ``log P_dustbin,j`` in the last row.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor, nn

from dg_plugin.batching import pair_slices
from dg_plugin.losses import batch_nll_loss
from dg_plugin.models.base import (Matcher, attention, check_heads, check_pair_inputs,
                                   input_projection)
from dg_plugin.models.dynamicglue import mutual_matches


def log_sinkhorn(scores: Tensor, dustbin_score: Tensor, iterations: int) -> Tensor:
    """Entropic optimal transport with dustbins, in log space (see the module docstring).

    Args:
        scores: ``(N, M)`` similarities.
        dustbin_score: scalar score of every dustbin entry.
        iterations: Sinkhorn iterations (each a row then a column normalisation).

    Returns:
        ``(N + 1, M + 1)`` log transport plan, scaled so real rows and columns sum to 1.
    """
    n, m = scores.shape
    if n == 0 or m == 0:  # every keypoint goes to the dustbin
        return scores.new_zeros(n + 1, m + 1) + 0.0 * dustbin_score
    couplings = torch.cat([torch.cat([scores, dustbin_score.expand(n, 1)], 1),
                           dustbin_score.expand(1, m + 1)], 0)
    log_total = math.log(n + m)
    log_rows = torch.cat([scores.new_zeros(n), scores.new_full((1,), math.log(m))]) - log_total
    log_columns = torch.cat([scores.new_zeros(m), scores.new_full((1,), math.log(n))]) - log_total
    row_potential = scores.new_zeros(n + 1)
    column_potential = scores.new_zeros(m + 1)
    for _ in range(iterations):
        row_potential = log_rows - torch.logsumexp(couplings + column_potential[None, :], 1)
        column_potential = log_columns - torch.logsumexp(couplings + row_potential[:, None], 0)
    return couplings + row_potential[:, None] + column_potential[None, :] + log_total


def mlp(channels: list[int]) -> nn.Sequential:
    """Linear layers with BatchNorm and ReLU between them (none after the last); the last bias
    starts at 0 so that each residual update starts small."""
    layers: list[nn.Module] = []
    for index in range(1, len(channels)):
        layers.append(nn.Linear(channels[index - 1], channels[index]))
        if index < len(channels) - 1:
            layers += [nn.BatchNorm1d(channels[index]), nn.ReLU()]
    nn.init.zeros_(layers[-1].bias)
    return nn.Sequential(*layers)


def normalize_keypoints_superglue(keypoints: Tensor, image_size: Tensor) -> Tensor:
    """``(N, 2)`` pixels (x, y) -> ``(k - size / 2) / (0.7 max(size))``; size (W, H)."""
    size = image_size.to(keypoints)
    return (keypoints - size / 2) / (0.7 * size.max())


class MultiHeadAttention(nn.Module):
    """Scaled dot-product attention with ``num_heads`` heads and a merge projection."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.query = nn.Linear(dim, dim)
        self.key = nn.Linear(dim, dim)
        self.value = nn.Linear(dim, dim)
        self.merge = nn.Linear(dim, dim)

    def _heads(self, x: Tensor) -> Tensor:
        return x.unflatten(-1, (self.num_heads, -1)).transpose(0, 1)  # (H, N, head_dim)

    def forward(self, x: Tensor, source: Tensor) -> Tensor:
        """``x (N, d)`` attends to ``source (S, d)`` -> messages ``(N, d)`` (0 when S = 0)."""
        if source.shape[0] == 0:
            return self.merge(torch.zeros_like(x))
        context = attention(self._heads(self.query(x)), self._heads(self.key(source)),
                            self._heads(self.value(source)))
        return self.merge(context.transpose(0, 1).flatten(-2))


class AttentionalPropagation(nn.Module):
    """One message-passing layer: attention, then ``MLP([x, message])`` as the residual update."""

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.attention = MultiHeadAttention(dim, num_heads)
        self.update = mlp([2 * dim, 2 * dim, dim])


class SuperGlue(Matcher):
    """The SuperGlue matcher (see the module docstring).

    Inputs: a pair or batch in the layout of :mod:`dg_plugin.batching` with ``keypoints0/1``,
    ``descriptors0/1 (., input_dim)``, ``image_size0/1`` (W, H) and optionally ``scores0/1``
    (detection scores, ones when absent). Outputs (local indices): ``matches0/1`` (-1 unmatched),
    ``matching_scores0/1`` (``P`` of the match, 0 unmatched) and ``log_assignment``, B tensors
    ``(N_b + 1, M_b + 1)`` (:func:`log_sinkhorn`).

    Args:
        descriptor_dim: width ``d`` of the embeddings; a multiple of ``num_heads``.
        input_dim: descriptor size of the input; None means ``descriptor_dim``, otherwise a
            learned linear projection ``input_dim -> descriptor_dim``.
        keypoint_encoder: hidden widths of the keypoint MLP ``3 -> ... -> d``.
        gnn_layers: ``"self"`` / ``"cross"`` per message-passing layer, in order.
        num_heads: attention heads.
        sinkhorn_iterations: Sinkhorn iterations.
        match_threshold: minimum ``P_ij`` of a returned (mutual-max) match.
    """

    trainable = True

    def __init__(self, *, descriptor_dim: int = 256, input_dim: int | None = None,
                 keypoint_encoder: tuple[int, ...] | list[int] = (32, 64, 128, 256),
                 gnn_layers: tuple[str, ...] | list[str] = ("self", "cross") * 9,
                 num_heads: int = 4, sinkhorn_iterations: int = 100,
                 match_threshold: float = 0.2) -> None:
        super().__init__()
        check_heads(descriptor_dim, num_heads)
        unknown = sorted(set(gnn_layers) - {"self", "cross"})
        if unknown:
            raise ValueError(f"gnn_layers may hold only 'self' and 'cross', got {unknown}")
        self.descriptor_dim = descriptor_dim
        self.input_dim = descriptor_dim if input_dim is None else input_dim
        self.gnn_layers = list(gnn_layers)
        self.sinkhorn_iterations = sinkhorn_iterations
        self.match_threshold = match_threshold

        self.input_projection = input_projection(self.input_dim, descriptor_dim)
        self.keypoint_encoder = mlp([3, *keypoint_encoder, descriptor_dim])
        self.layers = nn.ModuleList(AttentionalPropagation(descriptor_dim, num_heads)
                                    for _ in self.gnn_layers)
        self.final_projection = nn.Linear(descriptor_dim, descriptor_dim)
        self.dustbin_score = nn.Parameter(torch.tensor(1.0))

    def _encode(self, data: dict[str, Any], side: str) -> Tensor:
        keypoints = data[f"keypoints{side}"]
        scores = data.get(f"scores{side}")
        if scores is None:
            scores = keypoints.new_ones(keypoints.shape[0])
        elif tuple(scores.shape) != (keypoints.shape[0],):
            raise ValueError(f"scores{side} must have shape (N,) = ({keypoints.shape[0]},), "
                             f"got {tuple(scores.shape)}")
        batch = data[f"batch{side}"].to(keypoints.device)
        points = normalize_keypoints_superglue(keypoints, data[f"image_size{side}"][batch]) \
            if keypoints.shape[0] else keypoints
        features = torch.cat([points, scores.to(keypoints)[:, None]], 1)
        encoding = self.keypoint_encoder(features) if features.shape[0] else \
            features.new_zeros(0, self.descriptor_dim)
        return self.input_projection(data[f"descriptors{side}"]) + encoding

    def match(self, data: dict[str, Any]) -> dict[str, Any]:
        """Match a batch (see :mod:`dg_plugin.batching`); the outputs of the class docstring."""
        check_pair_inputs(data, descriptor_dim=self.input_dim)
        num_pairs = data["ptr0"].numel() - 1
        for side in "01":
            size = data.get(f"image_size{side}")
            if not isinstance(size, Tensor) or tuple(size.shape) != (num_pairs, 2):
                raise ValueError(f"image_size{side} (W, H) of shape (B, 2) = ({num_pairs}, 2) "
                                 f"is needed to normalise the keypoints")
        slices0, slices1 = pair_slices(data["ptr0"]), pair_slices(data["ptr1"])
        x0, x1 = self._encode(data, "0"), self._encode(data, "1")
        for layer, kind in zip(self.layers, self.gnn_layers):
            messages0, messages1 = [], []
            for pair0, pair1 in zip(slices0, slices1):
                source0, source1 = (x0[pair0], x1[pair1]) if kind == "self" else \
                    (x1[pair1], x0[pair0])
                messages0.append(layer.attention(x0[pair0], source0))
                messages1.append(layer.attention(x1[pair1], source1))
            # Both images update from the same (old) embeddings.
            delta0 = self._update(layer, x0, torch.cat(messages0))
            delta1 = self._update(layer, x1, torch.cat(messages1))
            x0, x1 = x0 + delta0, x1 + delta1
        projected0, projected1 = self.final_projection(x0), self.final_projection(x1)

        outputs: dict[str, list[Tensor]] = {key: [] for key in (
            "matches0", "matches1", "matching_scores0", "matching_scores1")}
        log_assignment = []
        for pair0, pair1 in zip(slices0, slices1):
            scores = projected0[pair0] @ projected1[pair1].T / math.sqrt(self.descriptor_dim)
            pair_assignment = log_sinkhorn(scores, self.dustbin_score, self.sinkhorn_iterations)
            log_assignment.append(pair_assignment)
            matches = mutual_matches(pair_assignment[:-1, :-1], self.match_threshold)
            for key, value in zip(outputs, matches):
                outputs[key].append(value)
        pred: dict[str, Any] = {key: torch.cat(values) for key, values in outputs.items()}
        pred["log_assignment"] = log_assignment
        return pred

    @staticmethod
    def _update(layer: AttentionalPropagation, x: Tensor, message: Tensor) -> Tensor:
        if x.shape[0] == 0:
            return x
        return layer.update(torch.cat([x, message], -1))

    def loss(self, pred: dict[str, Any], data: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        """:func:`dg_plugin.losses.nll_loss` of the Sinkhorn ``log_assignment``: ground-truth
        matches and, for non-matchable keypoints, their dustbin entries."""
        return batch_nll_loss(pred["log_assignment"], data)
