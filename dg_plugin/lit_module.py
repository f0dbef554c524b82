"""The one LightningModule shared by every matcher of the zoo."""

from __future__ import annotations

import fnmatch
import time
from typing import Any, Callable, Sequence

import torch
from lightning import LightningModule
from torch import Tensor

import dg_plugin
from dg_plugin.registry import get_matcher


def _plain(value: Any) -> Any:
    """OmegaConf containers -> plain Python, so checkpoints load with ``weights_only=True``."""
    try:
        from omegaconf import DictConfig, ListConfig, OmegaConf
    except ImportError:  # pragma: no cover - hydra is a dependency
        return value
    if isinstance(value, (DictConfig, ListConfig)):
        return OmegaConf.to_container(value, resolve=True)
    return value


def _freeze_patterns(patterns: Any) -> list[str]:
    """``patterns`` (None, or a list of strings, OmegaConf's included) as a plain list."""
    patterns = _plain(patterns)
    if patterns is None:
        return []
    if isinstance(patterns, str) or not isinstance(patterns, (list, tuple)) or not all(
            isinstance(pattern, str) for pattern in patterns):
        raise TypeError(f"freeze must be a list of parameter name patterns, got {patterns!r}")
    return list(patterns)


def freeze_parameters(module: torch.nn.Module, patterns: Sequence[str]) -> list[str]:
    """Stop the gradient of every parameter of ``module`` whose name matches one of the
    ``fnmatch`` ``patterns``; the frozen names, in the module's order.

    Raises:
        TypeError: ``patterns`` is a single string, or holds something other than strings.
        ValueError: a pattern names no parameter (``freeze``: the valid names are
            ``module.named_parameters()``'s).
    """
    patterns = _freeze_patterns(patterns)
    names = [name for name, _ in module.named_parameters()]
    for pattern in patterns:
        if not any(fnmatch.fnmatchcase(name, pattern) for name in names):
            roots = sorted({name.split(".")[0] for name in names})
            raise ValueError(f"freeze pattern {pattern!r} names no parameter of the matcher; "
                             f"its parameters start with {roots}")
    frozen = []
    for name, parameter in module.named_parameters():
        if any(fnmatch.fnmatchcase(name, pattern) for pattern in patterns):
            parameter.requires_grad_(False)
            frozen.append(name)
    return frozen


def has_moving_labels(batch: dict[str, Any]) -> bool:
    """Whether the batch says which keypoints moved (``moving0`` and ``moving1``: the street
    scenes; photographs carry none)."""
    return batch.get("moving0") is not None and batch.get("moving1") is not None


def batch_labeled(batch: dict[str, Any]) -> bool:
    """Whether the batch's pairs carry labels to learn from: False where every pair is marked
    ``labeled = False`` (:class:`datamodules.mixed.WithoutLabels`); a batch mixing both is
    refused (its loss would weigh the pairs unequally)."""
    flags = batch.get("labeled")
    if flags is None:
        return True
    flags = [bool(flag) for flag in (flags if isinstance(flags, (list, tuple)) else [flags])]
    if len(set(flags)) > 1:
        raise ValueError("a training batch mixes pairs with and without labels (labeled); "
                         "give each batch pairs of one kind")
    return flags[0]


class MatcherModule(LightningModule):
    """Trains, validates and tests any registered matcher.

    Args:
        matcher: the zoo name of the matcher (see :func:`dg_plugin.registry.list_matchers`).
        matcher_conf: keyword arguments of the matcher's constructor.
        optimizer: a partial ``torch.optim`` constructor taking the parameters
            (Hydra ``_partial_: true``); Adam with lr 1e-4 when None.
        scheduler: an optional partial LR-scheduler constructor taking the optimizer.
        scheduler_interval: ``"epoch"`` or ``"step"``, how often the scheduler steps.
        teacher: distillation: a zoo name or exported folder (:func:`dg_plugin.load_matcher`)
            whose assignments the matcher learns too (:func:`dg_plugin.losses.
            distillation_loss`), on the same keypoints. It runs frozen in eval mode, is not
            saved in checkpoints and costs its forward pass per training batch.
        distill_weight: weight of the distillation term (with a teacher).
        label_weight: weight of the matcher's own loss against the labels; 0 with a teacher
            learns from the teacher alone (pairs without labels).
        teacher_refuses_moving: send the keypoints that a batch labels moving (``moving0/1``)
            to the teacher's dustbin before distilling (:func:`dg_plugin.losses.
            refuse_moving`): a teacher that matches moving objects (LighterGlue) then teaches
            only its static matches. Batches without moving labels (photographs) are distilled
            as they are.
        distill_moving_batches: False leaves the distillation term out of every batch that
            carries moving labels (the street scenes): the teacher teaches the photographs and
            the labels alone the streets.
        freeze: ``fnmatch`` patterns of the matcher's parameter names (``"layers.*"``,
            ``"input_projection.*"``) that training leaves as they are (no gradient, not given
            to the optimizer); each must name at least one parameter. None or empty: every
            parameter is trained.

    ``validation_step`` and ``test_step`` return ``{"pred", "batch", "matcher_seconds"}`` for the
    metric callbacks; ``matcher_seconds`` is the wall-clock time of the matcher's forward pass on
    the batch (features and loss excluded; CUDA is synchronised around it).
    A training batch whose loss is not finite is skipped and counted in ``train/skipped_batches``.
    """

    def __init__(self, matcher: str, matcher_conf: dict[str, Any] | None = None,
                 optimizer: Callable[..., torch.optim.Optimizer] | None = None,
                 scheduler: Callable[..., Any] | None = None,
                 scheduler_interval: str = "epoch", teacher: str | None = None,
                 distill_weight: float = 1.0, label_weight: float = 1.0,
                 teacher_refuses_moving: bool = False,
                 distill_moving_batches: bool = True,
                 freeze: Sequence[str] | None = None) -> None:
        super().__init__()
        matcher_conf = dict(_plain(matcher_conf) or {})
        for name, value in (("distill_weight", distill_weight), ("label_weight", label_weight)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        if teacher is None and label_weight == 0:
            raise ValueError("label_weight=0 leaves nothing to learn without a teacher")
        if teacher is None and (teacher_refuses_moving or not distill_moving_batches):
            raise ValueError("teacher_refuses_moving and distill_moving_batches=False need a "
                             "teacher: set teacher")
        frozen = _freeze_patterns(freeze)
        # recorded only when used, so that checkpoints without it load in earlier versions
        self.save_hyperparameters({"matcher": matcher, "matcher_conf": matcher_conf,
                                   "scheduler_interval": scheduler_interval,
                                   "teacher": teacher, "distill_weight": distill_weight,
                                   "label_weight": label_weight,
                                   "teacher_refuses_moving": teacher_refuses_moving,
                                   "distill_moving_batches": distill_moving_batches,
                                   **({"freeze": frozen} if frozen else {})})
        self.matcher = get_matcher(matcher, **matcher_conf)
        freeze_parameters(self.matcher, frozen)
        # a plain attribute, not a submodule: not trained, not in the checkpoint's state_dict
        teacher_module = None
        if teacher is not None:
            from dg_plugin.api import load_matcher

            teacher_module = load_matcher(teacher)
            for parameter in teacher_module.parameters():
                parameter.requires_grad_(False)
        object.__setattr__(self, "_teacher", teacher_module)
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.skipped_batches = 0

    @property
    def trainable(self) -> bool:
        return bool(getattr(self.matcher, "trainable", True)) and any(
            p.requires_grad for p in self.matcher.parameters())

    def forward(self, batch: dict[str, Any]) -> dict[str, Any]:
        return self.matcher(batch)

    def _distillation(self, pred: dict[str, Any], batch: dict[str, Any]
                      ) -> tuple[Tensor, dict[str, Tensor]]:
        """The teacher's assignments on the batch and :func:`distillation_loss` against them."""
        from dg_plugin.losses import distillation_loss, refuse_moving

        with torch.no_grad():
            target = self._teacher.to(self.device).eval().matcher(batch)["log_assignment"]
        if self.hparams.teacher_refuses_moving and has_moving_labels(batch):
            target = refuse_moving(target, batch["moving0"], batch["moving1"], batch["ptr0"],
                                   batch["ptr1"])
        return distillation_loss(pred["log_assignment"], target)

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> Tensor | None:
        pred = self.matcher(batch)
        label_weight = self.hparams.label_weight
        if not batch_labeled(batch):
            if self._teacher is None:
                raise ValueError("a training batch of pairs without labels (labeled=False, "
                                 "data.secondary_labels=false) needs a teacher: set "
                                 "model.teacher")
            label_weight = 0.0  # learnt from the teacher alone
        if label_weight > 0:
            loss, terms = self.matcher.loss(pred, batch)
            loss = label_weight * loss
        else:
            loss, terms = 0.0, {}
        if self._teacher is not None and (self.hparams.distill_moving_batches
                                          or not has_moving_labels(batch)):
            distill, distill_terms = self._distillation(pred, batch)
            loss = loss + self.hparams.distill_weight * distill
            terms = {**terms, **distill_terms}
        elif label_weight == 0:
            raise ValueError("a batch without labels but with moving flags has nothing to learn "
                             "with distill_moving_batches=False")
        batch_size = int(batch["num_pairs"])
        if not torch.isfinite(loss):
            self.skipped_batches += 1
            self.log("train/skipped_batches", float(self.skipped_batches), batch_size=batch_size)
            return None  # Lightning skips the optimizer step for this batch
        self.log("train/loss", loss, prog_bar=True, batch_size=batch_size)
        for name, value in terms.items():
            self.log(f"train/{name}", value, batch_size=batch_size)
        return loss

    def _timed_forward(self, batch: dict[str, Any]) -> tuple[dict[str, Any], float]:
        """The matcher's output and its wall-clock time in seconds (device work included)."""
        synchronize = self.device.type == "cuda" and torch.cuda.is_available()
        if synchronize:
            torch.cuda.synchronize(self.device)
        start = time.perf_counter()
        pred = self.matcher(batch)
        if synchronize:
            torch.cuda.synchronize(self.device)
        return pred, time.perf_counter() - start

    def _eval_step(self, batch: dict[str, Any], stage: str) -> dict[str, Any]:
        pred, seconds = self._timed_forward(batch)
        if self.trainable:
            loss, _ = self.matcher.loss(pred, batch)
            if torch.isfinite(loss):
                self.log(f"{stage}/loss", loss, prog_bar=stage == "val",
                         batch_size=int(batch["num_pairs"]), sync_dist=True)
        return {"pred": pred, "batch": batch, "matcher_seconds": seconds}

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any]:
        return self._eval_step(batch, "val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any]:
        return self._eval_step(batch, "test")

    def configure_optimizers(self) -> Any:
        params = [p for p in self.parameters() if p.requires_grad]
        factory = self.optimizer_factory or (lambda p: torch.optim.Adam(p, lr=1e-4))
        optimizer = factory(params)
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer)
        return {"optimizer": optimizer,
                "lr_scheduler": {"scheduler": scheduler, "monitor": "val/loss",
                                 "interval": self.hparams.scheduler_interval}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["dg_plugin_version"] = dg_plugin.__version__
        checkpoint["matcher"] = self.hparams.matcher
        checkpoint["matcher_conf"] = dict(self.hparams.matcher_conf)

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint of another matcher or architecture, naming the mismatch.

        Lightning calls this before loading the weights (``trainer.fit(ckpt_path=...)``,
        ``load_from_checkpoint``). Differences of ``matcher_conf`` that leave every weight's
        name and shape unchanged (e.g. ``filter_threshold``) are allowed: this module's value wins.
        """
        saved_matcher = checkpoint.get("matcher")
        if saved_matcher is not None and saved_matcher != self.hparams.matcher:
            raise ValueError(f"the checkpoint holds matcher {saved_matcher!r} but this module "
                             f"builds {self.hparams.matcher!r}")
        state = checkpoint.get("state_dict")
        if state is None:
            return
        own = self.state_dict()
        mismatched = sorted(set(own) ^ set(state)) + [
            key for key in own if key in state and own[key].shape != state[key].shape]
        if not mismatched:
            return
        saved_conf = dict(checkpoint.get("matcher_conf") or {})
        conf = dict(self.hparams.matcher_conf)
        unset = "<unset>"
        differences = [f"{key}: checkpoint {saved_conf.get(key, unset)!r}, "
                       f"model {conf.get(key, unset)!r}"
                       for key in sorted(set(saved_conf) | set(conf))
                       if saved_conf.get(key, unset) != conf.get(key, unset)]
        first = mismatched[0]
        detail = (f"{first}: checkpoint {tuple(state[first].shape)}, model "
                  f"{tuple(own[first].shape)}" if first in state and first in own
                  else f"{first} is in only one of them")
        raise ValueError(f"the {self.hparams.matcher} checkpoint has another architecture than "
                         f"this module; matcher_conf differs in "
                         f"{'; '.join(differences) or 'nothing (the weights still differ)'}. "
                         f"{len(mismatched)} weights do not fit, e.g. {detail}")

