"""Keypoints and descriptors for the matchers: SIFT (OpenCV), SuperPoint (local weights) and the
learned DISK, ALIKED and XFeat (kornia's networks with the authors' shipped weights).

``extract(image)`` returns a dict that is one ``image0`` / ``image1`` entry of
:class:`dg_plugin.api.PairMatcher`'s input (add ``timestamp`` and ``K``)::

    feats0 = dg_plugin.extract(image0, features="sift", max_keypoints=2048)
    out = matcher({"image0": {**feats0, "timestamp": 0.0}, "image1": {...}})

SuperPoint is the MagicLeap architecture (DeTone et al., 2018) with the layer names of its
released ``superpoint_v1.pth``; weights are read from a local file only, never downloaded.

DISK, ALIKED and XFeat are kornia's classes (``kornia.feature.DISK``, ``ALIKED``, ``XFeat``)
loaded with the authors' weights from the wheels that :mod:`dg_plugin.weights` locates and
checks (never imported, never downloaded). Each network is built once per process and
configuration (:func:`load_network`), since the datamodules call :func:`extract` per frame;
:func:`extract_batch` runs same-sized images through it in one forward on a GPU.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

FEATURES = ("sift", "superpoint", "disk", "aliked", "xfeat")
# The networks of kornia.feature with the authors' weights (dg_plugin.weights), RGB input.
LEARNED_FEATURES = ("disk", "aliked", "xfeat")
ALIKED_MODELS = ("aliked-n16", "aliked-n16rot", "aliked-n32", "aliked-t16")
# Descriptor size of each extractor (ALIKED: of aliked-n16 / n16rot / n32; aliked-t16 gives 64).
DESCRIPTOR_DIMS = {"sift": 128, "superpoint": 256, "disk": 128, "aliked": 128, "xfeat": 64}
# Defaults of the learned extractors' options when extract() gets None.
DEFAULT_DETECTION_THRESHOLD = {"disk": 0.0, "aliked": 0.2, "xfeat": 0.05}
DEFAULT_NMS_WINDOW = 5          # DISK, kornia's default
DEFAULT_NMS_RADIUS = 2          # ALIKED, kornia's default
DEFAULT_ALIKED_MODEL = "aliked-n16"


def _as_channels_last(image: Any) -> np.ndarray:
    """An array, or a ``([C,] H, W)`` tensor moved to the CPU as ``(H, W[, C])``."""
    if isinstance(image, Tensor):
        array = image.detach().cpu()
        if array.dim() == 3:  # channels first
            array = array.permute(1, 2, 0)
        return array.numpy()
    return np.asarray(image)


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
    array = _as_channels_last(image)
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


def to_rgb_float(image: Any) -> np.ndarray:
    """An image path, ``(H, W[, 3])`` array (RGB) or ``([1|3,] H, W)`` tensor -> ``(H, W, 3)``
    float32 RGB in [0, 1]; a grey image is replicated to three channels.

    uint8 images are divided by 255; other images are taken to be in [0, 1] (clipped).
    """
    import cv2

    if isinstance(image, (str, Path)):
        bgr = cv2.imread(str(image), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"could not read an image from {image}")
        array = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    else:
        array = _as_channels_last(image)
    if array.ndim == 3 and array.shape[-1] in (3, 4):
        array = array[..., :3]
    elif array.ndim == 3 and array.shape[-1] == 1:
        array = np.repeat(array, 3, axis=-1)
    elif array.ndim == 2:
        array = np.repeat(array[..., None], 3, axis=-1)
    else:
        raise ValueError(f"image must be (H, W), (H, W, 3) or (3, H, W), got shape {array.shape}")
    if array.dtype == np.uint8:
        return np.ascontiguousarray(array.astype(np.float32) / 255.0)
    return np.ascontiguousarray(np.clip(array.astype(np.float32), 0.0, 1.0))


def resize_longer_side(image: np.ndarray,
                       size: int | None) -> tuple[np.ndarray, tuple[float, float]]:
    """Resize ``image (H, W[, C])`` so that its longer side has ``size`` pixels (OpenCV area
    interpolation; None keeps it) -> the image and the ``(W / w, H / h)`` factors back.

    A keypoint ``(x, y)`` of the resized image lies at ``((x + 0.5) W / w - 0.5, ...)`` of the
    original (pixel centres map onto pixel centres).
    """
    import cv2

    height, width = image.shape[:2]
    if size is None or max(height, width) == size:
        return image, (1.0, 1.0)
    scale = size / max(height, width)
    new_width, new_height = max(1, round(width * scale)), max(1, round(height * scale))
    resized = cv2.resize(image, (new_width, new_height), interpolation=cv2.INTER_AREA)
    return resized, (width / new_width, height / new_height)


def _rescale_keypoints(keypoints: Tensor, factors: tuple[float, float]) -> Tensor:
    """Keypoints ``(N, 2)`` of a resized image -> the original image's pixels (centre to centre)."""
    if factors == (1.0, 1.0):
        return keypoints
    return (keypoints + 0.5) * keypoints.new_tensor(factors) - 0.5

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


# Learned: DISK, ALIKED, XFeat (kornia) --------------------------------------------------------

@dataclass(frozen=True)
class LearnedOptions:
    """The checked options of a learned extractor (see :func:`extract` for their meaning)."""

    features: str
    max_keypoints: int | None
    detection_threshold: float
    device: str
    nms_window: int = DEFAULT_NMS_WINDOW
    model_name: str = DEFAULT_ALIKED_MODEL
    nms_radius: int = DEFAULT_NMS_RADIUS

    @property
    def network_config(self) -> tuple[tuple[str, Any], ...]:
        """What the network itself is built with; DISK and XFeat take the rest per call."""
        if self.features == "aliked":
            return (("model_name", self.model_name), ("max_num_keypoints", self.max_keypoints),
                    ("detection_threshold", self.detection_threshold),
                    ("nms_radius", self.nms_radius))
        return ()


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _check_device(device: str | torch.device) -> str:
    """``device`` as a string, ``cpu`` or ``cuda[:index]``; a CUDA device needs CUDA."""
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError):
        parsed = None
    if parsed is None or parsed.type not in ("cpu", "cuda"):
        raise ValueError(f"device {device!r} is not valid; valid: cpu | cuda (or cuda:<index>)")
    if parsed.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asks for CUDA, which this PyTorch build or machine "
                         f"does not have; valid here: cpu")
    return str(parsed)


def _check_resize(resize: Any) -> int | None:
    if resize is not None and (not _is_int(resize) or resize < 1):
        raise ValueError(f"resize must be null (keep the size) or a positive number of pixels "
                         f"for the longer side, got {resize!r}")
    return None if resize is None else int(resize)


def learned_options(features: str, max_keypoints: int | None = 2048,
                    detection_threshold: float | None = None,
                    device: str | torch.device = "cpu", nms_window: int | None = None,
                    model_name: str | None = None,
                    nms_radius: int | None = None) -> LearnedOptions:
    """Check the options of learned extractor ``features`` and fill in its defaults.

    Raises:
        ValueError: an option out of range or given to an extractor that has no such option;
            the message names the option and its valid values.
    """
    if features not in LEARNED_FEATURES:
        raise ValueError(f"unknown learned features {features!r}; valid: "
                         f"{', '.join(LEARNED_FEATURES)}")
    if max_keypoints is not None and (not _is_int(max_keypoints) or max_keypoints < 1):
        raise ValueError(f"max_keypoints must be a positive integer or null (keep all), got "
                         f"{max_keypoints!r}")
    for option, value, owner in (("nms_window", nms_window, "disk"),
                                 ("model_name", model_name, "aliked"),
                                 ("nms_radius", nms_radius, "aliked")):
        if value is not None and features != owner:
            raise ValueError(f"{option} is an option of features={owner!r} only, not of "
                             f"{features!r}")
    if detection_threshold is None:
        detection_threshold = DEFAULT_DETECTION_THRESHOLD[features]
    if isinstance(detection_threshold, bool) or not isinstance(
            detection_threshold, (int, float, np.floating, np.integer)) \
            or not math.isfinite(detection_threshold):
        raise ValueError(f"detection_threshold must be a finite number, got "
                         f"{detection_threshold!r}")
    detection_threshold = float(detection_threshold)
    if features == "xfeat" and not 0.0 <= detection_threshold < 1.0:
        raise ValueError(f"detection_threshold for xfeat is a heatmap probability: valid values "
                         f"are 0 <= detection_threshold < 1, got {detection_threshold}")
    if features == "aliked" and detection_threshold <= 0 and max_keypoints is None:
        raise ValueError("aliked with detection_threshold <= 0 keeps the max_keypoints strongest "
                         "maxima (top-k mode): set max_keypoints, or a detection_threshold > 0")
    nms_window = DEFAULT_NMS_WINDOW if nms_window is None else nms_window
    if not _is_int(nms_window) or nms_window < 1 or nms_window % 2 == 0:
        raise ValueError(f"nms_window must be an odd positive integer (pixels; 5 is DISK's "
                         f"default), got {nms_window!r}")
    model_name = DEFAULT_ALIKED_MODEL if model_name is None else model_name
    if model_name not in ALIKED_MODELS:
        raise ValueError(f"model_name {model_name!r} is not an ALIKED model; valid: "
                         f"{', '.join(ALIKED_MODELS)}")
    nms_radius = DEFAULT_NMS_RADIUS if nms_radius is None else nms_radius
    if not _is_int(nms_radius) or nms_radius < 1:
        raise ValueError(f"nms_radius must be a positive integer (pixels; 2 is ALIKED's "
                         f"default), got {nms_radius!r}")
    return LearnedOptions(features, None if max_keypoints is None else int(max_keypoints),
                          detection_threshold, _check_device(device), int(nms_window),
                          model_name, int(nms_radius))


@functools.lru_cache(maxsize=8)
def _cached_network(features: str, network_config: tuple[tuple[str, Any], ...],
                    device: str) -> nn.Module:
    from kornia.feature import DISK, XFeat
    from kornia.feature.aliked import ALIKED

    from dg_plugin.weights import load_weights

    config = dict(network_config)
    if features == "disk":
        model: nn.Module = DISK()
        model.load_state_dict(load_weights("disk")["extractor"])
    elif features == "aliked":
        model = ALIKED(**config)
        model.load_state_dict(load_weights(config["model_name"]))
    else:
        model = XFeat()
        model.net.load_state_dict(load_weights("xfeat"))
    return model.to(device).eval()


def load_network(options: LearnedOptions) -> nn.Module:
    """kornia's network for ``options`` with the authors' weights, in eval mode.

    Built once per process for each (features, network configuration, device): later calls
    return the same module.

    Raises:
        dg_plugin.weights.WeightsNotFoundError: the weights package is not installed, or its
            file is not the recorded one (the message names the file and the install command).
    """
    return _cached_network(options.features, options.network_config, options.device)


def _strongest_first(keypoints: Tensor, descriptors: Tensor, scores: Tensor,
                     max_keypoints: int | None) -> dict[str, Tensor]:
    """Sort by score (stable: ties keep the network's order), keep ``max_keypoints``, and move
    the result to the CPU as float32 (a copy, so no inference tensor escapes)."""
    order = torch.sort(scores, descending=True, stable=True).indices[:max_keypoints]
    return {"keypoints": keypoints[order].float().cpu().clone(),
            "descriptors": descriptors[order].float().cpu().clone(),
            "keypoint_scores": scores[order].float().cpu().clone()}


def _run_network(model: nn.Module, images: Tensor, options: LearnedOptions) -> list[dict]:
    """``images (B, 3, H, W)`` RGB in [0, 1] on the network's device -> one dict per image."""
    n = options.max_keypoints
    with torch.inference_mode():
        if options.features == "disk":
            feats = model(images, n=n, window_size=options.nms_window,
                          score_threshold=options.detection_threshold, pad_if_not_divisible=True)
            found = [(f.keypoints, f.descriptors, f.detection_scores) for f in feats]
        elif options.features == "aliked":
            found = [(f.keypoints, f.descriptors, f.keypoint_scores) for f in model(images)]
        else:
            height, width = images.shape[-2:]
            feats = model.detectAndCompute(images, top_k=n or height * width,
                                           detection_threshold=options.detection_threshold)
            found = [(f["keypoints"], f["descriptors"], f["scores"]) for f in feats]
    return [_strongest_first(*parts, n) for parts in found]


def _no_keypoints(options: LearnedOptions, image_size: Tensor) -> dict[str, Tensor]:
    dim = 64 if options.features == "aliked" and options.model_name == "aliked-t16" \
        else DESCRIPTOR_DIMS[options.features]
    return {"keypoints": torch.zeros(0, 2), "descriptors": torch.zeros(0, dim),
            "keypoint_scores": torch.zeros(0), "image_size": image_size}


def _prepare(image: Any, resize: int | None) -> tuple[np.ndarray, tuple[float, float], Tensor]:
    """RGB float image resized for detection, the factors back, and the original (W, H)."""
    rgb = to_rgb_float(image)
    size = torch.tensor([rgb.shape[1], rgb.shape[0]], dtype=torch.float32)
    resized, factors = resize_longer_side(rgb, resize)
    return resized, factors, size


def _extract_learned(images: Sequence[Any], options: LearnedOptions, resize: int | None,
                     batch_size: int) -> list[dict[str, Tensor]]:
    """Learned features of ``images``; those of equal (resized) size go through the network
    ``batch_size`` at a time."""
    model = load_network(options)
    prepared = [_prepare(image, resize) for image in images]
    results: list[dict[str, Tensor]] = [{} for _ in images]
    groups: dict[tuple[int, int], list[int]] = {}
    for index, (array, _, size) in enumerate(prepared):
        if array.size == 0 or array.min() == array.max():
            # A blank frame has nothing to detect; the networks' zero padding would still
            # answer with a few maxima along the border.
            results[index] = _no_keypoints(options, size)
        else:
            groups.setdefault(array.shape[:2], []).append(index)
    for indices in groups.values():
        for start in range(0, len(indices), batch_size):
            chunk = indices[start:start + batch_size]
            batch = torch.from_numpy(np.stack([prepared[i][0] for i in chunk]))
            batch = batch.permute(0, 3, 1, 2).contiguous().to(options.device)
            for i, out in zip(chunk, _run_network(model, batch, options)):
                _, factors, size = prepared[i]
                out["keypoints"] = _rescale_keypoints(out["keypoints"], factors)
                out["image_size"] = size
                results[i] = out
    return results


# Entry point ----------------------------------------------------------------------------------

def extract(image: Any, features: str = "sift", max_keypoints: int | None = 2048,
            weights: str | Path | None = None, root_sift: bool = True,
            device: str | torch.device = "cpu", detection_threshold: float | None = None,
            resize: int | None = None, nms_window: int | None = None,
            model_name: str | None = None, nms_radius: int | None = None) -> dict[str, Tensor]:
    """Keypoints and descriptors of one image, ready for :func:`dg_plugin.load_matcher`.

    Args:
        image: a file path, an ``(H, W)`` / ``(H, W, 3)`` RGB array, or a ``([C,] H, W)`` tensor;
            floats in [0, 1]. SIFT and SuperPoint see it grey; DISK, ALIKED and XFeat see RGB
            (a grey image replicated to three channels).
        features: ``"sift"`` (OpenCV, 128-D), ``"superpoint"`` (256-D, needs ``weights``),
            ``"disk"`` (128-D), ``"aliked"`` (128-D; 64-D for ``aliked-t16``) or ``"xfeat"``
            (64-D); the last three are kornia's networks with the authors' weights from the
            installed wheels (:mod:`dg_plugin.weights`).
        max_keypoints: keep at most this many, strongest first; None keeps all.
        weights: SuperPoint only: local weights file (``superpoint_v1.pth`` layout); never
            downloaded.
        root_sift: SIFT only: RootSIFT descriptors (L1-normalise, square root).
        device: SuperPoint, DISK, ALIKED, XFeat: where the network runs (``cpu`` | ``cuda``).
        detection_threshold: learned only: the score a keypoint must exceed; None takes the
            default (DISK 0.0 on its logits, ALIKED 0.2, XFeat 0.05). ALIKED with a value
            <= 0 keeps the ``max_keypoints`` strongest maxima.
        resize: resize the longer image side to this many pixels before detection (None: as
            is); keypoints are reported in the original image's pixels.
        nms_window: DISK only: non-maximum suppression window in pixels, odd (default 5).
        model_name: ALIKED only: ``aliked-n16`` (default), ``aliked-n16rot``, ``aliked-n32``
            or ``aliked-t16``.
        nms_radius: ALIKED only: non-maximum suppression radius in pixels (default 2).

    Returns:
        ``keypoints (N, 2)`` float32 (x, y) pixels, ``descriptors (N, D)`` float32,
        ``keypoint_scores (N,)`` (strongest first) and ``image_size (2,)`` = (W, H).

    Raises:
        ValueError: an unknown ``features`` or an invalid option (the message names it and
            its valid values).
        dg_plugin.weights.WeightsNotFoundError: DISK / ALIKED / XFeat weights not installed
            or not the recorded file.
    """
    if features not in FEATURES:
        raise ValueError(f"unknown features {features!r}; valid: {', '.join(FEATURES)}")
    if features in LEARNED_FEATURES:
        return extract_batch([image], features, batch_size=1, max_keypoints=max_keypoints,
                             weights=weights, device=device,
                             detection_threshold=detection_threshold, resize=resize,
                             nms_window=nms_window, model_name=model_name,
                             nms_radius=nms_radius)[0]
    resize = _check_resize(resize)
    for option, value in (("detection_threshold", detection_threshold),
                          ("nms_window", nms_window), ("model_name", model_name),
                          ("nms_radius", nms_radius)):
        if value is not None:
            raise ValueError(f"{option} is an option of the learned features "
                             f"({', '.join(LEARNED_FEATURES)}), not of {features!r}")
    original = to_gray_uint8(image)
    gray, factors = resize_longer_side(original, resize)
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
    out["keypoints"] = _rescale_keypoints(out["keypoints"], factors)
    out["image_size"] = torch.tensor([original.shape[1], original.shape[0]], dtype=torch.float32)
    return out


def extract_batch(images: Sequence[Any], features: str = "sift", batch_size: int | None = None,
                  **kwargs: Any) -> list[dict[str, Tensor]]:
    """:func:`extract` of each image; the learned extractors run images of the same (resized)
    size through the network ``batch_size`` at a time.

    Args:
        images: what :func:`extract` takes, one per entry.
        features: as :func:`extract`.
        batch_size: images per forward; None: 8 on a GPU, 1 on the CPU (where batching saves
            nothing and costs memory). Images of different sizes never share a forward.
        **kwargs: the other arguments of :func:`extract`.

    Returns:
        One :func:`extract` dict per image, in order; each equals ``extract(image, ...)`` up to
        the floating-point effect of batching.
    """
    if features not in LEARNED_FEATURES:
        if features not in FEATURES:
            raise ValueError(f"unknown features {features!r}; valid: {', '.join(FEATURES)}")
        return [extract(image, features=features, **kwargs) for image in images]
    resize = _check_resize(kwargs.pop("resize", None))
    if kwargs.pop("weights", None) is not None:
        raise ValueError(f"weights is an option of features='superpoint' only; the {features} "
                         f"weights come from the installed wheels (dg_plugin.weights)")
    kwargs.pop("root_sift", None)
    options = learned_options(features, **kwargs)
    if batch_size is None:
        batch_size = 8 if options.device.startswith("cuda") else 1
    if not _is_int(batch_size) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer or None, got {batch_size!r}")
    return _extract_learned(list(images), options, resize, int(batch_size))
