"""DynamicGlue: sparse graph-attention feature matching for dynamic scenes.

The public API is imported lazily (no torch / OpenCV import until first use):
:func:`load_matcher` and :class:`PairMatcher` (:mod:`dg_plugin.api`), :func:`extract`
(:mod:`dg_plugin.features`), :func:`export_matcher` (:mod:`dg_plugin.export`) and
:class:`OnnxMatcher` (:mod:`dg_plugin.onnx`, onnxruntime on an exported graph).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.11.0"

_LAZY = {
    "load_matcher": "dg_plugin.api",
    "PairMatcher": "dg_plugin.api",
    "UnsafeCheckpointError": "dg_plugin.api",
    "ArchitectureMismatchError": "dg_plugin.api",
    "extract": "dg_plugin.features",
    "export_matcher": "dg_plugin.export",
    "OnnxMatcher": "dg_plugin.onnx",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'dg_plugin' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
