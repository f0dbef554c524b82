"""Keypoints and descriptors for the matchers: SIFT (OpenCV) and SuperPoint (local weights).

``extract(image)`` returns a dict that is one ``image0`` / ``image1`` entry of
:class:`dg_plugin.api.PairMatcher`'s input (add ``timestamp`` and ``K``)::

    feats0 = dg_plugin.extract(image0, features="sift", max_keypoints=2048)
    out = matcher({"image0": {**feats0, "timestamp": 0.0}, "image1": {...}})

SuperPoint is the MagicLeap architecture (DeTone et al., 2018) with the layer names of its
released ``superpoint_v1.pth``; weights are read from a local file only, never downloaded.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

FEATURES = ("sift", "superpoint")


def to_gray_uint8(image: Any) -> np.ndarray:
    """An image path, ``(H, W[, 3])`` array (RGB) or ``([1|3,] H, W)`` tensor -> ``(H, W)`` uint8.

    Float images are taken to be in [0, 1].
    """
    import cv2

    if isinstance(image, (str, Path)):
        gray = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise FileNotFoundError(f"could not read an image from {image}")
        return gray
    if isinstance(image, Tensor):
        array = image.detach().cpu()
        if array.dim() == 3:  # channels first
            array = array.permute(1, 2, 0)
        array = array.numpy()
    else:
        array = np.asarray(image)
    if array.ndim == 3 and array.shape[-1] == 1:
        array = array[..., 0]
    if array.ndim == 3 and array.shape[-1] in (3, 4):
        array = array[..., :3]
        if array.dtype != np.uint8:
            array = np.clip(array * 255.0, 0, 255).astype(np.uint8)
        return cv2.cvtColor(np.ascontiguousarray(array), cv2.COLOR_RGB2GRAY)
    if array.ndim != 2:
        raise ValueError(f"image must be (H, W), (H, W, 3) or (3, H, W), got shape {array.shape}")
    if array.dtype != np.uint8:
        array = np.clip(array * 255.0, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(array)


# SIFT -----------------------------------------------------------------------------------------

def extract_sift(gray: np.ndarray, max_keypoints: int | None = 2048,
                 root_sift: bool = True) -> dict[str, Tensor]:
    """OpenCV SIFT on a ``(H, W)`` uint8 image; RootSIFT (Arandjelovic & Zisserman) optional."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=max_keypoints or 0)
    keypoints, descriptors = sift.detectAndCompute(gray, None)
    if descriptors is None or len(keypoints) == 0:
        descriptors = np.zeros((0, 128), np.float32)
        keypoints = []
    responses = np.array([kp.response for kp in keypoints], np.float32)
    order = np.argsort(-responses, kind="stable")[:max_keypoints or None]
    points = np.array([kp.pt for kp in keypoints], np.float32).reshape(-1, 2)[order]
    descriptors = descriptors.astype(np.float32)[order]
    if root_sift:
        descriptors = descriptors / np.maximum(np.abs(descriptors).sum(1, keepdims=True), 1e-8)
        descriptors = np.sqrt(descriptors)
    return {"keypoints": torch.from_numpy(points),
            "descriptors": torch.from_numpy(np.ascontiguousarray(descriptors)),
            "keypoint_scores": torch.from_numpy(responses[order])}


# SuperPoint -----------------------------------------------------------------------------------

def _nms(scores: Tensor, radius: int) -> Tensor:
    """Keep the local maxima of ``scores (H, W)`` within ``radius`` (SuperGlue's fast NMS)."""
    def max_pool(x: Tensor) -> Tensor:
        return F.max_pool2d(x, kernel_size=radius * 2 + 1, stride=1, padding=radius)

    scores = scores[None, None]
    zeros = torch.zeros_like(scores)
    max_mask = scores == max_pool(scores)
    for _ in range(2):
        supp_mask = max_pool(max_mask.float()) > 0
        supp_scores = torch.where(supp_mask, zeros, scores)
        new_max_mask = supp_scores == max_pool(supp_scores)
        max_mask = max_mask | (new_max_mask & (~supp_mask))
    return torch.where(max_mask, scores, zeros)[0, 0]


class SuperPoint(nn.Module):
    """SuperPoint detector and descriptor; layer names match MagicLeap's ``superpoint_v1.pth``.

    Args:
        nms_radius: non-maximum suppression radius in pixels.
        detection_threshold: minimum keypoint score.
        remove_borders: drop keypoints this close (pixels) to the border.
    """

    def __init__(self, nms_radius: int = 4, detection_threshold: float = 0.005,
                 remove_borders: int = 4) -> None:
        super().__init__()
        self.nms_radius = nms_radius
        self.detection_threshold = detection_threshold
        self.remove_borders = remove_borders
        c1, c2, c3, c4, c5 = 64, 64, 128, 128, 256
        self.relu = nn.ReLU(inplace=True)
        self.pool = nn.MaxPool2d(kernel_size=2, stride=2)
        self.conv1a = nn.Conv2d(1, c1, 3, padding=1)
        self.conv1b = nn.Conv2d(c1, c1, 3, padding=1)
        self.conv2a = nn.Conv2d(c1, c2, 3, padding=1)
        self.conv2b = nn.Conv2d(c2, c2, 3, padding=1)
        self.conv3a = nn.Conv2d(c2, c3, 3, padding=1)
        self.conv3b = nn.Conv2d(c3, c3, 3, padding=1)
        self.conv4a = nn.Conv2d(c3, c4, 3, padding=1)
        self.conv4b = nn.Conv2d(c4, c4, 3, padding=1)
        self.convPa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convPb = nn.Conv2d(c5, 65, 1)
        self.convDa = nn.Conv2d(c4, c5, 3, padding=1)
        self.convDb = nn.Conv2d(c5, 256, 1)

    @torch.no_grad()
    def forward(self, image: Tensor, max_keypoints: int | None = None) -> dict[str, Tensor]:
        """``image (1, 1, H, W)`` in [0, 1] -> ``keypoints (N, 2)`` (x, y) pixels,
        ``descriptors (N, 256)`` unit length and ``keypoint_scores (N,)``."""
        x = self.relu(self.conv1a(image))
        x = self.pool(self.relu(self.conv1b(x)))
        x = self.relu(self.conv2a(x))
        x = self.pool(self.relu(self.conv2b(x)))
        x = self.relu(self.conv3a(x))
        x = self.pool(self.relu(self.conv3b(x)))
        x = self.relu(self.conv4a(x))
        x = self.relu(self.conv4b(x))

        scores = F.softmax(self.convPb(self.relu(self.convPa(x))), 1)[:, :-1]
        _, _, h, w = scores.shape
        scores = scores[0].permute(1, 2, 0).reshape(h, w, 8, 8)
        scores = scores.permute(0, 2, 1, 3).reshape(h * 8, w * 8)
        scores = _nms(scores, self.nms_radius)
        if self.remove_borders:
            border = self.remove_borders
            scores[:border], scores[-border:] = 0, 0
            scores[:, :border], scores[:, -border:] = 0, 0
        rows, cols = torch.nonzero(scores > self.detection_threshold, as_tuple=True)
        point_scores = scores[rows, cols]
        if max_keypoints is not None and len(point_scores) > max_keypoints:
            point_scores, top = point_scores.topk(max_keypoints)
            rows, cols = rows[top], cols[top]
        keypoints = torch.stack([cols, rows], 1).float()

        descriptor_map = F.normalize(self.convDb(self.relu(self.convDa(x))), dim=1)
        # Sample at the keypoints (SuperGlue's convention: cell centres of the 1/8 map).
        cell = 8
        grid = keypoints - cell / 2 + 0.5
        grid = grid / grid.new_tensor([w * cell - cell / 2 - 0.5, h * cell - cell / 2 - 0.5])
        grid = (grid * 2 - 1)[None, None]
        descriptors = F.grid_sample(descriptor_map, grid, mode="bilinear", align_corners=True)
        descriptors = F.normalize(descriptors[0, :, 0].T, dim=1)
        return {"keypoints": keypoints, "descriptors": descriptors,
                "keypoint_scores": point_scores}


def load_superpoint(weights: str | Path, device: str | torch.device = "cpu",
                    **kwargs: Any) -> SuperPoint:
    """A :class:`SuperPoint` with weights from a local ``.pth`` / ``.safetensors`` file.

    ``.pth`` files are read with ``torch.load(weights_only=True)``.
    """
    path = Path(weights)
    if not path.is_file():
        raise FileNotFoundError(f"SuperPoint weights {path} do not exist")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state_dict = load_file(str(path))
    else:
        from dg_plugin.api import load_checkpoint

        state_dict = load_checkpoint(path)
    model = SuperPoint(**kwargs)
    missing, unexpected = model.load_state_dict(state_dict, strict=False)
    if missing or unexpected:
        raise ValueError(f"{path} is not a SuperPoint state dict: missing keys {missing}, "
                         f"unexpected keys {unexpected}")
    return model.to(device).eval()


# Entry point ----------------------------------------------------------------------------------

def extract(image: Any, features: str = "sift", max_keypoints: int | None = 2048,
            weights: str | Path | None = None, root_sift: bool = True,
            device: str | torch.device = "cpu") -> dict[str, Tensor]:
    """Keypoints and descriptors of one image, ready for :func:`dg_plugin.load_matcher`.

    Args:
        image: a file path, an ``(H, W)`` / ``(H, W, 3)`` RGB array, or a ``([C,] H, W)`` tensor;
            floats in [0, 1].
        features: ``"sift"`` (OpenCV, 128-D) or ``"superpoint"`` (256-D, needs ``weights``).
        max_keypoints: keep at most this many, strongest first; None keeps all.
        weights: local SuperPoint weights file (``superpoint_v1.pth`` layout); never downloaded.
        root_sift: SIFT only: RootSIFT descriptors (L1-normalise, square root).
        device: SuperPoint only: where the network runs.

    Returns:
        ``keypoints (N, 2)`` float (x, y) pixels, ``descriptors (N, D)``,
        ``keypoint_scores (N,)`` and ``image_size (2,)`` = (W, H).
    """
    if features not in FEATURES:
        raise ValueError(f"unknown features {features!r}; valid: {', '.join(FEATURES)}")
    gray = to_gray_uint8(image)
    if features == "sift":
        out = extract_sift(gray, max_keypoints, root_sift=root_sift)
    else:
        if weights is None:
            raise ValueError("features='superpoint' needs the `weights` argument: a local path "
                             "to SuperPoint weights (e.g. superpoint_v1.pth); dg_plugin never "
                             "downloads weights")
        model = load_superpoint(weights, device=device)
        tensor = torch.from_numpy(gray).float().div(255.0)[None, None].to(device)
        out = {key: value.cpu() for key, value in model(tensor, max_keypoints).items()}
    out["image_size"] = torch.tensor([gray.shape[1], gray.shape[0]], dtype=torch.float32)
    return out
