"""Quaternion and rotation helpers: arrays vectorised over leading axes, and scalar tuples.

Quaternions are ``quat_xyzw`` (scalar last, the wire order of the paper's tables) everywhere
inside MirrorLimb; MuJoCo's ``wxyz`` is converted only in ``sim``. The array functions accept
arrays of shape ``(..., 4)`` / ``(..., 3, 3)`` and return new arrays; the ``*_tuple_*`` functions
at the end do the same maths on one quaternion as a plain tuple (the per-tick path), and are
also what the numba kernels compile.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

IDENTITY_XYZW: F64 = np.array([0.0, 0.0, 0.0, 1.0])


def normalize_xyzw(q_xyzw: NDArray[np.floating]) -> F64:
    """Unit quaternion(s) with w >= 0 (one canonical sign)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    if q.shape == (4,):  # fast path for the per-tick single quaternion
        x, y, z, w = q.tolist()
        n = math.sqrt(x * x + y * y + z * z + w * w)
        if w < 0.0:
            n = -n
        return np.array([x / n, y / n, z / n, w / n])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    out: F64 = np.where(q[..., 3:4] < 0.0, -q, q)
    return out


def matrix_from_xyzw(q_xyzw: NDArray[np.floating]) -> F64:
    """Rotation matrices ``(..., 3, 3)`` of unit quaternions ``(..., 4)``."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.empty((*q.shape[:-1], 3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - z * w)
    out[..., 0, 2] = 2 * (x * z + y * w)
    out[..., 1, 0] = 2 * (x * y + z * w)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - x * w)
    out[..., 2, 0] = 2 * (x * z - y * w)
    out[..., 2, 1] = 2 * (y * z + x * w)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def xyzw_from_matrix(R: NDArray[np.floating]) -> F64:
    """Unit quaternions ``(..., 4)`` (w >= 0) of rotation matrices ``(..., 3, 3)``.

    Shepperd's method: picks the largest of w, x, y, z to divide by, so it is accurate for
    every rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape == (3, 3):  # fast path for one matrix (per-tick FK): the same arithmetic
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = R.tolist()
        tr = r00 + r11 + r22
        if math.isfinite(tr):
            k = max(range(4), key=(tr, r00, r11, r22).__getitem__)  # first largest, as argmax
            if k == 0:
                sc = math.sqrt(max(1.0 + tr, 1e-300)) * 2.0
                q4 = [(r21 - r12) / sc, (r02 - r20) / sc, (r10 - r01) / sc, 0.25 * sc]
            elif k == 1:
                sc = math.sqrt(max(1.0 + r00 - r11 - r22, 1e-300)) * 2.0
                q4 = [0.25 * sc, (r01 + r10) / sc, (r02 + r20) / sc, (r21 - r12) / sc]
            elif k == 2:
                sc = math.sqrt(max(1.0 + r11 - r00 - r22, 1e-300)) * 2.0
                q4 = [(r01 + r10) / sc, 0.25 * sc, (r12 + r21) / sc, (r02 - r20) / sc]
            else:
                sc = math.sqrt(max(1.0 + r22 - r00 - r11, 1e-300)) * 2.0
                q4 = [(r02 + r20) / sc, (r12 + r21) / sc, 0.25 * sc, (r10 - r01) / sc]
            return normalize_xyzw(np.array(q4))
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty((*R.shape[:-2], 4))
    # Case w largest.
    s = np.sqrt(np.maximum(1.0 + cand[..., 0], 1e-300)) * 2.0
    qw = np.stack(
        [
            (R[..., 2, 1] - R[..., 1, 2]) / s,
            (R[..., 0, 2] - R[..., 2, 0]) / s,
            (R[..., 1, 0] - R[..., 0, 1]) / s,
            0.25 * s,
        ],
        axis=-1,
    )
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2.0
    qx = np.stack(
        [
            0.25 * s,
            (R[..., 0, 1] + R[..., 1, 0]) / s,
            (R[..., 0, 2] + R[..., 2, 0]) / s,
            (R[..., 2, 1] - R[..., 1, 2]) / s,
        ],
        axis=-1,
    )
    s = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300)) * 2.0
    qy = np.stack(
        [
            (R[..., 0, 1] + R[..., 1, 0]) / s,
            0.25 * s,
            (R[..., 1, 2] + R[..., 2, 1]) / s,
            (R[..., 0, 2] - R[..., 2, 0]) / s,
        ],
        axis=-1,
    )
    s = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300)) * 2.0
    qz = np.stack(
        [
            (R[..., 0, 2] + R[..., 2, 0]) / s,
            (R[..., 1, 2] + R[..., 2, 1]) / s,
            0.25 * s,
            (R[..., 1, 0] - R[..., 0, 1]) / s,
        ],
        axis=-1,
    )
    q = np.where(
        (k == 0)[..., None],
        qw,
        np.where((k == 1)[..., None], qx, np.where((k == 2)[..., None], qy, qz)),
    )
    return normalize_xyzw(q)


def multiply_xyzw(a_xyzw: NDArray[np.floating], b_xyzw: NDArray[np.floating]) -> F64:
    """Hamilton product ``a * b`` (rotation b first, then a)."""
    a = np.asarray(a_xyzw, dtype=np.float64)
    b = np.asarray(b_xyzw, dtype=np.float64)
    if a.shape == (4,) and b.shape == (4,):
        ax, ay, az, aw = a.tolist()
        bx, by, bz, bw = b.tolist()
        return np.array(
            [
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
                aw * bw - ax * bx - ay * by - az * bz,
            ]
        )
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        axis=-1,
    )


def conjugate_xyzw(q_xyzw: NDArray[np.floating]) -> F64:
    """Inverse of unit quaternion(s)."""
    q = np.array(q_xyzw, dtype=np.float64)
    q[..., :3] *= -1.0
    return q


def xyzw_from_rotvec(rotvec: NDArray[np.floating]) -> F64:
    """Quaternion of a rotation vector (axis * angle, rad)."""
    v = np.asarray(rotvec, dtype=np.float64)
    if v.shape == (3,):
        x, y, z = v.tolist()
        ang = math.sqrt(x * x + y * y + z * z)
        k = math.sin(0.5 * ang) / ang if ang > 1e-12 else 0.5
        return np.array([x * k, y * k, z * k, math.cos(0.5 * ang)])
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(half)/angle -> 0.5 as angle -> 0
    scale = np.where(angle > 1e-12, np.sin(half) / np.maximum(angle, 1e-300), 0.5)
    return np.concatenate([v * scale, np.cos(half)], axis=-1)


def rotvec_from_xyzw(q_xyzw: NDArray[np.floating]) -> F64:
    """Rotation vector (axis * angle, angle in [0, pi]) of unit quaternion(s)."""
    q = normalize_xyzw(q_xyzw)
    if q.shape == (4,):
        x, y, z, w = q.tolist()
        sn = math.sqrt(x * x + y * y + z * z)
        k = 2.0 * math.atan2(sn, w) / sn if sn > 1e-12 else 2.0
        return np.array([x * k, y * k, z * k])
    v = q[..., :3]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:4])
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)
    return v * scale


def angle_between_xyzw(a_xyzw: NDArray[np.floating], b_xyzw: NDArray[np.floating]) -> F64:
    """Geodesic angle (rad, in [0, pi]) between orientations."""
    d = np.abs(np.sum(np.asarray(a_xyzw) * np.asarray(b_xyzw), axis=-1))
    return np.asarray(2.0 * np.arccos(np.clip(d, 0.0, 1.0)), dtype=np.float64)


def matrix_from_rpy(rpy: Sequence[float] | F64) -> F64:
    """URDF roll-pitch-yaw (fixed X, Y, Z) -> rotation matrix Rz(y) Ry(p) Rx(r)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def rpy_from_matrix(R: F64) -> F64:
    """Rotation matrix -> URDF roll-pitch-yaw (inverse of :func:`matrix_from_rpy`)."""
    p = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    r = math.atan2(R[2, 1], R[2, 2])
    y = math.atan2(R[1, 0], R[0, 0])
    return np.array([r, p, y])


def matrix_from_axis_angle(axis: F64, angle: float) -> F64:
    """Rotation by ``angle`` (rad) about ``axis`` (any length), Rodrigues' formula."""
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out: F64 = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
    return out


# --- scalar helpers ---------------------------------------------------------------------------
# One quaternion per tick (the gate, teleop, the smoother) as plain tuples, without an array per
# intermediate. Each is the same arithmetic, operation for operation, as the single-quaternion
# path of its array twin below (so results are bit-identical), and plain Python that numba
# compiles too: ``mirrorlimb.control.kernels`` jit-compiles these very functions, so the maths
# is written once. They call only ``math`` and each other.

#: A quaternion as a plain ``(x, y, z, w)`` tuple, for per-tick scalar math without arrays.
QuatTuple = tuple[float, float, float, float]
#: A rotation vector (axis * angle, rad) as a plain tuple.
RotvecTuple = tuple[float, float, float]
#: A 3x3 matrix as a plain row-major 9-tuple.
Matrix3Tuple = tuple[float, float, float, float, float, float, float, float, float]

#: Below this sine of the half angle, a rotation vector uses the small-angle limit.
_SMALL_SIN = 1e-12


def tuple_xyzw(q_xyzw: NDArray[np.floating]) -> QuatTuple:
    """The (4,) array ``q_xyzw`` as a plain tuple of Python floats."""
    x, y, z, w = q_xyzw.tolist()
    return (x, y, z, w)


def normalize_tuple_xyzw(q: QuatTuple) -> QuatTuple:
    """Unit quaternion with w >= 0 (:func:`normalize_xyzw`). ``q`` must not be zero."""
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0.0:
        n = -n
    return (x / n, y / n, z / n, w / n)


def conjugate_tuple_xyzw(q: QuatTuple) -> QuatTuple:
    """Inverse of a unit quaternion (:func:`conjugate_xyzw`: x * -1.0, ...)."""
    return (q[0] * -1.0, q[1] * -1.0, q[2] * -1.0, q[3])


def multiply_tuple_xyzw(a: QuatTuple, b: QuatTuple) -> QuatTuple:
    """Hamilton product ``a * b`` (rotation b first, then a) (:func:`multiply_xyzw`)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    )


def tuple_xyzw_from_rotvec(v: RotvecTuple) -> QuatTuple:
    """Quaternion of a rotation vector ``v`` (axis * angle, rad) (:func:`xyzw_from_rotvec`)."""
    x, y, z = v
    ang = math.sqrt(x * x + y * y + z * z)
    k = math.sin(0.5 * ang) / ang if ang > 1e-12 else 0.5
    return (x * k, y * k, z * k, math.cos(0.5 * ang))


def rotvec_from_unit_tuple_xyzw(q: QuatTuple) -> RotvecTuple:
    """Rotation vector (rad, angle in [0, pi]) of a unit quaternion, taken as it is (not
    renormalised; the sign of w is made non-negative)."""
    x, y, z, w = q
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    s = math.sqrt(x * x + y * y + z * z)
    if s < _SMALL_SIN:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (x * k, y * k, z * k)


def rotvec_from_tuple_xyzw(q: QuatTuple) -> RotvecTuple:
    """Rotation vector (rad, angle in [0, pi]) of a quaternion of any norm, normalised first
    (:func:`rotvec_from_xyzw`); NaN if ``q`` is zero or not finite."""
    x, y, z, w = q
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not (n > 0.0 and math.isfinite(n)):
        return (math.nan, math.nan, math.nan)
    return rotvec_from_unit_tuple_xyzw(normalize_tuple_xyzw(q))


def angle_between_tuple_xyzw(a: QuatTuple, b: QuatTuple) -> float:
    """Geodesic angle (rad, in [0, pi]) between unit quaternions (:func:`angle_between_xyzw`)."""
    d = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.acos(d if d < 1.0 else 1.0)


def slerp_tuple_xyzw(a: QuatTuple, b: QuatTuple, f: float) -> QuatTuple:
    """Spherical interpolation from unit ``a`` (f = 0) to unit ``b`` (f = 1) the short way,
    normalised (w >= 0); linear where the two are within ~0.06 deg."""
    d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3]
    if d < 0.0:
        b = (-b[0], -b[1], -b[2], -b[3])
        d = -d
    if d > 0.9999995:
        wa, wb = 1.0 - f, f
    else:
        th = math.acos(d)
        s = math.sin(th)
        wa, wb = math.sin((1.0 - f) * th) / s, math.sin(f * th) / s
    return normalize_tuple_xyzw(
        (
            wa * a[0] + wb * b[0],
            wa * a[1] + wb * b[1],
            wa * a[2] + wb * b[2],
            wa * a[3] + wb * b[3],
        )
    )


def scaled_matrix_tuple_from_xyzw(q: QuatTuple) -> Matrix3Tuple:
    """``|q|^2`` times the rotation matrix of ``q`` (any norm, not normalised), row-major: the
    homogeneous form, so a caller divides once by ``|q|^2`` instead of normalising ``q``."""
    x, y, z, w = q
    return (
        w * w + x * x - y * y - z * z,
        2.0 * (x * y - z * w),
        2.0 * (x * z + y * w),
        2.0 * (x * y + z * w),
        w * w - x * x + y * y - z * z,
        2.0 * (y * z - x * w),
        2.0 * (x * z - y * w),
        2.0 * (y * z + x * w),
        w * w - x * x - y * y + z * z,
    )


#: The scalar helpers numba compiles (``mirrorlimb.control.kernels``), callees first.
SCALAR_HELPERS = (
    normalize_tuple_xyzw,
    conjugate_tuple_xyzw,
    multiply_tuple_xyzw,
    tuple_xyzw_from_rotvec,
    rotvec_from_unit_tuple_xyzw,
    rotvec_from_tuple_xyzw,
    angle_between_tuple_xyzw,
    slerp_tuple_xyzw,
    scaled_matrix_tuple_from_xyzw,
)
