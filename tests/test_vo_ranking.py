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
