"""The zoo: one explicit name -> class mapping for matchers and datamodules.

Built-in entries are listed below as import paths, so that importing the registry does not
import every model. Pretrained presets are zoo names too: a matcher name plus the constructor
arguments that load the authors' weights (``"lightglue-disk"`` is ``lightglue`` with
``weights="disk"``); keyword arguments are added to the preset's. Third-party packages add entries through the entry-point group
``dg_plugin.zoo``; each entry point's name is the zoo name and its object a matcher class
(an ``nn.Module``) or a ``LightningDataModule`` class::

    [options.entry_points]
    dg_plugin.zoo =
        mymatcher = my_package.models:MyMatcher
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any, Callable, TypeVar

ENTRY_POINT_GROUP = "dg_plugin.zoo"

_MATCHERS: dict[str, Any] = {
    "dynamicglue": "dg_plugin.models.dynamicglue:DynamicGlue",
    "dynamicglue_lg": "dg_plugin.models.dynamicglue_lg:DynamicGlueLG",
    "lightglue": "dg_plugin.models.lightglue:LightGlue",
    "mnn": "dg_plugin.models.mnn:MutualNearestNeighbor",
    "superglue": "dg_plugin.models.superglue:SuperGlue",
}
# Zoo name -> (matcher name, constructor arguments): the authors' weights (dg_plugin.weights).
_PRESETS: dict[str, tuple[str, dict[str, Any]]] = {
    "lightglue-disk": ("lightglue", {"weights": "disk"}),
    "lightglue-aliked": ("lightglue", {"weights": "aliked"}),
    "lighterglue-xfeat": ("lightglue", {"weights": "xfeat"}),
    # Ours, shipped in the package (docs/models/dynamicglue-disk.md): the architecture is read from the weights'
    # config.json when the name is resolved (dg_plugin.models.dynamicglue.release_preset).
    "dynamicglue-disk": ("dynamicglue", {"weights": "disk"}),
    "dynamicglue-lg-disk": ("dynamicglue_lg", {"weights": "dynamicglue-lg-disk"}),
    "dynamicglue-xfeat": ("dynamicglue_lg", {"weights": "dynamicglue-xfeat"}),
}
# Presets whose arguments come from shipped files: name -> "module:function" of weights ->
# (fixed arguments, overridable defaults).
_FILE_PRESETS: dict[str, str] = {
    "dynamicglue-disk": "dg_plugin.models.dynamicglue:release_preset",
    "dynamicglue-lg-disk": "dg_plugin.models.dynamicglue_lg:release_preset",
    "dynamicglue-xfeat": "dg_plugin.models.dynamicglue_lg:release_preset",
}
_DATAMODULES: dict[str, Any] = {
    "points": "datamodules.points:PointsDataModule",
    "street": "datamodules.street:StreetDataModule",
    "tum4seasons": "datamodules.tum4seasons:TUM4SeasonsDataModule",
    "hilti": "datamodules.hilti:HiltiDataModule",
    "waymo": "datamodules.waymo:WaymoDataModule",
    "folder": "datamodules.folder:FolderDataModule",
    "homography": "datamodules.homography:HomographyDataModule",
    "hpatches": "datamodules.hpatches:HPatchesDataModule",
    "mixed": "datamodules.mixed:MixedDataModule",
}
_entry_points_loaded = False

T = TypeVar("T")


def _load_entry_points() -> None:
    global _entry_points_loaded
    if _entry_points_loaded:
        return
    _entry_points_loaded = True
    from lightning import LightningDataModule
    from torch import nn

    for ep in entry_points(group=ENTRY_POINT_GROUP):
        obj = ep.load()
        if isinstance(obj, type) and issubclass(obj, LightningDataModule):
            _DATAMODULES.setdefault(ep.name, obj)
        elif isinstance(obj, type) and issubclass(obj, nn.Module):
            _MATCHERS.setdefault(ep.name, obj)
        else:
            raise TypeError(f"entry point {ep.name!r} in group {ENTRY_POINT_GROUP!r} must name a "
                            f"matcher (nn.Module) or LightningDataModule class, got {obj!r}")


def _resolve(table: dict[str, Any], name: str) -> type:
    entry = table[name]
    if isinstance(entry, str):
        module, attr = entry.split(":")
        entry = getattr(importlib.import_module(module), attr)
        table[name] = entry
    return entry


def _register(table: dict[str, Any], kind: str, name: str) -> Callable[[type[T]], type[T]]:
    def decorator(cls: type[T]) -> type[T]:
        current = table.get(name)
        if current is not None and current is not cls and not isinstance(current, str):
            raise ValueError(f"{kind} name {name!r} is already registered to {current!r}")
        table[name] = cls
        return cls

    return decorator


def register_matcher(name: str) -> Callable[[type[T]], type[T]]:
    """Class decorator that adds a matcher to the zoo under ``name``."""
    return _register(_MATCHERS, "matcher", name)


def register_datamodule(name: str) -> Callable[[type[T]], type[T]]:
    """Class decorator that adds a datamodule to the zoo under ``name``."""
    return _register(_DATAMODULES, "datamodule", name)


def list_matchers() -> list[str]:
    """Names of every registered matcher, built-in and from entry points, and the presets."""
    _load_entry_points()
    return sorted({*_MATCHERS, *_PRESETS})


def resolve_matcher(name: str, **kwargs: Any) -> tuple[str, dict[str, Any]]:
    """``(matcher name, constructor arguments)`` of zoo name ``name`` called with ``kwargs``.

    A preset gives its matcher and its arguments plus ``kwargs``; any other name is returned as
    it is, with ``kwargs``.

    Raises:
        ValueError: a keyword argument that contradicts the preset (e.g. other ``weights``).
    """
    if name not in _PRESETS:
        return name, dict(kwargs)
    matcher, preset = _PRESETS[name]
    defaults: dict[str, Any] = {}
    if name in _FILE_PRESETS:
        preset, defaults = _resolve(_FILE_PRESETS, name)(preset["weights"])
    for key, value in preset.items():
        if key in kwargs and kwargs[key] != value:
            raise ValueError(f"matcher {name!r} is {matcher!r} with {key}={value!r}; got "
                             f"{key}={kwargs[key]!r} (use {matcher!r} for other {key})")
    return matcher, {**defaults, **preset, **kwargs}


def list_datamodules() -> list[str]:
    """Names of every registered datamodule, built-in and from entry points."""
    _load_entry_points()
    return sorted(_DATAMODULES)


def get_matcher_class(name: str) -> type:
    """The class of matcher ``name`` (a preset's: the class it builds)."""
    _load_entry_points()
    name = _PRESETS[name][0] if name in _PRESETS else name
    if name not in _MATCHERS:
        raise ValueError(f"unknown matcher {name!r}; valid names: {', '.join(list_matchers())}")
    return _resolve(_MATCHERS, name)


def get_datamodule_class(name: str) -> type:
    _load_entry_points()
    if name not in _DATAMODULES:
        raise ValueError(f"unknown datamodule {name!r}; valid names: "
                       f"{', '.join(list_datamodules())}")
    return _resolve(_DATAMODULES, name)


def get_matcher(name: str, **kwargs: Any) -> Any:
    """Build the matcher registered as ``name`` with keyword arguments ``kwargs``."""
    name, kwargs = resolve_matcher(name, **kwargs)
    return get_matcher_class(name)(**kwargs)


def get_datamodule(name: str, **kwargs: Any) -> Any:
    """Build the datamodule registered as ``name`` with keyword arguments ``kwargs``."""
    return get_datamodule_class(name)(**kwargs)
