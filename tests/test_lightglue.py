"""LightGlue: equivalence with kornia's peer, adaptivity, batching, deep supervision."""

import socket

import pytest
import torch

from dg_plugin.batching import collate_pairs
from dg_plugin.losses import nll_loss
from dg_plugin.models.dynamicglue import mutual_matches
from dg_plugin.models.lightglue import LightGlue, load_kornia_state_dict

SIZE = torch.tensor([320.0, 240.0])
SMALL = dict(descriptor_dim=32, input_dim=48, n_layers=3, num_heads=2, filter_threshold=0.1)


def random_pair(n, m, seed=0, dim=48):
    generator = torch.Generator().manual_seed(seed)
    return {"keypoints0": torch.rand(n, 2, generator=generator) * SIZE,
            "keypoints1": torch.rand(m, 2, generator=generator) * SIZE,
            "descriptors0": torch.randn(n, dim, generator=generator),
            "descriptors1": torch.randn(m, dim, generator=generator),
            "image_size0": SIZE.clone(), "image_size1": SIZE.clone()}


def easy_pair(n, seed=0, dim=48):
    """Image 1 is image 0 shuffled: same keypoints, same (large) descriptors."""
    pair = random_pair(n, n, seed, dim)
    pair["descriptors0"] = pair["descriptors0"] * 10
    permutation = torch.randperm(n, generator=torch.Generator().manual_seed(seed + 1))
    pair["keypoints1"] = pair["keypoints0"][permutation]
    pair["descriptors1"] = pair["descriptors0"][permutation]
    return pair, torch.argsort(permutation)  # keypoint i of image 0 is keypoint [i] of image 1


def kornia_inputs(pair):
    return {f"image{side}": {"keypoints": pair[f"keypoints{side}"][None],
                             "descriptors": pair[f"descriptors{side}"][None],
                             "image_size": pair[f"image_size{side}"][None]} for side in "01"}


@pytest.fixture
def kornia_pair(monkeypatch):
    """A kornia LightGlue built without weights (any network access fails) and ours with its
    weights; ``build(**adaptivity)`` returns both in eval mode."""
    import kornia.core.download
    from kornia.feature import LightGlue as KorniaLightGlue

    def no_network(*args, **kwargs):
        raise AssertionError("kornia LightGlue tried to reach the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(kornia.core.download, "load_state_dict_from_url", no_network)

    def build(depth_confidence=-1.0, width_confidence=-1.0, seed=0):
        torch.manual_seed(seed)
        peer = KorniaLightGlue(features=None, flash=False, mp=False,
                               depth_confidence=depth_confidence,
                               width_confidence=width_confidence, **SMALL).eval()
        ours = LightGlue(depth_confidence=depth_confidence, width_confidence=width_confidence,
                         **SMALL).eval()
        return peer, ours

    return build


def test_log_assignment_matches_kornia_lightglue(kornia_pair):
    peer, ours = kornia_pair()
    load_kornia_state_dict(ours, peer.state_dict())
    for pair in (random_pair(20, 27, seed=1), easy_pair(24, seed=2)[0]):
        with torch.no_grad():
            expected = peer(kornia_inputs(pair))
            pred = ours(pair)
        assert pred["log_assignment"][0].shape == (pair["keypoints0"].shape[0] + 1,
                                                  pair["keypoints1"].shape[0] + 1)
        torch.testing.assert_close(pred["log_assignment"][0], expected["log_assignment"][0],
                                   atol=1e-4, rtol=0)
        assert torch.equal(pred["matches0"], expected["matches0"][0])
        assert torch.equal(pred["matches1"], expected["matches1"][0])
    assert (pred["matches0"] >= 0).sum() > 0  # the easy pair exercises the match filter


def test_point_pruning_matches_kornia(kornia_pair):
    peer, ours = kornia_pair(width_confidence=0.99)
    with torch.no_grad():  # spread the matchability logits so that some points are pruned
        for head in peer.log_assignment:
            head.matchability.weight.mul_(40.0)
    load_kornia_state_dict(ours, peer.state_dict())
    pair = easy_pair(40, seed=3)[0]
    with torch.no_grad():
        expected = peer(kornia_inputs(pair))
        pred = ours(pair)
    assert (pred["layers0"] < 3).any() and (pred["layers1"] < 3).any()  # some points pruned
    assert torch.equal(pred["layers0"], expected["prune0"][0])
    assert torch.equal(pred["layers1"], expected["prune1"][0])
    assert torch.equal(pred["matches0"], expected["matches0"][0])
    torch.testing.assert_close(pred["matching_scores0"], expected["matching_scores0"][0],
                               atol=1e-5, rtol=0)
    pruned0 = pred["layers0"] < 3
    assert (pred["matches0"][pruned0] == -1).all()
    assert torch.isneginf(pred["log_assignment"][0][:-1][pruned0, :-1]).all()


def test_early_stopping_matches_kornia(kornia_pair):
    peer, ours = kornia_pair(depth_confidence=0.95)
    with torch.no_grad():  # every token confident: stop after the first layer
        peer.token_confidence[0].token[0].bias.fill_(10.0)
    load_kornia_state_dict(ours, peer.state_dict())
    pair = random_pair(20, 25, seed=4)
    with torch.no_grad():
        expected = peer(kornia_inputs(pair))
        pred = ours(pair)
    assert expected["stop"] == 1 and pred["stop"].tolist() == [1]
    torch.testing.assert_close(pred["log_assignment"][0], expected["log_assignment"][0],
                               atol=1e-4, rtol=0)


def test_adaptivity_off_equals_full_depth_and_on_keeps_easy_matches():
    torch.manual_seed(0)
    model = LightGlue(**{**SMALL, "filter_threshold": 0.0}).eval()  # random weights: soft P
    pair, truth = easy_pair(30, seed=5)
    with torch.no_grad():
        model.depth_confidence = model.width_confidence = -1
        off = model(pair)
        model.train()
        full = model(pair)  # training: every layer on every point
        model.eval()
        model.depth_confidence, model.width_confidence = 0.95, 0.99
        model.confidence[0].bias.fill_(10.0)
        on = model(pair)
    torch.testing.assert_close(off["log_assignment"][0], full["log_assignment"][0])
    assert off["stop"].tolist() == [3]
    assert torch.equal(off["matches0"], truth)
    assert on["stop"].tolist() == [1]
    assert torch.equal(on["matches0"], truth)


@pytest.mark.parametrize("adaptivity", [(-1.0, -1.0), (0.95, 0.99)])
def test_batched_equals_unbatched(adaptivity):
    torch.manual_seed(0)
    model = LightGlue(depth_confidence=adaptivity[0], width_confidence=adaptivity[1],
                      **SMALL).eval()
    pairs = [random_pair(12, 17, 0), easy_pair(9, 1)[0], random_pair(20, 6, 2)]
    with torch.no_grad():
        batched = model(collate_pairs(pairs))
        singles = [model(pair) for pair in pairs]
    for key in ("matches0", "matches1", "matching_scores0", "matching_scores1", "layers0"):
        expected = torch.cat([single[key] for single in singles])
        torch.testing.assert_close(batched[key], expected, atol=1e-5, rtol=0)
    for got, single in zip(batched["log_assignment"], singles):
        torch.testing.assert_close(got, single["log_assignment"][0], atol=1e-5, rtol=0)


def test_deep_supervision_loss_is_the_mean_of_per_layer_nll():
    torch.manual_seed(0)
    model = LightGlue(**SMALL).train()
    pairs = [random_pair(10, 12, 0), random_pair(8, 9, 1)]
    pairs[0]["gt_matches0"] = torch.tensor([3, -1, 0, -2, -1, 5, -1, -1, 11, -1])
    pairs[0]["gt_matches1"] = torch.full((12,), -1)
    pairs[0]["gt_matches1"][[3, 0, 5, 11]] = torch.tensor([0, 2, 5, 8])
    pairs[1]["gt_matches0"] = torch.full((8,), -1)
    pairs[1]["gt_matches1"] = torch.full((9,), -2)
    batch = collate_pairs(pairs)
    pred = model(batch)
    loss, terms = model.loss(pred, batch)
    layers = pred["layer_log_assignments"]
    assert len(layers) == 3 and all(len(layer) == 2 for layer in layers)
    per_layer = [nll_loss(layer, batch["gt_matches0"], batch["gt_matches1"], batch["ptr0"],
                          batch["ptr1"])[0] for layer in layers]
    assert not torch.allclose(per_layer[0], per_layer[-1])
    torch.testing.assert_close(terms["loss/nll"], torch.stack(per_layer).mean().detach())
    torch.testing.assert_close(loss, torch.stack(per_layer).mean() + terms["loss/confidence"])
    torch.testing.assert_close(terms["loss/last_layer"], per_layer[-1].detach())
    assert pred["log_assignment"][0] is layers[-1][0]
    loss.backward()
    assert model.heads[0].projection.weight.grad.abs().sum() > 0  # the first head is supervised


def test_wrong_descriptor_dim_names_both_dims():
    model = LightGlue(**SMALL)
    with pytest.raises(ValueError, match="descriptors0 has dim 32 but the model expects 48"):
        model(random_pair(5, 6, dim=32))
    pair = random_pair(5, 6)
    del pair["image_size1"]
    with pytest.raises(ValueError, match="image_size1"):
        model(pair)


def test_confidence_loss_is_the_bce_of_tokens_against_agreement_with_the_last_layer():
    torch.manual_seed(1)
    model = LightGlue(**SMALL).train()
    pair = random_pair(10, 12, 0)
    pair["gt_matches0"] = torch.full((10,), -1)
    pair["gt_matches1"] = torch.full((12,), -1)
    batch = collate_pairs([pair])
    pred = model(batch)
    _, terms = model.loss(pred, batch)
    layers = pred["layer_log_assignments"]
    # By hand: mutual maxima of each head vs the last head, BCE of the detached tokens.
    final = mutual_matches(layers[-1][0][:-1, :-1], model.filter_threshold)
    expected, count = 0.0, 0
    for layer in range(model.n_layers - 1):
        current = mutual_matches(layers[layer][0][:-1, :-1], model.filter_threshold)
        tokens = pred["token_confidences"][0][layer]
        for side in (0, 1):
            target = (current[side] == final[side]).float()
            token = tokens[side].detach()
            expected += float(-(target * token.log() + (1 - target) * (1 - token).log()).sum())
            count += target.numel()
    assert float(terms["loss/confidence"]) == pytest.approx(expected / count, rel=1e-5)


def test_confidence_loss_trains_only_the_classifier():
    torch.manual_seed(2)
    model = LightGlue(**SMALL).train()
    pair = random_pair(10, 12, 0)
    pair["gt_matches0"] = torch.full((10,), -2)  # no labels: the NLL is a connected zero
    pair["gt_matches1"] = torch.full((12,), -2)
    batch = collate_pairs([pair])
    pred = model(batch)
    loss, terms = model.loss(pred, batch)
    assert float(terms["loss/confidence"]) > 0
    loss.backward()
    assert model.confidence[0].weight.grad.abs().sum() > 0
    for name, parameter in model.named_parameters():
        if not name.startswith("confidence."):
            assert parameter.grad is None or parameter.grad.abs().sum() == 0, name
