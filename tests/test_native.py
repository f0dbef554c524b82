"""The native-kernel build: cached per source and CPU, written atomically, a clear fallback."""

import os

import pytest

from dg_plugin import native


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    """An empty kernel cache in ``tmp_path`` and no loaded libraries."""
    monkeypatch.setenv("DG_NATIVE_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_libraries", {})
    return tmp_path


@pytest.mark.skipif(native._compiler() is None, reason="no C compiler here")
def test_build_is_cached_and_leaves_no_temporary_files(fresh):
    library = native.library("attention")
    assert library is not None and hasattr(library, "dg_attention_forward")
    built = sorted(fresh.iterdir())
    assert len(built) == 1 and built[0].name.startswith("attention-")
    assert built[0].suffix == ".so"
    stamp = built[0].stat().st_mtime_ns
    native._libraries.clear()
    assert native.library("attention") is not None  # loaded again from the cache, not rebuilt
    assert sorted(fresh.iterdir()) == built and built[0].stat().st_mtime_ns == stamp


def test_failed_build_warns_and_falls_back(fresh, monkeypatch):
    monkeypatch.setenv("CC", "false")  # a "compiler" that always fails
    with pytest.warns(RuntimeWarning, match="attention.*PyTorch path"):
        assert native.library("attention") is None
    assert not [p for p in fresh.iterdir()]  # the failed build's temporary file is removed


def test_disabled_by_environment(fresh, monkeypatch):
    monkeypatch.setenv("DG_NATIVE", "0")
    assert not native.enabled() and native.library("attention") is None
    assert not os.listdir(fresh)


def test_disabled_block_turns_kernels_off_and_back_on(monkeypatch):
    monkeypatch.delenv("DG_NATIVE", raising=False)
    with native.disabled():
        assert not native.enabled() and native.library("attention") is None
        with native.disabled():
            assert not native.enabled()
        assert not native.enabled()
    assert native.enabled()
