"""What the entry points share: composing configs, building trainers, training and evaluating.

``train(cfg)`` (``dg-train``, ``python train.py``) fits and tests a configured matcher;
``evaluate(cfg)`` (``dg-eval``, ``python eval.py``) tests one with its weights (a checkpoint,
a training run or multirun folder, or pretrained weights). Both are plain functions that tests
and tools call with a composed config (:func:`compose_config`).

The configs (``conf/``), datamodules and callbacks are the Hydra application around the
library: in a checkout they are the top-level folders, in an installed wheel they live under
``dg_plugin/_app/``. :func:`app_root` finds them and :func:`use_app` puts them on ``sys.path``
(what ``python train.py`` does for a checkout) before a config that names them is instantiated.
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

import hydra
import lightning as L
from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)

MATCHER_CONF_PREFIX = "model.matcher_conf."


def app_root() -> Path:
    """The folder that holds ``conf/``, ``datamodules/`` and ``callbacks/``: the checkout's root,
    or ``dg_plugin/_app`` of an installed wheel."""
    package = Path(__file__).resolve().parent
    for root in (package / "_app", package.parent):
        if (root / "conf" / "train.yaml").is_file():
            return root
    raise FileNotFoundError(f"no conf/train.yaml in {package / '_app'} or {package.parent}: "
                            f"dg_plugin is installed without its configs")


def conf_dir() -> Path:
    """The Hydra config folder (``<app_root>/conf``)."""
    return app_root() / "conf"


def use_app() -> Path:
    """Put :func:`app_root` first on ``sys.path`` (``datamodules``, ``callbacks`` importable) and
    return it; the dg-* commands call this before Hydra instantiates anything."""
    root = str(app_root())
    if root not in sys.path:
        sys.path.insert(0, root)
    return Path(root)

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
    use_app()
    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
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
    use_app()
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


# Evaluation -----------------------------------------------------------------------------------


def best_checkpoint(run_dir: Path) -> Path | None:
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
    found = best_checkpoint(path)
    if found is not None:
        return found
    jobs = sorted(p for p in path.iterdir() if p.is_dir() and p.name.split("_", 1)[-1] == model
                  and p.name.split("_", 1)[0].isdigit())
    checkpoints = [c for c in (best_checkpoint(job) for job in jobs) if c is not None]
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
                f"model={name} is a learned matcher and got no weights for it: pass "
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
    use_app()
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
