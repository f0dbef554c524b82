"""``MatcherModule(freeze=...)``: the named parameters get no gradient and no optimizer step,
every other one learns; patterns that name nothing are refused."""

from __future__ import annotations

import pytest
import torch

CONF = {"input_dim": 128, "descriptor_dim": 64, "n_layers": 2}


def batch():
    from datamodules.points import PointsDataModule
    from dg_plugin.batching import collate_pairs

    points = PointsDataModule(num_train=2, num_val=1, num_test=1, num_points=24,
                              descriptor_dim=128)
    points.setup("fit")
    return collate_pairs([points.data_train[index] for index in range(2)])


def test_frozen_parameters_stay_and_the_others_learn():
    from dg_plugin.lit_module import MatcherModule

    torch.manual_seed(0)
    module = MatcherModule("dynamicglue", CONF, freeze=["input_projection.*", "self_layers.*"])
    module.log = lambda *args, **kwargs: None
    names = [name for name, _ in module.matcher.named_parameters()]
    expected = {name for name in names
                if name.startswith("input_projection.") or name.startswith("self_layers.")}
    assert expected and len(expected) < len(names)
    frozen = {name for name, p in module.matcher.named_parameters() if not p.requires_grad}
    assert frozen == expected
    before = {name: p.detach().clone() for name, p in module.matcher.named_parameters()}
    optimizer = module.configure_optimizers()
    given = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert given == {id(p) for name, p in module.matcher.named_parameters()
                     if name not in expected}
    pairs = batch()
    for _ in range(2):
        optimizer.zero_grad()
        module.training_step(pairs, 0).backward()
        optimizer.step()
    for name, p in module.matcher.named_parameters():
        if name in expected:
            assert p.grad is None and torch.equal(p, before[name]), name
    moved = [name for name, p in module.matcher.named_parameters()
             if name not in expected and not torch.equal(p, before[name])]
    assert any(name.startswith("cross_layers.") for name in moved)
    assert any(name.startswith("head.") for name in moved)
    assert module.hparams.freeze == ["input_projection.*", "self_layers.*"]


def test_patterns_that_name_nothing_are_refused():
    from dg_plugin.lit_module import MatcherModule

    with pytest.raises(ValueError, match=r"freeze pattern 'layers\.\*' names no parameter.*"
                                         r"self_layers"):
        MatcherModule("dynamicglue", CONF, freeze=["layers.*"])
    with pytest.raises(TypeError, match="freeze must be a list"):
        MatcherModule("dynamicglue", CONF, freeze="self_layers.*")
    everything = MatcherModule("dynamicglue", CONF, freeze=["*"])
    assert not everything.trainable  # nothing left to learn: train.py only tests
    # without patterns nothing is frozen and nothing new is recorded in the checkpoint
    plain = MatcherModule("dynamicglue", CONF, freeze=[])
    assert "freeze" not in plain.hparams
    assert all(p.requires_grad for p in plain.matcher.parameters())
