"""DynamicGlue-LG: untrained, it is the authors' LightGlue with its attention masked to the sparse
graphs (an independent dense, masked implementation below), and with complete graphs it is
LightGlue itself; the graphs against brute force; the edge projections; pruning; bad inputs."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from dg_plugin import registry
from dg_plugin.batching import collate_pairs
from dg_plugin.models.dynamicglue_lg import (DynamicGlueLG, farthest_point_sample, knn_table,
                                             select_anchors, union_cross_edges)
from dg_plugin.models.lightglue import LightGlue, normalize_keypoints_lightglue, rotate

FULL = {"depth_confidence": -1.0, "width_confidence": -1.0}
SIZE = torch.tensor([640.0, 480.0])


def make_pair(n: int, m: int, seed: int = 0) -> dict:
    """Keypoints in a 640 x 480 image; image 1 sees a shifted copy of the first ``min(n, m)``
    keypoints with perturbed descriptors, so that the attention has structure to find."""
    generator = torch.Generator().manual_seed(seed)
    keypoints0 = torch.rand(n, 2, generator=generator) * (SIZE - 40)
    descriptors0 = F.normalize(torch.randn(n, 128, generator=generator), dim=-1)
    shared = min(n, m)
    keypoints1 = torch.rand(m, 2, generator=generator) * (SIZE - 40)
    keypoints1[:shared] = keypoints0[:shared] + torch.tensor([25.0, 10.0])
    descriptors1 = F.normalize(torch.randn(m, 128, generator=generator), dim=-1)
    descriptors1[:shared] = F.normalize(
        descriptors0[:shared] + 0.3 * torch.randn(shared, 128, generator=generator), dim=-1)
    return {"keypoints0": keypoints0, "keypoints1": keypoints1,
            "descriptors0": descriptors0, "descriptors1": descriptors1,
            "scores0": torch.rand(n, generator=generator),
            "scores1": torch.rand(m, generator=generator),
            "image_size0": SIZE, "image_size1": SIZE,
            "t0": torch.tensor(0.0), "t1": torch.tensor(0.1)}


@pytest.fixture(scope="module")
def real_pair() -> dict:
    """skimage's astronaut and its warp by a moderate homography: 256 DISK keypoints each
    (:func:`dg_plugin.extract`, strongest first, with their scores)."""
    import cv2
    import numpy as np
    import skimage.data

    from dg_plugin import extract

    image = skimage.data.astronaut()
    homography = np.array([[0.9, 0.08, 30.0], [-0.06, 0.95, 20.0], [2e-4, 1e-4, 1.0]])
    warped = cv2.warpPerspective(image, homography, image.shape[1::-1])
    pair = {"t0": torch.tensor(0.0), "t1": torch.tensor(0.1)}
    for side, picture in (("0", image), ("1", warped)):
        features = extract(picture, "disk", max_keypoints=256)
        pair[f"keypoints{side}"] = features["keypoints"]
        pair[f"descriptors{side}"] = features["descriptors"]
        pair[f"scores{side}"] = features["keypoint_scores"]
        pair[f"image_size{side}"] = features["image_size"].float()
    projected = cv2.perspectiveTransform(pair["keypoints0"].numpy()[None].astype(np.float64),
                                         homography)[0]
    distance = torch.cdist(torch.from_numpy(projected).float(), pair["keypoints1"])
    nearest = distance.min(1)
    pair["gt_matches0"] = torch.where(nearest.values < 3, nearest.indices, -1)
    gt1 = torch.full((pair["keypoints1"].shape[0],), -1)
    matched = pair["gt_matches0"] >= 0
    gt1[pair["gt_matches0"][matched]] = torch.nonzero(matched).squeeze(1)
    pair["gt_matches0"] = torch.where(matched & (gt1[pair["gt_matches0"].clamp(min=0)]
                                                 == torch.arange(len(matched))),
                                      pair["gt_matches0"], -1)
    pair["gt_matches1"] = torch.full_like(gt1, -1)
    kept = pair["gt_matches0"] >= 0
    pair["gt_matches1"][pair["gt_matches0"][kept]] = torch.nonzero(kept).squeeze(1)
    return pair


def correct(matches0: torch.Tensor, pair: dict) -> int:
    return int(((matches0 == pair["gt_matches0"]) & (matches0 >= 0)).sum())


def as_double(pair: dict) -> dict:
    return {key: value.double() if value.is_floating_point() else value
            for key, value in pair.items()}


def masked_lightglue(model: LightGlue, pair: dict, k_self: int, num_anchors: int,
                     k_cross: int) -> torch.Tensor:
    """The reference: ``model``'s blocks with dense attention and boolean masks built by brute
    force (``torch.cdist`` / ``torch.topk`` / ``argsort``) every layer; the last head's
    log assignment."""
    x0 = model.input_projection(pair["descriptors0"])
    x1 = model.input_projection(pair["descriptors1"])
    rotations = [model.positional_encoding(normalize_keypoints_lightglue(
        pair[f"keypoints{s}"], pair[f"image_size{s}"])) for s in "01"]

    def self_mask(keypoints: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        n = keypoints.shape[0]
        # DISK keypoints sit on integer pixels: equal distances are common, and the nearest
        # are taken with ties to the lower index (a stable sort)
        distance = (keypoints[:, None] - keypoints[None]).square().sum(-1)
        distance.fill_diagonal_(math.inf)
        nearest = distance.sort(dim=1, stable=True).indices[:, :min(k_self, n - 1)]
        mask = torch.eye(n, dtype=torch.bool)  # itself
        mask[torch.arange(n)[:, None], nearest] = True
        anchors = scores.argsort(descending=True)[:num_anchors]
        mask[:, anchors] = True
        mask[anchors, :] = True
        return mask

    masks = [self_mask(pair["keypoints0"], pair["scores0"]),
             self_mask(pair["keypoints1"], pair["scores1"])]

    def self_attention(block, x, rotation, mask):
        heads = lambda t: t.unflatten(-1, (block.num_heads, -1)).transpose(0, 1)  # noqa: E731
        query = rotate(heads(block.query(x)), rotation)
        key = rotate(heads(block.key(x)), rotation)
        context = F.scaled_dot_product_attention(query, key, heads(block.value(x)),
                                                 attn_mask=mask)
        message = block.merge(context.transpose(0, 1).flatten(-2))
        return x + block.ffn(torch.cat([x, message], -1))

    def cross_attention(block, x0, x1):
        similarity = F.normalize(x0, dim=-1) @ F.normalize(x1, dim=-1).T
        mask = torch.zeros_like(similarity, dtype=torch.bool)
        rows = similarity.topk(min(k_cross, x1.shape[0]), dim=1).indices
        mask[torch.arange(x0.shape[0])[:, None], rows] = True
        cols = similarity.topk(min(k_cross, x0.shape[0]), dim=0).indices
        mask[cols, torch.arange(x1.shape[0])[None, :]] = True
        heads = lambda t: t.unflatten(-1, (block.num_heads, -1)).transpose(0, 1)  # noqa: E731
        qk0, qk1 = heads(block.query_key(x0)), heads(block.query_key(x1))
        context0 = F.scaled_dot_product_attention(qk0, qk1, heads(block.value(x1)),
                                                  attn_mask=mask)
        context1 = F.scaled_dot_product_attention(qk1, qk0, heads(block.value(x0)),
                                                  attn_mask=mask.T)
        message0 = block.merge(context0.transpose(0, 1).flatten(-2))
        message1 = block.merge(context1.transpose(0, 1).flatten(-2))
        return (x0 + block.ffn(torch.cat([x0, message0], -1)),
                x1 + block.ffn(torch.cat([x1, message1], -1)))

    for layer in model.layers:
        x0 = self_attention(layer.self_block, x0, rotations[0], masks[0])
        x1 = self_attention(layer.self_block, x1, rotations[1], masks[1])
        x0, x1 = cross_attention(layer.cross_block, x0, x1)
    return model.heads[-1](x0, x1)[0]


@torch.no_grad()
def test_untrained_model_is_the_masked_pretrained_lightglue(real_pair):
    # float64: in float32 a near tie of the cross top-k can flip between the two
    # implementations and the graphs part (the comparison is of the function, not of rounding)
    pair = as_double(real_pair)
    reference_model = LightGlue(weights="disk", **FULL).eval().double()
    model = DynamicGlueLG(weights="disk", k_self=8, num_anchors=24, k_cross=6,
                          **FULL).eval().double()
    reference = masked_lightglue(reference_model, pair, k_self=8, num_anchors=24, k_cross=6)
    out = model(pair)
    torch.testing.assert_close(out["log_assignment"][0], reference, atol=1e-9, rtol=0)
    # the pretrained knowledge is there: most of the true matches are found
    assert correct(out["matches0"], pair) > 0.5 * int((pair["gt_matches0"] >= 0).sum())
    # the graphs really are sparse: dense LightGlue gives another answer
    dense = reference_model(pair)["log_assignment"][0]
    assert (dense - reference).abs().max() > 1e-2


@torch.no_grad()
def test_complete_graphs_give_lightglue(real_pair):
    pair = as_double({key: value[:90] if key[:-1] in ("keypoints", "descriptors", "scores")
                      and key.endswith("0") else value for key, value in real_pair.items()})
    reference = LightGlue(weights="disk", **FULL).eval().double()(pair)["log_assignment"][0]
    complete = DynamicGlueLG(weights="disk", k_self=300, num_anchors=0, k_cross=300, **FULL)
    torch.testing.assert_close(complete.eval().double()(pair)["log_assignment"][0], reference,
                               atol=1e-9, rtol=0)
    dense_self = DynamicGlueLG(weights="disk", self_graph="dense", k_cross=300, **FULL)
    torch.testing.assert_close(dense_self.eval().double()(pair)["log_assignment"][0], reference,
                               atol=1e-9, rtol=0)


def test_union_cross_edges_against_brute_force():
    generator = torch.Generator().manual_seed(3)
    x0, x1 = torch.randn(40, 16, generator=generator), torch.randn(30, 16, generator=generator)
    index0, index1 = union_cross_edges(x0, x1, k=4)
    similarity = F.normalize(x0, dim=-1) @ F.normalize(x1, dim=-1).T
    expected = torch.zeros(40, 30, dtype=torch.bool)
    expected[torch.arange(40)[:, None], similarity.topk(4, dim=1).indices] = True
    expected[similarity.topk(4, dim=0).indices, torch.arange(30)[None, :]] = True
    got = torch.zeros_like(expected)
    got[index0, index1] = True
    assert torch.equal(got, expected)
    assert index0.numel() == int(expected.sum())  # no edge twice
    # every keypoint of both images receives at least its own k
    assert torch.bincount(index0, minlength=40).min() >= 4
    assert torch.bincount(index1, minlength=30).min() >= 4


def test_knn_table_and_anchors_by_hand():
    points = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [10.0, 0.0]])
    table = knn_table(points, 2)
    assert table.tolist() == [[0, 1, 2], [1, 0, 2], [2, 1, 0], [3, 2, 1]]
    assert knn_table(points[:1], 5).tolist() == [[0]]
    # farthest points from the first: 10 (distance 10), then 2 (2 from both 0 and 10... 2 from
    # 0, 8 from 10), then 1
    assert farthest_point_sample(points, 4).tolist() == [0, 3, 2, 1]
    scores = torch.tensor([0.1, 0.9, 0.5, 0.7])
    assert select_anchors(points, scores, 2, "score").tolist() == [1, 3]
    assert select_anchors(points, None, 2, "score").tolist() == [0, 1]  # strongest-first input
    assert select_anchors(points, scores, 9, "spread").tolist() == [0, 1, 2, 3]


def test_edge_projections_start_at_zero_and_learn(real_pair):
    pair = real_pair
    model = DynamicGlueLG(weights="disk", k_self=8, num_anchors=16, k_cross=6, **FULL).train()
    assert all(float(p.detach().abs().max()) == 0 for p in model.edge_logits.parameters())
    loss, _ = model.loss(model(pair), collate_pairs([pair]))
    loss.backward()
    gradients = [float(p.grad.abs().max()) for p in model.edge_logits.parameters()]
    assert min(gradients) > 0  # every layer's geometry term receives a gradient
    with torch.no_grad():
        before = model.eval()(pair)["log_assignment"][0]
        model.edge_logits[0].weight[:, 0] = -5.0  # attention away from far-from-epipolar edges
        after = model(pair)["log_assignment"][0]
    assert (after - before).abs().max() > 1e-3


@torch.no_grad()
def test_pruned_keypoints_are_unmatched_and_the_rest_still_match(real_pair):
    pair = real_pair
    full = DynamicGlueLG(weights="disk", **FULL).eval()(pair)
    model = DynamicGlueLG(weights="disk", depth_confidence=-1, width_confidence=0.99).eval()
    out = model(pair)
    pruned0 = out["layers0"] < model.n_layers
    assert pruned0.any()  # keypoints without a partner are given up early
    assert (out["matches0"][pruned0] == -1).all()
    assert torch.isneginf(out["log_assignment"][0][:-1][pruned0][:, :-1]).all()
    # pruning (graphs rebuilt on the points that remain) keeps the correct matches
    assert correct(out["matches0"], pair) >= 0.9 * correct(full["matches0"], pair) > 0


def test_bad_inputs_name_the_field():
    pair = make_pair(30, 30)
    del pair["t1"]
    model = DynamicGlueLG(weights=None, descriptor_dim=32, input_dim=128, n_layers=2,
                          num_heads=2, k_self=4, num_anchors=4, k_cross=3)
    with pytest.raises(ValueError, match="t1"):
        model(pair)
    with pytest.raises(ValueError, match="self_graph"):
        DynamicGlueLG(weights=None, self_graph="complete")
    with pytest.raises(ValueError, match="anchors"):
        DynamicGlueLG(weights=None, anchors="random")
    with pytest.raises(ValueError, match="k_cross"):
        DynamicGlueLG(weights=None, k_cross=0)


def test_zoo_name_and_checkpoint_build_without_the_authors_file():
    assert "dynamicglue_lg" in registry.list_matchers()
    conf = DynamicGlueLG.architecture_conf({"weights": "disk", "k_self": 12})
    assert conf["weights"] is None and conf["n_layers"] == 9 and conf["input_dim"] == 128
    assert conf["k_self"] == 12
    empty = make_pair(0, 5)
    with torch.no_grad():
        out = DynamicGlueLG(**conf).eval()(empty)
    assert out["matches1"].tolist() == [-1] * 5 and not math.isnan(
        float(out["log_assignment"][0][-1, :-1].sum()))


@pytest.mark.parametrize("weights", ["disk", "xfeat"])
@torch.no_grad()
def test_native_kernel_computes_the_reference(real_pair, weights, monkeypatch):
    from dg_plugin import native
    from dg_plugin.native.sparse import csr_attention

    pair = dict(real_pair)
    if weights == "xfeat":  # LighterGlue: 64-d input, one head of 96 channels
        generator = torch.Generator().manual_seed(1)
        projection = torch.randn(128, 64, generator=generator)
        for side in "01":
            pair[f"descriptors{side}"] = F.normalize(pair[f"descriptors{side}"] @ projection,
                                                     dim=-1)
    model = DynamicGlueLG(weights=weights, k_self=8, num_anchors=24, k_cross=6,
                          depth_confidence=-1, width_confidence=0.95).eval()
    generator = torch.Generator().manual_seed(2)
    for linear in (*model.edge_logits, *model.edge_values):  # trained-like geometry terms
        linear.weight.copy_(0.3 * torch.randn(linear.weight.shape, generator=generator))
    probe = torch.zeros(2, 1, 2)
    if csr_attention(probe, probe, probe, torch.tensor([0, 1, 1]), torch.tensor([0]),
                     1.0) is None:
        pytest.skip("no C compiler: the native kernels are not built here")
    assert model._native()
    import dg_plugin.models.dynamicglue_lg as lg

    ran = []

    def spy(*args, **kwargs):  # counts the kernel calls that returned a result
        out = csr_attention(*args, **kwargs)
        ran.append(out is not None)
        return out
    monkeypatch.setattr(lg, "csr_attention", spy)
    out = model(pair)
    monkeypatch.undo()
    # every self block (both images) and both cross directions of every layer ran in C
    assert len(ran) == 4 * model.n_layers and all(ran)
    with native.disabled():
        reference = model(pair)
    # float32 rounding through the layers (the kernel sums in another order): relative 1e-5
    torch.testing.assert_close(out["log_assignment"][0], reference["log_assignment"][0],
                               atol=1e-3, rtol=1e-4)
    assert torch.equal(out["matches0"], reference["matches0"])
    assert torch.equal(out["layers0"], reference["layers0"])  # the same points were pruned
    assert (out["layers0"] < model.n_layers).any()


def test_native_csr_attention_by_hand():
    from dg_plugin.native.sparse import csr_attention, csr_rowptr

    query = torch.tensor([[[1.0, 0.0]], [[0.0, 2.0]], [[5.0, 5.0]]])  # (3 targets, 1 head, 2)
    key = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])
    value = torch.tensor([[[10.0, 0.0]], [[0.0, 10.0]]])
    # target 0 <- sources 0, 1; target 1 <- source 1; target 2: no edges
    rowptr, cols = csr_rowptr(torch.tensor([0, 0, 1]), 3), torch.tensor([0, 1, 1])
    assert rowptr.tolist() == [0, 2, 3, 3]
    features = torch.tensor([[1.0], [0.0], [2.0]])
    out = csr_attention(query, key, value, rowptr, cols, 1.0, features,
                        torch.tensor([[0.5]]), torch.tensor([[1.0], [-1.0]]))
    if out is None:
        pytest.skip("no C compiler: the native kernels are not built here")
    # target 0: logits 1 + 0.5 and 0 + 0 -> weights sigmoid(1.5), 1 - sigmoid(1.5); the
    # value term adds (1, -1) times the weighted feature sum
    a = 1 / (1 + math.exp(-1.5))
    torch.testing.assert_close(out[0, 0], torch.tensor([10 * a + a, 10 * (1 - a) - a]))
    torch.testing.assert_close(out[1, 0], torch.tensor([0.0 + 2.0, 10.0 - 2.0]))
    assert out[2].abs().max() == 0
    again, lse = csr_attention(query, key, value, rowptr, cols, 1.0, features,
                               torch.tensor([[0.5]]), torch.tensor([[1.0], [-1.0]]),
                               return_lse=True)
    assert torch.equal(again, out)
    # log-sum-exp of the logits: log(e^1.5 + e^0); target 1: 2 + 0.5 * 2; no edges: -inf
    torch.testing.assert_close(lse[:2, 0], torch.tensor([math.log(math.exp(1.5) + 1.0), 3.0]))
    assert lse[2, 0] == -math.inf


def test_merged_softmaxes_are_the_joint_softmax():
    from dg_plugin.native.sparse import merge_softmax

    generator = torch.Generator().manual_seed(0)
    logits = 4 * torch.randn(5, 2, 7, generator=generator)  # (targets, heads, sources)
    values = torch.randn(7, 3, generator=generator)
    joint = torch.softmax(logits, -1) @ values  # (5, 2, 3)
    parts = []
    for columns in (slice(0, 3), slice(3, 7)):
        part = logits[..., columns]
        parts += [torch.softmax(part, -1) @ values[columns], torch.logsumexp(part, -1)]
    torch.testing.assert_close(merge_softmax(*parts), joint)
    # a target with no sources in the first set (-inf, output 0) gets the second set's output
    parts[0][0], parts[1][0] = 0.0, -math.inf
    expected = torch.softmax(logits[0, :, 3:], -1) @ values[3:]
    torch.testing.assert_close(merge_softmax(*parts)[0], expected)


def test_new_input_projection_keeps_every_other_weight_of_the_authors():
    """LighterGlue's layers on 128-d descriptors: every weight but the input projection is the
    authors' (compared with the plain LighterGlue, built independently), the projection is a
    new 128 -> 96 map, and a checkpoint's architecture_conf rebuilds the same model."""
    reference = LightGlue(weights="xfeat").state_dict()
    model = DynamicGlueLG(weights="xfeat", input_dim=128, new_input_projection=True)
    ours = model.state_dict()
    assert model.input_dim == 128 and model.descriptor_dim == 96 and model.n_layers == 6
    assert tuple(ours["input_projection.weight"].shape) == (96, 128)
    shared = [key for key in reference if not key.startswith("input_projection.")]
    assert shared and all(torch.equal(ours[key], reference[key]) for key in shared)
    assert tuple(reference["input_projection.weight"].shape) == (96, 64)

    conf = DynamicGlueLG.architecture_conf({"weights": "xfeat", "input_dim": 128,
                                            "new_input_projection": True})
    assert conf["weights"] is None and conf["input_dim"] == 128
    assert conf["descriptor_dim"] == 96 and not conf["new_input_projection"]
    rebuilt = DynamicGlueLG(**conf)
    rebuilt.load_state_dict(ours, strict=True)
    pair = make_pair(40, 35)
    with torch.no_grad():
        a, b = model.eval()(pair), rebuilt.eval()(pair)
    assert torch.equal(a["matches0"], b["matches0"])
    assert torch.allclose(a["log_assignment"][0], b["log_assignment"][0])


def test_new_input_projection_needs_the_authors_weights_and_input_dim():
    with pytest.raises(ValueError, match="input_dim=128 contradicts"):
        DynamicGlueLG(weights="xfeat", input_dim=128)
    with pytest.raises(ValueError, match="new_input_projection needs the authors' weights"):
        DynamicGlueLG(weights=None, input_dim=128, new_input_projection=True)
    with pytest.raises(ValueError, match="new_input_projection needs input_dim"):
        DynamicGlueLG(weights="xfeat", new_input_projection=True)
