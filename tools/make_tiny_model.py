"""Build the tiny DynamicGlue committed in ``tests/fixtures/tiny_dynamicglue/`` (the format test).

::

    python tools/make_tiny_model.py [--out tests/fixtures/tiny_dynamicglue] [--steps 150]

A DynamicGlue of width 16 (2 layers, 2 heads, k = 6, 32-D input descriptors) is initialised
from a fixed seed and trained for ``--steps`` Adam steps, one synthetic pair
(:mod:`dg_plugin.synthetic`, ``data=points`` scaled down) per step, then written with
:func:`dg_plugin.export.export_matcher` (``model.safetensors`` + ``config.json``). Beside it go
``fixed_input.safetensors``, a test pair never trained on (keypoints, descriptors, K,
timestamps, labels), and ``expected.safetensors``, this model's ``matches0``,
``matching_scores0``, ``matches1`` and ``matching_scores1`` on it.

``tests/test_api.py`` loads the folder with ``dg_plugin.load_matcher`` and checks these
matches, so a change to the model, the config or the loader that breaks old exported models
fails the tests. Rerun this script only for a deliberate format change (and say so).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Sequence

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dg_plugin.api import PairMatcher  # noqa: E402
from dg_plugin.batching import collate_pairs  # noqa: E402
from dg_plugin.export import export_matcher  # noqa: E402
from dg_plugin.io import write_atomic  # noqa: E402
from dg_plugin.models.dynamicglue import DynamicGlue  # noqa: E402
from dg_plugin.synthetic import SceneConfig, generate_pair  # noqa: E402

TINY_CONF = {"descriptor_dim": 16, "input_dim": 32, "n_layers": 2, "num_heads": 2,
             "k_self": 6, "k_cross": 6, "filter_threshold": 0.1}
# Less descriptor noise than data=points, so that a few steps give mostly correct matches.
SCENE = SceneConfig(num_points=80, descriptor_dim=32, stereo_fraction=0.0, descriptor_noise=0.6)
SEED = 0
INPUT_KEYS = ("keypoints0", "keypoints1", "descriptors0", "descriptors1", "image_size0",
              "image_size1", "K0", "K1", "t0", "t1", "gt_matches0", "gt_matches1")
OUTPUT_KEYS = ("matches0", "matching_scores0", "matches1", "matching_scores1")


def train_tiny(steps: int) -> DynamicGlue:
    """The tiny model after ``steps`` Adam steps on synthetic pairs (deterministic on CPU)."""
    torch.manual_seed(SEED)
    model = DynamicGlue(**TINY_CONF)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    model.train()
    for step in range(steps):
        batch = collate_pairs([generate_pair(SEED, "train", step, SCENE)])
        loss, _ = model.loss(model(batch), batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model.eval()


def fixed_input() -> dict[str, torch.Tensor]:
    pair = generate_pair(SEED, "test", 0, SCENE)
    return {key: pair[key].contiguous() for key in INPUT_KEYS}


def main(argv: Sequence[str] | None = None) -> Path:
    from safetensors.torch import save

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default=str(ROOT / "tests" / "fixtures" / "tiny_dynamicglue"))
    parser.add_argument("--steps", type=int, default=150)
    args = parser.parse_args(argv)

    model = train_tiny(args.steps)
    out = export_matcher(PairMatcher(model, "dynamicglue", dict(TINY_CONF)), args.out)
    inputs = fixed_input()
    with torch.no_grad():
        pred = model(collate_pairs([dict(inputs)]))
    expected = {key: pred[key].contiguous() for key in OUTPUT_KEYS}
    write_atomic(out / "fixed_input.safetensors", save(inputs))
    write_atomic(out / "expected.safetensors", save(expected))
    matched = expected["matches0"] > -1
    correct = (expected["matches0"] == inputs["gt_matches0"]) & matched
    summary = {"steps": args.steps, "matches": int(matched.sum()),
               "correct": int(correct.sum()),
               "labelled_matches": int((inputs["gt_matches0"] > -1).sum())}
    print(json.dumps(summary))
    return out


if __name__ == "__main__":
    main()
