"""Pose smoothing between the gate's layer 1 and the IK target.

:class:`ConstantVelocityKalman` is a constant-velocity Kalman filter on a 3-D position (state
``[p, v]`` per axis, white-noise acceleration model, position measurements). The three axes have
the same model and noises, so they share one 2x2 covariance and one gain per step: the update is
a few dozen float operations instead of a 6x6 matrix filter. The tests build the equivalent
6-state ``filterpy.kalman.KalmanFilter`` and check that both give the same estimates.

:class:`PoseSmoother` adds the matching orientation smoother: the same constant-velocity
alpha-beta filter in the tangent space of SO(3) (state: orientation and body angular velocity;
innovation: the rotation vector from the predicted orientation to the measured one), driven by
the same gains as the position filter, so both have one time constant. With
``smoothing = "none"`` it passes the input through.

Time comes in as ``t_ns`` (int, monotonic ns); nothing here reads the clock.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mirrorlimb import carry
from mirrorlimb.config import GateConfig
from mirrorlimb.geometry import (
    QuatTuple,
    conjugate_tuple_xyzw,
    multiply_tuple_xyzw,
    normalize_tuple_xyzw,
    rotvec_from_unit_tuple_xyzw,
    tuple_xyzw_from_rotvec,
)

F64 = NDArray[np.float64]

#: Step sizes are clamped to this range (s): a duplicate timestamp or a long gap must not
#: produce a zero or huge prediction step.
MIN_DT_S = 1e-4
MAX_DT_S = 0.1
#: Initial velocity uncertainty (1 sigma, m/s) after a reset at rest.
INITIAL_VELOCITY_SIGMA_M_S = 0.1


class ConstantVelocityKalman:
    """Constant-velocity Kalman filter on a 3-D position, shared covariance across axes.

    Model per axis: ``x = [p, v]``, ``F = [[1, dt], [0, 1]]``, ``Q = s_a^2 [[dt^4/4, dt^3/2],
    [dt^3/2, dt^2]]`` (piecewise-constant white acceleration, ``s_a`` in m/s^2), ``H = [1, 0]``,
    ``R = s_m^2`` (m^2). Estimates are written into caller-visible buffers; no allocation per
    step beyond Python floats.
    """

    def __init__(self, accel_noise_m_s2: float, measurement_noise_m: float) -> None:
        if not (accel_noise_m_s2 > 0.0 and measurement_noise_m > 0.0):
            raise ValueError(
                f"noises must be > 0, got accel {accel_noise_m_s2!r} m/s^2, "
                f"measurement {measurement_noise_m!r} m"
            )
        self._qa = accel_noise_m_s2 * accel_noise_m_s2
        self._r = measurement_noise_m * measurement_noise_m
        self._pos = [0.0, 0.0, 0.0]
        self._vel = [0.0, 0.0, 0.0]
        self._p00 = self._r
        self._p01 = 0.0
        self._p11 = INITIAL_VELOCITY_SIGMA_M_S**2
        self._t_ns = 0
        self.k0 = 0.0
        """Last position gain (dimensionless)."""
        self.k1 = 0.0
        """Last velocity gain (1/s)."""
        self.dt_s = 0.0
        """Last prediction step (s, clamped)."""

    #: what carries from one step to the next (see :mod:`mirrorlimb.carry`)
    CARRIED = ("_pos", "_vel", "_p00", "_p01", "_p11", "_t_ns", "k0", "k1", "dt_s")

    def carry_state(self) -> dict[str, Any]:
        return carry.capture(self, self.CARRIED)

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        carry.apply(self, self.CARRIED, state, "the Kalman filter")

    def reset(self, t_ns: int, pos_m: F64 | tuple[float, ...] | list[float]) -> None:
        """Restart at ``pos_m`` (3,), m, at rest, with the initial covariance."""
        self._pos[0], self._pos[1], self._pos[2] = float(pos_m[0]), float(pos_m[1]), float(pos_m[2])
        self._vel[0] = self._vel[1] = self._vel[2] = 0.0
        self._p00 = self._r
        self._p01 = 0.0
        self._p11 = INITIAL_VELOCITY_SIGMA_M_S**2
        self._t_ns = t_ns
        self.k0 = self.k1 = 0.0

    def gains(self, t_ns: int) -> tuple[float, float]:
        """Predict to ``t_ns``, update the covariance for one measurement, return ``(k0, k1)``.

        Split from :meth:`update_state` so an orientation filter can reuse the same gains.
        """
        dt = (t_ns - self._t_ns) * 1e-9
        dt = MIN_DT_S if dt < MIN_DT_S else (MAX_DT_S if dt > MAX_DT_S else dt)
        self._t_ns = t_ns
        self.dt_s = dt
        dt2 = dt * dt
        qa = self._qa
        p00 = self._p00 + 2.0 * dt * self._p01 + dt2 * self._p11 + qa * dt2 * dt2 * 0.25
        p01 = self._p01 + dt * self._p11 + qa * dt2 * dt * 0.5
        p11 = self._p11 + qa * dt2
        s = p00 + self._r
        k0 = p00 / s
        k1 = p01 / s
        self._p00 = (1.0 - k0) * p00
        self._p01 = (1.0 - k0) * p01
        self._p11 = p11 - k1 * p01
        self.k0, self.k1 = k0, k1
        return k0, k1

    def update_state(self, pos_m: list[float], out_pos_m: F64) -> None:
        """Predict the state by ``dt_s`` and correct it with ``pos_m`` using the last gains."""
        dt, k0, k1 = self.dt_s, self.k0, self.k1
        p, v = self._pos, self._vel
        for i in range(3):
            pred = p[i] + dt * v[i]
            y = pos_m[i] - pred
            p[i] = pred + k0 * y
            v[i] = v[i] + k1 * y
            out_pos_m[i] = p[i]

    def step(self, t_ns: int, pos_m: list[float], out_pos_m: F64) -> None:
        """One measurement ``pos_m`` (3,) m at ``t_ns``; estimate written to ``out_pos_m`` (3,)."""
        self.gains(t_ns)
        self.update_state(pos_m, out_pos_m)

    @property
    def velocity_m_s(self) -> tuple[float, float, float]:
        """Current velocity estimate (m/s)."""
        return (self._vel[0], self._vel[1], self._vel[2])

    @property
    def covariance(self) -> tuple[float, float, float]:
        """Shared per-axis covariance ``(P_pp m^2, P_pv m^2/s, P_vv m^2/s^2)``."""
        return (self._p00, self._p01, self._p11)


class PoseSmoother:
    """Smooths a stream of wrist targets (position + orientation) with one time constant.

    ``mode`` is ``"kalman"`` (constant-velocity Kalman on position, the same gains applied in
    the tangent space of SO(3) to the orientation) or ``"none"`` (pass-through). Outputs live in
    :attr:`pos_m` (3,) and :attr:`quat_xyzw` (4,), overwritten by each :meth:`step`.
    """

    def __init__(self, cfg: GateConfig) -> None:
        if cfg.smoothing not in ("none", "kalman"):
            raise ValueError(f"smoothing must be 'none' or 'kalman', got {cfg.smoothing!r}")
        self.enabled = cfg.smoothing == "kalman"
        self._kf = ConstantVelocityKalman(
            cfg.kalman_accel_noise_m_s2, cfg.kalman_measurement_noise_m
        )
        self.pos_m: F64 = np.zeros(3)
        self.quat_xyzw: F64 = np.array([0.0, 0.0, 0.0, 1.0])
        self._q: QuatTuple = (0.0, 0.0, 0.0, 1.0)
        self._w = [0.0, 0.0, 0.0]  # body angular velocity, rad/s

    CARRIED = ("pos_m", "quat_xyzw", "_q", "_w")

    def carry_state(self) -> dict[str, Any]:
        """What the next step depends on besides its input (:mod:`mirrorlimb.carry`)."""
        out = carry.capture(self, self.CARRIED)
        out["kalman"] = self._kf.carry_state()
        return out

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        carry.apply(self, self.CARRIED, state, "the pose smoother")
        self._kf.restore_carry(state.get("kalman", {}))

    def reset(self, t_ns: int, pos_m: list[float], quat_xyzw: QuatTuple) -> None:
        """Restart at rest at the given pose (``pos_m`` m, unit ``quat_xyzw``)."""
        self._kf.reset(t_ns, pos_m)
        self._q = quat_xyzw
        self._w[0] = self._w[1] = self._w[2] = 0.0
        self.pos_m[0], self.pos_m[1], self.pos_m[2] = pos_m[0], pos_m[1], pos_m[2]
        self.quat_xyzw[0], self.quat_xyzw[1], self.quat_xyzw[2], self.quat_xyzw[3] = quat_xyzw

    def step(self, t_ns: int, pos_m: list[float], quat_xyzw: QuatTuple) -> None:
        """One measurement (``pos_m`` (3,) m, unit ``quat_xyzw``) at ``t_ns``."""
        if not self.enabled:
            self.pos_m[0], self.pos_m[1], self.pos_m[2] = pos_m[0], pos_m[1], pos_m[2]
            self.quat_xyzw[0], self.quat_xyzw[1], self.quat_xyzw[2], self.quat_xyzw[3] = quat_xyzw
            return
        kf = self._kf
        k0, k1 = kf.gains(t_ns)
        kf.update_state(pos_m, self.pos_m)
        dt = kf.dt_s
        w = self._w
        q_pred = multiply_tuple_xyzw(
            self._q, tuple_xyzw_from_rotvec((w[0] * dt, w[1] * dt, w[2] * dt))
        )
        # Innovation: body-frame rotation vector from the prediction to the measurement.
        rx, ry, rz = rotvec_from_unit_tuple_xyzw(
            multiply_tuple_xyzw(conjugate_tuple_xyzw(q_pred), quat_xyzw)
        )
        q_new = multiply_tuple_xyzw(q_pred, tuple_xyzw_from_rotvec((k0 * rx, k0 * ry, k0 * rz)))
        q_new = normalize_tuple_xyzw(q_new)
        w[0] += k1 * rx
        w[1] += k1 * ry
        w[2] += k1 * rz
        self._q = q_new
        self.quat_xyzw[0], self.quat_xyzw[1], self.quat_xyzw[2], self.quat_xyzw[3] = q_new
