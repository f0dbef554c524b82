"""tools/analysis/self_graphs.py: the table of fine-tuned candidates and its argument checks."""

from __future__ import annotations

import pytest


def test_quality_table_shares_of_the_dense_lightglue_and_the_street_moving_columns(load_tool):
    tool = load_tool("self_graphs")
    rows = {"LightGlue, dense (authors')": {
                "photos@512": {"correct": 200, "P": 0.9},
                "street": {"auc@20": 0.9, "P": 0.99, "m_mov": 0.02, "k_mov": 0.4}},
            "dense self": {
                "photos@512": {"correct": 150, "P": 0.95},
                "street": {"auc@20": 0.91, "P": 0.995, "m_mov": 0.005, "k_mov": 0.1}}}
    text = tool.quality_table(rows)
    assert "| dense self | 150 (P 95.0, 75%) | - | 91.00 | 99.50 / 0.50 / 10.00 |" in text
    # a row measured before the street column had its moving-object numbers
    old = {"x": {"street": {"auc@20": 0.5, "P": 0.9}}}
    assert "| x | - | - | 50.00 | - |" in tool.quality_table(old)


@pytest.mark.parametrize("argument", ["dense self", "unknown=x.ckpt", "dense self={missing}"])
def test_checkpoint_must_name_a_chosen_candidate_and_an_existing_file(load_tool, tmp_path,
                                                                      capsys, argument):
    tool = load_tool("self_graphs")
    argument = argument.format(missing=tmp_path / "missing.ckpt")
    with pytest.raises(SystemExit) as stop:
        tool.main(["--only", "dense self", "--checkpoint", argument, "--out", str(tmp_path)])
    assert stop.value.code == 2
    assert "--checkpoint" in capsys.readouterr().err
