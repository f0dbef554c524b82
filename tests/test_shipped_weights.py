"""Every shipped weights folder records its revision and sha256, and a file that differs from
them is refused by every loading path, with the file's name."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest

import dg_plugin
from dg_plugin.models import dynamicglue as dg_module
from dg_plugin.weights import WeightsIntegrityError

PRETRAINED = Path(dg_plugin.__file__).parent / "pretrained"
SHIPPED = sorted(p for p in PRETRAINED.iterdir() if (p / "config.json").is_file())


def test_there_are_shipped_folders():
    assert "dynamicglue-disk" in [p.name for p in SHIPPED]


@pytest.mark.parametrize("folder", SHIPPED, ids=lambda p: p.name)
def test_shipped_config_records_a_revision_and_the_weights_sha256(folder):
    config = json.loads((folder / "config.json").read_text())
    assert str(config.get("revision", "")).startswith("v"), "config.json needs a revision (v<N>)"
    digest = hashlib.sha256((folder / "model.safetensors").read_bytes()).hexdigest()
    assert config.get("sha256") == digest


@pytest.fixture
def shipped_copy(tmp_path) -> Path:
    folder = tmp_path / "dynamicglue-disk"
    shutil.copytree(PRETRAINED / "dynamicglue-disk", folder)
    return folder


def flip_one_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01  # inside the tensor data: still a valid safetensors file
    path.write_bytes(bytes(data))


def test_a_flipped_byte_is_refused_naming_the_file_and_the_sha256(shipped_copy):
    weights = shipped_copy / "model.safetensors"
    flip_one_byte(weights)
    with pytest.raises(WeightsIntegrityError, match=rf"{weights}: sha256 [0-9a-f]{{64}} differs"):
        dg_plugin.load_matcher(shipped_copy)


def test_a_truncated_file_is_refused_naming_the_file(shipped_copy):
    weights = shipped_copy / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100_000])
    with pytest.raises(WeightsIntegrityError, match=rf"{weights}: sha256 .* differs"):
        dg_plugin.load_matcher(shipped_copy)


def test_a_truncated_file_without_a_recorded_sha256_is_refused_naming_the_file(shipped_copy):
    # an export of another tool may not record sha256: the parse error still names the file
    config_path = shipped_copy / "config.json"
    config = json.loads(config_path.read_text())
    del config["sha256"]
    config_path.write_text(json.dumps(config))
    weights = shipped_copy / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100_000])
    with pytest.raises(WeightsIntegrityError,
                       match=rf"{weights} is not a readable safetensors file"):
        dg_plugin.load_matcher(shipped_copy)


def test_a_malformed_recorded_sha256_is_a_named_error(shipped_copy):
    config_path = shipped_copy / "config.json"
    config = json.loads(config_path.read_text())
    config["sha256"] = "abc"
    config_path.write_text(json.dumps(config))
    with pytest.raises(ValueError, match=r"config.json: sha256 must be 64 lowercase hex"):
        dg_plugin.load_matcher(shipped_copy)


def test_the_zoo_name_checks_the_same_file(shipped_copy, monkeypatch):
    # load_matcher("dynamicglue-disk") builds DynamicGlue(weights="disk"), which reads the
    # shipped folder itself: the same check applies there
    flip_one_byte(shipped_copy / "model.safetensors")
    monkeypatch.setattr(dg_module, "shipped_folder", lambda weights: shipped_copy)
    with pytest.raises(WeightsIntegrityError, match="sha256 .* differs"):
        dg_plugin.load_matcher("dynamicglue-disk")


def test_the_untouched_copy_loads_and_matches_the_shipped_weights(shipped_copy):
    copy = dg_plugin.load_matcher(shipped_copy).matcher.state_dict()
    shipped = dg_plugin.load_matcher("dynamicglue-disk").matcher.state_dict()
    assert copy.keys() == shipped.keys()
    assert all(copy[key].equal(shipped[key]) for key in copy)


def test_export_records_the_sha256_of_what_it_wrote_and_the_revision(tmp_path):
    from dg_plugin.export import export_matcher

    out = export_matcher(dg_plugin.load_matcher("dynamicglue-disk"), tmp_path / "out",
                         revision="v9")
    config = json.loads((out / "config.json").read_text())
    assert config["revision"] == "v9"
    assert config["sha256"] == hashlib.sha256((out / "model.safetensors").read_bytes()).hexdigest()
