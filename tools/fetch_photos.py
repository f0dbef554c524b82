"""Real photographs from Debian's wallpaper packages, for homography training (never evaluation).

::

    python tools/fetch_photos.py                 # -> .cache/photos/wallpapers/<name>.jpg|png
    python tools/fetch_photos.py --out DIR --deb-dir DIR_WITH_DEBS   # offline, from .deb files

A setup step, like ``pip install``: ``apt-get download`` fetches the two packages below from
the configured Debian mirror (no root needed), ``dpkg-deb -x`` unpacks them into a temporary
folder, and the chosen photographs are copied to ``--out`` (each through a temporary name and
``os.replace``, so an interrupted run leaves no half file; a rerun skips what is there). Nothing
in the project calls this at run time; the release recipe's stage ``1b_wallpapers``
(``conf/experiment/release_disk_wallpapers.yaml``) reads ``--out`` through
``data.train_roots`` and fails with this command in its message when the folder is missing.

The photographs (chosen by eye from the packages: real photographs with texture; renders,
vector art and near-uniform bokeh left out):

- ``mate-backgrounds`` (Debian bookworm 1.26.0-1, ``/usr/share/backgrounds/mate/nature``;
  GPL-2+ / CC BY-SA per ``debian/copyright``): Blinds, Dune, Garden, GreenMeadow, LadyBird,
  RainDrops, Wood, YellowFlower;
- ``plasma-workspace-wallpapers`` (4:5.27.5-2, ``/usr/share/wallpapers/<Name>/contents/images``,
  the largest file; LGPL-3 / CC BY-SA per ``debian/copyright``): BytheWater, ColdRipple,
  ColorfulCups, EveningGlow, FallenLeaf, Grey, OneStandsOut, Path.

They are used to train only; the project does not redistribute them.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Sequence

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / ".cache" / "photos" / "wallpapers"

MATE = ("Blinds", "Dune", "Garden", "GreenMeadow", "LadyBird", "RainDrops", "Wood",
        "YellowFlower")
PLASMA = ("BytheWater", "ColdRipple", "ColorfulCups", "EveningGlow", "FallenLeaf", "Grey",
          "OneStandsOut", "Path")
PACKAGES = ("mate-backgrounds", "plasma-workspace-wallpapers")
SUFFIXES = (".jpg", ".jpeg", ".png")


def sources(unpacked: Path) -> dict[str, Path]:
    """``{output file name: file inside the unpacked packages}``; a missing photograph raises."""
    found: dict[str, Path] = {}
    mate = unpacked / "usr" / "share" / "backgrounds" / "mate" / "nature"
    for name in MATE:
        matches = [mate / f"{name}{s}" for s in SUFFIXES if (mate / f"{name}{s}").is_file()]
        if not matches:
            raise FileNotFoundError(f"mate-backgrounds has no {mate}/{name}.jpg|png")
        found[matches[0].name] = matches[0]
    for name in PLASMA:
        folder = unpacked / "usr" / "share" / "wallpapers" / name / "contents" / "images"
        files = [p for p in folder.glob("*") if p.suffix.lower() in SUFFIXES] \
            if folder.is_dir() else []
        if not files:
            raise FileNotFoundError(f"plasma-workspace-wallpapers has no images in {folder}")
        largest = max(files, key=lambda p: p.stat().st_size)
        found[f"{name}{largest.suffix.lower()}"] = largest
    return found


def fetch(out: Path, deb_dir: Path | None = None) -> list[Path]:
    """Download (unless ``deb_dir`` holds the .deb files), unpack and copy; returns the files."""
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if deb_dir is None:
            subprocess.run(["apt-get", "download", *PACKAGES], cwd=work, check=True)
            deb_dir = work
        unpacked = work / "unpacked"
        for package in PACKAGES:
            debs = sorted(Path(deb_dir).glob(f"{package}_*.deb"))
            if not debs:
                raise FileNotFoundError(f"no {package}_*.deb in {deb_dir}")
            subprocess.run(["dpkg-deb", "-x", str(debs[-1]), str(unpacked)], check=True)
        written = []
        for name, source in sorted(sources(unpacked).items()):
            target = out / name
            if not target.is_file():
                temporary = out / f".{name}.tmp"
                shutil.copyfile(source, temporary)
                os.replace(temporary, target)
            written.append(target)
    return written


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--deb-dir", type=Path, default=None,
                        help="folder with the two .deb files (skips apt-get download)")
    args = parser.parse_args(argv)
    present = [p for p in args.out.glob("*") if not p.name.startswith(".")]  # not a .tmp
    if len(present) >= len(MATE) + len(PLASMA):
        print(f"{args.out}: already holds the photographs")
        return
    files = fetch(args.out, args.deb_dir)
    print(f"{len(files)} photographs in {args.out}")


if __name__ == "__main__":
    sys.exit(main())
