"""MuJoCo simulation of a :class:`~mirrorlimb.robots.Robot` in its scene.

Commands and measured joint positions are in ``robot.joint_names`` order (rad, or m for the
panda's prismatic fingers). Poses leave this module in the world frame (+X forward, +Y left,
+Z up, origin on the floor under the robot base) with quaternions in xyzw order; MuJoCo's wxyz
never leaves here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64
from mirrorlimb.robots import Robot
from mirrorlimb.sim.gl import ensure_headless_gl
from mirrorlimb.sim.mjcf import build_mjmodel

#: MuJoCo's island-sleeping state (arrays and counts), carried into an episode's initial state
_SLEEP_ARRAYS = (
    "tree_asleep", "tree_awake", "body_awake", "body_awake_ind", "dof_awake_ind",
    "parent_awake_ind",
)  # fmt: skip
_SLEEP_COUNTS = ("nbody_awake", "nparent_awake", "ntree_awake", "nv_awake")


class Sim:
    """One MuJoCo world: robot + scene, position-controlled, stepped by the caller.

    ``model`` may be shared between several Sims (it is not modified); each Sim owns its MjData.
    """

    def __init__(self, robot: Robot, model: mujoco.MjModel | None = None) -> None:
        self.robot = robot
        self.model: mujoco.MjModel = model if model is not None else build_mjmodel(robot)
        self.data = mujoco.MjData(self.model)
        m = self.model
        names = robot.joint_names
        n = len(names)
        self._qadr = np.empty(n, dtype=np.intp)
        self._dadr = np.empty(n, dtype=np.intp)
        self._act = np.empty(n, dtype=np.intp)
        for i, name in enumerate(names):
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            aid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, name)
            if jid < 0 or aid < 0:
                raise RobotError(f"robot {robot.name}: MuJoCo model lacks joint/actuator {name}")
            self._qadr[i] = m.jnt_qposadr[jid]
            self._dadr[i] = m.jnt_dofadr[jid]
            self._act[i] = aid
        self._lo = robot.q_lower_rad.copy()
        self._hi = robot.q_upper_rad.copy()
        self._cmd = np.zeros(n)
        self._mat = np.zeros(9)
        self._quat_wxyz = np.zeros(4)
        self._ee_site: dict[str, int] = {}
        for arm in robot.arms:
            self._ee_site[arm.name] = self._site_id(arm.ee_frame)
        self.camera_names: tuple[str, ...] = tuple(
            mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)
        )
        # free bodies (scene objects): name, qpos address of their free joint, body id
        objects = []
        for j in range(m.njnt):
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                bid = int(m.jnt_bodyid[j])
                name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, bid)
                objects.append((name, int(m.jnt_qposadr[j]), int(m.jnt_dofadr[j]), bid))
        self.object_names: tuple[str, ...] = tuple(o[0] for o in objects)
        self._obj_qadr = np.array([o[1] for o in objects], dtype=np.intp)
        self._obj_dadr = np.array([o[2] for o in objects], dtype=np.intp)
        self._obj_body = np.array([o[3] for o in objects], dtype=np.intp)
        self._obj_pose = np.zeros((len(objects), 7))
        self._renderers: dict[tuple[str, int, int], mujoco.Renderer] = {}
        self._closed = False
        self.steps_total = 0  # physics steps since construction, across resets and restores
        self.reset()

    # -- state ---------------------------------------------------------------------------

    @property
    def n_joints(self) -> int:
        return len(self.robot.joint_names)

    @property
    def time_s(self) -> float:
        """Simulated time since the last reset, s."""
        return float(self.data.time)

    @property
    def elapsed_s(self) -> float:
        """Simulated time stepped since construction, s: what a real-time factor compares
        with the wall clock (:attr:`time_s` starts again at each reset)."""
        return self.steps_total * float(self.model.opt.timestep)

    def reset(self, q_rad: NDArray[np.floating] | None = None) -> None:
        """Reset the world: objects to their initial poses, robot to ``q_rad`` (default home).

        ``q_rad`` (n,) is clipped to the joint limits; the command is set to the same posture.
        """
        q = self.robot.q_home_rad if q_rad is None else self._checked(q_rad)
        mujoco.mj_resetData(self.model, self.data)
        np.clip(q, self._lo, self._hi, out=self._cmd)
        self.data.qpos[self._qadr] = self._cmd
        self.data.ctrl[self._act] = self._cmd
        mujoco.mj_forward(self.model, self.data)

    def _checked(self, q: NDArray[np.floating]) -> NDArray[np.floating]:
        if q.shape != (self.n_joints,):
            raise ValueError(f"joint vector has shape {q.shape}; expected ({self.n_joints},)")
        # Fast path without temporaries: a sum is finite unless an element is not (or the
        # values are ~1e308, which the exact check below then lets through to be clipped).
        if not math.isfinite(float(q.sum())) and not np.all(np.isfinite(q)):
            raise ValueError("joint vector has non-finite values; ignored")
        return q

    def set_command(self, q_cmd_rad: NDArray[np.floating]) -> None:
        """Set the position targets, (n,) in ``robot.joint_names`` order, clipped to the limits.

        A wrong shape or any non-finite value raises ValueError and changes nothing.
        """
        np.clip(self._checked(q_cmd_rad), self._lo, self._hi, out=self._cmd)
        self.data.ctrl[self._act] = self._cmd

    def command(self, out: F64 | None = None) -> F64:
        """The current (clipped) position targets, (n,)."""
        if out is None:
            return self._cmd.copy()
        out[:] = self._cmd
        return out

    def step(self, n_steps: int = 1) -> None:
        """Advance physics by ``n_steps`` time steps of ``robot.physics_dt_s``."""
        if n_steps < 0:
            raise ValueError(f"n_steps = {n_steps}: must be >= 0")
        if n_steps:
            mujoco.mj_step(self.model, self.data, nstep=n_steps)
            self.steps_total += n_steps

    def q_rad(self, out: F64 | None = None) -> F64:
        """Measured joint positions, (n,) in ``robot.joint_names`` order."""
        if out is None:
            q: F64 = self.data.qpos[self._qadr]
            return q
        np.take(self.data.qpos, self._qadr, out=out)
        return out

    def qd_rad_s(self, out: F64 | None = None) -> F64:
        """Measured joint velocities, (n,)."""
        if out is None:
            qd: F64 = self.data.qvel[self._dadr]
            return qd
        np.take(self.data.qvel, self._dadr, out=out)
        return out

    # -- poses ---------------------------------------------------------------------------

    def _site_id(self, name: str) -> int:
        sid = int(mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, name))
        if sid < 0:
            sites = [
                mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_SITE, i)
                for i in range(self.model.nsite)
            ]
            raise RobotError(f"no site {name!r}; sites: {', '.join(sites)}")
        return sid

    def ee_pose(
        self, arm: str, pos_out: F64 | None = None, quat_out: F64 | None = None
    ) -> tuple[F64, F64]:
        """World pose of arm ``arm``'s EE site: (pos_m (3,), quat_xyzw (4,)).

        New arrays unless ``pos_out`` / ``quat_out`` are given (then filled and returned).
        """
        sid = self._ee_site.get(arm)
        if sid is None:
            raise RobotError(
                f"robot {self.robot.name} has no arm {arm!r}; arms: {list(self._ee_site)}"
            )
        return self.site_pose(sid, pos_out, quat_out)

    def site_pose(
        self, site: int | str, pos_out: F64 | None = None, quat_out: F64 | None = None
    ) -> tuple[F64, F64]:
        """World pose of a site (id or name): (pos_m (3,), quat_xyzw (4,)); see :meth:`ee_pose`."""
        sid = site if isinstance(site, int) else self._site_id(site)
        pos = np.empty(3) if pos_out is None else pos_out
        quat = np.empty(4) if quat_out is None else quat_out
        pos[:] = self.data.site_xpos[sid]
        mujoco.mju_mat2Quat(self._quat_wxyz, self.data.site_xmat[sid])
        quat[:3] = self._quat_wxyz[1:]
        quat[3] = self._quat_wxyz[0]
        return pos, quat

    def site_position(self, name: str) -> F64:
        """World position of site ``name``, m (3,) (a copy)."""
        pos: F64 = self.data.site_xpos[self._site_id(name)].copy()
        return pos

    def body_position(self, name: str) -> F64:
        """World position of body ``name`` (e.g. a scene object), m (3,)."""
        bid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if bid < 0:
            raise RobotError(f"no body {name!r}")
        pos: F64 = self.data.xpos[bid].copy()
        return pos

    # -- scene objects -------------------------------------------------------------------

    def object_poses(self, out: F64 | None = None) -> F64:
        """World poses of the free objects, (n_objects, 7): position m then quat_xyzw, in
        ``object_names`` order. New array unless ``out`` is given (then filled and returned)."""
        res = self._obj_pose if out is None else out
        if self._obj_body.size:
            d = self.data
            res[:, :3] = d.xpos[self._obj_body]
            wxyz = d.xquat[self._obj_body]
            res[:, 3:6] = wxyz[:, 1:]
            res[:, 6] = wxyz[:, 0]
        return res.copy() if out is None else res

    def object_speeds(self) -> F64:
        """Linear speed of each free object, m/s (n_objects,)."""
        if not self._obj_dadr.size:
            return np.zeros(0)
        v = self.data.qvel[self._obj_dadr[:, None] + np.arange(3)]
        out: F64 = np.sqrt((v * v).sum(axis=1))
        return out

    def set_object_poses(self, poses: Mapping[str, tuple[Any, Any]]) -> None:
        """Place objects (name -> (position (3,) m, quat_xyzw (4,))) at rest; unknown names are
        a RobotError naming the valid ones. Others stay where they are."""
        index = {n: i for i, n in enumerate(self.object_names)}
        d = self.data
        for name, (pos, quat) in poses.items():
            i = index.get(name)
            if i is None:
                raise RobotError(f"no object {name!r}; objects: {', '.join(self.object_names)}")
            a, v = int(self._obj_qadr[i]), int(self._obj_dadr[i])
            x, y, z, w = (float(c) for c in quat)
            d.qpos[a : a + 3] = [float(c) for c in pos]
            d.qpos[a + 3 : a + 7] = [w, x, y, z]
            d.qvel[v : v + 6] = 0.0
        mujoco.mj_forward(self.model, d)

    def state(self) -> dict[str, Any]:
        """The world's dynamic state as plain lists (what :meth:`restore` takes back)."""
        d = self.data
        return {
            "qpos": d.qpos.tolist(),
            "qvel": d.qvel.tolist(),
            "act": d.act.tolist(),
            "ctrl": d.ctrl.tolist(),
            "time": float(d.time),
            # the constraint solver starts from it: without it contacts resolve differently
            "qacc_warmstart": d.qacc_warmstart.tolist(),
            # which objects sleep (MuJoCo keeps it outside mj_getState's state): restored as
            # awake, a resting object settles anew and drifts ~0.4 mm from the live one
            "sleep": {k: getattr(d, k).tolist() for k in _SLEEP_ARRAYS},
            "sleep_counts": {k: int(getattr(d, k)) for k in _SLEEP_COUNTS},
        }

    def restore(self, state: Mapping[str, Any]) -> None:
        """Put the world back in a :meth:`state` (replay of a mid-session episode)."""
        d = self.data
        d.qpos[:] = state["qpos"]
        d.qvel[:] = state["qvel"]
        if d.act.size:
            d.act[:] = state["act"]
        d.ctrl[:] = state["ctrl"]
        d.time = state["time"]
        mujoco.mj_forward(self.model, d)
        warm = state.get("qacc_warmstart")
        if warm is not None:  # after mj_forward, which overwrites it
            d.qacc_warmstart[:] = warm
        sleep = state.get("sleep")
        if sleep is not None:  # after mj_forward too, which wakes every tree
            for k in _SLEEP_ARRAYS:
                getattr(d, k)[:] = sleep[k]
            for k, v in state.get("sleep_counts", {}).items():
                if k in _SLEEP_COUNTS:
                    setattr(d, k, int(v))

    def contacts(self) -> list[tuple[str, str]]:
        """Body-name pairs of the active contacts (for tests and diagnostics)."""
        m, d = self.model, self.data
        out = []
        for i in range(d.ncon):
            c = d.contact[i]
            b1 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[c.geom1])
            b2 = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, m.geom_bodyid[c.geom2])
            out.append((b1, b2))
        return out

    # -- cameras -------------------------------------------------------------------------

    def render(self, camera: str, width: int, height: int) -> NDArray[np.uint8]:
        """Offscreen RGB image from ``camera``, (height, width, 3) uint8 (visual geoms only).

        A renderer per (camera, size) is created on first use and kept. Call from one thread.
        """
        if camera not in self.camera_names:
            raise RobotError(f"no camera {camera!r}; cameras: {', '.join(self.camera_names)}")
        key = (camera, int(width), int(height))
        r = self._renderers.get(key)
        if r is None:
            if self._closed:
                raise RobotError("sim is closed")
            vis = self.model.vis.global_
            # The offscreen buffer must hold the largest image asked for.
            vis.offwidth = max(int(vis.offwidth), int(width))
            vis.offheight = max(int(vis.offheight), int(height))
            ensure_headless_gl()
            r = mujoco.Renderer(self.model, height=int(height), width=int(width))
            self._renderers[key] = r
        r.update_scene(self.data, camera=camera)
        img: NDArray[np.uint8] = r.render()
        return img

    def close(self) -> None:
        """Free the renderers (idempotent)."""
        self._closed = True
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
