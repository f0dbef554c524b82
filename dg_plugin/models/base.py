"""What every matcher in the zoo promises: the input checks and the output dict."""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor, nn

from dg_plugin.batching import ensure_batched


def check_pair_inputs(data: dict[str, Any], descriptor_dim: int | None = None,
                      need_time: bool = False) -> None:
    """Validate the public inputs of a batch; raise ``ValueError`` naming the field.

    Args:
        data: a batch from :func:`dg_plugin.batching.collate_pairs`.
        descriptor_dim: the descriptor size the matcher expects, or None for any.
        need_time: require ``t0`` and ``t1``.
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
