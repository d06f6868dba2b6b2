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
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack  # type: ignore[import-untyped]

from mirrorlimb.config import IkConfig
from mirrorlimb.errors import RobotError
from mirrorlimb.robot_spec import ArmSpec
from mirrorlimb.rotations import F64, matrix_from_xyzw, xyzw_from_matrix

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
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# At a converged tick, a posture step is still taken while it would move the arm by more than
# this (squared 2-norm, rad^2).
_POSTURE_SETTLED_RAD2 = 1e-8


def _dposv(H: F64, b: F64) -> F64:
    """Solve H x = b for a symmetric positive definite H (LAPACK, no checks); H is spoiled."""
    _, x, info = lapack.dposv(H, b, overwrite_a=1, overwrite_b=0)
    if info != 0:
        x = np.linalg.lstsq(H, b, rcond=None)[0]
    return np.asarray(x, dtype=np.float64)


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
        n = len(q_idx)
        if n == 0:
            raise RobotError(f"arm {spec.name}: no joints")
        self.n = n
        self.q_idx = np.asarray(q_idx, dtype=np.intp)
        self.v_idx = np.asarray(v_idx, dtype=np.intp)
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
        self.J = np.zeros((6, n))  # scratch for the rotation rows
        self.A = np.zeros((6, n))  # weighted error Jacobian
        self.Am = np.zeros((6, n))  # A with fixed (active) columns zeroed
        self.e = np.zeros(6)  # weighted error
        self.H = np.zeros((6, 6), order="F")  # LAPACK factorises it in place
        self.H_diag = self.H.reshape(-1, order="F")[::7]  # view of the diagonal
        self.rhs = np.zeros((6, 2), order="F")
        self.free = np.ones(n)
        self.fixed_dq = np.zeros(n)
        self.z = np.zeros(n)
        self.dq = np.zeros(n)
        self.q = np.zeros(n)
        self.best_q = np.zeros(n)
        self.tmp6 = np.zeros(6)
        self.tmpn = np.zeros(n)
        self.qn = np.zeros(n)
        self.M = np.eye(3)
        self.J_full = np.zeros((6, model.nv))
        self.z0 = np.zeros(n)
        self.over = np.zeros(n, dtype=bool)
        self.under = np.zeros(n, dtype=bool)
        self.hit = np.zeros(n, dtype=bool)
        # Recovery state across ticks.
        self.seed_cursor = 0
        self.exhausted = False
        self.exhausted_p = np.zeros(3)
        self.exhausted_R = np.eye(3)
        self.last_ok_q = self.rest.copy()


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
        self._w_rot = 0.0 if cfg.position_only else float(cfg.orientation_weight)
        self._q = np.zeros(model.nq)
        self._lo_model = np.asarray(model.lowerPositionLimit, dtype=np.float64).copy()
        self._hi_model = np.asarray(model.upperPositionLimit, dtype=np.float64).copy()

    @property
    def arm_names(self) -> tuple[str, ...]:
        """Names of the arms this solver handles, in construction order."""
        return tuple(self._arms)

    def arm_q_indices(self, arm: str) -> np.ndarray:
        """Indices into the model's q of ``arm``'s joints (shoulder to wrist), a copy."""
        return self._arms[arm].q_idx.copy()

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
        row weighting); exposed for tests and tools.
        """
        a = self._arms[arm]
        a.p_t[:] = target.pos_m
        a.R_t[:] = matrix_from_xyzw(np.asarray(target.quat_xyzw, dtype=np.float64))
        q = np.array(q_rad, dtype=np.float64)
        self._evaluate(a, q, 1.0)
        self._linearize(a, 1.0)
        return a.e.copy(), a.A.copy()

    # ------------------------------------------------------------------ internals

    def _evaluate(self, a: _Arm, q: F64, w_rot: float) -> tuple[float, float, float]:
        """Pose error at ``q`` into a.e (weighted); return (weighted cost, pos m, rot rad).

        Also leaves the frame Jacobian and ``R_t R^T`` for :meth:`_linearize`.
        """
        a.J_full = pin.computeFrameJacobian(self.model, self.data, q, a.frame_id, _LWA)
        oMf = self.data.oMf[a.frame_id]
        e = a.e
        np.subtract(oMf.translation, a.p_t, out=e[:3])
        np.matmul(a.R_t, oMf.rotation.T, out=a.M)  # R_t R^T
        r = pin.log3(a.M)
        ex, ey, ez = e[0], e[1], e[2]
        rx, ry, rz = r[0], r[1], r[2]
        pos2 = float(ex * ex + ey * ey + ez * ez)
        rot2 = float(rx * rx + ry * ry + rz * rz)
        np.multiply(r, -w_rot, out=e[3:])
        return pos2 + w_rot * w_rot * rot2, math.sqrt(pos2), math.sqrt(rot2)

    def _linearize(self, a: _Arm, w_rot: float) -> None:
        """a.A = weighted de/dq (6, n) at the last evaluated q: [J_lin ; Jlog3(R_t R^T) J_ang]."""
        A = a.A
        np.take(a.J_full, a.v_idx, axis=1, out=A)
        # e_rot = -log3(R_t R^T) moves by Jlog3(R_t R^T) J_ang dq
        np.matmul(pin.Jlog3(a.M), A[3:], out=a.J[3:])
        np.multiply(a.J[3:], w_rot, out=A[3:])

    def _converged(self, pos_err: float, rot_err: float) -> bool:
        # orientation_weight 0 means position only, whatever position_only says
        return pos_err <= self.cfg.tolerance_m and (
            self._w_rot == 0.0 or rot_err <= self.cfg.tolerance_rad
        )

    def _step(self, a: _Arm, q_arm: F64, cost: float, posture: bool) -> None:
        """One limit-aware damped step on ``q_arm`` (in place), inside the limits.

        Task: minimise |e + A dq|^2 + lambda |dq|^2 over the free joints; posture: the pull
        ``posture_weight (rest - q)`` minus its part in the row space of the free columns
        (the damped null-space projection, with the same factorisation). The step's 2-norm is
        capped at ``max_step_rad``. A joint whose step would cross a bound is fixed at the
        bound and the step is re-solved for the others (at most n times).
        """
        cfg = self.cfg
        lam = cfg.damping + cost
        if posture and cfg.posture_weight > 0.0:
            np.subtract(a.rest, q_arm, out=a.z0)
            a.z0 *= cfg.posture_weight
        else:
            a.z0.fill(0.0)
        z = a.z0  # first pass: every joint free
        Am = a.A
        dq = a.dq
        qn = a.qn
        rhs = a.rhs
        max2 = cfg.max_step_rad * cfg.max_step_rad
        for k in range(a.n + 1):
            np.matmul(Am, Am.T, out=a.H)
            a.H_diag += lam
            # rhs0: wanted change of e (-e) minus what the joints fixed at a bound already do.
            if k == 0:
                np.negative(a.e, out=rhs[:, 0])
            else:
                np.matmul(a.A, a.fixed_dq, out=a.tmp6)
                a.tmp6 += a.e
                np.negative(a.tmp6, out=rhs[:, 0])
            np.matmul(Am, z, out=rhs[:, 1])
            y = _dposv(a.H, rhs)
            np.subtract(y[:, 0], y[:, 1], out=a.tmp6)
            np.matmul(Am.T, a.tmp6, out=dq)
            dq += z
            if k > 0:
                dq += a.fixed_dq
            step2 = float(np.dot(dq, dq))
            if step2 > max2:
                dq *= math.sqrt(max2 / step2)
            np.add(q_arm, dq, out=qn)
            np.greater(qn, a.hi, out=a.over)
            np.less(qn, a.lo, out=a.under)
            np.logical_or(a.over, a.under, out=a.hit)
            if not a.hit.any():
                if k == 0:
                    q_arm[:] = qn  # inside the limits already
                    return
                break
            if k == 0:
                a.free.fill(1.0)
                a.fixed_dq.fill(0.0)
                Am = a.Am
                z = a.z
            a.free[a.hit] = 0.0
            np.subtract(a.hi, q_arm, out=a.tmpn)
            np.copyto(a.fixed_dq, a.tmpn, where=a.over)
            np.subtract(a.lo, q_arm, out=a.tmpn)
            np.copyto(a.fixed_dq, a.tmpn, where=a.under)
            np.multiply(a.A, a.free, out=Am)
            np.multiply(a.z0, a.free, out=z)
        # exact limits (the active set keeps qn inside up to rounding; the cap may not)
        np.maximum(qn, a.lo, out=qn)
        np.minimum(qn, a.hi, out=q_arm)

    def _descend(self, a: _Arm, q: F64, max_iter: int) -> tuple[bool, float, float, float, int]:
        """Iterate from ``q`` (model vector, arm part updated in place).

        Returns (converged, weighted cost, pos err, rot err, steps taken).
        """
        q_arm = a.q
        np.take(q, a.q_idx, out=q_arm)
        w = self._w_rot
        pw = self.cfg.posture_weight
        steps = 0
        cost, pos_err, rot_err = self._evaluate(a, q, w)
        while True:
            conv = self._converged(pos_err, rot_err)
            if steps >= max_iter:
                break
            if conv:
                # Converged: one more step only if the posture pull would still move the elbow.
                if steps > 0 or pw == 0.0:
                    break
                np.subtract(a.rest, q_arm, out=a.tmpn)
                if float(np.dot(a.tmpn, a.tmpn)) * pw * pw < _POSTURE_SETTLED_RAD2:
                    break
            self._linearize(a, w)
            self._step(a, q_arm, cost, posture=True)
            q[a.q_idx] = q_arm
            steps += 1
            cost, pos_err, rot_err = self._evaluate(a, q, w)
        return conv, cost, pos_err, rot_err, steps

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
            shoulder = self.data.oMi[a.first_jid].translation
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
