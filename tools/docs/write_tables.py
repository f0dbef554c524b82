"""Write the results tables of the README, the model cards and docs/benchmark.md from the
committed results files in ``docs/results/``, so that no page can disagree with another.

::

    python tools/docs/write_tables.py            # rewrite every table of every page
    python tools/docs/write_tables.py --check    # exit 1, naming each page whose table differs

A table lives in a page between two comment markers, ``<!-- table:NAME -->`` and
``<!-- /table:NAME -->``; :data:`TABLES` maps ``NAME`` to the function that writes it (the
table and its caption: what was measured, date, hardware, package, the command). Every page
of the repository's Markdown (``README.md``, ``docs/**/*.md``) is scanned for markers.

A results file is the output of the command that measured it (``release_gates.py``,
``bench/equal_time.py``, ``bench/end_to_end.py``, ``make bench``, the threshold sweeps) with
its date, hardware, package and command; after a new measurement, replace the file (or its
``runs`` / ``models`` entry) and run this script. ``vio_gates.json`` is optional: without it
the README's VIO table is empty. The gate tables apply the rules of
``tools/release/release_gates.py`` (:func:`gate_rows`) to the numbers of the file.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "docs" / "results"
MARKER = re.compile(r"<!-- table:([\w-]+) -->\n(.*?)<!-- /table:([\w-]+) -->", re.S)
GRADES = ("street_low", "street_medium", "street_high")


class Results:
    """The results files of one folder, read once each."""

    def __init__(self, folder: Path = RESULTS) -> None:
        self.folder = Path(folder)
        self._cache: dict[str, Any] = {}

    def get(self, name: str, optional: bool = False) -> dict[str, Any] | None:
        if name not in self._cache:
            path = self.folder / name
            if not path.is_file():
                if optional:
                    return None
                raise FileNotFoundError(f"results file {path} is missing")
            try:
                self._cache[name] = json.loads(path.read_text())
            except json.JSONDecodeError as error:
                raise ValueError(f"results file {path} is not valid JSON: {error}") from error
        return self._cache[name]

    def __getitem__(self, name: str) -> dict[str, Any]:
        return self.get(name)


def _release_gates():
    """``tools/release/release_gates.py`` as a module (the tools are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(
        "release_gates", ROOT / "tools" / "release" / "release_gates.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------------------------------------
# small helpers


def f2(value: float | None) -> str:
    return "-" if value is None else f"{value:.2f}"


def f3(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def f0(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


def table(header: Sequence[str], rows: Sequence[Sequence[str]], align: str) -> list[str]:
    """A Markdown table; ``align``: one character per column, ``l`` or ``r``."""
    if len(align) != len(header):
        raise ValueError(f"align {align!r} has {len(align)} columns, the header {len(header)}")
    rule = "|" + "|".join("---" if a == "l" else "---:" for a in align) + "|"
    lines = ["| " + " | ".join(header) + " |", rule]
    for row in rows:
        if len(row) != len(header):
            raise ValueError(f"row {row} has {len(row)} cells, the header {len(header)}")
        lines.append("| " + " | ".join(row) + " |")
    return lines


def link(page: Path, name: str) -> str:
    """A Markdown link from ``page`` to the results file ``name``."""
    target = os.path.relpath(RESULTS / name, page.parent)
    return f"[{name}]({target})"


def run_caption(data: dict[str, Any], run: str) -> str:
    meta = data["runs"][run]
    return f"{meta['date']}, package {meta['package']}, `{meta['command']}`"


def caption(page: Path, name: str, data: dict[str, Any], what: str = "", extra: str = "") -> str:
    """One line: what, when, on what, by which command, from which file."""
    revisions = data.get("revisions") or ({data["model"]: data["revision"]}
                                          if "revision" in data else {})
    revs = ", ".join(f"`{model}` {rev}" for model, rev in revisions.items())
    return (f"*{what or data['title']}{' (' + revs + ')' if revs else ''}. Measured "
            f"{data['date']} on a {data['hardware']}, package {data['package']}, by "
            f"`{data['command']}`. {extra + ' ' if extra else ''}Source: {link(page, name)}.*")


def gates_caption(page: Path, name: str, data: dict[str, Any], runs: Sequence[str],
                  what: str) -> str:
    used = [run for run in data["runs"] if run in set(runs)]
    parts = "; ".join(f"{run}: {run_caption(data, run)}" for run in used)
    return (f"*{what}. On a {data['hardware']}; {parts}. Source: {link(page, name)}.*")


def model(data: dict[str, Any], key: str) -> dict[str, Any]:
    try:
        return data["models"][key]
    except KeyError:
        raise KeyError(f"no model {key!r} in the results file (it has "
                       f"{', '.join(data['models'])})") from None


def share(value: float, of: float) -> str:
    return f"{100 * value / of:.0f}%"


def range_text(values: Sequence[float], digits: int = 1, suffix: str = "x") -> str:
    low, high = min(values), max(values)
    return f"{low:.{digits}f}-{high:.{digits}f}{suffix}"


def equal_time(results: Results) -> dict[tuple[str, int], dict[str, Any]]:
    return {(row["matcher"], row["keypoints"]): row for row in results["equal_time.json"]["rows"]}


def speed_ratios(results: Results, fast: str, slow: str = "kornia-lightglue-disk") -> list[float]:
    """``slow``'s ms / ``fast``'s ms at every keypoint count of the equal-time file."""
    rows = equal_time(results)
    sizes = sorted(n for (m, n) in rows if m == fast)
    return [rows[(slow, n)]["ms"] / rows[(fast, n)]["ms"] for n in sizes]


def e2e_rows(results: Results) -> dict[tuple[str, int, str, str], dict[str, Any]]:
    return {(r["pair"], r["size"], r["features"], r["matcher"]): r
            for r in results["end_to_end.json"]["rows"]}


def vo_settings(block: dict[str, Any]) -> dict[str, dict[str, dict[str, float]]]:
    """setting -> model -> grade -> ATE, the default setting included."""
    return block["settings"]


def ranks(settings: dict[str, dict[str, dict[str, float]]], setting: str, grade: str,
          model_key: str) -> int:
    values = settings[setting]
    order = sorted(values, key=lambda m: values[m][grade])
    return order.index(model_key) + 1


# ---------------------------------------------------------------------------------------------
# README


MODEL_NAMES = {"mnn": "MNN", "lightglue_pretrained": "LightGlue (authors' DISK weights)",
               "lighterglue_pretrained": "LighterGlue (authors' XFeat weights)",
               "dynamicglue_disk": "`dynamicglue-disk` v4", "dynamicglue_lg_disk":
               "`dynamicglue-lg-disk` v3", "dynamicglue_xfeat": "`dynamicglue-xfeat` v2",
               "kornia-lightglue-disk": "LightGlue (kornia, authors' DISK weights, adaptive)",
               "dynamicglue-disk": "`dynamicglue-disk` v4",
               "dynamicglue-lg-disk": "`dynamicglue-lg-disk` v3"}


def which_model(results: Results, page: Path) -> list[str]:
    disk, xfeat = results["disk_gates.json"], results["xfeat_gates.json"]
    et, e2e = equal_time(results), e2e_rows(results)
    lightglue, lighterglue = model(disk, "lightglue_pretrained"), model(xfeat,
                                                                         "lighterglue_pretrained")
    entries = [
        ("dynamic scenes (SLAM, VO) on DISK: **recommended**", "dynamicglue-lg-disk", disk,
         "dynamicglue_lg_disk", lightglue, et[("dynamicglue-lg-disk", 2048)]["ms"], "LightGlue"),
        ("dynamic scenes on DISK, where matching time counts", "dynamicglue-disk", disk,
         "dynamicglue_disk", lightglue, et[("dynamicglue-disk", 2048)]["ms"], "LightGlue"),
        ("dynamic scenes on XFeat", "dynamicglue-xfeat", xfeat, "dynamicglue_xfeat",
         lighterglue, e2e[("viewpoint", 2048, "xfeat", "dynamicglue-xfeat")]["match_ms"],
         "LighterGlue"),
        ("static scenes on DISK (the authors' baseline)", "lightglue-disk", disk,
         "lightglue_pretrained", None, et[("kornia-lightglue-disk", 2048)]["ms"], ""),
        ("static scenes on XFeat (the authors' baseline)", "lighterglue-xfeat", xfeat,
         "lighterglue_pretrained", None,
         e2e[("viewpoint", 2048, "xfeat", "lighterglue-xfeat")]["match_ms"], ""),
    ]
    rows = []
    for use, name, data, key, reference, ms, ref_name in entries:
        values = model(data, key)
        correct = values["photos"]["2048"]["correct"]
        moving = values["street"]["M_mov"]
        if reference is not None:
            correct_text = (f"{correct:.0f} ({share(correct, reference['photos']['2048']['correct'])}"
                            f" of {ref_name}'s)")
            moving_text = f"{moving:.2f} ({share(moving, reference['street']['M_mov'])} of {ref_name}'s)"
        else:
            correct_text, moving_text = f"{correct:.0f}", f"{moving:.2f}"
        speed_file = "equal_time.json" if data is disk else "end_to_end.json"
        gates_file = "disk_gates.json" if data is disk else "xfeat_gates.json"
        rows.append([use, f"`{name}`", f0(ms), correct_text, moving_text,
                     f"{link(page, speed_file)}, {link(page, gates_file)}"])
    lines = table(["use", "model", "ms per pair", "correct photograph matches", "M_mov (%)",
                   "sources"], rows, "llrrrl")
    e2e_disk = [r for r in results["end_to_end.json"]["rows"] if r["features"] == "disk"]
    shares = [r["extract_share"] * 100 for r in e2e_disk]
    gains = [e2e[(p, n, "disk", "lightglue-disk")]["total_ms"] / r["total_ms"] - 1
             for (p, n, f, m), r in e2e.items() if (f, m) == ("disk", "dynamicglue-disk")]
    ratios = speed_ratios(results, "dynamicglue-disk")
    lg_ratios = speed_ratios(results, "dynamicglue-lg-disk")
    lines += ["", f"*2048 keypoints per image. ms per pair: the matcher alone on the viewpoint pair "
              f"(graf1 -> graf3) on a {results['equal_time.json']['hardware']} "
              f"(DISK rows: 1280 px, `{results['equal_time.json']['command'].split(' --')[0]}`; "
              f"XFeat rows: 640 px, `{results['end_to_end.json']['command']}`). Correct "
              "photograph matches: the 60 homography test pairs of three photographs never "
              "trained on, summed. M_mov: the share of matches on moving objects in the 112 "
              "street test pairs (512 keypoints).*",
              "",
              f"On the CPU `dynamicglue-disk` matches {range_text(ratios)} faster than the "
              f"authors' LightGlue and `dynamicglue-lg-disk` at {range_text(lg_ratios, 2)} its "
              "speed (512-4096 keypoints); but DISK's extraction takes "
              f"{min(shares):.0f}-{max(shares):.0f}% of a DISK frame pair's time, so a frame pair "
              f"with `dynamicglue-disk` is only {100 * min(gains):.0f}-{100 * max(gains):.0f}% "
              f"faster than with LightGlue ({link(page, 'end_to_end.json')})."]
    return lines


def results_disk(results: Results, page: Path) -> list[str]:
    disk, stages = results["disk_gates.json"], results["disk_stages.json"]
    et = equal_time(results)
    vo = vo_settings(disk["vo"])[disk["vo"]["default_setting"]]
    lg = model(disk, "dynamicglue_lg_disk")
    entries = [("MNN", model(disk, "mnn"), "mnn", "mnn"),
               ("LightGlue, authors' DISK weights", model(disk, "lightglue_pretrained"),
                "lightglue_pretrained", "kornia-lightglue-disk"),
               ("`dynamicglue-disk` v4 (shipped, 0.5)", model(disk, "dynamicglue_disk"),
                "dynamicglue_disk", "dynamicglue-disk"),
               ("`dynamicglue-disk` v4, `filter_threshold=0.1`", model(stages, "stage2@0.1"),
                None, None),
               (f"`dynamicglue-lg-disk` {lg['revision']} (shipped, 0.5)", lg,
                "dynamicglue_lg_disk", "dynamicglue-lg-disk")]
    rows = []
    for label, values, vo_key, et_key in entries:
        s, p = values["street"], values["photos"]["512"]
        ate = " / ".join(f3(vo[vo_key][g]) for g in GRADES) if vo_key else "-"
        ms = f0(et[(et_key, 512)]["ms"]) if et_key else "(as 0.5)"
        rows.append([label, f"{f2(s['AUC@5'])} / {f2(s['AUC@20'])}", f2(s["P"]), f2(s["M_mov"]),
                     f2(s["K_mov"]), f0(p["correct"]), f2(p["P"]), ate, ms])
    lines = table(["", "street AUC@5 / @20", "street P", "M_mov", "K_mov",
                   "photographs: correct matches", "P", "VO ATE low / medium / high (m)",
                   "ms/pair"], rows, "lrrrrrrlr")
    runs = {values["run"] for _, values, vo_key, _ in entries if vo_key} | set(
        disk["vo"]["runs"].values())
    used = "; ".join(f"{run_caption(disk, run)}" for run in disk["runs"] if run in runs)
    lines += ["", f"*DISK, 512 keypoints per image. Street: the 112 rendered street test pairs; "
              "photographs: the 60 homography pairs of three photographs never trained on; VO: "
              f"4-DoF ATE on the graded street sequences, the mean over "
              f"{disk['vo']['scenes_per_grade']} scenes per grade; ms/pair: the matcher on the "
              f"viewpoint pair ({link(page, 'equal_time.json')}). Measured on a "
              f"{disk['hardware']}: {used}; the `0.1` row: {stages['date']}, package "
              f"{stages['package']}, `eval.py` ({link(page, 'disk_stages.json')}). "
              f"Source: {link(page, 'disk_gates.json')}.*"]
    return lines


def results_xfeat(results: Results, page: Path) -> list[str]:
    xfeat = results["xfeat_gates.json"]
    e2e = e2e_rows(results)
    vo = vo_settings(xfeat["vo"])[xfeat["vo"]["default_setting"]]
    rows = []
    for key, matcher in (("mnn", None), ("lighterglue_pretrained", "lighterglue-xfeat"),
                         ("dynamicglue_xfeat", "dynamicglue-xfeat")):
        values = model(xfeat, key)
        s = values["street"]
        photos = [f"{f0(values['photos'][n]['correct'])} ({f2(values['photos'][n]['P'])})"
                  for n in ("512", "2048")]
        ms = f0(e2e[("viewpoint", 2048, "xfeat", matcher)]["match_ms"]) if matcher else "-"
        rows.append([values["label"], f"{f2(s['AUC@5'])} / {f2(s['AUC@20'])}", f2(s["P"]),
                     f2(s["M_mov"]), f2(s["K_mov"]), *photos,
                     " / ".join(f3(vo[key][g]) for g in GRADES), ms])
    lines = table(["", "street AUC@5 / @20", "street P", "M_mov", "K_mov",
                   "photographs 512: correct (P)", "2048: correct (P)",
                   "VO ATE low / medium / high (m)", "ms/pair (2048)"], rows, "lrrrrrrlr")
    runs = {model(xfeat, key)["run"] for key in ("mnn", "lighterglue_pretrained",
                                                 "dynamicglue_xfeat")}
    used = "; ".join(run_caption(xfeat, run) for run in xfeat["runs"] if run in runs)
    lines += ["", f"*XFeat keypoints, the same splits as above (512 keypoints; photographs also "
              f"at 2048); VO: the mean over {xfeat['vo']['scenes_per_grade']} scenes per grade "
              "with XFeat extracted in the loop; ms/pair: the matcher on the viewpoint pair "
              f"({link(page, 'end_to_end.json')}). Measured on a {xfeat['hardware']}: {used}; "
              f"VO: {'; '.join(run_caption(xfeat, run) for run in sorted(set(xfeat['vo']['runs'].values())))}. "
              f"Source: {link(page, 'xfeat_gates.json')}.*"]
    return lines


def results_vio(results: Results, page: Path, backends: Sequence[str] | None = None
                ) -> list[str]:
    """The trajectory rows of ``vio_gates.json`` (those of ``backends`` when given) if that
    file exists, else nothing.

    Fields (written by ``tools/analysis/vio_gates.py``): ``title``, ``date``, ``hardware``,
    ``package``, ``command``, ``ratio`` (what the ATE ratio divides), and ``rows``: ``model``,
    ``reference``, ``revision``, ``backend``, ``grade``, ``scenes``, ``ate_model_mean``,
    ``ate_reference_mean``, ``ate_ratio_mean``, ``ci_low``, ``ci_high`` (the interval of the
    mean ratio), ``verdict``, ``scenes_to_decide`` (:func:`dg_plugin.vo.stats.scenes_to_decide`).
    """
    data = results.get("vio_gates.json", optional=True)
    if data is None:
        return []
    verdicts = {"lower": "lower", "higher": "higher", "undecided": "not ranked"}
    rows = [[f"`{r['model']}`" + (f" {r['revision']}" if r.get("revision") else ""),
             f"`{r['reference']}`", r.get("backend", "vio").upper(), r["grade"],
             str(r["scenes"]), f"{f2(r.get('ate_model_mean'))} / {f2(r.get('ate_reference_mean'))}",
             f2(r["ate_ratio_mean"]),
             "-" if r["ci_low"] is None else f"{f2(r['ci_low'])}-{f2(r['ci_high'])}",
             verdicts[r.get("verdict", "undecided")], _scenes_to_decide(r)]
            for r in data["rows"] if backends is None or r.get("backend", "vio") in backends]
    lines = table(["model", "peer", "odometry", "grade", "scenes", "mean ATE (m), model / peer",
                   "ATE ratio (mean)", "95% interval", "model's drift",
                   "scenes a ranking needs"], rows, "lllllrrrlr")
    lines += ["", f"*{data['title']}; ATE ratio: {data['ratio']}. Measured {data['date']} on a "
              f"{data['hardware']}, package {data['package']}, by `{data['command']}`. Source: "
              f"{link(page, 'vio_gates.json')}.*"]
    return lines


def _scenes_to_decide(row: dict[str, Any]) -> str:
    """``scenes_to_decide`` of a ``vio_gates.json`` row: "-" once ranked or without one."""
    needed = row.get("scenes_to_decide")
    return "-" if row.get("verdict") != "undecided" or needed is None else str(needed)


def vio_gate_rows(results: Results, page: Path) -> list[str]:
    """The VIO gates of ``vio_gates.json`` (``gates``: ``gate``, ``model``, ``reference``,
    ``value``, ``passed``)."""
    data = results.get("vio_gates.json", optional=True)
    if data is None:
        return []
    rows = [[g["gate"], f"`{g['model']}` / `{g['reference']}`", g["value"] or "-",
             "-" if g["passed"] is None else "yes" if g["passed"] else "**no**"]
            for g in data["gates"]]
    return table(["gate", "model / peer", "value", "passed"], rows, "llll") + [
        "", f"*Source: {link(page, 'vio_gates.json')}.*"]


# ---------------------------------------------------------------------------------------------
# model cards: evaluation and gates


def evaluation(results: Results, page: Path, name: str, keys: Sequence[str],
               bold: str) -> list[str]:
    data = results[name]
    rows = []
    for key in keys:
        values = model(data, key)
        s = values["street"]
        label = f"**{values['label']}**" if key == bold else values["label"]
        rows.append([label, f"{f2(s['AUC@5'])} / {f2(s['AUC@10'])} / {f2(s['AUC@20'])}",
                     f2(s["P"]), f2(s["MS"]), f2(s["M_mov"]), f2(s["K_mov"]),
                     *(f"{f0(values['photos'][n]['correct'])} ({f2(values['photos'][n]['P'])})"
                       for n in ("512", "2048"))])
    lines = table(["model", "street AUC@5 / @10 / @20", "P", "MS", "M_mov", "K_mov",
                   "photos 512: correct (P)", "photos 2048: correct (P)"], rows, "llrrrrrr")
    runs = [model(data, key)["run"] for key in keys]
    return lines + ["", gates_caption(page, name, data, runs,
                                      "The street test split (112 pairs, 512 keypoints) and the "
                                      "60 homography test pairs of three photographs never "
                                      "trained on (astronaut, camera, retina; correct: within "
                                      "3 px of the true homography), "
                                      f"{data['features'].upper() if data['features'] == 'disk' else 'XFeat'} "
                                      "keypoints")]


def gates(results: Results, page: Path, name: str, candidate: str, label: str) -> list[str]:
    """The gate table of ``candidate`` by ``release_gates.gate_rows`` (the current rules)."""
    gates_module = _release_gates()
    data = results[name]
    features, baseline = data["features"], data["baseline"]
    models = data["vo"]["settings"][data["vo"]["default_setting"]]
    street = {key: model(data, key)["street"] for key in models}
    photos = {int(n): {key: model(data, key)["photos"][n] for key in models}
              for n in ("512", "2048")}
    vo = models
    ranking = gates_module.vo_ranking({label_: values for label_, values
                                       in data["vo"]["settings"].items()})
    reference = "LightGlue" if features == "disk" else "LighterGlue"
    rows = gates_module.gate_rows(street, photos, vo, candidate, baseline=baseline,
                                  vo_versus_baseline=gates_module.VO_VERSUS_BASELINE[features],
                                  vo_ranking=ranking, reference=reference)
    text = gates_module.markdown(rows, label, "LightGlue (authors', adaptive)"
                                 if features == "disk" else "LighterGlue (authors')")
    passed = sum(row["passed"] for row in rows)
    runs = sorted({model(data, key)["run"] for key in models} | set(data["vo"]["runs"].values()))
    return text.rstrip("\n").split("\n") + [
        "", f"{passed} of {len(rows)} gates pass.", "",
        gates_caption(page, name, data, runs,
                      f"The gates of `tools/release/release_gates.py` applied to the results: "
                      f"VO on the mean of {data['vo']['scenes_per_grade']} scenes per grade, the "
                      f"ranking test over {' / '.join(data['vo']['settings'])} among "
                      f"{', '.join(models)}")]


def vo_ranks(results: Results, page: Path, name: str, block: str,
             models: Sequence[str]) -> list[str]:
    data = results[name]
    vo = data[block]
    settings = vo_settings(vo)
    labels = list(settings)
    header = [f"grade ({vo['scenes_per_grade']} scenes)", "matcher"] + [
        label.split("=")[1] + (" (default)" if label == vo["default_setting"] else "")
        for label in labels]
    versus = vo.get("versus_baseline")
    if versus:
        header += ["scenes with less drift than the baseline", "scenes a firm gap needs"]
    rows = []
    for grade in GRADES:
        for key in models:
            cells = [grade.split("_")[1], MODEL_NAMES[key]]
            cells += [f"{f3(settings[label][key][grade])} ({ranks(settings, label, grade, key)})"
                      for label in labels]
            if versus:
                own = key == "dynamicglue_xfeat"
                cells += [f"{versus[grade]['scenes_lower']} of {vo['scenes_per_grade']}"
                          if own else "", str(versus[grade]["scenes_needed"]) if own else ""]
            rows.append(cells)
    lines = table(header, rows, "ll" + "r" * (len(header) - 2))
    runs = sorted(set(vo["runs"].values()))
    return lines + ["", gates_caption(page, name, data, runs,
                                      "Mean 4-DoF ATE per grade (m) and rank under three "
                                      "keyframe rules (`odometry.keyframe_inliers`)")]


def gate_thresholds(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Header and rows of a threshold table chosen by the gates' criteria on validation
    (``tools/analysis/gate_threshold.py``): street and both photograph sizes per threshold."""
    def photos(p: dict[str, Any]) -> list[str]:
        return [f"{f0(p['correct@512'])} ({f2(p['P@512'])})",
                f"{f0(p['correct@2048'])} ({f2(p['P@2048'])})"]

    rows = []
    for row in data["rows"]:
        value = f"{row['threshold']:g}"
        total = row["criteria"] + len(row["not_met"])
        rows.append([f"**{value}**" if row["threshold"] == data["shipped"] else value,
                     f2(row["AUC@5"]), f2(row["AUC@20"]), f2(row["P"]), f2(row["M_mov"]),
                     f2(row["K_mov"]), *photos(row["photos"]), f"{row['criteria']} of {total}",
                     ", ".join(row["not_met"]) or "-"])
    b = data["baseline"]
    rows.append([b["label"], f2(b["AUC@5"]), f2(b["AUC@20"]), f2(b["P"]), f2(b["M_mov"]),
                 f2(b["K_mov"]), *photos(b["photos"]), "", ""])
    return (["threshold", "street AUC@5", "AUC@20", "P", "M_mov", "K_mov",
             "photos 512: correct (P)", "photos 2048: correct (P)", "criteria met", "not met"],
            rows)


def thresholds(results: Results, page: Path, name: str) -> list[str]:
    data = results[name]
    if any("criteria" in row for row in data["rows"]):
        header, rows = gate_thresholds(data)
        lines = table(header, rows, "r" * (len(header) - 1) + "l")
        return lines + ["", caption(page, name, data, extra=f"Rule: {data['rule']}.")]
    rows = []
    photos = any(row.get("photos") for row in data["rows"])
    for row in data["rows"]:
        value = f"{row['threshold']:g}"
        cells = [f"**{value}**" if row["threshold"] == data["shipped"] else value,
                 f2(row["AUC@5"]), f2(row["AUC@20"]), f2(row["P"]), f2(row["M_mov"]),
                 f2(row["K_mov"])]
        if photos:
            p = row.get("photos") or {}
            cells += [f2(p.get("H-AUC@5")), f2(p.get("P")), f0(p.get("correct"))]
        else:
            cells.append(f0(row["matches"]))
        rows.append(cells)
    header = ["threshold", "street AUC@5", "AUC@20", "P", "M_mov", "K_mov"]
    header += ["photographs H-AUC@5", "P", "correct"] if photos else ["matches"]
    if "baseline" in data:
        b = data["baseline"]
        rows.append([b["label"], f2(b["AUC@5"]), f2(b["AUC@20"]), f2(b["P"]), f2(b["M_mov"]),
                     f2(b["K_mov"])] + [""] * (len(header) - 6))
    lines = table(header, rows, "r" * len(header))
    return lines + ["", caption(page, name, data, extra=f"Rule: {data['rule']}.")]


def disk_stages(results: Results, page: Path) -> list[str]:
    data = results["disk_stages.json"]
    rows = []
    for key, values in data["models"].items():
        s, p = values["street"], values["photos"]["512"]
        rows.append([values["label"], f"{f2(s['AUC@5'])} / {f2(s['AUC@10'])} / {f2(s['AUC@20'])}",
                     f2(s["P"]), f2(s["MS"]), f2(s["M_mov"]), f2(s["K_mov"]),
                     f"{f2(p['H-AUC@1'])} / {f2(p['H-AUC@3'])} / {f2(p['H-AUC@5'])}", f2(p["P"]),
                     f0(p["correct"])])
    lines = table(["model", "street AUC@5 / @10 / @20", "P", "MS", "M_mov", "K_mov",
                   "H-AUC@1 / @3 / @5", "P", "correct"], rows, "llrrrrlrr")
    return lines + ["", caption(page, "disk_stages.json", data)]


def lg_disk_speed(results: Results, page: Path) -> list[str]:
    data = results["equal_time.json"]
    disk = results["disk_gates.json"]
    et = equal_time(results)
    auc = {"mnn": "mnn", "kornia-lightglue-disk": "lightglue_pretrained",
           "dynamicglue-disk": "dynamicglue_disk", "dynamicglue-lg-disk": "dynamicglue_lg_disk"}
    rows = []
    for matcher, key in auc.items():
        sizes = sorted(n for (m, n) in et if m == matcher)
        cells = [" / ".join(str(n) for n in sizes)]
        cells += [" / ".join(fmt(et[(matcher, n)][field]) for n in sizes)
                  for field, fmt in (("ms", f0), ("matches", f0), ("correct", f0))]
        cells.append(" / ".join(f"{100 * et[(matcher, n)]['P']:.1f}" for n in sizes))
        rows.append([MODEL_NAMES[matcher], *cells, f2(model(disk, key)["street"]["AUC@20"])])
    lines = table(["matcher", "N", "ms / pair", "matches", "correct", "P",
                   "street AUC@20 (512)"], rows, "lrrrrrr")
    return lines + ["", caption(page, "equal_time.json", data,
                            extra=f"Street AUC@20: {link(page, 'disk_gates.json')}.")]


def lg_disk_early_exit(results: Results, page: Path) -> list[str]:
    data = results["dynamicglue_lg_disk_early_exit.json"]
    et = equal_time(results)
    rows = []
    for row in data["rows"]:
        d = row["depth_confidence"]
        matcher = ("dynamicglue-lg-disk" if d == data["shipped"]
                   else f"dynamicglue-lg-disk@depth_confidence={d:g}")
        ms = " / ".join(f0(et[(matcher, n)]["ms"]) for n in (512, 1024, 2048, 4096))
        label = f"**{d:g}** (shipped)" if d == data["shipped"] else f"{d:g}"
        rows.append([label, f2(row["AUC@20"]), f2(row["P"]), f2(row["M_mov"]), f2(row["K_mov"]),
                     *(f"{f0(row['photos'][n]['correct'])} ({f2(row['photos'][n]['P'])})"
                       for n in ("512", "2048")), ms])
    lines = table(["depth_confidence", "street AUC@20", "P", "M_mov", "K_mov",
                   "photos 512: correct (P)", "photos 2048: correct (P)",
                   "ms @ 512 / 1024 / 2048 / 4096"], rows, "rrrrrrrl")
    return lines + ["", caption(page, "dynamicglue_lg_disk_early_exit.json", data,
                            extra=f"ms per pair: {link(page, 'equal_time.json')}.")]


def xfeat_speed(results: Results, page: Path) -> list[str]:
    data = results["end_to_end.json"]
    e2e = e2e_rows(results)
    rows = []
    for pair in ("easy", "viewpoint"):
        for size in sorted({n for (p, n, f, m) in e2e if p == pair}):
            lg = e2e[(pair, size, "xfeat", "lighterglue-xfeat")]
            dg = e2e[(pair, size, "xfeat", "dynamicglue-xfeat")]
            rows.append([PAIRS[pair], str(size), f0(dg["extract_ms"]),
                         f"{f0(lg['total_ms'])} ({f2(lg['fps'])})",
                         f"{f0(dg['total_ms'])} ({f2(dg['fps'])})",
                         f"{lg['total_ms'] / dg['total_ms']:.2f}x",
                         f"{lg['total_ms'] / dg['extract_ms']:.2f}x"])
    lines = table(["pair", "N", "XFeat extraction, both images (ms)",
                   "XFeat + LighterGlue: ms (fps)", "XFeat + `dynamicglue-xfeat`: ms (fps)",
                   "frame rate against LighterGlue's", "the same with a matcher that takes no time"],
                  rows, "lrrrrrr")
    return lines + ["", caption(page, "end_to_end.json", data)]


# ---------------------------------------------------------------------------------------------
# docs/benchmark.md


PAIRS = {"easy": "street video", "viewpoint": "viewpoint"}
PIPELINES = {("sift", "mnn"): "SIFT + MNN", ("sift", "dynamicglue_cpu"): "SIFT + `dynamicglue_cpu`",
             ("xfeat", "lighterglue-xfeat"): "XFeat + LighterGlue",
             ("xfeat", "dynamicglue-xfeat"): "XFeat + `dynamicglue-xfeat`",
             ("disk", "lightglue-disk"): "DISK + LightGlue (adaptive)",
             ("disk", "dynamicglue-disk"): "DISK + `dynamicglue-disk`"}


def bench_random(results: Results, page: Path, kind: str, allocator: str) -> list[str]:
    data = results["bench_random.json"]
    chosen = [r for r in data["rows"] if r["kind"] == kind and r["allocator"] == allocator]
    if not chosen:
        raise ValueError(f"bench_random.json has no {kind} rows with the {allocator} allocator")
    reference = {r["num_keypoints"]: r["median_ms"] for r in chosen
                 if (r["model"], r["variant"]) == ("kornia_lightglue", "full")}
    rows = []
    for r in chosen:
        cells = [r["model"], r["variant"], str(r["num_keypoints"]), f"{r['median_ms']:.1f}",
                 f"{r['p10_ms']:.1f}", f"{r['p90_ms']:.1f}", f0(r["peak_mb"])]
        if kind == "inference":
            cells.append(f"{reference[r['num_keypoints']] / r['median_ms']:.2f}")
        rows.append(cells)
    header = ["model", "variant", "N", "median ms", "p10 ms", "p90 ms", "peak MB"]
    if kind == "inference":
        header.append("x kornia LG full")
    lines = table(header, rows, "llrrrrr" + ("r" if kind == "inference" else ""))
    return lines + ["", caption(page, "bench_random.json", data)]


def bench_native(results: Results, page: Path) -> list[str]:
    """DynamicGlue's native kernels against the same fast path in PyTorch operators only."""
    data = results["bench_random.json"]
    index = {(r["allocator"], r["variant"], r["num_keypoints"]): r["median_ms"]
             for r in data["rows"] if r["kind"] == "inference" and r["model"] == "dynamicglue"}
    rows = []
    for allocator in ("default", "tuned"):
        sizes = sorted(n for (a, v, n) in index if a == allocator and v == "fast")
        rows.append([allocator] + [f"{index[(allocator, 'torch', n)] / index[(allocator, 'fast', n)]:.2f}x"
                                   for n in sizes])
    lines = table(["allocator", *(str(n) for n in sizes)], rows, "l" + "r" * len(sizes))
    return lines + ["", caption(page, "bench_random.json", data,
                                "DynamicGlue at the published size, random weights: the time of "
                                "the fast path in PyTorch operators (`torch`, as without a C "
                                "compiler or with `DG_NATIVE=0`) over its time with the native "
                                "kernels (`fast`), per keypoint count")]


def bench_equal_time(results: Results, page: Path) -> list[str]:
    data = results["equal_time.json"]
    rows = [[f"`{r['matcher']}`" if r["matcher"] != "kornia-lightglue-disk" else
             MODEL_NAMES[r["matcher"]], str(r["keypoints"]), f0(r["ms"]), f0(r["matches"]),
             f0(r["correct"]), "-" if r["P"] is None else f"{100 * r['P']:.1f}"]
            for r in data["rows"]]
    lines = table(["matcher", "N", "ms / pair", "matches", "correct", "P"], rows, "lrrrrr")
    return lines + ["", caption(page, "equal_time.json", data)]


def bench_e2e(results: Results, page: Path) -> list[str]:
    data = results["end_to_end.json"]
    order = list(PIPELINES)
    chosen = sorted(data["rows"], key=lambda r: (list(PAIRS).index(r["pair"]), r["size"],
                                                 order.index((r["features"], r["matcher"]))))
    rows = [[PAIRS[r["pair"]], str(r["size"]), PIPELINES[(r["features"], r["matcher"])],
             f0(r["extract_ms"]), f0(r["match_ms"]), f0(r["total_ms"]), f2(r["fps"]),
             f"{100 * r['extract_share']:.0f}%"] for r in chosen]
    lines = table(["pair", "N", "pipeline", "extraction ms", "matching ms", "total ms", "fps",
                   "extraction share"], rows, "lrlrrrrr")
    return lines + ["", caption(page, "end_to_end.json", data)]


def bench_zoo_kornia(results: Results, page: Path) -> list[str]:
    data = results["end_to_end.json"]
    names = {"lightglue-disk": "LightGlue-DISK", "lighterglue-xfeat": "LighterGlue-XFeat"}
    rows = [[PAIRS[r["pair"]], str(r["size"]), names[r["matcher"]], f0(r["zoo_ms"]),
             f0(r["kornia_ms"]), f"{r['zoo_ms'] / r['kornia_ms']:.2f}",
             f"{r['zoo_matches']} / {r['kornia_matches']}",
             f"{r['same_matches']} of {r['either_matches']}"] for r in data["references"]]
    lines = table(["pair", "N", "weights", "zoo ms", "kornia ms", "zoo / kornia",
                   "matches zoo / kornia", "same matches"], rows, "lrlrrrrr")
    return lines + ["", caption(page, "end_to_end.json", data,
                                "The zoo's LightGlue and LighterGlue beside "
                                "`kornia.feature.LightGlue` with the same weights and settings, "
                                "on the same keypoints, matcher time only")]


def bench_runtime(results: Results, page: Path) -> list[str]:
    """``load_matcher(..., runtime="onnx")`` against the PyTorch path (``runtime.json``,
    ``bench/bench_runtime.py``)."""
    data = results["runtime.json"]
    rows = [[f"`{r['matcher']}`", r["images"], str(r["keypoints"]),
             f0(r["torch ms"]), f0(r["torch full ms"]), f0(r["onnx ms"]),
             f"{r['torch full ms'] / r['onnx ms']:.2f}x", f"{r['torch ms'] / r['onnx ms']:.2f}x",
             f"{100 * r['same onnx / torch full']:.1f} / {100 * r['same onnx / torch']:.1f}"]
            for r in data["rows"]]
    lines = table(["matcher", "pair", "N", "PyTorch ms (adaptive)", "PyTorch ms (full depth)",
                   "onnx ms", "onnx speed-up over full depth", "over adaptive",
                   "same matches (%), onnx vs full / vs adaptive"], rows, "llrrrrrrr")
    return lines + ["", caption(page, "runtime.json", data,
                                f"CPU latency of `load_matcher(..., runtime=\"onnx\")` beside "
                                f"the PyTorch path, median of {data['repeats']} interleaved "
                                f"calls, {data['threads']} threads each (torch "
                                f"{data['torch']}, onnxruntime {data['onnxruntime']})")]


def street_dominant(results: Results, page: Path) -> list[str]:
    """The keypoint shares of the dominant street grade (``dominant_share.json``)."""
    data = results["dominant_share.json"]
    rows = [[r["scene"], r["kind"], r["features"].upper(),
             f"{r['moving_max']:.2f} / {r['moving_mean']:.2f}", f"{r['dominant_max']:.2f}",
             str(r["run_frames"]), "yes" if r["holds"] else "**no**"] for r in data["rows"]]
    lines = table(["scene", "kind", "features", "moving share max / mean",
                   "one object or group: max", "longest run >= 50 % (frames)", "holds"],
                  rows, "lllrrrl")
    return lines + ["", f"*Source: {link(page, 'dominant_share.json')}.*"]


TABLES: dict[str, Callable[[Results, Path], list[str]]] = {
    "street-dominant": street_dominant,
    "bench-runtime": bench_runtime,
    "which-model": which_model,
    "results-disk": results_disk,
    "results-xfeat": results_xfeat,
    "results-vio": lambda r, p: results_vio(r, p, backends=["vio"]),
    "results-vio-pnp": results_vio,
    "vio-gates": vio_gate_rows,
    "disk-stages": disk_stages,
    "disk-thresholds": lambda r, p: thresholds(r, p, "dynamicglue_disk_thresholds.json"),
    "disk-gates": lambda r, p: gates(r, p, "disk_gates.json", "dynamicglue_disk", "v4 (0.5)"),
    "lg-disk-thresholds": lambda r, p: thresholds(r, p, "dynamicglue_lg_disk_thresholds.json"),
    "lg-disk-evaluation": lambda r, p: evaluation(
        r, p, "disk_gates.json", ["dynamicglue_lg@stage0", "dynamicglue_lg_disk",
                                  "lightglue_pretrained", "mnn", "dynamicglue_disk"],
        "dynamicglue_lg_disk"),
    "lg-disk-gates": lambda r, p: gates(
        r, p, "disk_gates.json", "dynamicglue_lg_disk",
        f"{model(r['disk_gates.json'], 'dynamicglue_lg_disk')['revision']} (0.5)"),
    "disk-vo": lambda r, p: vo_ranks(r, p, "disk_gates.json", "vo",
                                     ["mnn", "lightglue_pretrained", "dynamicglue_disk",
                                      "dynamicglue_lg_disk"]),
    "lg-disk-speed": lg_disk_speed,
    "lg-disk-early-exit": lg_disk_early_exit,
    "xfeat-thresholds": lambda r, p: thresholds(r, p, "dynamicglue_xfeat_thresholds.json"),
    "xfeat-evaluation": lambda r, p: evaluation(
        r, p, "xfeat_gates.json", ["dynamicglue_lg@start_v2", "dynamicglue_xfeat",
                                   "lighterglue_pretrained", "mnn"], "dynamicglue_xfeat"),
    "xfeat-gates": lambda r, p: gates(r, p, "xfeat_gates.json", "dynamicglue_xfeat", "v2 (0.3)"),
    "xfeat-vo": lambda r, p: vo_ranks(r, p, "xfeat_gates.json", "vo",
                                      ["mnn", "lighterglue_pretrained", "dynamicglue_xfeat"]),
    "xfeat-speed": xfeat_speed,
    "bench-random-default": lambda r, p: bench_random(r, p, "inference", "default"),
    "bench-random-tuned": lambda r, p: bench_random(r, p, "inference", "tuned"),
    "bench-training": lambda r, p: bench_random(r, p, "training", "default"),
    "bench-native": bench_native,
    "bench-equal-time": bench_equal_time,
    "bench-e2e": bench_e2e,
    "bench-zoo-kornia": bench_zoo_kornia,
}


def pages(root: Path = ROOT) -> list[Path]:
    """Every Markdown page of the repository that holds a table marker."""
    candidates = [root / "README.md", *sorted((root / "docs").rglob("*.md"))]
    return [p for p in candidates if p.is_file() and "<!-- table:" in p.read_text()]


def render(text: str, page: Path, results: Results) -> str:
    """``text`` with every marked table rewritten from the results."""
    opened = re.findall(r"<!-- table:([\w-]+) -->", text)
    closed = re.findall(r"<!-- /table:([\w-]+) -->", text)
    if opened != closed:
        raise ValueError(f"{page}: table markers do not pair up: opened {opened}, closed {closed}")

    def replace(match: re.Match) -> str:
        name, end = match.group(1), match.group(3)
        if name != end:
            raise ValueError(f"{page}: <!-- table:{name} --> is closed by <!-- /table:{end} -->")
        if name not in TABLES:
            raise ValueError(f"{page}: no table named {name!r} (known: {', '.join(TABLES)})")
        lines = TABLES[name](results, page)
        body = "\n".join(lines) + "\n" if lines else ""
        return f"<!-- table:{name} -->\n{body}<!-- /table:{name} -->"

    return MARKER.sub(replace, text)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 when a page's table differs from its file")
    parser.add_argument("--results", type=Path, default=RESULTS,
                        help="folder of the results files (default docs/results)")
    args = parser.parse_args(argv)
    results = Results(args.results)
    stale = []
    for page in pages():
        text = page.read_text()
        try:
            new = render(text, page, results)
        except (ValueError, KeyError, FileNotFoundError) as error:
            print(f"write_tables.py: {error}", file=sys.stderr)
            return 2
        if new != text:
            stale.append(page.relative_to(ROOT))
            if not args.check:
                from dg_plugin.io import write_atomic

                write_atomic(page, new)
    verb = "differ from their results files" if args.check else "rewritten"
    for path in stale:
        print(f"{path}: tables {verb}")
    return 1 if stale and args.check else 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    raise SystemExit(main())
