"""Working volume of an arm around its home posture, measured the way a teleoperator moves.

A wrist pose counts as *reachable* when the project's own :class:`~mirrorlimb.ik.ArmIK` (default
:class:`~mirrorlimb.config.IkConfig`: warm start, restart seeds, posture pull towards the arm's
rest posture) gets there **incrementally from home**: the target walks from the home wrist pose
to the goal on a straight line (orientation slerped) in steps of ``walk_step_m`` (5 mm, one tick
of a brisk 0.5 m/s hand motion at 100 Hz), each step warm started from the previous solution, as
the daemon does while the operator moves. Every waypoint must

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

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from mirrorlimb.config import GateConfig, IkConfig
from mirrorlimb.errors import RobotError
from mirrorlimb.ik import ArmIK, ArmTarget
from mirrorlimb.robot_spec import ArmSpec
from mirrorlimb.robots import COL_ARM, COL_TORSO, Robot
from mirrorlimb.rotations import (
    F64,
    matrix_from_xyzw,
    multiply_xyzw,
    normalize_xyzw,
    rotvec_from_xyzw,
    xyzw_from_rotvec,
)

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

_TABLE_GEOM = "mirrorlimb_workspace_table"
# Half thickness of the table slab added for the table check, m.
_TABLE_HALF_THICKNESS_M = 0.02


@dataclass(frozen=True)
class Table:
    """A table top the arm must stay above: its top height and x / y extent, m (world)."""

    top_z_m: float
    x_m: tuple[float, float]
    y_m: tuple[float, float]

    def __post_init__(self) -> None:
        if not (self.x_m[0] < self.x_m[1] and self.y_m[0] < self.y_m[1]):
            raise ValueError(f"table extent x {self.x_m}, y {self.y_m}: need lo < hi")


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
        _collision_model: mujoco.MjModel | None = None,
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
        self._init_collision(
            self._build_collision_model() if _collision_model is None else _collision_model
        )

    def with_rest(self, rest_q_rad: Mapping[str, ArrayLike]) -> WorkspaceProbe:
        """The same probe around another home (``rest_q_rad`` per arm, as in ``__init__``),
        sharing this one's compiled MuJoCo model (building it is the slow part)."""
        return WorkspaceProbe(
            self.robot, rest_q_rad=rest_q_rad, _collision_model=self.mj_model, **self._settings
        )

    # ------------------------------------------------------------------ collision model

    def _build_collision_model(self) -> mujoco.MjModel:
        spec = self.robot.build_mjspec()
        for geom in spec.geoms:
            if geom.contype == COL_ARM:
                geom.conaffinity = COL_ARM | COL_TORSO
            elif geom.contype == COL_TORSO:
                geom.conaffinity = COL_ARM
            elif geom.contype or geom.conaffinity:
                # floor, scene table and objects: not part of this check
                geom.contype, geom.conaffinity = 0, 0
        if self.table is not None:
            t = self.table
            spec.worldbody.add_geom(
                name=_TABLE_GEOM,
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[
                    0.5 * (t.x_m[1] - t.x_m[0]),
                    0.5 * (t.y_m[1] - t.y_m[0]),
                    _TABLE_HALF_THICKNESS_M,
                ],
                pos=[
                    0.5 * (t.x_m[0] + t.x_m[1]),
                    0.5 * (t.y_m[0] + t.y_m[1]),
                    t.top_z_m - _TABLE_HALF_THICKNESS_M,
                ],
                contype=0,
                conaffinity=COL_ARM,
            )
        model: mujoco.MjModel = spec.compile()
        return model

    def _init_collision(self, model: mujoco.MjModel) -> None:
        self.mj_model = model
        self.mj_data = mujoco.MjData(model)
        m = model
        self._table_gid = (
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, _TABLE_GEOM) if self.table else -1
        )
        if self.table is not None and self._table_gid < 0:
            raise RobotError("the shared collision model has no table; build the probe anew")
        self._qadr = np.empty(len(self.robot.joint_names), dtype=np.intp)
        for i, name in enumerate(self.robot.joint_names):
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise RobotError(f"robot {self.robot.name}: MuJoCo model lacks joint {name}")
            self._qadr[i] = m.jnt_qposadr[jid]

    def _body_name(self, geom_id: int) -> str:
        m = self.mj_model
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[geom_id]))
        return str(name)

    def contacts(self, q_rad: ArrayLike) -> tuple[list[tuple[str, str]], list[str]]:
        """Contacts at ``q_rad`` (robot joint order): robot-robot body-name pairs, and the
        robot bodies touching the table (empty without a table)."""
        d = self.mj_data
        d.qpos[self._qadr] = np.asarray(q_rad, dtype=np.float64)
        mujoco.mj_kinematics(self.mj_model, d)
        mujoco.mj_collision(self.mj_model, d)
        robot_pairs: list[tuple[str, str]] = []
        table: list[str] = []
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if self._table_gid in (g1, g2):
                table.append(self._body_name(g2 if g1 == self._table_gid else g1))
            else:
                robot_pairs.append((self._body_name(g1), self._body_name(g2)))
        return robot_pairs, table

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


@dataclass(frozen=True)
class ObjectRange:
    """Where an object may be placed on the table, and where the hand holds it.

    ``x_m`` / ``y_m``: interval of the object's centre (world, m). ``grasp_height_m``: height of
    the grasp point above the table top (the object's centre height for a side grasp; for a
    place target, the held object's centre when it stands on it). ``side``: the arm that
    handles it.
    """

    name: str
    side: str
    x_m: tuple[float, float]
    y_m: tuple[float, float]
    grasp_height_m: float

    def corners(self) -> list[tuple[float, float]]:
        """The four (x, y) corners of the range."""
        return [(x, y) for x in self.x_m for y in self.y_m]


@dataclass(frozen=True)
class Layout:
    """A task layout: table, object ranges, lift height and the grasp point in the wrist frame.

    ``grasp_point_ee_m`` maps an arm to the grasp point in its end-effector frame (m): the spot
    the held object's centre sits at (G1 Dex3: between thumb and fingers, on the palm side;
    Panda: the TCP between the fingertips). The wrist target for a grasp point ``c`` is
    ``c - R_home grasp_point_ee_m`` at the home orientation ``R_home``.
    """

    table: Table
    objects: tuple[ObjectRange, ...]
    grasp_point_ee_m: Mapping[str, tuple[float, float, float]]
    lift_m: float = 0.10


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


def grasp_wrist_positions(
    probe: WorkspaceProbe, layout: Layout, obj: ObjectRange
) -> Iterable[tuple[tuple[float, float], bool, F64]]:
    """(corner, lifted, wrist target position) for each corner of ``obj``'s range, at the grasp
    height and ``layout.lift_m`` above it, at the home orientation."""
    _, quat_home = probe.home_pose(obj.side)
    offset = matrix_from_xyzw(quat_home) @ np.asarray(layout.grasp_point_ee_m[obj.side])
    for x, y in obj.corners():
        c = np.array([x, y, layout.table.top_z_m + obj.grasp_height_m])
        yield (x, y), False, c - offset
        yield (x, y), True, c + np.array([0.0, 0.0, layout.lift_m]) - offset


def check_layout_ranges(robot: Robot | WorkspaceProbe, layout: Layout) -> LayoutReport:
    """Check a layout: at every corner of every object range, the grasp (or place) wrist pose
    and the same pose lifted by ``layout.lift_m`` are reachable from home at the home
    orientation, touching neither the robot nor the layout's table.

    Given a ``Robot``, a probe with the layout's table is built; a given probe is used as is
    (its own table, if any).
    """
    probe = (
        robot if isinstance(robot, WorkspaceProbe) else WorkspaceProbe(robot, table=layout.table)
    )
    checks: list[PoseCheck] = []
    for obj in layout.objects:
        for corner, lifted, wrist in grasp_wrist_positions(probe, layout, obj):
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


# ------------------------------------------------------------------ proposed layouts

# The task layouts proposed for the shipped robots (issue 14), kept here until robot.toml has a
# [task] table; tests/test_workspace.py checks them with check_layout_ranges. Heights above the
# table top: can (r 0.03, 0.10 tall) gripped at its centre, 0.05; box (0.05 x 0.05 x 0.07) at
# 0.05 (the G1's open hand reaches 0.047 below the palm origin, so lower would touch the table);
# plate (r 0.08, 0.01 thick): the held can standing on it, its centre 0.06 up.
G1_GRASP_POINT_EE_M: dict[str, tuple[float, float, float]] = {
    # between the thumb and the two fingers on the palm side (palm local -y on the left hand,
    # +y on the right): a 6 cm can there clears the open hand and is held at closure ~0.7
    "left": (0.08, -0.06, 0.0),
    "right": (0.08, 0.06, 0.0),
}
PANDA_GRASP_POINT_EE_M: dict[str, tuple[float, float, float]] = {
    "right": (0.0, 0.0, 0.1034),  # the TCP between the fingertips
}
PROPOSED_LAYOUTS: dict[str, Layout] = {
    "g1_dex": Layout(
        table=Table(top_z_m=0.80, x_m=(0.20, 0.60), y_m=(-0.40, 0.40)),
        objects=(
            ObjectRange("can", "right", (0.24, 0.32), (-0.24, -0.16), 0.05),
            ObjectRange("plate", "right", (0.24, 0.32), (-0.08, 0.0), 0.06),
            ObjectRange("box", "left", (0.24, 0.32), (0.16, 0.24), 0.05),
        ),
        grasp_point_ee_m=G1_GRASP_POINT_EE_M,
    ),
    "panda": Layout(
        table=Table(top_z_m=0.70, x_m=(0.35, 0.85), y_m=(-0.40, 0.40)),
        objects=(
            ObjectRange("can", "right", (0.40, 0.60), (-0.30, -0.12), 0.05),
            ObjectRange("plate", "right", (0.40, 0.60), (-0.06, 0.06), 0.06),
            ObjectRange("box", "right", (0.40, 0.60), (0.12, 0.30), 0.035),
        ),
        grasp_point_ee_m=PANDA_GRASP_POINT_EE_M,
    ),
}
