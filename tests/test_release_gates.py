"""tools/release/release_gates.py: the gate rules on hand-made tables, and the comparison files."""

from __future__ import annotations

import json

import pytest

BASE = "lightglue_pretrained"


def tables(candidate_auc: float, candidate_correct_2048: float):
    street = {BASE: {"M_mov": 2.0, "K_mov": 40.0, "AUC@20": 90.0, "P": 95.0},
              "cand": {"M_mov": 0.4, "K_mov": 10.0, "AUC@20": candidate_auc, "P": 96.0}}
    photos = {512: {BASE: {"correct": 1000.0, "P": 90.0}, "cand": {"correct": 950.0, "P": 91.0}},
              2048: {BASE: {"correct": 4000.0, "P": 88.0},
                     "cand": {"correct": candidate_correct_2048, "P": 89.0}}}
    vo = {BASE: {"street_low": 0.5, "street_medium": 0.6, "street_high": 0.8},
          "mnn": {"street_low": 1.0, "street_medium": 1.1, "street_high": 1.2},
          "cand": {"street_low": 0.4, "street_medium": 0.7, "street_high": 0.7}}
    return street, photos, vo


def test_raised_gates_by_hand(load_tool):
    gates = load_tool("release_gates")
    street, photos, vo = tables(candidate_auc=89.2, candidate_correct_2048=3500.0)
    rows = {row["gate"]: row for row in gates.gate_rows(street, photos, vo, "cand")}
    assert rows["street M_mov (%)"]["passed"]          # 0.4 <= 0.5
    assert rows["street K_mov (%)"]["passed"]          # 10 <= 10
    assert rows["street AUC@20"]["passed"]             # 89.2 >= 89.0
    assert rows["photos @512 correct matches"]["passed"]        # 950 >= 900
    assert not rows["photos @2048 correct matches"]["passed"]   # 3500 < 3600
    assert "88% of it" in rows["photos @2048 correct matches"]["rule"]
    assert not rows["VO ATE street_medium (m)"]["passed"]       # 0.7 > 0.6
    assert rows["VO ATE street_high (m)"]["passed"]
    assert all(rows[f"VO ATE {s} (m) vs MNN"]["passed"] for s in gates.SEQUENCES)
    # one point of margin: 88.9 fails, the earlier release's 3 points would pass it
    street, photos, _ = tables(candidate_auc=88.9, candidate_correct_2048=3700.0)
    raised = {row["gate"]: row["passed"] for row in gates.gate_rows(street, photos, None, "cand")}
    assert not raised["street AUC@20"] and raised["photos @2048 correct matches"]
    assert not any(name.startswith("VO") for name in raised)  # VO not run: no VO rows
    earlier = {row["gate"]: row["passed"]
               for row in gates.gate_rows(street, photos, None, "cand", auc_margin=3.0)}
    assert earlier["street AUC@20"]


def test_comparison_files_are_read_with_the_total_correct_count(load_tool, tmp_path):
    gates = load_tool("release_gates")
    run = tmp_path / "run0"
    run.mkdir()
    (run / "metrics.json").write_text('{"test/num_correct": 1234}')
    (tmp_path / "comparison.csv").write_text(
        f"model,AUC@20,P,overrides,run_dir\ncand,90.5,97.25,x,{run}\n")
    rows = gates.read_comparison(tmp_path / "comparison.csv")
    assert rows == {"cand": {"AUC@20": 90.5, "P": 97.25, "correct": 1234.0}}
    with pytest.raises(FileNotFoundError, match="without --no-run"):
        gates.read_comparison(tmp_path / "missing.csv")


def test_xfeat_gates_compare_lighterglue_on_every_vo_sequence(load_tool):
    gates = load_tool("release_gates")
    street, photos, vo = tables(candidate_auc=89.2, candidate_correct_2048=3700.0)
    rename = {BASE: gates.BASELINES["xfeat"]}

    def renamed(table):
        return {rename.get(model, model): value for model, value in table.items()}
    street, vo = renamed(street), renamed(vo)
    photos = {n: renamed(table) for n, table in photos.items()}
    vo["cand"]["street_low"] = 0.55  # worse than LighterGlue's 0.5, better than MNN's 1.0
    rows = {row["gate"]: row for row in gates.gate_rows(
        street, photos, vo, "cand", baseline=gates.BASELINES["xfeat"],
        vo_versus_baseline=gates.VO_VERSUS_BASELINE["xfeat"])}
    assert rows["street AUC@20"]["baseline"] == 90.0
    assert not rows["VO ATE street_low (m)"]["passed"]       # 0.55 > 0.5
    assert rows["VO ATE street_low (m) vs MNN"]["passed"]
    assert not rows["VO ATE street_medium (m)"]["passed"]    # 0.7 > 0.6
    assert rows["VO ATE street_high (m)"]["passed"]           # 0.7 <= 0.8
    # the DISK rules leave street_low to the MNN gate
    disk = {row["gate"] for row in gates.gate_rows(
        street, photos, vo, "cand", baseline=gates.BASELINES["xfeat"])}
    assert "VO ATE street_low (m)" not in disk


def test_vo_gates_read_each_grades_mean_over_its_scenes(load_tool, tmp_path):
    gates = load_tool("release_gates")

    def sequence(ate):
        return {"ate_4dof": {"rmse": ate}, "ate_se3": {"rmse": ate}, "tracking_losses": 0}
    for model, ates in (("cand", {"street_low": 0.3, "street_low@2": 0.5, "street_high": 0.9}),
                        ("mnn", {"street_low": 0.4, "street_low@2": 0.2, "street_high": None})):
        (tmp_path / model).mkdir()
        (tmp_path / model / "vo_metrics.json").write_text(json.dumps(
            {"model": model, "sequences": {name: sequence(ate) for name, ate in ates.items()}}))
    with pytest.raises(ValueError, match="model=mnn has no ATE on street_high"):
        gates.read_vo(tmp_path)
    (tmp_path / "mnn" / "vo_metrics.json").unlink()
    assert gates.read_vo(tmp_path) == {"cand": {"street_low": pytest.approx(0.4),
                                                "street_high": 0.9}}


def test_vo_ranking_gate_passes_only_where_every_grade_keeps_its_order(load_tool):
    gates = load_tool("release_gates")
    street, photos, vo = tables(candidate_auc=89.2, candidate_correct_2048=3700.0)
    flipped = {model: dict(grades) for model, grades in vo.items()}
    flipped["cand"]["street_high"] = 0.9  # worst on high with this setting, best before
    same = gates.vo_ranking({"kf=100": vo, "kf=120": vo})
    assert same == {"labels": ["kf=100", "kf=120"],
                    "holds": {"street_low": True, "street_medium": True, "street_high": True}}
    changed = gates.vo_ranking({"kf=100": vo, "kf=120": flipped})
    assert not changed["holds"]["street_high"] and changed["holds"]["street_low"]
    rows = {row["gate"]: row for row in gates.gate_rows(street, photos, vo, "cand",
                                                        vo_ranking=changed)}
    row = rows["VO ranking under kf=100 / kf=120"]
    assert row["candidate"] == "changes (street_high)" and not row["passed"]
    assert "| holds | - |" in gates.markdown(
        gates.gate_rows(street, photos, vo, "cand", vo_ranking=same), "cand")
    assert gates.default_keyframe_inliers() == 120


def test_a_model_run_here_wins_over_an_earlier_folders_result(load_tool, tmp_path):
    gates = load_tool("release_gates")

    def write(folder, rows):
        """rows: model -> (AUC@20, P, correct) in every comparison of the gates."""
        for split in ("street", "homography_512", "homography_2048"):
            (folder / split).mkdir(parents=True)
            lines = ["model,AUC@20,P,M_mov,K_mov,overrides,run_dir"]
            for model, (auc, precision, correct) in rows.items():
                run = folder / split / model
                run.mkdir()
                (run / "metrics.json").write_text(json.dumps({"test/num_correct": correct}))
                lines.append(f"{model},{auc},{precision},0.1,1.0,x,{run}")
            (folder / split / "comparison.csv").write_text("\n".join(lines) + "\n")

    write(tmp_path / "earlier", {"mnn": (80.0, 90.0, 100), BASE: (90.0, 99.0, 1000),
                                 "cand": (70.0, 90.0, 10)})
    write(tmp_path / "now", {"cand": (89.5, 99.5, 950)})
    rows = gates.main(["--candidate", "cand", "--no-run", "--skip-vo",
                       "--out", str(tmp_path / "now"), "--extra-out", str(tmp_path / "earlier")])
    values = {row["gate"]: row for row in rows}
    assert values["street AUC@20"]["candidate"] == 89.5 and values["street AUC@20"]["passed"]
    assert values["photos @512 correct matches"]["candidate"] == 950
