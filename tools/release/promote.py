"""Move newly exported weights of a shipped model into the package, after checking them.

::

    make promote NAME=dynamicglue-lg-disk                 # from logs/release/<NAME>/export
    python -m tools.release.promote dynamicglue-lg-disk [--source DIR] [--revision v4] [--dry-run]

The release targets (``make release``, ``release-lg``, ``release-xfeat``) export into
``logs/release/<NAME>/export`` and never touch ``dg_plugin/pretrained/<NAME>``; this step is
the only one that writes there. It refuses, naming what is wrong, a source folder that

- is not an export (``config.json`` + ``model.safetensors``) or whose ``model.safetensors`` is
  not the file its ``config.json`` records (``sha256``; :func:`dg_plugin.weights.
  load_folder_weights`),
- builds another matcher than the shipped weights or takes descriptors of another size (the
  zoo name's features), or holds other tensors (names, shapes) unless
  ``--allow-architecture-change`` (a new revision of another depth, say: the zoo preset reads
  the architecture from ``config.json``, but checkpoints fine-tuned from the old revision no
  longer load into it),
- does not load (:func:`dg_plugin.load_matcher`),
- records no revision (``--revision`` supplies one) or the shipped revision with other weights.

Then the files are copied into ``dg_plugin/pretrained/<NAME>.new``, the shipped folder is moved
to ``logs/release/<NAME>/replaced/<old revision>`` (to go back: promote that folder) and the new
one takes its place; the result is loaded by its zoo name once more. ``--dry-run`` checks and
reports without moving anything. What changed (revision, sha256, settings) is printed; the model
card and CHANGELOG.md describe the new revision.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))  # dg_plugin from a checkout
PRETRAINED = ROOT / "dg_plugin" / "pretrained"
FILES = ("config.json", "model.safetensors")


class PromotionError(ValueError):
    """New weights that may not replace the shipped ones (the message says why)."""


def shipped_names(pretrained: Path = PRETRAINED) -> list[str]:
    """The shipped models: the folders of ``dg_plugin/pretrained`` with a ``config.json``."""
    return sorted(p.name for p in pretrained.iterdir() if (p / "config.json").is_file())


def export_dir(log_dir: Path, name: str) -> Path:
    """Where the release targets export ``name``: ``<log_dir>/release/<name>/export``."""
    return Path(log_dir) / "release" / name / "export"


def _tensor_layout(path: Path) -> dict[str, tuple[int, ...]]:
    """Tensor name -> shape of a safetensors file (its header; no tensor is read)."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as handle:
        return {key: tuple(handle.get_slice(key).get_shape()) for key in handle.keys()}


def check(name: str, source: Path, revision: str | None = None,
          allow_architecture_change: bool = False,
          pretrained: Path = PRETRAINED) -> dict[str, Any]:
    """Check the export ``source`` against the shipped ``pretrained/<name>``; returns the new
    ``config.json`` (with ``revision`` set when given).

    Raises:
        PromotionError: any of the refusals of the module docstring.
    """
    import dg_plugin
    from dg_plugin.weights import WeightsIntegrityError, load_folder_weights

    if name not in shipped_names(pretrained):
        raise PromotionError(f"{name!r} is not a shipped model; shipped: "
                             f"{', '.join(shipped_names(pretrained))}")
    shipped_dir = pretrained / name
    missing = [f for f in FILES if not (source / f).is_file()]
    if missing:
        raise PromotionError(f"{source} is not an exported model: {', '.join(missing)} missing "
                             f"(the release targets export into {source})")
    try:
        config, _ = load_folder_weights(source)
    except (WeightsIntegrityError, ValueError) as error:
        raise PromotionError(str(error)) from None
    if config.get("sha256") is None:
        raise PromotionError(f"{source / 'config.json'} records no sha256 of its weights; "
                             f"re-export with python -m dg_plugin.export")
    shipped = json.loads((shipped_dir / "config.json").read_text())
    for key in ("matcher", "descriptor_dim"):
        if config.get(key) != shipped.get(key):
            raise PromotionError(f"{source}: {key} {config.get(key)!r} differs from the shipped "
                                 f"{name}'s {shipped.get(key)!r}; a new architecture ships under "
                                 f"a new name")
    new_layout = _tensor_layout(source / "model.safetensors")
    old_layout = _tensor_layout(shipped_dir / "model.safetensors")
    if new_layout != old_layout and not allow_architecture_change:
        differ = sorted(set(new_layout) ^ set(old_layout)) or sorted(
            key for key in new_layout if new_layout[key] != old_layout[key])
        raise PromotionError(f"{source}: the tensors differ from the shipped {name}'s "
                             f"({', '.join(differ[:5])}{', ...' if len(differ) > 5 else ''}); "
                             f"--allow-architecture-change promotes it anyway")
    if revision is not None:
        config["revision"] = revision
    if not config.get("revision"):
        raise PromotionError(f"{source / 'config.json'} records no revision; give one with "
                             f"--revision (the shipped {name} is {shipped.get('revision')})")
    if config["revision"] == shipped.get("revision") and config["sha256"] != shipped.get("sha256"):
        raise PromotionError(f"{source}: revision {config['revision']} is the shipped one but "
                             f"the weights differ; give the new weights a new --revision")
    try:
        dg_plugin.load_matcher(source)
    except Exception as error:  # any failure to build or load is a refusal, with its cause
        raise PromotionError(f"{source} does not load: {type(error).__name__}: {error}") from None
    return config


def _changes(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    lines = [f"revision {old.get('revision')} -> {new.get('revision')}",
             f"sha256 {old.get('sha256')} -> {new.get('sha256')}"]
    old_conf, new_conf = old.get("matcher_conf") or {}, new.get("matcher_conf") or {}
    for key in sorted(set(old_conf) | set(new_conf)):
        if old_conf.get(key) != new_conf.get(key):
            lines.append(f"matcher_conf.{key} {old_conf.get(key)!r} -> {new_conf.get(key)!r}")
    return lines


def promote(name: str, source: Path, log_dir: Path, revision: str | None = None,
            dry_run: bool = False, allow_architecture_change: bool = False,
            pretrained: Path = PRETRAINED) -> list[str]:
    """:func:`check`, then replace ``pretrained/<name>`` by ``source`` (module docstring);
    returns the lines of what changed."""
    from dg_plugin.io import write_atomic
    from dg_plugin.weights import load_folder_weights

    config = check(name, source, revision, allow_architecture_change, pretrained)
    target = pretrained / name
    old = json.loads((target / "config.json").read_text())
    changes = _changes(old, config)
    if dry_run:
        return changes
    staging = pretrained / f"{name}.new"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        staging.mkdir()
        shutil.copyfile(source / "model.safetensors", staging / "model.safetensors")
        write_atomic(staging / "config.json", json.dumps(config, indent=2) + "\n")
        load_folder_weights(staging)  # the copy is the checked file
        replaced = Path(log_dir) / "release" / name / "replaced" / str(old.get("revision"))
        if replaced.exists():
            shutil.rmtree(replaced)
        replaced.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(target), str(replaced))
        staging.rename(target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # never packaged by accident
    load_folder_weights(target)
    return changes + [f"previous weights kept in {replaced}"]


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.release.promote",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("name", help=f"the shipped model ({', '.join(shipped_names())})")
    parser.add_argument("--source", type=Path, default=None,
                        help="the exported folder (default: logs/release/<name>/export)")
    parser.add_argument("--log-dir", type=Path, default=ROOT / "logs",
                        help="paths.log_dir of the release run (default logs)")
    parser.add_argument("--revision", default=None,
                        help="the revision to record (default: the export's own)")
    parser.add_argument("--dry-run", action="store_true",
                        help="check and report, move nothing")
    parser.add_argument("--allow-architecture-change", action="store_true",
                        help="promote weights whose tensors differ from the shipped ones")
    args = parser.parse_args(argv)
    source = args.source or export_dir(args.log_dir, args.name)
    try:
        changes = promote(args.name, source, args.log_dir, args.revision, args.dry_run,
                          args.allow_architecture_change)
    except PromotionError as error:
        print(f"promote: error: {' '.join(str(error).split())}", file=sys.stderr)
        return 2
    verb = "would promote" if args.dry_run else "promoted"
    print(f"[promote] {verb} {source} -> {PRETRAINED / args.name}")
    for line in changes:
        print(f"[promote]   {line}")
    if not args.dry_run:
        print(f"[promote] describe revision {changes[0].split()[-1]} in "
              f"docs/models/{args.name}.md and CHANGELOG.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
