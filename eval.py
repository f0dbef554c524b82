"""Evaluate a zoo matcher on the test split: ``python eval.py model=<name> data=<name> [ckpt_path=...]``.

``evaluate(cfg)`` is a plain function that tests call directly; ``main`` is the Hydra wrapper.
A learned matcher needs its weights: ``ckpt_path`` (a ``.ckpt``, a training run folder or a
training multirun folder) or ``ckpts.<model>``; a baseline (``mnn``) needs none. The run folder
gets ``metrics.json``, ``test_pairs.csv`` and match pictures; a multirun
(``python eval.py -m model=mnn,lightglue,dynamicglue ckpt_path=<train multirun>``) also gets
``comparison.md`` / ``.csv`` and plots in its sweep folder (``callbacks/comparison.py``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from omegaconf import DictConfig, OmegaConf

from train import (apply_model_overrides, instantiate_group, make_trainer, model_choice,
                   register_resolvers)

log = logging.getLogger(__name__)

MATCHER_CONF_PREFIX = "model.matcher_conf."


def _best_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint of a training run folder: its best ``checkpoints/*.ckpt``, else last.ckpt."""
    folder = run_dir / "checkpoints"
    if not folder.is_dir():
        return None
    best = sorted((p for p in folder.glob("*.ckpt") if p.name != "last.ckpt"),
                  key=lambda p: p.stat().st_mtime)
    if len(best) > 1:
        # save_top_k=1 keeps one per run; more are left over from an earlier run in the folder.
        log.warning("%s holds %d best checkpoints; using the newest, %s", folder, len(best),
                    best[-1].name)
    if best:
        return best[-1]
    last = folder / "last.ckpt"
    return last if last.is_file() else None


def resolve_checkpoint(ckpt_path: str | Path | None, model: str) -> Path | None:
    """The checkpoint file that ``ckpt_path`` names for ``model`` (see ``conf/eval.yaml``).

    Args:
        ckpt_path: None, a ``.ckpt`` file, a training run folder (with ``checkpoints/``) or a
            training multirun folder whose job folders are named ``<job>_<model>``.
        model: the ``model=`` choice of this run, used to find its job in a multirun folder.

    Raises:
        FileNotFoundError: nothing usable at ``ckpt_path`` (the message says what was looked for).
    """
    if ckpt_path is None:
        return None
    path = Path(ckpt_path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"ckpt_path {path} does not exist")
    found = _best_checkpoint(path)
    if found is not None:
        return found
    jobs = sorted(p for p in path.iterdir() if p.is_dir() and p.name.split("_", 1)[-1] == model
                  and p.name.split("_", 1)[0].isdigit())
    checkpoints = [c for c in (_best_checkpoint(job) for job in jobs) if c is not None]
    if len(checkpoints) == 1:
        return checkpoints[0]
    if len(checkpoints) > 1:
        raise FileNotFoundError(f"{path} holds {len(checkpoints)} jobs of model {model} with "
                                f"checkpoints ({', '.join(str(c) for c in checkpoints)}); pass "
                                f"ckpt_path=<one of them>")
    raise FileNotFoundError(f"ckpt_path {path} is a folder without checkpoints/ and without a "
                            f"job folder <n>_{model}/checkpoints/ (a training multirun of "
                            f"model={model})")


def explicit_matcher_conf(cfg: DictConfig) -> dict[str, Any]:
    """``model.matcher_conf.<key>=...`` given on the command line, with their composed values.

    They are applied on top of the checkpoint's stored config (inference settings such as
    ``filter_threshold``); every other key comes from the checkpoint.
    """
    from hydra.core.hydra_config import HydraConfig

    if not HydraConfig.initialized():
        return {}
    keys = set()
    for override in HydraConfig.get().overrides.task:
        key = override.split("=", 1)[0].lstrip("+~")
        if key.startswith(MATCHER_CONF_PREFIX):
            keys.add(key[len(MATCHER_CONF_PREFIX):].split(".", 1)[0])
    conf = OmegaConf.to_container(cfg.model.get("matcher_conf") or {}, resolve=True)
    return {key: conf[key] for key in sorted(keys) if key in conf}


def load_module(cfg: DictConfig, ckpt_path: str | Path | None) -> L.LightningModule:
    """The MatcherModule to test: from ``cfg.model``, or built from the checkpoint's config.

    ``ckpt_path`` is resolved with :func:`resolve_checkpoint` for a learned matcher only; a
    baseline ignores it (so one ``ckpt_path`` can serve a sweep over baselines and learned models).
    A learned matcher built with pretrained ``weights`` (``model=lightglue_pretrained``) runs
    with them when no checkpoint is given.

    A checkpoint is read through :func:`dg_plugin.api.load_matcher` (``weights_only=True``;
    unsafe pickles and mismatched architectures are refused with the offending keys). Its
    stored ``matcher_conf`` wins over ``cfg.model.matcher_conf``, except for keys given
    explicitly on the command line.

    Raises:
        ValueError: a learned matcher without a checkpoint or pretrained weights, or a
            checkpoint of another matcher.
    """
    from dg_plugin.api import load_matcher
    from dg_plugin.lit_module import MatcherModule

    name = model_choice(cfg)
    module = hydra.utils.instantiate(cfg.model, _convert_="all")
    trainable = bool(getattr(module, "trainable", True))
    if not trainable:
        if ckpt_path is not None:
            log.warning("model=%s has no weights; ignoring ckpt_path %s", name, ckpt_path)
        return module
    checkpoint = resolve_checkpoint(ckpt_path, name)
    if checkpoint is None:
        pretrained = getattr(module.matcher, "weights", None)
        if pretrained is not None:  # e.g. model=lightglue_pretrained: the authors' weights
            log.info("model=%s: the pretrained %r weights, no checkpoint", name, pretrained)
            return module
        if trainable:
            raise ValueError(
                f"model={name} is a learned matcher and eval.py got no weights for it: pass "
                f"ckpt_path=<.ckpt | training run folder | training multirun folder> or "
                f"ckpts.{name}=<checkpoint>; baselines such as model=mnn need none")
    overrides = explicit_matcher_conf(cfg)
    loaded = load_matcher(checkpoint, **overrides)
    expected = cfg.model.get("matcher")
    if expected is not None and loaded.name != expected:
        raise ValueError(f"checkpoint {checkpoint} holds matcher {loaded.name!r} but "
                         f"model={name} builds {expected!r}")
    module = MatcherModule(matcher=loaded.name, matcher_conf=loaded.conf)
    module.matcher.load_state_dict(loaded.matcher.state_dict(), strict=True)
    module.checkpoint_path = str(checkpoint)
    log.info("Loaded %s weights from %s (matcher_conf %s)", loaded.name, checkpoint, loaded.conf)
    return module


def evaluate(cfg: DictConfig) -> dict[str, float]:
    """Test the configured matcher on the test split of ``cfg.data``.

    Returns:
        Every metric the test loop logged (``test/...``) as floats.
    """
    register_resolvers()
    if cfg.get("seed") is not None:
        L.seed_everything(cfg.seed, workers=True)
    cfg = apply_model_overrides(cfg)
    module = load_module(cfg, cfg.get("ckpt_path"))
    log.info("Instantiating datamodule <%s>", cfg.data._target_)
    datamodule: L.LightningDataModule = hydra.utils.instantiate(cfg.data, _convert_="all")
    callbacks = instantiate_group(cfg.get("callbacks"))
    loggers = instantiate_group(cfg.get("logger"))
    trainer = make_trainer(cfg, callbacks, loggers)
    for logger in loggers:
        logger.log_hyperparams({**OmegaConf.to_container(cfg, resolve=True),
                                "checkpoint": getattr(module, "checkpoint_path", None)})
    trainer.test(model=module, datamodule=datamodule)
    return {k: float(v) for k, v in trainer.callback_metrics.items()}


@hydra.main(version_base="1.3", config_path="conf", config_name="eval")
def main(cfg: DictConfig) -> float | None:
    metrics = evaluate(cfg)
    return metrics.get(cfg.get("optimized_metric", "test/auc@10"))


if __name__ == "__main__":
    main()
