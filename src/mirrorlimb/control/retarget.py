"""Hand retargeting: a tracked human hand (26 OpenXR joints) -> robot hand joint angles.

Two kinds of end effector, chosen by :class:`~mirrorlimb.robots.spec.HandSpec` ``kind``; both
are :class:`HandMapper` s (what the pipeline drives), made by :func:`make_retargeter`:

``"fingertips"`` (:class:`DexRetargeter`)
    Fingertip-vector optimisation. The human thumb, index and middle tips are taken relative to
    the human wrist, expressed in the wrist's own frame (so arm motion does not matter), scaled
    to the robot hand and rotated into the robot's wrist frame. A few projected
    Levenberg-Marquardt iterations on the hand's joints (fingertip Jacobians of the compiled
    kernels, from the Pinocchio model's chain; warm started, box limits) make the robot tips
    match them, with extra weight on the thumb-index and thumb-middle vectors, and a pinch
    prior that pulls the robot thumb and index tips together when the human pinches.

``"gripper"`` (:class:`GripperMapper`)
    One opening from the human thumb-index tip distance, or from a trigger.

Both also map a scalar closure 0..1 (handle mode: the controller trigger) onto a grasp synergy
between ``HandSpec.open_q_rad`` and ``HandSpec.closed_q_rad``.

Conventions. Input hands are in the robot frame (+X forward, +Y left, +Z up): positions
``(26, 3)`` in metres and orientations ``(26, 4)`` as ``quat_xyzw``, OpenXR joint order. A joint's
local +X points towards the fingertip and local +Z out of the back of the hand (the palm normal
is local -Z). Only the Wrist joint's orientation is read. The robot's own hand axes (finger
direction, palm normal) are found by forward kinematics of its open and closed synergy poses, so
mirror-image hands (different joint signs on the left and right) need no special cases.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any, NamedTuple, Protocol

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from mirrorlimb import carry
from mirrorlimb.config import RetargetConfig
from mirrorlimb.control import kernels as kernel
from mirrorlimb.errors import RecordingError, RobotError
from mirrorlimb.geometry import F64, matrix_from_xyzw, xyzw_from_matrix
from mirrorlimb.robots.spec import HandSpec
from mirrorlimb.wire.hand_topology import (
    INDEX_CHAIN,
    INDEX_TIP,
    LITTLE_CHAIN,
    MIDDLE_CHAIN,
    MIDDLE_TIP,
    NUM_JOINTS,
    PALM,
    RING_CHAIN,
    THUMB_CHAIN,
    THUMB_TIP,
    WRIST,
)

log = logging.getLogger(__name__)

_kernel_solve = kernel.solve
_retarget_targets = kernel.retarget_targets
_update_frame = pin.updateFramePlacement
_frame_jacobian = pin.getFrameJacobian
_LWA = pin.LOCAL_WORLD_ALIGNED

#: The human fingers whose tips are retargeted, and their chains (wrist to tip).
FINGERS = ("thumb", "index", "middle")
_HUMAN_CHAINS = (THUMB_CHAIN, INDEX_CHAIN, MIDDLE_CHAIN)
#: What :func:`~mirrorlimb.control.kernels.retarget_targets` reads: the wrist, then the tips.
_WRIST_AND_TIPS: NDArray[np.int64] = np.array(
    [WRIST, THUMB_TIP, INDEX_TIP, MIDDLE_TIP], dtype=np.int64
)

# Wrist-to-tip bone path lengths of an average adult hand (thumb, index, middle), metres. Used
# for the scale until an operator is calibrated.
NOMINAL_HUMAN_PATH_M = (0.130, 0.180, 0.190)

# Frames without restarts after a round of seeds gained nothing; doubles per fruitless round.
_RESTART_PAUSE = 8
_RESTART_PAUSE_MAX = 512
_EXTRAPOLATE_MAX_RAD = 0.3  # larger frame-to-frame changes are not extrapolated
_SCALE_MIN = 0.2
_SCALE_MAX = 5.0


class HandMapper(Protocol):
    """One robot hand driven from the operator: what the control pipeline calls.

    Joint vectors are (n,) in ``HandSpec.joint_names`` order, in each joint's unit (rad or m).
    """

    @property
    def open_q_rad(self) -> F64:
        """Joints at closure 0 (the hand open)."""
        ...

    @property
    def closed_q_rad(self) -> F64:
        """Joints at closure 1 (the hand closed)."""
        ...

    def closure(self, value: float) -> F64:
        """Joint targets for a scalar closure 0 (open) .. 1 (closed), e.g. a trigger; a
        non-finite value repeats the previous output."""
        ...

    def retarget(
        self, joint_positions_m: F64, joint_orientations_xyzw: F64, q_warm_rad: F64
    ) -> F64:
        """Joint targets for a tracked hand (``(26, 3)`` positions, ``(26, 4)`` orientations,
        robot frame), starting from ``q_warm_rad`` where the mapper iterates; non-finite input
        repeats the previous output."""
        ...

    def carry_state(self) -> dict[str, Any]:
        """What the next call depends on besides its input (:mod:`mirrorlimb.carry`)."""
        ...

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        """Put back a :meth:`carry_state` (replay of an episode started mid-session)."""
        ...


class RetargetResult(NamedTuple):
    """One retargeting step.

    ``q_rad`` (n,) is in ``HandSpec.joint_names`` order. ``tip_err_m`` is the largest distance
    between a robot fingertip and its (scaled) human target, in the robot wrist frame.
    ``iterations`` counts optimiser steps tried (0 when the input was held). ``pinch`` is the
    pinch prior's blend weight 0..1.
    """

    q_rad: F64
    tip_err_m: float
    iterations: int
    pinch: float


def _as_c(a: F64) -> F64:
    """``a`` as a C-contiguous float64 array (no copy when it is one): the kernels' layout."""
    return np.ascontiguousarray(a, dtype=np.float64)


def _hand_joint_ids(model: pin.Model, hand: HandSpec) -> list[int]:
    ids: list[int] = []
    for name in hand.joint_names:
        if not model.existJointName(name):
            raise RobotError(f"hand {hand.name}: joint {name!r} is not in the model")
        jid = int(model.getJointId(name))
        if model.nqs[jid] != 1 or model.nvs[jid] != 1:
            raise RobotError(
                f"hand {hand.name}: joint {name!r} has nq={model.nqs[jid]}, nv={model.nvs[jid]};"
                " only 1-DoF (revolute or prismatic) hand joints are supported"
            )
        ids.append(jid)
    return ids


def _frame_id(model: pin.Model, hand: HandSpec, name: str) -> int:
    if not model.existFrame(name):
        raise RobotError(f"hand {hand.name}: frame {name!r} is not in the model")
    return int(model.getFrameId(name))


def _hand_submodel(model: pin.Model, hand: HandSpec) -> pin.Model:
    """The model with every joint but the hand's locked at neutral (the wrist becomes fixed)."""
    keep = set(_hand_joint_ids(model, hand))
    lock = [j for j in range(1, model.njoints) if j not in keep]
    if not lock:
        return model.copy()
    return pin.buildReducedModel(model, lock, pin.neutral(model))


def _synergy_from_limits(lo: F64, hi: F64) -> tuple[F64, F64]:
    """Open/closed poses when the hand gives none.

    Open: each joint at the in-limit value nearest zero (URDF zero is the flat hand).
    Closed: each joint at the limit farther from zero; a joint with symmetric limits (a thumb
    rotation that chooses between fingers) has no closing direction and stays at its open value.
    """
    open_q = np.clip(np.zeros_like(lo), lo, hi)
    closed_q = open_q.copy()
    for k in range(lo.size):
        a, b = abs(lo[k]), abs(hi[k])
        if math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-9):
            continue
        closed_q[k] = lo[k] if a > b else hi[k]
    return open_q, closed_q


class DexRetargeter:
    """Fingertip-vector retargeting for a multi-finger hand (thumb, index, middle tips).

    ``model`` may be the whole (reduced) robot model: only the joints of ``hand`` are touched
    and tips are measured from ``hand.wrist_frame``, so the arm posture does not matter. The
    hand's tip frames must hang below the wrist frame, through the hand's joints only.
    """

    def __init__(self, model: pin.Model, hand: HandSpec, cfg: RetargetConfig) -> None:
        if hand.kind != "fingertips":
            raise RobotError(
                f"hand {hand.name}: DexRetargeter needs kind 'fingertips', got {hand.kind!r}"
            )
        missing = [f for f in FINGERS if f not in hand.tip_frames]
        if missing:
            raise RobotError(f"hand {hand.name}: tip_frames lacks {missing} (needs {FINGERS})")
        self.hand = hand
        self.cfg = cfg
        n = len(hand.joint_names)
        self._check_tree(model, hand)

        self._m = _hand_submodel(model, hand)
        self._d = self._m.createData()
        if self._m.nq != n:
            raise RobotError(f"hand {hand.name}: reduced model has nq={self._m.nq}, expected {n}")
        # Hand order <-> sub-model order.
        self._perm = np.array(
            [self._m.idx_qs[self._m.getJointId(name)] for name in hand.joint_names], dtype=np.intp
        )
        self._perm_identity = bool(np.array_equal(self._perm, np.arange(n)))
        self.lower_rad: F64 = np.array(self._m.lowerPositionLimit[self._perm], dtype=np.float64)
        self.upper_rad: F64 = np.array(self._m.upperPositionLimit[self._perm], dtype=np.float64)
        if not (np.all(np.isfinite(self.lower_rad)) and np.all(np.isfinite(self.upper_rad))):
            raise RobotError(f"hand {hand.name}: joint limits must be finite")
        self._lo_m = np.array(self._m.lowerPositionLimit, dtype=np.float64)
        self._hi_m = np.array(self._m.upperPositionLimit, dtype=np.float64)

        if hand.open_q_rad.size == n and hand.closed_q_rad.size == n:
            self.open_q_rad: F64 = np.clip(hand.open_q_rad, self.lower_rad, self.upper_rad)
            self.closed_q_rad: F64 = np.clip(hand.closed_q_rad, self.lower_rad, self.upper_rad)
        elif hand.open_q_rad.size == 0 and hand.closed_q_rad.size == 0:
            self.open_q_rad, self.closed_q_rad = _synergy_from_limits(
                self.lower_rad, self.upper_rad
            )
        else:
            raise RobotError(
                f"hand {hand.name}: open_q_rad/closed_q_rad need {n} values each or none"
            )

        self._wrist_fid = _frame_id(self._m, hand, hand.wrist_frame)
        self._tip_fids = tuple(_frame_id(self._m, hand, hand.tip_frames[f]) for f in FINGERS)
        # The wrist is fixed in the sub-model: its pose is a constant.
        pin.framesForwardKinematics(self._m, self._d, self._to_model(self.open_q_rad))
        T_model_wrist = self._d.oMf[self._wrist_fid]
        self._R_model_wrist: F64 = np.array(T_model_wrist.rotation)
        self._p_model_wrist: F64 = np.array(T_model_wrist.translation)

        # Robot hand axes from its open and closed poses: finger direction and palm normal.
        tips_open = self.tip_positions_wrist_m(self.open_q_rad)
        tips_closed = self.tip_positions_wrist_m(self.closed_q_rad)
        x_r = tips_open[1:].mean(axis=0)
        if np.linalg.norm(x_r) < 1e-6:
            raise RobotError(f"hand {hand.name}: open fingertips coincide with the wrist frame")
        x_r /= np.linalg.norm(x_r)
        curl = (tips_closed[1:] - tips_open[1:]).mean(axis=0)
        n_r = curl - x_r * float(curl @ x_r)
        if np.linalg.norm(n_r) < 1e-6:
            raise RobotError(
                f"hand {hand.name}: closing the fingers does not move them off the finger axis;"
                " give open_q_rad/closed_q_rad"
            )
        n_r /= np.linalg.norm(n_r)
        # Human hand axes: +X to the fingers, palm normal -Z. Columns: images of human X, Y, Z.
        R = np.empty((3, 3))
        R[:, 0] = x_r
        R[:, 2] = -n_r
        R[:, 1] = np.cross(R[:, 2], R[:, 0])
        self.R_wrist_human: F64 = R
        """Rotation from the human hand frame to the robot wrist frame (fixed)."""
        self._R_model_human: F64 = self._R_model_wrist @ R

        self._robot_path_m = self._robot_paths_m()
        if cfg.hand_scale > 0.0:
            self.scale = float(cfg.hand_scale)
        else:
            self.scale = float(self._robot_path_m.sum() / sum(NOMINAL_HUMAN_PATH_M))

        # Buffers for the optimiser (sub-model order).
        # Cold seed: half way along the synergy (off the limits and the straight-finger
        # singularity). Restart seeds: that with each joint that has no closing direction (a
        # thumb rotation choosing between fingers) at 20 % or 80 % of its range; the middle of
        # the limits; that with one joint at a time at 20 % or 80 % of its range.
        span = self.upper_rad - self.lower_rad
        mid_syn = 0.5 * (self.open_q_rad + self.closed_q_rad)
        mid_lim = self.lower_rad + 0.5 * span
        seeds = [mid_syn]
        ambiguous = np.flatnonzero(self.open_q_rad == self.closed_q_rad).tolist()
        for base, joints in ((mid_syn, ambiguous), (mid_lim, list(range(n)))):
            if base is mid_lim:
                seeds.append(mid_lim)
            for k in joints:
                for f in (0.2, 0.8):
                    s = base.copy()
                    s[k] = self.lower_rad[k] + f * span[k]
                    seeds.append(s)
        self._seeds = [self._to_model(s) for s in seeds]
        self._seed_next = 1 % len(self._seeds)
        self._restart_wait = 0
        self._restart_failures = 0
        self._restart_pause = _RESTART_PAUSE
        self._restart_floor_m = 0.0
        self.restart_count = 0
        """Solves re-run from another seed because the first stayed far from the targets."""
        self._q = self._seeds[0].copy()
        self._q_try = self._q.copy()
        self._q_start = self._q.copy()
        self._q_prev = self._q.copy()
        self._q_delta = self._q.copy()
        self._have_prev = False
        self._targets = np.zeros((3, 3))  # model frame
        self._err_out = np.zeros(9)  # the solution's tips - targets (thumb, index, middle)
        self._chain, self._topo, self._tip_table = kernel.chain_from_model(self._m, self._tip_fids)
        self._max_iterations = int(cfg.max_iterations)
        self._damping = float(cfg.damping)
        self._step_tol = float(cfg.step_tol_rad)
        self._pinch_threshold = float(cfg.pinch_threshold_m)
        # Cost weights: tips (identity), thumb-index and thumb-middle vectors, pinch prior.
        E = [np.zeros((3, 9)) for _ in FINGERS]
        for k in range(3):
            E[k][:, 3 * k : 3 * k + 3] = np.eye(3)
        d01, d02 = E[0] - E[1], E[0] - E[2]
        self._W_base: F64 = np.eye(9) + cfg.pair_weight * (d01.T @ d01 + d02.T @ d02)
        self._W_pinch: F64 = d01.T @ d01
        self._W = self._W_base.copy()
        self._init_cost_floor()
        self._b = np.zeros(9)
        self._c0 = 0.0
        self._beta = 0.0
        self._last = RetargetResult(self.open_q_rad.copy(), 0.0, 0, 0.0)
        self.held_count = 0
        """Steps whose input was not finite or degenerate (the last output was held)."""
        self._closure_q = self.open_q_rad.copy()
        # Compile (or load) the kernel for exactly these argument types now, not in a tick.
        q0 = self._q.copy()
        _retarget_targets(
            np.zeros((NUM_JOINTS, 3)),
            np.array([0.0, 0.0, 0.0, 1.0]),
            _WRIST_AND_TIPS,
            self.scale,
            self._R_model_human,
            self._p_model_wrist,
            self._pinch_threshold,
            self._targets,
        )
        self._targets[:] = self._tip_table[:, 1:4]
        self._solve()
        self._q[:] = q0
        self._err_out[:] = 0.0

    # --- setup helpers -------------------------------------------------------------------

    @staticmethod
    def _check_tree(model: pin.Model, hand: HandSpec) -> None:
        """Tip frames must hang below the wrist frame through hand joints only."""
        hand_ids = set(_hand_joint_ids(model, hand))
        wrist_joint = int(model.frames[_frame_id(model, hand, hand.wrist_frame)].parentJoint)
        if wrist_joint in hand_ids:
            raise RobotError(
                f"hand {hand.name}: wrist frame {hand.wrist_frame!r} moves with a finger"
            )
        for finger in FINGERS:
            j = int(model.frames[_frame_id(model, hand, hand.tip_frames[finger])].parentJoint)
            while j != wrist_joint:
                if j == 0 or j not in hand_ids:
                    raise RobotError(
                        f"hand {hand.name}: tip frame {hand.tip_frames[finger]!r} is not below"
                        f" wrist frame {hand.wrist_frame!r} through the hand's joints"
                    )
                j = int(model.parents[j])

    def _init_cost_floor(self) -> None:
        """Planar fingers (revolute joints with parallel axes) for :meth:`_cost_floor`."""
        m, d = self._m, self._d
        pin.computeJointJacobians(m, d, self._seeds[0])
        fingers: list[int] = []
        axes: list[F64] = []
        offsets: list[float] = []
        for k, fid in enumerate(self._tip_fids):
            tip = np.array(_update_frame(m, d, fid).translation)
            J = np.array(_frame_jacobian(m, d, fid, _LWA))
            ang = np.linalg.norm(J[3:], axis=0)
            chain = np.flatnonzero((ang > 1e-9) | (np.linalg.norm(J[:3], axis=0) > 1e-12))
            if chain.size == 0 or np.any(ang[chain] <= 1e-9):
                continue  # no joints, or a prismatic one
            ax = J[3:, chain] / ang[chain]
            if np.all(np.abs(ax.T.dot(ax[:, 0])) > 1.0 - 1e-9):
                fingers.append(k)
                axes.append(ax[:, 0].copy())
                offsets.append(float(ax[:, 0].dot(tip)))
        self._floor_fingers = fingers
        self._floor_axes = axes
        self._floor_offsets = offsets
        P = np.zeros((len(fingers), 9))
        for row, (k, a) in enumerate(zip(fingers, axes, strict=True)):
            P[row, 3 * k : 3 * k + 3] = a
        self._floor_G: F64 = (
            np.linalg.inv(P.dot(np.linalg.solve(self._W_base, P.T))) if fingers else P[:, :0]
        )

    def _to_model(self, q_hand: F64) -> F64:
        q = np.zeros(self._m.nq)
        q[self._perm] = q_hand
        return q

    def _robot_paths_m(self) -> F64:
        """Wrist -> joint origins -> tip path length per finger (flexion invariant), metres."""
        pin.framesForwardKinematics(self._m, self._d, self._to_model(self.open_q_rad))
        paths = np.zeros(3)
        for k, fid in enumerate(self._tip_fids):
            pts = self._chain_points_model(fid)
            paths[k] = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
        return paths

    def _chain_points_model(self, tip_fid: int) -> F64:
        """Wrist origin, the finger's joint origins (root first) and the tip, in model frame.

        Needs forward kinematics done on ``self._d``.
        """
        joints: list[int] = []
        j = int(self._m.frames[tip_fid].parentJoint)
        while j != 0:
            joints.append(j)
            j = int(self._m.parents[j])
        pts = [self._d.oMf[self._wrist_fid].translation]
        pts += [self._d.oMi[j].translation for j in reversed(joints)]
        pts.append(self._d.oMf[tip_fid].translation)
        return np.array(pts, dtype=np.float64)

    # --- public helpers ------------------------------------------------------------------

    def tip_positions_wrist_m(self, q_rad: F64) -> F64:
        """Robot thumb, index, middle tip positions ``(3, 3)`` in the wrist frame, metres."""
        pin.framesForwardKinematics(self._m, self._d, self._to_model(np.asarray(q_rad, float)))
        T_w = self._d.oMf[self._wrist_fid]
        return np.array([T_w.actInv(self._d.oMf[f]).translation for f in self._tip_fids])

    def chain_points_wrist_m(self, q_rad: F64) -> list[F64]:
        """Per finger (thumb, index, middle): wrist origin, joint origins, tip, ``(k, 3)``.

        In the wrist frame, metres. Used to build human hands with the robot's proportions.
        """
        pin.framesForwardKinematics(self._m, self._d, self._to_model(np.asarray(q_rad, float)))
        out = []
        for fid in self._tip_fids:
            pts = self._chain_points_model(fid)
            out.append((pts - self._p_model_wrist) @ self._R_model_wrist)
        return out

    #: the warm start, restart schedule and cost weights that carry from one step to the next
    CARRIED = (
        "_q",
        "_q_prev",
        "_have_prev",
        "_seed_next",
        "_restart_wait",
        "_restart_failures",
        "_restart_pause",
        "_restart_floor_m",
        "_beta",
        "_W",
        "_b",
        "_c0",
        "_err_out",
        "_closure_q",
        "scale",
    )

    def carry_state(self) -> dict[str, Any]:
        out = carry.capture(self, self.CARRIED)
        last = self._last
        out["last"] = [last.q_rad.tolist(), last.tip_err_m, last.iterations, last.pinch]
        return out

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        what = f"hand {self.hand.name}'s retargeter"
        carry.apply(self, self.CARRIED, state, what)
        last = state.get("last")
        if last is not None:
            q = np.asarray(last[0], dtype=np.float64)
            if q.shape != self._last.q_rad.shape:
                raise RecordingError(f"initial state of {what}: a last result of shape {q.shape}")
            self._last = RetargetResult(q, float(last[1]), int(last[2]), float(last[3]))

    def reset(self) -> None:
        """Forget the warm start: the next step starts from the cold seed (half closed)."""
        self._q[:] = self._seeds[0]
        self._have_prev = False
        self._seed_next = 1 % len(self._seeds)
        self._restart_wait = self._restart_failures = 0
        self._restart_pause = _RESTART_PAUSE
        self._restart_floor_m = 0.0
        self._last = RetargetResult(self.open_q_rad.copy(), 0.0, 0, 0.0)

    def calibrate(self, open_hand_positions_m: F64) -> float:
        """Set the scale from an operator's open hand; return the scale in use.

        ``open_hand_positions_m`` (26, 3): the operator's hand held open and flat. The scale is
        the robot's wrist-to-tip path length (through its finger joints) over the human's bone
        path length (wrist -> metacarpal -> ... -> tip), summed over thumb, index and middle.
        Non-finite or implausible input (human paths under 5 cm) leaves the scale unchanged.
        The result is clipped to [0.2, 5].
        """
        p = np.asarray(open_hand_positions_m, dtype=np.float64)
        if p.shape != (NUM_JOINTS, 3) or not np.all(np.isfinite(p)):
            log.warning("calibrate: need finite (26, 3) joint positions; scale unchanged")
            return self.scale
        human = sum(
            float(np.linalg.norm(np.diff(p[list(chain)], axis=0), axis=1).sum())
            for chain in _HUMAN_CHAINS
        )
        if human < 0.05:
            log.warning("calibrate: hand too small (%.3f m of bone path); scale unchanged", human)
            return self.scale
        self.scale = float(np.clip(self._robot_path_m.sum() / human, _SCALE_MIN, _SCALE_MAX))
        return self.scale

    def closure(self, value: float) -> F64:
        """Grasp synergy: 0 -> ``open_q_rad``, 1 -> ``closed_q_rad``, linear in between.

        ``value`` is clipped to [0, 1]; a non-finite value repeats the previous output.
        """
        if not math.isfinite(value):
            return self._closure_q.copy()
        v = min(max(float(value), 0.0), 1.0)
        self._closure_q = self.open_q_rad + v * (self.closed_q_rad - self.open_q_rad)
        return self._closure_q.copy()

    # --- the hot path --------------------------------------------------------------------

    def step(
        self,
        joint_positions_m: F64,
        joint_orientations_xyzw: F64,
        q_warm_rad: F64 | None = None,
    ) -> RetargetResult:
        """Retarget one tracked hand.

        ``joint_positions_m`` (26, 3) and ``joint_orientations_xyzw`` (26, 4): the hand in the
        robot frame (only the Wrist orientation and the wrist, tip positions are used).
        ``q_warm_rad`` (n,) is the starting guess; None continues from the previous result.
        Non-finite or degenerate input repeats the previous result with ``iterations=0`` and
        counts ``held_count``. Raises ``ValueError`` on wrong shapes (a caller bug).
        """
        p = joint_positions_m
        if p.shape != (NUM_JOINTS, 3) or joint_orientations_xyzw.shape != (NUM_JOINTS, 4):
            raise ValueError(
                f"hand joints must be (26, 3) positions and (26, 4) quaternions, got "
                f"{p.shape} and {joint_orientations_xyzw.shape}"
            )
        cfg = self.cfg
        # targets (model frame) = p_model_wrist + s R_model_human R_world_hw^T (tip - wrist)
        beta = float(
            _retarget_targets(
                _as_c(p),
                _as_c(joint_orientations_xyzw[WRIST]),
                _WRIST_AND_TIPS,
                self.scale,
                self._R_model_human,
                self._p_model_wrist,
                self._pinch_threshold,
                self._targets,
            )
        )
        if beta < 0.0:  # not finite, or no rotation
            return self._hold()

        q = self._q
        warm = False
        if q_warm_rad is not None:
            qw = np.asarray(q_warm_rad, dtype=np.float64)
            if qw.shape == (self._perm.size,) and np.isfinite(qw).all():
                q[self._perm] = qw
                warm = True
        np.copyto(self._q_start, q)
        if not warm and self._have_prev:
            # Continue the last motion: start from a linear extrapolation of the last two
            # results, unless they are far apart (a restart, a jump).
            delta = self._q_delta
            np.subtract(q, self._q_prev, out=delta)
            if max(delta.max(), -delta.min()) < _EXTRAPOLATE_MAX_RAD:
                q += delta
        self._set_weights(beta)
        cost, iters = self._solve()
        np.copyto(self._q_prev, self._q_start)
        self._have_prev = not warm

        # Recovery from local minima (a thumb rotated the wrong way): one more solve from the
        # next seed, kept only if it at least halves the cost (no flicker between near-equal
        # poses). After a whole round of seeds without a gain (targets out of reach), restarts
        # pause, for twice as long after each such round, and then need an error 1.5 times
        # the one that round ended with.
        # The pinch prior moves tips off their targets on purpose: no restarts while it acts.
        err = self._frame_err()
        if cfg.restart_tol_m <= 0.0 or err <= cfg.restart_tol_m:
            self._restart_pause = _RESTART_PAUSE
            self._restart_floor_m = 0.0
        elif beta > 0.0 or err <= cfg.restart_tol_m + 1.5 * self._restart_floor_m:
            pass
        elif self._restart_wait > 0:
            self._restart_wait -= 1
        else:
            best_q = self._q.copy()
            best_err = self._err_out.copy()
            self._q[:] = self._seeds[self._seed_next]
            self._seed_next = max(1, (self._seed_next + 1) % len(self._seeds))
            cost2, iters2 = self._solve()
            iters += iters2
            self.restart_count += 1
            if cost2 < 0.5 * cost:
                self._have_prev = False  # the restart's jump is no motion to continue
                err = self._frame_err()
                self._restart_failures = 0
            else:
                self._q[:] = best_q
                self._err_out[:] = best_err
                self._restart_failures += 1
                if (
                    self._restart_failures >= len(self._seeds) - 1
                    or self._cost_floor() >= 0.5 * cost
                ):
                    # Out of reach from every seed (or provably no pose halves the cost, so
                    # no other seed could be kept): only a clearly worse error retries.
                    self._restart_floor_m = err
                    self._restart_failures = 0
                    self._restart_wait = self._restart_pause
                    self._restart_pause = min(2 * self._restart_pause, _RESTART_PAUSE_MAX)
        q_hand = self._q.copy() if self._perm_identity else self._q[self._perm]
        if not math.isfinite(float(q_hand.sum())):  # cannot happen with finite input
            self._q[self._perm] = self._last.q_rad
            return self._hold()
        self._last = RetargetResult(q_hand, err, iters, beta)
        return RetargetResult(q_hand.copy(), err, iters, beta)

    def retarget(
        self, joint_positions_m: F64, joint_orientations_xyzw: F64, q_warm_rad: F64
    ) -> F64:
        """:class:`HandMapper`: :meth:`step`'s joint angles."""
        return self.step(joint_positions_m, joint_orientations_xyzw, q_warm_rad).q_rad

    def _cost_floor(self) -> float:
        """A lower bound of the cost (no pinch) over all poses, for the current targets.

        A finger whose joints all turn about parallel axes moves its tip in a fixed plane: the
        tip's offset from that plane along the axis is the same for every pose, and so is its
        error's component along the axis. The least cost with those components fixed and every
        other component free is ``0.5 l' G l`` (``_floor_G``). 0 without such fingers.
        """
        if not self._floor_fingers:
            return 0.0
        t = self._targets
        ell = [
            k - float(a.dot(t[f]))
            for f, a, k in zip(
                self._floor_fingers, self._floor_axes, self._floor_offsets, strict=True
            )
        ]
        v = np.array(ell)
        return 0.5 * float(v.dot(self._floor_G.dot(v)))

    def _frame_err(self) -> float:
        """Largest tip error (m) of the last solution."""
        x0, y0, z0, x1, y1, z1, x2, y2, z2 = self._err_out.tolist()
        return math.sqrt(
            max(
                x0 * x0 + y0 * y0 + z0 * z0,
                x1 * x1 + y1 * y1 + z1 * z1,
                x2 * x2 + y2 * y2 + z2 * z2,
            )
        )

    def _solve(self) -> tuple[float, int]:
        """Projected Levenberg-Marquardt from ``self._q`` (compiled: :mod:`kernels`).

        Returns (cost, iterations); leaves the solution in ``self._q`` and its tip errors in
        ``self._err_out``.
        """
        cost, iters = _kernel_solve(
            self._q,
            self._lo_m,
            self._hi_m,
            self._targets,
            self._W,
            self._b,
            self._c0,
            self._chain,
            self._topo,
            self._tip_table,
            self._max_iterations,
            self._damping,
            self._step_tol,
            self._err_out,
        )
        return float(cost), int(iters)

    def _hold(self) -> RetargetResult:
        self.held_count += 1
        last = self._last
        return RetargetResult(last.q_rad.copy(), last.tip_err_m, 0, last.pinch)

    def _set_weights(self, beta: float) -> None:
        """Cost weights for this step: 0.5 e'We + b'e + c0 with e = tips - targets (9,)."""
        if beta == 0.0 and self._beta == 0.0:
            return  # no pinch, as in the previous step: W = W_base, b = 0, c0 = 0 already
        self._beta = beta
        wp2 = self.cfg.pinch_weight * beta
        np.multiply(self._W_pinch, wp2, out=self._W)
        self._W += self._W_base
        d01 = self._targets[0] - self._targets[1]
        self._b[0:3] = wp2 * d01
        self._b[3:6] = -wp2 * d01
        self._c0 = 0.5 * wp2 * float(d01 @ d01)


class GripperMapper:
    """Parallel-jaw gripper: one opening from the human pinch or a trigger.

    The opening fraction is 0 (closed) .. 1 (open); joint targets interpolate between the
    hand's ``closed_q_rad`` and ``open_q_rad``, which default to the lower and upper joint limits
    (prismatic fingers: upper = apart). Values are in each joint's unit (m or rad).
    """

    def __init__(self, model: pin.Model, hand: HandSpec, cfg: RetargetConfig) -> None:
        if hand.kind != "gripper":
            raise RobotError(
                f"hand {hand.name}: GripperMapper needs kind 'gripper', got {hand.kind!r}"
            )
        if cfg.gripper_open_pinch_m <= cfg.gripper_closed_pinch_m:
            raise RobotError(
                f"retarget.gripper_open_pinch_m ({cfg.gripper_open_pinch_m}) must exceed "
                f"gripper_closed_pinch_m ({cfg.gripper_closed_pinch_m})"
            )
        self.hand = hand
        self.cfg = cfg
        ids = _hand_joint_ids(model, hand)
        qi = np.array([model.idx_qs[j] for j in ids], dtype=np.intp)
        self.lower: F64 = np.array(model.lowerPositionLimit[qi], dtype=np.float64)
        self.upper: F64 = np.array(model.upperPositionLimit[qi], dtype=np.float64)
        if not (np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper))):
            raise RobotError(f"hand {hand.name}: gripper joint limits must be finite")
        n = len(ids)
        if hand.open_q_rad.size == n and hand.closed_q_rad.size == n:
            self.open_q: F64 = np.clip(hand.open_q_rad, self.lower, self.upper)
            self.closed_q: F64 = np.clip(hand.closed_q_rad, self.lower, self.upper)
        else:
            self.open_q, self.closed_q = self.upper.copy(), self.lower.copy()
        self._last_q = self.open_q.copy()
        self.held_count = 0

    CARRIED = ("_last_q",)

    def carry_state(self) -> dict[str, Any]:
        return carry.capture(self, self.CARRIED)

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        carry.apply(self, self.CARRIED, state, f"gripper {self.hand.name}")

    @property
    def open_q_rad(self) -> F64:
        """Joint targets fully open (closure 0)."""
        return self.open_q

    @property
    def closed_q_rad(self) -> F64:
        """Joint targets fully closed (closure 1)."""
        return self.closed_q

    def retarget(
        self, joint_positions_m: F64, joint_orientations_xyzw: F64, q_warm_rad: F64
    ) -> F64:
        """:class:`HandMapper`: :meth:`from_pinch` (orientations and warm start unused)."""
        return self.from_pinch(joint_positions_m)

    def opening_from_pinch(self, joint_positions_m: F64) -> float:
        """Opening fraction 0..1 from the thumb-index tip distance; NaN if not finite."""
        p = joint_positions_m
        d = float(np.linalg.norm(p[THUMB_TIP] - p[INDEX_TIP]))
        if not math.isfinite(d):
            return math.nan
        c = self.cfg
        return min(
            max(
                (d - c.gripper_closed_pinch_m)
                / (c.gripper_open_pinch_m - c.gripper_closed_pinch_m),
                0.0,
            ),
            1.0,
        )

    def from_pinch(self, joint_positions_m: F64) -> F64:
        """Joint targets (n,) from a tracked hand (26, 3) in metres; monotonic in the pinch.

        Non-finite input repeats the previous output.
        """
        opening = self.opening_from_pinch(joint_positions_m)
        if not math.isfinite(opening):
            self.held_count += 1
            return self._last_q.copy()
        return self.closure(1.0 - opening)

    def closure(self, value: float) -> F64:
        """Joint targets (n,) for a closure 0 (open) .. 1 (closed), e.g. the trigger."""
        if not math.isfinite(value):
            self.held_count += 1
            return self._last_q.copy()
        v = min(max(float(value), 0.0), 1.0)
        self._last_q = self.open_q + v * (self.closed_q - self.open_q)
        return self._last_q.copy()


def make_retargeter(model: pin.Model, hand: HandSpec, cfg: RetargetConfig) -> HandMapper:
    """The :class:`HandMapper` for ``hand.kind``."""
    if hand.kind == "fingertips":
        return DexRetargeter(model, hand, cfg)
    if hand.kind == "gripper":
        return GripperMapper(model, hand, cfg)
    raise RobotError(f"hand {hand.name}: no mapper for kind {hand.kind!r}")


def synthesize_human_hand(
    retargeter: DexRetargeter,
    q_rad: F64,
    scale: float,
    pos_world_wrist_m: F64,
    quat_world_wrist_xyzw: F64,
) -> tuple[F64, F64]:
    """A 26-joint human hand whose retargeting at ``scale`` reproduces the robot pose ``q_rad``.

    The thumb, index and middle joints sit at the robot's joint origins divided by ``scale``
    (extra OpenXR joints are put on the segments, so bone path lengths are the robot's / scale);
    ring and little copy the middle finger, stepped away from the index. Every joint gets the
    wrist's orientation. Returns positions (26, 3) m and orientations (26, 4) ``quat_xyzw`` in
    the robot frame, with the wrist at ``pos_world_wrist_m``. For tests and benchmarks.
    """
    R_wh = retargeter.R_wrist_human
    chains = [(c @ R_wh) / scale for c in retargeter.chain_points_wrist_m(q_rad)]  # human frame
    h = np.zeros((NUM_JOINTS, 3))
    thumb, index, middle = chains
    h[list(THUMB_CHAIN)] = _resample(thumb, len(THUMB_CHAIN))
    h[list(INDEX_CHAIN)] = _resample(index, len(INDEX_CHAIN))
    h[list(MIDDLE_CHAIN)] = _resample(middle, len(MIDDLE_CHAIN))
    step = h[list(MIDDLE_CHAIN)] - h[list(INDEX_CHAIN)]
    step[0] = 0.0
    h[list(RING_CHAIN)] = h[list(MIDDLE_CHAIN)] + step
    h[list(LITTLE_CHAIN)] = h[list(MIDDLE_CHAIN)] + 2.0 * step
    h[PALM] = 0.5 * (h[WRIST] + h[MIDDLE_CHAIN[2]])
    R_world_hw = matrix_from_xyzw(np.asarray(quat_world_wrist_xyzw, dtype=np.float64))
    pos = h @ R_world_hw.T + np.asarray(pos_world_wrist_m, dtype=np.float64)
    quat = np.tile(xyzw_from_matrix(R_world_hw), (NUM_JOINTS, 1))
    return pos, quat


def _resample(points: F64, count: int) -> F64:
    """``count`` points on the polyline ``points`` keeping every vertex (so the path length).

    Extra points are inserted at segment midpoints, longest segment first.
    """
    pts = [p for p in points]
    while len(pts) < count:
        lengths = [float(np.linalg.norm(pts[i + 1] - pts[i])) for i in range(len(pts) - 1)]
        i = int(np.argmax(lengths))
        pts.insert(i + 1, 0.5 * (pts[i] + pts[i + 1]))
    if len(pts) > count:
        raise ValueError(f"chain has {len(pts)} points, more than {count} joints")
    return np.array(pts)
