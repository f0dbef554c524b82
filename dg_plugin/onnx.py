"""The whole of DynamicGlue as one ONNX graph with dynamic keypoint counts; an onnxruntime matcher.

::

    python -m dg_plugin.export CKPT OUT_DIR --onnx      # writes OUT_DIR/dynamicglue.onnx
    matcher = dg_plugin.onnx.OnnxMatcher("OUT_DIR/dynamicglue.onnx")
    out = matcher({"image0": {...}, "image1": {...}})  # the layout of dg_plugin.load_matcher

:class:`DynamicGlueOnnx` wraps a :class:`~dg_plugin.models.dynamicglue.DynamicGlue` (its own
modules and weights) and computes the same function for one pair, written with operators ONNX
has:

- graph formation: the self kNN by ``topk`` on the squared pixel distances (the exact
  ``(x0 - x1)^2 + (y0 - y1)^2`` of :func:`pixel_distance`, so near ties break the same way) and
  the cross top-k on the cosine similarity of the descriptors, both as dense ``(N, k)``
  neighbour tables, since every keypoint receives exactly ``k`` edges;
- the lightweight mutual-nearest-neighbour matching as a weight per keypoint (0 unless mutual)
  instead of indexing, the weighted 8-point of
  :func:`dg_plugin.geometry.weighted_fundamental_exportable` (no SVD / ``eigh``, which ONNX
  lacks) and :func:`~dg_plugin.geometry.symmetric_epipolar_distance_exportable`, in float64;
- the attention layers in the dense-table form of :mod:`dg_plugin.models.sparse_attention`
  (PyG's scatter-based message passing does not export well), PairNorm and the assignment head
  with the mutual-maximum filter, without scatter.

Graph inputs: ``keypoints0 (N, 2)`` pixels (x, y), ``descriptors0 (N, D)``, ``K0 (3, 3)``, the
same for image 1 (``M``), and ``time_difference`` ``t1 - t0`` in seconds (float32 scalar).
Without intrinsics pass :func:`dg_plugin.geometry.intrinsics_from_image_size`, which gives the
model's image-size normalisation. Outputs: ``matches0 (N,)``, ``matching_scores0 (N,)``,
``matches1 (M,)``, ``matching_scores1 (M,)`` (-1 / 0 unmatched) and ``log_assignment
(N+1, M+1)``.

Limits of the exported graph: one pair per call, and at least ``k_self + 1`` and ``k_cross``
keypoints per image (``topk`` takes a fixed ``k``; PyTorch caps it for smaller images);
:class:`OnnxMatcher` checks both.
"""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dg_plugin.geometry import (intrinsics_from_image_size, normalize_keypoints_exportable,
                                symmetric_epipolar_distance_exportable,
                                weighted_fundamental_exportable)
from dg_plugin.graph import squared_pixel_distance, topk_indices
from dg_plugin.io import write_atomic

def _topk_indices(values: Tensor, k: int, dim: int = 1, largest: bool = True) -> Tensor:
    """:func:`dg_plugin.graph.topk_indices` (exact ties to the lower index) as ``(rows, k)``
    tables (``dim=0``: transposed); while exporting, plain ``topk``, whose ONNX ``TopK`` breaks
    ties the same way by its specification."""
    if torch.onnx.is_in_onnx_export():
        indices = values.topk(k, dim=dim, largest=largest).indices
    else:
        indices = topk_indices(values, k, dim=dim, largest=largest)
    return indices.T if dim == 0 else indices


INPUT_NAMES = ["keypoints0", "descriptors0", "K0", "keypoints1", "descriptors1", "K1",
               "time_difference"]
OUTPUT_NAMES = ["matches0", "matching_scores0", "matches1", "matching_scores1",
                "log_assignment"]
ONNX_FILE = "dynamicglue.onnx"
OPSET = 17


def pixel_distance(points0: Tensor, points1: Tensor) -> Tensor:
    """``(N, M)`` squared pixel distances of :func:`dg_plugin.graph.squared_pixel_distance`, the
    self kNN's distance: broadcast ``Sub``, ``Mul`` and ``Add`` in ONNX, each rounding once as in
    PyTorch and the native kernel, so the three give the same bits and order ties alike."""
    return squared_pixel_distance(points0, points1)


def dense_transformer_conv(conv: nn.Module, x: Tensor, sources: Tensor,
                           edges: Tensor | None = None) -> Tensor:
    """PyG ``TransformerConv`` (``concat=True``, no beta, root weight, eval) on a regular graph.

    The identity of :mod:`dg_plugin.models.sparse_attention` (the query pulled back through the
    key and edge projections, the value projection applied after the weighted sum), written
    without chunking or ``out=`` buffers so that it traces for any node count.

    Args:
        conv: the ``TransformerConv`` whose weights are used.
        x: ``(V, D)`` node features.
        sources: ``(V, k)`` source node of each incoming edge of each target node.
        edges: ``(V, k, edge_dim)`` edge features in the same order, or None.

    Returns:
        ``(V, heads * C)``.
    """
    heads, channels = conv.heads, conv.out_channels
    num_nodes, dim = x.shape
    query = (conv.lin_query(x) * (1.0 / math.sqrt(channels))).reshape(num_nodes, heads, channels)
    key_weight = conv.lin_key.weight.reshape(heads, channels, dim)
    value_weight = conv.lin_value.weight.reshape(heads, channels, dim)
    # (heads, V, C) @ (heads, C, D) -> (V, heads, D)
    query_key = torch.matmul(query.transpose(0, 1), key_weight).transpose(0, 1)
    neighbours = x[sources]  # (V, k, D)
    logits = torch.matmul(query_key, neighbours.transpose(1, 2))  # (V, heads, k)
    if edges is not None:
        edge_weight = conv.lin_edge.weight.reshape(heads, channels, -1)
        query_edge = torch.matmul(query.transpose(0, 1), edge_weight).transpose(0, 1)
        logits = logits + torch.matmul(query_edge, edges.transpose(1, 2))
    alpha = torch.softmax(logits, dim=-1)
    aggregated = torch.matmul(alpha, neighbours)  # (V, heads, D)
    out = torch.matmul(aggregated.transpose(0, 1), value_weight.transpose(1, 2)).transpose(0, 1)
    if conv.lin_value.bias is not None:
        out = out + conv.lin_value.bias.reshape(heads, channels)
    if edges is not None:
        edge_aggregated = torch.matmul(alpha, edges)  # (V, heads, edge_dim)
        out = out + torch.matmul(edge_aggregated.transpose(0, 1),
                                 edge_weight.transpose(1, 2)).transpose(0, 1)
    return out.reshape(num_nodes, heads * channels) + conv.lin_skip(x)


class DynamicGlueOnnx(nn.Module):
    """One pair through a DynamicGlue's weights, with ONNX-exportable operators only.

    See the module docstring for the inputs and outputs. ``model`` is held, not copied: its
    state dict is this module's ``model.`` state dict.
    """

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def _cross_graph(self, features0: Tensor, features1: Tensor, points0: Tensor,
                     points1: Tensor, time_difference: Tensor
                     ) -> tuple[Tensor, Tensor, Tensor | None, Tensor | None]:
        """Cross neighbour tables (node indices) of image-0 and image-1 targets and their
        scaled ``(., k, 5)`` edge features (None without edge features)."""
        from dg_plugin.models.dynamicglue import scale_edge_features

        model = self.model
        num0 = features0.shape[0]
        similarity = F.normalize(features0, dim=-1) @ F.normalize(features1, dim=-1).T
        sources_of0 = _topk_indices(similarity, model.k_cross)  # (N, k) into image 1
        sources_of1 = _topk_indices(similarity, model.k_cross, dim=0)  # (M, k) into image 0
        if not model.edge_features:
            return sources_of0 + num0, sources_of1, None, None
        # Lightweight matching: mutual row / column maxima, weighted by the clamped similarity.
        best_value, best1 = similarity.max(dim=1)
        best0 = similarity.argmax(dim=0)
        mutual = best0[best1] == torch.arange(num0)
        weights = torch.where(mutual, best_value.clamp(0.0, 1.0), torch.zeros_like(best_value))
        fundamental, valid = weighted_fundamental_exportable(points0, points1[best1], weights)
        weight_sum = torch.where(valid, weights.sum(), torch.zeros_like(weights[0]))
        # The reference rounds F to the points' dtype before the distances.
        fundamental = fundamental.to(points0.dtype)
        k = model.k_cross
        pairs0 = torch.cat([torch.arange(num0)[:, None].expand(-1, k).reshape(-1),
                            sources_of1.reshape(-1)])
        pairs1 = torch.cat([sources_of0.reshape(-1),
                            torch.arange(features1.shape[0])[:, None].expand(-1, k).reshape(-1)])
        distance = symmetric_epipolar_distance_exportable(points0[pairs0], points1[pairs1],
                                                          fundamental, model.max_distance)
        distance = torch.where(valid, distance, torch.full_like(distance,
                                                                model.fallback_distance))
        log_distance = torch.log(distance + model.epipolar_eps)
        num_edges = log_distance.shape[0]
        dt = time_difference.to(points0.dtype)
        time = torch.cat([dt.expand(num0 * k), (-dt).expand(num_edges - num0 * k)])
        features = torch.stack([log_distance, log_distance.mean().expand(num_edges),
                                log_distance.min().expand(num_edges),
                                weight_sum.to(points0.dtype).expand(num_edges), time], dim=1)
        features = scale_edge_features(features).to(features0.dtype)
        edges0, edges1 = features[:num0 * k], features[num0 * k:]
        return (sources_of0 + num0, sources_of1, edges0.reshape(num0, k, -1),
                edges1.reshape(-1, k, edges1.shape[-1]))

    def _update(self, x: Tensor, message: Tensor) -> Tensor:
        norm = self.model.norm
        if norm is not None:
            # PyG's PairNorm of one graph (batch=None), scale_individually=False.
            message = message - message.mean(dim=0, keepdim=True)
            message = norm.scale * message / (norm.eps + message.square().sum(-1).mean()).sqrt()
        return x + message

    def forward(self, keypoints0: Tensor, descriptors0: Tensor, K0: Tensor, keypoints1: Tensor,
                descriptors1: Tensor, K1: Tensor, time_difference: Tensor
                ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        model = self.model
        num0 = keypoints0.shape[0]
        points0 = normalize_keypoints_exportable(keypoints0, K0)
        points1 = normalize_keypoints_exportable(keypoints1, K1)
        if not model.use_time:
            time_difference = torch.zeros_like(time_difference)

        inf = torch.full((), float("inf"), dtype=keypoints0.dtype)
        self_sources = []
        for offset, keypoints in ((0, keypoints0), (num0, keypoints1)):
            distance = pixel_distance(keypoints, keypoints)
            index = torch.arange(keypoints.shape[0])
            distance = torch.where(index[:, None] == index[None, :], inf, distance)
            self_sources.append(_topk_indices(distance, model.k_self, largest=False) + offset)
        self_table = torch.cat(self_sources)

        cross0, cross1, edges0, edges1 = self._cross_graph(descriptors0, descriptors1, points0,
                                                           points1, time_difference)
        x = torch.cat([model.input_projection(descriptors0),
                       model.input_projection(descriptors1)])
        for layer in range(model.n_layers):
            if model.iterative and layer > 0:
                cross0, cross1, edges0, edges1 = self._cross_graph(
                    x[:num0], x[num0:], points0, points1, time_difference)
            cross_table = torch.cat([cross0, cross1])
            edges = None if edges0 is None else torch.cat([edges0, edges1])
            x = self._update(x, dense_transformer_conv(model.self_layers[layer], x, self_table))
            x = self._update(x, dense_transformer_conv(model.cross_layers[layer], x, cross_table,
                                                       edges))
        return self._head(x[:num0], x[num0:])

    def _head(self, nodes0: Tensor, nodes1: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor,
                                                             Tensor]:
        """The assignment head and the mutual-maximum filter of ``mutual_matches``."""
        head, threshold = self.model.head, self.model.filter_threshold
        scores = head.projection(nodes0) @ head.projection(nodes1).T * head.scale
        # [:, 0] rather than squeeze(-1), which exports as a conditional on the shape.
        logits0 = head.matchability(nodes0)[:, 0]
        logits1 = head.matchability(nodes1)[:, 0]
        log_p = (F.logsigmoid(logits0)[:, None] + F.logsigmoid(logits1)[None, :]
                 + scores.log_softmax(dim=1) + scores.log_softmax(dim=0))
        best_value0, best1 = log_p.max(dim=1)
        best_value1, best0 = log_p.max(dim=0)
        index0, index1 = torch.arange(log_p.shape[0]), torch.arange(log_p.shape[1])
        probability0, probability1 = best_value0.exp(), best_value1.exp()
        keep0 = (best0[best1] == index0) & (probability0 > threshold)
        keep1 = (best1[best0] == index1) & (probability1 > threshold)
        matches0 = torch.where(keep0, best1, torch.full_like(best1, -1))
        matches1 = torch.where(keep1, best0, torch.full_like(best0, -1))
        scores0 = torch.where(keep0, probability0, torch.zeros_like(probability0))
        scores1 = torch.where(keep1, probability1, torch.zeros_like(probability1))
        unmatched0 = F.logsigmoid(-logits0)
        unmatched1 = F.logsigmoid(-logits1)
        log_assignment = torch.cat([torch.cat([log_p, unmatched0[:, None]], 1),
                                    torch.cat([unmatched1, unmatched1.new_zeros(1)])[None]], 0)
        return matches0, scores0, matches1, scores1, log_assignment


def example_inputs(model: nn.Module, num0: int = 64, num1: int = 48,
                   seed: int = 0) -> tuple[Tensor, ...]:
    """Random inputs in the graph's layout, for tracing (the counts become dynamic axes)."""
    generator = torch.Generator().manual_seed(seed)
    K = intrinsics_from_image_size(torch.tensor([640.0, 480.0])).float()
    return (torch.rand(num0, 2, generator=generator) * 400,
            torch.randn(num0, model.input_dim, generator=generator), K,
            torch.rand(num1, 2, generator=generator) * 400,
            torch.randn(num1, model.input_dim, generator=generator), K.clone(),
            torch.tensor(0.1))


def export_dynamicglue_onnx(model: nn.Module, path: str | Path, opset: int = OPSET) -> Path:
    """Trace ``model`` (a DynamicGlue) into ``path`` with dynamic keypoint counts ``N``, ``M``.

    Raises:
        ImportError: the ``onnx`` package is missing (``pip install -e .[onnx]``).
        TypeError: ``model`` is not a DynamicGlue.
    """
    from dg_plugin.models.dynamicglue import DynamicGlue

    try:
        import onnx  # noqa: F401  (torch.onnx.export needs it)
    except ImportError as error:
        raise ImportError("ONNX export needs the `onnx` package: pip install -e .[onnx]") \
            from error
    if not isinstance(model, DynamicGlue):
        raise TypeError(f"export_dynamicglue_onnx needs a DynamicGlue, got "
                        f"{type(model).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # A CPU copy: the caller's model keeps its device and mode.
    module = DynamicGlueOnnx(copy.deepcopy(model).cpu().eval()).eval()
    dynamic_axes = {"keypoints0": {0: "N"}, "descriptors0": {0: "N"},
                    "keypoints1": {0: "M"}, "descriptors1": {0: "M"},
                    "matches0": {0: "N"}, "matching_scores0": {0: "N"},
                    "matches1": {0: "M"}, "matching_scores1": {0: "M"},
                    "log_assignment": {0: "N+1", 1: "M+1"}}
    # Written next to the target and renamed, so a crash never leaves a half-written model.
    temporary = path.with_name(path.name + ".tmp")
    with torch.no_grad():
        torch.onnx.export(module, example_inputs(model), str(temporary),
                          input_names=INPUT_NAMES, output_names=OUTPUT_NAMES,
                          dynamic_axes=dynamic_axes, opset_version=opset, dynamo=False)
    temporary.replace(path)
    conf = {"k_self": model.k_self, "k_cross": model.k_cross, "input_dim": model.input_dim}
    write_atomic(path.with_suffix(".json"), json.dumps(conf, indent=2) + "\n")
    return path


class OnnxMatcher:
    """An exported ``dynamicglue.onnx`` run by onnxruntime behind the layout of
    :class:`dg_plugin.api.PairMatcher` (one pair per call).

    Args:
        path: the ``.onnx`` file (its ``.json`` neighbour, written by
            :func:`export_dynamicglue_onnx`, gives ``k_self`` / ``k_cross`` for the input check).
        providers: onnxruntime execution providers (default CPU).
        threads: intra-op threads of onnxruntime (None: its default).
    """

    def __init__(self, path: str | Path, providers: list[str] | None = None,
                 threads: int | None = None) -> None:
        import onnxruntime

        self.path = Path(path)
        options = onnxruntime.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
        self.session = onnxruntime.InferenceSession(
            str(self.path), options, providers=providers or ["CPUExecutionProvider"])
        meta_path = self.path.with_suffix(".json")
        meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        self.min_keypoints = max(meta.get("k_self", 0) + 1, meta.get("k_cross", 0))
        self.input_dim = meta.get("input_dim")

    def inputs(self, data: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """The graph's input arrays from ``{"image0": {...}, "image1": {...}}``."""
        feeds: dict[str, np.ndarray] = {}
        for side in "01":
            image = data.get(f"image{side}")
            if image is None:
                raise ValueError(f"image{side} is missing; the input is "
                                 f"{{'image0': {{...}}, 'image1': {{...}}}}")
            keypoints = torch.as_tensor(image["keypoints"]).float()
            descriptors = torch.as_tensor(image["descriptors"]).float()
            if keypoints.dim() != 2 or keypoints.shape[1] != 2:
                raise ValueError(f"image{side}['keypoints'] must have shape (N, 2), got "
                                 f"{tuple(keypoints.shape)} (the ONNX graph takes one pair)")
            if descriptors.shape[0] != keypoints.shape[0] or (
                    self.input_dim is not None and descriptors.shape[1] != self.input_dim):
                raise ValueError(f"image{side}['descriptors'] must have shape "
                                 f"({keypoints.shape[0]}, {self.input_dim}), got "
                                 f"{tuple(descriptors.shape)}")
            if keypoints.shape[0] < self.min_keypoints:
                raise ValueError(f"image{side} has {keypoints.shape[0]} keypoints; the ONNX "
                                 f"graph needs at least {self.min_keypoints} (k_self + 1 and "
                                 f"k_cross); use dg_plugin.load_matcher for smaller images")
            if image.get("K") is not None:
                K = torch.as_tensor(image["K"], dtype=torch.float32)
            elif image.get("image_size") is not None:
                K = intrinsics_from_image_size(torch.as_tensor(image["image_size"])).float()
            else:
                raise ValueError(f"image{side} needs 'K' or 'image_size' (W, H)")
            if image.get("timestamp") is None:
                raise ValueError(f"image{side}['timestamp'] (seconds) is missing")
            feeds[f"keypoints{side}"] = keypoints.numpy()
            feeds[f"descriptors{side}"] = descriptors.numpy()
            feeds[f"K{side}"] = K.numpy()
        # float64 difference first: epoch timestamps in float32 are only accurate to minutes.
        time_difference = (float(torch.as_tensor(data["image1"]["timestamp"], dtype=torch.float64))
                           - float(torch.as_tensor(data["image0"]["timestamp"],
                                                   dtype=torch.float64)))
        feeds["time_difference"] = np.array(time_difference, dtype=np.float32)
        return feeds

    def __call__(self, data: Mapping[str, Any]) -> dict[str, Tensor]:
        """``matches (S, 2)``, ``scores (S,)``, ``matches0/1``, ``matching_scores0/1`` and
        ``log_assignment`` as torch tensors."""
        outputs = self.session.run(OUTPUT_NAMES, self.inputs(data))
        out = {name: torch.from_numpy(value) for name, value in zip(OUTPUT_NAMES, outputs)}
        valid = out["matches0"] > -1
        out["matches"] = torch.stack([torch.nonzero(valid).squeeze(1), out["matches0"][valid]], 1)
        out["scores"] = out["matching_scores0"][valid]
        return out
