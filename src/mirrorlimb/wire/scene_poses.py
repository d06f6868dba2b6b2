"""The ``scene-poses`` binary message: the world poses of the scene's moving bodies.

Little-endian, a 24-byte header then one 20-byte record per body, in the order of the scene's
body list (``scene-info`` ``bodies``, the GLB's ``extras``):

======  ======  =================================================================
offset  type    field
======  ======  =================================================================
0       u8      format version (1)
1       u8      flags: bit 0 left arm engaged, bit 1 right arm engaged
2       u16     body count n
4       u32     sequence number (the control tick's snapshot count; wraps)
8       f64     stamp: daemon wall clock when the message was encoded, Unix ms
16      f64     simulated time, s
24+20k  3×i32   body k position, robot frame, units of ``POSITION_UNIT_M`` (0.1 mm)
36+20k  4×i16   body k orientation xyzw × ``QUAT_SCALE`` (32767), w >= 0
======  ======  =================================================================

Quantisation error: position at most half a unit, 0.05 mm per axis (range ±214 km);
quaternion components at most 0.5 / 32767 = 1.5e-5 each, which after renormalising is at most
about 6e-5 rad of rotation. No I/O here: :class:`PoseEncoder` writes into one preallocated
buffer, :func:`decode_poses` is the reference decoder (tests; the page has its own in
``webxr_client/js/scene_wire.js``).
"""

from __future__ import annotations

import struct
from typing import NamedTuple

import numpy as np

from mirrorlimb.errors import ProtocolError
from mirrorlimb.geometry import F64

VERSION = 1
HEADER = struct.Struct("<BBHIdd")
HEADER_BYTES = HEADER.size  # 24
RECORD = np.dtype([("p", "<i4", (3,)), ("q", "<i2", (4,))])
RECORD_BYTES = RECORD.itemsize  # 20
#: One position unit, m.
POSITION_UNIT_M = 1e-4
#: Quaternion component scale (int16 full range).
QUAT_SCALE = 32767.0
FLAG_LEFT_ENGAGED = 1
FLAG_RIGHT_ENGAGED = 2
MAX_BODIES = 65535
_P_LIMIT = float(np.iinfo(np.int32).max)


def message_bytes(n_bodies: int) -> int:
    """Size of one message for ``n_bodies`` bodies."""
    return HEADER_BYTES + RECORD_BYTES * n_bodies


class ScenePoses(NamedTuple):
    """A decoded message: positions (n, 3) m and orientations (n, 4) xyzw, robot frame."""

    seq: int
    flags: int
    stamp_unix_ms: float
    sim_time_s: float
    positions_m: F64
    quats_xyzw: F64


class PoseEncoder:
    """Encodes ``n_bodies`` poses into one reused buffer (no per-message allocation apart
    from the ``bytes`` handed to the transport)."""

    def __init__(self, n_bodies: int) -> None:
        if not 0 <= n_bodies <= MAX_BODIES:
            raise ValueError(f"n_bodies = {n_bodies}: must be 0..{MAX_BODIES}")
        self.n = n_bodies
        self._buf = bytearray(message_bytes(n_bodies))
        self._records = np.frombuffer(self._buf, dtype=RECORD, count=n_bodies, offset=HEADER_BYTES)
        self._p = np.empty((n_bodies, 3))
        self._q = np.empty((n_bodies, 4))

    def encode(
        self,
        seq: int,
        flags: int,
        stamp_unix_ms: float,
        sim_time_s: float,
        positions_m: F64,
        quats_xyzw: F64,
    ) -> bytes:
        """One message. ``positions_m`` (n, 3) robot frame, ``quats_xyzw`` (n, 4) unit
        quaternions (normalised here; q and -q are the same rotation, sent with w >= 0)."""
        n = self.n
        if positions_m.shape != (n, 3) or quats_xyzw.shape != (n, 4):
            raise ValueError(
                f"positions {positions_m.shape} / quats {quats_xyzw.shape}: need ({n}, 3) / "
                f"({n}, 4)"
            )
        HEADER.pack_into(self._buf, 0, VERSION, flags & 0xFF, n, seq & 0xFFFFFFFF,
                         stamp_unix_ms, sim_time_s)  # fmt: skip
        p, q = self._p, self._q
        np.multiply(positions_m, 1.0 / POSITION_UNIT_M, out=p)
        np.clip(p, -_P_LIMIT, _P_LIMIT, out=p)
        np.rint(p, out=p)
        np.nan_to_num(p, copy=False)
        self._records["p"] = p
        norm = np.linalg.norm(quats_xyzw, axis=1, keepdims=True)
        np.divide(quats_xyzw, norm, out=q, where=norm > 0)
        q[norm[:, 0] == 0] = (0.0, 0.0, 0.0, 1.0)
        q[q[:, 3] < 0] *= -1.0
        np.multiply(q, QUAT_SCALE, out=q)
        np.rint(q, out=q)
        np.nan_to_num(q, copy=False)
        self._records["q"] = q
        return bytes(self._buf)


def decode_poses(data: bytes) -> ScenePoses:
    """Parse one message; :class:`ProtocolError` on a wrong version or length."""
    if len(data) < HEADER_BYTES:
        raise ProtocolError("bad_length", f"scene-poses of {len(data)} bytes: header is 24")
    version, flags, n, seq, stamp, sim_t = HEADER.unpack_from(data, 0)
    if version != VERSION:
        raise ProtocolError("bad_version", f"scene-poses version {version}; expected {VERSION}")
    if len(data) != message_bytes(n):
        raise ProtocolError(
            "bad_length", f"scene-poses of {len(data)} bytes for {n} bodies: {message_bytes(n)}"
        )
    rec = np.frombuffer(data, dtype=RECORD, count=n, offset=HEADER_BYTES)
    pos = rec["p"].astype(np.float64) * POSITION_UNIT_M
    q = rec["q"].astype(np.float64) / QUAT_SCALE
    norm = np.linalg.norm(q, axis=1, keepdims=True)
    q = np.divide(q, norm, out=np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), where=norm > 0)
    return ScenePoses(seq, flags, stamp, sim_t, pos, q)
