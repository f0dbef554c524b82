"""DynamicGlue-LG: the authors' LightGlue layers on DynamicGlue's sparse graphs, warm-started.

The paper's model (:class:`dg_plugin.models.dynamicglue.DynamicGlue`, TransformerConv + PairNorm)
learns everything from this project's data. This second architecture keeps LightGlue's blocks,
heads and confidence classifiers unchanged, so the authors' weights (:data:`PRETRAINED`, the
same sha256-checked wheel files as ``lightglue-disk``) load into it as they are, and restricts
what each keypoint attends to:

- **self graph**: the keypoint itself, its ``k_self`` nearest keypoints (pixel distance) and
  ``num_anchors`` shared anchors of its image. Every keypoint attends to the anchors and every
  anchor attends to all keypoints of its image, so information crosses the image in two hops
  while the cost stays ``O(N (k_self + A))``. Anchors are the highest-scoring keypoints
  (``anchors="score"``: ``scores0/1`` of the batch where given, else the first keypoints, the
  strongest-first order of :func:`dg_plugin.extract`) or a farthest-point sample of the
  keypoints (``anchors="spread"``). ``self_graph="dense"`` keeps LightGlue's dense self attention.
- **cross graph**: each keypoint's ``k_cross`` most similar keypoints of the other image
  (``cross_graph="per_layer"``: cosine of the current embeddings, recomputed before every
  cross block; ``"every:R"``: every ``R`` blocks; ``"once"``: cosine of the input descriptors,
  built before the first layer from the same ``N x M`` product as the fundamental matrix's
  mutual nearest neighbours, and only restricted to the remaining points after pruning) and,
  symmetrically,
  the keypoints that count it among theirs: one undirected edge set ``U`` used in both
  directions, as LightGlue's one shared query/key projection is.
- **edge features** on the cross edges, DynamicGlue's five (:func:`dg_plugin.geometry.
  cross_edge_features`: log symmetric epipolar distance under a weighted 8-point ``F`` fitted
  once per pair to the descriptors' mutual nearest neighbours, its mean and min over ``U``, the
  match-weight sum, the time difference), enter each cross block through two projections
  initialised at zero: a per-head logit bias ``w_h . a_ij`` and a value term ``W a_ij``::

      alpha_ijh = softmax_{j in U(i)} ( q_ih . k_jh / sqrt(C) + w_lh . a_ij )
      m_ih      = sum_j alpha_ijh (v_jh + (W_l a_ij)_h)

  At zero the model is exactly the authors' LightGlue with its attention masked to these graphs
  (``tests/test_dynamicglue_lg.py`` compares the two), so fine-tuning starts from what the
  pretrained network already does and learns how much the geometry should count.

Depth stays adaptive: the confidence heads and LightGlue's early-exit and pruning rules are
inherited (:class:`dg_plugin.models.lightglue.LightGlue`), and so is its layer loop
(``LightGlue._run_layers``): this model supplies its hooks, the self block, the cross block
and what follows pruning. A pruned keypoint leaves the graphs: the self graph is rebuilt on
the points that remain, the cross graph keeps its edges between them (``"once"``, and
between two builds of ``"every:R"``) or is rebuilt before the next block. Training uses LightGlue's deep supervision and
token-confidence loss; ``moving_loss_weight`` weighs keypoints on moving objects in the
unmatchable terms, as in DynamicGlue.

Why not PyG's ``TransformerConv`` here: the pretrained blocks apply rotary encodings to queries
and keys and a shared query/key projection in the cross block, which ``TransformerConv`` has no
form for. The attention is written with gathers and PyG's grouped softmax
(:func:`torch_geometric.utils.softmax`) instead.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn
from torch_geometric.utils import softmax as grouped_softmax

from dg_plugin import native
from dg_plugin.batching import ensure_batched
from dg_plugin.geometry import (cross_edge_features, normalize_keypoints, symmetric_epipolar_distance,
                                weighted_fundamental)
from dg_plugin.graph import (cross_topk_edges, descriptor_similarity, mutual_nearest_matches,
                             self_knn_edges)
from dg_plugin.losses import batch_nll_loss, token_confidence_loss
from dg_plugin.models.base import attention, check_pair_inputs
from dg_plugin.models.dynamicglue import EDGE_DIM, scale_edge_features
from dg_plugin.models.lightglue import (ARCHITECTURE_FIELDS, CrossBlock, LightGlue, SelfBlock,
                                        confidence_threshold, normalize_keypoints_lightglue,
                                        pretrained_config, rotate)
from dg_plugin.native.sparse import csr_attention, csr_rowptr, merge_softmax, rowptr_from_counts

SELF_GRAPHS = ("knn_anchors", "dense")
CROSS_GRAPHS = ("per_layer", "once", "every:R")
"""Values of ``cross_graph`` (``every:R`` with a whole ``R >= 1``, e.g. ``every:3``)."""
ANCHOR_RULES = ("score", "spread")
SHIPPED = {"dynamicglue-lg-disk": "disk", "dynamicglue-xfeat": "xfeat"}
"""Shipped fine-tuned weights (``weights=``, a folder below ``dg_plugin/pretrained/``) -> the
authors' weights they started from, whose architecture they keep (docs/models/)."""
GRAPH_FIELDS = ("self_graph", "k_self", "num_anchors", "anchors", "k_cross", "cross_graph",
                "edge_features", "use_time", "depth")
"""Constructor arguments fixed by a set of fine-tuned weights, beside LightGlue's architecture."""


def shipped_folder(weights: str) -> Path:
    """The folder of the shipped fine-tuned weights ``weights`` (a key of :data:`SHIPPED`)."""
    if weights not in SHIPPED:
        raise ValueError(f"weights must be one of {sorted(SHIPPED)}, got {weights!r}")
    return Path(__file__).resolve().parents[1] / "pretrained" / weights


def shipped_base(weights: str) -> tuple[str, bool]:
    """``(authors' weights, new_input_projection)`` that the shipped weights ``weights`` were
    fine-tuned from, read from their ``config.json`` (:data:`SHIPPED`'s entry when it names
    none): the architecture they keep, all of it or all but the input projection."""
    path = shipped_folder(weights) / "config.json"
    conf = (json.loads(path.read_text()).get("matcher_conf") or {}) if path.is_file() else {}
    base = conf.get("weights") or SHIPPED[weights]
    return (SHIPPED[weights] if base in SHIPPED else base), bool(conf.get("new_input_projection"))


def release_preset(weights: str) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(fixed, defaults)`` arguments of the zoo preset of shipped weights ``weights``: the
    architecture and graphs stored in their ``config.json`` (a contradicting argument is an
    error) and its inference settings (arguments override them)."""
    config = json.loads((shipped_folder(weights) / "config.json").read_text())
    conf = dict(config.get("matcher_conf") or {})
    fixed = {key: conf[key] for key in (*ARCHITECTURE_FIELDS, *GRAPH_FIELDS) if key in conf}
    defaults = {key: value for key, value in conf.items()
                if key not in fixed and key != "weights"}
    return {**fixed, "weights": weights}, defaults


# Graphs -------------------------------------------------------------------------------------------

def knn_table(keypoints: Tensor, k: int) -> Tensor:
    """``(N, 1 + min(k, N - 1))``: each keypoint itself, then its ``k`` nearest (pixels)."""
    n = keypoints.shape[0]
    own = torch.arange(n, device=keypoints.device)[:, None]
    k = min(k, n - 1)
    if k <= 0:
        return own
    edges = self_knn_edges(keypoints, torch.tensor([0, n], device=keypoints.device), k)
    return torch.cat([own, edges[0].reshape(n, k)], 1)  # edges come grouped by target


def farthest_point_sample(points: Tensor, count: int) -> Tensor:
    """``count`` indices of ``points (N, 2)``: greedy farthest-point sampling from the first
    point (deterministic; ties go to the lower index)."""
    n = points.shape[0]
    count = min(count, n)
    if count <= 0:
        return torch.empty(0, dtype=torch.long, device=points.device)
    chosen = torch.empty(count, dtype=torch.long, device=points.device)
    chosen[0] = 0
    distance = (points - points[0]).square().sum(-1)
    for step in range(1, count):
        chosen[step] = distance.argmax()
        distance = torch.minimum(distance, (points - points[chosen[step]]).square().sum(-1))
    return chosen


def select_anchors(keypoints: Tensor, scores: Tensor | None, count: int, rule: str) -> Tensor:
    """The anchor indices of one image (sorted ascending), ``min(count, N)`` of them.

    ``rule="score"``: the ``count`` highest ``scores`` (None: the first ``count`` keypoints,
    the strongest-first order of :func:`dg_plugin.extract`); ``"spread"``:
    :func:`farthest_point_sample` of the keypoints.
    """
    n = keypoints.shape[0]
    count = min(count, n)
    if count <= 0:
        return torch.empty(0, dtype=torch.long, device=keypoints.device)
    if rule == "spread":
        anchors = farthest_point_sample(keypoints, count)
    elif scores is None:
        anchors = torch.arange(count, device=keypoints.device)
    else:
        anchors = torch.topk(scores, count, sorted=False).indices
    return anchors.sort().values


def union_cross_edges(x0: Tensor, x1: Tensor, k: int,
                      similarities: list[Tensor] | None = None,
                      argmaxes: list[tuple[Tensor, Tensor]] | None = None) -> tuple[Tensor, Tensor]:
    """The undirected cross graph ``U`` of one pair: ``(i, j)`` where ``j`` is among the ``k``
    most similar (cosine) of ``x1`` to ``x0[i]`` or ``i`` among the ``k`` most similar of
    ``x0`` to ``x1[j]``. Returns ``index0 (E,)``, ``index1 (E,)`` sorted by ``(i, j)``.
    ``similarities`` / ``argmaxes``: lists that receive the ``(N, M)`` similarity and its row /
    column argmaxes (:func:`dg_plugin.graph.cross_topk_edges`), for a caller that needs them
    too (the mutual nearest neighbours of the fundamental matrix)."""
    n, m = x0.shape[0], x1.shape[0]
    ptr0 = torch.tensor([0, n], device=x0.device)
    ptr1 = torch.tensor([0, m], device=x0.device)
    with torch.no_grad():
        edges_0to1, edges_1to0 = cross_topk_edges(x0, x1, ptr0, ptr1, k,
                                                  similarities=similarities, argmaxes=argmaxes)
    index0 = torch.cat([edges_1to0[1], edges_0to1[0]])
    index1 = torch.cat([edges_1to0[0], edges_0to1[1]])
    key = torch.unique(index0 * m + index1)  # sorted
    return key // m, key % m


def restrict_edges(index0: Tensor, index1: Tensor, keep0: Tensor, keep1: Tensor
                   ) -> tuple[Tensor, Tensor, Tensor]:
    """The edges ``(index0, index1)`` whose two ends are kept (``keep0 (N,)``, ``keep1 (M,)``
    bool), renumbered to the kept points (``index0`` stays sorted when it was), and the bool
    ``(E,)`` of the edges that stay (to select their features)."""
    valid = keep0[index0] & keep1[index1]
    new0 = torch.cumsum(keep0, 0) - 1
    new1 = torch.cumsum(keep1, 0) - 1
    return new0[index0[valid]], new1[index1[valid]], valid


def cross_graph_period(cross_graph: str) -> int | None:
    """How often the cross graph is rebuilt from the current embeddings: every ``R`` layers
    (``"per_layer"``: 1, ``"every:R"``: ``R``), or None (``"once"``: from the input
    descriptors, before the first layer).

    Raises:
        ValueError: another value (the message lists the valid ones).
    """
    if cross_graph == "per_layer":
        return 1
    if cross_graph == "once":
        return None
    if isinstance(cross_graph, str) and cross_graph.startswith("every:"):
        period = cross_graph[len("every:"):]
        if period.isdigit() and int(period) >= 1:
            return int(period)
    raise ValueError(f"cross_graph must be one of 'per_layer', 'once' or 'every:R' with a whole "
                     f"R >= 1 (e.g. 'every:3'), got {cross_graph!r}")


# Sparse attention ---------------------------------------------------------------------------------

def _rows(linear: nn.Linear, x: Tensor, heads: int) -> Tensor:
    """``linear(x)`` as ``(N, heads, C)``: node-major, so that gathers of nodes are row
    selections (``index_select``, whose backward is one ``index_add``)."""
    return linear(x).unflatten(-1, (heads, -1))


def anchor_neighbours(neighbours: Tensor, anchors: Tensor, num_nodes: int) -> Tensor:
    """``(N, k)`` bool: which entries of the neighbour table are anchors (counted once, in the
    anchor block of :func:`sparse_self_block`)."""
    is_anchor = torch.zeros(num_nodes, dtype=torch.bool, device=neighbours.device)
    is_anchor[anchors] = True
    return is_anchor[neighbours]


def self_csr(neighbours: Tensor, anchors: Tensor, duplicates: Tensor) -> tuple[Tensor, Tensor]:
    """The neighbour part of :func:`sparse_self_block`'s graph as CSR ``(rowptr (N + 1,), cols
    (E,))``: each keypoint's neighbours that are not anchors (the anchors are one dense block,
    merged with this one by their log-sum-exp); the anchors' own rows are empty (their
    attention is dense)."""
    keep = ~duplicates
    keep[anchors] = False
    return rowptr_from_counts(keep.sum(1)), neighbours[keep]


def sparse_self_block(block: SelfBlock, x: Tensor, rotation: tuple[Tensor, Tensor],
                      neighbours: Tensor, anchors: Tensor,
                      duplicates: Tensor | None = None,
                      csr: tuple[Tensor, Tensor] | None = None) -> Tensor:
    """``block(x, rotation)`` with keypoint ``i`` attending to ``neighbours[i]`` (``(N, k)``)
    and the ``anchors`` (``(A,)``), and each anchor to every keypoint (module docstring).
    ``duplicates``: :func:`anchor_neighbours` of the graph (computed here when None); ``csr``:
    :func:`self_csr` of the graph, for the C kernel (:mod:`dg_plugin.native.sparse`), which
    then runs where it can (inference on a CPU) in place of the gathers below."""
    n, k = neighbours.shape
    heads = block.num_heads
    cos, sin = rotation
    rotation = (cos[:, None], sin[:, None])
    query = rotate(_rows(block.query, x, heads), rotation)  # (N, H, C)
    key = rotate(_rows(block.key, x, heads), rotation)
    value = _rows(block.value, x, heads)
    scale = query.shape[-1] ** -0.5
    if csr is not None:
        result = csr_attention(query, key, value, *csr, scale, return_lse=True)
        if result is not None:
            context, lse = result  # over the neighbours that are not anchors
            if anchors.numel():
                # every keypoint to the anchors: one dense block (fused attention, where the
                # kernel would gather the same A rows for every keypoint), merged with the
                # neighbours' softmax through both log-sum-exps. The anchors' log-sum-exp is
                # max - log(largest probability) (>= 1 / A, so exact in float32): cheaper than
                # a logsumexp, whose exponentials underflow into slow subnormal floats
                query_h, key_h, value_h = (t.transpose(0, 1) for t in (query, key, value))
                key_a, value_a = key_h[:, anchors], value_h[:, anchors]  # (H, A, C)
                logits_a = (query_h * scale) @ key_a.transpose(-1, -2)  # (H, N, A)
                lse_a = (logits_a.amax(-1)
                         - torch.log(torch.softmax(logits_a, -1).amax(-1)))  # (H, N)
                context_a = attention(query_h, key_a, value_a)  # (H, N, C)
                context = merge_softmax(context, lse, context_a.transpose(0, 1),
                                        lse_a.transpose(0, 1))
                dense = attention(query_h[:, anchors], key_h, value_h)  # (H, A, C)
                context[anchors] = dense.transpose(0, 1)
            message = block.merge(context.flatten(-2))
            return x + block.ffn(torch.cat([x, message], -1))
    flat = neighbours.reshape(-1)
    key_n = key.index_select(0, flat).view(n, k, heads, -1)
    value_n = value.index_select(0, flat).view(n, k, heads, -1)
    logits_n = torch.einsum("nhc,nkhc->nhk", query * scale, key_n)  # (N, H, k)
    if anchors.numel():
        if duplicates is None:
            duplicates = anchor_neighbours(neighbours, anchors, n)
        # an anchor among the neighbours is counted once, in the anchor block
        logits_n = logits_n.masked_fill(duplicates[:, None, :], -math.inf)
        query_h = query.transpose(0, 1)  # (H, N, C)
        key_h, value_h = key.transpose(0, 1), value.transpose(0, 1)
        key_a, value_a = key_h[:, anchors], value_h[:, anchors]  # (H, A, C)
        logits_a = (query_h * scale) @ key_a.transpose(-1, -2)  # (H, N, A)
        weights = torch.softmax(torch.cat([logits_n, logits_a.transpose(0, 1)], -1), -1)
        context = (torch.einsum("nhk,nkhc->nhc", weights[..., :k], value_n)
                   + (weights[..., k:].transpose(0, 1) @ value_a).transpose(0, 1))
        dense = attention(query_h[:, anchors], key_h, value_h)  # (H, A, C)
        context = context.index_copy(0, anchors, dense.transpose(0, 1))
    else:
        context = torch.einsum("nhk,nkhc->nhc", torch.softmax(logits_n, -1), value_n)
    message = block.merge(context.flatten(-2))
    return x + block.ffn(torch.cat([x, message], -1))


def native_cross_block(block: CrossBlock, x0: Tensor, x1: Tensor, index0: Tensor,
                       index1: Tensor, features: tuple[Tensor, Tensor] | None = None,
                       logit_weight: Tensor | None = None, value_weight: Tensor | None = None
                       ) -> tuple[Tensor, Tensor] | None:
    """:func:`sparse_cross_block` by the C kernel (:mod:`dg_plugin.native.sparse`), from the
    edge features ``features = (to0, to1)`` (``(E, F)`` each) and the bias-free projections'
    weights; None where the kernel cannot run (the caller then runs the reference).
    ``index0`` must be sorted (as :func:`union_cross_edges` returns it)."""
    n, m = x0.shape[0], x1.shape[0]
    heads = block.num_heads
    qk0, qk1 = _rows(block.query_key, x0, heads), _rows(block.query_key, x1, heads)
    value0, value1 = _rows(block.value, x0, heads), _rows(block.value, x1, heads)
    scale = qk0.shape[-1] ** -0.5
    to0, to1 = features if features is not None else (None, None)
    context0 = csr_attention(qk0, qk1, value1, csr_rowptr(index0, n), index1, scale, to0,
                             logit_weight, value_weight)
    if context0 is None:
        return None
    order = torch.argsort(index1, stable=True)
    context1 = csr_attention(qk1, qk0, value0, csr_rowptr(index1[order], m), index0[order],
                             scale, None if to1 is None else to1[order].contiguous(),
                             logit_weight, value_weight)
    if context1 is None:
        return None
    message0 = block.merge(context0.flatten(-2))
    message1 = block.merge(context1.flatten(-2))
    return (x0 + block.ffn(torch.cat([x0, message0], -1)),
            x1 + block.ffn(torch.cat([x1, message1], -1)))


def sparse_cross_block(block: CrossBlock, x0: Tensor, x1: Tensor, index0: Tensor, index1: Tensor,
                       bias_to0: Tensor | None = None, bias_to1: Tensor | None = None,
                       value_to0: Tensor | None = None, value_to1: Tensor | None = None
                       ) -> tuple[Tensor, Tensor]:
    """``block(x0, x1)`` with attention restricted to the edges ``(index0[e], index1[e])``,
    used in both directions. ``bias_to0/1 (E, H)`` are added to the logits of the edges into
    image 0 / 1, ``value_to0/1 (E, H, C)`` to the values they carry (None: nothing)."""
    n, m = x0.shape[0], x1.shape[0]
    heads = block.num_heads
    qk0, qk1 = _rows(block.query_key, x0, heads), _rows(block.query_key, x1, heads)
    value0, value1 = _rows(block.value, x0, heads), _rows(block.value, x1, heads)
    channels = qk0.shape[-1]
    logits = ((qk0.index_select(0, index0) * qk1.index_select(0, index1)).sum(-1)
              * channels ** -0.5)  # (E, H)

    def attend(targets: Tensor, sources: Tensor, values: Tensor, size: int,
               bias: Tensor | None, extra: Tensor | None) -> Tensor:
        alpha = grouped_softmax(logits if bias is None else logits + bias, targets,
                                num_nodes=size)  # (E, H)
        carried = values.index_select(0, sources)  # (E, H, C)
        if extra is not None:
            carried = carried + extra
        context = carried.new_zeros(size, heads, channels).index_add_(
            0, targets, alpha.unsqueeze(-1) * carried)
        return block.merge(context.flatten(-2))

    message0 = attend(index0, index1, value1, n, bias_to0, value_to0)
    message1 = attend(index1, index0, value0, m, bias_to1, value_to1)
    return (x0 + block.ffn(torch.cat([x0, message0], -1)),
            x1 + block.ffn(torch.cat([x1, message1], -1)))


class DynamicGlueLG(LightGlue):
    """LightGlue's layers on DynamicGlue's sparse graphs (see the module docstring).

    Inputs: those of :class:`LightGlue` (``image_size0/1`` needed), plus ``t0/1`` when
    ``edge_features`` and ``use_time``, optionally ``K0/1`` (the epipolar features then use
    calibrated coordinates) and ``scores0/1`` (anchor choice). Outputs: those of
    :class:`LightGlue`.

    Args:
        weights: ``"disk"``, ``"aliked"`` or ``"xfeat"``: start from the authors' LightGlue
            (the default, ``"disk"``); a key of :data:`SHIPPED` (``"dynamicglue-lg-disk"``,
            ``"dynamicglue-xfeat"``):
            the shipped fine-tuned weights, checked against the sha256 of their
            ``config.json``; None: random initialisation.
        self_graph: ``"knn_anchors"`` (default) or ``"dense"``.
        k_self: nearest keypoints each keypoint attends to besides itself (default 20).
        num_anchors: shared anchors per image (default 128; 0: kNN only).
        anchors: ``"score"`` or ``"spread"`` (module docstring).
        k_cross: most similar keypoints of the other image per keypoint (default 10).
        cross_graph: when the cross graph is built: ``"per_layer"`` (default) from the current
            embeddings before every cross block (and again after pruning); ``"every:R"`` the
            same before blocks ``0, R, 2R, ...``; ``"once"`` from the input descriptors' cosine
            similarity before the first layer, the same ``N x M`` product that gives the
            fundamental matrix's mutual nearest neighbours. Between two builds, and after
            pruning, the graph keeps the edges between the remaining points (no new
            ``N x M``).
        depth: keep only the first ``depth`` layers of the architecture (and of the weights
            it starts from: their heads and confidence classifiers too; LightGlue's
            confidence thresholds follow the new depth); None keeps all ``n_layers``.
        new_input_projection: with the authors' ``weights``, take every weight but the input
            projection from them and learn a new one from ``input_dim`` (which may then differ
            from theirs) to their width: the transformer of one feature's matcher warm-starts
            a matcher for another feature (LighterGlue's 96-d layers on DISK's 128-d
            descriptors). False (default): ``input_dim`` must be the weights'.
        edge_features: add the five epipolar / time features to the cross attention.
        use_time: False zeroes the time-difference feature (and ``t0/1`` are not needed).
        epipolar_eps, fallback_distance, max_distance: as for
            :class:`~dg_plugin.models.dynamicglue.DynamicGlue`.
        moving_loss_weight: weight of keypoints labelled moving in the unmatchable NLL terms.
        Other arguments: as for :class:`LightGlue`.

    Raises:
        ValueError: an unknown ``self_graph``, ``anchors`` or ``cross_graph``, a negative
            count, or the errors of :class:`LightGlue`.
    """

    def __init__(self, *, weights: str | None = "disk", self_graph: str = "knn_anchors",
                 k_self: int = 20, num_anchors: int = 128, anchors: str = "score",
                 k_cross: int = 10, cross_graph: str = "per_layer",
                 edge_features: bool = True, use_time: bool = True,
                 epipolar_eps: float = 1e-8, fallback_distance: float = 1e2,
                 max_distance: float = 1e4, moving_loss_weight: float = 1.0,
                 depth: int | None = None, new_input_projection: bool = False,
                 **lightglue: Any) -> None:
        if self_graph not in SELF_GRAPHS:
            raise ValueError(f"self_graph must be one of {SELF_GRAPHS}, got {self_graph!r}")
        if anchors not in ANCHOR_RULES:
            raise ValueError(f"anchors must be one of {ANCHOR_RULES}, got {anchors!r}")
        for name, value in (("k_self", k_self), ("num_anchors", num_anchors)):
            if value < 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if k_cross < 1:
            raise ValueError(f"k_cross must be >= 1, got {k_cross}")
        self.cross_period = cross_graph_period(cross_graph)
        if not moving_loss_weight > 0:
            raise ValueError(f"moving_loss_weight must be > 0, got {moving_loss_weight}")
        shipped = weights if weights in SHIPPED else None
        # the authors' weights whose architecture is kept, and whether the input projection
        # is the model's own (then input_dim may differ from theirs)
        base_name, own_input = shipped_base(shipped) if shipped else (None, False)
        transferred = None
        if new_input_projection and shipped is None:
            if weights is None:
                raise ValueError("new_input_projection needs the authors' weights (weights="
                                 f"'disk', 'aliked' or 'xfeat'), got weights={weights!r}")
            if lightglue.get("input_dim") is None:
                raise ValueError("new_input_projection needs input_dim, the size of the new "
                                 "descriptors")
            base_name, own_input, transferred = weights, True, weights
        if base_name is not None:
            base = pretrained_config(base_name)
            for field in ARCHITECTURE_FIELDS[1:] if own_input else ARCHITECTURE_FIELDS:
                lightglue.setdefault(field, getattr(base, field))
            if transferred is not None:
                for key in ("filter_threshold", "depth_confidence", "width_confidence"):
                    if lightglue.get(key) is None:  # the authors' inference settings
                        lightglue[key] = getattr(base, key)
        super().__init__(weights=None if shipped or transferred else weights, **lightglue)
        if transferred is not None:
            from dg_plugin.models.lightglue import load_pretrained_state_dict

            # theirs for every tensor but the input projection, which stays as initialised
            state_dict = load_pretrained_state_dict(transferred)
            state_dict.update((key, value) for key, value in self.state_dict().items()
                              if key.startswith("input_projection."))
            self.load_state_dict(state_dict, strict=True)
        if depth is not None:
            if not 1 <= depth <= self.n_layers:
                raise ValueError(f"depth must be between 1 and n_layers={self.n_layers} (the "
                                 f"layers kept of the architecture), got {depth}")
            self._keep_first_layers(depth)
        self.depth = depth
        self.weights = weights
        self.self_graph = self_graph
        self.k_self = k_self
        self.num_anchors = num_anchors
        self.anchors = anchors
        self.k_cross = k_cross
        self.cross_graph = cross_graph
        self.edge_features = edge_features
        self.use_time = use_time
        self.epipolar_eps = epipolar_eps
        self.fallback_distance = fallback_distance
        self.max_distance = max_distance
        self.moving_loss_weight = float(moving_loss_weight)
        if edge_features:
            self.edge_logits = nn.ModuleList(nn.Linear(EDGE_DIM, self.num_heads, bias=False)
                                             for _ in range(self.n_layers))
            self.edge_values = nn.ModuleList(nn.Linear(EDGE_DIM, self.descriptor_dim, bias=False)
                                             for _ in range(self.n_layers))
            for linear in (*self.edge_logits, *self.edge_values):
                nn.init.zeros_(linear.weight)
        if shipped is not None:
            from dg_plugin.api import check_state_dict
            from dg_plugin.weights import load_folder_weights

            config, state_dict = load_folder_weights(shipped_folder(shipped))
            check_state_dict(self, state_dict, shipped, config.get("matcher_conf") or {})
            self.load_state_dict(state_dict, strict=True)

    def _keep_first_layers(self, depth: int) -> None:
        """Drop the layers, heads and confidence classifiers after the first ``depth``."""
        self.layers = self.layers[:depth]
        self.heads = self.heads[:depth]
        self.confidence = self.confidence[:depth - 1]
        self.n_layers = depth
        self.confidence_thresholds = [confidence_threshold(i, depth) for i in range(depth)]

    @staticmethod
    def architecture_conf(conf: dict[str, Any]) -> dict[str, Any]:
        """:meth:`LightGlue.architecture_conf` with ``weights=None``: a model whose weights come
        from a checkpoint is built without reading the authors' file."""
        weights = conf.get("weights", "disk")
        new_input = bool(conf.get("new_input_projection"))
        if weights in SHIPPED:  # a shipped model keeps its base's architecture
            weights, own_input = shipped_base(weights)
            new_input = new_input or own_input
        if new_input and weights is not None:
            # the weights' architecture but the data's input_dim
            input_dim = conf.get("input_dim")
            if input_dim is None:
                raise ValueError("new_input_projection needs input_dim, the size of the new "
                                 "descriptors")
            settings = LightGlue.architecture_conf({**conf, "weights": weights,
                                                    "input_dim": None})
            return {**settings, "input_dim": input_dim, "weights": None,
                    "new_input_projection": False}
        settings = LightGlue.architecture_conf({**conf, "weights": weights})
        return {**settings, "weights": None}

    # Geometry ---------------------------------------------------------------------------------

    @torch.no_grad()
    def _pair_geometry(self, data: dict[str, Any], b: int, pair0: slice, pair1: slice,
                       nearest: tuple[Tensor, Tensor, Tensor] | None = None
                       ) -> dict[str, Any] | None:
        """The pair's normalised points, weighted 8-point ``F`` (or None), weight sum and time
        difference, for the edge features; None without edge features. ``nearest``: the
        descriptors' similarity and its row / column argmaxes where already computed (the
        ``"once"`` cross graph), else they are computed here."""
        if not self.edge_features:
            return None
        keypoints0, keypoints1 = data["keypoints0"][pair0], data["keypoints1"][pair1]
        if data.get("K0") is not None and not isinstance(data["K0"], list):
            points0 = normalize_keypoints(keypoints0, K=data["K0"][b])
            points1 = normalize_keypoints(keypoints1, K=data["K1"][b])
        else:
            points0 = normalize_keypoints(keypoints0, data["image_size0"][b])
            points1 = normalize_keypoints(keypoints1, data["image_size1"][b])
        fundamental, weight_sum = None, 0.0
        if keypoints0.shape[0] and keypoints1.shape[0]:
            if nearest is None:
                nearest = (descriptor_similarity(data["descriptors0"][pair0],
                                                 data["descriptors1"][pair1]),)
            index0, index1, weights = mutual_nearest_matches(*nearest)
            fundamental = weighted_fundamental(points0[index0], points1[index1], weights)
            weight_sum = weights.sum() if fundamental is not None else 0.0
        dt = 0.0
        if self.use_time:
            t0 = torch.as_tensor(data["t0"], dtype=torch.float64).reshape(-1)[b]
            t1 = torch.as_tensor(data["t1"], dtype=torch.float64).reshape(-1)[b]
            dt = float(t1 - t0)
        return {"points0": points0, "points1": points1, "fundamental": fundamental,
                "weight_sum": weight_sum, "dt": dt}

    def _edge_features(self, geometry: dict[str, Any] | None, kept0: Tensor, kept1: Tensor,
                       index0: Tensor, index1: Tensor) -> tuple[Tensor, Tensor] | None:
        """The scaled features ``(to0, to1)`` (``(E, 5)`` each) of the edges ``(index0,
        index1)`` among the kept keypoints ``kept0/1`` (original indices), into image 0 and
        into image 1; None without edge features."""
        if geometry is None:
            return None
        with torch.no_grad():
            edges = torch.stack([kept0[index0], kept1[index1]])
            # features of the edges into image 1 (source in 0) and into image 0 (source in 1)
            to1, to0 = cross_edge_features(
                geometry["points0"], geometry["points1"], edges, edges.flip(0),
                geometry["fundamental"], geometry["weight_sum"], geometry["dt"],
                eps=self.epipolar_eps, fallback_distance=self.fallback_distance,
                max_distance=self.max_distance)
            return scale_edge_features(to0), scale_edge_features(to1)

    def _edge_terms(self, layer: int, features: tuple[Tensor, Tensor] | None
                    ) -> list[Tensor | None]:
        """``bias_to0, bias_to1, value_to0, value_to1`` of :func:`sparse_cross_block` from
        :meth:`_edge_features`."""
        if features is None:
            return [None] * 4
        to0, to1 = features
        heads, channels = self.num_heads, self.descriptor_dim // self.num_heads
        logits, values = self.edge_logits[layer], self.edge_values[layer]
        return [logits(to0), logits(to1), values(to0).view(-1, heads, channels),
                values(to1).view(-1, heads, channels)]

    # Model --------------------------------------------------------------------------------------

    def _self_graph(self, keypoints: Tensor, scores: Tensor | None
                    ) -> tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor] | None] | None:
        """``(neighbours (N, k), anchors (A,), duplicates (N, k), csr)`` of one image (built
        once per set of points, used by every layer; ``csr``: :func:`self_csr` where the C
        kernel runs, else None), None for dense self attention."""
        if self.self_graph == "dense":
            return None
        neighbours = knn_table(keypoints, self.k_self)
        anchors = select_anchors(keypoints, scores, self.num_anchors, self.anchors)
        duplicates = anchor_neighbours(neighbours, anchors, keypoints.shape[0])
        csr = None
        if self._native():
            csr = self_csr(neighbours, anchors, duplicates)
        return neighbours, anchors, duplicates, csr

    def _native(self) -> bool:
        """Whether the C kernels may run the attention: inference (no autograd) on a CPU in
        float32, with the kernel built (:mod:`dg_plugin.native.sparse`; elsewhere, or with
        ``DG_NATIVE=0``, the PyTorch reference runs and no CSR graph is built)."""
        weight = self.layers[0].cross_block.value.weight
        return (not self.training and not torch.is_grad_enabled()
                and weight.device.type == "cpu" and weight.dtype == torch.float32
                and native.library("sparse") is not None)

    def _self(self, block: SelfBlock, x: Tensor, rotation: tuple[Tensor, Tensor],
              graph: tuple[Tensor, Tensor, Tensor, tuple[Tensor, Tensor] | None] | None
              ) -> Tensor:
        if graph is None:
            return block(x, rotation)
        return sparse_self_block(block, x, rotation, *graph)

    def _match_batch_pair(self, data: dict[str, Any], b: int, pair0: slice, pair1: slice
                           ) -> dict[str, Any]:
        keypoints0, keypoints1 = data["keypoints0"][pair0], data["keypoints1"][pair1]
        n, m = keypoints0.shape[0], keypoints1.shape[0]
        x0 = self.input_projection(data["descriptors0"][pair0])
        x1 = self.input_projection(data["descriptors1"][pair1])
        if n == 0 or m == 0:  # nothing to attend to: no layer runs
            return self._without_layers(x0, x1)
        scores0 = data["scores0"][pair0] if data.get("scores0") is not None else None
        scores1 = data["scores1"][pair1] if data.get("scores1") is not None else None
        state = {"keypoints": (keypoints0, keypoints1), "scores": (scores0, scores1),
                 "index": (torch.arange(n, device=x0.device), torch.arange(m, device=x0.device)),
                 "edges": None, "features": None, "native": self._native()}
        nearest = None
        if self.cross_period is None:  # "once": the input descriptors' graph
            similarities: list[Tensor] = []
            argmaxes: list[tuple[Tensor, Tensor]] = []
            state["edges"] = union_cross_edges(data["descriptors0"][pair0],
                                               data["descriptors1"][pair1], self.k_cross,
                                               similarities, argmaxes)
            nearest = (similarities[0], *argmaxes[0])
        state["geometry"] = self._pair_geometry(data, b, pair0, pair1, nearest)
        del nearest  # the N x M is not needed any more
        if state["edges"] is not None:
            state["features"] = self._edge_features(state["geometry"], *state["index"],
                                                    *state["edges"])
        state["graphs"] = [self._self_graph(keypoints0, scores0),
                           self._self_graph(keypoints1, scores1)]
        rotation0 = self.positional_encoding(normalize_keypoints_lightglue(
            keypoints0, data["image_size0"][b]))
        rotation1 = self.positional_encoding(normalize_keypoints_lightglue(
            keypoints1, data["image_size1"][b]))
        return self._run_layers(x0, x1, rotation0, rotation1, state)

    # The hooks of LightGlue's layer loop ----------------------------------------------------------

    def _self_step(self, layer: int, x: Tensor, rotation: tuple[Tensor, Tensor], side: int,
                   state: dict[str, Any]) -> Tensor:
        return self._self(self.layers[layer].self_block, x, rotation, state["graphs"][side])

    def _cross_step(self, layer: int, x0: Tensor, x1: Tensor, state: dict[str, Any]
                    ) -> tuple[Tensor, Tensor]:
        if self.cross_period is not None and layer % self.cross_period == 0:
            state["edges"] = union_cross_edges(x0.detach(), x1.detach(), self.k_cross)
            state["features"] = self._edge_features(state["geometry"], *state["index"],
                                                    *state["edges"])
        (edge0, edge1), features = state["edges"], state["features"]
        block = self.layers[layer].cross_block
        crossed = None
        if state["native"]:
            crossed = native_cross_block(
                block, x0, x1, edge0, edge1, features,
                *((self.edge_logits[layer].weight, self.edge_values[layer].weight)
                  if features is not None else (None, None)))
        if crossed is None:
            crossed = sparse_cross_block(block, x0, x1, edge0, edge1,
                                         *self._edge_terms(layer, features))
        return crossed

    def _after_pruning(self, layer: int, keep0: Tensor, keep1: Tensor, index0: Tensor,
                       index1: Tensor, state: dict[str, Any]) -> None:
        state["index"] = (index0, index1)
        if self.cross_period is None or (layer + 1) % self.cross_period:
            # the next block keeps the graph: its edges among the remaining points
            edge0, edge1, valid = restrict_edges(*state["edges"], keep0, keep1)
            state["edges"] = (edge0, edge1)
            if state["features"] is not None:
                state["features"] = (state["features"][0][valid], state["features"][1][valid])
        (keypoints0, keypoints1), (scores0, scores1) = state["keypoints"], state["scores"]
        state["graphs"] = [
            self._self_graph(keypoints0[index0], None if scores0 is None else scores0[index0]),
            self._self_graph(keypoints1[index1], None if scores1 is None else scores1[index1])]

    def match(self, data: dict[str, Any]) -> dict[str, Any]:
        """Match a batch (see :mod:`dg_plugin.batching`); the outputs of :class:`LightGlue`."""
        check_pair_inputs(data, descriptor_dim=self.input_dim,
                          need_time=self.edge_features and self.use_time)
        return super().match(data)

    def loss(self, pred: dict[str, Any], data: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        """:meth:`LightGlue.loss` with ``moving_loss_weight`` in every layer's NLL."""
        if self.moving_loss_weight == 1.0 or "layer_log_assignments" not in pred:
            return super().loss(pred, data)
        data = ensure_batched(data)
        totals, logs = [], []
        for log_assignment in pred["layer_log_assignments"]:
            total, terms = batch_nll_loss(log_assignment, data, self.moving_loss_weight)
            totals.append(total)
            logs.append(terms)
        nll = torch.stack(totals).mean()
        terms = {key: torch.stack([t[key] for t in logs]).mean() for key in logs[0]}
        terms["loss/last_layer"] = logs[-1]["loss/total"]
        if self.n_layers < 2 or self.confidence_loss_weight == 0:
            terms["loss/total"] = nll.detach()
            return nll, terms
        confidence = token_confidence_loss(*self.confidence_targets(pred))
        total = nll + self.confidence_loss_weight * confidence
        terms.update({"loss/nll": nll.detach(), "loss/confidence": confidence.detach(),
                      "loss/total": total.detach()})
        return total, terms
