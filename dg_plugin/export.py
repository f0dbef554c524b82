"""Export a matcher to a folder that loads without pickle: ``model.safetensors`` + ``config.json``.

::

    python -m dg_plugin.export runs/.../checkpoints/last.ckpt exported/ [--onnx]

``config.json`` holds ``matcher`` (zoo name), ``matcher_conf`` (constructor arguments),
``descriptor_dim`` (size of the input descriptors the matcher expects; null = any),
``dg_plugin_version``, ``format_version``, ``sha256`` (of ``model.safetensors``; checked on
every load) and, with ``--revision``, the model ``revision``. ``dg_plugin.load_matcher(folder)``
reads it back.

``--onnx`` also writes an ONNX graph with dynamic keypoint counts (``pip install -e .[onnx]``):

- DynamicGlue: ``dynamicglue.onnx``, the whole model for one pair (graph formation, lightweight
  matching, the 8-point fit and epipolar edge features, every layer, the head and the match
  filter; :mod:`dg_plugin.onnx` documents the inputs and outputs), and ``dynamicglue.json``
  (``k_self``, ``k_cross``, ``input_dim``) for :class:`dg_plugin.onnx.OnnxMatcher`;
- MNN: ``mnn.onnx``, ``descriptors0 (N, D)``, ``descriptors1 (M, D)`` -> ``matches0 (N,)``,
  ``matching_scores0 (N,)`` (without a ratio test).
"""

from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path
from typing import Any, Sequence

import torch
from torch import Tensor, nn

import dg_plugin
from dg_plugin.api import CONFIG_FILE, FORMAT_VERSION, WEIGHTS_FILE, PairMatcher, load_matcher
from dg_plugin.io import write_atomic


def export_matcher(source: str | Path | PairMatcher, out_dir: str | Path,
                   onnx: bool = False, revision: str | None = None,
                   half: bool = False) -> Path:
    """Write ``model.safetensors`` and ``config.json`` (and ONNX files) for a matcher.

    Args:
        source: a checkpoint, an exported folder, a zoo name, or a loaded :class:`PairMatcher`.
        out_dir: the folder to write (created).
        onnx: also export the ONNX graph (see the module docstring); needs ``onnx``.
        revision: the model revision to record (``"v4"``); None records none.
        half: store floating-point weights as float16 (half the file; they load into the
            float32 model). For a model larger than the package's size limit
            (``dynamicglue-lg-disk``); the ``config.json`` records ``"weights_dtype"``.

    Returns:
        ``out_dir`` as a Path.
    """
    from safetensors.torch import save

    matcher = source if isinstance(source, PairMatcher) else load_matcher(source)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    state_dict = {key: value.detach().cpu().contiguous()
                  for key, value in matcher.matcher.state_dict().items()}
    if half:
        state_dict = {key: value.half() if value.is_floating_point() else value
                      for key, value in state_dict.items()}
    weights = save(state_dict, metadata={"matcher": matcher.name,
                                         "dg_plugin_version": dg_plugin.__version__})
    write_atomic(out_dir / WEIGHTS_FILE, weights)
    config = {
        "matcher": matcher.name,
        "matcher_conf": matcher.conf,
        "descriptor_dim": matcher.descriptor_dim,
        "dg_plugin_version": dg_plugin.__version__,
        "trained_with_dg_plugin_version": matcher.version,
        "format_version": FORMAT_VERSION,
        "sha256": hashlib.sha256(weights).hexdigest(),
    }
    if revision is not None:
        config["revision"] = revision
    if half:
        config["weights_dtype"] = "float16"
    write_atomic(out_dir / CONFIG_FILE, json.dumps(config, indent=2) + "\n")
    if onnx:
        export_onnx(matcher, out_dir)
    return out_dir


# ONNX -----------------------------------------------------------------------------------------

class _MutualNearestNeighborOnnx(nn.Module):
    """MNN on L2-normalised descriptors (the ratio test is not exported)."""

    def __init__(self, normalize: bool) -> None:
        super().__init__()
        self.normalize = normalize

    def forward(self, descriptors0: Tensor, descriptors1: Tensor) -> tuple[Tensor, Tensor]:
        if self.normalize:
            descriptors0 = nn.functional.normalize(descriptors0, dim=-1)
            descriptors1 = nn.functional.normalize(descriptors1, dim=-1)
        distance = torch.cdist(descriptors0, descriptors1)
        best1 = distance.argmin(dim=1)
        best0 = distance.argmin(dim=0)
        index0 = torch.arange(descriptors0.shape[0])
        mutual = best0[best1] == index0
        matches0 = torch.where(mutual, best1, torch.full_like(best1, -1))
        best_distance = distance.min(dim=1).values
        scores0 = torch.where(mutual, (1.0 - best_distance.square() / 2).clamp(0.0, 1.0),
                              torch.zeros_like(best_distance))
        return matches0, scores0


def export_onnx(matcher: PairMatcher, out_dir: str | Path) -> Path:
    """Export ``matcher`` (DynamicGlue or MNN) as ONNX into ``out_dir``; return the file."""
    from dg_plugin.models.dynamicglue import DynamicGlue
    from dg_plugin.onnx import ONNX_FILE, export_dynamicglue_onnx

    try:
        import onnx  # noqa: F401  (torch.onnx.export needs it)
    except ImportError as error:
        raise ImportError("ONNX export needs the `onnx` package: pip install -e .[onnx]") \
            from error
    out_dir = Path(out_dir)
    inner = matcher.matcher
    if isinstance(inner, DynamicGlue):
        return export_dynamicglue_onnx(inner, out_dir / ONNX_FILE)
    if matcher.name != "mnn":
        raise NotImplementedError(f"ONNX export is implemented for DynamicGlue and MNN, not "
                                  f"{matcher.name!r}")
    if getattr(inner, "ratio_threshold", None) is not None:
        raise NotImplementedError("ONNX export of MNN with a ratio test is not implemented")
    path = out_dir / "mnn.onnx"
    temporary = path.with_name(path.name + ".tmp")
    torch.onnx.export(_MutualNearestNeighborOnnx(inner.normalize).eval(),
                      (torch.randn(7, 128), torch.randn(5, 128)), str(temporary),
                      input_names=["descriptors0", "descriptors1"],
                      output_names=["matches0", "matching_scores0"],
                      dynamic_axes={"descriptors0": {0: "N", 1: "D"},
                                    "descriptors1": {0: "M", 1: "D"}}, dynamo=False)
    temporary.replace(path)
    return path


def main(argv: Sequence[str] | None = None) -> Any:
    parser = argparse.ArgumentParser(prog="python -m dg_plugin.export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", help="a .ckpt file, an exported folder or a zoo name")
    parser.add_argument("out_dir", help="folder to write model.safetensors and config.json into")
    parser.add_argument("--onnx", action="store_true",
                        help="also write the ONNX graph (DynamicGlue: dynamicglue.onnx)")
    parser.add_argument("--revision", default=None,
                        help="model revision recorded in config.json (e.g. v4)")
    parser.add_argument("--half", action="store_true",
                        help="store the weights as float16 (they load into a float32 model)")
    args = parser.parse_args(argv)
    out_dir = export_matcher(args.checkpoint, args.out_dir, onnx=args.onnx,
                             revision=args.revision, half=args.half)
    print(f"exported {args.checkpoint} to {out_dir}")
    return out_dir


if __name__ == "__main__":
    main()
