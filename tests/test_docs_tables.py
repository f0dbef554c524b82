"""The results tables of the pages are what tools/docs/write_tables.py writes from the committed
results files in docs/results/: a hand edit of a table, or a results file that changed without
the pages, fails here."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def write_tables():
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "write_tables", ROOT / "tools" / "docs" / "write_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def page_ids():
    return [str(p.relative_to(ROOT)) for p in
            [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
            if "<!-- table:" in p.read_text()]


@pytest.mark.parametrize("page", page_ids())
def test_page_tables_equal_what_the_script_writes(write_tables, page):
    path = ROOT / page
    text = path.read_text()
    expected = write_tables.render(text, path, write_tables.Results())
    assert expected == text, (f"{page}: a results table differs from docs/results/; run "
                              "`python tools/docs/write_tables.py`")


def test_the_pages_hold_the_tables_the_readme_and_cards_need(write_tables):
    names = {match[0] for page in page_ids()
             for match in write_tables.MARKER.findall((ROOT / page).read_text())}
    for name in ("which-model", "results-disk", "results-xfeat", "results-vio", "disk-gates",
                 "lg-disk-gates", "xfeat-gates", "lg-disk-evaluation", "xfeat-evaluation"):
        assert name in names, f"no page holds <!-- table:{name} -->"


def test_every_results_file_is_used_and_says_what_produced_it(write_tables):
    used_names = {name for page in page_ids()
                  for name in re.findall(r"\([^()]*?results/([\w.]+\.json)\)",
                                         (ROOT / page).read_text())}
    for path in sorted((ROOT / "docs" / "results").glob("*.json")):
        data = json.loads(path.read_text())
        assert path.name in used_names, f"{path.name} feeds no table"
        meta = [data] + list(data.get("runs", {}).values())
        for entry in meta:
            if "runs" in entry:
                continue
            for field in ("date", "package", "command"):
                assert entry.get(field), f"{path.name}: {field} missing"
        assert data.get("hardware"), f"{path.name}: hardware missing"


@pytest.fixture
def results_copy(tmp_path):
    folder = tmp_path / "results"
    shutil.copytree(ROOT / "docs" / "results", folder)
    return folder


def _edit(folder: Path, name: str, change) -> None:
    path = folder / name
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_a_changed_number_reaches_the_readme_and_the_card(write_tables, results_copy):
    def change(data):
        data["models"]["dynamicglue_lg_disk"]["street"]["AUC@20"] = 12.34
    _edit(results_copy, "disk_gates.json", change)
    results = write_tables.Results(results_copy)
    readme = write_tables.render((ROOT / "README.md").read_text(), ROOT / "README.md", results)
    row = next(line for line in readme.splitlines()
               if line.startswith("| `dynamicglue-lg-disk` v3 (shipped"))
    assert "72.45 / 12.34" in row
    card = ROOT / "docs" / "models" / "dynamicglue-lg-disk.md"
    text = write_tables.render(card.read_text(), card, results)
    # the gate applies release_gates' rule to the new number: 12.34 < 91.97 - 1
    gate = next(line for line in text.splitlines() if line.startswith("| street AUC@20 |"))
    assert gate == "| street AUC@20 | 12.34 | 91.97 | >= LightGlue - 1 (90.97) | **no** |"


def test_gate_rows_follow_release_gates_rules(write_tables):
    # dynamicglue-disk v4: M_mov 0.49 <= 0.25 * 2.34 = 0.585 passes; photos 5848 < 0.9 * 9082
    lines = write_tables.gates(write_tables.Results(), ROOT / "docs" / "models" / "x.md",
                               "disk_gates.json", "dynamicglue_disk", "v4")
    rows = {line.split(" | ")[0].lstrip("| "): line for line in lines if line.startswith("| ")}
    assert rows["street M_mov (%)"].endswith("| yes |")
    assert "(8174)" in rows["photos @512 correct matches"]
    assert rows["photos @512 correct matches"].endswith("| **no** |")
    # VO: medium 0.161 > LightGlue's 0.144 fails, and beats MNN's 0.176
    assert rows["VO ATE street_medium (m)"].endswith("| **no** |")
    assert rows["VO ATE street_medium (m) vs MNN"].endswith("| yes |")


def test_speed_ratios_come_from_the_equal_time_file(write_tables):
    # LightGlue 119 / 293 / 1058 / 3873 ms against dynamicglue-disk 28 / 61 / 166 / 460 ms
    ratios = write_tables.speed_ratios(write_tables.Results(), "dynamicglue-disk")
    assert ratios == pytest.approx([119 / 28, 293 / 61, 1058 / 166, 3873 / 460])
    assert write_tables.range_text(ratios) == "4.2-8.4x"


def test_vio_table_appears_only_with_its_file(write_tables, results_copy):
    (results_copy / "vio_gates.json").unlink(missing_ok=True)
    results = write_tables.Results(results_copy)
    assert write_tables.TABLES["results-vio"](results, ROOT / "README.md") == []
    assert write_tables.vio_gate_rows(results, ROOT / "README.md") == []
    (results_copy / "vio_gates.json").write_text(json.dumps({
        "title": "VIO on the graded streets", "date": "2027-01-02", "hardware": "a CPU",
        "package": "1.0.0", "command": "python vo.py mode=vio", "ratio": "ATE / LightGlue's ATE",
        "rows": [{"model": "dynamicglue-lg-disk", "reference": "lightglue_pretrained",
                  "revision": "v2", "backend": "vio", "grade": "street_high", "scenes": 6,
                  "ate_model_mean": 0.4, "ate_reference_mean": 0.5, "ate_ratio_mean": 0.853,
                  "ci_low": 0.712, "ci_high": 0.994, "verdict": "lower"},
                 {"model": "dynamicglue-lg-disk", "reference": "lightglue_pretrained",
                  "revision": "v2", "backend": "pnp", "grade": "street_high", "scenes": 6,
                  "ate_model_mean": 0.5, "ate_reference_mean": 0.5, "ate_ratio_mean": 1.02,
                  "ci_low": 0.9, "ci_high": 1.1, "verdict": "undecided",
                  "scenes_to_decide": 23}],
        "gates": [{"gate": "street_high: ATE", "model": "dynamicglue-lg-disk",
                   "reference": "lightglue_pretrained", "value": "0.85x", "passed": False}]}))
    results = write_tables.Results(results_copy)
    lines = write_tables.TABLES["results-vio"](results, ROOT / "README.md")
    assert lines[2] == ("| `dynamicglue-lg-disk` v2 | `lightglue_pretrained` | VIO | street_high | 6 | "
                        "0.40 / 0.50 | 0.85 | 0.71-0.99 | lower | - |")
    assert "2027-01-02" in lines[-1] and "vio_gates.json" in lines[-1]
    assert lines[3] == "" and len(lines) == 5  # the README's table: the VIO rows only
    both = write_tables.results_vio(results, ROOT / "docs" / "vo.md", backends=None)
    assert both[3] == ("| `dynamicglue-lg-disk` v2 | `lightglue_pretrained` | PNP | street_high | 6 | "
                       "0.50 / 0.50 | 1.02 | 0.90-1.10 | not ranked | 23 |")
    gates = write_tables.vio_gate_rows(results, ROOT / "README.md")
    assert gates[2] == ("| street_high: ATE | `dynamicglue-lg-disk` / `lightglue_pretrained` | "
                        "0.85x | **no** |")


def test_markers_that_do_not_pair_or_name_no_table_are_errors(write_tables):
    results = write_tables.Results()
    page = ROOT / "README.md"
    with pytest.raises(ValueError, match="do not pair up"):
        write_tables.render("<!-- table:which-model -->\n", page, results)
    with pytest.raises(ValueError, match="no table named 'nothere'"):
        write_tables.render("<!-- table:nothere -->\n<!-- /table:nothere -->", page, results)


def test_a_missing_or_broken_results_file_is_named(write_tables, tmp_path):
    with pytest.raises(FileNotFoundError, match="disk_gates.json"):
        write_tables.Results(tmp_path)["disk_gates.json"]
    (tmp_path / "disk_gates.json").write_text("{")
    with pytest.raises(ValueError, match="disk_gates.json is not valid JSON"):
        write_tables.Results(tmp_path)["disk_gates.json"]


def _job(folder: Path, job: int, model: str, metrics: dict) -> Path:
    run_dir = folder / f"{job}_{model}"
    run_dir.mkdir(parents=True)
    (run_dir / "metrics.json").write_text(json.dumps({"model": model, **metrics}))
    return run_dir


def _sweep(folder: Path, rows: dict[str, dict[str, float]], correct: dict[str, int]) -> None:
    header = ["model", "overrides", *next(iter(rows.values())), "job", "run_dir"]
    lines = [",".join(header)]
    for job, (model, values) in enumerate(rows.items()):
        run_dir = _job(folder, job, model, {"test/num_correct": correct[model]})
        lines.append(",".join([model, "", *(str(v) for v in values.values()), str(job),
                               str(run_dir)]))
    (folder / "comparison.csv").write_text("\n".join(lines) + "\n")


def _vo_sweep(folder: Path, ates: dict[str, dict[str, list[float]]]) -> None:
    for job, (model, grades) in enumerate(ates.items()):
        sequences = {}
        for grade, values in grades.items():
            for k, ate in enumerate(values):
                name = grade if k == 0 else f"{grade}@{k + 1}"
                sequences[name] = {"ate_4dof": {"rmse": ate}, "ate_se3": {"rmse": ate},
                                   "tracking_losses": 0}
        run_dir = folder / f"{job}_{model}"
        run_dir.mkdir(parents=True)
        (run_dir / "vo_metrics.json").write_text(json.dumps({"model": model,
                                                             "sequences": sequences}))


def test_collect_gates_stores_a_gates_folder_that_the_tables_then_show(
        write_tables, results_copy, tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "collect_gates", ROOT / "tools" / "docs" / "collect_gates.py")
    collect_gates = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(collect_gates)
    gates = tmp_path / "gates"
    street = {"AUC@5": 70.0, "AUC@10": 80.0, "AUC@20": 90.123456, "P": 99.9, "MS": 60.0,
              "M_mov": 0.2, "K_mov": 3.0}
    for sub, correct in (("street", 0), ("homography_512", 8800), ("homography_2048", 40000)):
        (gates / sub).mkdir(parents=True)
        _sweep(gates / sub, {"dynamicglue_lg_disk": {**street, "P": 88.0 if correct else 99.9}},
               {"dynamicglue_lg_disk": correct})
    # two scenes per grade: the stored ATE is their mean
    _vo_sweep(gates / "vo", {"dynamicglue_lg_disk": {"street_low": [0.2, 0.4],
                                                     "street_medium": [0.1, 0.3],
                                                     "street_high": [0.05, 0.15]}})
    path = results_copy / "disk_gates.json"
    data = json.loads(path.read_text())
    collect_gates.collect(gates, data, "gates_new", {"date": "2027-01-01", "package": "1.0.0",
                                                     "command": "python x.py"},
                          ["dynamicglue_lg_disk"])
    entry = data["models"]["dynamicglue_lg_disk"]
    assert entry["run"] == "gates_new" and entry["label"].startswith("`dynamicglue-lg-disk`")
    assert entry["street"]["AUC@20"] == 90.1235
    assert entry["photos"] == {"512": {"correct": 8800, "P": 88.0},
                               "2048": {"correct": 40000, "P": 88.0}}
    assert data["vo"]["settings"]["keyframe_inliers=120"]["dynamicglue_lg_disk"] == {
        "street_low": 0.3, "street_medium": 0.2, "street_high": 0.1}
    path.write_text(json.dumps(data))
    readme = write_tables.render((ROOT / "README.md").read_text(), ROOT / "README.md",
                                 write_tables.Results(results_copy))
    row = next(line for line in readme.splitlines()
               if line.startswith("| `dynamicglue-lg-disk` v3 (shipped"))
    assert "70.00 / 90.12" in row and "| 8800 | 88.00 | 0.300 / 0.200 / 0.100 |" in row
    assert "2027-01-01, package 1.0.0, `python x.py`" in readme  # the caption names the run
