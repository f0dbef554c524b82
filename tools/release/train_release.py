"""Train a shipped model by its recipe (docs/models/), resumably, then export it.

::

    python tools/release/train_release.py                 # dynamicglue-disk: all stages, export
    python tools/release/train_release.py trainer=gpu     # extra Hydra overrides go to every stage
    python tools/release/train_release.py --recipe lg     # dynamicglue-lg-disk (make release-lg)
    python tools/release/train_release.py --recipe xfeat  # dynamicglue-xfeat (make release-xfeat)
    python tools/release/train_release.py --recipe lg-once  # the cross-graph-once candidate
    python tools/release/train_release.py --recipe lg-small  # the small distilled candidate

``--recipe lg`` (docs/models/dynamicglue-lg-disk.md) is one stage,
``release_lg_dense_street_mixed`` (run folder ``logs/release/disk/lg_street_mixed_dense_self``):
from the authors' LightGlue-DISK weights, with LightGlue's dense self attention and
DynamicGlue's sparse cross graph, the street scenes with every truly moving keypoint
non-matchable and one batch of homography photographs after every four street batches; it is
exported as float16 (for ``dg_plugin/pretrained/dynamicglue-lg-disk``) with the cross graph
built once from the input descriptors (:data:`EXPORT_SETTINGS`: v3 is v2's weights so).
``--recipe lg-once`` is the same stage with the cross graph built once from the input
descriptors, the sparse self graph (20 nearest + 128 anchors) and the first 6 of the 9 layers
(``release_lg_once_sparse_street_mixed``, run folder
``logs/release/disk/lg_street_mixed_once_sparse6``), exported as float16 to
``logs/release/dynamicglue-lg-disk/export-once`` (beside the lg recipe's export; the shipped
folder changes only by ``tools/release/promote.py --source``).
``--recipe lg-small`` distils ``dynamicglue-lg-disk`` into the authors' LighterGlue
transformer (6 layers, 96-d) with a new input projection for DISK, the cross graph once and
the sparse self graph (``distill_lg_small_street_mixed``, run folder
``logs/release/disk/lg_small_distill``); ``--recipe lg-small-dense`` adds two stages, each
from the best checkpoint of the one before: dense self attention and twice the photographs
(``distill_lg_small_dense_street_mixed``, ``logs/release/disk/lg_small_dense_distill``), then
the photographs at 2048 keypoints (``distill_lg_small_dense2048_street_mixed``,
``logs/release/disk/lg_small_dense2048_distill``). Both export in float32 to
``logs/release/dynamicglue-lg-disk/export-small`` / ``export-small-dense``.
``--recipe xfeat`` (docs/models/dynamicglue-xfeat.md) is one stage on XFeat keypoints from the
authors' LighterGlue (``release_xfeat_dense_tight_moving3``, run folder
``logs/release/xfeat/dense_tight_moving3``), exported in float32 at ``filter_threshold=0.3``
(for ``dg_plugin/pretrained/dynamicglue-xfeat``).
The rest of this docstring is the ``disk`` recipe.

Stages (``conf/experiment/release_disk_*.yaml``), each in a fixed run folder under
``logs/release/disk/``:

1. ``release_disk_homography``: DISK keypoints of real photographs under random homographies;
1b. ``release_disk_wallpapers``: the same with 16 more photographs (Debian's wallpaper
   packages, ``python tools/release/fetch_photos.py``), initialised (``init_from``) from stage 1's best
   checkpoint;
2. ``release_disk_street``: rendered street scenes with moving objects, initialised from stage
   1b's best checkpoint.

An interrupted stage resumes from its ``last.ckpt`` (``ckpt_path``); a finished stage
(``done.json``) is skipped. The best checkpoint of the last stage is exported with
:func:`dg_plugin.export.export_matcher` to ``--out`` (default: a new folder,
``<log dir>/release/<model>/export``, fp32; the shipped ``dg_plugin/pretrained/<model>`` is
never written here: ``make promote NAME=<model>`` (``tools/release/promote.py``) checks the
export and moves it in), with the release's ``filter_threshold``
(``--filter-threshold``, :data:`RELEASE_FILTER_THRESHOLD`; training validates at the model's
0.1). ``--stages`` picks stages.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Sequence

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin from a checkout
STAGES = (("1_homography", "release_disk_homography"), ("1b_wallpapers", "release_disk_wallpapers"),
          ("2_street", "release_disk_street"))
# The shipped model each recipe builds; its export goes to export_dir(log dir, name).
DEFAULT_OUT = "dynamicglue-disk"
# dynamicglue-lg-disk (docs/models/dynamicglue-lg-disk.md): one stage from the authors'
# LightGlue-DISK weights (v2: dense self attention, sparse cross graph), exported as float16
# (the package's size limit).
LG_STAGES = (("lg_street_mixed_dense_self", "release_lg_dense_street_mixed"),)
LG_OUT = "dynamicglue-lg-disk"
LG_FILTER_THRESHOLD = 0.5  # chosen on validation (docs/models/dynamicglue-lg-disk.md)
# The speed candidate of dynamicglue-lg-disk: cross graph once, sparse self graph, 6 layers.
LG_ONCE_STAGES = (("lg_street_mixed_once_sparse6", "release_lg_once_sparse_street_mixed"),)
# Exported beside the lg recipe's export, so that neither overwrites the other; promote with
# `python -m tools.release.promote dynamicglue-lg-disk --source <this folder> --revision v3
# --allow-architecture-change`.
LG_ONCE_OUT = ROOT / "logs" / "release" / "dynamicglue-lg-disk" / "export-once"
LG_ONCE_FILTER_THRESHOLD = 0.7  # the grid's rule on validation at step 60 (docs/profile.md)
# The small candidates (docs/profile.md): LighterGlue's 96-d transformer with a new DISK input
# projection, the cross graph once, distilled from dynamicglue-lg-disk; sparse or dense self.
LG_SMALL_STAGES = (("lg_small_distill", "distill_lg_small_street_mixed"),)
LG_SMALL_OUT = ROOT / "logs" / "release" / "dynamicglue-lg-disk" / "export-small"
LG_SMALL_DENSE_STAGES = (*LG_SMALL_STAGES,
                         ("lg_small_dense_distill", "distill_lg_small_dense_street_mixed"),
                         ("lg_small_dense2048_distill", "distill_lg_small_dense2048_street_mixed"))
LG_SMALL_DENSE_OUT = ROOT / "logs" / "release" / "dynamicglue-lg-disk" / "export-small-dense"
# Their operating points by the rule of the lg recipe on validation (docs/profile.md).
LG_SMALL_FILTER_THRESHOLD = 0.3
LG_SMALL_DENSE_FILTER_THRESHOLD = 0.1
# dynamicglue-xfeat (docs/models/dynamicglue-xfeat.md), v2: the authors' LighterGlue with dense
# self attention and the cross graph once, the photographs labelled at 3 px, moving keypoints 3x.
XFEAT_STAGES = (("dense_tight_moving3", "release_xfeat_dense_tight_moving3"),)
XFEAT_OUT = "dynamicglue-xfeat"
# chosen on validation by tools/analysis/gate_threshold.py (docs/models/dynamicglue-xfeat.md)
XFEAT_FILTER_THRESHOLD = 0.3
# recipe -> inference settings stored with the export besides filter_threshold. lg: v3 runs
# v2's weights with the cross graph built once from the input descriptors (the stage trains it
# per layer): it keeps the release gates and saves the per-layer N x M similarity.
EXPORT_SETTINGS = {"lg": {"cross_graph": "once"}}
# recipe -> (stages, shipped model, run-folder family below logs/release/, threshold, float16)
RECIPES = {"disk": (STAGES, DEFAULT_OUT, "disk", None, False),
           "lg": (LG_STAGES, LG_OUT, "disk", LG_FILTER_THRESHOLD, True),
           "lg-once": (LG_ONCE_STAGES, LG_ONCE_OUT, "disk", LG_ONCE_FILTER_THRESHOLD, True),
           "lg-small": (LG_SMALL_STAGES, LG_SMALL_OUT, "disk", LG_SMALL_FILTER_THRESHOLD, False),
           "lg-small-dense": (LG_SMALL_DENSE_STAGES, LG_SMALL_DENSE_OUT, "disk",
                              LG_SMALL_DENSE_FILTER_THRESHOLD, False),
           "xfeat": (XFEAT_STAGES, XFEAT_OUT, "xfeat", XFEAT_FILTER_THRESHOLD, False)}
# The operating point of the shipped weights, chosen on the validation splits only
# (docs/models/dynamicglue-disk.md "Threshold"): the highest threshold of the grid whose street val AUC@20 stays
# within 3 points of the authors' LightGlue's there (the AUC gate of the release issue).
RELEASE_FILTER_THRESHOLD = 0.5


def stage_dir(log_dir: Path, name: str, family: str = "disk") -> Path:
    return log_dir / "release" / family / name


def export_dir(log_dir: Path, model: str | Path) -> Path:
    """The default ``--out`` of shipped model ``model``: ``<log_dir>/release/<model>/export``,
    where ``tools/release/promote.py`` takes it from (a recipe that names a folder, a Path,
    exports there)."""
    if isinstance(model, Path):
        return model
    return Path(log_dir) / "release" / model / "export"


def best_checkpoint(run_dir: Path) -> Path:
    """The stage's best checkpoint (eval.py's rule: the newest ``epoch_*.ckpt``, else last.ckpt)."""
    from dg_plugin.runs import best_checkpoint

    best = best_checkpoint(run_dir)
    if best is None:
        raise FileNotFoundError(f"no checkpoint below {run_dir / 'checkpoints'}; did the stage run?")
    return best


def run_stage(name: str, experiment: str, log_dir: Path, overrides: Sequence[str],
              init_from: Path | None, family: str = "disk") -> Path:
    """Run (or resume, or skip) one stage; returns its best checkpoint."""
    run_dir = stage_dir(log_dir, name, family)
    done = run_dir / "done.json"
    if done.is_file():
        print(f"[release] stage {name}: done ({done}); skipped", flush=True)
        return Path(json.loads(done.read_text())["best_checkpoint"])
    command = [sys.executable, str(ROOT / "train.py"), f"experiment={experiment}",
               f"paths.log_dir={log_dir}", *overrides]
    last = run_dir / "checkpoints" / "last.ckpt"
    resumed = last.is_file()
    if resumed:
        command.append(f"ckpt_path={last}")
    elif init_from is not None:
        command.append(f"init_from={init_from}")
    print(f"[release] stage {name}: {' '.join(command)}", flush=True)
    start = time.time()
    subprocess.run(command, check=True, cwd=ROOT)
    best = best_checkpoint(run_dir)
    record = {"stage": name, "experiment": experiment, "best_checkpoint": str(best),
              "overrides": list(overrides), "wall_s_last_run": round(time.time() - start, 1),
              "init_from": None if init_from is None else str(init_from),
              "resumed": resumed}
    tmp = done.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.replace(done)
    return best


def main(argv: Sequence[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("overrides", nargs="*", help="Hydra overrides for every stage")
    parser.add_argument("--log-dir", default=str(ROOT / "logs"), help="paths.log_dir")
    parser.add_argument("--recipe", default="disk", choices=sorted(RECIPES),
                        help="disk: dynamicglue-disk's three stages; lg: dynamicglue-lg-disk; "
                             "lg-once: its cross-graph-once candidate; lg-small / "
                             "lg-small-dense: the small distilled candidates; xfeat: "
                             "dynamicglue-xfeat")
    parser.add_argument("--stages", nargs="*", default=None,
                        choices=sorted({name for recipe in RECIPES.values()
                                        for name, _ in recipe[0]}),
                        help="stages to run (default: all of the recipe)")
    parser.add_argument("--out", default=None,
                        help="exported folder of the final weights (default: "
                             "<log dir>/release/<model>/export, for make promote; '' = no "
                             "export)")
    parser.add_argument("--filter-threshold", type=float, default=None,
                        help="filter_threshold stored with the exported weights (default: "
                             f"{RELEASE_FILTER_THRESHOLD} for disk, {LG_FILTER_THRESHOLD} for lg, "
                             f"{LG_ONCE_FILTER_THRESHOLD} for lg-once, "
                             f"{LG_SMALL_FILTER_THRESHOLD} for lg-small, "
                             f"{LG_SMALL_DENSE_FILTER_THRESHOLD} for lg-small-dense, "
                             f"{XFEAT_FILTER_THRESHOLD} for xfeat)")
    parser.add_argument("--revision", default=None, help="model revision recorded on export")
    args = parser.parse_args(argv)
    stages, default_out, family, threshold, half = RECIPES[args.recipe]
    stages_run = stages
    if args.stages is None:
        args.stages = [name for name, _ in stages]
    if args.out is None:
        args.out = str(export_dir(Path(args.log_dir).resolve(), default_out))
    if args.filter_threshold is None:
        args.filter_threshold = RELEASE_FILTER_THRESHOLD if threshold is None else threshold
    if not 0.0 <= args.filter_threshold <= 1.0:
        parser.error(f"--filter-threshold: {args.filter_threshold} is not a probability in [0, 1]")
    log_dir = Path(args.log_dir).resolve()
    best = None
    for name, experiment in stages_run:
        if name not in args.stages:
            continue
        init_from = best
        if init_from is None and name != stages_run[0][0]:
            previous = stage_dir(log_dir,
                                 stages_run[[n for n, _ in stages_run].index(name) - 1][0],
                                 family)
            init_from = best_checkpoint(previous)
        best = run_stage(name, experiment, log_dir, args.overrides, init_from, family)
    if best is not None and args.out:
        from dg_plugin import load_matcher
        from dg_plugin.export import export_matcher

        matcher = load_matcher(str(best), filter_threshold=args.filter_threshold,
                               **EXPORT_SETTINGS.get(args.recipe, {}))
        out = export_matcher(matcher, args.out, revision=args.revision, half=half)
        print(f"[release] exported {best} -> {out}", flush=True)
    return best


if __name__ == "__main__":
    main()
