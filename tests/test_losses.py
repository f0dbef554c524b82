"""The NLL loss on hand-computed log assignments."""

import math

import pytest
import torch

from dg_plugin.losses import nll_loss


def _assignment(values):
    return torch.tensor(values, dtype=torch.float64, requires_grad=True)


def test_loss_matches_hand_computed():
    # 2 x 2 keypoints: log P in the top-left block, log(1 - sigma) in the last row / column.
    log_assignment = _assignment([[-0.5, -2.0, -1.5],
                                  [-3.0, -0.7, -0.2],
                                  [-0.4, -1.1, 0.0]])
    gt_matches0 = torch.tensor([1, -1])   # keypoint 0 <-> 1, keypoint 1 non-matchable
    gt_matches1 = torch.tensor([-1, 0])   # keypoint 0 of image 1 non-matchable
    loss, terms = nll_loss([log_assignment], gt_matches0, gt_matches1, torch.tensor([0, 2]),
                           torch.tensor([0, 2]))
    match, unmatchable0, unmatchable1 = 2.0, 0.2 / 2, 0.4 / 2
    assert loss.item() == pytest.approx(match + unmatchable0 + unmatchable1)
    assert terms["loss/match"].item() == pytest.approx(match)
    assert terms["loss/unmatchable0"].item() == pytest.approx(unmatchable0)
    assert terms["loss/unmatchable1"].item() == pytest.approx(unmatchable1)
    loss.backward()
    expected_grad = torch.zeros(3, 3, dtype=torch.float64)
    expected_grad[0, 1], expected_grad[1, 2], expected_grad[2, 0] = -1.0, -0.5, -0.5
    torch.testing.assert_close(log_assignment.grad, expected_grad)


def test_loss_averages_matches_and_ignores_unlabelled():
    log_assignment = _assignment([[-1.0, -2.0, -9.0, -0.3],
                                  [-4.0, -3.0, -9.0, -0.6],
                                  [-9.0, -9.0, -9.0, -9.0],
                                  [-9.0, -9.0, -0.8, 0.0]])
    gt_matches0 = torch.tensor([0, 1, -2])   # keypoint 2 unlabelled
    gt_matches1 = torch.tensor([0, 1, -1])
    loss, _ = nll_loss([log_assignment], gt_matches0, gt_matches1, torch.tensor([0, 3]),
                       torch.tensor([0, 3]))
    # L_M = mean(-1, -3) = -2; no non-matchable in image 0; L_N^B = -0.8 / 2.
    assert loss.item() == pytest.approx(2.0 + 0.4)


def test_pair_without_labels_contributes_nothing():
    labelled = _assignment([[-0.5, -2.0, -1.5], [-3.0, -0.7, -0.2], [-0.4, -1.1, 0.0]])
    unlabelled = _assignment([[-50.0, -60.0], [-70.0, 0.0]])
    loss, _ = nll_loss([labelled, unlabelled], torch.tensor([1, -1, -2]),
                       torch.tensor([-1, 0, -2]), torch.tensor([0, 2, 3]), torch.tensor([0, 2, 3]))
    assert loss.item() == pytest.approx(2.0 + 0.1 + 0.2)
    loss.backward()
    assert unlabelled.grad is None or unlabelled.grad.abs().sum() == 0


def test_loss_is_mean_over_labelled_pairs():
    pair_a = _assignment([[-1.0, -0.2], [-0.6, 0.0]])    # one match: nll 1
    pair_b = _assignment([[-3.0, -0.2], [-0.6, 0.0]])    # one match: nll 3
    loss, _ = nll_loss([pair_a, pair_b], torch.tensor([0, 0]), torch.tensor([0, 0]),
                       torch.tensor([0, 1, 2]), torch.tensor([0, 1, 2]))
    assert loss.item() == pytest.approx(2.0)


def test_all_unlabelled_batch_gives_zero_with_grad():
    first = _assignment([[-1.0, -0.2], [-0.6, 0.0]])
    empty = _assignment([[0.0]])   # a pair with no keypoint at all
    loss, terms = nll_loss([first, empty], torch.tensor([-2]), torch.tensor([-2]),
                           torch.tensor([0, 1, 1]), torch.tensor([0, 1, 1]))
    assert loss.item() == 0.0 and loss.grad_fn is not None
    assert all(math.isfinite(v.item()) for v in terms.values())
    loss.backward()
    assert torch.equal(first.grad, torch.zeros(2, 2, dtype=torch.float64))


def test_loss_rejects_out_of_range_labels():
    with pytest.raises(ValueError, match="gt_matches0"):
        nll_loss([_assignment([[-1.0, -0.2], [-0.6, 0.0]])], torch.tensor([3]), torch.tensor([0]),
                 torch.tensor([0, 1]), torch.tensor([0, 1]))


def test_token_confidence_loss_is_the_bce_and_rejects_mismatched_targets():
    from dg_plugin.losses import token_confidence_loss

    tokens = [torch.tensor([0.9, 0.2]), torch.tensor([0.5])]
    targets = [torch.tensor([True, False]), torch.tensor([True])]
    expected = -(math.log(0.9) + math.log(0.8) + math.log(0.5)) / 3
    assert float(token_confidence_loss(tokens, targets)) == pytest.approx(expected)
    assert float(token_confidence_loss([torch.zeros(0)], [torch.zeros(0, dtype=bool)])) == 0.0
    with pytest.raises(ValueError, match="targets of shape"):
        token_confidence_loss([torch.tensor([0.5, 0.5])], [torch.tensor([True])])


def test_moving_weight_reweights_the_unmatchable_terms_by_hand():
    from dg_plugin.losses import nll_loss

    # one pair, 3 x 2 keypoints; image 0: keypoint 0 matched to 0, 1 and 2 non-matchable
    scores = torch.full((4, 3), -5.0)
    scores[0, 0] = -0.5                       # log P of the match
    scores[1, -1], scores[2, -1] = -2.0, -4.0  # log(1 - sigma) of the non-matchable ones
    scores[-1, 1] = -1.0                      # image 1's keypoint 1 is non-matchable
    gt0, gt1 = torch.tensor([0, -1, -1]), torch.tensor([0, -1])
    ptr0, ptr1 = torch.tensor([0, 3]), torch.tensor([0, 2])
    moving0, moving1 = torch.tensor([False, False, True]), torch.tensor([False, True])
    plain, _ = nll_loss([scores], gt0, gt1, ptr0, ptr1)
    assert plain.item() == pytest.approx(0.5 + (2 + 4) / 2 / 2 + 1 / 2)
    same, _ = nll_loss([scores], gt0, gt1, ptr0, ptr1, moving0, moving1, moving_weight=1.0)
    assert same.item() == pytest.approx(plain.item())
    weighted, terms = nll_loss([scores], gt0, gt1, ptr0, ptr1, moving0, moving1,
                               moving_weight=3.0)
    # image 0: (1 * 2 + 3 * 4) / (1 + 3) / 2; image 1: its only one is moving -> 1 / 2
    assert terms["loss/unmatchable0"].item() == pytest.approx(14 / 4 / 2)
    assert weighted.item() == pytest.approx(0.5 + 14 / 4 / 2 + 1 / 2)
    with pytest.raises(ValueError, match="moving_weight"):
        nll_loss([scores], gt0, gt1, ptr0, ptr1, moving0, moving1, moving_weight=0.0)
    with pytest.raises(ValueError, match="moving0 has shape"):
        nll_loss([scores], gt0, gt1, ptr0, ptr1, moving0[:2], moving1, moving_weight=2.0)
