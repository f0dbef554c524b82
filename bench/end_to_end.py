"""End to end on a CPU: per frame pair, the extraction of both images plus the matching.

::

    python bench/end_to_end.py                                  # 1024 and 2048 keypoints
    python bench/end_to_end.py --sizes 2048 --repeats 5 --out logs/end_to_end
    python bench/end_to_end.py --sift-matcher logs/train/runs/<run>/checkpoints/last.ckpt

On a CPU the matcher is only part of what a SLAM front end pays per frame pair, so every
pipeline is timed through the public API as a user runs it: :func:`dg_plugin.extract` of both
images (longer side resized to ``--resize`` px, the ``N`` strongest keypoints) and then the
zoo matcher (:func:`dg_plugin.load_matcher`) on the two results. Pipelines
(:data:`PIPELINES`): SIFT + MNN, SIFT + DynamicGlue (``model=dynamicglue_cpu``, the
architecture ``make train`` trains; random weights unless ``--sift-matcher`` names a
checkpoint: DynamicGlue runs every layer on every point, so its time does not depend on the
weights), XFeat + the authors' LighterGlue, XFeat + ``dynamicglue-xfeat``, DISK + the authors'
LightGlue (adaptive, as shipped) and DISK + ``dynamicglue-disk``. Inputs: the two real pairs of
``make bench`` (:func:`bench_inputs.real_photographs`: two frames of a street video and a
viewpoint change). One process, 2 torch threads (``--threads``), one untimed warm-up per
pipeline, then ``--repeats`` rounds in which the pipelines take turns (interleaved, so a slow
spell of the machine hits all of them); each cell is the median over the rounds.

A second table puts the zoo's LightGlue implementations beside kornia's
(``kornia.feature.LightGlue``) with the same weights and settings on the same keypoints: the
authors' LightGlue-DISK (adaptive) and LighterGlue-XFeat, matcher time only, and how many of
the matches are the same.

Prints both tables (markdown) and, with ``--out``, writes ``end_to_end.md`` / ``.json`` there.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# (features, matcher): the zoo name of the matcher, or "dynamicglue_cpu" (see the docstring).
PIPELINES = (("sift", "mnn"), ("sift", "dynamicglue_cpu"), ("xfeat", "lighterglue-xfeat"),
             ("xfeat", "dynamicglue-xfeat"), ("disk", "lightglue-disk"),
             ("disk", "dynamicglue-disk"))
# zoo name -> the kornia weights of the same model (bench_matchers.pretrained_kornia_lightglue)
REFERENCES = {"lightglue-disk": ("disk", "disk", "adaptive"),
              "lighterglue-xfeat": ("xfeat", "xfeat", "authors")}
# the architecture of conf/model/dynamicglue_cpu.yaml (make train)
DYNAMICGLUE_CPU = dict(input_dim=128, descriptor_dim=128, n_layers=5)
TARGET = ("xfeat", "dynamicglue-xfeat")
PEERS = (("xfeat", "lighterglue-xfeat"), ("disk", "lightglue-disk"))


def build_matcher(name: str, sift_matcher: str | None) -> tuple[Callable[[dict], dict], str]:
    """The pipeline's matcher (a :class:`dg_plugin.api.PairMatcher`) and a label of its
    weights."""
    from dg_plugin import load_matcher

    if name == "dynamicglue_cpu":
        if sift_matcher:
            return load_matcher(sift_matcher), sift_matcher
        torch.manual_seed(0)
        return load_matcher("dynamicglue", **DYNAMICGLUE_CPU), "random (model=dynamicglue_cpu)"
    from equal_time import matcher_spec

    zoo_name, arguments = matcher_spec(name)  # "name@key=value+key=value"
    return load_matcher(zoo_name, **arguments), name


def kornia_runner(weights: str, variant: str) -> Callable[[dict], dict]:
    """kornia's LightGlue with the authors' ``weights``, called on a pair in the API layout."""
    from bench_matchers import pretrained_kornia_lightglue

    matcher = pretrained_kornia_lightglue(variant, weights)

    @torch.no_grad()
    def run(pair: dict[str, Any]) -> dict[str, Any]:
        out = matcher({f"image{side}": {
            "keypoints": pair[f"image{side}"]["keypoints"][None],
            "descriptors": pair[f"image{side}"]["descriptors"][None],
            "image_size": pair[f"image{side}"]["image_size"][None]} for side in "01"})
        return {"matches0": out["matches0"][0]}
    return run


def timed(call: Callable[[], Any]) -> tuple[float, Any]:
    start = time.perf_counter()
    out = call()
    return (time.perf_counter() - start) * 1e3, out


def extract_pair(images: Sequence[np.ndarray], timestamps: Sequence[float], features: str,
                 size: int, resize: int) -> dict[str, Any]:
    from dg_plugin import extract

    return {f"image{side}": {**extract(image, features, max_keypoints=size, resize=resize),
                             "timestamp": float(t)}
            for side, image, t in zip("01", images, timestamps)}


def same_matches(ours: torch.Tensor, theirs: torch.Tensor) -> tuple[int, int]:
    """``(same, either)``: keypoints of image 0 that both implementations match to the same
    keypoint, and those that either matches (``matches0`` layout, -1 unmatched)."""
    ours, theirs = torch.as_tensor(ours).cpu(), torch.as_tensor(theirs).cpu()
    matched = (ours > -1) | (theirs > -1)
    return int(((ours == theirs) & matched).sum()), int(matched.sum())


def num_matches(out: dict[str, Any]) -> int:
    return int((torch.as_tensor(out["matches0"]) > -1).sum())


def end_to_end_rows(photos: dict[str, dict[str, Any]], sizes: Sequence[int],
                    pipelines: Sequence[tuple[str, str]], repeats: int, resize: int,
                    sift_matcher: str | None) -> list[dict[str, Any]]:
    """One row per (pair, size, pipeline): median extraction / matching / total ms."""
    matchers = {}
    for features, name in pipelines:
        matchers[features, name] = build_matcher(name, sift_matcher)
    rows = []
    for pair_name, photo in photos.items():
        for size in sizes:
            times: dict[tuple[str, str], list[tuple[float, float, int, int]]] = {
                key: [] for key in pipelines}
            for round_ in range(repeats + 1):  # round 0: the warm-up
                for key in pipelines:
                    features, _ = key
                    matcher = matchers[key][0]
                    extract_ms, pair = timed(lambda: extract_pair(
                        photo["images"], photo["timestamps"], features, size, resize))
                    match_ms, out = timed(lambda: matcher(pair))
                    if round_:
                        times[key].append((extract_ms, match_ms, num_matches(out),
                                           int(pair["image0"]["keypoints"].shape[0])))
            for key in pipelines:
                extract_ms = statistics.median(t[0] for t in times[key])
                match_ms = statistics.median(t[1] for t in times[key])
                total_ms = statistics.median(t[0] + t[1] for t in times[key])
                rows.append({"pair": pair_name, "size": size, "features": key[0],
                             "matcher": key[1], "weights": matchers[key][1],
                             "keypoints0": times[key][0][3], "extract_ms": extract_ms,
                             "match_ms": match_ms, "total_ms": total_ms,
                             "fps": 1e3 / total_ms, "extract_share": extract_ms / total_ms,
                             "matches": times[key][-1][2]})
    return rows


def reference_rows(photos: dict[str, dict[str, Any]], sizes: Sequence[int], repeats: int,
                   resize: int, names: Sequence[str]) -> list[dict[str, Any]]:
    """Zoo LightGlue / LighterGlue beside kornia's on the same keypoints (matcher only)."""
    from dg_plugin import load_matcher

    rows = []
    for name in names:
        features, weights, variant = REFERENCES[name]
        zoo, kornia = load_matcher(name), kornia_runner(weights, variant)
        for pair_name, photo in photos.items():
            for size in sizes:
                pair = extract_pair(photo["images"], photo["timestamps"], features, size,
                                    resize)
                zoo_ms, kornia_ms = [], []
                for round_ in range(repeats + 1):
                    ms_zoo, out_zoo = timed(lambda: zoo(pair))
                    ms_kornia, out_kornia = timed(lambda: kornia(pair))
                    if round_:
                        zoo_ms.append(ms_zoo)
                        kornia_ms.append(ms_kornia)
                same, either = same_matches(out_zoo["matches0"], out_kornia["matches0"])
                rows.append({"pair": pair_name, "size": size, "matcher": name,
                             "zoo_ms": statistics.median(zoo_ms),
                             "kornia_ms": statistics.median(kornia_ms),
                             "zoo_matches": num_matches(out_zoo),
                             "kornia_matches": num_matches(out_kornia),
                             "same_matches": same, "either_matches": either})
    return rows


def markdown(rows: list[dict[str, Any]], references: list[dict[str, Any]]) -> str:
    lines = ["| pair | N | pipeline | extraction ms | matching ms | total ms | fps | "
             "extraction share | matches |", "|---|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['pair']} | {r['size']} | {r['features']} + {r['matcher']} | "
                     f"{r['extract_ms']:.0f} | {r['match_ms']:.0f} | {r['total_ms']:.0f} | "
                     f"{r['fps']:.2f} | {100 * r['extract_share']:.0f}% | {r['matches']} |")
    by_key = {(r["pair"], r["size"], r["features"], r["matcher"]): r for r in rows}
    speedups = []
    for (pair, size, features, matcher), row in by_key.items():
        if (features, matcher) != TARGET:
            continue
        for peer in PEERS:
            other = by_key.get((pair, size, *peer))
            if other is not None:
                speedups.append(f"| {pair} | {size} | {peer[0]} + {peer[1]} | "
                                f"{other['total_ms'] / row['total_ms']:.2f}x |")
    if speedups:
        lines += ["", f"| pair | N | {TARGET[0]} + {TARGET[1]}, end to end, faster than | by |",
                  "|---|---:|---|---:|", *speedups]
    if references:
        lines += ["", "| pair | N | weights | zoo ms | kornia ms | zoo / kornia | matches zoo / "
                  "kornia | same matches |", "|---|---:|---|---:|---:|---:|---:|---:|"]
        for r in references:
            lines.append(f"| {r['pair']} | {r['size']} | {r['matcher']} | {r['zoo_ms']:.0f} | "
                         f"{r['kornia_ms']:.0f} | {r['zoo_ms'] / r['kornia_ms']:.2f} | "
                         f"{r['zoo_matches']} / {r['kornia_matches']} | "
                         f"{r['same_matches']} of {r['either_matches']} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    from bench_inputs import real_image_set, real_photographs
    from dg_plugin.registry import list_matchers

    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 2048])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--resize", type=int, default=640, help="longer image side, px")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--pairs", nargs="+", default=["easy", "viewpoint"],
                        choices=["easy", "viewpoint"])
    parser.add_argument("--pipelines", nargs="+", default=None,
                        help="features+matcher entries, e.g. xfeat+lighterglue-xfeat or "
                             "xfeat+dynamicglue-xfeat@cross_graph=once+depth_confidence=0.95 "
                             "(inference arguments as bench/equal_time.py); the "
                             "matcher a zoo name or a checkpoint / exported folder (default: "
                             "all of PIPELINES)")
    parser.add_argument("--no-reference", action="store_true",
                        help="skip the zoo-beside-kornia table")
    parser.add_argument("--sift-matcher", default=None,
                        help="checkpoint / folder of the SIFT DynamicGlue (default: random "
                             "weights of model=dynamicglue_cpu)")
    parser.add_argument("--images", default="auto", choices=["auto", "opencv", "skimage"])
    parser.add_argument("--out", default=None, help="folder for end_to_end.md / .json")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats must be >= 1, got {args.repeats}")
    if any(size < 1 for size in args.sizes):
        parser.error(f"--sizes must be positive, got {args.sizes}")
    torch.set_num_threads(args.threads)
    pipelines = PIPELINES
    if args.pipelines:
        pipelines = []
        for entry in args.pipelines:
            features, _, matcher = entry.partition("+")
            if not matcher:
                parser.error(f"--pipelines: {entry!r} is not features+matcher")
            pipelines.append((features, matcher))
    known = set(list_matchers()) | {"dynamicglue_cpu"}
    # a matcher is a zoo name or a checkpoint / exported folder (dg_plugin.load_matcher)
    missing = [p for p in pipelines if (name := p[1].partition("@")[0]) not in known
               and not Path(name).exists()]
    for features, matcher in missing:
        print(f"end_to_end.py: the zoo has no {matcher}; {features} + {matcher} skipped",
              flush=True)
    pipelines = [p for p in pipelines if p[1] not in {m for _, m in missing}]
    image_set = real_image_set(args.images)
    photos = {name: photo for name, photo in real_photographs(image_set).items()
              if name in args.pairs}
    started = time.time()
    rows = end_to_end_rows(photos, args.sizes, pipelines, args.repeats, args.resize,
                           args.sift_matcher)
    references = [] if args.no_reference else reference_rows(
        photos, args.sizes, args.repeats, args.resize,
        [name for name in REFERENCES if any(name == m for _, m in pipelines)])
    table = markdown(rows, references)
    pairs = ", ".join(f"{p['names'][0]} -> {p['names'][1]}" for p in photos.values())
    header = (f"images: {image_set} ({pairs}); longer side {args.resize} px; "
              f"{args.threads} torch threads; median of {args.repeats}; "
              f"{time.time() - started:.0f} s")
    print(header)
    print(table)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for name, text in (("end_to_end.md", header + "\n\n" + table + "\n"),
                           ("end_to_end.json", json.dumps(
                               {"settings": vars(args), "image_set": image_set,
                                "rows": rows, "references": references}, indent=1))):
            tmp = out / (name + ".tmp")
            tmp.write_text(text)
            tmp.replace(out / name)
    return rows


if __name__ == "__main__":
    main()
