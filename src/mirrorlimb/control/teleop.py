"""Operator intent: what the operator wants each arm and hand to do this tick.

One :class:`ArmTeleop` per arm turns the newest input sample (a controller or a tracked hand,
already in the robot frame) into a wrist target, a hand command and operator events. It knows
nothing of IK or physics: the robot's measured wrist pose comes in when needed (to anchor an
engagement), and its output goes to the gate.

Handle (controller) mode — the mapping, all buttons xr-standard indices, configurable in
``[teleop]``:

- squeeze (1) held = engaged (deadman). On engage the wrist target starts at the robot's current
  wrist pose and then follows the controller's motion relative to the engage point, scaled by
  ``motion_scale``; orientation follows the controller's rotation relative to the engage point.
  Release = hold where it is.
- thumbstick x / y (axes 2 / 3), while engaged: wrist yaw / pitch fine-tune; A/X (4) and B/Y (5)
  held: roll + / -. Thumbstick press (3) resets the fine-tune.
- trigger (0, analog): hand closure 0..1 (Dex3 grasp synergy, or gripper width), while engaged;
  the closure holds when released.
- not engaged: thumbstick press + trigger held = move this arm slowly home.
- recording, left controller, not engaged: X (4) = start, Y (5) = stop and save, thumbstick press
  held ``discard_hold_ms`` (trigger released) = discard.
- scene, right controller, not engaged: A (4) and B (5) held together ``reset_hold_ms`` = put
  the robot home and lay the scene out anew (the daemon refuses it while an arm is engaged).

Gesture (hand) mode: the wrist target follows the hand's Wrist joint relative to engagement, the
fingers are retargeted while engaged. Engagement toggles when the thumb and little fingertips
are held together (``gesture_pinch_m``) for ``gesture_hold_ms`` — a gesture that no grasp of a
three-fingered Dex3 hand needs — or from the page / ``POST /api/engage``.

Tracking lost or stale input -> hold (``target`` stays where it was; nothing drifts).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mirrorlimb import carry
from mirrorlimb.config import TeleopConfig
from mirrorlimb.geometry import (
    F64,
    conjugate_tuple_xyzw,
    multiply_tuple_xyzw,
    normalize_tuple_xyzw,
    rotvec_from_tuple_xyzw,
    tuple_xyzw,
    tuple_xyzw_from_rotvec,
)
from mirrorlimb.wire.hand_topology import LITTLE_TIP, THUMB_TIP
from mirrorlimb.wire.schema import Hand, Handle

AXIS_STICK_X = 2
AXIS_STICK_Y = 3


class Source(enum.Enum):
    NONE = "none"
    HANDLE = "handle"
    HAND = "hand"


class Event(enum.Enum):
    RECORD_START = "record_start"
    RECORD_STOP = "record_stop"
    RECORD_DISCARD = "record_discard"
    SCENE_RESET = "scene_reset"


@dataclass(slots=True)
class ArmIntent:
    """What teleop wants for one arm this tick (reused between ticks: read, do not keep).

    ``target_pos_m`` / ``target_quat_xyzw`` are valid when ``has_target``; ``fresh`` says a new
    input sample arrived this tick (the gate sees only fresh samples). ``theta`` holds the
    operator's raw angles for the arm gate's layer 3: the input's rotation vector relative to
    the engage point (rad) and, in handle mode, the closure input (0 in hand mode; finger
    angles go to the hand gate, computed from ``hand_joints_m``). ``home`` asks for a slow move
    home.
    """

    source: Source = Source.NONE
    engaged: bool = False
    fresh: bool = False
    has_target: bool = False
    target_pos_m: F64 = field(default_factory=lambda: np.zeros(3))
    target_quat_xyzw: F64 = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    closure: float = 0.0
    hand_joints_m: F64 | None = None
    hand_quats_xyzw: F64 | None = None
    theta: F64 = field(default_factory=lambda: np.zeros(4))
    home: bool = False
    events: list[Event] = field(default_factory=list)
    engaged_changed: bool = False


def _pressed(h: Handle, index: int, threshold: float) -> bool:
    if index >= len(h.buttons):
        return False
    b = h.buttons[index]
    return b.pressed or b.value >= threshold


def _value(h: Handle, index: int) -> float:
    return h.buttons[index].value if index < len(h.buttons) else 0.0


def _axis(h: Handle, index: int) -> float:
    return float(h.axes[index]) if index < h.axes.size else 0.0


def _clip(v: float, lo: float, hi: float) -> float:
    """``np.clip`` of one float (NaN passes through; ties keep ``v``)."""
    if v != v:
        return v
    t = v if v >= lo else lo
    return t if t <= hi else hi


class ArmTeleop:
    """Operator intent for one arm (``side`` "left" or "right").

    ``home_pos_m`` is the wrist's home position, the centre of the workspace box.
    ``motion_scale``: robot wrist metres per operator metre (rotations stay 1:1). Engaging
    anchors the input to the robot's current wrist, so releasing and re-engaging (clutching)
    moves the anchor, never the robot.
    """

    def __init__(
        self,
        cfg: TeleopConfig,
        side: str,
        home_pos_m: F64,
        rate_hz: float,
        motion_scale: float | None = None,
    ) -> None:
        if side not in ("left", "right"):
            raise ValueError(f"side {side!r} must be 'left' or 'right'")
        self.cfg = cfg
        self.side = side
        self.mode = cfg.mode_left if side == "left" else cfg.mode_right
        # robot metres per operator metre: given (the robot's default), else the config's (0 in
        # the config means "the robot's", which the pipeline resolves; alone it is 1:1)
        self.motion_scale = float(motion_scale or cfg.motion_scale or 1.0)
        self._dt_s = 1.0 / rate_hz
        self._period_ns = round(1e9 / rate_hz)
        # the time this step covers: a whole tick, or less for a step on input arrival
        # (Pipeline.react) and the tick after it
        self._step_dt_s = self._dt_s
        self._last_step_ns: int | None = None
        self._home = np.asarray(home_pos_m, dtype=np.float64).copy()
        self._lo = self._home - cfg.workspace_half_extent_m
        self._hi = self._home + cfg.workspace_half_extent_m
        self._lo[2] = max(self._lo[2], cfg.workspace_min_z_m)
        self._lo_list: list[float] = self._lo.tolist()
        self._hi_list: list[float] = self._hi.tolist()
        self.intent = ArmIntent()
        # engagement anchors
        self._anchor_in_pos = np.zeros(3)
        self._anchor_in_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._anchor_robot_pos = np.zeros(3)
        self._anchor_robot_quat = np.array([0.0, 0.0, 0.0, 1.0])
        self._finetune_rad = np.zeros(3)  # roll (x), pitch (y), yaw (z), wrist-local
        self._external_engage: bool | None = None
        self._squeeze_blocked = False
        self._prev_buttons: tuple[bool, ...] = ()
        self._discard_since_ns: int | None = None
        self._discard_fired = False
        self._reset_since_ns: int | None = None
        self._reset_fired = False
        self._pinch_since_ns: int | None = None
        self._pinch_latched = False
        self._gesture_engaged = False
        self._last_source = Source.NONE
        self.clipped = 0  # wrist targets clipped to the workspace

    # -- external control -----------------------------------------------------------------

    def request_engage(self, engaged: bool) -> None:
        """Engage or disengage from outside (page button, ``POST /api/engage``)."""
        self._external_engage = engaged

    def restore_last_step(self, t_ns: int | None) -> None:
        """When the last step ran (replay of an episode started mid-session)."""
        self._last_step_ns = t_ns

    def reset_finetune(self) -> None:
        self._finetune_rad[:] = 0.0

    #: what carries from one step to the next (an episode's initial state; see mirrorlimb.carry)
    CARRIED = (
        "_step_dt_s",
        "_last_step_ns",
        "_anchor_in_pos",
        "_anchor_in_quat",
        "_anchor_robot_pos",
        "_anchor_robot_quat",
        "_finetune_rad",
        "_external_engage",
        "_squeeze_blocked",
        "_prev_buttons",
        "_discard_since_ns",
        "_discard_fired",
        "_reset_since_ns",
        "_reset_fired",
        "_pinch_since_ns",
        "_pinch_latched",
        "_gesture_engaged",
        "_last_source",
    )
    #: the intent fields a step does not rewrite before reading
    INTENT_CARRIED = (
        "source",
        "engaged",
        "has_target",
        "target_pos_m",
        "target_quat_xyzw",
        "closure",
        "theta",
    )

    def carry_state(self) -> dict[str, Any]:
        """What the next step depends on besides its input (:mod:`mirrorlimb.carry`)."""
        out = carry.capture(self, self.CARRIED)
        out["intent"] = carry.capture(self.intent, self.INTENT_CARRIED)
        return out

    def restore_carry(self, state: Mapping[str, Any]) -> None:
        """Put back a :meth:`carry_state` (replay of an episode started mid-session)."""
        what = f"the {self.side} arm's teleop"
        carry.apply(self, self.CARRIED, state, what)
        carry.apply(self.intent, self.INTENT_CARRIED, state.get("intent", {}), what)

    # -- per tick ---------------------------------------------------------------------------

    def step(
        self,
        t_ns: int,
        handle: Handle | None,
        hand: Hand | None,
        handle_fresh: bool,
        hand_fresh: bool,
        wrist_pos_m: F64,
        wrist_quat_xyzw: F64,
    ) -> ArmIntent:
        """One step: a control tick, or a step on input arrival between ticks. ``handle``/
        ``hand`` are the newest non-stale samples (None when stale or missing); ``*_fresh`` say
        whether each arrived since the last step. ``wrist_*`` is the robot's current wrist pose
        (world frame), used to anchor an engagement. Rates (the fine-tune) integrate over the
        time since the last step, at most one tick period."""
        last = self._last_step_ns
        self._last_step_ns = t_ns
        if last is None or t_ns - last >= self._period_ns:
            self._step_dt_s = self._dt_s
        else:
            self._step_dt_s = max(0, t_ns - last) / 1e9
        it = self.intent
        it.events.clear()
        it.fresh = False
        it.home = False
        it.engaged_changed = False
        it.hand_joints_m = None
        it.hand_quats_xyzw = None
        source = self._pick_source(handle, hand)
        if source is not self._last_source and it.engaged:
            # switching input device mid-engagement: re-anchor so nothing jumps
            self._set_engaged(False)
        self._last_source = source
        it.source = source
        if source is Source.HANDLE:
            assert handle is not None
            self._step_handle(t_ns, handle, handle_fresh, wrist_pos_m, wrist_quat_xyzw)
        elif source is Source.HAND:
            assert hand is not None
            self._step_hand(t_ns, hand, hand_fresh, wrist_pos_m, wrist_quat_xyzw)
        else:
            # nothing tracked or stale: hold; an external engage waits for input
            self._prev_buttons = ()
        return it

    def _pick_source(self, handle: Handle | None, hand: Hand | None) -> Source:
        if self.mode == "handle":
            return Source.HANDLE if handle is not None else Source.NONE
        if self.mode == "hand":
            return Source.HAND if hand is not None else Source.NONE
        if handle is not None:
            return Source.HANDLE
        return Source.HAND if hand is not None else Source.NONE

    def _set_engaged(self, engaged: bool) -> None:
        if engaged != self.intent.engaged:
            self.intent.engaged = engaged
            self.intent.engaged_changed = True

    def _anchor(self, in_pos: F64, in_quat: F64, wrist_pos_m: F64, wrist_quat: F64) -> None:
        self._anchor_in_pos[:] = in_pos
        self._anchor_in_quat[:] = in_quat
        self._anchor_robot_pos[:] = wrist_pos_m
        self._anchor_robot_quat[:] = wrist_quat
        it = self.intent
        it.target_pos_m[:] = wrist_pos_m
        it.target_quat_xyzw[:] = wrist_quat
        it.has_target = True

    def _follow(self, in_pos: F64, in_quat: F64) -> None:
        it = self.intent
        scale = self.motion_scale
        ip = in_pos.tolist()
        ai = self._anchor_in_pos.tolist()
        ar = self._anchor_robot_pos.tolist()
        lo = self._lo_list
        hi = self._hi_list
        tp = it.target_pos_m
        clipped = False
        for i in range(3):
            v = ar[i] + (ip[i] - ai[i]) * scale
            c = _clip(v, lo[i], hi[i])
            if c != v:  # also NaN, as np.array_equal
                clipped = True
            tp[i] = c
        if clipped:
            self.clipped += 1
        if self.cfg.position_only:
            it.target_quat_xyzw[:] = self._anchor_robot_quat
        else:
            # world-frame rotation of the input since engage, applied to the anchored wrist,
            # then the wrist-local fine-tune
            r_delta = multiply_tuple_xyzw(
                tuple_xyzw(in_quat), conjugate_tuple_xyzw(tuple_xyzw(self._anchor_in_quat))
            )
            q = multiply_tuple_xyzw(r_delta, tuple_xyzw(self._anchor_robot_quat))
            fx, fy, fz = self._finetune_rad.tolist()
            if fx or fy or fz:
                q = multiply_tuple_xyzw(q, tuple_xyzw_from_rotvec((fx, fy, fz)))
            tq = it.target_quat_xyzw
            tq[0], tq[1], tq[2], tq[3] = normalize_tuple_xyzw(q)
        it.has_target = True

    def _step_handle(
        self, t_ns: int, h: Handle, fresh: bool, wrist_pos_m: F64, wrist_quat: F64
    ) -> None:
        cfg = self.cfg
        it = self.intent
        it.fresh = fresh
        squeeze = _pressed(h, cfg.engage_button, cfg.engage_threshold)
        # The squeeze is a deadman: the page/API can disengage a held squeeze, and then the
        # squeeze must be released and pressed again; it cannot engage without the squeeze.
        if self._external_engage is False:
            self._squeeze_blocked = True
        self._external_engage = None
        if not squeeze:
            self._squeeze_blocked = False
        squeeze = squeeze and not self._squeeze_blocked
        thr = cfg.engage_threshold
        buttons = tuple([b.pressed or b.value >= thr for b in h.buttons])
        prev = self._prev_buttons
        self._prev_buttons = buttons

        def edge(i: int) -> bool:
            return i < len(buttons) and buttons[i] and not (i < len(prev) and prev[i])

        pos, quat = h.pose.position, h.pose.orientation_xyzw
        if squeeze and not it.engaged:
            self._set_engaged(True)
            self._anchor(pos, quat, wrist_pos_m, wrist_quat)
        elif not squeeze and it.engaged:
            self._set_engaged(False)

        if it.engaged:
            self._finetune(h)
            if edge(cfg.reset_button):
                self.reset_finetune()
            it.closure = _clip(float(_value(h, cfg.closure_button)), 0.0, 1.0)
            self._follow(pos, quat)
        else:
            trigger = _value(h, cfg.closure_button) >= cfg.engage_threshold
            stick = _pressed(h, cfg.reset_button, cfg.engage_threshold)
            it.home = stick and trigger
            if self.side == "left":
                self._record_buttons(
                    t_ns,
                    edge(cfg.roll_plus_button),
                    edge(cfg.roll_minus_button),
                    stick and not trigger,
                )
            else:
                self._reset_chord(
                    t_ns,
                    _pressed(h, cfg.roll_plus_button, cfg.engage_threshold)
                    and _pressed(h, cfg.roll_minus_button, cfg.engage_threshold),
                )
        th = it.theta
        th[0], th[1], th[2] = rotvec_from_tuple_xyzw(
            multiply_tuple_xyzw(
                tuple_xyzw(quat), conjugate_tuple_xyzw(tuple_xyzw(self._anchor_in_quat))
            )
        )
        th[3] = _value(h, cfg.closure_button)

    def _finetune(self, h: Handle) -> None:
        cfg = self.cfg
        step = cfg.finetune_rate_rad_s * self._step_dt_s
        sx, sy = _axis(h, AXIS_STICK_X), _axis(h, AXIS_STICK_Y)
        dz = cfg.stick_deadzone
        # stick right -> yaw right (negative about +Z); stick forward (y < 0) -> pitch down
        fx, fy, fz = self._finetune_rad.tolist()
        if abs(sx) > dz:
            fz -= step * (sx - math.copysign(1.0, sx) * dz) / (1.0 - dz)
        if abs(sy) > dz:
            fy -= step * (sy - math.copysign(1.0, sy) * dz) / (1.0 - dz)
        if _pressed(h, cfg.roll_plus_button, cfg.engage_threshold):
            fx += step
        if _pressed(h, cfg.roll_minus_button, cfg.engage_threshold):
            fx -= step
        lim = cfg.finetune_max_rad
        ft = self._finetune_rad
        ft[0], ft[1], ft[2] = _clip(fx, -lim, lim), _clip(fy, -lim, lim), _clip(fz, -lim, lim)

    def _record_buttons(
        self, t_ns: int, start_edge: bool, stop_edge: bool, discard_held: bool
    ) -> None:
        it = self.intent
        if start_edge:
            it.events.append(Event.RECORD_START)
        if stop_edge:
            it.events.append(Event.RECORD_STOP)
        if discard_held:
            if self._discard_since_ns is None:
                self._discard_since_ns = t_ns
            held_ms = (t_ns - self._discard_since_ns) / 1e6
            if held_ms >= self.cfg.discard_hold_ms and not self._discard_fired:
                it.events.append(Event.RECORD_DISCARD)
                self._discard_fired = True
        else:
            self._discard_since_ns = None
            self._discard_fired = False

    def _reset_chord(self, t_ns: int, held: bool) -> None:
        """A + B held ``reset_hold_ms``: one SCENE_RESET event per hold."""
        if not held:
            self._reset_since_ns = None
            self._reset_fired = False
            return
        if self._reset_since_ns is None:
            self._reset_since_ns = t_ns
        if (t_ns - self._reset_since_ns) / 1e6 >= self.cfg.reset_hold_ms and not self._reset_fired:
            self.intent.events.append(Event.SCENE_RESET)
            self._reset_fired = True

    def _step_hand(
        self, t_ns: int, hand: Hand, fresh: bool, wrist_pos_m: F64, wrist_quat: F64
    ) -> None:
        cfg = self.cfg
        it = self.intent
        it.fresh = fresh
        tips = hand.joint_positions
        d = tips[THUMB_TIP] - tips[LITTLE_TIP]
        # sqrt of the dot product: exactly what np.linalg.norm computes for a vector
        pinch = math.sqrt(float(d.dot(d))) < cfg.gesture_pinch_m
        if pinch:
            if self._pinch_since_ns is None:
                self._pinch_since_ns = t_ns
            if (
                not self._pinch_latched
                and (t_ns - self._pinch_since_ns) / 1e6 >= cfg.gesture_hold_ms
            ):
                self._gesture_engaged = not self._gesture_engaged
                self._pinch_latched = True
        else:
            self._pinch_since_ns = None
            self._pinch_latched = False
        if self._external_engage is not None:
            self._gesture_engaged = self._external_engage
            self._external_engage = None
        want = self._gesture_engaged
        pos, quat = hand.pose.position, hand.pose.orientation_xyzw
        if want and not it.engaged:
            self._set_engaged(True)
            self._anchor(pos, quat, wrist_pos_m, wrist_quat)
        elif not want and it.engaged:
            self._set_engaged(False)
        if it.engaged:
            self._follow(pos, quat)
            it.hand_joints_m = hand.joint_positions
            it.hand_quats_xyzw = hand.joint_orientations_xyzw
        th = it.theta
        th[0], th[1], th[2] = rotvec_from_tuple_xyzw(
            multiply_tuple_xyzw(
                tuple_xyzw(quat), conjugate_tuple_xyzw(tuple_xyzw(self._anchor_in_quat))
            )
        )
        th[3] = 0.0
