"""A robot's task, as data: what to do in words, which object goes where, how success is
judged from object poses, and the ranges each episode's scene layout is drawn from.

``robot.toml``::

    [task]
    text = "put the can on the plate"
    object = "can"          # the free object to move
    target = "plate"        # the free object it goes onto
    arm = "right"           # the arm the demo uses
    lift_m = 0.05           # "lifted": this far above where it rested at the start
    place_radius_m = 0.06   # "placed": centre within this distance of the target's (xy) ...
    place_height_m = 0.08   # ... at most this far above the target's centre, and at rest
    table = { top_z_m = 0.80, x_m = [0.20, 0.60], y_m = [-0.40, 0.40] }
    # the grasp point (where a held object's grasp point sits) in each end-effector frame,
    # and where the hand comes from: the pre-grasp's offset from the grasp, same frame
    grasp_point_ee_m = { right = [0.10, 0.045, -0.01] }
    approach_ee_m = { right = [0.0, -0.07, 0.0] }
    [task.layout.can]       # per object: ranges (robot/world frame) its pose is drawn from
    x_m = [0.24, 0.32]
    y_m = [-0.24, -0.16]
    z_m = 0.85              # resting height of the object's centre
    yaw_rad = [-0.5, 0.5]
    grasp_height_m = 0.05   # the object's grasp point above the table top (default: its
                            # centre, z_m - table top); for a place target: where the held
                            # object's grasp point is when it stands on it
    side = "right"          # the arm that handles it (default: the task's arm)

:func:`sample_layout` draws a layout from a seed: uniform in each range, redrawn while two
objects are closer than ``min_separation_m`` (bounded; a layout that cannot be drawn is an
error, not a loop).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64

_MAX_DRAWS = 200


@dataclass(frozen=True)
class Table:
    """The table top objects stand on: its height and x / y extent, m (world)."""

    top_z_m: float
    x_m: tuple[float, float]
    y_m: tuple[float, float]

    def __post_init__(self) -> None:
        if not (self.x_m[0] < self.x_m[1] and self.y_m[0] < self.y_m[1]):
            raise RobotError(f"table extent x {self.x_m}, y {self.y_m}: need low < high")


@dataclass(frozen=True)
class ObjectRange:
    """Where one object may be placed: x, y and yaw intervals and its resting centre height
    (m, rad, world); which arm handles it and where, above the table top, it is grasped (or,
    for a place target, where the held object's centre is when it stands on it)."""

    name: str
    x_m: tuple[float, float]
    y_m: tuple[float, float]
    z_m: float
    yaw_rad: tuple[float, float]
    side: str
    grasp_height_m: float

    def corners(self) -> list[tuple[float, float]]:
        """The four (x, y) corners of the range (what the reachability check tests)."""
        return [(x, y) for x in self.x_m for y in self.y_m]


@dataclass(frozen=True)
class TaskDef:
    """A task: its words, the object, the target, the success rule and the layout ranges."""

    text: str
    object: str
    target: str
    arm: str
    lift_m: float
    place_radius_m: float
    place_height_m: float
    rest_speed_m_s: float
    rest_s: float
    min_separation_m: float
    table: Table
    grasp_point_ee_m: dict[str, tuple[float, float, float]]
    approach_ee_m: dict[str, tuple[float, float, float]]
    layout: tuple[ObjectRange, ...]

    def range(self, name: str) -> ObjectRange:
        """The layout range of object ``name``."""
        for r in self.layout:
            if r.name == name:
                return r
        raise RobotError(f"task layout has no object {name!r}")


Layout = dict[str, tuple[F64, F64]]  # name -> (position m (3,), quat_xyzw (4,))


def sample_layout(task: TaskDef, seed: int) -> Layout:
    """The layout of episode ``seed``: each object's pose drawn from its range (deterministic)."""
    rng = np.random.default_rng(seed)
    for _ in range(_MAX_DRAWS):
        out: Layout = {}
        for r in task.layout:
            x = rng.uniform(*r.x_m)
            y = rng.uniform(*r.y_m)
            yaw = rng.uniform(*r.yaw_rad)
            quat = np.array([0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)])
            out[r.name] = (np.array([x, y, r.z_m]), quat)
        xy = [p[:2] for p, _ in out.values()]
        if all(
            float(np.linalg.norm(a - b)) >= task.min_separation_m
            for i, a in enumerate(xy)
            for b in xy[i + 1 :]
        ):
            return out
    raise RobotError(
        f"task layout: no layout with objects {task.min_separation_m} m apart in "
        f"{_MAX_DRAWS} draws; widen the ranges or lower min_separation_m"
    )


def layout_json(layout: Layout) -> dict[str, Any]:
    """A layout as plain lists (metadata, status, ``/task``)."""
    return {
        name: {
            "position": [round(float(v), 6) for v in p],
            "orientation": [round(float(v), 6) for v in q],
        }
        for name, (p, q) in layout.items()
    }


def _interval(where: str, value: Any) -> tuple[float, float]:
    if isinstance(value, (int, float)):
        return float(value), float(value)
    if (
        not isinstance(value, list)
        or len(value) != 2
        or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)
        or value[0] > value[1]
    ):
        raise RobotError(f"{where}: must be [low, high] with low <= high (or one number)")
    return float(value[0]), float(value[1])


def _pos(where: str, value: Any, default: float) -> float:
    v = value if value is not None else default
    if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise RobotError(f"{where}: must be a positive number, got {v!r}")
    return float(v)


_TASK_KEYS = {
    "text", "object", "target", "arm", "lift_m", "place_radius_m", "place_height_m",
    "rest_speed_m_s", "rest_s", "min_separation_m", "layout", "table", "grasp_point_ee_m",
    "approach_ee_m",
}  # fmt: skip
_RANGE_KEYS = {"x_m", "y_m", "z_m", "yaw_rad", "side", "grasp_height_m"}


def _vec3(where: str, value: Any) -> tuple[float, float, float]:
    if (
        not isinstance(value, list)
        or len(value) != 3
        or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)
    ):
        raise RobotError(f"{where}: must be [x, y, z] (m)")
    return float(value[0]), float(value[1]), float(value[2])


def parse_task(where: str, raw: Mapping[str, Any], arms: set[str]) -> TaskDef:
    """The ``[task]`` table of a robot.toml (RobotError naming the bad key)."""
    extra = sorted(set(raw) - _TASK_KEYS)
    if extra:
        raise RobotError(f"{where}: unknown keys {extra}; valid: {sorted(_TASK_KEYS)}")
    for key in ("text", "object", "target", "arm"):
        if not isinstance(raw.get(key), str) or not raw[key]:
            raise RobotError(f"{where}: {key} must be a non-empty string")
    if raw["arm"] not in arms:
        raise RobotError(f"{where}: arm {raw['arm']!r} is not one of the robot's {sorted(arms)}")
    t = raw.get("table")
    if not isinstance(t, dict) or set(t) != {"top_z_m", "x_m", "y_m"}:
        raise RobotError(
            f"{where}: table must be {{ top_z_m = .., x_m = [lo, hi], y_m = [lo, hi] }}"
        )
    table = Table(
        _pos(f"{where}.table.top_z_m", t["top_z_m"], 0.0),
        _interval(f"{where}.table.x_m", t["x_m"]),
        _interval(f"{where}.table.y_m", t["y_m"]),
    )
    gp = raw.get("grasp_point_ee_m", {})
    if not isinstance(gp, dict) or not set(gp) <= arms:
        raise RobotError(f"{where}: grasp_point_ee_m must map arms {sorted(arms)} to [x, y, z]")
    grasp_points = {str(k): _vec3(f"{where}.grasp_point_ee_m.{k}", v) for k, v in gp.items()}
    ap = raw.get("approach_ee_m", {})
    if not isinstance(ap, dict) or not set(ap) <= set(grasp_points):
        raise RobotError(f"{where}: approach_ee_m must map arms with a grasp point to [x, y, z]")
    approaches = {str(k): _vec3(f"{where}.approach_ee_m.{k}", v) for k, v in ap.items()}
    layout_raw = raw.get("layout", {})
    if not isinstance(layout_raw, dict):
        raise RobotError(f"{where}: layout must be a table of object tables")
    layout = []
    for name, r in layout_raw.items():
        w = f"{where}.layout.{name}"
        if not isinstance(r, dict):
            raise RobotError(f"{w}: must be a table")
        bad = sorted(set(r) - _RANGE_KEYS)
        if bad:
            raise RobotError(f"{w}: unknown keys {bad}; valid: {sorted(_RANGE_KEYS)}")
        if "z_m" not in r or "x_m" not in r or "y_m" not in r:
            raise RobotError(
                f"{w}: needs x_m, y_m and z_m (yaw_rad, side, grasp_height_m optional)"
            )
        side = str(r.get("side", raw["arm"]))
        if side not in grasp_points:
            raise RobotError(f"{w}: side {side!r} has no grasp_point_ee_m")
        z = _pos(f"{w}.z_m", r.get("z_m"), 0.0)
        layout.append(
            ObjectRange(
                name=str(name),
                x_m=_interval(f"{w}.x_m", r.get("x_m")),
                y_m=_interval(f"{w}.y_m", r.get("y_m")),
                z_m=z,
                yaw_rad=_interval(f"{w}.yaw_rad", r.get("yaw_rad", 0.0)),
                side=side,
                grasp_height_m=_pos(
                    f"{w}.grasp_height_m", r.get("grasp_height_m"), z - table.top_z_m
                ),
            )
        )
    names = {r.name for r in layout}
    for key in ("object", "target"):
        if raw[key] not in names:
            raise RobotError(
                f"{where}: {key} {raw[key]!r} has no layout range; add [task.layout.{raw[key]}]"
            )
    return TaskDef(
        text=raw["text"],
        object=raw["object"],
        target=raw["target"],
        arm=raw["arm"],
        lift_m=_pos(f"{where}.lift_m", raw.get("lift_m"), 0.05),
        place_radius_m=_pos(f"{where}.place_radius_m", raw.get("place_radius_m"), 0.06),
        place_height_m=_pos(f"{where}.place_height_m", raw.get("place_height_m"), 0.08),
        rest_speed_m_s=_pos(f"{where}.rest_speed_m_s", raw.get("rest_speed_m_s"), 0.03),
        rest_s=_pos(f"{where}.rest_s", raw.get("rest_s"), 0.5),
        min_separation_m=_pos(f"{where}.min_separation_m", raw.get("min_separation_m"), 0.12),
        table=table,
        grasp_point_ee_m=grasp_points,
        approach_ee_m=approaches,
        layout=tuple(layout),
    )
