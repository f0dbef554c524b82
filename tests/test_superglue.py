"""SuperGlue: Sinkhorn against a hand-computed case and a plain NumPy Sinkhorn, batching, loss."""

import math

import numpy as np
import pytest
import torch

from dg_plugin.batching import collate_pairs
from dg_plugin.losses import nll_loss
from dg_plugin.models.superglue import SuperGlue, log_sinkhorn

SIZE = torch.tensor([320.0, 240.0])
SMALL = dict(descriptor_dim=32, input_dim=48, keypoint_encoder=[8, 16], num_heads=2,
             gnn_layers=["self", "cross", "self", "cross"], sinkhorn_iterations=50)


def random_pair(n, m, seed=0, dim=48):
    generator = torch.Generator().manual_seed(seed)
    return {"keypoints0": torch.rand(n, 2, generator=generator) * SIZE,
            "keypoints1": torch.rand(m, 2, generator=generator) * SIZE,
            "descriptors0": torch.randn(n, dim, generator=generator),
            "descriptors1": torch.randn(m, dim, generator=generator),
            "image_size0": SIZE.clone(), "image_size1": SIZE.clone()}


def numpy_sinkhorn(scores, dustbin, iterations):
    """Sinkhorn scaling in probability space with SuperGlue's marginals (not normalised)."""
    n, m = scores.shape
    kernel = np.exp(np.pad(scores, ((0, 1), (0, 1)), constant_values=dustbin))
    rows, columns = np.r_[np.ones(n), m], np.r_[np.ones(m), n]
    column_scale = np.ones(m + 1)
    for _ in range(iterations):
        row_scale = rows / (kernel @ column_scale)
        column_scale = columns / (kernel.T @ row_scale)
    return row_scale[:, None] * kernel * column_scale[None, :]


def test_sinkhorn_marginals_and_numpy_reference():
    generator = torch.Generator().manual_seed(0)
    n, m = 5, 7
    scores = torch.randn(n, m, generator=generator, dtype=torch.float64)
    plan = log_sinkhorn(scores, torch.tensor(0.5, dtype=torch.float64), 500).exp()
    torch.testing.assert_close(plan[:n].sum(1), torch.ones(n, dtype=torch.float64))
    torch.testing.assert_close(plan[:, :m].sum(0), torch.ones(m, dtype=torch.float64))
    assert plan[n].sum().item() == pytest.approx(m)  # dustbin row takes the M columns' mass
    assert plan[:, m].sum().item() == pytest.approx(n)
    reference = numpy_sinkhorn(scores.numpy(), 0.5, 500)
    np.testing.assert_allclose(plan.numpy(), reference, atol=1e-8)


def test_sinkhorn_one_by_one_is_hand_computed():
    # [[e^s, e^z], [e^z, e^z]] scaled to unit marginals is [[p, 1-p], [1-p, p]] with the cross
    # ratio p^2 / (1-p)^2 = e^(s - z), so p = sigmoid((s - z) / 2).
    s, z = 1.3, -0.4
    plan = log_sinkhorn(torch.tensor([[s]], dtype=torch.float64),
                        torch.tensor(z, dtype=torch.float64), 200).exp()
    p = 1 / (1 + math.exp(-(s - z) / 2))
    torch.testing.assert_close(plan, torch.tensor([[p, 1 - p], [1 - p, p]], dtype=torch.float64))


def test_batched_equals_unbatched():
    torch.manual_seed(0)
    model = SuperGlue(**SMALL).eval()
    pairs = [random_pair(12, 17, 0), random_pair(9, 9, 1), random_pair(20, 6, 2)]
    with torch.no_grad():
        batched = model(collate_pairs(pairs))
        singles = [model(pair) for pair in pairs]
    for key in ("matches0", "matches1", "matching_scores0", "matching_scores1"):
        torch.testing.assert_close(batched[key], torch.cat([s[key] for s in singles]),
                                   atol=1e-5, rtol=0)
    for got, single in zip(batched["log_assignment"], singles):
        torch.testing.assert_close(got, single["log_assignment"][0], atol=1e-5, rtol=0)


def test_matches_are_mutual_maxima_above_threshold():
    torch.manual_seed(0)
    model = SuperGlue(**SMALL).eval()
    generator = torch.Generator().manual_seed(3)
    pair = random_pair(15, 15, 3)
    permutation = torch.randperm(15, generator=generator)
    pair["keypoints1"], pair["descriptors1"] = pair["keypoints0"][permutation], \
        pair["descriptors0"][permutation] * 1.0
    with torch.no_grad():
        model.final_projection.weight.copy_(torch.eye(32) * 3.0)  # sharpen S
        pred = model(pair)
    probability = pred["log_assignment"][0][:-1, :-1].exp()
    for i, j in enumerate(pred["matches0"].tolist()):
        if j >= 0:
            assert probability[i, j] > 0.2
            assert probability[i].argmax() == j and probability[:, j].argmax() == i
            assert pred["matches1"][j] == i
    assert (pred["matches0"] >= 0).sum() > 0
    assert torch.equal(pred["matches0"][pred["matches0"] >= 0],
                       torch.argsort(permutation)[pred["matches0"] >= 0])


def test_missing_scores_are_ones_and_scores_change_the_encoding():
    torch.manual_seed(0)
    model = SuperGlue(**SMALL).eval()
    pair = random_pair(10, 11, 4)
    with torch.no_grad():
        without = model(pair)["log_assignment"][0]
        ones = model({**pair, "scores0": torch.ones(10), "scores1": torch.ones(11)})
        lower = model({**pair, "scores0": torch.full((10,), 0.3), "scores1": torch.ones(11)})
    torch.testing.assert_close(without, ones["log_assignment"][0])
    assert not torch.allclose(without, lower["log_assignment"][0])


def test_loss_is_nll_of_the_sinkhorn_assignment_and_trains_the_dustbin():
    torch.manual_seed(0)
    model = SuperGlue(**SMALL).train()
    pair = random_pair(6, 5, 5)
    pair["gt_matches0"] = torch.tensor([1, -1, 0, -2, -1, 4])
    pair["gt_matches1"] = torch.tensor([2, 0, -1, -1, 5])
    batch = collate_pairs([pair])
    pred = model(batch)
    loss, _ = model.loss(pred, batch)
    expected, _ = nll_loss(pred["log_assignment"], batch["gt_matches0"], batch["gt_matches1"],
                           batch["ptr0"], batch["ptr1"])
    torch.testing.assert_close(loss, expected)
    scores = pred["log_assignment"][0]
    hand = (-(scores[0, 1] + scores[2, 0] + scores[5, 4]) / 3
            - scores[[1, 4], 5].mean() / 2 - scores[6, [2, 3]].mean() / 2)
    torch.testing.assert_close(loss, hand)
    loss.backward()
    assert model.dustbin_score.grad is not None and model.dustbin_score.grad != 0


def test_wrong_descriptor_dim_names_both_dims():
    model = SuperGlue(**SMALL)
    with pytest.raises(ValueError, match="descriptors1 has dim 64 but the model expects 48"):
        model({**random_pair(5, 6), "descriptors1": torch.randn(6, 64)})
    with pytest.raises(ValueError, match="gnn_layers"):
        SuperGlue(gnn_layers=["self", "crosss"])
