"""DynamicGlue: the assignment head, batching equivalence, bad inputs, ablations and overfitting."""

import math

import numpy as np
import pytest
import torch

from dg_plugin.batching import collate_pairs, split_pairs
from dg_plugin.models.dynamicglue import DynamicGlue, log_assignment_matrix, mutual_matches

DIM = 32
K = torch.tensor([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
SMALL = dict(descriptor_dim=DIM, n_layers=2, num_heads=2, k_self=4, k_cross=4)


def synthetic_pair(n, m, seed=0, with_k=False, dim=DIM):
    """Two views of a random scene; the first min(n, m) - 2 keypoints correspond (same descriptor
    plus noise), the rest are non-matchable. Keypoints of image 1 are shuffled."""
    rng = np.random.default_rng(seed)
    num_points = max(n, m)
    points = np.column_stack([rng.uniform(-1.5, 1.5, num_points), rng.uniform(-1, 1, num_points),
                              rng.uniform(4, 8, num_points)])
    angle = 0.1
    rotation = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0],
                         [-math.sin(angle), 0, math.cos(angle)]])
    points1 = points @ rotation.T + np.array([0.5, 0.05, 0.1])
    k = K.numpy().astype(np.float64)
    pixels0 = points @ k.T
    pixels1 = points1 @ k.T
    pixels0, pixels1 = pixels0[:, :2] / pixels0[:, 2:], pixels1[:, :2] / pixels1[:, 2:]
    common = max(min(n, m) - 2, 0)
    descriptors = rng.normal(size=(num_points, dim))
    descriptors0 = descriptors[:n] + 0.1 * rng.normal(size=(n, dim))
    descriptors1 = np.concatenate([descriptors[:common], rng.normal(size=(m - common, dim))])
    descriptors1 = descriptors1 + 0.1 * rng.normal(size=(m, dim))
    # Image 1 keypoints beyond the common ones are random, unrelated pixels.
    unrelated = rng.uniform([0, 0], [320, 240], (m - common, 2))
    pixels1_all = np.concatenate([pixels1[:common], unrelated])
    permutation = rng.permutation(m)
    gt_matches0 = np.full(n, -1)
    gt_matches1 = np.full(m, -1)
    new_index = np.argsort(permutation)  # old image-1 index -> shuffled index
    gt_matches0[:common] = new_index[:common]
    gt_matches1[new_index[:common]] = np.arange(common)
    # Projected points may leave K's 320 x 240 frame; declare a frame that holds every keypoint
    # (check_pair_inputs rejects keypoints outside the image).
    frame = torch.tensor(np.maximum([320.0, 240.0], np.ceil(np.concatenate(
        [pixels0[:n], pixels1_all]).max(0, initial=0.0))), dtype=torch.float32)
    pair = {
        "keypoints0": torch.tensor(pixels0[:n], dtype=torch.float32),
        "keypoints1": torch.tensor(pixels1_all[permutation], dtype=torch.float32),
        "descriptors0": torch.tensor(descriptors0, dtype=torch.float32),
        "descriptors1": torch.tensor(descriptors1[permutation], dtype=torch.float32),
        "image_size0": frame,
        "image_size1": frame.clone(),
        "t0": torch.tensor(1.0),
        "t1": torch.tensor(1.2),
        "gt_matches0": torch.tensor(gt_matches0),
        "gt_matches1": torch.tensor(gt_matches1),
    }
    if with_k:
        pair["K0"], pair["K1"] = K.clone(), K.clone()
    return pair


def small_model(**overrides):
    torch.manual_seed(0)
    return DynamicGlue(**{**SMALL, **overrides}).eval()


# Head ---------------------------------------------------------------------------------------

def test_log_assignment_equals_direct_product():
    generator = torch.Generator().manual_seed(0)
    scores = torch.randn(4, 5, generator=generator, dtype=torch.float64) * 3
    logits0 = torch.randn(4, generator=generator, dtype=torch.float64)
    logits1 = torch.randn(5, generator=generator, dtype=torch.float64)
    out = log_assignment_matrix(scores, logits0, logits1)
    assert out.shape == (5, 6)
    sigma0, sigma1 = torch.sigmoid(logits0), torch.sigmoid(logits1)
    direct = (sigma0[:, None] * sigma1[None, :] * torch.softmax(scores, 1)
              * torch.softmax(scores, 0))
    torch.testing.assert_close(out[:-1, :-1].exp(), direct)
    torch.testing.assert_close(out[:-1, -1].exp(), 1 - sigma0)
    torch.testing.assert_close(out[-1, :-1].exp(), 1 - sigma1)
    assert out[-1, -1] == 0


def test_mutual_matches_hand_made():
    probability = torch.tensor([[0.50, 0.10, 0.05],
                                [0.40, 0.30, 0.02],
                                [0.01, 0.05, 0.08],
                                [0.02, 0.03, 0.20]])
    matches0, matches1, scores0, scores1 = mutual_matches(probability.log(), threshold=0.1)
    # (0, 0) mutual; row 1's best is column 0, taken; (2, 2) is not mutual (row 3 wins column 2);
    # (3, 2) mutual and above threshold.
    assert matches0.tolist() == [0, -1, -1, 2]
    assert matches1.tolist() == [0, -1, 3]
    torch.testing.assert_close(scores0, torch.tensor([0.50, 0.0, 0.0, 0.20]))
    torch.testing.assert_close(scores1, torch.tensor([0.50, 0.0, 0.20]))
    matches0, _, _, _ = mutual_matches(probability.log(), threshold=0.3)
    assert matches0.tolist() == [0, -1, -1, -1]


# Batching -----------------------------------------------------------------------------------

@pytest.mark.parametrize("with_k", [False, True])
@pytest.mark.parametrize("iterative", [False, True])
def test_batched_output_equals_unbatched(with_k, iterative):
    model = small_model(iterative=iterative)
    pairs = [synthetic_pair(7, 9, 1, with_k), synthetic_pair(20, 15, 2, with_k),
             synthetic_pair(33, 33, 3, with_k)]
    batch = collate_pairs(pairs)
    with torch.no_grad():
        batched = model(batch)
        singles = [model(pair) for pair in pairs]
    per_pair = split_pairs({**batched, "ptr0": batch["ptr0"], "ptr1": batch["ptr1"]})
    for b, (pair_out, single) in enumerate(zip(per_pair, singles)):
        torch.testing.assert_close(batched["log_assignment"][b], single["log_assignment"][0],
                                   atol=1e-5, rtol=0)
        for key in ("matchability0", "matchability1", "matching_scores0", "matching_scores1"):
            torch.testing.assert_close(pair_out[key], single[key], atol=1e-5, rtol=0)
        for key in ("matches0", "matches1"):
            assert torch.equal(pair_out[key], single[key])


def test_large_pairs_estimate_a_fundamental_matrix():
    """The epipolar path (not the fallback) runs: weight sums > 0 and inlier edges near 0."""
    model = small_model()
    pair = collate_pairs([synthetic_pair(33, 33, 3, with_k=True)])
    points = [pair["keypoints0"], pair["keypoints1"]]
    from dg_plugin.geometry import normalize_keypoints
    points0 = [normalize_keypoints(points[0], K=K)]
    points1 = [normalize_keypoints(points[1], K=K)]
    edges, attributes = model._cross_graph(pair["descriptors0"], pair["descriptors1"], points0,
                                           points1, pair["ptr0"], pair["ptr1"],
                                           torch.tensor([0.2]))
    assert attributes.shape == (edges.shape[1], 5)
    assert (attributes[:, 3] > 10).all()           # ~31 mutual matches of similarity ~0.99
    # Ground-truth correspondences lie on their epipolar lines: the minimum log distance is tiny.
    assert attributes[0, 2] < math.log(1e-6)
    # 0->1 edges (first half) carry t0 - t1, 1->0 edges t1 - t0.
    half = edges.shape[1] // 2
    torch.testing.assert_close(attributes[:half, 4], torch.full((half,), -0.2))
    torch.testing.assert_close(attributes[half:, 4], torch.full((half,), 0.2))


# Bad and edge-case inputs -------------------------------------------------------------------

def test_wrong_descriptor_dim_names_both_dims():
    pair = synthetic_pair(10, 10, dim=16)
    with pytest.raises(ValueError, match="descriptors0 has dim 16 but the model expects 32"):
        small_model()(pair)


def test_input_projection_accepts_input_dim():
    model = small_model(input_dim=16)
    out = model(synthetic_pair(10, 12, dim=16))
    assert out["log_assignment"][0].shape == (11, 13)
    with pytest.raises(ValueError, match="descriptors0 has dim 32 but the model expects 16"):
        model(synthetic_pair(10, 12))


@pytest.mark.parametrize("field, value, message", [
    ("keypoints0", torch.zeros(10, 3), "keypoints0 must have shape"),
    ("keypoints1", torch.full((10, 2), float("nan")), "keypoints1 contains NaN"),
    ("descriptors0", torch.full((10, DIM), float("inf")), "descriptors0 contains NaN or inf"),
    ("t1", None, "t1"),
])
def test_bad_inputs_raise_value_error_naming_the_field(field, value, message):
    pair = synthetic_pair(10, 10)
    pair[field] = value
    with pytest.raises(ValueError, match=message):
        small_model()(pair)


def test_missing_timestamp_raises():
    pair = synthetic_pair(10, 10)
    del pair["t0"]
    with pytest.raises(ValueError, match="t0"):
        small_model()(pair)


def test_mixed_intrinsics_in_a_batch_raise():
    pairs = [synthetic_pair(8, 8), synthetic_pair(8, 8, with_k=True)]
    pairs[0]["K0"] = pairs[0]["K1"] = None
    with pytest.raises(ValueError, match="K0"):
        small_model()(collate_pairs(pairs))


@pytest.mark.parametrize("n, m", [(0, 6), (6, 0), (0, 0), (1, 1), (1, 5), (3, 2)])
def test_tiny_and_empty_images(n, m):
    model = small_model(k_self=10, k_cross=10)
    pair = synthetic_pair(n, m)
    with torch.no_grad():
        out = model(pair)
    assert out["matches0"].shape == (n,) and out["matches1"].shape == (m,)
    assert out["log_assignment"][0].shape == (n + 1, m + 1)
    if n == 0 or m == 0:
        assert (out["matches0"] == -1).all() and (out["matches1"] == -1).all()
    for key in ("matching_scores0", "matching_scores1", "matchability0", "matchability1"):
        assert torch.isfinite(out[key]).all()
    assert torch.isfinite(out["log_assignment"][0]).all()
    loss, _ = model.loss(out, pair)
    assert torch.isfinite(loss)


def test_empty_image_in_a_batch_keeps_other_pairs_unchanged():
    model = small_model()
    pairs = [synthetic_pair(0, 6, 1), synthetic_pair(12, 14, 2)]
    with torch.no_grad():
        batched = model(collate_pairs(pairs))
        single = model(pairs[1])
    torch.testing.assert_close(batched["log_assignment"][1], single["log_assignment"][0],
                               atol=1e-5, rtol=0)
    assert batched["matches0"].shape == (12,) and batched["matches1"].shape == (20,)


@pytest.mark.parametrize("layout", ["same_pixel", "collinear"])
def test_degenerate_keypoints_give_finite_outputs(layout):
    pair = synthetic_pair(12, 12, with_k=(layout == "collinear"))
    if layout == "same_pixel":
        pair["keypoints0"] = torch.full((12, 2), 100.0)
        pair["keypoints1"] = torch.full((12, 2), 100.0)
    else:
        line = torch.linspace(0, 300, 12)[:, None]
        pair["keypoints0"] = torch.cat([line, 0.5 * line], 1)
        pair["keypoints1"] = torch.cat([line, 0.5 * line + 7], 1)
    model = small_model()
    model.train()
    out = model(pair)
    loss, _ = model.loss(out, pair)
    loss.backward()
    assert torch.isfinite(loss)
    assert torch.isfinite(out["log_assignment"][0]).all()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


# Ablations ----------------------------------------------------------------------------------

def _log_assignment(model, pair):
    with torch.no_grad():
        return model(pair)["log_assignment"][0]


def test_time_feature_is_used_only_with_use_time():
    pair, later = synthetic_pair(15, 15), synthetic_pair(15, 15)
    later["t1"] = torch.tensor(5.0)
    with_time = small_model()
    assert not torch.allclose(_log_assignment(with_time, pair), _log_assignment(with_time, later))
    without_time = small_model(use_time=False)
    torch.testing.assert_close(_log_assignment(without_time, pair),
                               _log_assignment(without_time, later))
    without_edges = small_model(edge_features=False)
    assert without_edges.cross_layers[0].lin_edge is None
    torch.testing.assert_close(_log_assignment(without_edges, pair),
                               _log_assignment(without_edges, later))


def test_epoch_timestamps_keep_sub_second_differences():
    model = small_model()
    short, epoch, same_time = synthetic_pair(15, 15), synthetic_pair(15, 15), synthetic_pair(15, 15)
    epoch["t0"] = torch.tensor(1.7e9, dtype=torch.float64)
    epoch["t1"] = torch.tensor(1.7e9 + 0.2, dtype=torch.float64)
    same_time["t1"] = same_time["t0"]
    torch.testing.assert_close(_log_assignment(model, epoch), _log_assignment(model, short),
                               atol=1e-5, rtol=0)
    assert not torch.allclose(_log_assignment(model, same_time), _log_assignment(model, short),
                              atol=1e-5, rtol=0)


def test_pair_norm_switch_changes_the_update():
    pair = synthetic_pair(15, 15)
    normed, plain = small_model(), small_model(pair_norm=False)
    plain.load_state_dict(normed.state_dict())
    assert not torch.allclose(_log_assignment(normed, pair), _log_assignment(plain, pair))


def test_iterative_rebuilds_cross_edges_from_embeddings():
    pair = synthetic_pair(20, 20)
    fixed, iterative = small_model(), small_model(iterative=True)
    iterative.load_state_dict(fixed.state_dict())
    calls = []
    original = iterative._cross_graph
    iterative._cross_graph = lambda *args: calls.append(args[0].shape[1]) or original(*args)
    out_iterative = _log_assignment(iterative, pair)
    # Once from the descriptors, then once after every layer but the last, from embeddings.
    assert calls == [DIM] * SMALL["n_layers"]
    assert not torch.allclose(_log_assignment(fixed, pair), out_iterative)


def test_constructor_rejects_heads_not_dividing_dim():
    with pytest.raises(ValueError, match="num_heads"):
        DynamicGlue(descriptor_dim=30, num_heads=4)


# Training -----------------------------------------------------------------------------------

def test_overfits_one_synthetic_pair():
    torch.manual_seed(0)
    model = DynamicGlue(**SMALL)
    pair = synthetic_pair(24, 24, seed=7)
    optimizer = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        loss, _ = model.loss(model(pair), pair)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]
    model.eval()
    with torch.no_grad():
        out = model(pair)
    gt = pair["gt_matches0"]
    correct = (out["matches0"] == gt) & (gt >= 0)
    assert correct.sum() >= 0.8 * (gt >= 0).sum()
