"""The shipped release model ``dynamicglue-disk`` (docs/models/dynamicglue-disk.md): offline loading, stored
matches on a fixed real input, geometry of those matches, the preset's argument rules."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import (assert_reproduces_stored_matches, rectified_stereo_share,
                            stored_pair)
from dg_plugin import load_matcher, registry
from dg_plugin.models import dynamicglue as dg_module

FIXTURE = Path(__file__).parent / "fixtures" / "release" / "motorcycle_disk.npz"
MAX_SIZE_BYTES = 25 * 2**20


@pytest.fixture(scope="module")
def fixed_pair():
    return stored_pair(FIXTURE)


@pytest.fixture(scope="module")
def release():
    return load_matcher("dynamicglue-disk")


def test_shipped_files_are_in_the_package_and_small():
    folder = dg_module.shipped_folder("disk")
    weights = folder / "model.safetensors"
    assert folder.parent.name == "pretrained" and folder.parent.parent.name == "dg_plugin"
    assert 0 < weights.stat().st_size <= MAX_SIZE_BYTES


def test_release_architecture_comes_from_the_weights(release):
    model = release.matcher
    assert isinstance(model, dg_module.DynamicGlue)
    assert (model.descriptor_dim, model.n_layers, model.input_dim) == (128, 5, 128)
    assert model.weights == "disk"
    assert "dynamicglue-disk" in registry.list_matchers()


def test_release_reproduces_the_stored_matches(release, fixed_pair):
    assert_reproduces_stored_matches(release, fixed_pair)


def test_release_matches_follow_the_rectified_stereo_geometry(fixed_pair):
    # motorcycle_left / right are rectified: a correct match keeps its row and has a disparity
    # of 0-~90 px at this size (the stored matches are checked against the model above).
    data, _ = fixed_pair
    share = rectified_stereo_share(data)
    assert share > 0.9, share


def test_preset_arguments(fixed_pair):
    # an inference setting overrides the stored one: a higher threshold keeps a subset
    data, inputs = fixed_pair
    strict = load_matcher("dynamicglue-disk", filter_threshold=0.9)
    with torch.inference_mode():
        kept = strict(inputs)["matches0"].numpy()
    assert 0 < (kept >= 0).sum() < (data["matches0"] >= 0).sum()
    assert np.all(kept[kept >= 0] == data["matches0"][kept >= 0])
    # the architecture is fixed by the weights
    with pytest.raises(ValueError, match="descriptor_dim"):
        registry.get_matcher("dynamicglue-disk", descriptor_dim=256)
    with pytest.raises(ValueError, match="weights must be one of"):
        dg_module.DynamicGlue(weights="sift")


def test_missing_shipped_files_raise_naming_them(monkeypatch, tmp_path):
    monkeypatch.setattr(dg_module, "__file__", str(tmp_path / "models" / "dynamicglue.py"))
    with pytest.raises(FileNotFoundError, match="dynamicglue-disk.*config.json"):
        dg_module.shipped_folder("disk")


def test_readme_example_matches_two_images():
    # The README's "Release model" example, run as written: two real photographs, DISK, the
    # shipped model; its matches must follow the rectified stereo geometry.
    readme = (Path(__file__).parents[1] / "README.md").read_text()
    section = readme.split("<!-- release-example -->", 2)
    assert len(section) == 3, "README lost its <!-- release-example --> markers"
    code = section[1].split("```python", 1)[1].split("```", 1)[0]
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    out, feats0, feats1 = namespace["out"], namespace["feats0"], namespace["feats1"]
    matches = out["matches"].numpy()
    assert len(matches) > 50
    kp0 = feats0["keypoints"].numpy()[matches[:, 0]]
    kp1 = feats1["keypoints"].numpy()[matches[:, 1]]
    assert (np.abs(kp0[:, 1] - kp1[:, 1]) < 2.0).mean() > 0.9
