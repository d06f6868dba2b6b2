"""A kinematic human hand that produces the 26 OpenXR joints, for tests, the demo and benchmarks.

The hand is built in the *wrist frame* of a right hand, expressed in robot conventions:
+X from the wrist towards the fingertips, +Y towards the thumb, +Z out of the back of the hand.
Every joint's local frame follows the same rule as the OpenXR joints re-expressed in the robot
frame: local +X along the bone towards the fingertip, local +Z out of the back of the finger
(OpenXR's -Z fingertip / +Y back of hand, mapped by the Unity/WebXR -> robot conversion).

A left hand is the mirror image of the right one through the wrist's X-Z plane: positions have
their Y negated and joint rotations ``R`` become ``M R M`` with ``M = diag(1, -1, 1)``, which
keeps local +X towards the fingertip and +Z out of the back of the hand (so at an identity wrist
the left thumb points towards -Y). The wrist pose then places the hand in the robot frame.

Joint orientations are those of the bone that starts at the joint (the tip takes the distal
bone's); the Palm joint sits half-way along the middle metacarpal with its orientation.

Bone lengths are fixed per hand (an adult hand, ~19 cm wrist to middle tip) and do not depend
on the shape: only joint angles change between presets.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import socket
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from mirrorlimb.geometry import F64, matrix_from_xyzw, xyzw_from_matrix
from mirrorlimb.wire import frames, hand_packet
from mirrorlimb.wire.hand_topology import (
    FINGER_CHAINS,
    FINGER_TIPS,
    FINGERS,
    NUM_JOINTS,
    OPENXR_JOINT_NAMES,
    PALM,
    WRIST,
)

log = logging.getLogger(__name__)

#: OpenXR index of each finger's first joint (metacarpal); the thumb has 4 joints, others 5.
FINGER_FIRST_JOINT = {f: chain[1] for f, chain in zip(FINGERS, FINGER_CHAINS, strict=True)}
#: OpenXR indices of the five fingertips, thumb first.
TIP_JOINTS: tuple[int, ...] = FINGER_TIPS

# Right-hand geometry in the wrist frame (m). Finger metacarpal bases (the OpenXR *Metacarpal*
# joints, near the carpals) and knuckles (the *Proximal* joints); the metacarpal bone joins them.
_MC_BASE_M: F64 = np.array(
    [
        [0.008, 0.012, 0.000],  # index
        [0.008, 0.003, 0.000],  # middle
        [0.008, -0.007, -0.001],  # ring
        [0.008, -0.015, -0.003],  # little
    ]
)
_KNUCKLE_M: F64 = np.array(
    [
        [0.078, 0.024, 0.000],
        [0.080, 0.004, 0.000],
        [0.074, -0.015, -0.002],
        [0.066, -0.032, -0.006],
    ]
)
#: Proximal, intermediate, distal phalanx lengths (m) of index, middle, ring, little.
_PHALANX_M: F64 = np.array(
    [
        [0.040, 0.024, 0.021],
        [0.045, 0.028, 0.022],
        [0.042, 0.026, 0.021],
        [0.033, 0.019, 0.019],
    ]
)
#: Thumb: carpometacarpal joint position (m) and metacarpal, proximal, distal lengths (m).
_THUMB_BASE_M: F64 = np.array([0.020, 0.022, -0.012])
_THUMB_BONES_M: F64 = np.array([0.045, 0.032, 0.027])
#: The thumb's rest frame: yawed towards the thumb side, rolled so that flexing curls it
#: across the palm (rad).
_THUMB_YAW_RAD = 0.55
_THUMB_ROLL_RAD = -1.0
#: How much of ``spread_rad`` each finger's knuckle abducts (index out, little most).
_SPREAD_FACTOR: F64 = np.array([1.0, 0.0, -1.0, -1.8])
_MIRROR = np.diag([1.0, -1.0, 1.0])


def _rot_x(a: float) -> F64:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> F64:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> F64:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _frame_along(x_dir: F64) -> F64:
    """A rotation whose +X is ``x_dir`` and whose +Z is as close to the wrist's +Z as possible."""
    x = x_dir / np.linalg.norm(x_dir)
    y = np.cross(np.array([0.0, 0.0, 1.0]), x)
    y /= np.linalg.norm(y)
    z = np.cross(x, y)
    return np.stack([x, y, z], axis=1)


_MC_FRAMES: tuple[F64, ...] = tuple(_frame_along(_KNUCKLE_M[i] - _MC_BASE_M[i]) for i in range(4))
_MC_LENGTH_M: F64 = np.linalg.norm(_KNUCKLE_M - _MC_BASE_M, axis=1)
_THUMB_REST: F64 = _rot_z(_THUMB_YAW_RAD) @ _rot_x(_THUMB_ROLL_RAD)


def bone_lengths_m() -> dict[str, tuple[float, ...]]:
    """The fixed bone lengths (m) per finger, metacarpal first (thumb: 3 bones, others 4)."""
    out: dict[str, tuple[float, ...]] = {"thumb": tuple(float(v) for v in _THUMB_BONES_M)}
    for i, name in enumerate(FINGERS[1:]):
        out[name] = (float(_MC_LENGTH_M[i]), *(float(v) for v in _PHALANX_M[i]))
    return out


@dataclass(frozen=True)
class HandShape:
    """Joint angles of one hand (rad).

    ``flexion_rad`` is (5, 3), rows thumb, index, middle, ring, little. Thumb columns: flexion
    at the carpometacarpal joint, the metacarpophalangeal joint and the interphalangeal joint;
    other fingers: at the knuckle (MCP), the middle joint (PIP) and the last joint (DIP).
    Positive flexion curls towards the palm. ``thumb_abduction_rad`` swings the thumb away from
    the index (positive: further out); ``spread_rad`` fans the four fingers apart at the
    knuckles (the middle finger stays straight).
    """

    flexion_rad: F64 = field(default_factory=lambda: np.zeros((5, 3)))
    thumb_abduction_rad: float = 0.0
    spread_rad: float = 0.0

    def __post_init__(self) -> None:
        flex = np.array(self.flexion_rad, dtype=np.float64)
        if flex.shape != (5, 3) or not np.all(np.isfinite(flex)):
            raise ValueError(f"flexion_rad must be a finite (5, 3) array, got {flex.shape}")
        flex.setflags(write=False)
        object.__setattr__(self, "flexion_rad", flex)
        for name in ("thumb_abduction_rad", "spread_rad"):
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v}")
            object.__setattr__(self, name, v)


def _shape(rows: list[list[float]], abduction: float, spread: float) -> HandShape:
    return HandShape(np.array(rows, dtype=np.float64), abduction, spread)


#: Named hand shapes.
PRESETS: dict[str, HandShape] = {
    "open": _shape([[0.0, 0.0, 0.0]] * 5, 0.10, 0.10),
    "relaxed": _shape(
        [
            [0.15, 0.20, 0.20],
            [0.25, 0.40, 0.25],
            [0.30, 0.45, 0.30],
            [0.35, 0.50, 0.30],
            [0.40, 0.55, 0.30],
        ],
        0.15,
        0.04,
    ),
    "pinch": _shape(
        [
            [0.40, 0.20, 0.60],
            [0.70, 0.90, 0.45],
            [0.35, 0.50, 0.30],
            [0.40, 0.55, 0.30],
            [0.45, 0.60, 0.30],
        ],
        0.40,
        0.0,
    ),
    "fist": _shape(
        [
            [0.70, 0.60, 0.70],
            [1.50, 1.70, 1.00],
            [1.50, 1.70, 1.00],
            [1.50, 1.70, 1.00],
            [1.50, 1.70, 1.00],
        ],
        -0.30,
        0.0,
    ),
    "point": _shape(
        [
            [0.70, 0.60, 0.70],
            [0.0, 0.05, 0.05],
            [1.50, 1.70, 1.00],
            [1.50, 1.70, 1.00],
            [1.50, 1.70, 1.00],
        ],
        -0.30,
        0.0,
    ),
}


def interpolate(shape_a: HandShape, shape_b: HandShape, s: float) -> HandShape:
    """The shape a fraction ``s`` in [0, 1] of the way from ``shape_a`` to ``shape_b``."""
    s = min(max(float(s), 0.0), 1.0)
    return HandShape(
        (1.0 - s) * shape_a.flexion_rad + s * shape_b.flexion_rad,
        (1.0 - s) * shape_a.thumb_abduction_rad + s * shape_b.thumb_abduction_rad,
        (1.0 - s) * shape_a.spread_rad + s * shape_b.spread_rad,
    )


def _right_hand_local(shape: HandShape) -> tuple[F64, F64]:
    """Positions (26, 3) m and rotation matrices (26, 3, 3) of a right hand in its wrist frame."""
    pos = np.zeros((NUM_JOINTS, 3))
    rot = np.empty((NUM_JOINTS, 3, 3))
    rot[WRIST] = np.eye(3)
    flex = shape.flexion_rad

    # Thumb: metacarpal, proximal, distal, tip.
    r = _THUMB_REST @ _rot_z(shape.thumb_abduction_rad) @ _rot_y(flex[0, 0])
    p = _THUMB_BASE_M.copy()
    j = FINGER_FIRST_JOINT["thumb"]
    for k in range(3):
        pos[j + k], rot[j + k] = p, r
        p = p + r[:, 0] * _THUMB_BONES_M[k]
        if k < 2:
            r = r @ _rot_y(flex[0, k + 1])
    pos[j + 3], rot[j + 3] = p, r

    for i, name in enumerate(FINGERS[1:]):
        j = FINGER_FIRST_JOINT[name]
        r_mc = _MC_FRAMES[i]
        pos[j], rot[j] = _MC_BASE_M[i], r_mc
        r = r_mc @ _rot_z(_SPREAD_FACTOR[i] * shape.spread_rad) @ _rot_y(flex[i + 1, 0])
        p = _KNUCKLE_M[i].copy()
        for k in range(3):
            pos[j + 1 + k], rot[j + 1 + k] = p, r
            p = p + r[:, 0] * _PHALANX_M[i, k]
            if k < 2:
                r = r @ _rot_y(flex[i + 1, k + 1])
        pos[j + 4], rot[j + 4] = p, r

    mid = FINGER_FIRST_JOINT["middle"]
    pos[PALM] = 0.5 * (pos[mid] + pos[mid + 1])
    rot[PALM] = rot[mid]
    return pos, rot


def hand_joints(
    handedness: str,
    shape: HandShape,
    wrist_pos_m: NDArray[np.floating] | None = None,
    wrist_quat_xyzw: NDArray[np.floating] | None = None,
) -> tuple[F64, F64]:
    """The 26 OpenXR joints of a hand, in the robot frame.

    ``handedness`` is ``"left"`` or ``"right"``; ``wrist_pos_m`` (3,) and ``wrist_quat_xyzw``
    (4,) place the Wrist joint (default: origin, identity). Returns positions (26, 3) m and
    orientations (26, 4) xyzw (w >= 0), rows in ``OPENXR_JOINT_NAMES`` order.
    """
    if handedness not in ("left", "right"):
        raise ValueError(f"handedness must be 'left' or 'right', got {handedness!r}")
    pos, rot = _right_hand_local(shape)
    if handedness == "left":
        pos = pos @ _MIRROR
        rot = _MIRROR @ rot @ _MIRROR
    R_world_wrist = (
        np.eye(3) if wrist_quat_xyzw is None else matrix_from_xyzw(np.asarray(wrist_quat_xyzw))
    )
    p_world_wrist = np.zeros(3) if wrist_pos_m is None else np.asarray(wrist_pos_m, np.float64)
    pos_world = pos @ R_world_wrist.T + p_world_wrist
    quat_world = xyzw_from_matrix(R_world_wrist @ rot)
    return pos_world, quat_world


#: A script maps time since start (s) to, per side, (shape, wrist_pos_m, wrist_quat_xyzw).
HandScript = Callable[[float], Mapping[str, tuple[HandShape, F64, F64]]]

_DEFAULT_WRIST_M = {"left": np.array([0.35, 0.20, 0.95]), "right": np.array([0.35, -0.20, 0.95])}
_CYCLE = ("open", "relaxed", "pinch", "relaxed", "fist", "point", "open")


def cycling_script(period_s: float = 2.0, sides: tuple[str, ...] = ("left", "right")) -> HandScript:
    """A script that blends through the presets (``period_s`` per step), wrists swaying gently."""

    def script(t_s: float) -> dict[str, tuple[HandShape, F64, F64]]:
        phase = (t_s / period_s) % (len(_CYCLE) - 1)
        k = int(phase)
        shape = interpolate(PRESETS[_CYCLE[k]], PRESETS[_CYCLE[k + 1]], phase - k)
        out: dict[str, tuple[HandShape, F64, F64]] = {}
        for side in sides:
            sway = 0.03 * np.array([np.sin(0.7 * t_s), np.sin(0.5 * t_s), np.sin(0.3 * t_s)])
            yaw = 0.2 * np.sin(0.4 * t_s)
            quat = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
            out[side] = (shape, _DEFAULT_WRIST_M[side] + sway, quat)
        return out

    return script


class SyntheticHandSender:
    """Sends synthetic hand packets over UDP from an asyncio task at a fixed rate.

    Every tick it evaluates ``script`` (default :func:`cycling_script`), converts each hand from
    the robot frame to Unity's frame (``frames.robot_to_unity_*``), and sends one packet per
    hand: the MirrorLimb packet keyed by ``token`` or, with ``legacy=True``, RealMirror's
    unauthenticated 729-byte packet. Sequence numbers count up per hand from 0; sender
    timestamps come from ``clock_ns`` (monotonic ns). ``period_s``: the script repeats with
    this period; its hands are then computed once per send slot and reused (benchmarks use
    it so that the sender costs little CPU beside the daemon it drives).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8090,
        *,
        token: str = "",
        legacy: bool = False,
        rate_hz: float = 60.0,
        script: HandScript | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        period_s: float | None = None,
    ) -> None:
        if not legacy and not token:
            raise ValueError("a token is needed for MirrorLimb packets (or use legacy=True)")
        if not 1.0 <= rate_hz <= 1000.0:
            raise ValueError(f"rate_hz must be in [1, 1000], got {rate_hz}")
        self._addr = (host, port)
        self._key = b"" if legacy else hand_packet.derive_key(token)
        self._legacy = legacy
        self._period_ns = int(1e9 / rate_hz)
        self._script = script or cycling_script()
        # A periodic script is sampled once per send slot of one period and the hands reused:
        # each packet then costs its encoding only (the sender stays light beside a daemon).
        self._slots = 0 if period_s is None else max(1, round(period_s * rate_hz))
        self._rate_hz = rate_hz
        self._cache: dict[int, list[tuple[int, F64, F64]]] = {}
        self._clock_ns = clock_ns
        self._seq = {"left": 0, "right": 0}
        self._sock: socket.socket | None = None
        self._task: asyncio.Task[None] | None = None
        self._t0_ns = 0
        self.sent = 0

    def packets(self, t_s: float, sender_ns: int) -> list[bytes]:
        """The packets of one tick at script time ``t_s`` (s), stamped ``sender_ns``; no I/O."""
        out = []
        for hand_id, p_unity, q_unity in self._hands(t_s):
            side = "left" if hand_id == 0 else "right"
            if self._legacy:
                out.append(hand_packet.encode_legacy(hand_id, p_unity, q_unity))
            else:
                seq = self._seq[side]
                self._seq[side] = seq + 1
                out.append(
                    hand_packet.encode_mirrorlimb(
                        hand_id, seq, sender_ns, p_unity, q_unity, hand_packet.ALL_VALID, self._key
                    )
                )
        return out

    def _hands(self, t_s: float) -> list[tuple[int, F64, F64]]:
        """(hand id, Unity positions (26, 3), quaternions (26, 4)) of the script at ``t_s``."""
        if self._slots:
            k = round(t_s * self._rate_hz) % self._slots
            hands = self._cache.get(k)
            if hands is None:
                hands = self._cache[k] = self._evaluate(k / self._rate_hz)
            return hands
        return self._evaluate(t_s)

    def _evaluate(self, t_s: float) -> list[tuple[int, F64, F64]]:
        out = []
        for side, (shape, pos_m, quat_xyzw) in self._script(t_s).items():
            p_robot, q_robot = hand_joints(side, shape, pos_m, quat_xyzw)
            out.append(
                (
                    0 if side == "left" else 1,
                    frames.robot_to_unity_position(p_robot),
                    frames.robot_to_unity_quat(q_robot),
                )
            )
        return out

    async def start(self) -> None:
        """Open the socket and start the sending task (idempotent)."""
        if self._task is not None:
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        self._sock = sock
        self._t0_ns = self._clock_ns()
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        assert self._sock is not None
        next_ns = self._t0_ns
        while True:
            now_ns = self._clock_ns()
            for pkt in self.packets((now_ns - self._t0_ns) / 1e9, now_ns):
                try:
                    self._sock.sendto(pkt, self._addr)
                    self.sent += 1
                except OSError as exc:  # e.g. nobody listening yet (ICMP refused)
                    log.debug("synthetic hand send failed: %s", exc)
            next_ns += self._period_ns
            # Fixed schedule: a late tick is followed by a shorter sleep, not a drift.
            await asyncio.sleep(max(0.0, (next_ns - self._clock_ns()) / 1e9))

    async def close(self) -> None:
        """Stop sending and close the socket (idempotent)."""
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()


__all__ = [
    "FINGERS",
    "OPENXR_JOINT_NAMES",
    "PRESETS",
    "TIP_JOINTS",
    "HandScript",
    "HandShape",
    "SyntheticHandSender",
    "bone_lengths_m",
    "cycling_script",
    "hand_joints",
    "interpolate",
]
