"""bench/end_to_end.py: the tables from hand-made timings, the identical-match count, and the
kornia LighterGlue it compares against (the same weights as the zoo's)."""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import end_to_end  # noqa: E402


def row(pair, size, features, matcher, extract_ms, match_ms):
    total = extract_ms + match_ms
    return {"pair": pair, "size": size, "features": features, "matcher": matcher,
            "weights": matcher, "keypoints0": size, "extract_ms": extract_ms,
            "match_ms": match_ms, "total_ms": total, "fps": 1e3 / total,
            "extract_share": extract_ms / total, "matches": 10}


def test_speedups_are_the_peers_total_over_the_targets():
    rows = [row("easy", 1024, "xfeat", "dynamicglue-xfeat", 100.0, 50.0),
            row("easy", 1024, "xfeat", "lighterglue-xfeat", 100.0, 200.0),
            row("easy", 1024, "disk", "lightglue-disk", 2900.0, 100.0)]
    text = end_to_end.markdown(rows, [])
    assert "| easy | 1024 | xfeat + lighterglue-xfeat | 2.00x |" in text   # 300 / 150
    assert "| easy | 1024 | disk + lightglue-disk | 20.00x |" in text      # 3000 / 150
    assert "| easy | 1024 | xfeat + dynamicglue-xfeat | 100 | 50 | 150 | 6.67 | 67% | 10 |" in text


def test_same_matches_count_agreement_among_the_matched():
    ours = torch.tensor([2, -1, 0, 5, -1])
    theirs = torch.tensor([2, 3, 0, 4, -1])
    # keypoint 0 and 2 agree; 1 matched by one only; 3 differs; 4 unmatched by both
    assert end_to_end.same_matches(ours, theirs) == (2, 4)


def test_kornia_lighterglue_gets_the_zoo_weights_and_matches():
    from dg_plugin import extract, load_matcher
    import skimage.data

    image = skimage.data.astronaut()
    pair = {f"image{side}": {**extract(picture, "xfeat", max_keypoints=256), "timestamp": 0.0}
            for side, picture in (("0", image), ("1", image[20:, 10:]))}
    kornia = end_to_end.kornia_runner("xfeat", "authors")
    zoo = load_matcher("lighterglue-xfeat")
    ours, theirs = zoo(pair)["matches0"], kornia(pair)["matches0"]
    same, either = end_to_end.same_matches(ours, theirs)
    assert either > 50 and same == either  # two implementations, one answer


def test_a_pipeline_matcher_takes_inference_arguments():
    """``name@key=value+key=value`` builds the zoo model with those arguments; the plain name
    keeps the shipped settings; the label is the spec as given."""
    spec = "dynamicglue-xfeat@filter_threshold=0.5+depth_confidence=-1"
    matcher, label = end_to_end.build_matcher(spec, None)
    plain, _ = end_to_end.build_matcher("dynamicglue-xfeat", None)
    assert label == spec
    assert (matcher.matcher.filter_threshold, matcher.matcher.depth_confidence) == (0.5, -1.0)
    assert (plain.matcher.filter_threshold, plain.matcher.depth_confidence) == (0.3, 0.95)
