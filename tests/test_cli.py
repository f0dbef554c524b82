"""The console commands: dg-match draws the matches of two images; the Hydra commands read the
configs of the application folder (a checkout's root here; dg_plugin/_app in a wheel)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import skimage

from dg_plugin import cli, runs
from dg_plugin.viz import GAP

PHOTOS = Path(skimage.__file__).parent / "data"
LEFT, RIGHT = PHOTOS / "motorcycle_left.png", PHOTOS / "motorcycle_right.png"
ROOT = Path(__file__).resolve().parents[1]


def test_dg_match_writes_both_images_side_by_side_with_the_matches(tmp_path, capsys):
    out = tmp_path / "pics" / "pairs.png"
    status = cli.match_main([str(LEFT), str(RIGHT), "--out", str(out), "--matcher", "mnn",
                             "--features", "sift", "--max-keypoints", "300"])
    assert status == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    picture = cv2.imread(str(out))
    left, right = cv2.imread(str(LEFT)), cv2.imread(str(RIGHT))
    assert picture.shape == (max(left.shape[0], right.shape[0]),
                             left.shape[1] + GAP + right.shape[1], 3)
    assert result["num_matches"] > 50 and result["num_keypoints0"] == 300
    # match lines and their ends are drawn red to green (blue channel 0): the grey photographs
    # and the white gap have none of those pixels
    coloured = (picture[..., 0] == 0) & (picture[..., 1:].max(-1) > 0)
    assert coloured.sum() > 10 * result["num_matches"]


def test_dg_match_names_both_sides_of_a_descriptor_mismatch(tmp_path):
    tiny = ROOT / "tests" / "fixtures" / "tiny_dynamicglue"  # takes 32-d descriptors
    with pytest.raises(ValueError, match=r"--features sift gives 128-d descriptors but "
                                         r"--matcher .*tiny_dynamicglue takes 32-d"):
        cli.match_images(LEFT, RIGHT, tmp_path / "x.png", matcher=str(tiny), features="sift",
                         max_keypoints=50)


def test_dg_match_names_a_missing_image(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.png does not exist"):
        cli.match_images(tmp_path / "nothere.png", RIGHT, tmp_path / "x.png", matcher="mnn")


def test_the_configs_come_from_the_checkouts_application_folder():
    assert runs.app_root() == ROOT
    assert runs.conf_dir() == ROOT / "conf"


def test_a_wheels_application_folder_wins_over_the_checkout(tmp_path, monkeypatch):
    # the layout of an installed wheel: dg_plugin/_app/conf/train.yaml beside dg_plugin/runs.py
    package = tmp_path / "site-packages" / "dg_plugin"
    (package / "_app" / "conf").mkdir(parents=True)
    (package / "_app" / "conf" / "train.yaml").write_text("defaults: []\n")
    monkeypatch.setattr(runs, "__file__", str(package / "runs.py"))
    assert runs.app_root() == package / "_app"
    (package / "_app" / "conf" / "train.yaml").unlink()
    with pytest.raises(FileNotFoundError, match="installed without its configs"):
        runs.app_root()


def test_draw_matches_colours_a_line_by_its_score():
    from dg_plugin.viz import draw_matches

    grey = np.full((40, 60), 50, np.uint8)
    picture = draw_matches(grey, grey, np.array([[10.0, 20.0]]), np.array([[30.0, 20.0]]),
                           np.array([[0, 0]]), np.array([1.0]))
    assert tuple(picture[20, 10]) == (0, 255, 0)  # score 1: green end
    picture = draw_matches(grey, grey, np.array([[10.0, 20.0]]), np.array([[30.0, 20.0]]),
                           np.array([[0, 0]]), np.array([0.0]))
    assert tuple(picture[20, 10]) == (0, 0, 255)  # score 0: red end
