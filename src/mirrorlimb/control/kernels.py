"""Compiled inner loops: the hand retargeter's solve and the arm IK's descent (numba).

A hand's fingers are a few short chains of 1-DoF joints and an arm is one chain of seven; each
optimiser needs the tip poses and their Jacobians a few times per solve. Pinocchio computes those
in microseconds, but each call, and each numpy operation of the step around it, costs about as
much again in Python: per hand or arm and tick the loops were ~90 % interpreter glue. Here the
kinematics and the iterations are compiled by numba; the callers
(:mod:`mirrorlimb.control.retarget`, :mod:`mirrorlimb.control.ik`) keep the set-up, the seeds
and the restart logic.

The chain is read out of the Pinocchio model (:func:`chain_from_model`): each joint's parent,
placement, axis and kind (revolute or prismatic). The kinematics follow Pinocchio's
conventions exactly (``oMi[j] = oMi[parent] * jointPlacement[j] * M_joint(q)``; Jacobians
``LOCAL_WORLD_ALIGNED`` at the tip frame), and the tests check them against Pinocchio itself.

Compiled on first use (~10 s) and cached on disk (numba's cache: next to this file, else in the
user's cache directory; well under a second to load). The retargeter and the IK make their
first call when they are built, with the very argument types of the control loop, so no tick
ever waits for the compiler.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np
import pinocchio as pin

from mirrorlimb import geometry
from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64

log = logging.getLogger(__name__)

try:
    import numba
except ImportError as exc:  # pragma: no cover - a declared dependency
    raise ImportError("mirrorlimb needs numba (pip install numba)") from exc

MAX_STEP_RAD = 0.5  # trust region: no joint moves more than this in one iteration
LAMBDA_MIN = 1e-12
LAMBDA_MAX = 1e3
COST_REL_TOL = 1e-4  # relative cost decrease below which the optimiser stops
COST_DONE = 0.5 * 5e-5**2  # cost of a 50 um tip error: nothing left to gain

REVOLUTE = 0
PRISMATIC = 1

# Columns of the float chain table: placement rotation (row-major), translation, axis, kind.
_ROT, _POS, _AXIS, _KIND = slice(0, 9), slice(9, 12), slice(12, 15), 15
CHAIN_COLS = 16
# Columns of the tip table: kernel joint index, offset (3), rotation (row-major, 9).
TIP_COLS = 13

_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


def chain_from_model(
    model: pin.Model,
    tip_frame_ids: tuple[int, ...],
    columns: dict[int, int] | None = None,
) -> tuple[F64, np.ndarray[Any, np.dtype[np.int64]], F64]:
    """The kernels' description of ``model``'s joints and the tips in ``tip_frame_ids``.

    Returns ``chain`` (nj, 16) floats (placement rotation row-major, translation, joint axis,
    kind), ``topo`` (nj, 3) ints (parent kernel index or -1 for the model's root, index in q,
    Jacobian column or -1 for none), and ``tips`` (k, 13) floats (kernel index of the tip's
    joint, the tip frame's placement in that joint's frame: translation, rotation row-major).
    Kernel joint ``i`` is Pinocchio joint ``i + 1``. ``columns`` maps Pinocchio joint ids to
    Jacobian columns (joints not in it get none); by default a joint's column is its q index.
    Raises ``RobotError`` for a joint the kernels do not know (only 1-DoF revolute and
    prismatic joints) or a tip frame that no joint moves.
    """
    nj = model.njoints - 1
    chain = np.zeros((nj, CHAIN_COLS))
    topo = np.zeros((nj, 3), dtype=np.int64)
    for j in range(1, model.njoints):
        jm = model.joints[j]
        name = jm.shortname()
        if name in ("JointModelRX", "JointModelRY", "JointModelRZ"):
            kind, axis = REVOLUTE, _AXES[name[-1]]
        elif name in ("JointModelPX", "JointModelPY", "JointModelPZ"):
            kind, axis = PRISMATIC, _AXES[name[-1]]
        elif name == "JointModelRevoluteUnaligned":
            kind, axis = REVOLUTE, tuple(np.asarray(jm.extract().axis, dtype=float))
        elif name == "JointModelPrismaticUnaligned":
            kind, axis = PRISMATIC, tuple(np.asarray(jm.extract().axis, dtype=float))
        else:
            raise RobotError(
                f"joint {model.names[j]!r} is a {name}; the kinematics kernels support 1-DoF"
                " revolute and prismatic joints"
            )
        a = np.asarray(axis, dtype=float)
        a = a / np.linalg.norm(a)
        M = model.jointPlacements[j]
        chain[j - 1, _ROT] = np.asarray(M.rotation).reshape(9)
        chain[j - 1, _POS] = np.asarray(M.translation)
        chain[j - 1, _AXIS] = a
        chain[j - 1, _KIND] = kind
        topo[j - 1, 0] = int(model.parents[j]) - 1
        topo[j - 1, 1] = int(model.idx_qs[j])
        if columns is None:
            topo[j - 1, 2] = int(model.idx_qs[j])
        else:
            topo[j - 1, 2] = columns.get(j, -1)
    tips = np.zeros((len(tip_frame_ids), TIP_COLS))
    for k, fid in enumerate(tip_frame_ids):
        frame = model.frames[fid]
        if int(frame.parentJoint) == 0:
            raise RobotError(f"tip frame {frame.name!r} is not moved by any joint")
        tips[k, 0] = int(frame.parentJoint) - 1
        tips[k, 1:4] = np.asarray(frame.placement.translation)
        tips[k, 4:13] = np.asarray(frame.placement.rotation).reshape(9)
    return chain, topo, tips


def _jit(fn: Any) -> Any:
    try:
        return numba.njit(cache=True, nogil=False)(fn)
    except RuntimeError as exc:  # no writable cache location: compile per process
        log.info("numba cache unavailable (%s); compiling per process", exc)
        return numba.njit(cache=False, nogil=False)(fn)


def _drop_stale_cache() -> None:
    """Numba's disk cache is keyed on each function's own file (this one), but the kernels
    also compile code from geometry.py and hand_topology.py: when those change, the cached
    kernels here are dropped so they are compiled anew (a stamp of their sources is kept)."""
    import hashlib
    from pathlib import Path

    import mirrorlimb.wire.hand_topology as topology

    digest = hashlib.sha256()
    for mod in (geometry, topology):
        digest.update(Path(str(mod.__file__)).read_bytes())
    cache = Path(__file__).with_name("__pycache__")
    stamp = cache / f"kernels.deps-{digest.hexdigest()[:16]}"
    if stamp.exists() or not cache.is_dir():
        return
    try:
        for old in cache.glob("kernels.*"):
            old.unlink()
        stamp.touch()
    except OSError:  # a read-only install: its sources do not change either
        pass


_drop_stale_cache()

# The scalar quaternion maths of mirrorlimb.geometry, compiled from that very source: every
# helper becomes callable from compiled code, and the kernels call the two they need.
for _helper in geometry.SCALAR_HELPERS:
    numba.extending.register_jitable(_helper)
_rotvec_t = _jit(geometry.rotvec_from_tuple_xyzw)
_scaled_matrix_t = _jit(geometry.scaled_matrix_tuple_from_xyzw)


@_jit
def _kinematics(q, chain, topo, tips, tip_pos, jac, rot, pos):  # type: ignore[no-untyped-def]
    """Tip positions (k, 3) and Jacobians (k*6, n) at ``q`` into ``tip_pos`` and ``jac``.

    ``jac`` rows 0 .. 3k-1 are the tips' linear Jacobians (tip by tip), rows 3k .. 6k-1 their
    angular ones (the world axes of the tip's revolute joints); column ``topo[j, 2]`` per
    joint. ``rot`` (nj, 3, 3) and ``pos`` (nj, 3) receive each joint's world pose.
    """
    nj = chain.shape[0]
    for j in range(nj):
        # local placement, then the joint's own motion
        c = chain[j]
        parent = topo[j, 0]
        qj = q[topo[j, 1]]
        ax, ay, az = c[12], c[13], c[14]
        # L = placement rotation (row-major in c[0:9]); R_local = L @ exp(axis q) for revolute
        if c[15] == 0.0:
            s = math.sin(qj)
            co = math.cos(qj)
            t = 1.0 - co
            e00 = co + ax * ax * t
            e01 = ax * ay * t - az * s
            e02 = ax * az * t + ay * s
            e10 = ay * ax * t + az * s
            e11 = co + ay * ay * t
            e12 = ay * az * t - ax * s
            e20 = az * ax * t - ay * s
            e21 = az * ay * t + ax * s
            e22 = co + az * az * t
            l00 = c[0] * e00 + c[1] * e10 + c[2] * e20
            l01 = c[0] * e01 + c[1] * e11 + c[2] * e21
            l02 = c[0] * e02 + c[1] * e12 + c[2] * e22
            l10 = c[3] * e00 + c[4] * e10 + c[5] * e20
            l11 = c[3] * e01 + c[4] * e11 + c[5] * e21
            l12 = c[3] * e02 + c[4] * e12 + c[5] * e22
            l20 = c[6] * e00 + c[7] * e10 + c[8] * e20
            l21 = c[6] * e01 + c[7] * e11 + c[8] * e21
            l22 = c[6] * e02 + c[7] * e12 + c[8] * e22
            tx, ty, tz = c[9], c[10], c[11]
        else:
            l00, l01, l02 = c[0], c[1], c[2]
            l10, l11, l12 = c[3], c[4], c[5]
            l20, l21, l22 = c[6], c[7], c[8]
            # translation: placement + (placement rotation) axis q
            tx = c[9] + (c[0] * ax + c[1] * ay + c[2] * az) * qj
            ty = c[10] + (c[3] * ax + c[4] * ay + c[5] * az) * qj
            tz = c[11] + (c[6] * ax + c[7] * ay + c[8] * az) * qj
        if parent < 0:
            rot[j, 0, 0], rot[j, 0, 1], rot[j, 0, 2] = l00, l01, l02
            rot[j, 1, 0], rot[j, 1, 1], rot[j, 1, 2] = l10, l11, l12
            rot[j, 2, 0], rot[j, 2, 1], rot[j, 2, 2] = l20, l21, l22
            pos[j, 0], pos[j, 1], pos[j, 2] = tx, ty, tz
        else:
            P = rot[parent]
            for r in range(3):
                p0, p1, p2 = P[r, 0], P[r, 1], P[r, 2]
                rot[j, r, 0] = p0 * l00 + p1 * l10 + p2 * l20
                rot[j, r, 1] = p0 * l01 + p1 * l11 + p2 * l21
                rot[j, r, 2] = p0 * l02 + p1 * l12 + p2 * l22
                pos[j, r] = pos[parent, r] + p0 * tx + p1 * ty + p2 * tz
    nt = tips.shape[0]
    jac[:, :] = 0.0
    for k in range(nt):
        j = int(tips[k, 0])
        R = rot[j]
        ox, oy, oz = tips[k, 1], tips[k, 2], tips[k, 3]
        px = pos[j, 0] + R[0, 0] * ox + R[0, 1] * oy + R[0, 2] * oz
        py = pos[j, 1] + R[1, 0] * ox + R[1, 1] * oy + R[1, 2] * oz
        pz = pos[j, 2] + R[2, 0] * ox + R[2, 1] * oy + R[2, 2] * oz
        tip_pos[k, 0], tip_pos[k, 1], tip_pos[k, 2] = px, py, pz
        lin = 3 * k
        ang = 3 * nt + 3 * k
        while j >= 0:
            c = chain[j]
            R = rot[j]
            ax, ay, az = c[12], c[13], c[14]
            # world axis = R_j axis (a rotation about the axis leaves it in place)
            wx = R[0, 0] * ax + R[0, 1] * ay + R[0, 2] * az
            wy = R[1, 0] * ax + R[1, 1] * ay + R[1, 2] * az
            wz = R[2, 0] * ax + R[2, 1] * ay + R[2, 2] * az
            col = topo[j, 2]
            if col < 0:
                pass
            elif c[15] == 0.0:
                dx, dy, dz = px - pos[j, 0], py - pos[j, 1], pz - pos[j, 2]
                jac[lin, col] = wy * dz - wz * dy
                jac[lin + 1, col] = wz * dx - wx * dz
                jac[lin + 2, col] = wx * dy - wy * dx
                jac[ang, col] = wx
                jac[ang + 1, col] = wy
                jac[ang + 2, col] = wz
            else:
                jac[lin, col] = wx
                jac[lin + 1, col] = wy
                jac[lin + 2, col] = wz
            j = topo[j, 0]


@_jit
def _cost(tip_pos, targets, W, b, c0, e, we):  # type: ignore[no-untyped-def]
    """e = tips - targets (flattened), we = W e + b; returns 0.5 e'We + b'e + c0."""
    m = e.shape[0]
    nt = tip_pos.shape[0]
    for k in range(nt):
        for a in range(3):
            e[3 * k + a] = tip_pos[k, a] - targets[k, a]
    cost = c0
    for r in range(m):
        acc = 0.0
        for c in range(m):
            acc += W[r, c] * e[c]
        cost += e[r] * (0.5 * acc + b[r])
        we[r] = acc + b[r]
    return cost


@_jit
def _cholesky(A, L):  # type: ignore[no-untyped-def]
    """Lower Cholesky factor of A into L; False if A is not (numerically) positive definite."""
    n = A.shape[0]
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        L[j, j] = d
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@_jit
def _cho_solve(L, rhs, x):  # type: ignore[no-untyped-def]
    n = L.shape[0]
    for i in range(n):
        s = rhs[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@_jit
def solve(  # type: ignore[no-untyped-def]
    q, lo, hi, targets, W, b, c0, chain, topo, tips, max_iterations, damping, step_tol, err_out
):
    """Projected Levenberg-Marquardt on the tip cost from ``q``; returns (cost, iterations).

    Cost ``0.5 e'We + b'e + c0`` with ``e`` the tips minus ``targets`` (k, 3), flattened.
    Newton's Hessian: Gauss-Newton plus the tips' second derivatives weighted by the residual
    (``d2 p / dq_i dq_j = a_i x J_j`` for joint ``i`` upstream of ``j``, i.e. ``i <= j`` in
    q order; out-of-reach targets leave centimetres of residual, where Gauss-Newton alone
    overshoots). Joints at a bound that the descent direction pushes further out are taken out
    of the step; steps are clipped to the bounds and to ``MAX_STEP_RAD``. Stops when the cost is
    below ``COST_DONE``, when a step moves no joint by ``step_tol``, when the cost stalls, or
    when the quadratic model is accurate and predicts no further useful step. ``q`` is
    updated in place; ``err_out`` gets the final ``e``.
    """
    n = q.shape[0]
    nt = tips.shape[0]
    m = 3 * nt
    nj = chain.shape[0]
    rot = np.empty((nj, 3, 3))
    pos = np.empty((nj, 3))
    tip_pos = np.empty((2, nt, 3))
    jac = np.empty((2, 2 * m, n))
    e = np.empty((2, m))
    we = np.empty((2, m))
    H = np.empty((n, n))
    A = np.empty((n, n))
    L = np.empty((n, n))
    g = np.empty(n)
    dq = np.empty(n)
    q_try = np.empty(n)
    s = np.empty(n)
    g1 = np.empty(n)
    WJ = np.empty((m, n))
    for i in range(n):
        q[i] = min(max(q[i], lo[i]), hi[i])
    cur, alt = 0, 1
    _kinematics(q, chain, topo, tips, tip_pos[cur], jac[cur], rot, pos)
    cost = _cost(tip_pos[cur], targets, W, b, c0, e[cur], we[cur])
    lam = damping
    iters = 0
    linearized = False
    for _ in range(max_iterations):
        if cost < COST_DONE:
            break
        if not linearized:
            Jt = jac[cur, :m]
            Ja = jac[cur, m:]
            r = we[cur]
            for i in range(n):
                acc = 0.0
                for a in range(m):
                    acc += Jt[a, i] * r[a]
                g[i] = acc
            # W Jt
            for a in range(m):
                for j in range(n):
                    acc = 0.0
                    for c in range(m):
                        acc += W[a, c] * Jt[c, j]
                    WJ[a, j] = acc
            # H[i, j] (i <= j) = Jt_i' W Jt_j + a_i' K Jt_j, K block-diagonal [r_k]x'
            for i in range(n):
                for j in range(i, n):
                    acc = 0.0
                    for a in range(m):
                        acc += Jt[a, i] * WJ[a, j]
                    for k in range(nt):
                        o = 3 * k
                        r0, r1, r2 = r[o], r[o + 1], r[o + 2]
                        a0, a1, a2 = Ja[o, i], Ja[o + 1, i], Ja[o + 2, i]
                        j0, j1, j2 = Jt[o, j], Jt[o + 1, j], Jt[o + 2, j]
                        acc += a0 * (r2 * j1 - r1 * j2)
                        acc += a1 * (r0 * j2 - r2 * j0)
                        acc += a2 * (r1 * j0 - r0 * j1)
                    H[i, j] = acc
                    H[j, i] = acc
            for i in range(n):
                if (q[i] <= lo[i] and g[i] > 0.0) or (q[i] >= hi[i] and g[i] < 0.0):
                    for j in range(n):
                        H[i, j] = 0.0
                        H[j, i] = 0.0
                    H[i, i] = 1.0
                    g[i] = 0.0
            linearized = True
        # Far from the optimum the Hessian may be indefinite: damping until it is not.
        for i in range(n):
            for j in range(n):
                A[i, j] = H[i, j]
            A[i, i] += lam
        if not _cholesky(A, L):
            lam *= 10.0
            if lam > LAMBDA_MAX:
                break
            continue
        _cho_solve(L, g, dq)
        big = 0.0
        for i in range(n):
            big = max(big, abs(dq[i]))
        scale = MAX_STEP_RAD / big if big > MAX_STEP_RAD else 1.0
        smax = 0.0
        for i in range(n):
            q_try[i] = min(max(q[i] - dq[i] * scale, lo[i]), hi[i])
            s[i] = q[i] - q_try[i]
            smax = max(smax, abs(s[i]))
        if smax < step_tol:
            break
        iters += 1
        _kinematics(q_try, chain, topo, tips, tip_pos[alt], jac[alt], rot, pos)
        cost_try = _cost(tip_pos[alt], targets, W, b, c0, e[alt], we[alt])
        if cost_try <= cost:
            # Converged when the model is accurate on this step (actual and predicted decrease
            # within 10 %) and its next step, from the model's gradient at q_try (g - H s,
            # less components pushing a joint at a bound further out), moves nothing much:
            # the check the next iteration would make, one evaluation early.
            gs = 0.0
            sHs = 0.0
            for i in range(n):
                acc = 0.0
                for j in range(n):
                    acc += H[i, j] * s[j]
                g1[i] = g[i] - acc
                gs += g[i] * s[i]
                sHs += s[i] * acc
            predicted = gs - 0.5 * sHs
            actual = cost - cost_try
            done = False
            if abs(actual - predicted) <= 0.1 * actual:
                for i in range(n):
                    gi = g1[i]
                    if (q_try[i] <= lo[i] and gi > 0.0) or (q_try[i] >= hi[i] and gi < 0.0):
                        g1[i] = 0.0
                _cho_solve(L, g1, dq)
                dec = 0.0
                for i in range(n):
                    dec += g1[i] * dq[i]
                done = 0.5 * dec <= COST_REL_TOL * cost_try
            for i in range(n):
                q[i] = q_try[i]
            cur, alt = alt, cur
            stalled = cost - cost_try <= COST_REL_TOL * cost
            cost = cost_try
            lam = max(lam / 3.0, LAMBDA_MIN)
            linearized = False
            if stalled or done:
                break
        else:
            lam *= 10.0
            if lam > LAMBDA_MAX:
                break
    for a in range(m):
        err_out[a] = e[cur, a]
    return cost, iters


@_jit
def kinematics(q, chain, topo, tips):  # type: ignore[no-untyped-def]
    """Tip positions (k, 3) and Jacobians (6k, n) at ``q`` (for tests and set-up)."""
    nj = chain.shape[0]
    nt = tips.shape[0]
    tip_pos = np.empty((nt, 3))
    jac = np.empty((6 * nt, q.shape[0]))
    _kinematics(q, chain, topo, tips, tip_pos, jac, np.empty((nj, 3, 3)), np.empty((nj, 3)))
    return tip_pos, jac


# --- arm IK ----------------------------------------------------------------------------------


@_jit
def _log3(M, r):  # type: ignore[no-untyped-def]
    """Rotation vector of the rotation matrix ``M`` into ``r`` (3,); returns its angle.

    The angle from atan2 (well conditioned everywhere); near pi the axis from the symmetric
    part of ``M`` (the antisymmetric part vanishes there), its sign from the antisymmetric one.
    """
    vx = M[2, 1] - M[1, 2]
    vy = M[0, 2] - M[2, 0]
    vz = M[1, 0] - M[0, 1]
    s2 = math.sqrt(vx * vx + vy * vy + vz * vz)  # 2 sin(theta)
    c = 0.5 * (M[0, 0] + M[1, 1] + M[2, 2] - 1.0)
    th = math.atan2(0.5 * s2, c)
    if th < math.pi - 1e-2:
        # theta / (2 sin theta), with its series near 0
        t = 0.5 + th * th / 12.0 if th < 1e-4 else th / s2
        r[0], r[1], r[2] = t * vx, t * vy, t * vz
        return th
    oc = 1.0 - c
    d0 = max((M[0, 0] - c) / oc, 0.0)
    d1 = max((M[1, 1] - c) / oc, 0.0)
    d2 = max((M[2, 2] - c) / oc, 0.0)
    if d0 >= d1 and d0 >= d2:
        a0 = math.sqrt(d0)
        a1 = (M[0, 1] + M[1, 0]) / (2.0 * oc * a0)
        a2 = (M[0, 2] + M[2, 0]) / (2.0 * oc * a0)
    elif d1 >= d2:
        a1 = math.sqrt(d1)
        a0 = (M[0, 1] + M[1, 0]) / (2.0 * oc * a1)
        a2 = (M[1, 2] + M[2, 1]) / (2.0 * oc * a1)
    else:
        a2 = math.sqrt(d2)
        a0 = (M[0, 2] + M[2, 0]) / (2.0 * oc * a2)
        a1 = (M[1, 2] + M[2, 1]) / (2.0 * oc * a2)
    n = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    if a0 * vx + a1 * vy + a2 * vz < 0.0:
        n = -n
    r[0], r[1], r[2] = th * a0 / n, th * a1 / n, th * a2 / n
    return th


@_jit
def _jlog3(th, r, J):  # type: ignore[no-untyped-def]
    """d log3(R exp(w)) / dw at w = 0 (3, 3) into ``J``, for ``r = log3(R)`` of angle ``th``.

    ``J = c r r' + d I + [r]x / 2`` with ``d = (th / 2) cot(th / 2)`` and
    ``c = (1 - d) / th^2`` (series near 0), the inverse right Jacobian of SO(3).
    """
    if th < 1e-4:
        c = 1.0 / 12.0 + th * th / 720.0
        d = 1.0 - th * th / 12.0
    else:
        d = 0.5 * th / math.tan(0.5 * th)
        c = (1.0 - d) / (th * th)
    rx, ry, rz = r[0], r[1], r[2]
    J[0, 0] = c * rx * rx + d
    J[0, 1] = c * rx * ry - 0.5 * rz
    J[0, 2] = c * rx * rz + 0.5 * ry
    J[1, 0] = c * ry * rx + 0.5 * rz
    J[1, 1] = c * ry * ry + d
    J[1, 2] = c * ry * rz - 0.5 * rx
    J[2, 0] = c * rz * rx - 0.5 * ry
    J[2, 1] = c * rz * ry + 0.5 * rx
    J[2, 2] = c * rz * rz + d


@_jit
def pose_error(q, p_t, R_t, chain, topo, tips, w_rot, e, A, rot, pos):  # type: ignore[no-untyped-def]
    """Wrist pose error and its Jacobian at ``q`` (the whole model's q).

    ``e`` (6,) = [p - p_t ; -w_rot log3(R_t R')] and ``A`` (6, n) = de/dq over the Jacobian
    columns of ``topo`` (the arm's joints): ``[J_lin ; w_rot Jlog3(R_t R') J_ang]``, for the
    first tip of ``tips`` (the wrist frame). ``rot``/``pos`` receive the joints' world poses.
    Returns (weighted squared error, position error m, rotation error rad).
    """
    n = A.shape[1]
    tip_pos = np.empty((1, 3))
    jac = np.empty((6, n))
    _kinematics(q, chain, topo, tips[:1], tip_pos, jac, rot, pos)
    j = int(tips[0, 0])
    Rj = rot[j]
    f = tips[0]
    R = np.empty((3, 3))
    for i in range(3):
        for k in range(3):
            R[i, k] = Rj[i, 0] * f[4 + k] + Rj[i, 1] * f[7 + k] + Rj[i, 2] * f[10 + k]
    M = np.empty((3, 3))  # R_t R'
    for i in range(3):
        for k in range(3):
            M[i, k] = R_t[i, 0] * R[k, 0] + R_t[i, 1] * R[k, 1] + R_t[i, 2] * R[k, 2]
    r = np.empty(3)
    th = _log3(M, r)
    pos2 = 0.0
    for i in range(3):
        e[i] = tip_pos[0, i] - p_t[i]
        pos2 += e[i] * e[i]
        e[3 + i] = -w_rot * r[i]
    rot2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    Jl = np.empty((3, 3))
    _jlog3(th, r, Jl)
    for c in range(n):
        A[0, c] = jac[0, c]
        A[1, c] = jac[1, c]
        A[2, c] = jac[2, c]
        w0, w1, w2 = jac[3, c], jac[4, c], jac[5, c]
        for i in range(3):
            A[3 + i, c] = w_rot * (Jl[i, 0] * w0 + Jl[i, 1] * w1 + Jl[i, 2] * w2)
    return pos2 + w_rot * w_rot * rot2, math.sqrt(pos2), math.sqrt(rot2)


@_jit
def _ik_step(q_arm, lo, hi, rest, A, e, cost, posture_weight, damping, max_step):  # type: ignore[no-untyped-def]
    """One limit-aware damped step on ``q_arm`` (in place), inside the limits.

    Task: minimise ``|e + A dq|^2 + lambda |dq|^2`` over the free joints, ``lambda = damping +
    cost``; posture: the pull ``posture_weight (rest - q)`` minus its part in the row space of
    the free columns (the damped null-space projection, with the same factorisation). The
    step's 2-norm is capped at ``max_step``. A joint whose step would cross a bound is fixed at
    the bound and the step is re-solved for the others (at most n times).
    """
    n = q_arm.shape[0]
    lam = damping + cost
    z0 = np.empty(n)
    for i in range(n):
        z0[i] = posture_weight * (rest[i] - q_arm[i]) if posture_weight > 0.0 else 0.0
    free = np.ones(n)
    fixed = np.zeros(n)
    Am = np.empty((6, n))
    H = np.empty((6, 6))
    L = np.empty((6, 6))
    rhs0 = np.empty(6)
    rhs1 = np.empty(6)
    y0 = np.empty(6)
    y1 = np.empty(6)
    dq = np.empty(n)
    qn = np.empty(n)
    z = np.empty(n)
    max2 = max_step * max_step
    for _pass in range(n + 1):
        for c in range(n):
            z[c] = z0[c] * free[c]
            for a in range(6):
                Am[a, c] = A[a, c] * free[c]
        for a in range(6):
            for b in range(a, 6):
                acc = 0.0
                for c in range(n):
                    acc += Am[a, c] * Am[b, c]
                H[a, b] = acc
                H[b, a] = acc
        # rhs0: wanted change of e (-e) less what the joints fixed at a bound already do
        for a in range(6):
            acc = e[a]
            acc1 = 0.0
            for c in range(n):
                acc += A[a, c] * fixed[c]
                acc1 += Am[a, c] * z[c]
            rhs0[a] = -acc
            rhs1[a] = acc1
        # lambda > 0 makes H positive definite; more damping if rounding says otherwise
        added = 0.0
        mu = lam
        ok = False
        for _retry in range(20):
            for a in range(6):
                H[a, a] += mu - added
            added = mu
            if _cholesky(H, L):
                ok = True
                break
            mu *= 10.0
        if not ok:
            return  # no step (only non-finite input gets here)
        _cho_solve(L, rhs0, y0)
        _cho_solve(L, rhs1, y1)
        step2 = 0.0
        for c in range(n):
            acc = z[c] + fixed[c]
            for a in range(6):
                acc += Am[a, c] * (y0[a] - y1[a])
            dq[c] = acc
            step2 += acc * acc
        scale = math.sqrt(max2 / step2) if step2 > max2 else 1.0
        hit = False
        for c in range(n):
            qn[c] = q_arm[c] + dq[c] * scale
            if qn[c] > hi[c] or qn[c] < lo[c]:
                hit = True
        if not hit:
            break
        for c in range(n):
            if qn[c] > hi[c]:
                free[c] = 0.0
                fixed[c] = hi[c] - q_arm[c]
            elif qn[c] < lo[c]:
                free[c] = 0.0
                fixed[c] = lo[c] - q_arm[c]
    # exact limits (the active set keeps qn inside up to rounding; the cap may not)
    for c in range(n):
        q_arm[c] = min(max(qn[c], lo[c]), hi[c])


@_jit
def ik_descend(  # type: ignore[no-untyped-def]
    q,
    q_idx,
    lo,
    hi,
    rest,
    p_t,
    R_t,
    chain,
    topo,
    tips,
    w_rot,
    posture_weight,
    damping,
    max_step,
    tol_m,
    tol_rad,
    settled_rad2,
    max_iterations,
    rot,
    pos,
    stats_out,
):
    """Iterate the arm's damped, limit-aware steps from ``q`` (the whole model's q).

    The arm's joints (``q_idx``, the Jacobian columns of ``topo`` in that order) are updated in
    place. Stops after ``max_iterations`` steps or when converged (position error at most
    ``tol_m`` and, unless ``w_rot`` is 0, rotation error at most ``tol_rad``); a solve that
    starts converged still takes one step while the posture pull would move the arm by more
    than ``settled_rad2`` (squared 2-norm). ``rot``/``pos`` are left with the joints' world
    poses at the final ``q``. Writes (converged as 1.0/0.0, weighted cost, pos err, rot err)
    into ``stats_out`` (4,) and returns the steps taken: a returned tuple would be boxed on
    every call, and numba 0.68 leaks one (~200 B a call) when it does.
    """
    n = q_idx.shape[0]
    q_arm = np.empty(n)
    for i in range(n):
        q_arm[i] = q[q_idx[i]]
    e = np.empty(6)
    A = np.empty((6, n))
    steps = 0
    cost, pos_err, rot_err = pose_error(q, p_t, R_t, chain, topo, tips, w_rot, e, A, rot, pos)
    conv = False
    while True:
        conv = pos_err <= tol_m and (w_rot == 0.0 or rot_err <= tol_rad)
        if steps >= max_iterations:
            break
        if conv:
            # converged: one more step only if the posture pull would still move the elbow
            if steps > 0 or posture_weight == 0.0:
                break
            d2 = 0.0
            for i in range(n):
                d = rest[i] - q_arm[i]
                d2 += d * d
            if d2 * posture_weight * posture_weight < settled_rad2:
                break
        _ik_step(q_arm, lo, hi, rest, A, e, cost, posture_weight, damping, max_step)
        for i in range(n):
            q[q_idx[i]] = q_arm[i]
        steps += 1
        cost, pos_err, rot_err = pose_error(q, p_t, R_t, chain, topo, tips, w_rot, e, A, rot, pos)
    stats_out[0] = 1.0 if conv else 0.0
    stats_out[1] = cost
    stats_out[2] = pos_err
    stats_out[3] = rot_err
    return steps


# --- per-frame hand maths --------------------------------------------------------------------


@_jit
def hand_angles(p, quat, a_idx, b_idx, c_idx, out):  # type: ignore[no-untyped-def]
    """Flexion angles and the wrist's rotation vector into ``out`` (for ``gate.hand_theta``).

    ``out[k]`` is the angle between the bones ``p[b] - p[a]`` and ``p[c] - p[b]`` of joint
    triple ``k`` (0 = straight; NaN if a bone has zero length), then the rotation vector of
    ``quat`` (xyzw, any norm; NaN if degenerate), w made non-negative.
    """
    n = a_idx.shape[0]
    for k in range(n):
        a, b, c = a_idx[k], b_idx[k], c_idx[k]
        u0, u1, u2 = p[b, 0] - p[a, 0], p[b, 1] - p[a, 1], p[b, 2] - p[a, 2]
        v0, v1, v2 = p[c, 0] - p[b, 0], p[c, 1] - p[b, 1], p[c, 2] - p[b, 2]
        if u0 * u0 + u1 * u1 + u2 * u2 == 0.0 or v0 * v0 + v1 * v1 + v2 * v2 == 0.0:
            out[k] = np.nan
            continue
        x0 = u1 * v2 - u2 * v1
        x1 = u2 * v0 - u0 * v2
        x2 = u0 * v1 - u1 * v0
        out[k] = math.atan2(math.sqrt(x0 * x0 + x1 * x1 + x2 * x2), u0 * v0 + u1 * v1 + u2 * v2)
    out[n], out[n + 1], out[n + 2] = _rotvec_t((quat[0], quat[1], quat[2], quat[3]))


@_jit
def retarget_targets(  # type: ignore[no-untyped-def]
    p, quat, wrist_and_tips, scale, R_model_human, p_model_wrist, pinch_threshold, targets
):
    """The robot tip targets of a human hand, and the pinch blend (``DexRetargeter.step``).

    ``p`` (26, 3) OpenXR joint positions, ``quat`` (4,) the wrist orientation xyzw (any norm),
    both in the robot frame. ``wrist_and_tips`` (1 + k,) ints: the rows of ``p`` of the wrist
    and of the k tips (thumb, index, ...; the first two make the pinch). ``targets`` (k, 3) gets
    the tips relative to the wrist, in the wrist's frame, scaled by ``scale`` and mapped by
    ``R_model_human`` and ``p_model_wrist`` into the hand model's frame. Returns the pinch blend
    0..1 (0 at or above ``pinch_threshold`` of thumb-index distance, 1 at or below half of it,
    smoothstep between), or -1 when the wrist orientation or a tip is not finite or the
    quaternion is ~0.
    """
    x, y, z, w = quat[0], quat[1], quat[2], quat[3]
    qn = x * x + y * y + z * z + w * w
    if not (math.isfinite(qn) and qn > 1e-6):
        return -1.0
    nt = wrist_and_tips.shape[0] - 1
    wrist = wrist_and_tips[0]
    d = np.empty((nt, 3))
    for k in range(nt):
        tip = wrist_and_tips[1 + k]
        for i in range(3):
            v = p[tip, i] - p[wrist, i]
            if not math.isfinite(v):
                return -1.0
            d[k, i] = v
    dx, dy, dz = d[0, 0] - d[1, 0], d[0, 1] - d[1, 1], d[0, 2] - d[1, 2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    beta = 0.0
    if pinch_threshold > 0.0:
        t = min(max((pinch_threshold - dist) / (0.5 * pinch_threshold), 0.0), 1.0)
        beta = t * t * (3.0 - 2.0 * t)
    # the wrist's rotation matrix times |quat|^2; A = scale / |quat|^2 R_model_human Rw'
    Rw = np.empty((3, 3))
    (
        Rw[0, 0],
        Rw[0, 1],
        Rw[0, 2],
        Rw[1, 0],
        Rw[1, 1],
        Rw[1, 2],
        Rw[2, 0],
        Rw[2, 1],
        Rw[2, 2],
    ) = _scaled_matrix_t((x, y, z, w))
    f = scale / qn
    A = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            A[i, j] = f * (
                R_model_human[i, 0] * Rw[j, 0]
                + R_model_human[i, 1] * Rw[j, 1]
                + R_model_human[i, 2] * Rw[j, 2]
            )
    for k in range(nt):
        for i in range(3):
            targets[k, i] = (
                A[i, 0] * d[k, 0] + A[i, 1] * d[k, 1] + A[i, 2] * d[k, 2] + p_model_wrist[i]
            )
    return beta
