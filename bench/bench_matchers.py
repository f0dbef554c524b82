"""Matchers of bench/bench.py: the zoo's random-weight matchers at the published sizes (and
kornia's LightGlue), and the pretrained ones of ``--inputs real``."""

from __future__ import annotations

import argparse
from typing import Any, Callable

import torch

from bench_inputs import DESCRIPTOR_DIM, DISK_DIM, SIFT_DIM


MATCHERS = ("dynamicglue", "lightglue", "kornia_lightglue", "superglue", "mnn")
VARIANTS = {"dynamicglue": ("fast", "torch", "compiled", "pyg"), "lightglue": ("full",),
            "kornia_lightglue": ("full", "adaptive"), "superglue": ("default",),
            "mnn": ("default",)}
TRAIN_MATCHERS = (("dynamicglue", "fast"), ("dynamicglue", "pyg"), ("lightglue", "full"))
# The slowest entries at 4096 (SuperGlue about a minute per call on 2 cores); kornia's LightGlue at
# full depth, the reference of the ratio column, stays.
DEFAULT_SKIP = ("superglue:default@4096", "lightglue:full@4096", "kornia_lightglue:adaptive@4096")
# The tuned-allocator rerun times these by default (the whole zoo twice would not fit 10 min).
TUNED_MATCHERS = ("dynamicglue", "kornia_lightglue")
# ... and not these variants (the reference and compiled paths are not what the allocator is
# about, and the rerun must keep make bench near 10 minutes).
TUNED_SKIP = ("dynamicglue:compiled", "dynamicglue:pyg", "kornia_lightglue:adaptive")


# Matchers -----------------------------------------------------------------------------------

def build_matcher(model: str, variant: str, input_dim: int = DESCRIPTOR_DIM
                  ) -> tuple[torch.nn.Module, Callable[[dict], Any]]:
    """The matcher at its published default size (``d = 256``) and a function ``pair -> output``.

    ``input_dim`` other than 256 gives the learned matchers (kornia's LightGlue included) their
    linear input projection ``input_dim -> 256``.
    """
    torch.manual_seed(0)
    projection = None if input_dim == DESCRIPTOR_DIM else input_dim
    if model == "dynamicglue":
        from dg_plugin import native
        from dg_plugin.models.dynamicglue import DynamicGlue
        matcher = DynamicGlue(fast_path="fast" if variant == "torch" else variant,
                              input_dim=projection)
        if variant != "torch":
            return matcher, matcher

        def run_without_kernels(pair: dict[str, Any]) -> Any:
            with native.disabled():
                return matcher(pair)
        return matcher, run_without_kernels
    if model == "lightglue":
        from dg_plugin.models.lightglue import LightGlue
        matcher = LightGlue(depth_confidence=-1.0, width_confidence=-1.0, input_dim=projection)
        return matcher, matcher
    if model == "kornia_lightglue":
        from kornia.feature import LightGlue as KorniaLightGlue
        adaptive = {"full": dict(depth_confidence=-1.0, width_confidence=-1.0),
                    "adaptive": {}}[variant]
        # features=None builds random weights and downloads nothing (tests/test_lightglue.py).
        matcher = KorniaLightGlue(features=None, input_dim=input_dim, **adaptive)

        def run(pair: dict[str, Any]) -> Any:
            return matcher({f"image{side}": {
                "keypoints": pair[f"keypoints{side}"][None],
                "descriptors": pair[f"descriptors{side}"][None],
                "image_size": pair[f"image_size{side}"][None]} for side in "01"})
        return matcher, run
    if model == "superglue":
        from dg_plugin.models.superglue import SuperGlue
        matcher = SuperGlue(input_dim=projection)
        return matcher, matcher
    if model == "mnn":
        from dg_plugin.models.mnn import MutualNearestNeighbor
        matcher = MutualNearestNeighbor()
        return matcher, matcher
    raise ValueError(f"unknown matcher {model!r}; choose from {MATCHERS}")


def input_dim(args: argparse.Namespace) -> int:
    return SIFT_DIM if args.arch_inputs == "street" else DESCRIPTOR_DIM


def skipped(args: argparse.Namespace, model: str, variant: str, n: int | None = None) -> bool:
    """``--skip`` entries ``model:variant`` (every size) or ``model:variant@N``."""
    return (f"{model}:{variant}" in args.skip
            or (n is not None and f"{model}:{variant}@{n}" in args.skip))


# Against the pretrained LightGlue (--inputs real) -------------------------------------------

LIGHTGLUE_MODES = {"adaptive": dict(depth_confidence=0.95, width_confidence=0.99),  # shipped
                   "full": dict(depth_confidence=-1.0, width_confidence=-1.0)}
# model, variant: the pretrained LightGlue on DISK (ours through the zoo when it has it, and
# kornia's, the implementation users run) and DynamicGlue's native fast path.
REAL_MATCHERS = (("lightglue", "adaptive"), ("lightglue", "full"),
                 ("kornia_lightglue", "adaptive"), ("kornia_lightglue", "full"),
                 ("dynamicglue", "fast"))
REAL_REFERENCE = "kornia_lightglue"  # the LightGlue of the ratio columns
# Ours duplicates kornia's work with the same weights; at 4096 it would add about a minute to
# make bench (as in the random-weight tables, where it is skipped at 4096 too).
DEFAULT_REAL_SKIP = ("lightglue:adaptive@4096", "lightglue:full@4096")
REAL_COLUMNS = ("pair", "image_set", "model", "variant", "weights", "device", "threads",
                "num_keypoints", "keypoints0", "keypoints1", "repeats", "median_ms", "p10_ms",
                "p90_ms", "stop", "kept", "matches", "allocator")


def pretrained_kornia_lightglue(variant: str, weights: str = "disk") -> torch.nn.Module:
    """``kornia.feature.LightGlue`` with the authors' weights ``weights`` (a key of
    :data:`dg_plugin.models.lightglue.PRETRAINED`: ``disk`` or ``xfeat``'s LighterGlue, read by
    ``dg_plugin.weights``, no download) in mode ``variant``: a key of :data:`LIGHTGLUE_MODES`,
    or ``"authors"`` for the weights' own inference settings (LighterGlue: no early exit)."""
    from kornia.feature import LightGlue as KorniaLightGlue

    from dg_plugin.models.lightglue import pretrained_config
    from dg_plugin.weights import load_weights

    preset = pretrained_config(weights)
    mode = (dict(depth_confidence=preset.depth_confidence,
                 width_confidence=preset.width_confidence) if variant == "authors"
            else LIGHTGLUE_MODES[variant])
    matcher = KorniaLightGlue(features=None, input_dim=preset.input_dim,
                              descriptor_dim=preset.descriptor_dim, n_layers=preset.n_layers,
                              num_heads=preset.num_heads, filter_threshold=preset.filter_threshold,
                              **mode)
    # LighterGlue's file holds XFeat's extractor too, its matcher under "matcher."
    state_dict = {key.removeprefix("matcher."): value
                  for key, value in load_weights(preset.weights_file).items()
                  if not key.startswith("extractor.")}
    for layer in range(matcher.conf.n_layers):  # the renames of kornia's own loader
        for block in ("self_attn", "cross_attn"):
            state_dict = {key.replace(f"{block}.{layer}.", f"transformers.{layer}.{block}."):
                          value for key, value in state_dict.items()}
    # The checkpoint's scalar log_assignment.{i}.r (all 1) is used by no implementation.
    state_dict = {key: value for key, value in state_dict.items()
                  if not (key.startswith("log_assignment.") and key.endswith(".r"))}
    missing, unexpected = matcher.load_state_dict(state_dict, strict=False)
    buffers = {name for name, _ in matcher.named_buffers()}
    if unexpected or set(missing) - buffers:
        raise ValueError(f"{preset.weights_file} does not fit kornia's LightGlue: missing "
                         f"{sorted(set(missing) - buffers)}, unexpected {sorted(unexpected)}")
    return matcher.eval()


def pretrained_project_lightglue(variant: str) -> torch.nn.Module | None:
    """Our LightGlue with the authors' DISK weights from the zoo (``load_matcher(
    "lightglue-disk")``), or None while the zoo has no such entry."""
    from dg_plugin import load_matcher

    try:
        return load_matcher("lightglue-disk", **LIGHTGLUE_MODES[variant]).matcher
    except ValueError as error:
        if "lightglue-disk" not in str(error):
            raise
        return None


def build_dynamicglue(weights: str | None) -> tuple[torch.nn.Module, str]:
    """DynamicGlue (native fast path) at ``input_dim=128``: ``"random"`` / None = the default
    (paper-size) architecture with random weights, else those of a checkpoint / exported folder /
    zoo name (default ``dynamicglue-disk``); and a label of the weights."""
    if weights in (None, "random"):
        from dg_plugin.models.dynamicglue import DynamicGlue

        torch.manual_seed(0)
        return DynamicGlue(fast_path="fast", input_dim=DISK_DIM).eval(), "random"
    from dg_plugin import load_matcher

    matcher = load_matcher(weights, fast_path="fast").matcher
    if getattr(matcher, "input_dim", None) != DISK_DIM:
        raise ValueError(f"--dynamicglue-weights {weights}: the matcher takes descriptors of dim "
                         f"{getattr(matcher, 'input_dim', None)}, DISK's are {DISK_DIM}")
    return matcher.eval(), str(weights)


def build_real_matchers(args: argparse.Namespace) -> dict[
        tuple[str, str], tuple[torch.nn.Module, Callable[[dict], Any], str]]:
    """``(model, variant) -> (module, pair -> output, weights label)`` of
    :data:`REAL_MATCHERS`."""
    built: dict[tuple[str, str], tuple[torch.nn.Module, Callable[[dict], Any], str]] = {}
    for model, variant in REAL_MATCHERS:
        if f"{model}:{variant}" in args.real_skip:
            continue
        if model == "lightglue":
            matcher = pretrained_project_lightglue(variant)
            if matcher is None:
                print("bench.py: the zoo has no lightglue-disk yet; timing kornia's pretrained "
                      "LightGlue only", flush=True)
                continue
            built[model, variant] = (matcher, matcher, "lightglue-disk")
        elif model == "kornia_lightglue":
            matcher = pretrained_kornia_lightglue(variant)

            def run(pair: dict[str, Any], matcher: torch.nn.Module = matcher) -> Any:
                return matcher({f"image{side}": {
                    "keypoints": pair[f"keypoints{side}"][None],
                    "descriptors": pair[f"descriptors{side}"][None],
                    "image_size": pair[f"image_size{side}"][None]} for side in "01"})
            built[model, variant] = (matcher, run, "lightglue-disk")
        else:
            matcher, label = build_dynamicglue(args.dynamicglue_weights)
            built[model, variant] = (matcher, matcher, label)
    return built


def lightglue_diagnostics(out: dict[str, Any]) -> tuple[int | None, float | None]:
    """LightGlue's ``stop`` (layers run) and the mean over both images of the keypoints still in
    the last layer run (kornia: ``prune0/1``, ours: ``layers0/1``); None for other matchers."""
    if out.get("stop") is None:
        return None, None
    stop = int(torch.as_tensor(out["stop"]).max())
    for keys in (("prune0", "prune1"), ("layers0", "layers1")):
        if keys[0] in out:
            kept = []
            for key in keys:
                values = torch.as_tensor(out[key]).reshape(-1)
                # The survivors carry the largest count (every value when nothing is pruned).
                kept.append(int((values == values.max()).sum()) if values.numel() else 0)
            return stop, sum(kept) / 2
    return stop, None
