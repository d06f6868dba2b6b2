"""The synthetic operator's plan for the robot's task: pick the object, put it on the target.

Socket-free: :class:`PickPlacePlan` turns the scene as the operator sees it (the object and target
poses, the robot's wrist at engage) into robot-frame wrist waypoints and a hand closure over time,
from the robot's ``[task]`` geometry (``grasp_point_ee_m``: where the grasped object's grasp
point sits in the end-effector frame; ``approach_ee_m``: where the hand comes from; the objects'
``grasp_height_m``). :func:`controller_script` and :func:`hand_script` turn the plan into what an
operator does with a controller (squeeze held, trigger as closure) or a tracked hand, dividing
the wrist motion by the motion scale as a person's hand moves ``1 / s`` times the robot's.

The plan keeps the home wrist orientation throughout (rotations are 1:1, so the operator holds
the controller still in orientation). Times are seconds from engaging.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from mirrorlimb.geometry import F64, matrix_from_xyzw
from mirrorlimb.robots.task import TaskDef
from mirrorlimb.synthetic.hand import PRESETS, HandShape, interpolate
from mirrorlimb.synthetic.operator import IDENTITY, ControllerState, webxr_delta

#: The waypoints that carry, place and leave the object: shifted by what the grasp showed.
_PLACING = frozenset({"carry", "lower", "open", "retreat", "rise"})
#: How high the object is lifted before it is carried, m.
LIFT_M = 0.10
#: A human hand before a retargeted grasp: thumb spread wide, fingers straight (the thumb of
#: an open hand retargets folded over the palm and would knock the object over).
PRESHAPE = HandShape(
    np.array([[0.3, 0.2, 0.2]] + [[0.0, 0.0, 0.0]] * 4), thumb_abduction_rad=1.3, spread_rad=0.1
)
#: ... and squeezing it.
SQUEEZE = PRESETS["fist"]


@dataclass(frozen=True)
class Waypoint:
    """Reach ``wrist_m`` (robot frame) with closure ``closure`` (0 open .. 1 closed) at ``t_s``."""

    t_s: float
    name: str
    wrist_m: F64
    closure: float


def _ramp(x: float) -> float:
    return x * x * (3.0 - 2.0 * x)


class PickPlacePlan:
    """Waypoints of one pick-and-place with arm ``side``.

    ``wrist_m`` / ``wrist_quat_xyzw``: the wrist's pose when the arm engages (the home pose);
    ``object_m`` / ``target_m``: the centres (m) of the object and of the target it goes onto.
    """

    def __init__(
        self,
        task: TaskDef,
        side: str,
        wrist_m: F64,
        wrist_quat_xyzw: F64,
        object_m: F64,
        target_m: F64,
        *,
        place: bool = True,
        speed_m_s: float = 0.12,
    ) -> None:
        if side not in task.grasp_point_ee_m or side not in task.approach_ee_m:
            raise ValueError(f"task has no grasp geometry for arm {side!r}")
        R = matrix_from_xyzw(np.asarray(wrist_quat_xyzw, dtype=np.float64))
        grasp = R @ np.asarray(task.grasp_point_ee_m[side])
        approach = R @ np.asarray(task.approach_ee_m[side])
        top = task.table.top_z_m
        obj = task.range(task.object)
        tgt = task.range(task.target)
        g_obj = np.array([object_m[0], object_m[1], top + obj.grasp_height_m])
        g_tgt = np.array([target_m[0], target_m[1], top + tgt.grasp_height_m])
        lift = np.array([0.0, 0.0, LIFT_M])
        home = np.asarray(wrist_m, dtype=np.float64).copy()
        pre = g_obj - grasp + approach
        at = g_obj - grasp
        up = at + lift
        # carried at the higher of the two lift heights, then lowered onto the target
        over_tgt = g_tgt - grasp + np.array([0.0, 0.0, max(LIFT_M, up[2] - (g_tgt - grasp)[2])])
        put = g_tgt - grasp
        away = put + approach
        self.speed_m_s = speed_m_s
        # over the pre-grasp at the home height first: a straight line down from home would
        # sweep the fingers across the object
        above = np.array([pre[0], pre[1], max(pre[2], home[2])])
        steps: list[tuple[str, F64, float, float]] = [  # name, wrist, closure, extra dwell s
            ("engage", home, 0.0, 0.5),
            ("clear", above, 0.0, 0.1),
            ("pre-grasp", pre, 0.0, 0.3),
            ("grasp", at, 0.0, 0.3),
            ("close", at, 1.0, 0.8),
            ("lift", up, 1.0, 0.3),
        ]
        if place:
            steps += [
                ("carry", over_tgt, 1.0, 0.3),
                ("lower", put, 1.0, 0.3),
                ("open", put, 0.0, 0.6),
                ("retreat", away, 0.0, 0.2),
                ("rise", away + lift, 0.0, 0.2),
            ]
        else:
            steps += [("hold", up, 1.0, 1.5)]
        self.waypoints: list[Waypoint] = []
        t = 0.0
        prev = home
        for name, wrist, closure, dwell in steps:
            travel = float(np.linalg.norm(wrist - prev)) / speed_m_s
            t += max(travel, 0.0) + dwell
            self.waypoints.append(Waypoint(t, name, wrist.copy(), closure))
            prev = wrist
        self.duration_s = t
        self.home_m = home
        self._grasp_world = grasp
        #: added to the placing waypoints once the grasp is seen (:meth:`observe_grasp`)
        self.place_shift_m = np.zeros(3)

    def observe_grasp(self, object_m: F64, wrist_m: F64) -> F64:
        """After lifting, look where the object really is in the hand and aim the placing so
        that the object (not the planned grasp point) lands on the target; returns the shift."""
        held = np.asarray(object_m, dtype=np.float64) - np.asarray(wrist_m, dtype=np.float64)
        self.place_shift_m = self._grasp_world - held
        self.place_shift_m[2] = min(self.place_shift_m[2], 0.02)  # never push it into the target
        shift: F64 = self.place_shift_m.copy()
        return shift

    def _wrist(self, wp: Waypoint) -> F64:
        return wp.wrist_m + self.place_shift_m if wp.name in _PLACING else wp.wrist_m

    def time_of(self, name: str) -> float:
        """When waypoint ``name`` is reached, s from engaging."""
        for wp in self.waypoints:
            if wp.name == name:
                return wp.t_s
        raise KeyError(name)

    def at(self, t: float) -> tuple[F64, float, str]:
        """Wrist target (m), closure and the waypoint being approached at ``t`` s from engage."""
        wps = self.waypoints
        if t <= 0.0:
            return self.home_m.copy(), 0.0, wps[0].name
        prev_t, prev_p, prev_c = 0.0, self.home_m, 0.0
        for wp in wps:
            p = self._wrist(wp)
            if t <= wp.t_s:
                span = wp.t_s - prev_t
                s = _ramp(min(1.0, (t - prev_t) / span)) if span > 0 else 1.0
                return prev_p + s * (p - prev_p), prev_c + s * (wp.closure - prev_c), wp.name
            prev_t, prev_p, prev_c = wp.t_s, p, wp.closure
        last = wps[-1]
        return self._wrist(last).copy(), last.closure, "done"


def controller_script(
    plan: PickPlacePlan,
    side: str,
    motion_scale: float,
    *,
    engage_at_s: float = 0.5,
    start_webxr_m: F64 | None = None,
) -> tuple[Callable[[float], Mapping[str, ControllerState]], float]:
    """The operator with a controller: squeeze held from ``engage_at_s`` for the plan, the
    controller moved by the wrist motion / ``motion_scale``, trigger = closure; released after.
    Returns the script (seconds since start -> controllers) and its duration, s."""
    p0 = (
        np.array([0.2 if side == "right" else -0.2, 1.0, -0.3])
        if start_webxr_m is None
        else np.asarray(start_webxr_m, dtype=np.float64)
    )
    end = engage_at_s + plan.duration_s

    def script(t: float) -> dict[str, ControllerState]:
        if t < engage_at_s:
            return {side: ControllerState(p0.copy())}
        wrist, closure, _ = plan.at(min(t, end) - engage_at_s)
        pos = p0 + webxr_delta((wrist - plan.home_m) / motion_scale)
        engaged = t <= end
        return {side: ControllerState(pos, squeeze=1.0 if engaged else 0.0, trigger=closure)}

    return script, end + 0.5


def hand_script(
    plan: PickPlacePlan, side: str, motion_scale: float, base_m: F64 | None = None
) -> Callable[[float], Mapping[str, Any]]:
    """The operator with a tracked hand (robot frame, for ``SyntheticHandSender``): the hand
    moves by the wrist motion / ``motion_scale`` from ``base_m`` and closes from a spread
    pre-shape to a fist with the plan's closure. Seconds are from engaging."""
    base = (
        np.array([0.30, 0.20 if side == "left" else -0.20, 0.95])
        if base_m is None
        else np.asarray(base_m, dtype=np.float64)
    )

    def script(t: float) -> dict[str, tuple[HandShape, F64, F64]]:
        wrist, closure, _ = plan.at(t)
        shape = interpolate(PRESHAPE, SQUEEZE, closure)
        return {side: (shape, base + (wrist - plan.home_m) / motion_scale, IDENTITY.copy())}

    return script


def plan_from_status(
    task: TaskDef, status: Mapping[str, Any], side: str | None = None, *, place: bool = True
) -> PickPlacePlan:
    """The plan an operator makes looking at the scene: from a ``/api/status`` document
    (``robot_state.wrists`` and ``robot_state.objects``)."""
    arm = side or task.arm
    rs = status["robot_state"]
    wrist = rs["wrists"][arm]
    objects = rs["objects"]
    return PickPlacePlan(
        task,
        arm,
        np.array(wrist["position"]),
        np.array(wrist["orientation"]),
        np.array(objects[task.object]["position"]),
        np.array(objects[task.target]["position"]),
        place=place,
    )
