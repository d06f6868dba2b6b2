"""The ``scene-targets`` binary message: per arm, the teleop's target pose and whether the arm
reached it (the page draws a ghost wrist at a target the robot cannot reach).

Little-endian, an 8-byte header then one 32-byte record per arm:

======  ======  =================================================================
offset  type    field
======  ======  =================================================================
0       u8      format version (1)
1       u8      arm count n
2       u16     reserved (0)
4       u32     sequence number (the control tick's snapshot count; wraps)
8+32k   u8      arm k side: 0 left, 1 right
9+32k   u8      arm k flags: bit 0 has a target, bit 1 engaged, bit 2 reached (the last IK
                solve converged; set while there is no target)
10+32k  u16     reserved (0)
12+32k  3×f32   arm k target position, robot frame, m
24+32k  4×f32   arm k target orientation, xyzw (unit)
======  ======  =================================================================

No I/O here: :class:`TargetEncoder` writes into one preallocated buffer; :func:`decode_targets`
is the reference decoder (tests; the page's is in ``webxr_client/js/scene_wire.js``).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

from mirrorlimb.errors import ProtocolError
from mirrorlimb.geometry import F64

VERSION = 1
HEADER = struct.Struct("<BBHI")
HEADER_BYTES = HEADER.size  # 8
RECORD = np.dtype(
    [("side", "u1"), ("flags", "u1"), ("pad", "<u2"), ("p", "<f4", (3,)), ("q", "<f4", (4,))]
)
RECORD_BYTES = RECORD.itemsize  # 32
SIDES = ("left", "right")
FLAG_TARGET = 1
FLAG_ENGAGED = 2
FLAG_REACHED = 4
MAX_ARMS = len(SIDES)


def message_bytes(n_arms: int) -> int:
    return HEADER_BYTES + RECORD_BYTES * n_arms


class ArmTargetState(NamedTuple):
    """One arm of a decoded message."""

    side: str
    has_target: bool
    engaged: bool
    reached: bool
    target_pos_m: F64
    target_quat_xyzw: F64


class SceneTargets(NamedTuple):
    seq: int
    arms: tuple[ArmTargetState, ...]


class TargetEncoder:
    """Encodes the targets of ``sides`` (a subset of ``SIDES``, in that order) into one reused
    buffer."""

    def __init__(self, sides: tuple[str, ...]) -> None:
        bad = [s for s in sides if s not in SIDES]
        if bad or len(set(sides)) != len(sides):
            raise ValueError(f"sides {sides}: distinct names from {SIDES}")
        self.sides = sides
        self.n = len(sides)
        self._buf = bytearray(message_bytes(self.n))
        self._rec = np.frombuffer(self._buf, dtype=RECORD, count=self.n, offset=HEADER_BYTES)
        self._rec["side"] = [SIDES.index(s) for s in sides]

    def encode(self, seq: int, flags: np.ndarray, pos_m: F64, quat_xyzw: F64) -> bytes:
        """``flags`` (n,) of ``FLAG_*`` bits, ``pos_m`` (n, 3), ``quat_xyzw`` (n, 4)."""
        n = self.n
        if flags.shape != (n,) or pos_m.shape != (n, 3) or quat_xyzw.shape != (n, 4):
            raise ValueError(
                f"flags {flags.shape} / pos {pos_m.shape} / quat {quat_xyzw.shape}: need "
                f"({n},) / ({n}, 3) / ({n}, 4)"
            )
        HEADER.pack_into(self._buf, 0, VERSION, n, 0, seq & 0xFFFFFFFF)
        self._rec["flags"] = flags
        self._rec["p"] = pos_m
        self._rec["q"] = quat_xyzw
        return bytes(self._buf)


def decode_targets(data: bytes) -> SceneTargets:
    """Parse one message; :class:`ProtocolError` on a wrong version, length or side."""
    if len(data) < HEADER_BYTES:
        raise ProtocolError("bad_length", f"scene-targets of {len(data)} bytes: header is 8")
    version, n, _pad, seq = HEADER.unpack_from(data, 0)
    if version != VERSION:
        raise ProtocolError("bad_version", f"scene-targets version {version}; expected {VERSION}")
    if n > MAX_ARMS or len(data) != message_bytes(n):
        raise ProtocolError(
            "bad_length", f"scene-targets of {len(data)} bytes for {n} arms: {message_bytes(n)}"
        )
    rec = np.frombuffer(data, dtype=RECORD, count=n, offset=HEADER_BYTES)
    arms = []
    for r in rec:
        side = int(r["side"])
        if side >= len(SIDES):
            raise ProtocolError("bad_value", f"scene-targets side {side}: 0 left or 1 right")
        f = int(r["flags"])
        arms.append(
            ArmTargetState(
                SIDES[side],
                bool(f & FLAG_TARGET),
                bool(f & FLAG_ENGAGED),
                bool(f & FLAG_REACHED),
                r["p"].astype(np.float64),
                r["q"].astype(np.float64),
            )
        )
    return SceneTargets(seq, tuple(arms))
