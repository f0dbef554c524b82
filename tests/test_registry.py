from importlib.metadata import EntryPoint

import pytest
from lightning import LightningDataModule
from torch import nn

from dg_plugin import registry


class ThirdPartyMatcher(nn.Module):
    def __init__(self, width: int = 3) -> None:
        super().__init__()
        self.width = width


class ThirdPartyData(LightningDataModule):
    pass


@pytest.fixture
def fake_entry_points(monkeypatch):
    eps = [EntryPoint("thirdparty", f"{__name__}:ThirdPartyMatcher", registry.ENTRY_POINT_GROUP),
           EntryPoint("thirdparty_data", f"{__name__}:ThirdPartyData", registry.ENTRY_POINT_GROUP)]
    monkeypatch.setattr(registry, "entry_points",
                        lambda group: eps if group == registry.ENTRY_POINT_GROUP else [])
    monkeypatch.setattr(registry, "_entry_points_loaded", False)
    monkeypatch.setattr(registry, "_MATCHERS", dict(registry._MATCHERS))
    monkeypatch.setattr(registry, "_DATAMODULES", dict(registry._DATAMODULES))


def test_builtin_names_are_listed():
    assert {"dynamicglue", "mnn"} <= set(registry.list_matchers())
    assert "points" in registry.list_datamodules()


def test_unknown_matcher_error_lists_valid_names():
    with pytest.raises(ValueError, match="unknown matcher 'nope'.*dynamicglue.*mnn"):
        registry.get_matcher("nope")
    with pytest.raises(ValueError, match="unknown datamodule 'nope'.*points"):
        registry.get_datamodule_class("nope")


def test_get_matcher_passes_kwargs():
    matcher = registry.get_matcher("mnn", ratio_threshold=0.7)
    assert type(matcher).__name__ == "MutualNearestNeighbor"
    assert matcher.ratio_threshold == 0.7


def test_entry_points_add_matchers_and_datamodules(fake_entry_points):
    assert "thirdparty" in registry.list_matchers()
    assert "thirdparty_data" in registry.list_datamodules()
    assert registry.get_matcher("thirdparty", width=5).width == 5
    assert registry.get_datamodule_class("thirdparty_data") is ThirdPartyData


def test_register_decorator_refuses_a_second_class_under_a_taken_name(monkeypatch):
    monkeypatch.setattr(registry, "_MATCHERS", dict(registry._MATCHERS))

    @registry.register_matcher("mine")
    class Mine(nn.Module):
        pass

    assert registry.get_matcher_class("mine") is Mine
    with pytest.raises(ValueError, match="already registered"):
        registry.register_matcher("mine")(ThirdPartyMatcher)
