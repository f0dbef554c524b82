"""bench/profile_lg.py: exclusive stage times on a fake clock, the reference ratios from
hand-made rows, and instrumented matchers that return the matches of uninstrumented ones."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import profile_lg  # noqa: E402


def test_a_stage_inside_another_counts_for_itself_only(monkeypatch):
    clock = iter([0.0, 2.0, 5.0, 6.0, 7.0, 10.0])
    monkeypatch.setattr(profile_lg.time, "perf_counter", lambda: next(clock))
    timer = profile_lg.StageTimer()
    with timer.stage("self"):          # 0 .. 10
        with timer.stage("cross"):     # 2 .. 5
            pass
        with timer.stage("cross"):     # 6 .. 7
            pass
    assert timer.totals == {"cross": 4.0, "self": 6.0}


def stages(total, graphs=0.0, F=0.0, cross=0.0):
    row = {stage: 0.0 for stage in profile_lg.STAGES}
    row.update(total=total, graphs=graphs, F=F, cross=cross)
    return row


def test_reference_ratios_divide_the_first_row_of_each_pair_and_size():
    rows = [{"matcher": "lightglue", "pair": "easy", "size": 1024, **stages(120.0, cross=40.0)},
            {"matcher": "ours", "pair": "easy", "size": 1024,
             **stages(100.0, graphs=5.0, F=3.0, cross=12.0)},
            {"matcher": "lightglue", "pair": "easy", "size": 2048, **stages(400.0, cross=100.0)},
            {"matcher": "ours", "pair": "easy", "size": 2048, **stages(200.0, cross=40.0)}]
    profile_lg.add_reference_ratios(rows)
    assert [row["x_ref"] for row in rows] == [1.0, 1.2, 1.0, 2.0]
    # the total less graphs, F and cross: 80, 80, 300, 160
    assert [row["x_ref_cross_free"] for row in rows] == [1.5, 1.5, 400 / 300, 2.5]


def test_unknown_features_are_refused_with_the_choices():
    with pytest.raises(ValueError, match=r"features must be one of \['disk', 'xfeat'\], got 'sift'"):
        profile_lg.input_pairs("sift")


def test_instrumented_matchers_return_the_same_matches_and_time_every_stage():
    from dg_plugin import extract, load_matcher
    import skimage.data

    image = skimage.data.astronaut()
    pair = {f"image{side}": {**extract(picture, "xfeat", max_keypoints=256), "timestamp": 0.0}
            for side, picture in (("0", image), ("1", image[20:, 10:]))}
    timer = profile_lg.StageTimer()
    for spec in ("lighterglue-xfeat", "dynamicglue-xfeat"):
        with torch.inference_mode():
            plain = load_matcher(spec)(pair)  # before any wrapper exists: no time recorded
        run, undo = profile_lg.build(spec, timer)
        timer.reset()
        with torch.inference_mode():
            timed = run(pair)
        for function in undo:
            function()
        assert torch.equal(timed["matches0"], plain["matches0"])
        assert int((timed["matches0"] > -1).sum()) > 50
        assert timer.totals["self"] > 0 and timer.totals["FFN"] > 0 and timer.totals["head"] > 0
        # only DynamicGlue builds a cross graph and its epipolar features
        assert (timer.totals.get("graphs", 0.0) > 0) == (spec == "dynamicglue-xfeat")
        assert (timer.totals.get("F", 0.0) > 0) == (spec == "dynamicglue-xfeat")
