"""tools/analysis/vo_ranking.py: rankings of hand-made VO sweeps under two settings."""

from __future__ import annotations

import json

import pytest


def write_sweep(folder, ates):
    """``ates``: model -> sequence -> ATE; one vo_metrics.json per model."""
    for index, (model, sequences) in enumerate(ates.items()):
        (folder / f"{index}_{model}").mkdir(parents=True)
        (folder / f"{index}_{model}" / "vo_metrics.json").write_text(json.dumps(
            {"model": model, "sequences": {
                name: {"ate_4dof": {"rmse": ate}, "ate_se3": {"rmse": ate},
                       "tracking_losses": 0} for name, ate in sequences.items()}}))


def test_a_ranking_holds_only_where_every_setting_orders_the_models_alike(load_tool, tmp_path):
    ranking = load_tool("vo_ranking")
    # low: a beats b under both (means 0.2 vs 0.3, then 0.25 vs 0.35); high: the order flips
    write_sweep(tmp_path / "s1", {"a": {"low": 0.1, "low@2": 0.3, "high": 0.5},
                                  "b": {"low": 0.4, "low@2": 0.2, "high": 0.6}})
    write_sweep(tmp_path / "s2", {"a": {"low": 0.2, "low@2": 0.3, "high": 0.7},
                                  "b": {"low": 0.3, "low@2": 0.4, "high": 0.6}})
    ranked = ranking.main([f"100:{tmp_path / 's1'}", f"140:{tmp_path / 's2'}",
                           "--out", str(tmp_path / "out")])
    assert ranked["low"]["holds"] and ranked["low"]["orders"]["100"] == ["a", "b"]
    assert not ranked["high"]["holds"]
    assert ranked["high"]["orders"] == {"100": ["a", "b"], "140": ["b", "a"]}
    text = (tmp_path / "out" / "vo_ranking.md").read_text()
    assert "| low | a | 0.200 (1) | 0.250 (1) |" in text
    assert "| high | **no** | a < b | b < a |" in text
    write_sweep(tmp_path / "s3", {"a": {"low": 0.1}})
    with pytest.raises(ValueError, match="other groups or models"):
        ranking.main([f"100:{tmp_path / 's1'}", f"x:{tmp_path / 's3'}",
                      "--out", str(tmp_path / "out")])


def test_scenes_needed_is_the_hardest_pairs_two_standard_error_count(load_tool, tmp_path):
    ranking = load_tool("vo_ranking")
    # a - b per (setting, scene): 0.1, -0.1 | 0.3, 0.1 -> mean 0.1, sd sqrt(0.08 / 3):
    # (2 * 0.1633 / 0.1)^2 = 10.67 -> 11 scenes; c is about 1 m worse than both everywhere
    # (1 scene); c has no "low@2" under s2, so its pairs have the 3 samples it has
    write_sweep(tmp_path / "s1", {"a": {"low": 0.3, "low@2": 0.2}, "b": {"low": 0.2, "low@2": 0.3},
                                  "c": {"low": 1.3, "low@2": 1.3}})
    write_sweep(tmp_path / "s2", {"a": {"low": 0.6, "low@2": 0.4}, "b": {"low": 0.3, "low@2": 0.3},
                                  "c": {"low": 1.6}})
    scenes = {label: ranking.read_scenes(tmp_path / label) for label in ("s1", "s2")}
    needed = ranking.scenes_needed(scenes)["low"]
    assert needed["pair"] == ["a", "b"] and needed["scenes"] == 2
    assert needed["gap"] == pytest.approx(0.1) and needed["sd"] == pytest.approx((0.08 / 3) ** 0.5)
    assert needed["needed"] == 11
    # equal means: no number of scenes orders the pair
    write_sweep(tmp_path / "s3", {"a": {"low": 0.3}, "b": {"low": 0.3}})
    assert ranking.scenes_needed({"s3": ranking.read_scenes(tmp_path / "s3")})["low"]["needed"] is None
    text = ranking.scenes_markdown(ranking.scenes_needed(scenes))
    assert "| low | 2 | a vs b | 0.100 | 0.163 | 11 |" in text
