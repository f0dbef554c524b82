"""Street scenes graded by dynamic-object density, for visual odometry (``vo.py``).

    from dg_plugin.sim.presets import vo_scene
    config, cars = vo_scene("high", seed=0, num_frames=80)
    seq = render_sequence(config, cars)

Three grades share the street generator and differ in what moves:

- ``low``: one moving car and two walkers among parked cars and standing pedestrians;
- ``medium``: eight moving cars (both ways, some crossing or braking) and eight walkers;
- ``high``: sixteen moving cars and twelve walkers, plus three scripted cars close to the
  camera: an oncoming car in the next lane, a car overtaking on the other side, and a car
  driving ahead in the ego's lane at the ego's speed (its pixels stay put, so matches on it
  look static to any test that only looks at image motion).

The default :class:`~dg_plugin.sim.StreetConfig` is not touched: these are other field values
plus :class:`~dg_plugin.sim.scene.ScriptedCar` s passed to :func:`render_sequence`.
"""

from __future__ import annotations

from typing import Any

from dg_plugin.sim.scene import ScriptedCar, StreetConfig

VO_GRADES = ("low", "medium", "high")

# StreetConfig fields per grade; the ego speed range is narrowed so grades differ in traffic,
# not in how fast the camera moves.
_GRADE_FIELDS: dict[str, dict[str, Any]] = {
    "low": {"num_moving_cars": 1, "num_pedestrians": 2, "num_parked_cars": 12,
            "num_standing_pedestrians": 4, "stopping_fraction": 0.0, "crossing_fraction": 0.0},
    "medium": {"num_moving_cars": 8, "num_pedestrians": 8, "num_parked_cars": 10,
               "num_standing_pedestrians": 3},
    "high": {"num_moving_cars": 16, "num_pedestrians": 12, "num_parked_cars": 8,
             "num_standing_pedestrians": 2, "crossing_fraction": 0.3},
}
_HIGH_SCRIPTED = (ScriptedCar("oncoming", pass_fraction=0.35, speed=10.0),
                  ScriptedCar("overtaking", pass_fraction=0.55, relative_speed=4.0),
                  ScriptedCar("lead", gap=12.0))
# Scene seeds of a grade are seed + offset, disjoint from the datamodule's training, val and
# test seeds (offsets 0, 100000, 200000 plus fewer than 100000 sequences each).
GRADE_SEED_OFFSET = {"low": 300_000, "medium": 310_000, "high": 320_000}
MAX_COPIES = 10_000
"""Copies of a grade (scenes drawn from other seeds) stay below the next grade's offset."""


def vo_scene(grade: str, seed: int = 0, num_frames: int = 80, fps: float = 10.0,
             image_size: tuple[int, int] = (640, 320), copy: int = 0,
             **fields: Any) -> tuple[StreetConfig, tuple[ScriptedCar, ...]]:
    """The config and scripted cars of a graded VO sequence.

    Args:
        grade: ``"low"``, ``"medium"`` or ``"high"``.
        seed: base seed; the scene seed is ``seed + GRADE_SEED_OFFSET[grade] + copy``.
        num_frames, fps, image_size: as in :class:`~dg_plugin.sim.StreetConfig`.
        copy: which scene of the grade, in ``[0, MAX_COPIES)``: the same traffic settings
            (and scripted cars) in another random street.
        **fields: other StreetConfig fields, overriding the grade's.

    Returns:
        ``(config, scripted_cars)`` for :func:`dg_plugin.sim.render_sequence`.
    """
    if grade not in _GRADE_FIELDS:
        raise ValueError(f"unknown VO grade {grade!r}; valid: {', '.join(VO_GRADES)}")
    if not 0 <= int(copy) < MAX_COPIES:
        raise ValueError(f"copy must be in [0, {MAX_COPIES}), got {copy}")
    values: dict[str, Any] = {"ego_speed": (8.0, 12.0), **_GRADE_FIELDS[grade], **fields}
    config = StreetConfig(seed=int(seed) + GRADE_SEED_OFFSET[grade] + int(copy),
                          num_frames=int(num_frames),
                          fps=float(fps), image_size=tuple(int(v) for v in image_size), **values)
    return config, (_HIGH_SCRIPTED if grade == "high" else ())


__all__ = ["VO_GRADES", "GRADE_SEED_OFFSET", "MAX_COPIES", "vo_scene"]
