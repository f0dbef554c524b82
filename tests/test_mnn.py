import numpy as np
import pytest
import torch

from dg_plugin.batching import collate_pairs
from dg_plugin.models.mnn import MutualNearestNeighbor


def _brute_force_mnn(d0: np.ndarray, d1: np.ndarray, ratio: float | None) -> set[tuple[int, int]]:
    dist = np.linalg.norm(d0[:, None] - d1[None], axis=-1)
    out = set()
    for i in range(len(d0)):
        j = int(dist[i].argmin())
        if int(dist[:, j].argmin()) != i:
            continue
        if ratio is not None:
            second0 = np.sort(dist[i])[1]
            second1 = np.sort(dist[:, j])[1]
            if dist[i, j] / second0 > ratio or dist[i, j] / second1 > ratio:
                continue
        out.add((i, j))
    return out


@pytest.mark.parametrize("ratio", [None, 0.9])
def test_mnn_equals_brute_force(ratio):
    g = torch.Generator().manual_seed(0)
    d0 = torch.nn.functional.normalize(torch.randn(40, 8, generator=g), dim=-1)
    d1 = torch.nn.functional.normalize(torch.randn(30, 8, generator=g), dim=-1)
    pair = {"keypoints0": torch.rand(40, 2), "keypoints1": torch.rand(30, 2),
            "descriptors0": d0, "descriptors1": d1}
    out = MutualNearestNeighbor(ratio_threshold=ratio)(pair)
    got = {(i, int(j)) for i, j in enumerate(out["matches0"]) if j >= 0}
    assert got == _brute_force_mnn(d0.numpy(), d1.numpy(), ratio)
    assert len(got) > 0
    for i, j in got:
        assert out["matches1"][j] == i
        expected_score = float(d0[i] @ d1[j])  # cosine similarity of unit vectors
        assert out["matching_scores0"][i] == pytest.approx(expected_score, abs=1e-5)


def test_mnn_batched_uses_local_indices_and_handles_empty_pairs():
    d = torch.nn.functional.normalize(torch.randn(6, 8), dim=-1)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    full = {"keypoints0": torch.rand(6, 2), "keypoints1": torch.rand(6, 2),
            "descriptors0": d, "descriptors1": d[perm]}
    empty = {"keypoints0": torch.zeros(0, 2), "keypoints1": torch.rand(6, 2),
             "descriptors0": torch.zeros(0, 8), "descriptors1": d}
    out = MutualNearestNeighbor()(collate_pairs([empty, full]))
    assert out["matches0"].shape == (6,) and out["matches1"].shape == (12,)
    assert (out["matches1"][:6] == -1).all()
    # descriptors1[k] = d[perm[k]], so keypoint i of image 0 matches k with perm[k] = i
    assert out["matches0"].tolist() == torch.argsort(perm).tolist()
