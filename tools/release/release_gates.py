"""The release gates of the shipped models (docs/models/) in one table.

::

    python tools/release/release_gates.py                              # dynamicglue_disk
    python tools/release/release_gates.py --candidate dynamicglue_lg_disk \
        --out logs/release/disk/gates_lg                                # dynamicglue-lg-disk
    python tools/release/release_gates.py --no-run                     # tabulate existing results
    python tools/release/release_gates.py --candidate dynamicglue_cpu \
        --candidate-arg ckpts.dynamicglue_cpu=<run>               # a trained checkpoint
    python tools/release/release_gates.py --features xfeat --candidate dynamicglue_xfeat \
        --out logs/release/xfeat/gates                                   # dynamicglue-xfeat

Each comparison is one Hydra multirun of MNN, the authors' matcher for the features
(``--features disk``: LightGlue, ``lightglue_pretrained``, adaptive as shipped; ``xfeat``:
LighterGlue, ``lighterglue_pretrained``, with its authors' settings) and the candidate, on the
same keypoints, in fixed sweep folders under ``--out`` (default ``logs/release/<features>/gates``):

- ``street/``: ``eval.py data=street`` (the street test split, 112 pairs, 512 keypoints);
- ``homography_<N>/``: ``eval.py data=homography`` (60 pairs of 3 photographs never trained
  on) at ``N`` keypoints per image, for each ``N`` of ``--photo-keypoints`` (512, 2048);
- ``vo/``: ``vo.py data=street`` (the graded VO sequences low / medium / high;
  ``--vo-per-grade K``: K scenes per grade, gated on each grade's mean ATE; ``--vo-arg``:
  overrides of the VO runs only); ``--skip-vo`` leaves the VO gates out of the table
  (reported as not run);
- ``vo_keyframe<K>/``, with ``--vo-keyframe-shift N``: the same VO sweep with
  ``odometry.keyframe_inliers`` moved by -N and +N, for the gate that the VO table's ranking
  holds (every grade orders the matchers alike under all three settings).

The gates (never redefined here; the margins are options so that the table of an earlier
release can be made again: ``--auc-margin 3 --correct-share 0.8 --photo-keypoints 512``):

- street: M_mov and K_mov at most 25% of LightGlue's, AUC@20 at most ``--auc-margin`` (1)
  point below LightGlue's, P at least its;
- photographs at every ``N``: correct matches (``test/num_correct``, within 3 px of the true
  homography) at least ``--correct-share`` (90%) of LightGlue's, P (the mean over pairs) at
  least its;
- VO: ATE (4-DoF RMSE) at most LightGlue's on medium and high, below MNN's on all three
  (XFeat: at most LighterGlue's on all three); with ``--vo-keyframe-shift``, the ranking of
  every grade the same under the three keyframe settings.

"LightGlue" above means the authors' matcher of ``--features``.

Writes ``gates.md`` and ``gates.json`` into ``--out`` and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin and tools.analysis from a checkout
BASELINES = {"disk": "lightglue_pretrained", "xfeat": "lighterglue_pretrained"}
BASELINE = BASELINES["disk"]
# Sequences whose VO ATE must be at most the baseline's (every one must also beat MNN's).
VO_VERSUS_BASELINE = {"disk": ("street_medium", "street_high"),
                      "xfeat": ("street_low", "street_medium", "street_high")}
SEQUENCES = ("street_low", "street_medium", "street_high")


def run(command: list[str]) -> None:
    print("[gates]", " ".join(command), flush=True)
    subprocess.run(command, check=True, cwd=ROOT)


def run_comparisons(out: Path, models: str, extra: Sequence[str],
                    photo_keypoints: Sequence[int], vo: bool = True,
                    features: str = "disk", vo_per_grade: int = 1,
                    vo_extra: Sequence[str] = (), vo_keyframes: Sequence[int] = ()) -> None:
    """The multiruns of ``models`` (comma-separated ``model=`` choices) into ``out``;
    ``vo_per_grade`` scenes per graded VO sequence, ``vo_extra``: overrides of ``vo.py`` only;
    ``vo_keyframes``: further VO sweeps with these ``odometry.keyframe_inliers``, into
    ``vo_keyframe<value>/``."""
    run([sys.executable, "eval.py", "-m", f"model={models}", "data=street", f"features={features}",
         f"hydra.sweep.dir={out / 'street'}", *extra])
    for n in photo_keypoints:
        run([sys.executable, "eval.py", "-m", f"model={models}", "data=homography",
             f"features={features}", f"features.max_keypoints={n}",
             f"hydra.sweep.dir={out / f'homography_{n}'}", *extra])
    if vo:
        grades = [f"sequence_options={{per_grade: {vo_per_grade}}}"] if vo_per_grade > 1 else []
        run([sys.executable, "vo.py", "-m", f"model={models}", "data=street", f"features={features}",
             f"hydra.sweep.dir={out / 'vo'}", *grades, *extra, *vo_extra])
        for value in vo_keyframes:
            run([sys.executable, "vo.py", "-m", f"model={models}", "data=street",
                 f"features={features}", f"hydra.sweep.dir={out / f'vo_keyframe{value}'}",
                 *grades, *extra, *vo_extra, f"odometry.keyframe_inliers={value}"])


def read_comparison(path: Path) -> dict[str, dict[str, float]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: run without --no-run first")
    rows = {}
    with path.open() as handle:
        for row in csv.DictReader(handle):
            values = {k: float(v) for k, v in row.items()
                      if k not in ("model", "overrides", "run_dir", "job") and v}
            metrics = ROOT / row["run_dir"] / "metrics.json"
            if not metrics.is_file():
                metrics = Path(row["run_dir"]) / "metrics.json"
            # P is the mean over pairs; the correct matches are the total count
            values["correct"] = float(json.loads(metrics.read_text())["test/num_correct"])
            rows[row["model"]] = values
    return rows


def _transpose(table: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """``a -> b -> value`` as ``b -> a -> value``."""
    out: dict[str, dict[str, float]] = {}
    for outer, inner in table.items():
        for key, value in inner.items():
            out.setdefault(key, {})[outer] = value
    return out


def read_vo(folder: Path) -> dict[str, dict[str, float]]:
    """model -> graded sequence -> 4-DoF ATE (m): the mean over the grade's scenes where the
    VO ran on several per grade (``--vo-per-grade``; read by
    ``tools/analysis/vo_ranking.py``'s :func:`read_sweep`)."""
    from tools.analysis.vo_ranking import read_sweep

    try:
        return _transpose(read_sweep(folder))
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{error}: run without --no-run") from error


def default_keyframe_inliers() -> int:
    """``odometry.keyframe_inliers`` of ``conf/vo.yaml``: the VO table's own setting."""
    import yaml

    return int(yaml.safe_load((ROOT / "conf" / "vo.yaml").read_text())["odometry"]
               ["keyframe_inliers"])


def vo_ranking(tables: dict[str, dict[str, dict[str, float]]]) -> dict[str, Any]:
    """``{"labels", "holds": grade -> bool}`` from setting label -> (:func:`read_vo`) model ->
    grade -> ATE: whether each grade ranks the matchers alike under every setting
    (``tools/analysis/vo_ranking.py``)."""
    from tools.analysis.vo_ranking import rankings

    settings = {label: _transpose(table) for label, table in tables.items()}
    return {"labels": list(tables),
            "holds": {grade: result["holds"] for grade, result in rankings(settings).items()}}


def gate_rows(street: dict, photos: dict[int, dict], vo: dict | None, candidate: str,
              auc_margin: float = 1.0, correct_share: float = 0.9,
              baseline: str = BASELINE,
              vo_versus_baseline: Sequence[str] = VO_VERSUS_BASELINE["disk"],
              vo_ranking: dict[str, Any] | None = None, reference: str = "LightGlue"
              ) -> list[dict[str, Any]]:
    """The gate table: one row per gate with both values, the rule and whether it passed.

    Args:
        street: model -> street test metrics (``M_mov``, ``K_mov``, ``AUC@20``, ``P``, in %).
        photos: keypoints per image -> model -> homography test metrics (``correct``, ``P``).
        vo: model -> sequence -> ATE (m), or None (VO not run: no VO rows).
        candidate: the gated model's name in the tables.
        auc_margin: the largest AUC@20 shortfall against LightGlue, points.
        correct_share: the smallest share of LightGlue's correct photograph matches.
        baseline: the reference model's name in the tables; each row holds its value under
            the key ``"baseline"``.
        vo_versus_baseline: the sequences whose ATE must be at most the baseline's.
        vo_ranking: the sensitivity test of the VO table, or None (not run: no row):
            ``{"labels": [setting, ...], "holds": {grade: bool}}`` (:func:`vo_ranking`).
        reference: the baseline's name in the rules' text (``"LighterGlue"`` for XFeat).
    """
    s_c, s_l = street[candidate], street[baseline]
    rows: list[dict[str, Any]] = []

    def add(name: str, value: float, reference: float, rule: str, passed: bool) -> None:
        rows.append({"gate": name, "candidate": value, "baseline": reference, "rule": rule,
                     "passed": bool(passed)})

    for key in ("M_mov", "K_mov"):
        add(f"street {key} (%)", s_c[key], s_l[key], f"<= 25% of {reference}'s "
            f"({0.25 * s_l[key]:.2f}); {100 * s_c[key] / s_l[key]:.0f}% of it",
            s_c[key] <= 0.25 * s_l[key])
    add("street AUC@20", s_c["AUC@20"], s_l["AUC@20"],
        f">= {reference} - {auc_margin:g} ({s_l['AUC@20'] - auc_margin:.2f})",
        s_c["AUC@20"] >= s_l["AUC@20"] - auc_margin)
    add("street P (%)", s_c["P"], s_l["P"], f">= {reference}'s", s_c["P"] >= s_l["P"])
    for n, table in sorted(photos.items()):
        h_c, h_l = table[candidate], table[baseline]
        correct_c, correct_l = h_c["correct"], h_l["correct"]
        add(f"photos @{n} correct matches", correct_c, correct_l,
            f">= {100 * correct_share:.0f}% of {reference}'s ({correct_share * correct_l:.0f}); "
            f"{100 * correct_c / correct_l:.0f}% of it", correct_c >= correct_share * correct_l)
        add(f"photos @{n} P (%)", h_c["P"], h_l["P"], f">= {reference}'s", h_c["P"] >= h_l["P"])
    if vo is not None and vo_ranking is not None:
        changed = [grade for grade, holds in vo_ranking["holds"].items() if not holds]
        rows.append({"gate": f"VO ranking under {' / '.join(vo_ranking['labels'])}",
                     "candidate": "holds" if not changed else f"changes ({', '.join(changed)})",
                     "baseline": "-", "rule": "every grade orders the matchers alike",
                     "passed": not changed})
    for sequence in SEQUENCES if vo is not None else ():
        ate_c, ate_l, ate_m = vo[candidate][sequence], vo[baseline][sequence], vo["mnn"][sequence]
        if sequence in vo_versus_baseline:
            add(f"VO ATE {sequence} (m)", ate_c, ate_l, f"<= {reference}'s", ate_c <= ate_l)
        rows.append({"gate": f"VO ATE {sequence} (m) vs MNN", "candidate": ate_c,
                     "baseline": ate_l, "rule": f"< MNN's ({ate_m:.3f})", "passed": ate_c < ate_m})
    return rows


def markdown(rows: list[dict[str, Any]], candidate: str,
             baseline_label: str = "LightGlue (authors', adaptive)") -> str:
    lines = [f"| gate | {candidate} | {baseline_label} | rule | passed |",
             "|---|---|---|---|---|"]
    for row in rows:
        digits = 3 if row["gate"].startswith("VO") else 0 if "correct" in row["gate"] else 2
        cells = [value if isinstance(value, str) else f"{value:.{digits}f}"
                 for value in (row["candidate"], row["baseline"])]
        lines.append(f"| {row['gate']} | {cells[0]} | {cells[1]} | "
                     f"{row['rule']} | {'yes' if row['passed'] else '**no**'} |")
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--features", default="disk", choices=sorted(BASELINES),
                        help="keypoints of every run; picks the authors' matcher compared")
    parser.add_argument("--out", default=None,
                        help="sweep folder (default: logs/release/<features>/gates)")
    parser.add_argument("--candidate", default="dynamicglue_disk",
                        help="model= choice(s) gated, comma-separated")
    parser.add_argument("--runs", default=None,
                        help="model= choices to run (default: mnn, LightGlue and the "
                             "candidates); e.g. only a new candidate, with --extra-out naming "
                             "an earlier --out that holds the others")
    parser.add_argument("--extra-out", action="append", default=[], type=Path,
                        help="an earlier --out whose results are read too (repeatable); "
                             "a model run here keeps this run's results")
    parser.add_argument("--candidate-arg", action="append", default=[],
                        help="extra Hydra override of every run (repeatable)")
    parser.add_argument("--no-run", action="store_true", help="only tabulate existing results")
    parser.add_argument("--photo-keypoints", default="512,2048",
                        help="keypoints per image of the photograph gates (comma-separated)")
    parser.add_argument("--auc-margin", type=float, default=1.0,
                        help="largest street AUC@20 shortfall against LightGlue, points")
    parser.add_argument("--correct-share", type=float, default=0.9,
                        help="smallest share of LightGlue's correct photograph matches")
    parser.add_argument("--skip-vo", action="store_true",
                        help="leave the VO comparison out (its gates are reported as not run)")
    parser.add_argument("--vo-per-grade", type=int, default=1,
                        help="scenes per graded VO sequence; the VO gates take each grade's "
                             "mean ATE")
    parser.add_argument("--vo-keyframe-shift", type=int, default=0,
                        help="also run the VO with odometry.keyframe_inliers moved by -N and +N "
                             "and gate whether the ranking of every grade holds (0: not run)")
    parser.add_argument("--vo-arg", action="append", default=[],
                        help="extra Hydra override of the VO runs only, e.g. "
                             "odometry.keyframe_inliers=100 (repeatable)")
    args = parser.parse_args(argv)
    try:
        photo_keypoints = [int(v) for v in args.photo_keypoints.split(",") if v]
    except ValueError:
        parser.error(f"--photo-keypoints: {args.photo_keypoints!r} is not a list of integers")
    if args.vo_per_grade < 1:
        parser.error(f"--vo-per-grade must be >= 1, got {args.vo_per_grade}")
    if args.vo_keyframe_shift < 0:
        parser.error(f"--vo-keyframe-shift must be >= 0, got {args.vo_keyframe_shift}")
    keyframes = default_keyframe_inliers()
    shifted = ([keyframes - args.vo_keyframe_shift, keyframes + args.vo_keyframe_shift]
               if args.vo_keyframe_shift and not args.skip_vo else [])
    baseline = BASELINES[args.features]
    out = Path(args.out or ROOT / "logs" / "release" / args.features / "gates").resolve()
    candidates = [c for c in args.candidate.split(",") if c]
    if not args.no_run:
        run_comparisons(out, args.runs or ",".join(["mnn", baseline, *candidates]),
                        args.candidate_arg, photo_keypoints, vo=not args.skip_vo,
                        features=args.features, vo_per_grade=args.vo_per_grade,
                        vo_extra=args.vo_arg, vo_keyframes=shifted)
    folders = [out, *(path.resolve() for path in args.extra_out)]

    def merged(read, relative: str) -> dict:
        # this run's results win over the earlier folders', the first --extra-out over later ones
        table: dict = {}
        for folder in reversed(folders):
            if (folder / relative).exists():
                table.update(read(folder / relative))
        if not table:
            read(out / relative)  # raises, naming the missing file
        return table

    street = merged(read_comparison, "street/comparison.csv")
    photos = {n: merged(read_comparison, f"homography_{n}/comparison.csv")
              for n in photo_keypoints}
    vo = None if args.skip_vo else merged(read_vo, "vo")
    tables = {"street": street, **{f"homography_{n}": t for n, t in photos.items()}}
    if vo is not None:
        tables["vo"] = vo
    ranking = None
    if shifted:
        by_setting = {value: merged(read_vo, f"vo_keyframe{value}") for value in shifted}
        tables.update({f"vo_keyframe{value}": table for value, table in by_setting.items()})
        by_setting[keyframes] = vo
        models = ("mnn", baseline, *candidates)
        ranking = vo_ranking({f"keyframe_inliers={value}":
                              {m: by_setting[value][m] for m in models if m in by_setting[value]}
                              for value in sorted(by_setting)})
    for name, table in tables.items():
        for model in ("mnn", baseline, *candidates):
            if model not in table:
                raise ValueError(f"{name}: no result of model={model} below "
                                 f"{', '.join(str(f / name) for f in folders)}")
    rows, texts = [], []
    for candidate in candidates:
        candidate_rows = gate_rows(street, photos, vo, candidate, args.auc_margin,
                                   args.correct_share, baseline,
                                   VO_VERSUS_BASELINE[args.features], ranking,
                                   "LightGlue" if args.features == "disk" else "LighterGlue")
        rows += [{**row, "model": candidate} for row in candidate_rows]
        texts.append(markdown(candidate_rows, candidate,
                              "LightGlue (authors', adaptive)" if args.features == "disk"
                              else "LighterGlue (authors')"))
    text = "\n".join(texts)
    out.mkdir(parents=True, exist_ok=True)
    (out / "gates.md").write_text(text)
    (out / "gates.json").write_text(json.dumps(rows, indent=1))
    print(text)
    return rows


if __name__ == "__main__":
    main()
