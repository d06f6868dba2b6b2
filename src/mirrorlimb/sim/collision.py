"""Collision queries at a joint configuration, for reachability analysis (no dynamics).

:class:`CollisionChecker` builds its own MuJoCo model of the robot with robot-robot contacts
enabled (whatever ``sim.arm_self_collision`` says), scene objects and the scene's own static
geometry switched off, and optionally one table slab the arms must not touch. ``contacts(q)``
runs kinematics and collision detection only.
"""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import ArrayLike

from mirrorlimb.errors import RobotError
from mirrorlimb.robots.model import Robot
from mirrorlimb.robots.task import Table
from mirrorlimb.sim.mjcf import COL_ARM, COL_TORSO, build_mjspec

_TABLE_GEOM = "mirrorlimb_collision_table"
_TABLE_HALF_THICKNESS_M = 0.02


class CollisionChecker:
    """Robot-robot and robot-table contacts of ``robot`` at given joint positions."""

    def __init__(self, robot: Robot, table: Table | None = None) -> None:
        self.robot = robot
        self.table = table
        spec = build_mjspec(robot)
        for geom in spec.geoms:
            if geom.contype == COL_ARM:
                geom.conaffinity = COL_ARM | COL_TORSO
            elif geom.contype == COL_TORSO:
                geom.conaffinity = COL_ARM
            elif geom.contype or geom.conaffinity:
                # floor, the scene's table and objects: not part of this check
                geom.contype, geom.conaffinity = 0, 0
        if table is not None:
            spec.worldbody.add_geom(
                name=_TABLE_GEOM,
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[
                    0.5 * (table.x_m[1] - table.x_m[0]),
                    0.5 * (table.y_m[1] - table.y_m[0]),
                    _TABLE_HALF_THICKNESS_M,
                ],
                pos=[
                    0.5 * (table.x_m[0] + table.x_m[1]),
                    0.5 * (table.y_m[0] + table.y_m[1]),
                    table.top_z_m - _TABLE_HALF_THICKNESS_M,
                ],
                contype=0,
                conaffinity=COL_ARM,
            )
        self.model: mujoco.MjModel = spec.compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._table_gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, _TABLE_GEOM)
        self._qadr = np.empty(len(robot.joint_names), dtype=np.intp)
        for i, name in enumerate(robot.joint_names):
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise RobotError(f"robot {robot.name}: MuJoCo model lacks joint {name}")
            self._qadr[i] = m.jnt_qposadr[jid]

    def _body_name(self, geom_id: int) -> str:
        m = self.model
        return str(mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, int(m.geom_bodyid[geom_id])))

    def contacts(self, q_rad: ArrayLike) -> tuple[list[tuple[str, str]], list[str]]:
        """Contacts at ``q_rad`` (robot joint order): robot-robot body-name pairs, and the
        robot bodies touching the table (empty without a table)."""
        d = self.data
        d.qpos[self._qadr] = np.asarray(q_rad, dtype=np.float64)
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_collision(self.model, d)
        robot_pairs: list[tuple[str, str]] = []
        table: list[str] = []
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if self._table_gid >= 0 and self._table_gid in (g1, g2):
                table.append(self._body_name(g2 if g1 == self._table_gid else g1))
            else:
                robot_pairs.append((self._body_name(g1), self._body_name(g2)))
        return robot_pairs, table
