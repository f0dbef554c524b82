"""dg_plugin.extract: SIFT through OpenCV, SuperPoint from local weights only."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

import dg_plugin
from dg_plugin.features import SuperPoint


def textured_image(width: int = 320, height: int = 240, seed: int = 0) -> np.ndarray:
    """Blurred noise with a few filled shapes: plenty of corners and blobs, (H, W) uint8."""
    rng = np.random.default_rng(seed)
    image = cv2.GaussianBlur(rng.integers(0, 256, (height, width)).astype(np.uint8), (0, 0), 2)
    for _ in range(12):
        centre = tuple(int(v) for v in rng.integers(20, [width - 20, height - 20]))
        cv2.circle(image, centre, int(rng.integers(5, 20)), int(rng.integers(0, 256)), -1)
    return image


def test_sift_keypoints_inside_image_and_rootsift_descriptors():
    image = textured_image()
    feats = dg_plugin.extract(image, features="sift", max_keypoints=300)
    keypoints, descriptors = feats["keypoints"], feats["descriptors"]
    assert 50 <= len(keypoints) <= 300
    assert keypoints.shape == (len(keypoints), 2) and descriptors.shape == (len(keypoints), 128)
    assert (keypoints >= 0).all() and (keypoints[:, 0] < 320).all() and (keypoints[:, 1] < 240).all()
    assert torch.equal(feats["image_size"], torch.tensor([320.0, 240.0]))
    # RootSIFT: sqrt of an L1-normalised non-negative vector has unit L2 norm.
    assert (descriptors >= 0).all()
    torch.testing.assert_close(descriptors.norm(dim=1), torch.ones(len(descriptors)))


def test_sift_keypoints_equal_opencv_on_the_same_image(tmp_path):
    image = textured_image(seed=1)
    path = tmp_path / "image.png"
    cv2.imwrite(str(path), image)
    feats = dg_plugin.extract(str(path), features="sift", max_keypoints=None, root_sift=False)
    keypoints, descriptors = cv2.SIFT_create().detectAndCompute(image, None)
    order = np.argsort([-kp.response for kp in keypoints], kind="stable")
    expected = np.array([kp.pt for kp in keypoints], np.float32)[order]
    np.testing.assert_array_equal(feats["keypoints"].numpy(), expected)
    np.testing.assert_array_equal(feats["descriptors"].numpy(), descriptors[order])


def test_superpoint_without_weights_names_the_argument():
    with pytest.raises(ValueError, match="`weights` argument"):
        dg_plugin.extract(textured_image(), features="superpoint")


def test_unknown_features_lists_valid_ones():
    with pytest.raises(ValueError, match="valid: sift, superpoint"):
        dg_plugin.extract(textured_image(), features="orb")


def test_superpoint_runs_from_a_local_state_dict(tmp_path):
    torch.manual_seed(0)
    network = SuperPoint()
    # A random network scores about 1/65 per pixel, above the default threshold 0.005.
    path = tmp_path / "superpoint_v1.pth"
    torch.save(network.state_dict(), path)
    feats = dg_plugin.extract(textured_image(), features="superpoint", weights=path,
                              max_keypoints=100)
    keypoints, descriptors = feats["keypoints"], feats["descriptors"]
    assert 0 < len(keypoints) <= 100 and descriptors.shape == (len(keypoints), 256)
    assert (keypoints >= 4).all() and (keypoints[:, 0] < 320 - 4).all()
    assert (keypoints[:, 1] < 240 - 4).all()
    torch.testing.assert_close(descriptors.norm(dim=1), torch.ones(len(descriptors)))


def test_superpoint_rejects_a_foreign_state_dict(tmp_path):
    path = tmp_path / "other.pth"
    torch.save({"encoder.weight": torch.zeros(3)}, path)
    with pytest.raises(ValueError, match="not a SuperPoint state dict"):
        dg_plugin.extract(textured_image(), features="superpoint", weights=path)
