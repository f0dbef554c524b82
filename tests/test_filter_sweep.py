"""tools/analysis/filter_sweep.py: the offline filter against a brute-force one and the model's own."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dg_plugin.batching import collate_pairs
from dg_plugin.models.dynamicglue import log_assignment_matrix
from tests.test_dynamicglue import small_model, synthetic_pair


@pytest.fixture()
def tool(load_tool):
    return load_tool("filter_sweep")


def _brute_force(P: np.ndarray, s0: np.ndarray, s1: np.ndarray, t: float, m: float):
    out = np.full(P.shape[0], -1)
    for i in range(P.shape[0]):
        j = int(np.argmax(P[i]))
        if int(np.argmax(P[:, j])) == i and P[i, j] > t and (m == 0 or s0[i] * s1[j] > m):
            out[i] = j
    return out


def test_filter_equals_a_brute_force_mutual_max_with_both_thresholds(tool):
    generator = torch.Generator().manual_seed(3)
    scores = torch.randn(40, 35, generator=generator) * 4
    logits0 = torch.randn(40, generator=generator) * 2
    logits1 = torch.randn(35, generator=generator) * 2
    la = log_assignment_matrix(scores, logits0, logits1)
    s0, s1 = torch.sigmoid(logits0), torch.sigmoid(logits1)
    P = la[:-1, :-1].exp().numpy()
    seen = set()
    for t in (0.0, 0.1, 0.3):
        for m in (0.0, 0.3, 0.6, 0.9):
            got = tool.filter_matches(la, s0, s1, t, m).numpy()
            np.testing.assert_array_equal(got, _brute_force(P, s0.numpy(), s1.numpy(), t, m))
            seen.add(int((got >= 0).sum()))
    assert len(seen) > 3   # the grid does change the matches


def test_plain_filter_reproduces_the_models_matches_at_its_threshold(tool):
    batch = collate_pairs([synthetic_pair(60, 50, seed=s) for s in range(2)])
    counts = []
    for threshold in (0.0, 0.005):
        model = small_model(filter_threshold=threshold)
        with torch.no_grad():
            pred = model(batch)
        n0 = batch["ptr0"].diff().tolist()
        n1 = batch["ptr1"].diff().tolist()
        got = [tool.filter_matches(la, a0, a1, threshold)
               for la, a0, a1 in zip(pred["log_assignment"], pred["matchability0"].split(n0),
                                     pred["matchability1"].split(n1))]
        assert torch.equal(torch.cat(got), pred["matches0"])
        counts.append(int((pred["matches0"] >= 0).sum()))
    assert counts[0] > counts[1] > 0   # (an untrained model's P are small)


def test_bad_shapes_and_thresholds_are_named(tool):
    la = torch.zeros(4, 3)
    with pytest.raises(ValueError, match=r"matchability0/1 must have shapes \(3,\) / \(2,\)"):
        tool.filter_matches(la, torch.ones(2), torch.ones(2), 0.1)
    with pytest.raises(ValueError, match="matchability_threshold must be a probability"):
        tool.filter_matches(la, torch.ones(3), torch.ones(2), 0.1, 1.5)
    with pytest.raises(SystemExit):
        tool.main(["--thresholds", "0.1,x"])
    with pytest.raises(SystemExit):
        tool.main(["--data", "test"])


def test_table_uses_tune_thresholds_columns(tool):
    text = tool.table("homography", {(0.1, 0.5): {"h_auc@3": 0.4321, "h_auc@5": 0.5,
                                                  "precision": 0.9, "num_matches": 12.0,
                                                  "num_correct": 10.0}})
    assert text.splitlines()[0] == "| t | m | H-AUC@3 | H-AUC@5 | P | matches | correct |"
    assert text.splitlines()[2] == "| 0.1 | 0.5 | 43.21 | 50.00 | 90.00 | 12 | 10 |"
