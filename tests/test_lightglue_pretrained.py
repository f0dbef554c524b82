"""LightGlue with the authors' weights: equal to kornia's LightGlue loaded the reference's way on
real DISK / XFeat keypoints, correct matches on a warped photograph, the zoo names, the configs
and the eval.py / vo.py gates."""

from __future__ import annotations

import copy
import socket
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import torch

import dg_plugin
from dg_plugin import registry
from dg_plugin import weights as shipped
from dg_plugin.models.lightglue import (ARCHITECTURE_FIELDS, PRETRAINED, LightGlue,
                                       load_pretrained_state_dict)

# A moderate homography: ~5 deg rotation, 0.9 scale, shear and a little perspective.
HOMOGRAPHY = np.array([[0.9, 0.08, 30.0], [-0.06, 0.95, 20.0], [2e-4, 1e-4, 1.0]])
NUM_KEYPOINTS = 512
FULL = {"depth_confidence": -1.0, "width_confidence": -1.0}
SHIPPED = {"disk": {"depth_confidence": 0.95, "width_confidence": 0.99},
           "aliked": {"depth_confidence": 0.95, "width_confidence": 0.99},
           "xfeat": {"depth_confidence": -1.0, "width_confidence": 0.95}}
PEER_FILES = {"disk": "lightglue-disk", "aliked": "lightglue-aliked", "xfeat": "lighterglue-xfeat"}


@pytest.fixture(scope="module")
def real_pair():
    """skimage's astronaut (512 x 512) and its warp by HOMOGRAPHY: DISK and XFeat features,
    512 keypoints each, from kornia's extractors with the shipped weights."""
    import kornia.feature as KF
    import skimage.data

    image = skimage.data.astronaut()
    warped = cv2.warpPerspective(image, HOMOGRAPHY, image.shape[1::-1])
    images = torch.from_numpy(np.stack([image, warped])).permute(0, 3, 1, 2).float() / 255
    disk = KF.DISK().eval()
    disk.load_state_dict(shipped.load_weights("disk")["extractor"])
    xfeat = KF.XFeat(top_k=NUM_KEYPOINTS).eval()
    xfeat.net.load_state_dict(shipped.load_weights("xfeat"))
    with torch.no_grad():
        disk0, disk1 = disk(images, n=NUM_KEYPOINTS, pad_if_not_divisible=True)
        xfeat0, xfeat1 = xfeat.detectAndCompute(images)
    size = torch.tensor([float(image.shape[1]), float(image.shape[0])])

    def pair(keypoints0, descriptors0, keypoints1, descriptors1):
        return {"keypoints0": keypoints0, "descriptors0": descriptors0,
                "keypoints1": keypoints1, "descriptors1": descriptors1,
                "image_size0": size, "image_size1": size}

    return {"disk": pair(disk0.keypoints, disk0.descriptors, disk1.keypoints, disk1.descriptors),
            "xfeat": pair(xfeat0["keypoints"], xfeat0["descriptors"], xfeat1["keypoints"],
                          xfeat1["descriptors"])}


def kornia_lightglue(features: str, monkeypatch):
    """``kornia.feature.LightGlue(features)`` loading the shipped file where it would download
    (any network access fails)."""
    import kornia.feature.lightglue as kornia_lightglue_module

    def no_network(*args, **kwargs):
        raise AssertionError("kornia LightGlue tried to reach the network")

    def shipped_file(url, file_name=None, **kwargs):
        return torch.load(shipped.weights_path(PEER_FILES[features]), weights_only=True)

    monkeypatch.setattr(socket.socket, "connect", no_network)
    monkeypatch.setattr(kornia_lightglue_module, "load_state_dict_from_url", shipped_file)
    return kornia_lightglue_module.LightGlue(features, flash=False, mp=False).eval()


def kornia_inputs(pair):
    return {f"image{side}": {"keypoints": pair[f"keypoints{side}"][None],
                             "descriptors": pair[f"descriptors{side}"][None],
                             "image_size": pair[f"image_size{side}"][None]} for side in "01"}


def set_adaptivity(ours, peer, depth_confidence, width_confidence):
    ours.depth_confidence = peer.conf.depth_confidence = depth_confidence
    ours.width_confidence = peer.conf.width_confidence = width_confidence


def correct_matches(pred, pair) -> tuple[int, int]:
    """(matches, matches within 3 px of the HOMOGRAPHY-projected keypoint)."""
    matched = pred["matches0"] >= 0
    if not matched.any():
        return 0, 0
    projected = cv2.perspectiveTransform(
        pair["keypoints0"][matched].double().numpy()[None], HOMOGRAPHY)[0]
    found = pair["keypoints1"][pred["matches0"][matched]].double().numpy()
    return int(matched.sum()), int((np.linalg.norm(projected - found, axis=1) < 3.0).sum())


@pytest.fixture(scope="module")
def pretrained():
    """``pretrained(weights)``: one eval-mode LightGlue per weights, with the shipped settings."""
    models: dict[str, LightGlue] = {}

    def build(weights: str) -> LightGlue:
        if weights not in models:
            models[weights] = LightGlue(weights=weights).eval()
        return models[weights]

    return build


def assert_equal_to_kornia(ours, peer, pair, mode, compare_log_assignment):
    set_adaptivity(ours, peer, **mode)
    with torch.no_grad():
        expected = peer(kornia_inputs(pair))
        pred = ours(pair)
    stop = int(expected["stop"])
    assert pred["stop"].tolist() == [stop]
    assert torch.equal(pred["layers0"], expected["prune0"][0])
    assert torch.equal(pred["layers1"], expected["prune1"][0])
    assert torch.equal(pred["matches0"], expected["matches0"][0])
    assert torch.equal(pred["matches1"], expected["matches1"][0])
    assert (pred["matches0"] >= 0).sum() > 100
    if mode is FULL:
        assert stop == ours.n_layers and (pred["layers0"] == ours.n_layers).all()
    else:  # the shipped settings prune on this pair (DISK / ALIKED: and stop early)
        assert (pred["layers0"] < stop).any() and (pred["layers1"] < stop).any()
        assert stop < ours.n_layers or mode["depth_confidence"] < 0
    if compare_log_assignment:
        # Kornia's log assignment covers the points it kept (all of them in full mode).
        kept0, kept1 = pred["layers0"] == stop, pred["layers1"] == stop
        rows = torch.cat([kept0.nonzero().squeeze(1), torch.tensor([kept0.numel()])])
        cols = torch.cat([kept1.nonzero().squeeze(1), torch.tensor([kept1.numel()])])
        torch.testing.assert_close(pred["log_assignment"][0][rows][:, cols],
                                   expected["log_assignment"][0], atol=1e-4, rtol=0)
        assert torch.isneginf(pred["log_assignment"][0][:-1, :-1][~kept0]).all()


@pytest.mark.parametrize("weights, features", [
    ("disk", "disk"), ("xfeat", "xfeat"),
    # ALIKED's LightGlue on DISK features (both 128-d): a check of the matcher; its layout is
    # DISK's architecture with the current key names, which XFeat's file covers already.
    pytest.param("aliked", "disk", marks=pytest.mark.slow)])
def test_pretrained_equals_kornia_lightglue_on_real_keypoints(weights, features, real_pair,
                                                               pretrained, monkeypatch):
    peer = kornia_lightglue(weights, monkeypatch)
    ours = pretrained(weights)
    assert {key: getattr(ours, key) for key in SHIPPED[weights]} == SHIPPED[weights]
    pair = real_pair[features]
    # float32, the dtype in use: the same decisions (stop, pruning, matches) as kornia's.
    assert_equal_to_kornia(ours, peer, pair, SHIPPED[weights], compare_log_assignment=False)
    # float64: the same numbers, which float32 cannot show (kornia's own float32 log
    # assignment is up to 2e-2 off its float64 one on this pair).
    ours, peer = copy.deepcopy(ours).double(), peer.double()
    pair = {key: value.double() for key, value in pair.items()}
    for mode in (FULL, SHIPPED[weights]):
        assert_equal_to_kornia(ours, peer, pair, mode, compare_log_assignment=True)


@pytest.mark.parametrize("weights, features, min_correct", [("disk", "disk", 200),
                                                             ("xfeat", "xfeat", 100)])
def test_pretrained_finds_correct_matches_and_random_init_does_not(weights, features,
                                                                   min_correct, real_pair,
                                                                   pretrained):
    pair = real_pair[features]
    with torch.no_grad():
        found, correct = correct_matches(pretrained(weights)(pair), pair)
        torch.manual_seed(0)
        architecture = {key: getattr(PRETRAINED[weights], key) for key in ARCHITECTURE_FIELDS}
        random_init = LightGlue(**architecture).eval()
        random_found, random_correct = correct_matches(random_init(pair), pair)
    assert correct > min_correct and correct / found > 0.8, (found, correct)
    # (With filter_threshold=0 a random model returns the descriptors' mutual nearest
    # neighbours, which are good for DISK: the weights show in the confidence of the matches.)
    assert random_correct < 0.1 * correct, (random_found, random_correct)


def test_architecture_that_contradicts_the_weights_is_named():
    with pytest.raises(ValueError, match=r"descriptor_dim=256 contradicts the pretrained "
                                         r"weights 'xfeat', which have descriptor_dim=96"):
        LightGlue(weights="xfeat", descriptor_dim=256)
    with pytest.raises(ValueError, match=r"input_dim=256 contradicts .*'disk'.*input_dim=128"):
        LightGlue(weights="disk", input_dim=256)
    with pytest.raises(ValueError, match=r"unknown pretrained LightGlue weights 'sift'.*disk, "
                                         r"aliked, xfeat"):
        LightGlue(weights="sift")


def test_settings_given_win_and_repeated_architecture_is_accepted():
    model = LightGlue(weights="xfeat", input_dim=64, n_layers=6, filter_threshold=0.2, **FULL)
    assert (model.depth_confidence, model.width_confidence, model.filter_threshold) == \
        (-1.0, -1.0, 0.2)
    assert (model.input_dim, model.descriptor_dim, model.n_layers, model.num_heads) == \
        (64, 96, 6, 1)
    for key, value in load_pretrained_state_dict("xfeat").items():
        assert torch.equal(model.state_dict()[key], value), key


def test_zoo_names_load_the_authors_weights_offline(monkeypatch):
    def no_network(*args, **kwargs):
        raise AssertionError("tried to reach the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    assert {"lightglue-disk", "lightglue-aliked", "lighterglue-xfeat"} <= \
        set(registry.list_matchers())
    xfeat = dg_plugin.load_matcher("lighterglue-xfeat", depth_confidence=-1, width_confidence=-1)
    assert not xfeat.training and not xfeat.matcher.training
    assert (xfeat.name, xfeat.conf) == ("lightglue", {"weights": "xfeat", "depth_confidence": -1,
                                                      "width_confidence": -1})
    assert (xfeat.matcher.depth_confidence, xfeat.matcher.width_confidence) == (-1, -1)
    assert xfeat.descriptor_dim == 64
    projections = {}
    for name in ("lightglue-disk", "lightglue-aliked"):
        matcher = dg_plugin.load_matcher(name)
        assert matcher.matcher.weights == name.split("-")[1] and matcher.descriptor_dim == 128
        projections[name] = matcher.matcher.input_projection.weight
        expected = load_pretrained_state_dict(name.split("-")[1])["input_projection.weight"]
        assert torch.equal(projections[name], expected)
    assert not torch.equal(projections["lightglue-disk"], projections["lightglue-aliked"])
    with pytest.raises(ValueError, match="'lightglue-disk' is 'lightglue' with weights='disk'"):
        dg_plugin.load_matcher("lightglue-disk", weights="aliked")


def test_checkpoint_of_a_fine_tuned_pretrained_model_loads_its_own_weights(tmp_path):
    from dg_plugin.lit_module import MatcherModule
    from tests.test_api import save_module_checkpoint

    module = MatcherModule("lightglue", {"weights": "xfeat", "input_dim": 64})
    with torch.no_grad():  # "fine-tuned": no longer the authors' weights
        module.matcher.heads[-1].projection.weight.add_(0.5)
    path = save_module_checkpoint(module, tmp_path / "last.ckpt")
    loaded = dg_plugin.load_matcher(path)
    assert loaded.conf["weights"] == "xfeat"
    for key, value in module.matcher.state_dict().items():
        assert torch.equal(loaded.matcher.state_dict()[key], value), key


def test_truncated_weights_file_is_refused_with_its_name(tmp_path, monkeypatch):
    entry = shipped.WEIGHTS["lighterglue-xfeat"]
    copy_path = tmp_path / entry.path
    copy_path.parent.mkdir(parents=True)
    with shipped.weights_path("lighterglue-xfeat").open("rb") as source, \
            copy_path.open("wb") as target:
        target.write(source.read(4096))
    installed = SimpleNamespace(version=entry.version,
                                locate_file=lambda relative: tmp_path / relative)
    monkeypatch.setattr(shipped.metadata, "distribution", lambda name: installed)
    with pytest.raises(shipped.WeightsNotFoundError,
                       match=rf"{copy_path}.* 4096 bytes .*truncated"):
        LightGlue(weights="xfeat")


def test_configs_fine_tune_from_the_weights_and_eval_vo_accept_them(tmp_path):
    import hydra

    from dg_plugin.runs import load_module
    from tests.conftest import compose_config, compose_train
    from tests.test_vo_script import compose_vo
    from dg_plugin.vo.run import build_matcher

    cfg = compose_train(["model=lightglue_pretrained", "data=street", "features=disk"], tmp_path)
    assert cfg.model.matcher_conf.input_dim == 128 and 1e-5 <= cfg.model.optimizer.lr <= 1e-4
    module = hydra.utils.instantiate(cfg.model)
    assert module.matcher.weights == "disk" and module.matcher.training  # fine-tunes
    disk_projection = load_pretrained_state_dict("disk")["input_projection.weight"]
    assert torch.equal(module.matcher.input_projection.weight, disk_projection)

    cfg = compose_config("eval", ["model=lighterglue_pretrained", "features=xfeat", "data=points",
                                  "data.descriptor_dim=64"], tmp_path / "eval")
    module = load_module(cfg, None)  # no ckpt_path: the authors' weights
    assert module.matcher.weights == "xfeat" and getattr(module, "checkpoint_path", None) is None
    matcher, checkpoint = build_matcher(
        compose_vo(["model=lighterglue_pretrained", "features=xfeat"], tmp_path / "vo"),
        "lighterglue_pretrained")
    assert checkpoint is None and matcher.matcher.weights == "xfeat"
    with pytest.raises(ValueError, match="learned matcher"):  # random init is still refused
        load_module(compose_config("eval", ["model=lightglue", "data=points"], tmp_path / "e2"),
                    None)
