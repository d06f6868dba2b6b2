"""Working volume of an arm around its home posture, measured the way a teleoperator moves.

A wrist pose counts as *reachable* when the project's own :class:`~mirrorlimb.control.ik.ArmIK`
(default :class:`~mirrorlimb.config.IkConfig`: warm start, restart seeds, posture pull towards
the arm's rest posture) gets there **incrementally from home**: the target walks from the home
wrist pose to the goal on a straight line (orientation slerped) in steps of ``walk_step_m`` (5
mm, one tick of a brisk 0.5 m/s hand motion at 100 Hz), each step warm started from the previous
solution, as the daemon does while the operator moves. Every waypoint must

* converge to ``pos_tol_m`` / ``rot_tol_rad`` (1 mm / 1 deg) within ``ticks_per_waypoint`` solves,
* stay inside the joint limits,
* not hop to another arm posture: no joint moves more than ``max_jump_rad`` between waypoints
  (the gate's layer-4 IK jump bound, 30 deg: a restart that lands on another branch would be
  held by the gate, so it does not count as reaching),
* touch neither the robot itself (robot-robot geom contacts in the MuJoCo model at the solved
  configuration, both arms and the torso, the other arm at its home) nor, when a
  :class:`Table` is given, the table top.

The reach along a direction is therefore what an operator can sweep out from home without
hopping postures, not the (larger) set of poses some IK seed could find.

Orientation: the axis reaches and the grid keep the **home wrist orientation**
(``WorkspaceProbe.home_pose``). Quaternions are ``quat_xyzw``; positions are in the robot/world
frame (+X forward, +Y left, +Z up), metres.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from mirrorlimb.config import GateConfig, IkConfig
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import (
    F64,
    matrix_from_xyzw,
    multiply_xyzw,
    normalize_xyzw,
    rotvec_from_xyzw,
    xyzw_from_rotvec,
)
from mirrorlimb.robots import Robot
from mirrorlimb.robots.spec import ArmSpec
from mirrorlimb.robots.task import ObjectRange, Table, TaskDef
from mirrorlimb.sim.collision import CollisionChecker

CONVERGED_POS_M = 1e-3
CONVERGED_ROT_RAD = math.radians(1.0)

# The six axis directions of the robot frame, in the order reports list them.
AXES: dict[str, tuple[float, float, float]] = {
    "+x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
    "+y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "+z": (0.0, 0.0, 1.0),
    "-z": (0.0, 0.0, -1.0),
}


class WalkResult(NamedTuple):
    """One walk from home towards a goal pose.

    ``reached`` when every waypoint up to the goal passed; ``travelled_m`` is the path length
    (position, m) of the last waypoint that passed (0 when the first failed); ``q_rad`` (model
    nq,) the configuration there; ``reason`` why the next waypoint failed (``""`` if reached):
    ``"ik"`` (did not converge), ``"jump"`` (posture hop), ``"collision a|b"`` (body names of
    the first robot-robot contact) or ``"table body"``.
    """

    reached: bool
    travelled_m: float
    q_rad: F64
    reason: str


class GridResult(NamedTuple):
    """Grid of a cube around home: ``points`` tried, ``reachable`` of them, their fraction."""

    points: int
    reachable: int
    fraction: float


class WorkspaceProbe:
    """Reachability checks for one robot around one home posture.

    ``rest_q_rad`` optionally replaces arms' rest postures (per arm name, arm joint order), so
    candidate homes can be evaluated without editing robot.toml; the home configuration is the
    robot's ``q_home_rad`` with those arm joints replaced, and the IK pulls towards it, as it
    would with the posture in robot.toml. ``table`` adds a table top the arm must not touch.
    Builds its own MuJoCo model (robot-robot contacts enabled whatever ``[sim]`` says).
    """

    def __init__(
        self,
        robot: Robot,
        *,
        rest_q_rad: Mapping[str, ArrayLike] | None = None,
        table: Table | None = None,
        ik_cfg: IkConfig | None = None,
        walk_step_m: float = 0.005,
        walk_step_rad: float = 0.05,
        ticks_per_waypoint: int = 3,
        max_jump_rad: float = GateConfig().epsilon2_rad,
        pos_tol_m: float = CONVERGED_POS_M,
        rot_tol_rad: float = CONVERGED_ROT_RAD,
        _collision: CollisionChecker | None = None,
    ) -> None:
        if walk_step_m <= 0.0 or walk_step_rad <= 0.0 or ticks_per_waypoint < 1:
            raise ValueError("walk steps must be > 0 and ticks_per_waypoint >= 1")
        self.robot = robot
        self.table = table
        self.walk_step_m = float(walk_step_m)
        self.walk_step_rad = float(walk_step_rad)
        self.ticks_per_waypoint = int(ticks_per_waypoint)
        self.max_jump_rad = float(max_jump_rad)
        self.pos_tol_m = float(pos_tol_m)
        self.rot_tol_rad = float(rot_tol_rad)
        overrides = dict(rest_q_rad or {})
        unknown = set(overrides) - {a.name for a in robot.arms}
        if unknown:
            raise RobotError(
                f"robot {robot.name}: rest_q_rad for unknown arms {sorted(unknown)}; "
                f"arms: {[a.name for a in robot.arms]}"
            )
        arms: list[ArmSpec] = []
        q_home = robot.q_home_rad.copy()
        for arm in robot.arms:
            if arm.name in overrides:
                rest = np.asarray(overrides[arm.name], dtype=np.float64).reshape(-1)
                if rest.shape != (len(arm.joint_names),):
                    raise RobotError(
                        f"arm {arm.name}: rest_q_rad has {rest.size} values for "
                        f"{len(arm.joint_names)} joints"
                    )
                arm = replace(arm, rest_q_rad=rest)
                q_home[robot.indices(arm.joint_names)] = rest
            arms.append(arm)
        self.q_home_rad: F64 = np.clip(q_home, robot.q_lower_rad, robot.q_upper_rad)
        self.ik = ArmIK(robot.pin_model, arms, ik_cfg if ik_cfg is not None else IkConfig())
        self._arm_idx = {a.name: self.ik.arm_q_indices(a.name) for a in arms}
        self._settings: dict[str, Any] = {
            "table": table,
            "ik_cfg": ik_cfg,
            "walk_step_m": walk_step_m,
            "walk_step_rad": walk_step_rad,
            "ticks_per_waypoint": ticks_per_waypoint,
            "max_jump_rad": max_jump_rad,
            "pos_tol_m": pos_tol_m,
            "rot_tol_rad": rot_tol_rad,
        }
        self.collision = CollisionChecker(robot, table) if _collision is None else _collision
        if (self.collision.table is None) != (table is None):
            raise RobotError("a shared collision checker must have the same table")

    def with_rest(self, rest_q_rad: Mapping[str, ArrayLike]) -> WorkspaceProbe:
        """The same probe around another home (``rest_q_rad`` per arm, as in ``__init__``),
        sharing this one's collision model (building it is the slow part)."""
        return WorkspaceProbe(
            self.robot, rest_q_rad=rest_q_rad, _collision=self.collision, **self._settings
        )

    def contacts(self, q_rad: ArrayLike) -> tuple[list[tuple[str, str]], list[str]]:
        """Robot-robot body pairs and robot bodies on the table at ``q_rad`` (robot order)."""
        return self.collision.contacts(q_rad)

    # ------------------------------------------------------------------ poses

    def home_pose(self, side: str) -> tuple[F64, F64]:
        """Home wrist pose of arm ``side``: ``pos_m`` (3,), ``quat_xyzw`` (4,)."""
        return self.ik.fk(self.q_home_rad, side)

    def arm_q_rad(self, q_rad: ArrayLike, side: str) -> F64:
        """The arm ``side``'s joints (shoulder to wrist) out of a full configuration."""
        out: F64 = np.asarray(q_rad, dtype=np.float64)[self._arm_idx[side]].copy()
        return out

    # ------------------------------------------------------------------ walking

    def _check(self, q_rad: F64, q_prev: F64, side: str) -> str:
        idx = self._arm_idx[side]
        if float(np.max(np.abs(q_rad[idx] - q_prev[idx]))) > self.max_jump_rad:
            return "jump"
        lo, hi = self.robot.q_lower_rad[idx], self.robot.q_upper_rad[idx]
        if np.any(q_rad[idx] < lo - 1e-9) or np.any(q_rad[idx] > hi + 1e-9):
            return "limits"
        pairs, table = self.contacts(q_rad)
        if pairs:
            return f"collision {pairs[0][0]}|{pairs[0][1]}"
        if table:
            return f"table {table[0]}"
        return ""

    def walk(self, side: str, pos_m: ArrayLike, quat_xyzw: ArrayLike | None = None) -> WalkResult:
        """Walk arm ``side``'s wrist target from home to ``pos_m`` / ``quat_xyzw`` (default: the
        home orientation) and report how far it got (see the module docstring)."""
        p_home, quat_home = self.home_pose(side)
        p_goal = np.asarray(pos_m, dtype=np.float64).reshape(3)
        quat_goal = (
            quat_home if quat_xyzw is None else normalize_xyzw(np.asarray(quat_xyzw, dtype=float))
        )
        if float(np.dot(quat_goal, quat_home)) < 0.0:
            quat_goal = -quat_goal
        # the turn from home to the goal, as a rotation vector in the world frame
        turn = rotvec_from_xyzw(multiply_xyzw(quat_goal, _conj(quat_home)))
        dist = float(np.linalg.norm(p_goal - p_home))
        angle = float(np.linalg.norm(turn))
        n = max(1, math.ceil(dist / self.walk_step_m), math.ceil(angle / self.walk_step_rad))
        return self._walk(side, [k / n for k in range(1, n + 1)], p_home, p_goal, quat_home, turn)

    def _walk(
        self,
        side: str,
        fractions: Sequence[float],
        p_home: F64,
        p_goal: F64,
        quat_home: F64,
        turn: F64,
    ) -> WalkResult:
        q = self.q_home_rad.copy()
        # a converged solve at home resets the solver's recovery state from any earlier walk
        self.ik.solve(q, {side: ArmTarget(p_home, quat_home)})
        dist = float(np.linalg.norm(p_goal - p_home))
        travelled = 0.0
        for s in fractions:
            target = ArmTarget(
                p_home + s * (p_goal - p_home), multiply_xyzw(xyzw_from_rotvec(s * turn), quat_home)
            )
            q_new = q
            ok = False
            for _ in range(self.ticks_per_waypoint):
                res = self.ik.solve(q_new, {side: target})
                q_new = res.q_rad
                sol = res.arms[side]
                if sol.pos_err_m <= self.pos_tol_m and sol.rot_err_rad <= self.rot_tol_rad:
                    ok = True
                    break
            reason = self._check(q_new, q, side) if ok else "ik"
            if reason:
                return WalkResult(False, travelled, q, reason)
            q = q_new
            travelled = s * dist
        return WalkResult(True, travelled, q, "")

    def is_reachable(self, side: str, pos_m: ArrayLike, quat_xyzw: ArrayLike | None = None) -> bool:
        """True when the walk from home to the pose passes every check (module docstring)."""
        return self.walk(side, pos_m, quat_xyzw).reached

    def reach_along(
        self, side: str, direction: ArrayLike, max_m: float = 0.5, step_m: float = 0.02
    ) -> float:
        """Distance (m, a multiple of ``step_m``, at most ``max_m``) the wrist moves from home
        along ``direction`` at the home orientation before a waypoint fails."""
        u = np.asarray(direction, dtype=np.float64).reshape(3)
        u = u / np.linalg.norm(u)
        p_home, quat_home = self.home_pose(side)
        res = self.walk(side, p_home + max_m * u, quat_home)
        # the largest multiple of step_m the walk passed (1e-9: float noise in travelled)
        return step_m * math.floor((res.travelled_m + 1e-9) / step_m)

    def reach_along_axes(
        self, side: str, max_m: float = 0.5, step_m: float = 0.02
    ) -> dict[str, float]:
        """:meth:`reach_along` for the six axis directions, keyed as in :data:`AXES`."""
        return {k: self.reach_along(side, u, max_m, step_m) for k, u in AXES.items()}

    def grid(self, side: str, half_m: float, n: int) -> GridResult:
        """Walk to each of the ``n``^3 points of a cube (half edge ``half_m``, m) centred on the
        home wrist position, at the home orientation; count the reachable ones."""
        if n < 2:
            raise ValueError(f"grid needs n >= 2 points per axis, got {n}")
        p_home, _ = self.home_pose(side)
        ticks = np.linspace(-half_m, half_m, n)
        k = 0
        total = 0
        for dx in ticks:
            for dy in ticks:
                for dz in ticks:
                    total += 1
                    k += self.is_reachable(side, p_home + np.array([dx, dy, dz]))
        return GridResult(total, k, k / total)


def _conj(q_xyzw: F64) -> F64:
    out: F64 = q_xyzw * np.array([-1.0, -1.0, -1.0, 1.0])
    return out


# ------------------------------------------------------------------ robot-level helpers

_PROBES: weakref.WeakKeyDictionary[Robot, WorkspaceProbe] = weakref.WeakKeyDictionary()


def _probe(robot: Robot | WorkspaceProbe) -> WorkspaceProbe:
    if isinstance(robot, WorkspaceProbe):
        return robot
    probe = _PROBES.get(robot)
    if probe is None:
        probe = WorkspaceProbe(robot)
        _PROBES[robot] = probe
    return probe


def is_reachable(
    robot: Robot | WorkspaceProbe, side: str, pos_m: ArrayLike, quat_xyzw: ArrayLike | None = None
) -> bool:
    """Is the wrist pose reachable from the robot's home (see the module docstring)?

    A ``Robot`` gets a default :class:`WorkspaceProbe` (built once per robot and kept).
    """
    return _probe(robot).is_reachable(side, pos_m, quat_xyzw)


def reach_along_axes(
    robot: Robot | WorkspaceProbe, side: str, max_m: float = 0.5, step_m: float = 0.02
) -> dict[str, float]:
    """Reach (m) from home along +x, -x, +y, -y, +z, -z at the home wrist orientation."""
    return _probe(robot).reach_along_axes(side, max_m, step_m)


# ------------------------------------------------------------------ task layouts

#: How far above each grasp the layout check also walks (the grasp test lifts 10 cm).
CHECK_LIFT_M = 0.10


@dataclass(frozen=True)
class PoseCheck:
    """One checked wrist pose of a layout: what, where (wrist target, m) and the outcome."""

    obj: str
    side: str
    corner_xy_m: tuple[float, float]
    lifted: bool
    wrist_pos_m: tuple[float, float, float]
    reached: bool
    reason: str


@dataclass(frozen=True)
class LayoutReport:
    """Every checked pose; ``ok`` when all were reachable."""

    checks: tuple[PoseCheck, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return all(c.reached for c in self.checks)

    def failures(self) -> list[PoseCheck]:
        return [c for c in self.checks if not c.reached]

    def as_dict(self) -> dict[str, Any]:
        return {
            "ok": self.ok,
            "checked": len(self.checks),
            "failures": [
                {
                    "object": c.obj,
                    "side": c.side,
                    "corner_xy_m": list(c.corner_xy_m),
                    "lifted": c.lifted,
                    "wrist_pos_m": list(c.wrist_pos_m),
                    "reason": c.reason,
                }
                for c in self.failures()
            ],
        }


def grasp_wrist_position(
    probe: WorkspaceProbe, task: TaskDef, obj: ObjectRange, xy: tuple[float, float], lift_m: float
) -> F64:
    """The wrist target (m) that puts ``task.grasp_point_ee_m`` of ``obj``'s arm at the object
    standing at ``xy``, at its grasp height plus ``lift_m``, at the home orientation."""
    _, quat_home = probe.home_pose(obj.side)
    offset = matrix_from_xyzw(quat_home) @ np.asarray(task.grasp_point_ee_m[obj.side])
    c = np.array([xy[0], xy[1], task.table.top_z_m + obj.grasp_height_m + lift_m])
    out: F64 = c - offset
    return out


def grasp_wrist_positions(
    probe: WorkspaceProbe, task: TaskDef, obj: ObjectRange, lift_m: float = CHECK_LIFT_M
) -> Iterable[tuple[tuple[float, float], bool, F64]]:
    """(corner, lifted, wrist target position) for each corner of ``obj``'s range, at the grasp
    height and ``lift_m`` above it, at the home orientation."""
    for xy in obj.corners():
        yield xy, False, grasp_wrist_position(probe, task, obj, xy, 0.0)
        yield xy, True, grasp_wrist_position(probe, task, obj, xy, lift_m)


def check_layout_ranges(
    robot: Robot | WorkspaceProbe, task: TaskDef, lift_m: float = CHECK_LIFT_M
) -> LayoutReport:
    """Check a task's layout ranges: at every corner of every object range, the grasp (or
    place) wrist pose and the same pose lifted by ``lift_m`` are reachable from home at the
    home orientation, touching neither the robot nor the task's table.

    Given a ``Robot``, a probe with the task's table is built; a given probe is used as is
    (its own table, if any).
    """
    probe = robot if isinstance(robot, WorkspaceProbe) else WorkspaceProbe(robot, table=task.table)
    checks: list[PoseCheck] = []
    for obj in task.layout:
        for corner, lifted, wrist in grasp_wrist_positions(probe, task, obj, lift_m):
            res = probe.walk(obj.side, wrist)
            checks.append(
                PoseCheck(
                    obj.name,
                    obj.side,
                    corner,
                    lifted,
                    (float(wrist[0]), float(wrist[1]), float(wrist[2])),
                    res.reached,
                    res.reason,
                )
            )
    return LayoutReport(tuple(checks))
