import torch

from dg_plugin.batching import collate_pairs, ensure_batched, split_pairs


def _pair(n: int, m: int, seed: int) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"keypoints0": torch.rand(n, 2, generator=g), "keypoints1": torch.rand(m, 2, generator=g),
            "descriptors0": torch.rand(n, 4, generator=g), "descriptors1": torch.rand(m, 4, generator=g),
            "gt_matches0": torch.full((n,), -1), "gt_matches1": torch.full((m,), -1),
            "K0": torch.eye(3) * seed, "t0": torch.tensor(float(seed)), "name": f"pair{seed}"}


def test_collate_concatenates_keypoints_and_stacks_pair_tensors():
    pairs = [_pair(3, 5, 1), _pair(0, 2, 2), _pair(4, 1, 3)]
    batch = collate_pairs(pairs)
    assert batch["keypoints0"].shape == (7, 2) and batch["keypoints1"].shape == (8, 2)
    assert batch["ptr0"].tolist() == [0, 3, 3, 7] and batch["ptr1"].tolist() == [0, 5, 7, 8]
    assert batch["batch0"].tolist() == [0, 0, 0, 2, 2, 2, 2]
    assert batch["K0"].shape == (3, 3, 3) and batch["t0"].tolist() == [1.0, 2.0, 3.0]
    assert batch["name"] == ["pair1", "pair2", "pair3"] and batch["num_pairs"] == 3


def test_split_pairs_inverts_collate():
    pairs = [_pair(3, 5, 1), _pair(0, 2, 2), _pair(4, 1, 3)]
    for original, restored in zip(pairs, split_pairs(collate_pairs(pairs))):
        for key, value in original.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(value, restored[key]), key
            else:
                assert value == restored[key]


def test_ensure_batched_wraps_a_single_pair_once():
    batch = ensure_batched(_pair(3, 5, 1))
    assert batch["ptr0"].tolist() == [0, 3]
    assert ensure_batched(batch) is batch
