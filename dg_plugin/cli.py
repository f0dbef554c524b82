"""The console commands of an installed dg_plugin (``[options.entry_points]`` in setup.cfg).

- ``dg-train``, ``dg-eval``, ``dg-vo``: ``train.py``, ``eval.py``, ``vo.py`` of a checkout, on
  the installed configs (``dg-train model=dynamicglue data=points``; every Hydra override and
  ``-m`` multirun works as with the scripts);
- ``dg-match A B --out pairs.png``: features and matches of two images, drawn side by side;
- ``dg-waymo-convert``: :mod:`dg_plugin.io.waymo_convert`.

Each Hydra command first puts the configs' folder on ``sys.path`` (:func:`dg_plugin.runs.use_app`)
so that their ``datamodules`` and ``callbacks`` targets import, then hands the command line to
``hydra.main`` with ``config_path`` set to the installed ``conf/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Callable, Sequence

from omegaconf import DictConfig


def _hydra_command(config_name: str, run: Callable[[DictConfig], Any]) -> Any:
    """Run ``run`` under ``hydra.main`` with ``conf/<config_name>.yaml`` of the installed app."""
    import hydra

    from dg_plugin.runs import conf_dir, use_app

    use_app()
    return hydra.main(version_base="1.3", config_path=str(conf_dir()),
                      config_name=config_name)(run)()


def _train(cfg: DictConfig) -> float | None:
    from dg_plugin.runs import train

    return train(cfg).get(cfg.get("optimized_metric"))


def _evaluate(cfg: DictConfig) -> float | None:
    from dg_plugin.runs import evaluate

    return evaluate(cfg).get(cfg.get("optimized_metric", "test/auc@10"))


def _vo(cfg: DictConfig) -> float | None:
    from dg_plugin.vo.run import vo

    return vo(cfg)["summary"]["ate_4dof_rmse_mean"]


def train_main() -> None:
    """``dg-train [overrides]``: fit and test (conf/train.yaml)."""
    _hydra_command("train", _train)


def eval_main() -> None:
    """``dg-eval [overrides]``: test a matcher with its weights (conf/eval.yaml)."""
    _hydra_command("eval", _evaluate)


def vo_main() -> None:
    """``dg-vo [overrides]``: stereo visual odometry (conf/vo.yaml, docs/vo.md)."""
    _hydra_command("vo", _vo)


def match_images(path0: str | Path, path1: str | Path, out: str | Path,
                 matcher: str = "dynamicglue-disk", features: str = "disk",
                 max_keypoints: int = 512, resize: int | None = 640,
                 device: str = "cpu") -> dict[str, Any]:
    """Extract features of two images, match them and write the side-by-side picture ``out``.

    Args:
        path0, path1: image files (anything OpenCV reads).
        out: the PNG (or any OpenCV format) to write.
        matcher: a zoo name, a checkpoint or an exported folder (:func:`dg_plugin.load_matcher`).
        features: the extractor (:func:`dg_plugin.extract`); its descriptors must fit ``matcher``.
        max_keypoints, resize: as in :func:`dg_plugin.extract`.

    Returns:
        ``{"num_keypoints0", "num_keypoints1", "num_matches", "out"}``.

    Raises:
        FileNotFoundError: an image that does not exist.
        ValueError: descriptors of another size than the matcher takes (names both).
    """
    import cv2

    from dg_plugin.api import load_matcher
    from dg_plugin.features import extract
    from dg_plugin.viz import draw_matches

    paths = [Path(path0), Path(path1)]
    for path in paths:
        if not path.is_file():
            raise FileNotFoundError(f"image {path} does not exist")
    model = load_matcher(matcher, device=device)
    feats = [extract(str(path), features=features, max_keypoints=max_keypoints, resize=resize,
                     device=device) for path in paths]
    expected = model.descriptor_dim
    got = int(feats[0]["descriptors"].shape[-1])
    if expected is not None and got != expected:
        raise ValueError(f"--features {features} gives {got}-d descriptors but --matcher "
                         f"{matcher} takes {expected}-d")
    pred = model({"image0": {**feats[0], "timestamp": 0.0},
                  "image1": {**feats[1], "timestamp": 0.0}})
    matches = pred["matches"].cpu().numpy()
    scores = pred["scores"].cpu().numpy()
    images = [cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) for path in paths]
    for path, image in zip(paths, images):
        if image is None:
            raise ValueError(f"OpenCV could not read an image from {path}")
    picture = draw_matches(images[0], images[1], feats[0]["keypoints"].numpy(),
                           feats[1]["keypoints"].numpy(), matches, scores)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), picture):
        raise ValueError(f"OpenCV could not write {out} (is its extension an image format?)")
    return {"num_keypoints0": int(len(feats[0]["keypoints"])),
            "num_keypoints1": int(len(feats[1]["keypoints"])),
            "num_matches": int(len(matches)), "out": str(out)}


def match_main(argv: Sequence[str] | None = None) -> int:
    """``dg-match A B --out pairs.png``: match two images, draw the matches, print a JSON line
    with the counts; returns the exit status."""
    parser = argparse.ArgumentParser(
        prog="dg-match", description="Match two images and write a side-by-side picture of "
        "the matches (line colour: matching score, red 0 to green 1).")
    parser.add_argument("image0")
    parser.add_argument("image1")
    parser.add_argument("--out", default="pairs.png", help="picture to write (default pairs.png)")
    parser.add_argument("--matcher", default="dynamicglue-disk",
                        help="zoo name, checkpoint or exported folder (default dynamicglue-disk)")
    parser.add_argument("--features", default="disk",
                        help="sift | disk | aliked | xfeat | superpoint (default disk)")
    parser.add_argument("--max-keypoints", type=int, default=512)
    parser.add_argument("--resize", type=int, default=640,
                        help="longer image side for detection in pixels; 0: as is")
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args(argv)
    result = match_images(args.image0, args.image1, args.out, matcher=args.matcher,
                          features=args.features, max_keypoints=args.max_keypoints,
                          resize=args.resize or None, device=args.device)
    print(json.dumps(result))
    return 0
