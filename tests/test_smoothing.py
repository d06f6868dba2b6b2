"""Pose smoother: the fast Kalman against filterpy's, the orientation filter against it."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from mirrorlimb.config import GateConfig
from mirrorlimb.control.smoothing import (
    INITIAL_VELOCITY_SIGMA_M_S,
    MAX_DT_S,
    ConstantVelocityKalman,
    PoseSmoother,
)
from mirrorlimb.geometry import angle_between_xyzw, multiply_xyzw, xyzw_from_rotvec

DT_NS = 11_111_111


def filterpy_reference(accel: float, meas: float, pos0: np.ndarray) -> KalmanFilter:
    """The same model as a plain 6-state filterpy filter, state [px, vx, py, vy, pz, vz]."""
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x = np.zeros((6, 1))
    kf.x[0::2, 0] = pos0
    kf.P = np.diag([meas**2, INITIAL_VELOCITY_SIGMA_M_S**2] * 3)
    kf.H = np.zeros((3, 6))
    kf.H[[0, 1, 2], [0, 2, 4]] = 1.0
    kf.R = np.eye(3) * meas**2
    return kf


def test_fast_kalman_matches_filterpy() -> None:
    rng = np.random.default_rng(1)
    accel, meas = 0.7, 0.002
    pos0 = np.array([0.3, -0.1, 0.5])
    fast = ConstantVelocityKalman(accel, meas)
    fast.reset(0, pos0)
    ref = filterpy_reference(accel, meas, pos0)
    out = np.zeros(3)
    t_ns = 0
    for k in range(400):
        dt_ns = int(rng.integers(5_000_000, 20_000_000)) if k != 200 else 0  # one duplicate
        t_ns += dt_ns
        z = pos0 + 0.1 * np.sin(0.01 * k) + rng.normal(0, meas, 3)
        fast.step(t_ns, list(z), out)
        dt = min(max(dt_ns * 1e-9, 1e-4), MAX_DT_S)
        f = np.array([[1.0, dt], [0.0, 1.0]])
        q = Q_discrete_white_noise(dim=2, dt=dt, var=accel**2)
        ref.F = np.kron(np.eye(3), f)
        ref.Q = np.kron(np.eye(3), q)
        ref.predict()
        ref.update(z.reshape(3, 1))
        np.testing.assert_allclose(out, ref.x[0::2, 0], rtol=0, atol=1e-10)
        np.testing.assert_allclose(fast.velocity_m_s, ref.x[1::2, 0], rtol=0, atol=1e-8)
        p00, p01, p11 = fast.covariance
        np.testing.assert_allclose(ref.P[:2, :2], [[p00, p01], [p01, p11]], rtol=1e-8, atol=1e-14)


def test_orientation_filter_has_the_positions_time_constant() -> None:
    """A small rotation step of a rad and a position step of a metres settle identically."""
    sm = PoseSmoother(GateConfig(smoothing="kalman"))
    sm.reset(0, [0.0, 0.0, 0.0], (0.0, 0.0, 0.0, 1.0))
    a = 1e-3
    q_step = tuple(float(v) for v in xyzw_from_rotvec([0.0, 0.0, a]))
    for k in range(1, 60):
        sm.step(k * DT_NS, [a, 0.0, 0.0], q_step)  # type: ignore[arg-type]
        rot = float(angle_between_xyzw(sm.quat_xyzw, np.array([0.0, 0.0, 0.0, 1.0])))
        assert rot == pytest.approx(abs(sm.pos_m[0]), rel=1e-4, abs=1e-12)
    assert 0.5 * a < sm.pos_m[0]


def test_orientation_filter_tracks_constant_angular_velocity() -> None:
    sm = PoseSmoother(GateConfig(smoothing="kalman"))
    q0 = xyzw_from_rotvec([0.3, -0.2, 0.1])
    sm.reset(0, [0.0, 0.0, 0.0], tuple(float(v) for v in q0))  # type: ignore[arg-type]
    w = np.array([0.2, 0.5, -0.3])  # rad/s, body frame
    for k in range(1, 450):
        t = k * DT_NS * 1e-9
        q = multiply_xyzw(q0, xyzw_from_rotvec(w * t))
        sm.step(k * DT_NS, [0.0, 0.0, 0.0], tuple(float(v) for v in q))  # type: ignore[arg-type]
    assert float(angle_between_xyzw(sm.quat_xyzw, q)) < 2e-3


def test_quaternion_sign_does_not_matter() -> None:
    sm = PoseSmoother(GateConfig(smoothing="kalman"))
    q = xyzw_from_rotvec([0.0, 1.0, 0.0])
    sm.reset(0, [0.0, 0.0, 0.0], tuple(float(v) for v in q))  # type: ignore[arg-type]
    for k in range(1, 100):
        s = q if k % 2 else -q
        sm.step(k * DT_NS, [0.0, 0.0, 0.0], tuple(float(v) for v in s))  # type: ignore[arg-type]
        assert float(angle_between_xyzw(sm.quat_xyzw, q)) < 1e-9


def test_none_passes_through_and_bad_noise_is_refused() -> None:
    sm = PoseSmoother(GateConfig(smoothing="none"))
    sm.reset(0, [0.0, 0.0, 0.0], (0.0, 0.0, 0.0, 1.0))
    sm.step(DT_NS, [0.1, 0.2, 0.3], (0.0, 0.0, 1.0, 0.0))
    assert list(sm.pos_m) == [0.1, 0.2, 0.3] and list(sm.quat_xyzw) == [0.0, 0.0, 1.0, 0.0]
    with pytest.raises(ValueError, match="noises"):
        ConstantVelocityKalman(0.0, 0.001)
