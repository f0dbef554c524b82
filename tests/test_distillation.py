"""Distillation: the loss against a teacher's assignment (by hand, and equal to the NLL of the
teacher's matches for a hard teacher), and the module's teacher option."""

from __future__ import annotations

import math

import pytest
import torch

from dg_plugin.losses import distillation_loss, nll_loss, refuse_moving


def log_assignment(n: int, m: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.log_softmax(torch.randn((n + 1) * (m + 1), generator=generator), 0).view(
        n + 1, m + 1).requires_grad_()


def test_a_hard_teacher_gives_the_nll_of_its_matches():
    student = log_assignment(3, 4, 0)
    # the teacher matches 0 -> 2 and 2 -> 0, and calls 1 (image 0) and 1, 3 (image 1) unmatchable
    teacher = torch.full((4, 5), -math.inf)
    teacher[0, 2] = teacher[2, 0] = 0.0
    teacher[1, 4] = teacher[3, 1] = teacher[3, 3] = 0.0
    loss, terms = distillation_loss([student], [teacher])
    expected, _ = nll_loss([student], torch.tensor([2, -1, 0]), torch.tensor([2, -1, 0, -1]),
                           torch.tensor([0, 3]), torch.tensor([0, 4]))
    torch.testing.assert_close(loss, expected)
    loss.backward()
    assert student.grad[0, 2] < 0 and student.grad[1, 0] == 0  # only the teacher's entries


def test_soft_weights_by_hand_and_pruned_entries_ignored():
    student = torch.zeros(2, 2)
    student[0, 0], student[0, 1], student[1, 0] = math.log(0.5), -math.inf, math.log(0.25)
    teacher = torch.full((2, 2), -math.inf)
    teacher[0, 0] = math.log(0.8)
    teacher[1, 0] = math.log(0.2)  # the teacher's dustbin of image 1's keypoint
    loss, terms = distillation_loss([student], [teacher])
    # match: -log 0.5; unmatchable: image 0's dustbin has no teacher weight (0), image 1's -log 0.25
    torch.testing.assert_close(terms["distill/match"], torch.tensor(math.log(2.0)))
    torch.testing.assert_close(terms["distill/unmatchable"], torch.tensor(math.log(4.0) / 2))
    assert torch.isfinite(loss)  # the student's -inf where the teacher gives 0 does not count


def test_refuse_moving_sends_the_labelled_keypoints_to_the_dustbin_by_hand():
    # pair 0: 2 x 3 keypoints, keypoint 1 of image 0 and keypoint 0 of image 1 moving;
    # pair 1: 1 x 1 keypoints, none moving
    first, second = log_assignment(2, 3, 1).detach(), log_assignment(1, 1, 2).detach()
    moving0 = torch.tensor([False, True, False])
    moving1 = torch.tensor([True, False, False, False])
    out = refuse_moving([first, second], moving0, moving1, torch.tensor([0, 2, 3]),
                        torch.tensor([0, 3, 4]))
    expected = first.clone()
    expected[1, :3] = -math.inf      # the moving row of the (N, M) block
    expected[:2, 0] = -math.inf      # the moving column
    expected[1, 3] = 0.0             # probability 1 of its dustbin
    expected[2, 0] = 0.0
    torch.testing.assert_close(out[0], expected)
    torch.testing.assert_close(out[1], second)  # nothing moving: the teacher's own
    assert torch.equal(first[1, :3], log_assignment(2, 3, 1).detach()[1, :3])  # not in place
    # a student that sends the moving keypoint to its dustbin now loses less than one that
    # matches it where the teacher did
    teacher = torch.full((3, 3), -math.inf)
    teacher[0, 0] = teacher[1, 1] = 0.0  # matches 0 -> 0 and 1 -> 1
    refused = refuse_moving([teacher], torch.tensor([False, True]), torch.tensor([False, True]),
                            torch.tensor([0, 2]), torch.tensor([0, 2]))[0]
    matching, refusing = torch.full((3, 3), math.log(0.1)), torch.full((3, 3), math.log(0.1))
    matching[1, 1] = refusing[1, 2] = refusing[2, 1] = math.log(0.8)
    assert (distillation_loss([refusing], [refused])[0]
            < distillation_loss([matching], [refused])[0])
    assert (distillation_loss([matching], [teacher])[0]
            < distillation_loss([refusing], [teacher])[0])
    with pytest.raises(ValueError, match="moving1 must have one flag per keypoint"):
        refuse_moving([first], moving0[:2], moving1[:2], torch.tensor([0, 2]),
                      torch.tensor([0, 3]))


def test_shapes_must_agree():
    with pytest.raises(ValueError, match="pair 0"):
        distillation_loss([torch.zeros(3, 3)], [torch.zeros(3, 4)])


def test_module_teacher_is_frozen_and_not_saved():
    from dg_plugin.lit_module import MatcherModule

    with pytest.raises(ValueError, match="label_weight=0"):
        MatcherModule("dynamicglue", {"input_dim": 128}, label_weight=0.0)
    module = MatcherModule("dynamicglue", {"input_dim": 128, "descriptor_dim": 64,
                                           "n_layers": 2}, teacher="dynamicglue-disk")
    assert not any(key.startswith("_teacher") for key in module.state_dict())
    assert not any(p.requires_grad for p in module._teacher.parameters())
    assert module.hparams.teacher == "dynamicglue-disk"


def test_pairs_without_labels_are_learnt_from_the_teacher_alone():
    from datamodules.points import PointsDataModule
    from dg_plugin.batching import collate_pairs
    from dg_plugin.lit_module import MatcherModule, batch_labeled

    conf = {"input_dim": 128, "descriptor_dim": 64, "n_layers": 2}
    points = PointsDataModule(num_train=2, num_val=1, num_test=1, num_points=24,
                              descriptor_dim=128)
    points.setup("fit")
    pairs = [points.data_train[index] for index in range(2)]
    labeled = collate_pairs(pairs)
    unlabeled = collate_pairs([{**pair, "labeled": False} for pair in pairs])
    assert batch_labeled(labeled) and not batch_labeled(unlabeled)
    with pytest.raises(ValueError, match="mixes pairs with and without labels"):
        batch_labeled({**unlabeled, "labeled": [False, True]})
    torch.manual_seed(0)
    without_teacher = MatcherModule("dynamicglue", conf)
    with pytest.raises(ValueError, match="needs a teacher: set model.teacher"):
        without_teacher.training_step(unlabeled, 0)
    torch.manual_seed(0)
    module = MatcherModule("dynamicglue", conf, teacher="dynamicglue-disk", distill_weight=2.0)
    module.log = lambda *args, **kwargs: None
    loss = module.training_step(unlabeled, 0)
    pred = module.matcher(unlabeled)
    distill, _ = module._distillation(pred, unlabeled)
    torch.testing.assert_close(loss, 2.0 * distill)  # no label term
    with_labels = module.training_step(labeled, 0)
    label_loss, _ = module.matcher.loss(pred, labeled)
    torch.testing.assert_close(with_labels, label_loss + 2.0 * distill)


def test_module_refuses_the_moving_keypoints_of_street_batches_only():
    from datamodules.points import PointsDataModule
    from dg_plugin.batching import collate_pairs
    from dg_plugin.lit_module import MatcherModule

    conf = {"input_dim": 128, "descriptor_dim": 64, "n_layers": 2}
    for options in ({"teacher_refuses_moving": True}, {"distill_moving_batches": False}):
        with pytest.raises(ValueError, match="need a teacher: set teacher"):
            MatcherModule("dynamicglue", conf, **options)
    points = PointsDataModule(num_train=2, num_val=1, num_test=1, num_points=24,
                              descriptor_dim=128)
    points.setup("fit")
    pairs = [points.data_train[index] for index in range(2)]
    photos = collate_pairs([{key: value for key, value in pair.items()
                             if not key.startswith("moving")} for pair in pairs])
    generator = torch.Generator().manual_seed(0)
    street = collate_pairs([{**pair, "moving0": torch.rand(len(pair["keypoints0"]),
                                                           generator=generator) < 0.3,
                             "moving1": torch.rand(len(pair["keypoints1"]),
                                                   generator=generator) < 0.3}
                            for pair in pairs])
    torch.manual_seed(0)
    plain = MatcherModule("dynamicglue", conf, teacher="dynamicglue-disk")
    torch.manual_seed(0)
    refusing = MatcherModule("dynamicglue", conf, teacher="dynamicglue-disk",
                             teacher_refuses_moving=True)
    assert refusing.hparams.teacher_refuses_moving
    with torch.no_grad():
        pred = refusing.matcher(street)
        target = refusing._teacher.eval().matcher(street)["log_assignment"]
        expected, _ = distillation_loss(pred["log_assignment"], refuse_moving(
            target, street["moving0"], street["moving1"], street["ptr0"], street["ptr1"]))
        torch.testing.assert_close(refusing._distillation(pred, street)[0], expected)
        assert not torch.isclose(plain._distillation(pred, street)[0], expected)
        # photographs carry no moving labels: the teacher's assignment as it is
        pred = refusing.matcher(photos)
        torch.testing.assert_close(refusing._distillation(pred, photos)[0],
                                   plain._distillation(pred, photos)[0])
    # distill_moving_batches=False: the street batch learns from its labels alone, the
    # photographs from labels plus teacher
    torch.manual_seed(0)
    labels_only = MatcherModule("dynamicglue", conf, teacher="dynamicglue-disk",
                                distill_moving_batches=False)
    labels_only.log = lambda *args, **kwargs: None
    street_loss = labels_only.training_step(street, 0)
    photo_loss = labels_only.training_step(photos, 0)
    with torch.no_grad():
        expected_street, _ = labels_only.matcher.loss(labels_only.matcher(street), street)
        pred = labels_only.matcher(photos)
        expected_photos = (labels_only.matcher.loss(pred, photos)[0]
                           + labels_only._distillation(pred, photos)[0])
    torch.testing.assert_close(street_loss.detach(), expected_street)
    torch.testing.assert_close(photo_loss.detach(), expected_photos)
    with pytest.raises(ValueError, match="nothing to learn"):
        labels_only.training_step({**street, "labeled": False}, 0)
