"""Binary UDP hand packets: RealMirror's legacy packet and MirrorLimb's authenticated one.

No I/O here: :func:`decode_packet` turns bytes into a :class:`DecodedHandPacket` or raises
:class:`~mirrorlimb.errors.ProtocolError` with a stable ``reason`` (the drop-counter key);
:class:`ReplayGuard` tracks sequence numbers and sender clocks per stream. Both take the
receive time as an argument and never read the clock. The byte layouts are in docs/protocol.md.

Poses in both packets are in Unity's left-handed, Y-up frame with quaternions ``(x, y, z, w)``;
the receiver converts them to the robot frame (``frames.unity_to_robot_*``).

Legacy (RealMirror), 729 bytes::

    0   uint8      hand_id (0 left, 1 right)
    1   26 x 7 f32 joints (px, py, pz, qx, qy, qz, qw), joint i at 1 + 28 i, OpenXR order

MirrorLimb v1, 772 bytes, little-endian::

    0   4 bytes    magic b"MLHP"
    4   uint8      version (1)
    5   uint8      hand_id (0 left, 1 right)
    6   uint16     flags (reserved, sent as 0, ignored by v1 receivers)
    8   uint64     sequence number (per hand, +1 per packet)
    16  uint64     sender timestamp (ns, the sender's monotonic clock)
    24  uint32     joint validity mask (bit i = OpenXR joint i; bits 26-31 zero)
    28  26 x 7 f32 joints as in the legacy packet
    756 16 bytes   tag = HMAC-SHA256(key, bytes[0:756])[:16]

``key = HMAC-SHA256(key=token as UTF-8, msg=b"mirrorlimb-udp-v1")`` (:func:`derive_key`).
"""

from __future__ import annotations

import hmac
import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mirrorlimb.errors import ConfigError, ProtocolError
from mirrorlimb.wire import frames
from mirrorlimb.wire.hand_topology import NUM_JOINTS, WRIST
from mirrorlimb.wire.schema import MAX_COORD_M, QUAT_NORM_TOLERANCE

MAGIC = b"MLHP"
VERSION = 1
KEY_CONTEXT = b"mirrorlimb-udp-v1"
TAG_SIZE = 16
JOINT_SIZE = 28
LEGACY_SIZE = 1 + NUM_JOINTS * JOINT_SIZE  # 729
HEADER_SIZE = 28
BODY_SIZE = HEADER_SIZE + NUM_JOINTS * JOINT_SIZE  # 756, what the tag covers
PACKET_SIZE = BODY_SIZE + TAG_SIZE  # 772
ALL_VALID = (1 << NUM_JOINTS) - 1
#: Joints without which a hand is not usable: the Wrist and the five fingertips.
CRITICAL_JOINTS: tuple[int, ...] = (WRIST, 5, 10, 15, 20, 25)
CRITICAL_MASK = sum(1 << j for j in CRITICAL_JOINTS)

#: One joint on the wire: position (m) then quaternion, float32 little-endian.
JOINT_DTYPE = np.dtype([("pos", "<f4", (3,)), ("quat", "<f4", (4,))])
_HEADER = struct.Struct("<4sBBHQQI")
assert _HEADER.size == HEADER_SIZE and JOINT_DTYPE.itemsize == JOINT_SIZE

#: Every ``ProtocolError.reason`` this module raises (plus ``ReplayGuard`` verdicts).
REASONS = (
    "bad_length",
    "bad_magic",
    "bad_version",
    "bad_hand",
    "bad_mask",
    "bad_tag",
    "legacy_disabled",
    "nan",
    "out_of_range",
    "quat_norm",
    "tracking_lost",
    "replayed",
    "stale",
    "late",
    "source_busy",
)

F32 = NDArray[np.float32]


def derive_key(token: str) -> bytes:
    """The 32-byte packet key of a daemon token: ``HMAC-SHA256(token, "mirrorlimb-udp-v1")``."""
    if not token:
        raise ConfigError("the UDP packet key needs a non-empty token")
    return hmac.digest(token.encode("utf-8"), KEY_CONTEXT, "sha256")


def _unity_to_robot_joint_map() -> NDArray[np.float64]:
    """(7, 7) ``M`` with ``row_robot = row_unity @ M`` for a wire row (px..pz, qx..qw).

    Built by applying ``frames.unity_to_robot_*`` to basis vectors, so the axis remap stays
    defined in one place; one matmul then converts all 26 joints at once.
    """
    m = np.zeros((7, 7))
    m[:3, :3] = frames.unity_to_robot_position(np.eye(3))
    m[3:, 3:] = frames.unity_to_robot_quat(np.eye(4))
    m.setflags(write=False)
    return m


#: ``joints_robot = joints_unity @ UNITY_TO_ROBOT_JOINT``, rows (px, py, pz, qx, qy, qz, qw).
UNITY_TO_ROBOT_JOINT = _unity_to_robot_joint_map()

# Both range checks in one reduction (small-array numpy calls cost ~1 us each): column 0 of
# ``(row * row) @ _CHECK_W`` is |p|^2 scaled so that [0, MAX_COORD_M^2] becomes [0, 1], column 1
# is |q|^2 scaled so that 1 +- _Q2_TOL becomes c +- 0.5; a row passes when both columns are
# within 0.5 of _CHECK_C.
_Q2_TOL = 2.0 * QUAT_NORM_TOLERANCE  # | |q|^2 - 1 | <= 2 tol  <=>  |q| = 1 +- tol (1st order)
_CHECK_W = np.zeros((7, 2))
_CHECK_W[:3, 0] = 1.0 / MAX_COORD_M**2
_CHECK_W[3:, 1] = 0.5 / _Q2_TOL
_CHECK_C = np.array([0.5, 0.5 / _Q2_TOL])
_BIT_INDEX = np.arange(NUM_JOINTS)


@dataclass(frozen=True, slots=True)
class DecodedHandPacket:
    """A validated hand packet.

    ``joints_unity`` (26, 7) float32 is a read-only view of the wire joints (Unity frame, m and
    xyzw); ``joints_robot`` (26, 7) float64 is the same rows in the robot frame, and
    ``positions_robot`` (26, 3) m / ``quats_robot_xyzw`` (26, 4) are views of it. ``seq`` and
    ``sender_ns`` are ``-1`` for legacy packets (they carry neither); legacy packets have every
    joint valid. Invalid joints (mask bit clear) carry whatever the sender wrote (finite).
    """

    legacy: bool
    hand_id: int
    seq: int
    sender_ns: int
    flags: int
    valid_mask: int
    joints_unity: F32
    joints_robot: NDArray[np.float64]

    @property
    def handedness(self) -> str:
        return "left" if self.hand_id == 0 else "right"

    @property
    def positions_unity(self) -> F32:
        return self.joints_unity[:, :3]

    @property
    def quats_unity_xyzw(self) -> F32:
        return self.joints_unity[:, 3:]

    @property
    def positions_robot(self) -> NDArray[np.float64]:
        return self.joints_robot[:, :3]

    @property
    def quats_robot_xyzw(self) -> NDArray[np.float64]:
        return self.joints_robot[:, 3:]


def _joints(data: bytes, offset: int, valid_mask: int) -> tuple[F32, NDArray[np.float64]]:
    """Wire joints at ``offset`` and their robot-frame rows, validated (fast path first)."""
    wire = np.frombuffer(data, "<f4", NUM_JOINTS * 7, offset).reshape(NUM_JOINTS, 7)
    # First, so that no inf reaches a product with 0 below (numpy would warn).
    if not np.isfinite(wire).all():
        raise ProtocolError("nan", "hand packet holds NaN or infinite values")
    robot = wire @ UNITY_TO_ROBOT_JOINT
    dev = np.abs((robot * robot) @ _CHECK_W - _CHECK_C)
    if valid_mask != ALL_VALID:
        dev[:, 1] *= (valid_mask >> _BIT_INDEX) & 1
    if dev.max() <= 0.5:
        return wire, robot
    # Slow path, bad input only: say why.
    if dev[:, 0].max() > 0.5:
        raise ProtocolError("out_of_range", f"a joint is further than {MAX_COORD_M} m out")
    j = int(np.argmax(dev[:, 1]))
    norm = float(np.linalg.norm(robot[j, 3:]))  # float64: float32 would overflow for ~1e20
    raise ProtocolError(
        "quat_norm", f"joint {j} quaternion norm {norm:.4f} is not 1 +- {QUAT_NORM_TOLERANCE}"
    )


def decode_packet(
    data: bytes, key: bytes | None, legacy_ok: bool, *, verify_tag: bool = True
) -> DecodedHandPacket:
    """Decode, validate and convert one datagram (either format, told apart by length).

    ``key`` is the 32-byte packet key (:func:`derive_key`); ``None`` refuses MirrorLimb packets
    as ``bad_tag``. ``verify_tag=False`` is for replaying a recording only: recordings hold
    MirrorLimb packets that passed their tag check live, and no key. ``legacy_ok`` accepts
    RealMirror's unauthenticated packet. Raises
    ``ProtocolError`` with reason ``bad_length``, ``bad_magic``, ``bad_version``, ``bad_hand``,
    ``bad_mask``, ``bad_tag``, ``legacy_disabled``, ``nan``, ``out_of_range`` or ``quat_norm``.
    Every float must be finite (invalid joints included); |p| <= MAX_COORD_M for every joint;
    quaternions of valid joints must have |q|^2 within 1 +- 2 QUAT_NORM_TOLERANCE.
    """
    n = len(data)
    if n == PACKET_SIZE:
        magic, version, hand_id, flags, seq, sender_ns, mask = _HEADER.unpack_from(data)
        if magic != MAGIC:
            raise ProtocolError("bad_magic", f"magic {magic!r}, expected {MAGIC!r}")
        if version != VERSION:
            raise ProtocolError("bad_version", f"version {version}, this receiver reads {VERSION}")
        # Authenticate before looking at anything an attacker could choose freely.
        if verify_tag:
            tag = hmac.digest(key, data[:BODY_SIZE], "sha256") if key else b""
            if not hmac.compare_digest(tag[:TAG_SIZE], data[BODY_SIZE:]):
                raise ProtocolError("bad_tag", "hand packet authentication tag does not match")
        if hand_id > 1:
            raise ProtocolError("bad_hand", f"hand_id {hand_id}, expected 0 (left) or 1 (right)")
        if mask & ~ALL_VALID:
            raise ProtocolError("bad_mask", f"validity mask {mask:#x} sets bits above 25")
        wire, robot = _joints(data, HEADER_SIZE, mask)
        return DecodedHandPacket(False, hand_id, seq, sender_ns, flags, mask, wire, robot)
    if n == LEGACY_SIZE:
        if not legacy_ok:
            raise ProtocolError(
                "legacy_disabled", "unauthenticated RealMirror packet (enable with --udp-legacy)"
            )
        hand_id = data[0]
        if hand_id > 1:
            raise ProtocolError("bad_hand", f"hand_id {hand_id}, expected 0 (left) or 1 (right)")
        wire, robot = _joints(data, 1, ALL_VALID)
        return DecodedHandPacket(True, hand_id, -1, -1, 0, ALL_VALID, wire, robot)
    raise ProtocolError(
        "bad_length", f"hand packet of {n} bytes, expected {PACKET_SIZE} or {LEGACY_SIZE}"
    )


class HandPacketCodec:
    """:func:`decode_packet` with the key and the legacy switch bound once."""

    def __init__(self, token: str, *, legacy_ok: bool = False) -> None:
        self.key = derive_key(token)
        self.legacy_ok = legacy_ok

    def decode(self, data: bytes) -> DecodedHandPacket:
        return decode_packet(data, self.key, self.legacy_ok)

    def encode(
        self,
        hand_id: int,
        seq: int,
        sender_ns: int,
        positions_unity: NDArray[np.floating],
        quats_unity_xyzw: NDArray[np.floating],
        valid_mask: int = ALL_VALID,
    ) -> bytes:
        return encode_mirrorlimb(
            hand_id, seq, sender_ns, positions_unity, quats_unity_xyzw, valid_mask, self.key
        )


def _joint_block(positions: NDArray[np.floating], quats: NDArray[np.floating]) -> bytes:
    p = np.asarray(positions)
    q = np.asarray(quats)
    if p.shape != (NUM_JOINTS, 3) or q.shape != (NUM_JOINTS, 4):
        raise ValueError(f"need positions (26, 3) and quaternions (26, 4), got {p.shape} {q.shape}")
    joints = np.empty(NUM_JOINTS, JOINT_DTYPE)
    joints["pos"] = p
    joints["quat"] = q
    return joints.tobytes()


def encode_mirrorlimb(
    hand_id: int,
    seq: int,
    sender_ns: int,
    positions_unity: NDArray[np.floating],
    quats_unity_xyzw: NDArray[np.floating],
    valid_mask: int,
    key: bytes,
    flags: int = 0,
) -> bytes:
    """A 772-byte MirrorLimb v1 packet; poses (26, 3) m and (26, 4) xyzw in Unity's frame."""
    if hand_id not in (0, 1):
        raise ValueError(f"hand_id must be 0 (left) or 1 (right), got {hand_id}")
    if not 0 <= valid_mask <= ALL_VALID:
        raise ValueError(f"valid_mask must fit in 26 bits, got {valid_mask:#x}")
    head = _HEADER.pack(MAGIC, VERSION, hand_id, flags, seq, sender_ns, valid_mask)
    body = head + _joint_block(positions_unity, quats_unity_xyzw)
    return body + hmac.digest(key, body, "sha256")[:TAG_SIZE]


def encode_legacy(
    hand_id: int, positions_unity: NDArray[np.floating], quats_unity_xyzw: NDArray[np.floating]
) -> bytes:
    """A 729-byte RealMirror packet; poses (26, 3) m and (26, 4) xyzw in Unity's frame."""
    if hand_id not in (0, 1):
        raise ValueError(f"hand_id must be 0 (left) or 1 (right), got {hand_id}")
    return bytes((hand_id,)) + _joint_block(positions_unity, quats_unity_xyzw)


@dataclass(slots=True)
class StreamState:
    """Sequence and clock bookkeeping of one (source, hand) stream."""

    highest_seq: int
    seen_bits: int  # bit k set: sequence number highest_seq - k arrived
    offset_ns: int  # baseline of recv_ns - sender_ns (the fastest packet seen, with drift)
    offset_at_ns: int  # recv_ns when offset_ns was set
    last_accept_ns: int
    received: int = 1
    lost: int = 0
    reordered: int = 0
    resyncs: int = 0


class ReplayGuard:
    """Replay, reordering, staleness and source arbitration for MirrorLimb packets.

    Per (source, hand) stream it keeps the highest sequence number and a bitmap of the
    ``reorder_window`` numbers below it: a number seen before, or older than the window, is
    ``replayed``. Gaps count as lost; a late packet inside the window fills its gap again and
    is reported ``late`` (tolerated, but its pose is older than the one already delivered).

    Staleness without synchronised clocks: ``recv_ns - sender_ns`` is the clock offset plus the
    network delay. The stream's baseline is the smallest such value seen (the least-delayed
    packet), allowed to rise by ``DRIFT`` ns per ns to follow a sender clock that runs slow; a
    packet ``max_age_ns`` or more above the baseline is ``stale`` (delayed in a queue). It only
    measures delay relative to the best packet of the stream, so it needs no clock sync.

    Only one source may drive a hand at a time: packets for a hand from another source are
    ``source_busy`` until the active one has been silent for ``expiry_ns``. A stream silent for
    ``expiry_ns`` is forgotten (a restarted sender starts afresh).
    """

    DRIFT = 1e-3  # 1000 ppm: far more than any crystal, small next to max_age
    RESYNC_GAP = 1 << 16  # a forward jump this large is a sender restart, not loss

    def __init__(self, reorder_window: int, max_age_ns: int, expiry_ns: int) -> None:
        if reorder_window < 0 or reorder_window > 1024:
            raise ValueError(f"reorder_window must be in [0, 1024], got {reorder_window}")
        self.window = reorder_window
        self.max_age_ns = max_age_ns
        self.expiry_ns = expiry_ns
        self.streams: dict[tuple[str, int], StreamState] = {}
        #: Counts of forgotten streams: received, lost, reordered, resyncs.
        self.retired = [0, 0, 0, 0]
        self._active: list[tuple[str, int]] = [("", -(1 << 62)), ("", -(1 << 62))]

    def claim(self, source: str, hand_id: int, recv_ns: int) -> bool:
        """True when ``source`` may drive ``hand_id`` now (it is the active source or none is)."""
        active, last_ns = self._active[hand_id]
        return active == source or recv_ns - last_ns > self.expiry_ns

    def accepted(self, source: str, hand_id: int, recv_ns: int) -> None:
        """Record that a packet of ``source`` for ``hand_id`` was accepted."""
        self._active[hand_id] = (source, recv_ns)

    def _new_stream(self, key: tuple[str, int], st: StreamState) -> None:
        # Forget silent streams here (rare: a new stream per sender start) so the dict stays
        # small; their counts go to ``retired``.
        now_ns = st.last_accept_ns
        for k in [k for k, v in self.streams.items() if now_ns - v.last_accept_ns > self.expiry_ns]:
            self._retire(self.streams.pop(k))
        self.streams[key] = st

    def _retire(self, st: StreamState) -> None:
        r = self.retired
        r[0] += st.received
        r[1] += st.lost
        r[2] += st.reordered
        r[3] += st.resyncs

    def totals(self) -> dict[str, int]:
        """Counts over every stream so far: received, lost (gaps), reordered, resyncs."""
        r = list(self.retired)
        for st in self.streams.values():
            r[0] += st.received
            r[1] += st.lost
            r[2] += st.reordered
            r[3] += st.resyncs
        return {"received": r[0], "lost": r[1], "reordered": r[2], "resyncs": r[3]}

    def check(
        self, source: str, hand_id: int, seq: int, sender_ns: int, recv_ns: int
    ) -> str | None:
        """None if the packet is the stream's newest (and record it), else why not.

        ``"late"``: it arrived after a newer one but inside the window; it fills its gap in the
        loss count but must not replace the newer pose. ``"replayed"`` or ``"stale"``: drop.
        """
        key = (source, hand_id)
        st = self.streams.get(key)
        offset = recv_ns - sender_ns
        if st is None or recv_ns - st.last_accept_ns > self.expiry_ns:
            self._new_stream(key, StreamState(seq, 1, offset, recv_ns, recv_ns))
            return None
        d = seq - st.highest_seq
        if d > 0:
            if d > self.RESYNC_GAP:
                st.resyncs += 1
            else:
                st.lost += d - 1
            st.seen_bits = (
                ((st.seen_bits << d) | 1) & ((2 << self.window) - 1) if d <= self.window else 1
            )
            st.highest_seq = seq
        else:
            k = -d
            if k > self.window or (st.seen_bits >> k) & 1:
                return "replayed"
            st.seen_bits |= 1 << k
            st.lost -= 1
            st.reordered += 1
            st.received += 1
            return "late"
        st.received += 1
        base = st.offset_ns + int(self.DRIFT * (recv_ns - st.offset_at_ns))
        if offset <= base:
            st.offset_ns, st.offset_at_ns = offset, recv_ns
        elif offset - base > self.max_age_ns:
            return "stale"
        st.last_accept_ns = recv_ns
        return None
