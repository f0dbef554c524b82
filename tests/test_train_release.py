"""tools/release/train_release.py: the stages chain by init_from, resume from last.ckpt, skip when done."""

from __future__ import annotations

import json

import pytest


@pytest.fixture()
def tool(load_tool):
    return load_tool("train_release")


def test_stages_chain_resume_and_skip(tool, tmp_path, monkeypatch):
    commands = []

    def fake_run(command, check, cwd):
        commands.append(command)
        experiment = next(a for a in command if a.startswith("experiment="))
        name = {e: n for n, e in tool.STAGES}[experiment.split("=", 1)[1]]
        folder = tool.stage_dir(tmp_path, name) / "checkpoints"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "epoch_003.ckpt").write_bytes(b"best")
        (folder / "last.ckpt").write_bytes(b"last")

    monkeypatch.setattr(tool.subprocess, "run", fake_run)
    names = [n for n, _ in tool.STAGES]
    assert names == ["1_homography", "1b_wallpapers", "2_street"]
    # Stage 1 finished earlier; stage 1b was interrupted (its last.ckpt exists).
    first = tool.stage_dir(tmp_path, names[0])
    (first / "checkpoints").mkdir(parents=True)
    (first / "done.json").write_text(json.dumps(
        {"best_checkpoint": str(first / "checkpoints" / "epoch_007.ckpt")}))
    interrupted = tool.stage_dir(tmp_path, names[1]) / "checkpoints"
    interrupted.mkdir(parents=True)
    (interrupted / "last.ckpt").write_bytes(b"last")
    best = tool.main(["--log-dir", str(tmp_path), "--out", "", "trainer=cpu"])
    assert len(commands) == 2                         # stage 1 skipped
    assert f"ckpt_path={interrupted / 'last.ckpt'}" in commands[0]
    assert not any(a.startswith("init_from=") for a in commands[0])   # resumes instead
    assert f"init_from={interrupted / 'epoch_003.ckpt'}" in commands[1]
    assert all("trainer=cpu" in c for c in commands)
    assert best == tool.stage_dir(tmp_path, names[2]) / "checkpoints" / "epoch_003.ckpt"
    done = json.loads((tool.stage_dir(tmp_path, names[2]) / "done.json").read_text())
    assert done["init_from"] == str(interrupted / "epoch_003.ckpt")
    # A second run finds every stage done and runs nothing.
    commands.clear()
    assert tool.main(["--log-dir", str(tmp_path), "--out", ""]) == best
    assert commands == []


@pytest.mark.parametrize("flag, expected", [([], None), (["--filter-threshold", "0.3"], 0.3)])
def test_export_stores_the_release_threshold(tool, tmp_path, flag, expected):
    from dg_plugin import load_matcher
    from dg_plugin.models.dynamicglue import shipped_folder

    previous = tool.stage_dir(tmp_path, "1b_wallpapers") / "checkpoints"
    previous.mkdir(parents=True)
    (previous / "epoch_001.ckpt").write_bytes(b"stage 1b")  # not read: stage 2 is done
    done = tool.stage_dir(tmp_path, "2_street")
    done.mkdir(parents=True)
    # load_matcher reads an exported folder as it reads a checkpoint: the shipped one stands in
    (done / "done.json").write_text(json.dumps({"best_checkpoint": str(shipped_folder("disk"))}))
    out = tmp_path / "exported"
    tool.main(["--log-dir", str(tmp_path), "--stages", "2_street", "--out", str(out), *flag])
    threshold = tool.RELEASE_FILTER_THRESHOLD if expected is None else expected
    config = json.loads((out / "config.json").read_text())
    assert config["matcher_conf"]["filter_threshold"] == threshold
    assert load_matcher(out).matcher.filter_threshold == threshold


def test_export_threshold_must_be_a_probability(tool, tmp_path, monkeypatch):
    def no_training(*args, **kwargs):
        raise AssertionError("the bad threshold must be refused before any stage runs")

    monkeypatch.setattr(tool.subprocess, "run", no_training)
    with pytest.raises(SystemExit):
        tool.main(["--log-dir", str(tmp_path), "--filter-threshold", "1.5"])


def test_release_threshold_is_the_same_in_the_tool_the_weights_and_the_model_config(tool):
    # three copies of one choice (docs/models/dynamicglue-disk.md "Threshold"): the export default, the shipped
    # config.json, and model=dynamicglue_disk (whose key lets eval.py / vo.py override it)
    from omegaconf import OmegaConf

    from dg_plugin.models.dynamicglue import shipped_conf

    model_conf = OmegaConf.load(tool.ROOT / "conf" / "model" / "dynamicglue_disk.yaml")
    assert shipped_conf("disk")["filter_threshold"] == tool.RELEASE_FILTER_THRESHOLD
    assert model_conf.matcher_conf.filter_threshold == tool.RELEASE_FILTER_THRESHOLD


def test_lg_export_builds_the_cross_graph_once(tool, tmp_path):
    """The lg stage trains the cross graph per layer; its export (dynamicglue-lg-disk v3) stores
    the graph built once, at the recipe's threshold, and loads so."""
    from dg_plugin import load_matcher
    from dg_plugin.export import export_matcher

    trained = export_matcher(load_matcher("dynamicglue_lg", weights="disk", input_dim=128),
                             tmp_path / "trained")     # a stand-in for the stage's checkpoint
    assert load_matcher(trained).matcher.cross_graph == "per_layer"
    stage = tool.stage_dir(tmp_path, tool.LG_STAGES[0][0])
    stage.mkdir(parents=True)
    (stage / "done.json").write_text(json.dumps({"best_checkpoint": str(trained)}))
    out = tmp_path / "exported"
    tool.main(["--recipe", "lg", "--log-dir", str(tmp_path), "--out", str(out)])
    conf = json.loads((out / "config.json").read_text())["matcher_conf"]
    assert conf["cross_graph"] == "once"
    assert conf["filter_threshold"] == tool.LG_FILTER_THRESHOLD
    assert load_matcher(out).matcher.cross_graph == "once"
