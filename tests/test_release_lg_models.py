"""The shipped DynamicGlue-LG models, ``dynamicglue-lg-disk`` and ``dynamicglue-xfeat``
(docs/models/): offline loading of the weights file, stored matches on a fixed real input,
their geometry, the preset's rules, a corrupted file refused."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import (assert_reproduces_stored_matches, rectified_stereo_share,
                            stored_pair)
from dg_plugin import load_matcher, registry
from dg_plugin.models import dynamicglue_lg as lg_module

FIXTURES = Path(__file__).parent / "fixtures" / "release"
MAX_SIZE_BYTES = 25 * 2**20
# name -> (fixture, (descriptor_dim, n_layers, input_dim), dtype of the file, the smallest
# share of stored matches on the stereo geometry). XFeat v2 has 91% there (v1 84%), the
# authors' LighterGlue 92% on the same keypoints.
MODELS = {"dynamicglue-lg-disk": ("motorcycle_disk_lg.npz", (256, 9, 128), "float16", 0.9),
          "dynamicglue-xfeat": ("motorcycle_xfeat.npz", (96, 6, 64), "float32", 0.88)}


@pytest.fixture(scope="module", params=sorted(MODELS))
def name(request):
    return request.param


@pytest.fixture(scope="module")
def fixed_pair(name):
    return stored_pair(FIXTURES / MODELS[name][0])


@pytest.fixture(scope="module")
def release(name):
    return load_matcher(name)


def test_shipped_files_are_in_the_package_small_and_recorded(name):
    folder = lg_module.shipped_folder(name)
    weights = folder / "model.safetensors"
    assert folder.parent.name == "pretrained" and folder.parent.parent.name == "dg_plugin"
    assert 0 < weights.stat().st_size <= MAX_SIZE_BYTES
    config = json.loads((folder / "config.json").read_text())
    assert config["matcher"] == "dynamicglue_lg"
    assert config.get("weights_dtype", "float32") == MODELS[name][2]
    assert config["revision"] and len(config["sha256"]) == 64


def test_architecture_and_graphs_come_from_the_weights(release, name):
    model = release.matcher
    assert isinstance(model, lg_module.DynamicGlueLG)
    assert (model.descriptor_dim, model.n_layers, model.input_dim) == MODELS[name][1]
    assert model.weights == name
    assert next(model.parameters()).dtype == torch.float32  # float16 file, float32 model
    assert name in registry.list_matchers()


def test_reproduces_the_stored_matches(release, fixed_pair):
    assert_reproduces_stored_matches(release, fixed_pair)


def test_matches_follow_the_rectified_stereo_geometry(fixed_pair, name):
    data, _ = fixed_pair
    share = rectified_stereo_share(data)
    assert share > MODELS[name][3], share


def test_preset_arguments(fixed_pair, name):
    data, inputs = fixed_pair
    strict = load_matcher(name, filter_threshold=0.9)
    with torch.inference_mode():
        kept = strict(inputs)["matches0"].numpy()
    assert 0 < (kept >= 0).sum() < (data["matches0"] >= 0).sum()
    assert np.all(kept[kept >= 0] == data["matches0"][kept >= 0])
    with pytest.raises(ValueError, match="k_self"):
        registry.get_matcher(name, k_self=5)


def test_a_flipped_byte_is_refused(tmp_path, name):
    import shutil

    from dg_plugin.weights import WeightsIntegrityError

    folder = tmp_path / "copy"
    shutil.copytree(lg_module.shipped_folder(name), folder)
    weights = folder / "model.safetensors"
    content = bytearray(weights.read_bytes())
    content[len(content) // 2] ^= 0x01
    weights.write_bytes(bytes(content))
    with pytest.raises(WeightsIntegrityError, match="model.safetensors.*sha256"):
        load_matcher(folder)


@pytest.mark.parametrize("config", ["dynamicglue_disk", "dynamicglue_lg_disk", "dynamicglue_xfeat"])
def test_the_hydra_preset_runs_at_the_shipped_operating_point(config):
    """conf/model/<preset>.yaml passes its inference settings to the shipped weights, so its
    filter_threshold must be the one recorded with them (else eval.py / vo.py / the release
    gates would score another operating point than load_matcher's)."""
    import yaml

    root = Path(__file__).resolve().parents[1]
    conf = yaml.safe_load((root / "conf" / "model" / f"{config}.yaml").read_text())
    shipped = json.loads((root / "dg_plugin" / "pretrained" / conf["matcher"] / "config.json")
                         .read_text())
    assert conf["matcher_conf"]["filter_threshold"] == shipped["matcher_conf"]["filter_threshold"]
