"""dg_plugin.load_matcher / PairMatcher: checkpoints, names, LightGlue layout, safe loading,
and examples/match_pair.py end to end."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import cv2
import lightning as L
import numpy as np
import pytest
import torch

import dg_plugin
from dg_plugin.api import ArchitectureMismatchError, UnsafeCheckpointError
from dg_plugin.batching import collate_pairs
from dg_plugin.lit_module import MatcherModule
from tests.conftest import ROOT

# SMALL_DG of conftest as constructor arguments; threshold 0 so a random-init model matches.
SMALL_DG_CONF = {"descriptor_dim": 32, "n_layers": 2, "num_heads": 2, "input_dim": 256,
                 "filter_threshold": 0.0}
IMAGE_SIZE = (640.0, 480.0)
K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])


def save_module_checkpoint(module: MatcherModule, path: Path) -> Path:
    """``trainer.save_checkpoint`` of an untrained module: the file a real run writes."""
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, accelerator="cpu", devices=1)
    trainer.strategy.connect(module)
    trainer.save_checkpoint(path)
    return path


@pytest.fixture(scope="session")
def dg_module_and_checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    module = MatcherModule("dynamicglue", dict(SMALL_DG_CONF)).eval()
    path = save_module_checkpoint(module, tmp_path_factory.mktemp("ckpt") / "last.ckpt")
    return module, path


def random_image(num_keypoints: int, generator: torch.Generator, descriptors=None,
                 timestamp: float = 0.0) -> dict:
    keypoints = torch.rand(num_keypoints, 2, generator=generator) * torch.tensor(IMAGE_SIZE)
    if descriptors is None:
        descriptors = torch.randn(num_keypoints, 256, generator=generator)
    return {"keypoints": keypoints, "descriptors": descriptors, "image_size": IMAGE_SIZE,
            "timestamp": timestamp, "K": K}


def random_pair(num0: int, num1: int, seed: int) -> dict:
    """Image 1 re-observes the first min(num0, num1) descriptors of image 0 with noise."""
    generator = torch.Generator().manual_seed(seed)
    image0 = random_image(num0, generator)
    shared = min(num0, num1)
    descriptors1 = torch.randn(num1, 256, generator=generator)
    descriptors1[:shared] = image0["descriptors"][:shared] + 0.2 * torch.randn(
        shared, 256, generator=generator)
    return {"image0": image0, "image1": random_image(num1, generator, descriptors1, 0.25)}


def to_flat(pair: dict) -> dict:
    """LightGlue layout -> the zoo's flat pair dict, written out independently of api.py."""
    flat = {}
    for side in "01":
        image = pair[f"image{side}"]
        flat[f"keypoints{side}"] = image["keypoints"]
        flat[f"descriptors{side}"] = image["descriptors"]
        flat[f"image_size{side}"] = torch.tensor(image["image_size"])
        flat[f"t{side}"] = torch.tensor(image["timestamp"], dtype=torch.float64)
        flat[f"K{side}"] = image["K"]
    return flat


def test_loaded_checkpoint_output_equals_original_module(dg_module_and_checkpoint):
    module, path = dg_module_and_checkpoint
    matcher = dg_plugin.load_matcher(path)
    assert not matcher.training and matcher.name == "dynamicglue"
    assert matcher.version == dg_plugin.__version__
    pair = random_pair(60, 50, seed=1)
    with torch.no_grad():
        expected = module.matcher(collate_pairs([to_flat(pair)]))
    out = matcher(pair)
    assert torch.equal(out["matches0"], expected["matches0"])
    assert torch.equal(out["matching_scores0"], expected["matching_scores0"])
    assert torch.equal(out["matches1"], expected["matches1"])
    matched = torch.nonzero(expected["matches0"] > -1).squeeze(1)
    assert len(matched) > 0
    assert torch.equal(out["matches"], torch.stack([matched, expected["matches0"][matched]], 1))
    assert torch.equal(out["scores"], expected["matching_scores0"][matched])


def test_batch_with_leading_dim_equals_per_pair(dg_module_and_checkpoint):
    matcher = dg_plugin.load_matcher(dg_module_and_checkpoint[1])
    pairs = [random_pair(25, 25, seed=s) for s in (2, 3, 4)]
    batch = {f"image{side}": {
        "keypoints": torch.stack([p[f"image{side}"]["keypoints"] for p in pairs]),
        "descriptors": torch.stack([p[f"image{side}"]["descriptors"] for p in pairs]),
        "image_size": IMAGE_SIZE,  # shared by every pair
        "timestamp": torch.tensor([p[f"image{side}"]["timestamp"] for p in pairs]),
        "K": K,
    } for side in "01"}
    out = matcher(batch)
    assert out["matches0"].shape == (3, 25) and out["matching_scores0"].shape == (3, 25)
    assert isinstance(out["matches"], list) and len(out["matches"]) == 3
    for b, pair in enumerate(pairs):
        single = matcher(pair)
        assert torch.equal(out["matches0"][b], single["matches0"])
        assert torch.equal(out["matches"][b], single["matches"])
        torch.testing.assert_close(out["matching_scores0"][b], single["matching_scores0"],
                                   rtol=1e-5, atol=1e-6)


def test_list_of_pairs_with_unequal_counts_equals_per_pair(dg_module_and_checkpoint):
    matcher = dg_plugin.load_matcher(dg_module_and_checkpoint[1])
    pairs = [random_pair(30, 45, seed=5), random_pair(55, 20, seed=6)]
    out = matcher(pairs)
    assert [len(m) for m in out["matches0"]] == [30, 55]
    assert [len(m) for m in out["matches1"]] == [45, 20]
    for b, pair in enumerate(pairs):
        single = matcher(pair)
        assert torch.equal(out["matches"][b], single["matches"])
        torch.testing.assert_close(out["scores"][b], single["scores"], rtol=1e-5, atol=1e-6)


def test_registry_name_builds_mnn_with_kwargs_and_matches_kornia():
    import kornia.feature as KF

    matcher = dg_plugin.load_matcher("mnn", normalize=False)
    assert not matcher.training and matcher.matcher.normalize is False
    pair = random_pair(50, 40, seed=7)
    out = matcher(pair)
    _, expected = KF.match_mnn(pair["image0"]["descriptors"], pair["image1"]["descriptors"])
    expected = expected[expected[:, 0].argsort()]
    assert torch.equal(out["matches"], expected.long())


def test_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match=r"valid names: .*dynamicglue.*mnn"):
        dg_plugin.load_matcher("no_such_matcher")


class _WritesMarker:
    """Unpickling this object runs ``open(marker, "w")``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('pwned')",))


def _pickled_globals(path) -> set[tuple[str, str]]:
    """(module, name) of every global a torch.save file's pickle would import, read statically."""
    import pickletools
    import zipfile

    found, strings = set(), []
    with zipfile.ZipFile(path) as archive:
        data = archive.read(next(n for n in archive.namelist() if n.endswith("data.pkl")))
    for opcode, arg, _ in pickletools.genops(data):
        if opcode.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
            strings.append(arg)
        elif opcode.name == "STACK_GLOBAL":
            found.add((strings[-2], strings[-1]))
        elif opcode.name == "GLOBAL":
            found.add(tuple(arg.split(" ", 1)))
    return found


def test_malicious_pickle_is_refused_and_never_runs(dg_module_and_checkpoint, tmp_path):
    checkpoint = torch.load(dg_module_and_checkpoint[1], weights_only=True)
    marker = tmp_path / "marker.txt"
    checkpoint["matcher_conf"] = _WritesMarker(marker)
    path = tmp_path / "evil.ckpt"
    torch.save(checkpoint, path)
    with pytest.raises(UnsafeCheckpointError, match="refusing to load"):
        dg_plugin.load_matcher(path)
    assert not marker.exists()
    # Control, without running it: the file's pickle really calls builtins.exec on unpickling.
    # (pickle protocol 2 spells the module __builtin__)
    assert {("builtins", "exec"), ("__builtin__", "exec")} & _pickled_globals(path)


def test_mismatched_architecture_names_keys_and_shapes(dg_module_and_checkpoint, tmp_path):
    checkpoint = torch.load(dg_module_and_checkpoint[1], weights_only=True)
    checkpoint["matcher_conf"] = {**checkpoint["matcher_conf"], "descriptor_dim": 64,
                                  "n_layers": 3}
    path = tmp_path / "mismatch.ckpt"
    torch.save(checkpoint, path)
    with pytest.raises(ArchitectureMismatchError) as error:
        dg_plugin.load_matcher(path)
    message = str(error.value)
    assert "missing keys: cross_layers.2." in message
    assert "shape mismatches: input_projection.weight: weights (32, 256) vs model (64, 256)" \
        in message
    assert "'descriptor_dim': 64" in message


def test_override_of_architecture_kwarg_is_a_named_mismatch(dg_module_and_checkpoint):
    with pytest.raises(ArchitectureMismatchError, match=r"unexpected keys: cross_layers\.1\."):
        dg_plugin.load_matcher(dg_module_and_checkpoint[1], n_layers=1)


def test_import_is_lazy():
    code = ("import sys, dg_plugin; assert 'torch' not in sys.modules, 'torch imported'; "
            "assert 'cv2' not in sys.modules; dg_plugin.load_matcher; "
            "assert 'torch' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


# examples/match_pair.py ------------------------------------------------------------------------

def rotation_angle_deg(R: np.ndarray) -> float:
    return float(np.rad2deg(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def render_street_pair(folder: Path, gap: int = 3) -> tuple[Path, Path, np.ndarray, np.ndarray,
                                                           np.ndarray, tuple[float, float]]:
    """Frames 0 and ``gap`` of a rendered street (dg_plugin.sim: moving cars, pedestrians) as
    PNGs, with the ground-truth ``X_cam1 = R X_cam0 + t``, ``K`` and the timestamps."""
    from dg_plugin.sim import StreetConfig, render_sequence

    sequence = render_sequence(StreetConfig(seed=0, num_frames=gap + 1, image_size=(640, 320)))
    frame0, frame1 = sequence.frame(0), sequence.frame(gap)
    T_1_0 = np.linalg.inv(frame1.T_world_cam) @ frame0.T_world_cam
    paths = folder / "frame0.png", folder / "frame1.png"
    for path, frame in zip(paths, (frame0, frame1)):
        cv2.imwrite(str(path), frame.image_left)
    return (paths[0], paths[1], T_1_0[:3, :3], T_1_0[:3, 3], sequence.K,
            (frame0.timestamp, frame1.timestamp))


def test_match_pair_example_recovers_the_pose_of_street_frames(tmp_path):
    path0, path1, R, t, K, (t0, t1) = render_street_pair(tmp_path)
    spec = importlib.util.spec_from_file_location("match_pair", ROOT / "examples" / "match_pair.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    out = tmp_path / "matches.png"
    result = example.main([str(path0), str(path1), "--K",
                           f"{K[0, 0]},{K[1, 1]},{K[0, 2]},{K[1, 2]}", "--matcher", "mnn",
                           "--t0", str(t0), "--t1", str(t1), "--out", str(out)])
    assert result["inliers"].sum() >= 100
    assert rotation_angle_deg(result["R"].T @ R) < 0.5
    assert np.dot(result["t"], t / np.linalg.norm(t)) > np.cos(np.deg2rad(2.0))
    picture = cv2.imread(str(out))
    assert picture is not None and picture.shape == (320, 1280, 3)


# The committed tiny model (tools/fixtures/make_tiny_model.py) ------------------------------------------

TINY = ROOT / "tests" / "fixtures" / "tiny_dynamicglue"


def test_committed_tiny_model_still_loads_and_gives_its_matches():
    """Fails when a change breaks models exported by an earlier version (format or function)."""
    from safetensors.torch import load_file

    assert sum(path.stat().st_size for path in TINY.iterdir()) < 1_000_000
    matcher = dg_plugin.load_matcher(TINY)
    assert matcher.name == "dynamicglue" and matcher.version == "0.1.0"
    inputs, expected = load_file(str(TINY / "fixed_input.safetensors")), load_file(
        str(TINY / "expected.safetensors"))
    pair = {f"image{side}": {"keypoints": inputs[f"keypoints{side}"],
                             "descriptors": inputs[f"descriptors{side}"],
                             "image_size": inputs[f"image_size{side}"],
                             "timestamp": inputs[f"t{side}"], "K": inputs[f"K{side}"]}
            for side in "01"}
    out = matcher(pair)
    assert torch.equal(out["matches0"], expected["matches0"])
    assert torch.equal(out["matches1"], expected["matches1"])
    torch.testing.assert_close(out["matching_scores0"], expected["matching_scores0"], rtol=0,
                               atol=1e-5)
    # The stored matches are a trained model's: most of them are labelled correct.
    matched = expected["matches0"] > -1
    assert int(matched.sum()) >= 20
    correct = (expected["matches0"] == inputs["gt_matches0"]) & matched
    assert int(correct.sum()) >= 0.7 * int(matched.sum())
