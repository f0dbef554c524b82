"""Shared fixtures: Hydra configs composed from conf/ and shrunk for CPU tests."""

from __future__ import annotations

from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, open_dict

ROOT = Path(__file__).resolve().parents[1]
CONF_DIR = ROOT / "conf"


def shared_fixture(name: str) -> Path:
    """``shared/fixtures/<name>`` beside the checkout (or under ``$DG_SHARED_DIR``).

    The shared fixtures (real 4Seasons metadata) live outside the repository; a clone in
    another folder finds them through ``DG_SHARED_DIR`` or the standard workspace location.
    """
    import os

    candidates = [Path(os.environ["DG_SHARED_DIR"])] if os.environ.get("DG_SHARED_DIR") else []
    candidates += [ROOT.parent / "shared", Path("/work/shared")]
    for base in candidates:
        if (base / "fixtures" / name).is_dir():
            return base / "fixtures" / name
    return candidates[0] / "fixtures" / name

# Small enough for 2 CPU cores, big enough to exercise batching and every layer type.
SMALL_DATA = ["data.num_train=16", "data.num_val=8", "data.num_test=8", "data.batch_size=4",
              "data.num_points=60"]
SMALL_DG = ["model.matcher_conf.descriptor_dim=32", "model.matcher_conf.n_layers=2",
            "model.matcher_conf.num_heads=2", "model.matcher_conf.input_dim=256"]
SMALL_MODELS = {
    "dynamicglue": SMALL_DG,
    "lightglue": ["model.matcher_conf.descriptor_dim=32", "model.matcher_conf.n_layers=2",
                  "model.matcher_conf.num_heads=2"],
    "superglue": ["model.matcher_conf.descriptor_dim=32", "model.matcher_conf.num_heads=2",
                  "model.matcher_conf.gnn_layers=[self,cross]",
                  "model.matcher_conf.keypoint_encoder=[16,32]",
                  "model.matcher_conf.sinkhorn_iterations=20"],
}


def pretrained_descriptor_overrides(name: str) -> list[str] | None:
    """For a model config with the authors' weights (``matcher_conf.weights``), the
    ``data.descriptor_dim`` they fix (their architecture cannot shrink); None for the others."""
    from omegaconf import OmegaConf

    from dg_plugin.models.lightglue import PRETRAINED

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        model = compose(config_name="train", overrides=[f"model={name}"]).model
    GlobalHydra.instance().clear()
    from dg_plugin.registry import resolve_matcher

    matcher, preset = resolve_matcher(str(model.matcher))  # a zoo preset (dynamicglue-disk)
    weights = OmegaConf.select(model, "matcher_conf.weights") or preset.get("weights")
    if weights is None:
        return None
    if matcher == "dynamicglue" or weights not in PRETRAINED:  # shipped weights of ours
        return [f"data.descriptor_dim={preset['input_dim']}"]
    return [f"data.descriptor_dim={PRETRAINED[weights].input_dim}"]


def small_model_overrides(name: str) -> list[str]:
    """``model=<name>`` plus the overrides that shrink it for CPU tests (none for baselines;
    for pretrained weights, descriptors of their size)."""
    pretrained = pretrained_descriptor_overrides(name)
    if pretrained is not None:
        return [f"model={name}", *pretrained]
    family = next((f for f in SMALL_MODELS if name.startswith(f)), None)
    return [f"model={name}"] + (SMALL_MODELS[family] if family else [])


def compose_train(overrides: list[str], output_dir: Path) -> DictConfig:
    """Compose conf/train.yaml like ``python train.py <overrides>``, writing into output_dir;
    ``data=points`` unless the overrides pick ``data=`` or an ``experiment=``."""
    # Tests were written against the small in-memory points data; the default of train.yaml
    # (street) renders and labels images, so a test only gets it by asking for it.
    if not any(o.lstrip("+~").startswith(("data=", "experiment=")) for o in overrides):
        overrides = ["data=points", *overrides]
    return compose_config("train", overrides, output_dir, data_dir=output_dir / "data")


def compose_config(config_name: str, overrides: list[str], output_dir: Path,
                   **paths: Path) -> DictConfig:
    """Compose ``conf/<config_name>.yaml`` with ``overrides`` as its script would, with the
    run's paths in ``output_dir`` (plus any ``paths.<name>`` given), and register it as the
    current Hydra config."""
    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.paths.root_dir = str(ROOT)
        cfg.paths.output_dir = str(output_dir)
        cfg.paths.log_dir = str(output_dir / "logs")
        for name, path in paths.items():
            cfg.paths[name] = str(path)
        cfg.hydra.runtime.output_dir = str(output_dir)
        cfg.hydra.job.num = 0
    HydraConfig().set_config(cfg)
    return cfg


@pytest.fixture
def compose_cfg(tmp_path: Path):
    """Factory fixture: ``compose_cfg([...overrides])`` -> a config writing into tmp_path."""

    def _compose(overrides: list[str]) -> DictConfig:
        return compose_train(overrides, tmp_path)

    yield _compose
    GlobalHydra.instance().clear()


@pytest.fixture(scope="session")
def load_tool():
    """``load_tool("name")``: ``tools/<job>/<name>.py`` imported as a module (the tools are
    scripts, not a package)."""
    import importlib.util

    def load(name: str):
        paths = sorted(ROOT.glob(f"tools/*/{name}.py"))
        if len(paths) != 1:
            raise FileNotFoundError(f"expected one tools/*/{name}.py, found {paths}")
        spec = importlib.util.spec_from_file_location(name, paths[0])
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        return module

    return load


def rectified_stereo_share(data) -> float:
    """Share of the stored ``matches0`` of a rectified stereo fixture (motorcycle) that keep
    their row (|dy| < 2 px) and have a disparity in (-2, 120) px."""
    import numpy as np

    valid = data["matches0"] >= 0
    kp0 = data["keypoints0"][valid]
    kp1 = data["keypoints1"][data["matches0"][valid]]
    dy = np.abs(kp0[:, 1] - kp1[:, 1])
    disparity = kp0[:, 0] - kp1[:, 0]
    return float(((dy < 2.0) & (disparity > -2.0) & (disparity < 120.0)).mean())


def stored_pair(path):
    """``(data, inputs)`` of a stored-matches fixture (``tools/fixtures/make_release_fixture.py``):
    the arrays, and the pair in the API's layout (fp16 descriptors cast to fp32, t0 = t1)."""
    import numpy as np
    import torch

    data = dict(np.load(path))
    inputs = {f"image{s}": {
        "keypoints": torch.from_numpy(data[f"keypoints{s}"]),
        "descriptors": torch.from_numpy(data[f"descriptors{s}"].astype(np.float32)),
        "image_size": torch.from_numpy(data[f"image_size{s}"]), "timestamp": 0.0}
        for s in "01"}
    return data, inputs


def assert_reproduces_stored_matches(matcher, stored) -> None:
    """``matcher`` gives the stored matches of :func:`stored_pair` ``stored`` (more than 50),
    with their scores to 1e-4."""
    import numpy as np
    import torch

    data, inputs = stored
    with torch.inference_mode():
        out = matcher(inputs)
    matches0 = out["matches0"].numpy()
    assert (matches0 >= 0).sum() > 50
    np.testing.assert_array_equal(matches0, data["matches0"])
    np.testing.assert_allclose(out["matching_scores0"].numpy(), data["matching_scores0"],
                               atol=1e-4)
