"""The native assignment head (dg_plugin/native/head.c) against the PyTorch functions."""

import math

import pytest
import torch

from dg_plugin import native
from dg_plugin.models.dynamicglue import log_assignment_matrix, mutual_matches
from dg_plugin.native.head import exp_nonpositive, log_assignment_and_matches

pytestmark = pytest.mark.skipif(native.library("head") is None,
                                reason="no C compiler for the native kernels")


@pytest.fixture(autouse=True)
def three_threads(monkeypatch):
    """Three threads (on any machine, as native.threads() reads torch.get_num_threads()), so
    that three row ranges' column partials are merged."""
    monkeypatch.setattr(torch, "get_num_threads", lambda: 3)


def reference(scores, logits0, logits1, threshold):
    log_assignment = log_assignment_matrix(scores, logits0, logits1)
    return log_assignment, mutual_matches(log_assignment[:-1, :-1], threshold)


def assert_same(native_result, torch_result, atol=1e-5):
    (log_assignment, matches), (expected, expected_matches) = native_result, torch_result
    torch.testing.assert_close(log_assignment, expected, rtol=1e-5, atol=atol)
    for got, want in zip(matches[:2], expected_matches[:2]):
        assert torch.equal(got, want)
    # P = exp(log P): an absolute error in log P is the relative error of P.
    for got, want in zip(matches[2:], expected_matches[2:]):
        torch.testing.assert_close(got, want, rtol=2 * atol, atol=1e-7)


def random_inputs(n, m, scale=1.0, logit_scale=1.0, seed=0):
    generator = torch.Generator().manual_seed(seed)
    return (torch.randn(n, m, generator=generator) * scale,
            torch.randn(n, generator=generator) * logit_scale,
            torch.randn(m, generator=generator) * logit_scale)


@pytest.mark.parametrize("n, m", [(1, 1), (7, 300), (300, 7), (130, 129), (257, 1000)])
def test_matches_torch_functions_on_random_scores(n, m):
    scores, logits0, logits1 = random_inputs(n, m, scale=3.0)
    result = log_assignment_and_matches(scores, logits0, logits1, 0.05)
    assert_same(result, reference(scores, logits0, logits1, 0.05))
    assert n == 1 or (result[1][0] >= 0).any()  # the comparison covers kept matches


def test_large_scores_and_saturated_logits_match_torch():
    """|S| ~ 80 makes most exp terms underflow; logits of +-50 saturate the sigmoids."""
    scores, _, _ = random_inputs(257, 600, scale=80.0, seed=2)
    signs = torch.randn(257 + 600, generator=torch.Generator().manual_seed(3)).sign()
    logits0, logits1 = 50 * signs[:257], 50 * signs[257:]
    result = log_assignment_and_matches(scores, logits0, logits1, 0.1)
    expected = reference(scores, logits0, logits1, 0.1)
    # The entries reach |2 S| ~ 600, where one float ulp is 6e-5: compare to that scale.
    assert_same(result, expected, atol=1e-3)
    exact = log_assignment_matrix(scores.double(), logits0.double(), logits1.double())
    native_error = (result[0].double() - exact).abs().max()
    torch_error = (expected[0].double() - exact).abs().max()
    assert native_error <= 2 * torch_error + 1e-6
    assert (result[1][0] >= 0).sum() > 10


def test_infinite_and_huge_logits_follow_torch():
    scores, logits0, logits1 = random_inputs(140, 90, seed=4)
    logits0[:4] = torch.tensor([math.inf, -math.inf, 1e30, -1e30])
    logits1[:2] = torch.tensor([-math.inf, 3e4])
    assert_same(log_assignment_and_matches(scores, logits0, logits1, 0.01),
                reference(scores, logits0, logits1, 0.01))


def test_hand_computed_log_assignment():
    scores = torch.tensor([[2.0, 0.0, -1.0], [0.5, 1.0, 0.0]])
    logits0, logits1 = torch.tensor([1.0, -2.0]), torch.tensor([0.0, 3.0, -1.0])
    s, z0, z1 = scores.double(), logits0.double(), logits1.double()
    block = (torch.log_softmax(s, 1) + torch.log_softmax(s, 0)
             + torch.nn.functional.logsigmoid(z0)[:, None]
             + torch.nn.functional.logsigmoid(z1)[None, :])
    expected = torch.zeros(3, 4, dtype=torch.float64)
    expected[:2, :3] = block
    expected[:2, 3] = torch.nn.functional.logsigmoid(-z0)
    expected[2, :3] = torch.nn.functional.logsigmoid(-z1)
    log_assignment, (matches0, matches1, scores0, scores1) = log_assignment_and_matches(
        scores, logits0, logits1, 0.1)
    torch.testing.assert_close(log_assignment.double(), expected, rtol=1e-6, atol=1e-6)
    # Row maxima: columns 0 and 1; column maxima: rows 0, 1, 1; P_00 = 0.25 > 0.1 > P_11 = 0.04.
    assert block.argmax(1).tolist() == [0, 1] and block.argmax(0).tolist() == [0, 1, 1]
    assert block[0, 0].exp() > 0.1 > block[1, 1].exp()
    assert matches0.tolist() == [0, -1] and matches1.tolist() == [0, -1, -1]
    torch.testing.assert_close(scores0, torch.tensor([block[0, 0].exp().item(), 0.0]))
    torch.testing.assert_close(scores1, torch.tensor([block[0, 0].exp().item(), 0.0, 0.0]))


def test_ties_take_the_first_row_and_column():
    """Identical rows (over all three threads) and three equal maxima per row, two in the
    kernel's first 64-column chunk and one beyond: torch's argmax picks column 5 and, in every
    column, row 0; only (0, 5) is mutual."""
    scores = torch.zeros(200, 130)
    scores[:, [5, 9, 100]] = 3.0
    logits0, logits1 = torch.zeros(200), torch.zeros(130)
    log_assignment, matches = log_assignment_and_matches(scores, logits0, logits1, 0.0)
    matches0, matches1, scores0, _ = matches
    assert matches0[0] == 5 and (matches0[1:] == -1).all()
    assert matches1[5] == 0 and (matches1[torch.arange(130) != 5] == -1).all()
    assert scores0[0] == log_assignment[0, 5].exp()
    assert_same((log_assignment, matches), reference(scores, logits0, logits1, 0.0))

    scores[:, 5] = 0.0  # the first maximum now sits in a later chunk than the second
    scores[:, 9] = 2.0
    _, (matches0, _, _, _) = log_assignment_and_matches(scores, logits0, logits1, 0.0)
    assert matches0[0] == 100


def test_threshold_is_strict_and_compared_in_float32():
    scores, logits0, logits1 = random_inputs(150, 140, scale=3.0, seed=5)
    _, (matches0, _, scores0, _) = log_assignment_and_matches(scores, logits0, logits1, 0.0)
    row = int(torch.nonzero(matches0 >= 0)[0])
    probability = scores0[row].item()  # exactly representable in float32
    below = torch.nextafter(scores0[row], torch.tensor(0.0)).item()
    _, (kept, _, _, _) = log_assignment_and_matches(scores, logits0, logits1, below)
    _, (at, _, _, _) = log_assignment_and_matches(scores, logits0, logits1, probability)
    # A double just above P rounds to P in float32, as torch compares it: still not kept.
    _, (rounded, _, _, _) = log_assignment_and_matches(scores, logits0, logits1,
                                                       probability * (1 + 1e-12))
    assert kept[row] == matches0[row] and at[row] == -1 and rounded[row] == -1


@pytest.mark.parametrize("n, m", [(0, 5), (5, 0), (0, 0)])
def test_empty_inputs_return_what_torch_returns(n, m):
    scores, logits0, logits1 = random_inputs(n, m, seed=6)
    (log_assignment, matches) = log_assignment_and_matches(scores, logits0, logits1, 0.1)
    expected, expected_matches = reference(scores, logits0, logits1, 0.1)
    assert torch.equal(log_assignment, expected)
    for got, want in zip(matches, expected_matches):
        assert got.dtype == want.dtype and torch.equal(got, want)


def test_non_contiguous_scores_are_accepted():
    scores, logits0, logits1 = random_inputs(160, 150, scale=3.0, seed=7)
    transposed = scores.T.contiguous().T
    assert_same(log_assignment_and_matches(transposed, logits0, logits1, 0.1),
                reference(scores, logits0, logits1, 0.1))


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, 1e38, -1e38])
@pytest.mark.parametrize("row", [0, 149])  # a block's first row, and the last thread's last
def test_non_finite_or_overflowing_scores_fall_back(value, row):
    scores, logits0, logits1 = random_inputs(150, 20, seed=8)
    scores[row, 3] = value
    assert log_assignment_and_matches(scores, logits0, logits1, 0.1) is None


def test_nan_logits_fall_back():
    scores, logits0, logits1 = random_inputs(10, 20, seed=9)
    assert log_assignment_and_matches(scores, logits0.clone().fill_(math.nan), logits1,
                                      0.1) is None
    logits1[19] = math.nan
    assert log_assignment_and_matches(scores, logits0, logits1, 0.1) is None


def test_unusable_inputs_fall_back(monkeypatch):
    scores, logits0, logits1 = random_inputs(10, 20, seed=10)
    assert log_assignment_and_matches(scores.double(), logits0.double(), logits1.double(),
                                      0.1) is None
    with torch.enable_grad():
        assert log_assignment_and_matches(scores.requires_grad_(), logits0, logits1,
                                          0.1) is None
    monkeypatch.setenv("DG_NATIVE", "0")
    assert log_assignment_and_matches(scores.detach(), logits0, logits1, 0.1) is None
    assert exp_nonpositive(torch.zeros(3)) is None


def test_mismatched_shapes_name_the_argument():
    scores, logits0, logits1 = random_inputs(10, 20, seed=11)
    with pytest.raises(ValueError, match="scores"):
        log_assignment_and_matches(scores[0], logits0, logits1, 0.1)
    with pytest.raises(ValueError, match="logits0"):
        log_assignment_and_matches(scores, logits0[:9], logits1, 0.1)
    with pytest.raises(ValueError, match="logits1"):
        log_assignment_and_matches(scores, logits0, logits1[None], 0.1)


def test_exp_is_accurate_on_the_float_range():
    values = torch.cat([torch.linspace(-87.0, 0.0, 1_000_001),
                        -87.0 * torch.rand(1_000_000, generator=torch.Generator().manual_seed(12))])
    result = exp_nonpositive(values).double()
    exact = torch.exp(values.double())
    assert ((result - exact).abs() / exact).max() < 1.2e-7  # 1 ulp at worst (8.3e-8 seen)
    torch_exp = torch.exp(values).double()
    assert ((result - torch_exp).abs() / torch_exp).max() < 2.5e-7
    assert exp_nonpositive(torch.tensor([0.0, -88.0, -1e30, -math.inf])).tolist() == [
        1.0, 0.0, 0.0, 0.0]


@pytest.mark.parametrize("n, m", [(1, 1), (130, 129), (257, 1000)])
def test_in_place_head_over_the_output_block_matches_torch(n, m):
    """S written into out[:N, :M] (row stride M + 1) becomes log P in place."""
    scores, logits0, logits1 = random_inputs(n, m, scale=3.0, seed=2)
    out = torch.full((n + 1, m + 1), float("nan"))
    out[:n, :m] = scores
    result = log_assignment_and_matches(out[:n, :m], logits0, logits1, 0.05, out=out)
    assert result[0].data_ptr() == out.data_ptr()
    assert_same(result, reference(scores, logits0, logits1, 0.05))


def test_in_place_fallback_leaves_the_scores_intact():
    scores, logits0, logits1 = random_inputs(20, 30, seed=3)
    scores[19, 29] = math.nan  # the last element: read after every other one
    out = torch.empty(21, 31)
    out[:20, :30] = scores
    assert log_assignment_and_matches(out[:20, :30], logits0, logits1, 0.1, out=out) is None
    assert torch.equal(out[:20, :30].isnan(), scores.isnan())
    assert torch.equal(out[:20, :30].nan_to_num(), scores.nan_to_num())


def test_out_of_the_wrong_shape_is_rejected():
    scores, logits0, logits1 = random_inputs(4, 5)
    with pytest.raises(ValueError, match=r"out must be a contiguous float32 \(5, 6\)"):
        log_assignment_and_matches(scores, logits0, logits1, 0.1, out=torch.empty(5, 5))
