"""Where LightGlue-family matchers spend their forward: ms and share per stage.

::

    python bench/profile_lg.py                                  # v2 and kornia's LightGlue
    python bench/profile_lg.py --sizes 512,2048 --pairs viewpoint
    python bench/profile_lg.py --matchers 'kornia-lightglue-disk,dynamicglue-lg-disk,dynamicglue-lg-disk@cross_graph=once'
    python bench/profile_lg.py --matchers 'kornia-lightglue-disk,logs/release/disk/<run>/checkpoints/<best>.ckpt'
    python bench/profile_lg.py --features xfeat --sizes 1024,2048   # LighterGlue, dynamicglue-xfeat

Stages, timed exclusively (a stage inside another counts for itself only):

- ``graphs``: the cross graph (similarity, top-k, union; its restriction after pruning) and
  the self graph (kNN and anchors; rebuilt after pruning);
- ``F``: the fundamental matrix of the descriptors' mutual nearest neighbours and the edge
  features of the cross edges;
- ``self`` / ``cross``: the attention blocks without their feed-forward networks;
- ``FFN``: the feed-forward networks of both blocks;
- ``head``: the assignment heads (the last layer's scores and matches);
- ``pruning``: the matchability of each point and the keep rule;
- ``exit``: the confidence tokens and the early-exit rule;
- ``other``: the rest of the forward (input projection, rotary encoding, index copies after
  pruning, outputs).

Kornia's LightGlue (the authors' DISK weights, adaptive, the reference of ``make bench``) has
no graphs and no ``F``. A matcher is a zoo name with optional inference arguments
(``name@key=value+key=value``, as ``bench/equal_time.py``), a checkpoint or an exported folder.
Inputs: the real pairs of ``make bench`` (the static camera of ``vtest.avi`` and graf1 ->
graf3; skimage's fallbacks without Debian's opencv-doc). ``--features disk`` (default): DISK
at 1280 px, the N strongest keypoints (``make bench``'s inputs); ``--features xfeat``: XFeat
through ``dg_plugin.extract`` at 640 px, as ``bench/end_to_end.py`` extracts for its gates,
with the authors' LighterGlue (``lighterglue-xfeat``) and ``dynamicglue-xfeat`` by default.
Each matcher runs once for warm-up, then ``--repeats`` times interleaved with the
others; the table holds the median per stage of the runs (the stage wrappers add a few
per cent). The total column is the wall time of the wrapped forward.

Two columns compare every row with the first matcher's row of the same pair and N (the
reference): ``x ref``, its total over the row's; and ``x ref, cross free``, its total over
the row's total less the graphs, ``F`` and cross attention, the speed-up the row would have if
its cross graph and cross attention cost nothing. Whatever the cross graph is made of, a model
with the row's layers, exit and pruning is no faster than that. Prints markdown and writes it
with the JSON to ``--out``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_inputs import add_real_pair_arguments, real_pair_arguments  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("graphs", "F", "self", "cross", "FFN", "head", "pruning", "exit", "other")
# what a sparse cross graph can make cheaper: the graph, its epipolar features, the attention
CROSS_STAGES = ("graphs", "F", "cross")
DEFAULT_MATCHERS = {"disk": ("kornia-lightglue-disk", "dynamicglue-lg-disk"),
                    "xfeat": ("lighterglue-xfeat", "dynamicglue-xfeat")}
XFEAT_RESIZE = 640  # the longer side of bench/end_to_end.py's extraction


class StageTimer:
    """Exclusive wall time per stage: a stage entered inside another is subtracted from it."""

    def __init__(self) -> None:
        self.totals: dict[str, float] = defaultdict(float)
        self._children: list[float] = []

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        self._children.append(0.0)
        try:
            yield
        finally:
            elapsed = time.perf_counter() - start
            inner = self._children.pop()
            self.totals[name] += elapsed - inner
            if self._children:
                self._children[-1] += elapsed

    def wrap(self, name: str, function: Callable) -> Callable:
        def timed(*args: Any, **kwargs: Any) -> Any:
            with self.stage(name):
                return function(*args, **kwargs)
        timed.__wrapped__ = function
        return timed

    def reset(self) -> None:
        self.totals = defaultdict(float)


def _wrap_method(timer: StageTimer, owner: Any, attribute: str, stage: str) -> None:
    setattr(owner, attribute, timer.wrap(stage, getattr(owner, attribute)))


def instrument_kornia(model: torch.nn.Module, timer: StageTimer) -> list[Callable[[], None]]:
    """Stage wrappers on a ``kornia.feature.LightGlue``; returns the undo callables."""
    import kornia.feature.lightglue as kornia_lightglue

    for layer in model.transformers:
        _wrap_method(timer, layer.self_attn, "forward", "self")
        _wrap_method(timer, layer.cross_attn, "forward", "cross")
        _wrap_method(timer, layer.self_attn.ffn, "forward", "FFN")
        _wrap_method(timer, layer.cross_attn.ffn, "forward", "FFN")
    for head in model.log_assignment:
        _wrap_method(timer, head, "forward", "head")
        _wrap_method(timer, head, "get_matchability", "pruning")
    for token in model.token_confidence:
        _wrap_method(timer, token, "forward", "exit")
    _wrap_method(timer, model, "get_pruning_mask", "pruning")
    _wrap_method(timer, model, "check_if_stop", "exit")
    original = kornia_lightglue.filter_matches
    kornia_lightglue.filter_matches = timer.wrap("head", original)
    return [lambda: setattr(kornia_lightglue, "filter_matches", original)]


def instrument_zoo(model: torch.nn.Module, timer: StageTimer) -> list[Callable[[], None]]:
    """Stage wrappers on the zoo's :class:`~dg_plugin.models.lightglue.LightGlue` or
    :class:`~dg_plugin.models.dynamicglue_lg.DynamicGlueLG`; returns the undo callables."""
    import dg_plugin.models.dynamicglue_lg as lg

    for layer in model.layers:
        _wrap_method(timer, layer.self_block, "forward", "self")
        _wrap_method(timer, layer.cross_block, "forward", "cross")
        _wrap_method(timer, layer.self_block.ffn, "forward", "FFN")
        _wrap_method(timer, layer.cross_block.ffn, "forward", "FFN")
    for head in model.heads:
        _wrap_method(timer, head, "forward", "head")
        _wrap_method(timer, head, "match", "head")
    _wrap_method(timer, model, "_pruned_assignment", "head")
    _wrap_method(timer, model, "_keep", "pruning")
    _wrap_method(timer, model, "_token_confidence", "exit")
    _wrap_method(timer, model, "_should_stop", "exit")
    undo: list[Callable[[], None]] = []
    if isinstance(model, lg.DynamicGlueLG):
        _wrap_method(timer, model, "_self_graph", "graphs")
        _wrap_method(timer, model, "_pair_geometry", "F")
        _wrap_method(timer, model, "_edge_features", "F")
        for name, stage in (("union_cross_edges", "graphs"), ("restrict_edges", "graphs"),
                            ("sparse_self_block", "self"), ("native_cross_block", "cross"),
                            ("sparse_cross_block", "cross")):
            original = getattr(lg, name)
            setattr(lg, name, timer.wrap(stage, original))
            undo.append(lambda name=name, original=original: setattr(lg, name, original))
    return undo


def build(spec: str, timer: StageTimer) -> tuple[Callable[[dict], Any], list[Callable[[], None]]]:
    """``inputs -> outputs`` of ``spec`` with its stages instrumented, and the undo callables."""
    import equal_time

    name, arguments = equal_time.matcher_spec(spec)
    if name == equal_time.KORNIA_LIGHTGLUE:
        from bench_matchers import pretrained_kornia_lightglue

        model = pretrained_kornia_lightglue("adaptive")
        undo = instrument_kornia(model, timer)

        def run(inputs: dict[str, Any]) -> Any:
            return model({key: {"keypoints": image["keypoints"][None],
                                "descriptors": image["descriptors"][None],
                                "image_size": image["image_size"][None]}
                          for key, image in inputs.items()})
        return run, undo
    from dg_plugin import load_matcher

    matcher = load_matcher(name, **arguments)
    model = matcher.matcher
    undo = instrument_zoo(model, timer)
    match = model.match
    last: dict[str, Any] = {}

    def recorded(data: dict[str, Any]) -> dict[str, Any]:
        last["pred"] = match(data)
        return last["pred"]
    model.match = recorded

    def run(inputs: dict[str, Any]) -> Any:
        return {**matcher(inputs), "stop": last["pred"]["stop"]}  # the layers run
    return run, undo


def input_pairs(features: str) -> Callable[[str, int], dict[str, Any]]:
    """``(pair, N) -> inputs`` in ``load_matcher``'s layout: the real pair's ``features``
    (``disk``: ``make bench``'s cached DISK keypoints at 1280 px; ``xfeat``: extracted at
    :data:`XFEAT_RESIZE` px as ``bench/end_to_end.py`` does)."""
    from bench_inputs import make_real_images, real_features, real_image_set, real_photographs

    if features == "disk":
        disk = real_features(ROOT / ".cache" / "bench", real_image_set("auto"))
        return lambda pair, n: make_real_images(n, pair, disk)
    if features == "xfeat":
        from end_to_end import extract_pair

        photos = real_photographs(real_image_set("auto"))
        return lambda pair, n: extract_pair(photos[pair]["images"], photos[pair]["timestamps"],
                                            "xfeat", n, XFEAT_RESIZE)
    raise ValueError(f"features must be one of {sorted(DEFAULT_MATCHERS)}, got {features!r}")


def add_reference_ratios(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Set ``x_ref`` and ``x_ref_cross_free`` (module docstring) on every row, against the
    first row of its ``(pair, size)``; returns ``rows``."""
    references: dict[tuple[str, int], dict[str, Any]] = {}
    for row in rows:
        reference = references.setdefault((row["pair"], row["size"]), row)
        dense = row["total"] - sum(row[stage] for stage in CROSS_STAGES)
        row["x_ref"] = reference["total"] / row["total"]
        row["x_ref_cross_free"] = reference["total"] / dense
    return rows


def profile(specs: Sequence[str], sizes: Sequence[int], pairs: Sequence[str], repeats: int,
            threads: int, features: str = "disk") -> list[dict[str, Any]]:
    torch.set_num_threads(threads)
    make_inputs = input_pairs(features)
    timer = StageTimer()
    matchers, undo = {}, []
    for spec in specs:
        matchers[spec], undone = build(spec, timer)
        undo += undone
    rows = []
    try:
        for pair_name in pairs:
            for n in sizes:
                inputs = make_inputs(pair_name, n)
                runs: dict[str, list[dict[str, float]]] = {spec: [] for spec in matchers}
                stops: dict[str, Any] = {}
                with torch.inference_mode():
                    for spec, matcher in matchers.items():
                        matcher(inputs)  # warm-up
                    for _ in range(repeats):
                        for spec, matcher in matchers.items():
                            timer.reset()
                            start = time.perf_counter()
                            out = matcher(inputs)
                            total = time.perf_counter() - start
                            stages = {stage: timer.totals.get(stage, 0.0)
                                      for stage in STAGES if stage != "other"}
                            stages["other"] = total - sum(stages.values())
                            stages["total"] = total
                            runs[spec].append(stages)
                            stops[spec] = int(torch.as_tensor(out["stop"]).reshape(-1)[0])
                for spec, measured in runs.items():
                    row = {"matcher": spec, "pair": pair_name, "size": n,
                           "keypoints": int(inputs["image0"]["keypoints"].shape[0]),
                           "layers": stops[spec]}
                    for stage in (*STAGES, "total"):
                        row[stage] = 1000 * statistics.median(run[stage] for run in measured)
                    rows.append(row)
                    print(f"[profile_lg] {row}", flush=True)
    finally:
        for function in undo:
            function()
    return add_reference_ratios(rows)


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| matcher | pair | N | layers | total ms | "
             + " | ".join(f"{stage} ms (%)" for stage in STAGES) + " | x ref | x ref, cross free |",
             "|---|---|---:|---:|---:|" + "---:|" * (len(STAGES) + 2)]
    for row in rows:
        cells = [f"{row[stage]:.0f} ({100 * row[stage] / row['total']:.0f})" for stage in STAGES]
        lines.append(f"| `{row['matcher']}` | {row['pair']} | {row['keypoints']} | "
                     f"{row['layers']} | {row['total']:.0f} | " + " | ".join(cells)
                     + f" | {row['x_ref']:.2f} | {row['x_ref_cross_free']:.2f} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--features", default="disk", choices=sorted(DEFAULT_MATCHERS),
                        help="the keypoints matched (module docstring)")
    parser.add_argument("--matchers", default=None,
                        help="comma-separated matcher specs (module docstring); default: the "
                             "authors' matcher of --features and our shipped one")
    add_real_pair_arguments(parser, "512,2048,4096", 3)
    parser.add_argument("--out", type=Path, default=ROOT / "logs" / "profile_lg")
    args = parser.parse_args(argv)
    sizes, pairs = real_pair_arguments(parser, args)
    specs = (DEFAULT_MATCHERS[args.features] if args.matchers is None
             else [spec for spec in args.matchers.split(",") if spec])
    rows = profile(specs, sizes, pairs, args.repeats, args.threads, args.features)
    text = markdown(rows)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "profile.md").write_text(text)
    (args.out / "profile.json").write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
