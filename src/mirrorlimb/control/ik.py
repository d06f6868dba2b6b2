"""Arm inverse kinematics on a Pinocchio model: both wrists per call, limit-aware, never NaN.

Each arm gets a 6-D wrist target (position in metres, orientation as ``quat_xyzw``, both in the
model's world frame). One call solves every targeted arm on the same configuration vector; arms
must not share joints, so each arm is an independent chain and is solved in turn.

Per arm and iteration (all quantities in the world frame):

* error ``e = [p - p_t ; log3(R R_t^T)]`` (3 + 3), with its exact Jacobian
  ``J_e = [J_lin ; Jlog3(R_t R^T) J_ang]`` built from Pinocchio's ``LOCAL_WORLD_ALIGNED`` frame
  Jacobian restricted to the arm's columns. Rotation rows are scaled by
  ``IkConfig.orientation_weight`` (metres per radian) and dropped in position-only mode.
* a Levenberg-Marquardt step with adaptive damping ``lambda = damping + |e_w|^2``
  (Sugihara's rule: strong damping far from the target or near singularities, almost
  Gauss-Newton close to it), plus a null-space posture step towards ``ArmSpec.rest_q_rad``.
* joint limits by an active set on the step: a joint whose step would cross its bound is fixed
  at the bound and the step is re-solved for the other joints, so a joint at a limit neither
  pushes into it nor stalls the others. The result is clipped to the limits exactly.

Recovery: when the warm start does not converge within ``max_iterations``, restart seeds are
tried: the ``restarts - 1`` entries of a fixed, seeded library of configurations (256 per arm,
spread over the joint ranges, wrist poses precomputed) whose wrist poses are nearest the target,
then the rest posture. They are run from a per-tick iteration budget
(``restart_budget_iterations``); seeds not reached this tick are continued on the next ticks, so
the time per tick stays bounded (about ``max_iterations + restart_budget_iterations`` steps per
arm at worst). A seed's solution is taken when it converges (or when it is far better than the
warm start). Once every seed has failed for a target, restarts pause until the target moves
3 cm or 0.3 rad on; targets beyond the arm's reach (farther from the first arm joint than the
sum of the link lengths) skip restarts, so an unreachable target costs only the warm-start
iterations each tick.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from mirrorlimb import carry
from mirrorlimb.config import IkConfig
from mirrorlimb.control import kernels
from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64, matrix_from_xyzw, xyzw_from_matrix
from mirrorlimb.robots.spec import ArmSpec

# Restarts resume for a target once it has moved this far from the one every seed failed on.
_REARM_POS_M = 0.03
_REARM_ROT_RAD = 0.3
# A restart seed that does not converge replaces the warm solution only if its weighted squared
# error is below this fraction of the warm one (avoid hopping between branches).
_RESTART_ACCEPT_RATIO = 0.25
# Restart seed library: this many fixed configurations per arm, inside the limits by a margin.
_SEED_LIBRARY = 256
_SEED_MARGIN = 0.05
_SEED_RNG = 20260613
_ik_descend = kernels.ik_descend
# At a converged tick, a posture step is still taken while it would move the arm by more than
# this (squared 2-norm, rad^2).
_POSTURE_SETTLED_RAD2 = 1e-8


class ArmTarget(NamedTuple):
    """A wrist target in the model's world frame: ``pos_m`` (3,), ``quat_xyzw`` (4,)."""

    pos_m: F64
    quat_xyzw: F64


class ArmSolution(NamedTuple):
    """What one arm's solve did.

    ``pos_err_m`` / ``rot_err_rad`` are the residuals at the returned configuration (rotation
    residual is reported even in position-only mode, where it is not minimised). ``iterations``
    counts every step taken this tick, restarts included. ``held`` means the target was not
    finite: the arm's joints were left as given and the residuals are ``inf``. ``solve_ns`` is
    this arm's share of the call (perf_counter_ns).
    """

    converged: bool
    pos_err_m: float
    rot_err_rad: float
    iterations: int
    restarted: bool
    held: bool
    solve_ns: int


class IkResult(NamedTuple):
    """``q_rad`` (model nq,) with only targeted arms changed; ``arms`` per targeted arm name."""

    q_rad: F64
    arms: dict[str, ArmSolution]
    solve_ns: int


class _Arm:
    """One arm's indices, limits, seeds, scratch buffers and recovery state."""

    def __init__(self, model: pin.Model, spec: ArmSpec, cfg: IkConfig) -> None:
        self.name = spec.name
        if not model.existFrame(spec.ee_frame):
            raise RobotError(f"arm {spec.name}: frame {spec.ee_frame!r} is not in the model")
        self.frame_id = int(model.getFrameId(spec.ee_frame))
        q_idx: list[int] = []
        v_idx: list[int] = []
        joint_ids: list[int] = []
        for jn in spec.joint_names:
            if not model.existJointName(jn):
                raise RobotError(f"arm {spec.name}: joint {jn!r} is not in the model")
            jid = model.getJointId(jn)
            joint = model.joints[jid]
            if joint.nq != 1 or joint.nv != 1:
                raise RobotError(
                    f"arm {spec.name}: joint {jn!r} has nq={joint.nq}, nv={joint.nv}; "
                    "only 1-DoF (revolute/prismatic) arm joints are supported"
                )
            q_idx.append(joint.idx_q)
            v_idx.append(joint.idx_v)
            joint_ids.append(int(jid))
        n = len(q_idx)
        if n == 0:
            raise RobotError(f"arm {spec.name}: no joints")
        self.n = n
        self.q_idx = np.asarray(q_idx, dtype=np.intp)
        self.v_idx = np.asarray(v_idx, dtype=np.intp)
        # The compiled descent's tables: the model's joints, Jacobian columns for this arm's.
        self.chain, self.topo, self.tips = kernels.chain_from_model(
            model, (self.frame_id,), {jid: k for k, jid in enumerate(joint_ids)}
        )
        self.lo = np.asarray(model.lowerPositionLimit, dtype=np.float64)[self.q_idx].copy()
        self.hi = np.asarray(model.upperPositionLimit, dtype=np.float64)[self.q_idx].copy()
        if not (np.all(np.isfinite(self.lo)) and np.all(np.isfinite(self.hi))):
            raise RobotError(f"arm {spec.name}: every arm joint needs finite position limits")
        if np.any(self.lo > self.hi):
            raise RobotError(f"arm {spec.name}: a lower joint limit exceeds its upper limit")
        rest = spec.rest_q_rad if spec.rest_q_rad.size == n else np.zeros(n)
        self.rest = np.clip(np.asarray(rest, dtype=np.float64), self.lo, self.hi)

        # Seed library: fixed seeded configurations spread over the joint ranges; their wrist
        # poses are filled in by ArmIK (needs the model's data). Restarts try the rest posture
        # and the library entries whose wrist pose is nearest the target.
        rng = np.random.default_rng(_SEED_RNG)
        span = self.hi - self.lo
        self.lib_q = rng.uniform(
            self.lo + _SEED_MARGIN * span, self.hi - _SEED_MARGIN * span, (_SEED_LIBRARY, n)
        )
        self.lib_p = np.zeros((_SEED_LIBRARY, 3))
        self.lib_R = np.zeros((_SEED_LIBRARY, 3, 3))
        self.seeds = np.zeros((max(cfg.restarts, 1), n))

        # Reach bound: distance along the chain from the first arm joint to the EE frame.
        first_jid = model.getJointId(spec.joint_names[0])
        self.first_jid = int(first_jid)
        reach = float(np.linalg.norm(model.frames[self.frame_id].placement.translation))
        jid = int(model.frames[self.frame_id].parentJoint)
        while jid != first_jid and jid > 0:
            reach += float(np.linalg.norm(model.jointPlacements[jid].translation))
            jid = int(model.parents[jid])
        if jid != first_jid:
            raise RobotError(
                f"arm {spec.name}: frame {spec.ee_frame!r} is not below joint "
                f"{spec.joint_names[0]!r}"
            )
        self.reach_m = reach

        # Scratch (allocated once).
        self.p_t = np.zeros(3)
        self.R_t = np.eye(3)
        self.e = np.zeros(6)
        self.A = np.zeros((6, n))
        self.best_q = np.zeros(n)
        self.tmpn = np.zeros(n)
        # Recovery state across ticks.
        self.seed_cursor = 0
        self.exhausted = False
        self.exhausted_p = np.zeros(3)
        self.exhausted_R = np.eye(3)
        self.last_ok_q = self.rest.copy()

    #: the recovery state that carries across solves (see :mod:`mirrorlimb.carry`)
    CARRIED = ("seed_cursor", "exhausted", "exhausted_p", "exhausted_R", "last_ok_q", "seeds")


class ArmIK:
    """Wrist IK for one or two arms of a Pinocchio model.

    ``model`` is any Pinocchio model holding the arms' joints (typically fixed base, legs and
    waist locked); ``arms`` name each arm's joints and end-effector frame. Buffers are allocated
    here; :meth:`solve` then runs without growing memory.
    """

    def __init__(self, model: pin.Model, arms: Sequence[ArmSpec], cfg: IkConfig) -> None:
        if len(arms) == 0:
            raise RobotError("ArmIK needs at least one arm")
        self.model = model
        self.data = model.createData()
        self.cfg = cfg
        self._arms: dict[str, _Arm] = {}
        used: set[int] = set()
        for spec in arms:
            if spec.name in self._arms:
                raise RobotError(f"arm {spec.name!r} given twice")
            arm = _Arm(model, spec, cfg)
            overlap = used.intersection(int(i) for i in arm.q_idx)
            if overlap:
                raise RobotError(f"arm {spec.name!r} shares joints with another arm")
            used.update(int(i) for i in arm.q_idx)
            self._arms[spec.name] = arm
        q_ref = np.clip(pin.neutral(model), model.lowerPositionLimit, model.upperPositionLimit)
        for arm in self._arms.values():
            q_lib = q_ref.copy()
            for k in range(_SEED_LIBRARY):
                q_lib[arm.q_idx] = arm.lib_q[k]
                pin.forwardKinematics(model, self.data, q_lib)
                oMf = pin.updateFramePlacement(model, self.data, arm.frame_id)
                arm.lib_p[k] = oMf.translation
                arm.lib_R[k] = oMf.rotation
        self._w_rot = float(cfg.orientation_weight)  # 0: position only
        self._posture_weight = float(cfg.posture_weight)
        self._damping = float(cfg.damping)
        self._max_step = float(cfg.max_step_rad)
        self._tol_m = float(cfg.tolerance_m)
        self._tol_rad = float(cfg.tolerance_rad)
        self._q = np.zeros(model.nq)
        self._lo_model = np.asarray(model.lowerPositionLimit, dtype=np.float64).copy()
        self._hi_model = np.asarray(model.upperPositionLimit, dtype=np.float64).copy()
        # the joints' world poses as the last descent left them (kernels scratch)
        self._rot = np.zeros((model.njoints - 1, 3, 3))
        self._stats = np.zeros(4)  # ik_descend's (converged, cost, pos err, rot err)
        self._pos = np.zeros((model.njoints - 1, 3))
        # Compile (or load) the descent for exactly these argument types now, not in a tick.
        for arm in self._arms.values():
            q_try = q_ref.copy()
            arm.p_t[:] = arm.lib_p[0]
            arm.R_t[:] = arm.lib_R[0]
            self._descend(arm, q_try, 1)

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Names of the arms this solver handles, in construction order."""
        return tuple(self._arms)

    def arm_q_indices(self, arm: str) -> np.ndarray:
        """Indices into the model's q of ``arm``'s joints (shoulder to wrist), a copy."""
        return self._arms[arm].q_idx.copy()

    def carry_state(self) -> dict[str, Any]:
        """Per arm, the restart memory the next solve depends on besides its warm start
        (the seed order and cursor, whether restarts pause, the last good solution)."""
        return {name: carry.capture(a, _Arm.CARRIED) for name, a in self._arms.items()}

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        """Put back a :meth:`carry_state` (replay of an episode started mid-session)."""
        for name, a in self._arms.items():
            carry.apply(a, _Arm.CARRIED, state.get(name, {}), f"the {name} arm's IK")

    # ------------------------------------------------------------------ public API

    def solve(self, q_warm_rad: np.ndarray, targets: Mapping[str, ArmTarget | None]) -> IkResult:
        """Solve every arm that has a target, warm started from ``q_warm_rad`` (model nq,).

        Arms whose target is ``None`` or absent keep their joints and are not reported. A
        target with a non-finite value or a zero quaternion holds the arm (``held``). Unknown
        arm names raise :class:`RobotError`.
        """
        t0 = time.perf_counter_ns()
        q_in = np.asarray(q_warm_rad, dtype=np.float64)
        if q_in.shape != (self.model.nq,):
            raise RobotError(f"q_warm_rad has shape {q_in.shape}, expected ({self.model.nq},)")
        q = self._q
        q[:] = q_in
        sols: dict[str, ArmSolution] = {}
        for name, target in targets.items():
            arm = self._arms.get(name)
            if arm is None:
                raise RobotError(f"unknown arm {name!r}; this solver has {self.arm_names}")
            if target is None:
                continue
            sols[name] = self._solve_arm(arm, q, target, time.perf_counter_ns())
        # Joints of other arms / non-arm joints pass through, made finite for pinocchio callers.
        out = q.copy()
        if not math.isfinite(float(out.sum())):
            bad = ~np.isfinite(out)
            out[bad] = np.clip(0.0, self._lo_model[bad], self._hi_model[bad])
        return IkResult(q_rad=out, arms=sols, solve_ns=time.perf_counter_ns() - t0)

    def fk(self, q_rad: np.ndarray, arm: str) -> tuple[F64, F64]:
        """World pose of ``arm``'s end-effector frame: ``pos_m`` (3,), ``quat_xyzw`` (4,)."""
        a = self._arms[arm]
        pin.forwardKinematics(self.model, self.data, np.asarray(q_rad, dtype=np.float64))
        oMf = pin.updateFramePlacement(self.model, self.data, a.frame_id)
        return np.array(oMf.translation), xyzw_from_matrix(np.array(oMf.rotation))

    def error_and_jacobian(self, q_rad: np.ndarray, arm: str, target: ArmTarget) -> tuple[F64, F64]:
        """Unweighted error ``e`` (6,) = [p - p_t (m); log3(R R_t^T) (rad)] and de/dq (6, n).

        Columns follow the arm's joint order. This is what each iteration linearises (before
        row weighting); exposed for tests and tools. Raises ``RobotError`` for an unknown arm
        or wrong shapes (the compiled kernel does not check bounds).
        """
        a = self._arms.get(arm)
        if a is None:
            raise RobotError(f"unknown arm {arm!r}; this solver has {self.arm_names}")
        p_t = np.array(target.pos_m, dtype=np.float64)
        quat = np.asarray(target.quat_xyzw, dtype=np.float64)
        q = np.array(q_rad, dtype=np.float64)
        if q.shape != (self.model.nq,) or p_t.shape != (3,) or quat.shape != (4,):
            raise RobotError(
                f"need q ({self.model.nq},), pos (3,) and quat (4,); got {q.shape}, "
                f"{p_t.shape}, {quat.shape}"
            )
        R_t = matrix_from_xyzw(quat)
        kernels.pose_error(
            q, p_t, R_t, a.chain, a.topo, a.tips, 1.0, a.e, a.A, self._rot, self._pos
        )
        return a.e.copy(), a.A.copy()

    # ------------------------------------------------------------------ internals

    def _descend(self, a: _Arm, q: F64, max_iter: int) -> tuple[bool, float, float, float, int]:
        """Iterate from ``q`` (model vector, arm part updated in place; compiled:
        :func:`mirrorlimb.control.kernels.ik_descend`).

        Per step: error ``e = [p - p_t ; -w log3(R_t R^T)]`` and its Jacobian, a damped
        (``damping + |e|^2``) least-squares step over the free joints with the posture pull in
        the null space, a joint whose step would cross a bound fixed at it and the step
        re-solved. Returns (converged, weighted cost, pos err, rot err, steps taken).
        """
        stats = self._stats
        steps = _ik_descend(
            q,
            a.q_idx,
            a.lo,
            a.hi,
            a.rest,
            a.p_t,
            a.R_t,
            a.chain,
            a.topo,
            a.tips,
            self._w_rot,
            self._posture_weight,
            self._damping,
            self._max_step,
            self._tol_m,
            self._tol_rad,
            _POSTURE_SETTLED_RAD2,
            max_iter,
            self._rot,
            self._pos,
            stats,
        )
        return bool(stats[0] != 0.0), float(stats[1]), float(stats[2]), float(stats[3]), int(steps)

    def _set_target(self, a: _Arm, target: ArmTarget) -> bool:
        """Load the target into a's buffers; False when it is not finite / not a rotation."""
        pos = target.pos_m
        quat = target.quat_xyzw
        if len(pos) != 3 or len(quat) != 4:
            return False
        x, y, z, w = float(quat[0]), float(quat[1]), float(quat[2]), float(quat[3])
        px, py, pz = float(pos[0]), float(pos[1]), float(pos[2])
        # One sum catches NaN and inf (inf - inf is NaN).
        if not math.isfinite(x + y + z + w + px + py + pz):
            return False
        n2 = x * x + y * y + z * z + w * w
        if not n2 > 1e-12:
            return False
        a.p_t[0], a.p_t[1], a.p_t[2] = px, py, pz
        s = 2.0 / n2
        R = a.R_t
        R[0, 0] = 1.0 - s * (y * y + z * z)
        R[0, 1] = s * (x * y - z * w)
        R[0, 2] = s * (x * z + y * w)
        R[1, 0] = s * (x * y + z * w)
        R[1, 1] = 1.0 - s * (x * x + z * z)
        R[1, 2] = s * (y * z - x * w)
        R[2, 0] = s * (x * z - y * w)
        R[2, 1] = s * (y * z + x * w)
        R[2, 2] = 1.0 - s * (x * x + y * y)
        return True

    def _solve_arm(self, a: _Arm, q: F64, target: ArmTarget, t0_ns: int) -> ArmSolution:
        cfg = self.cfg
        inf = math.inf
        if not self._set_target(a, target):
            # Hold: keep the given joints if finite, else the last good solution.
            cur = q[a.q_idx]
            if not np.all(np.isfinite(cur)):
                q[a.q_idx] = a.last_ok_q
            return ArmSolution(False, inf, inf, 0, False, True, time.perf_counter_ns() - t0_ns)
        cur = a.tmpn
        np.take(q, a.q_idx, out=cur)
        if not math.isfinite(float(cur.sum())):
            cur[:] = a.last_ok_q
        np.maximum(cur, a.lo, out=cur)
        np.minimum(cur, a.hi, out=cur)
        q[a.q_idx] = cur

        conv, cost, pos_err, rot_err, steps = self._descend(a, q, cfg.max_iterations)
        restarted = False
        if not conv and cfg.restarts > 0 and cfg.restart_budget_iterations > 0:
            if a.exhausted:
                moved = float(np.linalg.norm(a.p_t - a.exhausted_p))
                turned = float(np.linalg.norm(pin.log3(a.R_t @ a.exhausted_R.T)))
                if moved > _REARM_POS_M or turned > _REARM_ROT_RAD:
                    a.exhausted = False
            shoulder = self._pos[a.first_jid - 1]  # where the last descent put it
            out_of_reach = float(np.linalg.norm(a.p_t - shoulder)) > a.reach_m
            if not a.exhausted and not out_of_reach:
                res, used = self._restart(a, q, cost)
                steps += used
                if res is not None:
                    conv, cost, pos_err, rot_err = res
                    restarted = True
        else:
            if conv:
                a.exhausted = False
                a.seed_cursor = 0
        if conv:
            np.take(q, a.q_idx, out=a.last_ok_q)
        dt_ns = time.perf_counter_ns() - t0_ns
        return ArmSolution(conv, pos_err, rot_err, steps, restarted, False, dt_ns)

    def _order_seeds(self, a: _Arm) -> None:
        """a.seeds = library entries with wrist poses nearest the target, then rest last."""
        k = self.cfg.restarts
        d = np.sum((a.lib_p - a.p_t) ** 2, axis=1)
        if self._w_rot > 0.0:
            # 2 (1 - cos angle) ~ angle^2 for the rotation from the entry to the target
            tr = np.einsum("kij,ij->k", a.lib_R, a.R_t)
            d += self._w_rot**2 * (3.0 - tr)
        n_lib = k - 1
        if n_lib > 0:
            near = np.argpartition(d, n_lib)[:n_lib]
            near = near[np.argsort(d[near])]
            a.seeds[:n_lib] = a.lib_q[near]
        a.seeds[k - 1] = a.rest

    def _restart(
        self, a: _Arm, q: F64, warm_cost: float
    ) -> tuple[tuple[bool, float, float, float] | None, int]:
        """Try seeds from ``a.seed_cursor`` within the budget; q holds the warm solution.

        Returns (accepted seed's (converged, cost, pos err, rot err) or None, steps used);
        q holds the accepted seed's solution, or the warm one again when None.
        """
        cfg = self.cfg
        warm_q = a.best_q
        warm_q[:] = q[a.q_idx]
        budget = cfg.restart_budget_iterations
        used = 0
        best: tuple[bool, float, float, float] | None = None
        best_cost = warm_cost * _RESTART_ACCEPT_RATIO
        best_seed_q = np.empty(a.n)
        if a.seed_cursor == 0:
            self._order_seeds(a)
        while used < budget:
            k = a.seed_cursor
            q[a.q_idx] = a.seeds[k]
            it = min(cfg.max_iterations, budget - used)
            conv, cost, pos_err, rot_err, steps = self._descend(a, q, it)
            used += max(steps, 1)
            a.seed_cursor = (k + 1) % cfg.restarts
            if conv:
                a.seed_cursor = 0
                a.exhausted = False
                return (conv, cost, pos_err, rot_err), used
            if cost < best_cost:
                best_cost = cost
                best = (conv, cost, pos_err, rot_err)
                best_seed_q[:] = q[a.q_idx]
            if a.seed_cursor == 0:
                # Every seed tried for this target without success: pause restarts.
                a.exhausted = True
                a.exhausted_p[:] = a.p_t
                a.exhausted_R[:] = a.R_t
                break
        if best is not None:
            q[a.q_idx] = best_seed_q
            return best, used
        q[a.q_idx] = warm_q
        return None, used
