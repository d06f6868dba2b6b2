"""The task's progress and outcome, judged from the simulated object poses only.

:class:`TaskMonitor` watches the task's object and target every tick (poses from
``Sim.object_poses``, speeds from ``Sim.object_speeds``) and moves through

- ``waiting``: the object rests where the layout put it;
- ``lifted``: the object's centre rose ``lift_m`` above its resting height;
- ``success``: after being lifted, the object rests (speed below ``rest_speed_m_s`` for
  ``rest_s``) with its centre within ``place_radius_m`` of the target's centre in x/y and
  between the target's centre and ``place_height_m`` above it.

Success is sticky until the next :meth:`TaskMonitor.start` (a reset). What the operator meant
never enters: only physics does. Events (``start``, ``lifted``, ``dropped``, ``success``) are
returned by :meth:`step` for the ``/task`` topic.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mirrorlimb.geometry import F64
from mirrorlimb.robots.task import TaskDef

NS_PER_S = 1_000_000_000


class TaskMonitor:
    """Progress of ``task`` over objects ``object_names`` (``Sim.object_names`` order)."""

    def __init__(self, task: TaskDef, object_names: tuple[str, ...]) -> None:
        missing = [n for n in (task.object, task.target) if n not in object_names]
        if missing:
            raise ValueError(f"task objects {missing} are not in the scene: {object_names}")
        self.task = task
        self._obj = object_names.index(task.object)
        self._tgt = object_names.index(task.target)
        self.state = "waiting"
        self.seed: int | None = None
        self._rest_z = math.nan
        self._start_ns = 0
        self._rest_since_ns: int | None = None
        self.lifted_ns: int | None = None
        self.success_ns: int | None = None
        self.max_height_m = 0.0

    def start(self, t_ns: int, poses: F64, seed: int | None) -> None:
        """A new attempt from the current layout (episode start or reset)."""
        self.state = "waiting"
        self.seed = seed
        self._rest_z = float(poses[self._obj, 2])
        self._start_ns = t_ns
        self._rest_since_ns = None
        self.lifted_ns = None
        self.success_ns = None
        self.max_height_m = 0.0

    def step(self, t_ns: int, poses: F64, speeds: F64) -> str | None:
        """Advance on this tick's object poses (n, 7) and speeds (n,); the event, if any."""
        task = self.task
        p = poses[self._obj]
        height = float(p[2]) - self._rest_z
        if height > self.max_height_m:
            self.max_height_m = height
        if self.state == "success":
            return None
        if self.state == "waiting":
            if height >= task.lift_m:
                self.state = "lifted"
                self.lifted_ns = t_ns
                return "lifted"
            return None
        # lifted: placed and at rest?
        tgt = poses[self._tgt]
        dxy = math.hypot(float(p[0] - tgt[0]), float(p[1] - tgt[1]))
        dz = float(p[2] - tgt[2])
        inside = dxy <= task.place_radius_m and 0.0 <= dz <= task.place_height_m
        resting = float(speeds[self._obj]) < task.rest_speed_m_s
        if inside and resting:
            if self._rest_since_ns is None:
                self._rest_since_ns = t_ns
            if t_ns - self._rest_since_ns >= int(task.rest_s * NS_PER_S):
                self.state = "success"
                self.success_ns = t_ns
                return "success"
            return None
        self._rest_since_ns = None
        if not inside and resting and height < 0.5 * task.lift_m:
            # back at rest on the table outside the target: lift again
            self.state = "waiting"
            self._rest_z = float(p[2])
            return "dropped"
        return None

    @property
    def success(self) -> bool:
        return self.state == "success"

    def progress(self) -> dict[str, Any]:
        """JSON-ready progress (status, HUD)."""
        return {
            "task": self.task.text,
            "state": self.state,
            "success": self.success,
            "seed": self.seed,
            "max_height_m": round(self.max_height_m, 4),
        }

    def outcome(self) -> dict[str, Any]:
        """The attempt's outcome (episode metadata, ``mirrorlimb info``)."""

        def since(t: int | None) -> float | None:
            return None if t is None else round((t - self._start_ns) / NS_PER_S, 3)

        return {
            "task": self.task.text,
            "success": self.success,
            "state": self.state,
            "seed": self.seed,
            "time_to_lift_s": since(self.lifted_ns),
            "time_to_success_s": since(self.success_ns),
            "max_height_m": round(self.max_height_m, 4),
        }


def object_rows(names: tuple[str, ...], poses: F64) -> tuple[tuple[str, str, F64, F64], ...]:
    """``/tf`` rows ("world", "object/<name>", position, quat_xyzw) of every free object."""
    return tuple(
        ("world", "object/" + n, np.array(poses[i, :3]), np.array(poses[i, 3:]))
        for i, n in enumerate(names)
    )
