"""The four-layer jitter/jump gate (paper section 2.6), with the fixes it needs to be usable.

The paper's executable flag, per frame ``t``::

    E_t = (d_t >= delta1) and (d_t >= delta2)
          and max_i |theta_t,i - theta_t-1,i| <= epsilon1
          and max_i |phi_t,i - phi_t-1,i| <= epsilon2

with ``d_t = |p_t - p_t-1|`` (end-effector displacement), ``theta`` the operator's raw angles
and ``phi`` the IK solution. :func:`paper_e_t` is that formula, literally. :class:`ArmGate`
(one arm: wrist pose + IK) and :class:`HandGate` (one hand: finger angles + retargeting) apply
it with these changes (docs/gate.md shows the failure each one fixes):

* displacements are measured from the last accepted input, not from ``p_t-1`` (otherwise any
  motion slower than ``delta1`` per frame is swallowed); orientation has its own deadband;
* a sample that jumps (extra position-jump layer, layer 3) is held, but ``recovery_frames``
  consecutive samples consistent with each other re-accept it (a genuine relocation), and the
  target then moves there through a rate-limited ramp;
* an IK solution that jumps (layer 4) is held and re-solved from the last executed solution
  towards a rate-limited target; if the solver keeps jumping for ``recovery_frames`` frames the
  joints ramp to its solution at ``recovery_speed_rad_s``;
* a smoother (``smoothing = "kalman"``) sits between layer 1 and the IK target, so layer 1 is a
  deadband on the smoother's input and layer 2 (target displacement plus the IK output deadband)
  decides execution;
* non-finite input or IK output never passes; an input older than the stale timeout holds, and
  the next sample re-anchors without a jump.

Every call returns (or leads to) one :class:`GateDecision` that keeps each layer's value and
verdict, so a recording shows why a frame was not executed.

Per tick (100 Hz), per arm::

    pre = gate.pre(t_ns, pos_m, quat_xyzw, theta)        # or gate.tick_without_input(t_ns)
    if pre.solve:
        phi = ik.solve(pre.q_warm, (pre.target_pos_m, pre.target_quat_xyzw))
        decision = gate.post(t_ns, phi)
    else:
        decision = pre.decision
    command(decision.phi)                                # decision.execute says if it is new

Time is passed in as ``t_ns`` (int, the sample's monotonic time); nothing reads the clock.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from mirrorlimb import carry
from mirrorlimb.config import GateConfig
from mirrorlimb.control import kernels
from mirrorlimb.control.smoothing import PoseSmoother
from mirrorlimb.geometry import (
    QuatTuple,
    angle_between_tuple_xyzw,
    normalize_tuple_xyzw,
    rotvec_from_tuple_xyzw,
    slerp_tuple_xyzw,
    tuple_xyzw,
)
from mirrorlimb.wire.hand_topology import FINGER_CHAINS, NUM_FLEXION_ANGLES, NUM_JOINTS

F64 = NDArray[np.float64]

NAN = float("nan")
#: Ramp / recovery steps use the sample interval clamped to this range (s).
MIN_STEP_DT_S = 0.001
MAX_STEP_DT_S = 0.05

#: Decision reasons, in the order the layers run. ``executed`` is the only one with execute=True
#: besides ``joint_ramp`` (a rate-limited step towards a persistent IK solution).
REASONS: tuple[str, ...] = (
    "executed",
    "joint_ramp",
    "no_sample",
    "stale",
    "not_new",
    "not_finite",
    "position_jump",
    "theta_jump",
    "deadband",
    "ik_not_finite",
    "ik_deadband",
    "ik_jump",
    "no_pre",
)


# ---------------------------------------------------------------------------------------------
# the literal paper formula


class PaperLayers(NamedTuple):
    """Values and verdicts of the paper's formula for one frame."""

    d_m: float
    layer1: bool
    layer2: bool
    theta_jump_rad: float
    layer3: bool
    phi_jump_rad: float
    layer4: bool
    e_t: bool


def paper_e_t(
    cfg: GateConfig,
    p_prev_m: F64,
    p_m: F64,
    theta_prev: F64,
    theta: F64,
    phi_prev: F64,
    phi: F64,
) -> PaperLayers:
    """The paper's E_t, literally: ``d_t = |p_t - p_t-1|`` against delta1 and delta2, max raw
    angle change against epsilon1, max IK joint change against epsilon2. NaN fails every layer
    it touches (comparisons with NaN are false)."""
    d = float(np.linalg.norm(np.asarray(p_m) - np.asarray(p_prev_m)))
    tj = float(np.max(np.abs(np.asarray(theta) - np.asarray(theta_prev)), initial=0.0))
    pj = float(np.max(np.abs(np.asarray(phi) - np.asarray(phi_prev)), initial=0.0))
    l1 = d >= cfg.delta1_m
    l2 = d >= cfg.delta2_m
    l3 = tj <= cfg.epsilon1_rad
    l4 = pj <= cfg.epsilon2_rad
    return PaperLayers(d, l1, l2, tj, l3, pj, l4, l1 and l2 and l3 and l4)


# ---------------------------------------------------------------------------------------------
# operator angles (theta)

#: ``hand_theta`` length: flexion angles + the wrist's rotation vector.
NUM_HAND_THETA = NUM_FLEXION_ANGLES + 3

_CHAIN_A: NDArray[np.intp] = np.array([c[j] for c in FINGER_CHAINS for j in range(len(c) - 2)])
_CHAIN_B: NDArray[np.intp] = np.array([c[j + 1] for c in FINGER_CHAINS for j in range(len(c) - 2)])
_CHAIN_C: NDArray[np.intp] = np.array([c[j + 2] for c in FINGER_CHAINS for j in range(len(c) - 2)])


def hand_theta(joint_positions_m: F64, wrist_quat_xyzw: F64, out: F64 | None = None) -> F64:
    """The operator's hand angles ``theta`` (``NUM_HAND_THETA`` = 22,) rad, for layer 3.

    ``joint_positions_m`` (26, 3) in OpenXR joint order. The first 19 entries are flexion
    angles between consecutive bones of each finger (wrist->metacarpal->...->tip; 0 = straight),
    thumb first; the last 3 are the wrist's rotation vector (``wrist_quat_xyzw``, any frame).
    A degenerate bone (zero length) gives NaN, which the gate rejects.
    """
    p = np.ascontiguousarray(joint_positions_m, dtype=np.float64)
    quat = np.ascontiguousarray(wrist_quat_xyzw, dtype=np.float64)
    if p.shape != (NUM_JOINTS, 3) or quat.shape != (4,):
        raise ValueError(
            f"need (26, 3) joint positions and a (4,) quaternion, got {p.shape}, {quat.shape}"
        )
    if out is None:
        out = np.empty(NUM_HAND_THETA)
    elif out.shape != (NUM_HAND_THETA,) or out.dtype != np.float64:
        raise ValueError(f"out must be float64 ({NUM_HAND_THETA},), got {out.dtype} {out.shape}")
    kernels.hand_angles(
        p,
        quat,
        _CHAIN_A,
        _CHAIN_B,
        _CHAIN_C,
        out,
    )
    return out


def handle_theta(quat_xyzw: F64, axes: F64, out: F64 | None = None) -> F64:
    """The controller's raw angles ``theta`` (3 + len(axes),): its rotation vector (rad) and
    its analog inputs (trigger, grip, thumbstick; unitless in [-1, 1])."""
    axes = np.asarray(axes, dtype=np.float64)
    if out is None:
        out = np.empty(3 + axes.shape[0])
    # any norm; NaN if degenerate (the gate rejects it)
    out[:3] = rotvec_from_tuple_xyzw(tuple_xyzw(np.asarray(quat_xyzw, dtype=np.float64)))
    out[3:] = axes
    return out


# ---------------------------------------------------------------------------------------------
# decisions


class GateDecision(NamedTuple):
    """One frame's verdict with every layer's value. A value is NaN and a verdict ``None``
    when the layer was not evaluated (an earlier layer already decided)."""

    t_ns: int
    execute: bool
    """True: command :attr:`phi` (new). False: hold (:attr:`phi` is the last executed one)."""
    reason: str
    """One of :data:`REASONS`: the layer that decided."""
    phi: F64
    """(n_phi,) joint command (a copy owned by the decision)."""
    fresh: bool
    """A new, not-stale sample drove this decision."""
    finite: bool | None
    l1_disp_m: float
    l1_rot_rad: float
    l1_pass: bool | None
    jump_pos_m: float
    jump_pos_pass: bool | None
    l3_theta_jump_rad: float
    l3_pass: bool | None
    l2_target_disp_m: float
    l2_target_rot_rad: float
    l2_phi_step_rad: float
    l2_pass: bool | None
    l4_phi_jump_rad: float
    l4_pass: bool | None
    anchored: bool
    """This sample re-anchored the gate (first after reset/stale, or a re-accepted relocation)."""
    recovery_count: int
    """Consecutive mutually consistent rejected samples (relocation candidates)."""
    ramping: bool
    """The target is rate-limited towards the smoothed input (after an anchor or IK jump)."""
    ik_rejects: int
    """Consecutive layer-4 rejections."""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: NaN -> None, arrays -> lists."""
        out: dict[str, Any] = {}
        for name, value in zip(self._fields, self, strict=True):
            if isinstance(value, float):
                out[name] = value if math.isfinite(value) else None
            elif isinstance(value, np.ndarray):
                out[name] = [v if math.isfinite(v) else None for v in value.tolist()]
            else:
                out[name] = value
        return out


class PreResult(NamedTuple):
    """What :meth:`ArmGate.pre` asks for. If ``solve``: run IK from ``q_warm`` to the target and
    pass the result to :meth:`ArmGate.post`. Otherwise ``decision`` is this tick's hold.

    ``target_pos_m`` (3,), ``target_quat_xyzw`` (4,) and ``q_warm`` (n_phi,) are the gate's own
    buffers (read-only), valid until the next call.
    """

    solve: bool
    target_pos_m: F64
    target_quat_xyzw: F64
    q_warm: F64
    decision: GateDecision | None


# ---------------------------------------------------------------------------------------------
# the gates


def _readonly(a: F64) -> F64:
    v = a.view()
    v.flags.writeable = False
    return v


def _dist(a: list[float], b: list[float]) -> float:
    x, y, z = a[0] - b[0], a[1] - b[1], a[2] - b[2]
    return math.sqrt(x * x + y * y + z * z)


class _JointGate:
    """Shared part of both gates: theta jump layer with recovery, phi layers, stale, records."""

    def __init__(self, cfg: GateConfig, n_theta: int, n_phi: int, stale_timeout_ns: int) -> None:
        if n_theta < 0 or n_phi < 1:
            raise ValueError(f"need n_theta >= 0 and n_phi >= 1, got {n_theta}, {n_phi}")
        if stale_timeout_ns <= 0:
            raise ValueError(f"stale_timeout_ns must be > 0, got {stale_timeout_ns}")
        self.cfg = cfg
        self.n_theta = n_theta
        self.n_phi = n_phi
        self.stale_timeout_ns = int(stale_timeout_ns)
        self.counts: dict[str, int] = dict.fromkeys(REASONS, 0)
        """Decisions per reason since construction."""
        self._theta_ref = np.zeros(n_theta)  # last consistent sample (jump reference)
        self._theta_cand = np.zeros(n_theta)  # last relocation candidate
        self._theta_buf = np.zeros(n_theta)
        self._phi_exec = np.zeros(n_phi)
        self._phi_buf = np.zeros(n_phi)
        self._q_warm = _readonly(self._phi_exec)
        self._last_sample_ns: int | None = None
        self._clear_episode()
        self._dt_s = 0.01
        self._clear_frame()

    # -- per-frame record ---------------------------------------------------------------------

    def _clear_frame(self) -> None:
        self._f_fresh = False
        self._f_finite: bool | None = None
        self._f_l1d = NAN
        self._f_l1r = NAN
        self._f_l1: bool | None = None
        self._f_jp = NAN
        self._f_jpp: bool | None = None
        self._f_l3v = NAN
        self._f_l3: bool | None = None
        self._f_l2d = NAN
        self._f_l2r = NAN
        self._f_l2s = NAN
        self._f_l2: bool | None = None
        self._f_l4v = NAN
        self._f_l4: bool | None = None
        self._f_anchored = False

    def _decide(self, t_ns: int, execute: bool, reason: str) -> GateDecision:
        self.counts[reason] += 1
        self._pending = False
        return GateDecision(
            t_ns,
            execute,
            reason,
            self._phi_exec.copy(),
            self._f_fresh,
            self._f_finite,
            self._f_l1d,
            self._f_l1r,
            self._f_l1,
            self._f_jp,
            self._f_jpp,
            self._f_l3v,
            self._f_l3,
            self._f_l2d,
            self._f_l2r,
            self._f_l2s,
            self._f_l2,
            self._f_l4v,
            self._f_l4,
            self._f_anchored,
            self._chain,
            self._ramping,
            self._ik_rejects,
        )

    # -- shared steps -------------------------------------------------------------------------

    @property
    def phi_executed(self) -> F64:
        """(n_phi,) the last executed joint command (read-only view)."""
        return self._q_warm

    #: what carries from one frame to the next (see :mod:`mirrorlimb.carry`); the
    #: ``_f_*`` frame record is cleared by every frame, ``counts`` only feed status
    CARRIED: tuple[str, ...] = (
        "_theta_ref",
        "_theta_cand",
        "_phi_exec",
        "_last_sample_ns",
        "_dt_s",
        "_need_anchor",
        "_chain",
        "_ik_rejects",
        "_joint_ramp",
        "_ramping",
        "_pending",
    )

    def carry_state(self) -> dict[str, Any]:
        """What the next frame depends on besides its input."""
        return carry.capture(self, self.CARRIED)

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        """Put back a :meth:`carry_state` (replay of an episode started mid-session)."""
        carry.apply(self, self.CARRIED, state, type(self).__name__)

    def _reset_common(self, theta: F64, phi: F64) -> None:
        phi = np.asarray(phi, dtype=np.float64)
        if phi.shape != (self.n_phi,) or not np.isfinite(phi).all():
            raise ValueError(f"reset phi must be finite with shape ({self.n_phi},), got {phi!r}")
        self._phi_exec[:] = phi
        self._theta_ref[:] = np.nan_to_num(np.asarray(theta, dtype=np.float64))
        self._last_sample_ns = None
        self._clear_episode()

    def _clear_episode(self) -> None:
        """Forget the recovery/ramp state: the next sample anchors afresh."""
        self._need_anchor = True
        self._chain = 0
        self._ik_rejects = 0
        self._joint_ramp = False
        self._ramping = False
        self._pending = False

    def tick_without_input(self, t_ns: int) -> GateDecision:
        """A tick with no new sample: hold. Past the stale timeout the next sample re-anchors."""
        self._clear_frame()
        last = self._last_sample_ns
        if last is None or t_ns - last > self.stale_timeout_ns:
            self._need_anchor = True
            return self._decide(t_ns, False, "stale")
        return self._decide(t_ns, False, "no_sample")

    def _admit(self, t_ns: int, theta: F64) -> str | None:
        """Freshness, finiteness of theta, anchoring and the theta part of the jump check.

        Returns a hold reason, ``"anchor"`` (this sample anchors the gate) or None (the caller
        goes on with its jump layers; ``_f_l3v`` holds the theta part of layer 3)."""
        if theta.shape != (self.n_theta,):
            raise ValueError(f"theta must have shape ({self.n_theta},), got {theta.shape}")
        self._f_finite = bool(math.isfinite(float(theta.sum()))) if self.n_theta else True
        if not self._f_finite:
            return "not_finite"
        last = self._last_sample_ns
        if last is not None and t_ns <= last:
            return "not_new"
        self._f_fresh = True
        gap_ns = self.stale_timeout_ns + 1 if last is None else t_ns - last
        dt = gap_ns * 1e-9
        self._dt_s = MIN_STEP_DT_S if dt < MIN_STEP_DT_S else min(dt, MAX_STEP_DT_S)
        self._last_sample_ns = t_ns
        if self._need_anchor or gap_ns > self.stale_timeout_ns:
            # The gap says nothing about the robot's motion: ramp from the smallest step.
            self._dt_s = MIN_STEP_DT_S
            return "anchor"
        if self.n_theta:
            self._f_l3v = _max_wrapped_diff(theta, self._theta_ref, self._theta_buf)
        else:
            self._f_l3v = 0.0
        return None

    def _theta_consistent_with_candidate(self, theta: F64) -> bool:
        if not self.n_theta:
            return True
        return _max_wrapped_diff(theta, self._theta_cand, self._theta_buf) <= self.cfg.epsilon1_rad

    def _post_common(self, t_ns: int, phi: F64) -> GateDecision:
        """Layers 2 (IK output deadband) and 4 (IK jump) on ``phi``; commits on execute."""
        if not self._pending:
            self._clear_frame()
            return self._decide(t_ns, False, "no_pre")
        if phi.shape != (self.n_phi,):
            raise ValueError(f"phi must have shape ({self.n_phi},), got {phi.shape}")
        if not math.isfinite(float(phi.sum())):
            self._f_finite = False
            return self._decide(t_ns, False, "ik_not_finite")
        buf = self._phi_buf
        np.subtract(phi, self._phi_exec, out=buf)
        step_l2 = float(np.sqrt(np.dot(buf, buf)))
        np.abs(buf, out=buf)
        jump = float(buf.max())
        self._f_l2s = step_l2
        self._f_l4v = jump
        cfg = self.cfg
        if self._joint_ramp:
            # Rate-limited move to a persistent solution; ends when within one step.
            lim = max(cfg.recovery_speed_rad_s * self._dt_s, 1e-9)
            self._f_l4 = jump <= lim
            if self._f_l4:
                self._joint_ramp = False
                self._ik_rejects = 0
                self._f_l2 = True
                self._phi_exec[:] = phi
                self._commit_target()
                return self._decide(t_ns, True, "executed")
            np.subtract(phi, self._phi_exec, out=buf)
            np.clip(buf, -lim, lim, out=buf)
            self._phi_exec += buf
            self._f_l2 = True
            return self._decide(t_ns, True, "joint_ramp")
        self._f_l4 = jump <= cfg.epsilon2_rad
        if not self._f_l4:
            self._ik_rejects += 1
            self._ramping = True  # re-solve towards a rate-limited target next time
            if self._ik_rejects >= cfg.recovery_frames:
                self._joint_ramp = True
            return self._decide(t_ns, False, "ik_jump")
        self._ik_rejects = 0
        self._f_l2 = step_l2 >= cfg.ik_deadband_rad
        if not self._f_l2:
            return self._decide(t_ns, False, "ik_deadband")
        self._phi_exec[:] = phi
        self._commit_target()
        return self._decide(t_ns, True, "executed")

    def _commit_target(self) -> None:
        """Subclass hook: the frame was executed; remember its target."""


def _wrap_abs_inplace(buf: F64) -> None:
    """|angle difference| wrapped to [0, pi] (values that never exceed pi are unchanged)."""
    np.abs(buf, out=buf)
    np.mod(buf, 2.0 * math.pi, out=buf)
    np.minimum(buf, 2.0 * math.pi - buf, out=buf)


_TWO_PI = 2.0 * math.pi
#: Up to this many angles, :func:`_max_wrapped_diff` uses Python floats (fewer calls).
_SCALAR_MAX_N = 8


def _max_wrapped_diff(a: F64, b: F64, buf: F64) -> float:
    """max_i of |a_i - b_i| wrapped to [0, pi] (finite (n,) inputs, n >= 1; ``buf`` (n,) is
    scratch). Short vectors use Python floats with the same operations as
    :func:`_wrap_abs_inplace` (fmod of a non-negative value, then the smaller of x and
    2 pi - x), so the result is identical."""
    if a.shape[0] <= _SCALAR_MAX_N:
        worst = 0.0
        for x, y in zip(a.tolist(), b.tolist(), strict=True):
            d = abs(x - y) % _TWO_PI
            d = min(d, _TWO_PI - d)
            if d > worst:
                worst = d
        return worst
    np.subtract(a, b, out=buf)
    _wrap_abs_inplace(buf)
    return float(buf.max())


class ArmGate(_JointGate):
    """The gate for one arm: wrist target pose in, IK target out, IK solution checked.

    ``n_theta``: length of the operator's raw angles (:func:`hand_theta` in hand mode,
    :func:`handle_theta` with a controller; 0 is allowed). ``n_phi``: arm joints.
    ``stale_timeout_ns``: a sample gap longer than this holds and re-anchors (ControlConfig
    stale_timeout_ms * 1e6).
    """

    def __init__(self, cfg: GateConfig, n_theta: int, n_phi: int, stale_timeout_ns: int) -> None:
        super().__init__(cfg, n_theta, n_phi, stale_timeout_ns)
        self._smoother = PoseSmoother(cfg)
        self._p_ref = [0.0, 0.0, 0.0]  # jump reference (last consistent sample)
        self._q_ref: QuatTuple = (0.0, 0.0, 0.0, 1.0)
        self._p_cand = [0.0, 0.0, 0.0]
        self._q_cand: QuatTuple = (0.0, 0.0, 0.0, 1.0)
        self._p_in = [0.0, 0.0, 0.0]  # layer 1 reference: the last accepted input
        self._q_in: QuatTuple = (0.0, 0.0, 0.0, 1.0)
        self._p_exec = [0.0, 0.0, 0.0]  # target of the last executed frame
        self._q_exec: QuatTuple = (0.0, 0.0, 0.0, 1.0)
        self._target_pos = np.zeros(3)
        self._target_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._t_pos = _readonly(self._target_pos)
        self._t_quat = _readonly(self._target_quat)
        self._hold = PreResult(False, self._t_pos, self._t_quat, self._q_warm, None)
        self._target_list = [0.0, 0.0, 0.0]
        self._target_q: QuatTuple = (0.0, 0.0, 0.0, 1.0)
        self._ramp_done = True

    CARRIED = (
        *_JointGate.CARRIED,
        "_p_ref",
        "_q_ref",
        "_p_cand",
        "_q_cand",
        "_p_in",
        "_q_in",
        "_p_exec",
        "_q_exec",
        "_target_pos",
        "_target_quat",
        "_target_list",
        "_target_q",
        "_ramp_done",
    )

    def carry_state(self) -> dict[str, Any]:
        out = super().carry_state()
        out["smoother"] = self._smoother.carry_state()
        return out

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        super().restore_carry(state)
        self._smoother.restore_carry(state.get("smoother", {}))

    def reset(self, pos_m: F64, quat_xyzw: F64, theta: F64, phi: F64) -> None:
        """Engage: anchor at the robot's current wrist pose (``pos_m`` (3,) m, ``quat_xyzw``)
        and joints ``phi`` (n_phi,) rad; ``theta`` (n_theta,) is the operator's current angles.
        The next sample re-anchors the input and the target ramps from here to it."""
        p, q = _pose(pos_m, quat_xyzw)
        if p is None or q is None:
            raise ValueError(f"reset pose must be finite, got {pos_m!r}, {quat_xyzw!r}")
        self._reset_common(np.asarray(theta, dtype=np.float64), phi)
        self._p_exec[:] = p
        self._q_exec = q
        self._target_pos[:] = p
        self._target_quat[:] = q

    def pre(self, t_ns: int, pos_m: F64, quat_xyzw: F64, theta: F64) -> PreResult:
        """Pre-IK layers for a new sample (``pos_m`` (3,) m, ``quat_xyzw`` (4,), ``theta``
        (n_theta,) rad, robot frame) taken at ``t_ns``: finiteness, freshness, position jump,
        layer 3, layer 1, smoothing, recovery ramp and layer 2's target deadband."""
        self._clear_frame()
        p, q = _pose(pos_m, quat_xyzw)
        theta = np.asarray(theta, dtype=np.float64)
        if p is None or q is None:
            self._f_finite = False
            return self._hold_with(t_ns, "not_finite")
        state = self._admit(t_ns, theta)
        if state is not None and state != "anchor":
            return self._hold_with(t_ns, state)
        cfg = self.cfg
        if state is None:
            jp = _dist(p, self._p_ref)
            self._f_jp = jp
            self._f_l3v = max(self._f_l3v, angle_between_tuple_xyzw(q, self._q_ref))
            self._f_jpp = jp <= cfg.position_jump_m
            self._f_l3 = self._f_l3v <= cfg.epsilon1_rad
            if self._f_jpp and self._f_l3:
                self._chain = 0
                self._set_ref(p, q, theta)
            else:
                consistent = (
                    self._chain > 0
                    and _dist(p, self._p_cand) <= cfg.position_jump_m
                    and angle_between_tuple_xyzw(q, self._q_cand) <= cfg.epsilon1_rad
                    and self._theta_consistent_with_candidate(theta)
                )
                self._chain = self._chain + 1 if consistent else 1
                self._p_cand[:] = p
                self._q_cand = q
                self._theta_cand[:] = theta
                if self._chain < cfg.recovery_frames:
                    return self._hold_with(
                        t_ns, "position_jump" if not self._f_jpp else "theta_jump"
                    )
                state = "anchor"  # a genuine relocation: re-accept and ramp there
        if state == "anchor":
            self._anchor(t_ns, p, q, theta)
        # Layer 1: deadband on the input, measured from the last accepted input.
        d1 = _dist(p, self._p_in)
        r1 = angle_between_tuple_xyzw(q, self._q_in)
        self._f_l1d, self._f_l1r = d1, r1
        self._f_l1 = d1 >= cfg.delta1_m or r1 >= cfg.delta1_rad
        if self._f_l1:
            self._p_in[:] = p
            self._q_in = q
        sm = self._smoother
        sm.step(t_ns, self._p_in, self._q_in)
        self._make_target()
        d2 = _dist(self._target_list, self._p_exec)
        r2 = angle_between_tuple_xyzw(self._target_q, self._q_exec)
        self._f_l2d, self._f_l2r = d2, r2
        moved = d2 >= cfg.delta2_m or r2 >= cfg.delta2_rad
        if not moved and not self._joint_ramp:
            self._f_l2 = False
            if self._ramping and self._ramp_done:
                self._ramping = False
            return self._hold_with(t_ns, "deadband")
        self._pending = True
        return PreResult(True, self._t_pos, self._t_quat, self._q_warm, None)

    def post(self, t_ns: int, phi: F64) -> GateDecision:
        """Post-IK layers for the IK solution ``phi`` (n_phi,) rad of the last :meth:`pre`:
        layer 4 (max joint jump <= epsilon2) and layer 2's IK output deadband (L2 norm of the
        step >= ik_deadband_rad). ``decision.phi`` is what to command."""
        return self._post_common(t_ns, np.asarray(phi, dtype=np.float64))

    # -- internals ----------------------------------------------------------------------------

    def _hold_with(self, t_ns: int, reason: str) -> PreResult:
        return self._hold._replace(decision=self._decide(t_ns, False, reason))

    def _set_ref(self, p: list[float], q: QuatTuple, theta: F64) -> None:
        self._p_ref[:] = p
        self._q_ref = q
        self._theta_ref[:] = theta

    def _anchor(self, t_ns: int, p: list[float], q: QuatTuple, theta: F64) -> None:
        self._f_anchored = True
        self._need_anchor = False
        self._chain = 0
        self._set_ref(p, q, theta)
        self._p_in[:] = p
        self._q_in = q
        self._smoother.reset(t_ns, p, q)
        self._ramping = True

    def _make_target(self) -> None:
        """Target = smoothed input, rate-limited from the last executed target while ramping."""
        sm = self._smoother
        sp = sm.pos_m
        sq = tuple_xyzw(sm.quat_xyzw)
        s_list = [float(sp[0]), float(sp[1]), float(sp[2])]
        self._ramp_done = True
        if self._ramping:
            cfg = self.cfg
            step_m = max(cfg.recovery_speed_m_s * self._dt_s, cfg.delta2_m)
            step_rad = max(cfg.recovery_speed_rad_s * self._dt_s, cfg.delta2_rad)
            d = _dist(s_list, self._p_exec)
            r = angle_between_tuple_xyzw(sq, self._q_exec)
            if d > step_m:
                f = step_m / d
                pe = self._p_exec
                s_list = [pe[i] + f * (s_list[i] - pe[i]) for i in range(3)]
                self._ramp_done = False
            if r > step_rad:
                sq = slerp_tuple_xyzw(self._q_exec, sq, step_rad / r)
                self._ramp_done = False
        self._target_list = s_list
        self._target_q = sq
        tp = self._target_pos
        tp[0], tp[1], tp[2] = s_list[0], s_list[1], s_list[2]
        tq = self._target_quat
        tq[0], tq[1], tq[2], tq[3] = sq

    def _commit_target(self) -> None:
        self._p_exec[:] = self._target_list
        self._q_exec = self._target_q
        if self._ramping and self._ramp_done:
            self._ramping = False


def _pose(pos_m: F64, quat_xyzw: F64) -> tuple[list[float], QuatTuple] | tuple[None, None]:
    """Finite position as a list and a unit quaternion (w >= 0), or (None, None)."""
    p = np.asarray(pos_m, dtype=np.float64)
    qa = np.asarray(quat_xyzw, dtype=np.float64)
    if p.shape != (3,) or qa.shape != (4,):
        return None, None
    x, y, z = float(p[0]), float(p[1]), float(p[2])
    qx, qy, qz, qw = float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])
    n = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
    if not (math.isfinite(x + y + z) and math.isfinite(n) and 0.5 < n < 2.0):
        return None, None
    return [x, y, z], normalize_tuple_xyzw((qx, qy, qz, qw))


class HandPreResult(NamedTuple):
    """What :meth:`HandGate.pre` asks for: if ``solve``, retarget and call :meth:`HandGate.post`;
    otherwise ``decision`` is this tick's hold."""

    solve: bool
    decision: GateDecision | None


class HandGate(_JointGate):
    """The gate for one hand: operator hand angles ``theta`` (e.g. :func:`hand_theta`) in,
    retargeted robot hand joints ``phi`` checked. No position layers (the wrist pose goes
    through the arm's gate): layer 1 is a deadband of ``delta1_rad`` on max |theta change|,
    layer 3 the jump check on theta, layers 2 and 4 as for the arm. After an anchor (engage,
    stale) the fingers ramp to the first solution at ``recovery_speed_rad_s``."""

    def __init__(self, cfg: GateConfig, n_theta: int, n_phi: int, stale_timeout_ns: int) -> None:
        if n_theta < 1:
            raise ValueError(f"a hand gate needs n_theta >= 1, got {n_theta}")
        super().__init__(cfg, n_theta, n_phi, stale_timeout_ns)
        self._theta_in = np.zeros(n_theta)
        self._hold = HandPreResult(False, None)
        self._solve = HandPreResult(True, None)
        # compile now, not in a tick
        hand_theta(np.zeros((NUM_JOINTS, 3)), np.array([0.0, 0.0, 0.0, 1.0]))

    CARRIED = (*_JointGate.CARRIED, "_theta_in")

    def reset(self, theta: F64, phi: F64) -> None:
        """Engage: the robot hand is at ``phi`` (n_phi,) rad; the next sample re-anchors."""
        self._reset_common(np.asarray(theta, dtype=np.float64), phi)
        self._theta_in[:] = self._theta_ref

    def pre(self, t_ns: int, theta: F64) -> HandPreResult:
        """Pre-retarget layers for a new sample of hand angles ``theta`` (n_theta,) rad."""
        self._clear_frame()
        theta = np.asarray(theta, dtype=np.float64)
        state = self._admit(t_ns, theta)
        if state is not None and state != "anchor":
            return self._hold._replace(decision=self._decide(t_ns, False, state))
        cfg = self.cfg
        if state is None:
            self._f_l3 = self._f_l3v <= cfg.epsilon1_rad
            if self._f_l3:
                self._chain = 0
                self._theta_ref[:] = theta
            else:
                consistent = self._chain > 0 and self._theta_consistent_with_candidate(theta)
                self._chain = self._chain + 1 if consistent else 1
                self._theta_cand[:] = theta
                if self._chain < cfg.recovery_frames:
                    return self._hold._replace(decision=self._decide(t_ns, False, "theta_jump"))
                state = "anchor"
        if state == "anchor":
            self._f_anchored = True
            self._need_anchor = False
            self._chain = 0
            self._theta_ref[:] = theta
            self._theta_in[:] = theta
            self._joint_ramp = True
            self._pending = True
            return self._solve
        buf = self._theta_buf
        np.subtract(theta, self._theta_in, out=buf)
        np.abs(buf, out=buf)
        self._f_l1r = float(buf.max())
        self._f_l1 = self._f_l1r >= cfg.delta1_rad
        if not self._f_l1 and not self._joint_ramp and not self._ramping:
            return self._hold._replace(decision=self._decide(t_ns, False, "deadband"))
        if self._f_l1:
            self._theta_in[:] = theta
        self._pending = True
        return self._solve

    def post(self, t_ns: int, phi: F64) -> GateDecision:
        """Post-retarget layers for ``phi`` (n_phi,) rad: layer 4 and the output deadband."""
        d = self._post_common(t_ns, np.asarray(phi, dtype=np.float64))
        if d.reason == "executed":
            self._ramping = False
        return d
