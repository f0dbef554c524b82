"""Train and test a zoo matcher: ``python train.py model=dynamicglue data=points``.

``train(cfg)`` is a plain function that tests and sweepers call directly; ``main`` is the Hydra
wrapper around it. Multirun comparisons: ``python train.py -m model=mnn,dynamicglue``.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


def register_resolvers() -> None:
    """OmegaConf resolvers used by conf/ (idempotent)."""
    if not OmegaConf.has_resolver("dg.env_missing"):
        OmegaConf.register_new_resolver("dg.env_missing", lambda name: name not in os.environ)


def compose_config(config_name: str, overrides: list[str] | tuple[str, ...] = ()) -> DictConfig:
    """``conf/<config_name>.yaml`` composed with ``overrides`` outside ``@hydra.main`` (for tools),
    with the Hydra config set, so that ``${hydra:...}`` interpolations and the runtime choices
    (:func:`model_choice`) resolve as in a command-line run."""
    from hydra import compose, initialize_config_dir
    from hydra.core.hydra_config import HydraConfig

    register_resolvers()
    conf_dir = Path(__file__).resolve().parent / "conf"
    with initialize_config_dir(config_dir=str(conf_dir), version_base="1.3"):
        cfg = compose(config_name=config_name, overrides=list(overrides),
                      return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    return cfg


def instantiate_group(cfg: DictConfig | None) -> list[Any]:
    """Instantiate every ``_target_`` entry of a callbacks/logger group, in order."""
    if not cfg:
        return []
    if not isinstance(cfg, DictConfig):
        raise TypeError(f"expected a mapping of name -> config, got {type(cfg).__name__}")
    return [hydra.utils.instantiate(entry) for entry in cfg.values()
            if isinstance(entry, DictConfig) and "_target_" in entry]


def make_trainer(cfg: DictConfig, callbacks: list[Any], loggers: list[Any]) -> L.Trainer:
    """The configured Trainer; ``trainer.enable_progress_bar=false`` drops the progress-bar
    callbacks of the callbacks group (Lightning refuses both together)."""
    from lightning.pytorch.callbacks import ProgressBar

    if cfg.trainer.get("enable_progress_bar", True) is False:
        callbacks = [c for c in callbacks if not isinstance(c, ProgressBar)]
    return hydra.utils.instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False)


def model_choice(cfg: DictConfig) -> str:
    """The ``model=`` choice of this run (Hydra's runtime choice), else the matcher's name."""
    from hydra.core.hydra_config import HydraConfig

    if HydraConfig.initialized():
        choice = HydraConfig.get().runtime.choices.get("model")
        if choice:
            return str(choice)
    return str(cfg.model.get("matcher", "model"))


def apply_model_overrides(cfg: DictConfig) -> DictConfig:
    """Merge ``cfg.model_overrides[<model>]`` into ``cfg.model`` (per-model settings of a sweep).

    A sweep over ``model=a,b`` cannot give each model its own sizes on the command line, so an
    experiment may list them: ``model_overrides: {lightglue: {matcher_conf: {n_layers: 3}}}``.
    The entry of the exact ``model=`` choice is used, else that of the longest name the choice
    starts with followed by ``_`` (``dynamicglue`` also covers ``dynamicglue_no_time``).
    Returns a new config; ``cfg`` is unchanged.
    """
    table = cfg.get("model_overrides")
    if not table:
        return cfg
    name = model_choice(cfg)
    keys = [k for k in table if k == name or name.startswith(f"{k}_")]
    if not keys:
        return cfg
    entry = table[max(keys, key=len)]
    merged = OmegaConf.merge(cfg, {"model": entry})
    log.info("model_overrides[%s] applied to model=%s: %s", max(keys, key=len), name,
             OmegaConf.to_container(entry, resolve=True))
    return merged


def resolve_ckpt_path(ckpt_path: str | None, search_dirs: list[str | Path]) -> str | None:
    """``"last"`` -> the newest ``last.ckpt`` in the first of ``search_dirs`` that has one.

    Any other value must be an existing file.
    """
    if ckpt_path is None:
        return None
    if ckpt_path == "last":
        for folder in search_dirs:
            candidates = sorted(Path(folder).rglob("last.ckpt"), key=lambda p: p.stat().st_mtime)
            if candidates:
                return str(candidates[-1])
        raise FileNotFoundError(f"ckpt_path=last but no last.ckpt exists below "
                                f"{', '.join(str(d) for d in search_dirs)}")
    if not Path(ckpt_path).is_file():
        raise FileNotFoundError(f"ckpt_path {ckpt_path} does not exist")
    return str(ckpt_path)


def init_weights(model: L.LightningModule, source: str) -> None:
    """Copy the matcher weights of ``source`` (a checkpoint, an exported folder or a zoo name,
    anything :func:`dg_plugin.load_matcher` takes) into ``model.matcher``: a new run that starts
    from them, with a fresh optimizer and step count (unlike ``ckpt_path``, which resumes).

    Raises:
        FileNotFoundError / ValueError: ``source`` is neither a file, a folder nor a zoo name.
        ArchitectureMismatchError: its weights do not fit the configured matcher (names the keys).
    """
    from dg_plugin.api import check_state_dict, load_matcher

    source_path = Path(source)
    if not source_path.exists() and ("/" in str(source) or str(source).endswith(".ckpt")):
        raise FileNotFoundError(f"init_from {source} does not exist")
    state_dict = load_matcher(source).matcher.state_dict()
    check_state_dict(model.matcher, state_dict, str(source),
                     getattr(model, "hparams", {}).get("matcher_conf", {}) or {})
    model.matcher.load_state_dict(state_dict)
    log.info("Initialised the matcher from %s (%d tensors)", source, len(state_dict))


def train(cfg: DictConfig) -> dict[str, float]:
    """Fit (when the matcher is trainable) and test the configured matcher.

    Returns:
        Every metric the trainer logged (``train/...``, ``val/...``, ``test/...``) as floats.
    """
    register_resolvers()
    if cfg.get("seed") is not None:
        L.seed_everything(cfg.seed, workers=True)
    cfg = apply_model_overrides(cfg)

    log.info("Instantiating datamodule <%s>", cfg.data._target_)
    datamodule: L.LightningDataModule = hydra.utils.instantiate(cfg.data, _convert_="all")
    log.info("Instantiating model <%s>", cfg.model.get("matcher", cfg.model._target_))
    model: L.LightningModule = hydra.utils.instantiate(cfg.model, _convert_="all")
    callbacks = instantiate_group(cfg.get("callbacks"))
    loggers = instantiate_group(cfg.get("logger"))
    trainer = make_trainer(cfg, callbacks, loggers)
    for logger in loggers:
        logger.log_hyperparams(OmegaConf.to_container(cfg, resolve=True))

    given_ckpt = resolve_ckpt_path(cfg.get("ckpt_path"),
                                   [cfg.paths.output_dir, Path(cfg.paths.log_dir) / cfg.task_name])
    if cfg.get("init_from") and given_ckpt is None:
        init_weights(model, str(cfg.init_from))
    trainable = bool(getattr(model, "trainable", True))
    fitted = False
    if cfg.get("train") and trainable:
        # weights_only: a checkpoint is data; never run code from its pickle.
        trainer.fit(model=model, datamodule=datamodule, ckpt_path=given_ckpt, weights_only=True)
        fitted = True
    elif cfg.get("train"):
        log.info("Matcher %s has nothing to train; skipping fit", cfg.model.get("matcher"))
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items()}

    if cfg.get("test"):
        ckpt_path = None
        if fitted and trainer.checkpoint_callback is not None:
            ckpt_path = trainer.checkpoint_callback.best_model_path or None
        elif not fitted:
            ckpt_path = given_ckpt
        if fitted and ckpt_path is None:
            log.warning("No best checkpoint found; testing the current weights")
        trainer.test(model=model, datamodule=datamodule, ckpt_path=ckpt_path, weights_only=True)
        metrics.update({k: float(v) for k, v in trainer.callback_metrics.items()})
    return metrics


@hydra.main(version_base="1.3", config_path="conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    metrics = train(cfg)
    return metrics.get(cfg.get("optimized_metric"))


if __name__ == "__main__":
    main()
