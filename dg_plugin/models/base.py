"""What every matcher in the zoo promises: the input checks and the output dict."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from dg_plugin.batching import ensure_batched


def attention(query: Tensor, key: Tensor, value: Tensor) -> Tensor:
    """Scaled dot-product attention of heads ``(H, N, C)`` over ``(H, M, C)`` -> ``(H, N, C)``.

    Called as a batch of one: PyTorch's fused (flash) CPU kernel takes only 4-D inputs, and a
    3-D call falls back to the reference path that materialises the ``N x M`` weights, which is
    4x slower at 2048 keypoints (``bench/end_to_end.py``: the zoo's LightGlue beside kornia's).
    """
    return F.scaled_dot_product_attention(query[None], key[None], value[None])[0]


# Keypoints may lie this many pixels outside [0, W] x [0, H]: covers both the pixel-centre
# ([-0.5, W - 0.5]) and the pixel-corner ([0, W]) conventions plus sub-pixel refinement.
KEYPOINT_MARGIN_PX = 1.0


def _check_keypoints_in_image(data: dict[str, Any], side: str) -> None:
    """Keypoints must lie in ``[-m, W + m] x [-m, H + m]``, ``m = KEYPOINT_MARGIN_PX``, for
    every pair whose ``image_size`` is given."""
    size_key, kp_key = f"image_size{side}", f"keypoints{side}"
    size = data.get(size_key)
    kpts = data[kp_key]
    if not isinstance(size, Tensor) or kpts.shape[0] == 0:
        return
    size = size.to(kpts.dtype)
    if size.dim() == 1:
        size = size[None]
    if size.shape[-1] != 2 or not torch.isfinite(size).all() or not (size > 0).all():
        raise ValueError(f"{size_key} must hold finite positive (W, H) pixels, got {size.tolist()}")
    batch = data.get(f"batch{side}")
    per_keypoint = size[batch] if batch is not None else size.expand(kpts.shape[0], 2)
    outside = ((kpts < -KEYPOINT_MARGIN_PX) | (kpts > per_keypoint + KEYPOINT_MARGIN_PX)).any(-1)
    if outside.any():
        first = int(outside.nonzero()[0, 0])
        raise ValueError(f"{kp_key}[{first}] = {kpts[first].tolist()} lies outside the image "
                         f"{size_key} (W, H) = {per_keypoint[first].tolist()}; keypoints must be "
                         f"in [-{KEYPOINT_MARGIN_PX:g}, W + {KEYPOINT_MARGIN_PX:g}] x "
                         f"[-{KEYPOINT_MARGIN_PX:g}, H + {KEYPOINT_MARGIN_PX:g}] pixels")


def check_pair_inputs(data: dict[str, Any], descriptor_dim: int | None = None,
                      need_time: bool = False) -> None:
    """Validate the public inputs of a batch; raise ``ValueError`` naming the field.

    Args:
        data: a batch from :func:`dg_plugin.batching.collate_pairs`.
        descriptor_dim: the descriptor size the matcher expects, or None for any.
        need_time: require ``t0`` and ``t1``.

    Keypoints outside the image by more than ``KEYPOINT_MARGIN_PX`` are an error when
    ``image_size0/1`` is given; descriptors of the two images must have the same dim.
    """
    for side in "01":
        kp_key, desc_key = f"keypoints{side}", f"descriptors{side}"
        for key in (kp_key, desc_key):
            if key not in data:
                raise ValueError(f"{key} is missing from the input")
        kpts, desc = data[kp_key], data[desc_key]
        if kpts.dim() != 2 or kpts.shape[-1] != 2:
            raise ValueError(f"{kp_key} must have shape (N, 2) with (x, y) pixels, "
                             f"got {tuple(kpts.shape)}")
        if desc.dim() != 2 or desc.shape[0] != kpts.shape[0]:
            raise ValueError(f"{desc_key} must have shape (N, D) with N = {kpts.shape[0]} "
                             f"keypoints, got {tuple(desc.shape)}")
        if descriptor_dim is not None and desc.shape[-1] != descriptor_dim:
            raise ValueError(f"{desc_key} has dim {desc.shape[-1]} but the model expects "
                             f"{descriptor_dim}")
        for key, value in ((kp_key, kpts), (desc_key, desc)):
            if not torch.isfinite(value).all():
                raise ValueError(f"{key} contains NaN or inf values")
        if need_time:
            t_key = f"t{side}"
            if data.get(t_key) is None:
                raise ValueError(f"{t_key} (timestamp of image {side} in seconds) is missing; "
                                 f"pass it, or t0 = t1 for a stereo pair")
            if not torch.isfinite(torch.as_tensor(data[t_key], dtype=torch.float64)).all():
                raise ValueError(f"{t_key} contains NaN or inf values")
        _check_keypoints_in_image(data, side)
    dim0, dim1 = data["descriptors0"].shape[-1], data["descriptors1"].shape[-1]
    if dim0 != dim1:
        raise ValueError(f"descriptors0 has dim {dim0} but descriptors1 has dim {dim1}")


def check_heads(descriptor_dim: int, num_heads: int) -> None:
    """Multi-head attention splits ``descriptor_dim`` evenly over ``num_heads``."""
    if descriptor_dim % num_heads != 0:
        raise ValueError(f"descriptor_dim {descriptor_dim} is not a multiple of "
                         f"num_heads {num_heads}")


def input_projection(input_dim: int, descriptor_dim: int) -> nn.Module:
    """A learned linear map from the data's descriptor size to the model width, if they differ."""
    return nn.Identity() if input_dim == descriptor_dim else nn.Linear(input_dim, descriptor_dim)


class Matcher(nn.Module):
    """Base class of the zoo's matchers.

    ``forward`` takes a single pair or a batch (see :mod:`dg_plugin.batching`) and returns
    ``matches0 (N_total,)`` and ``matches1 (M_total,)`` with local indices (-1 = unmatched) and
    ``matching_scores0/1``. Trainable matchers also implement :meth:`loss`.
    """

    trainable: bool = True

    def forward(self, data: dict[str, Any]) -> dict[str, Any]:
        return self.match(ensure_batched(data))

    def match(self, data: dict[str, Any]) -> dict[str, Any]:
        raise NotImplementedError

    def loss(self, pred: dict[str, Any], data: dict[str, Any]) -> tuple[Tensor, dict[str, Tensor]]:
        """Training loss (scalar) and a dict of named terms to log."""
        raise NotImplementedError(f"{type(self).__name__} is not trainable")
