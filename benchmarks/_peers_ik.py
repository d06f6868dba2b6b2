"""Bench-only: the robot loader and the peer IK solvers compared in benchmarks/ik.py.

* :func:`load_arm_model` -> (pinocchio model, arm specs, home q) from ``mirrorlimb.robots``.
* :class:`CasadiIpoptIK`: the xr_teleoperate formulation (both arms in one NLP), with forward
  kinematics built symbolically in CasADi from the Pinocchio model's joint placements and axes.
* :class:`PinkIK`: pin-pink differential IK (one QP per iteration, qpsolvers + daqp), iterated
  to convergence each tick.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pinocchio as pin

from mirrorlimb.control.ik import ArmTarget
from mirrorlimb.geometry import matrix_from_xyzw
from mirrorlimb.robots import load_robot
from mirrorlimb.robots.spec import ArmSpec


def load_arm_model(robot: str) -> tuple[pin.Model, list[ArmSpec], np.ndarray, str]:
    """(Pinocchio model, arm specs, home q, source) of ``robot`` from ``mirrorlimb.robots``."""
    r = load_robot(robot)
    return r.pin_model, list(r.arms), np.asarray(r.q_home_rad, dtype=np.float64), "robots"


# ---------------------------------------------------------------------------- CasADi / IPOPT


def _chain(model: pin.Model, arm: ArmSpec) -> list[int]:
    """Joint ids from the root to the EE frame's parent joint."""
    fid = model.getFrameId(arm.ee_frame)
    jid = int(model.frames[fid].parentJoint)
    out: list[int] = []
    while jid > 0:
        out.append(jid)
        jid = int(model.parents[jid])
    return out[::-1]


def _joint_axis(model: pin.Model, jid: int) -> np.ndarray:
    short = model.joints[jid].shortname()
    axes = {
        "JointModelRX": (1.0, 0.0, 0.0),
        "JointModelRY": (0.0, 1.0, 0.0),
        "JointModelRZ": (0.0, 0.0, 1.0),
    }
    if short in axes:
        return np.array(axes[short])
    if short == "JointModelRevoluteUnaligned":
        return np.asarray(model.joints[jid].extract().axis, dtype=np.float64)
    raise ValueError(f"joint {model.names[jid]} ({short}) is not a revolute joint")


def casadi_fk(model: pin.Model, arm: ArmSpec, q_sym: Any, q_const: np.ndarray) -> Any:
    """Symbolic 4x4 world pose of ``arm``'s EE frame; ``q_sym`` holds the arm's joints in order.

    Joints on the chain that are not arm joints are constants at ``q_const`` (model q).
    """
    import casadi as ca

    arm_jids = [model.getJointId(n) for n in arm.joint_names]
    T = ca.DM.eye(4)
    for jid in _chain(model, arm):
        M = model.jointPlacements[jid]
        T = T @ ca.DM(M.homogeneous)
        axis = _joint_axis(model, jid)
        if jid in arm_jids:
            angle = q_sym[arm_jids.index(jid)]
        else:
            angle = float(q_const[model.joints[jid].idx_q])
        c, s = ca.cos(angle), ca.sin(angle)
        x, y, z = (float(v) for v in axis)
        K = ca.DM([[0, -z, y], [z, 0, -x], [-y, x, 0]])
        R = ca.DM.eye(3) + s * K + (1 - c) * (K @ K)
        Tj = ca.vertcat(ca.horzcat(R, ca.DM.zeros(3, 1)), ca.DM([[0, 0, 0, 1]]))
        T = T @ Tj
    T = T @ ca.DM(model.frames[model.getFrameId(arm.ee_frame)].placement.homogeneous)
    return T


def _log3_sym(R: Any) -> Any:
    """Rotation vector of a symbolic 3x3 rotation (valid below pi, smooth at identity)."""
    import casadi as ca

    v = 0.5 * ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    s = ca.sqrt(ca.dot(v, v) + 1e-18)
    return ca.atan2(s, c) / s * v


class CasadiIpoptIK:
    """xr_teleoperate's formulation, both arms in one NLP over their joints (MX graph).

    cost = 50 |p - p_t|^2 + |log3(R R_t^T)|^2 + 0.02 |q|^2 + 0.1 |q - q_last|^2 (summed over
    arms), joint bounds; IPOPT warm started at ``q_last``.
    """

    def __init__(
        self,
        model: pin.Model,
        arms: Sequence[ArmSpec],
        q_const: np.ndarray,
        *,
        max_iter: int = 50,
        tol: float = 1e-6,
        expand: bool = False,
    ) -> None:
        import casadi as ca

        self.model = model
        self.arms = list(arms)
        self.q_idx = np.array(
            [model.joints[model.getJointId(n)].idx_q for a in self.arms for n in a.joint_names]
        )
        n = len(self.q_idx)
        # MX graph like casadi.Opti (what xr_teleoperate uses); expand=True turns it into SX.
        q_parts = [ca.MX.sym(f"q_{a.name}", len(a.joint_names)) for a in self.arms]
        q = ca.vertcat(*q_parts)
        p = ca.MX.sym("p", 12 * len(self.arms) + n)  # per arm: p_t (3) + R_t (9, row-major)
        cost = 0
        self._fk_funcs = []
        for k, arm in enumerate(self.arms):
            qa = q_parts[k]
            T = casadi_fk(model, arm, qa, q_const)
            self._fk_funcs.append(ca.Function(f"fk_{arm.name}", [qa], [T]))
            p_t = p[12 * k : 12 * k + 3]
            R_t = ca.reshape(p[12 * k + 3 : 12 * k + 12], 3, 3).T
            err_p = T[:3, 3] - p_t
            err_r = _log3_sym(T[:3, :3] @ R_t.T)
            cost = cost + 50.0 * ca.sumsqr(err_p) + ca.sumsqr(err_r)
        q_last = p[12 * len(self.arms) :]
        cost = cost + 0.02 * ca.sumsqr(q) + 0.1 * ca.sumsqr(q - q_last)
        opts = {
            "ipopt.print_level": 0,
            "ipopt.max_iter": max_iter,
            "ipopt.tol": tol,
            "print_time": False,
            "ipopt.sb": "yes",
            "expand": expand,
        }
        self.solver = ca.nlpsol("ik", "ipopt", {"x": q, "p": p, "f": cost}, opts)
        self.lbx = np.asarray(model.lowerPositionLimit)[self.q_idx]
        self.ubx = np.asarray(model.upperPositionLimit)[self.q_idx]
        self.p = np.zeros(12 * len(self.arms) + n)

    def fk(self, arm_index: int, q_arm: np.ndarray) -> np.ndarray:
        """Numeric 4x4 pose from the symbolic FK (for the startup check)."""
        return np.asarray(self._fk_funcs[arm_index](q_arm))

    def solve(self, q_warm: np.ndarray, targets: Mapping[str, ArmTarget]) -> np.ndarray:
        """Model q with the arms' joints replaced by the IPOPT solution."""
        for k, arm in enumerate(self.arms):
            t = targets[arm.name]
            self.p[12 * k : 12 * k + 3] = t.pos_m
            self.p[12 * k + 3 : 12 * k + 12] = matrix_from_xyzw(t.quat_xyzw).reshape(-1)
        x0 = q_warm[self.q_idx]
        self.p[12 * len(self.arms) :] = x0
        sol = self.solver(x0=x0, p=self.p, lbx=self.lbx, ubx=self.ubx)
        out = q_warm.copy()
        x = np.asarray(sol["x"]).reshape(-1)
        if np.all(np.isfinite(x)):
            out[self.q_idx] = x
        return out


# ---------------------------------------------------------------------------- Pink


class PinkIK:
    """pin-pink: FrameTask per wrist + PostureTask, ConfigurationLimit, daqp via qpsolvers.

    Each tick iterates solve_ik + integrate (step dt 1) until both wrists are within
    ``tol_m`` / ``tol_rad`` or ``max_iter`` QPs were solved.
    """

    def __init__(
        self,
        model: pin.Model,
        arms: Sequence[ArmSpec],
        q_home: np.ndarray,
        *,
        orientation_cost: float = 0.3,
        max_iter: int = 20,
        tol_m: float = 1e-4,
        tol_rad: float = 1e-3,
    ) -> None:
        import pink
        from pink.limits import ConfigurationLimit
        from pink.tasks import FrameTask, PostureTask

        self.pink = pink
        self.model = model
        self.data = model.createData()
        self.arms = list(arms)
        self.tasks = {
            a.name: FrameTask(a.ee_frame, position_cost=1.0, orientation_cost=orientation_cost)
            for a in self.arms
        }
        self.posture = PostureTask(cost=1e-3)
        self.posture.set_target(q_home)
        self.limits = [ConfigurationLimit(model)]
        self.max_iter = max_iter
        self.tol_m = tol_m
        self.tol_rad = tol_rad
        self.fids = [model.getFrameId(a.ee_frame) for a in self.arms]

    def solve(self, q_warm: np.ndarray, targets: Mapping[str, ArmTarget]) -> np.ndarray:
        cfg = self.pink.Configuration(self.model, self.data, q_warm.copy())
        goals = []
        for a in self.arms:
            t = targets[a.name]
            goal = pin.SE3(matrix_from_xyzw(t.quat_xyzw), np.asarray(t.pos_m))
            self.tasks[a.name].set_target(goal)
            goals.append(goal)
        tasks = [*self.tasks.values(), self.posture]
        for _ in range(self.max_iter):
            done = True
            for fid, goal in zip(self.fids, goals, strict=True):
                T = cfg.data.oMf[fid]
                if (
                    np.linalg.norm(T.translation - goal.translation) > self.tol_m
                    or np.linalg.norm(pin.log3(T.rotation @ goal.rotation.T)) > self.tol_rad
                ):
                    done = False
                    break
            if done:
                break
            v = self.pink.solve_ik(cfg, tasks, 1.0, solver="daqp", limits=self.limits)
            cfg.integrate_inplace(v, 1.0)
        return np.asarray(cfg.q).copy()


def rot_angle(R: np.ndarray) -> float:
    """Rotation angle (rad) of a 3x3 rotation."""
    return float(math.acos(max(-1.0, min(1.0, 0.5 * (np.trace(R) - 1.0)))))
