"""hand_packet: golden vectors, every rejection reason, the replay guard, frame conversion."""

from __future__ import annotations

import hmac
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mirrorlimb.errors import ConfigError, ProtocolError
from mirrorlimb.geometry import matrix_from_xyzw, normalize_xyzw
from mirrorlimb.wire import frames
from mirrorlimb.wire import hand_packet as hp

GOLDEN = Path(__file__).parent / "golden"
GOLDEN_NAMES = ("mirrorlimb_v1_right", "mirrorlimb_v1_left_partial", "legacy_left")
TOKEN = "test-token"
KEY = hp.derive_key(TOKEN)


def read_golden_inputs(name: str) -> dict[str, Any]:
    """Parse a golden input file (format in tests/golden/make_hand_packets.py)."""
    out: dict[str, Any] = {}
    rows = []
    for line in (GOLDEN / f"{name}.txt").read_text(encoding="utf-8").splitlines():
        field, _, value = line.partition(" ")
        if field == "joint":
            rows.append([int(w, 16) for w in value.split()])
        elif field in ("kind", "token"):
            out[field] = value
        else:
            out[field] = int(value)
    out["joints"] = np.array(rows, dtype="<u4").view("<f4")
    return out


def unity_rows(seed: int = 0) -> np.ndarray:
    """(26, 7) float32 rows with unit quaternions, plausible positions."""
    rng = np.random.default_rng(seed)
    rows = np.empty((26, 7), dtype=np.float32)
    rows[:, :3] = rng.uniform(-1.0, 1.0, (26, 3))
    rows[:, 3:] = normalize_xyzw(rng.normal(size=(26, 4)))
    return rows


def packet(rows: np.ndarray | None = None, **kw: Any) -> bytes:
    r = unity_rows() if rows is None else rows
    args: dict[str, Any] = {"hand_id": 1, "seq": 7, "sender_ns": 10**9, "valid_mask": hp.ALL_VALID}
    args.update(kw)
    return hp.encode_mirrorlimb(
        args["hand_id"], args["seq"], args["sender_ns"], r[:, :3], r[:, 3:], args["valid_mask"], KEY
    )


def resign(data: bytearray) -> bytes:
    """Recompute the tag after a mutation (what a sender holding the key could send)."""
    body = bytes(data[: hp.BODY_SIZE])
    return body + hmac.digest(KEY, body, "sha256")[: hp.TAG_SIZE]


def mutate(data: bytes, fn: Callable[[bytearray], None], sign: bool = True) -> bytes:
    b = bytearray(data)
    fn(b)
    return resign(b) if sign else bytes(b)


def set_f32(offset: int, value: float) -> Callable[[bytearray], None]:
    def fn(b: bytearray) -> None:
        struct.pack_into("<f", b, offset, value)

    return fn


def joint_offset(joint: int, component: int, legacy: bool = False) -> int:
    return (1 if legacy else hp.HEADER_SIZE) + hp.JOINT_SIZE * joint + 4 * component


# --- golden vectors -------------------------------------------------------------------------


@pytest.mark.parametrize("name", GOLDEN_NAMES)
def test_python_encoder_reproduces_golden_bytes(name: str) -> None:
    g = read_golden_inputs(name)
    rows = g["joints"]
    if g["kind"] == "legacy":
        data = hp.encode_legacy(g["hand"], rows[:, :3], rows[:, 3:])
    else:
        key = hp.derive_key(g["token"])
        data = hp.encode_mirrorlimb(
            g["hand"], g["seq"], g["t_ns"], rows[:, :3], rows[:, 3:], g["mask"], key
        )
    assert data == (GOLDEN / f"{name}.bin").read_bytes()


@pytest.mark.parametrize("name", GOLDEN_NAMES)
def test_python_decoder_reads_golden_values(name: str) -> None:
    g = read_golden_inputs(name)
    data = (GOLDEN / f"{name}.bin").read_bytes()
    key = hp.derive_key(g["token"]) if "token" in g else None
    pkt = hp.decode_packet(data, key, legacy_ok=True)
    assert pkt.legacy == (g["kind"] == "legacy")
    assert pkt.hand_id == g["hand"]
    assert pkt.joints_unity.tobytes() == g["joints"].tobytes()  # bit-exact floats
    if not pkt.legacy:
        assert (pkt.seq, pkt.sender_ns, pkt.valid_mask) == (g["seq"], g["t_ns"], g["mask"])
    else:
        assert (pkt.seq, pkt.sender_ns, pkt.valid_mask) == (-1, -1, hp.ALL_VALID)


def test_golden_needs_its_key() -> None:
    data = (GOLDEN / "mirrorlimb_v1_right.bin").read_bytes()
    with pytest.raises(ProtocolError) as e:
        hp.decode_packet(data, KEY, legacy_ok=False)
    assert e.value.reason == "bad_tag"


def test_key_derivation_known_answer() -> None:
    assert hp.derive_key("secret").hex() == (
        "2b010513d29bcd61f1610ee2ae2bdc49e2307d69a570afd9a5635521782122f5"
    )
    assert hp.derive_key("secret") != hp.derive_key("Secret")
    with pytest.raises(ConfigError):
        hp.derive_key("")


def test_layout_offsets() -> None:
    rows = unity_rows(3)
    data = packet(rows, hand_id=0, seq=0x0102030405060708, sender_ns=0x1112131415161718)
    assert len(data) == hp.PACKET_SIZE == 772
    assert data[0:4] == b"MLHP" and data[4] == 1 and data[5] == 0 and data[6:8] == b"\0\0"
    assert data[8:16] == bytes.fromhex("0807060504030201")
    assert data[16:24] == bytes.fromhex("1817161514131211")
    assert data[24:28] == struct.pack("<I", hp.ALL_VALID)
    j5 = struct.unpack_from("<7f", data, 28 + 28 * 5)
    np.testing.assert_array_equal(j5, rows[5])
    legacy = hp.encode_legacy(1, rows[:, :3], rows[:, 3:])
    assert len(legacy) == 729 and legacy[0] == 1
    np.testing.assert_array_equal(struct.unpack_from("<7f", legacy, 1 + 28 * 25), rows[25])


def test_codec_class_round_trip() -> None:
    codec = hp.HandPacketCodec(TOKEN)
    rows = unity_rows(4)
    pkt = codec.decode(codec.encode(0, 99, 5, rows[:, :3], rows[:, 3:], hp.ALL_VALID))
    assert (pkt.hand_id, pkt.seq, pkt.sender_ns, pkt.handedness) == (0, 99, 5, "left")
    np.testing.assert_array_equal(pkt.positions_unity, rows[:, :3])
    np.testing.assert_array_equal(pkt.quats_unity_xyzw, rows[:, 3:])


# --- rejections -----------------------------------------------------------------------------

GOOD = packet()
GOOD_LEGACY = hp.encode_legacy(0, unity_rows()[:, :3], unity_rows()[:, 3:])
PARTIAL = packet(valid_mask=hp.ALL_VALID & ~(1 << 3))


def _zero_quat_of_joint_3(b: bytearray) -> None:
    for c in range(3, 7):
        struct.pack_into("<f", b, joint_offset(3, c), 0.0)


REJECTIONS: list[tuple[str, bytes, bool, str]] = [
    ("empty", b"", True, "bad_length"),
    ("one byte", b"\x01", True, "bad_length"),
    ("truncated", GOOD[:-1], True, "bad_length"),
    ("one extra byte", GOOD + b"\0", True, "bad_length"),
    ("legacy truncated", GOOD_LEGACY[:-1], True, "bad_length"),
    ("legacy without the flag", GOOD_LEGACY, False, "legacy_disabled"),
    ("bad magic", mutate(GOOD, lambda b: b.__setitem__(0, ord("X"))), False, "bad_magic"),
    ("bad version", mutate(GOOD, lambda b: b.__setitem__(4, 2)), False, "bad_version"),
    (
        "tag flipped",
        mutate(GOOD, lambda b: b.__setitem__(771, b[771] ^ 1), False),
        False,
        "bad_tag",
    ),
    ("body flipped", mutate(GOOD, set_f32(joint_offset(4, 0), 0.5), False), False, "bad_tag"),
    ("seq changed", mutate(GOOD, lambda b: b.__setitem__(8, b[8] ^ 1), False), False, "bad_tag"),
    ("hand id 2", mutate(GOOD, lambda b: b.__setitem__(5, 2)), False, "bad_hand"),
    ("mask bit 26", mutate(GOOD, lambda b: b.__setitem__(27, 0x04)), False, "bad_mask"),
    ("NaN position", mutate(GOOD, set_f32(joint_offset(9, 1), float("nan"))), False, "nan"),
    ("inf quaternion", mutate(GOOD, set_f32(joint_offset(0, 6), float("inf"))), False, "nan"),
    ("-inf position", mutate(GOOD, set_f32(joint_offset(25, 2), float("-inf"))), False, "nan"),
    (
        "NaN in an invalid joint",
        mutate(PARTIAL, set_f32(joint_offset(3, 0), float("nan"))),
        False,
        "nan",
    ),
    ("far away", mutate(GOOD, set_f32(joint_offset(2, 0), 150.0)), False, "out_of_range"),
    ("quat norm 0.9", mutate(GOOD, set_f32(joint_offset(7, 6), 0.0)), False, "quat_norm"),
    ("zero quaternion", mutate(GOOD, _zero_quat_of_joint_3), False, "quat_norm"),
    ("legacy hand 2", b"\x02" + GOOD_LEGACY[1:], True, "bad_hand"),
    (
        "legacy NaN",
        mutate(GOOD_LEGACY, set_f32(joint_offset(1, 0, True), float("nan")), False),
        True,
        "nan",
    ),
    (
        "legacy quat norm",
        mutate(GOOD_LEGACY, set_f32(joint_offset(1, 3, True), 3.0), False),
        True,
        "quat_norm",
    ),
]


@pytest.mark.parametrize(
    ("data", "legacy_ok", "reason"),
    [r[1:] for r in REJECTIONS],
    ids=[r[0] for r in REJECTIONS],
)
def test_rejections(data: bytes, legacy_ok: bool, reason: str) -> None:
    with pytest.raises(ProtocolError) as e:
        hp.decode_packet(data, KEY, legacy_ok)
    assert e.value.reason == reason
    assert reason in hp.REASONS


def test_wrong_key_and_no_key_are_bad_tag() -> None:
    for key in (hp.derive_key("other"), None):
        with pytest.raises(ProtocolError) as e:
            hp.decode_packet(GOOD, key, legacy_ok=True)
        assert e.value.reason == "bad_tag"


def test_valid_packets_pass() -> None:
    # The unmutated inputs of the table decode: every rejection above is due to its mutation.
    assert hp.decode_packet(GOOD, KEY, False).seq == 7
    assert hp.decode_packet(GOOD_LEGACY, KEY, True).legacy
    # An invalid joint may carry a zero quaternion (norm is checked on valid joints only).
    zeroed = mutate(PARTIAL, _zero_quat_of_joint_3)
    assert hp.decode_packet(zeroed, KEY, False).valid_mask == hp.ALL_VALID & ~(1 << 3)
    # Quaternion norms within the tolerance are fine (float32 wire rounding).
    q = unity_rows(5)
    q[:, 3:] *= np.float32(1.015)
    assert not hp.decode_packet(packet(q), KEY, False).legacy


def test_encoder_refuses_bad_arguments() -> None:
    rows = unity_rows()
    with pytest.raises(ValueError):
        hp.encode_mirrorlimb(2, 0, 0, rows[:, :3], rows[:, 3:], hp.ALL_VALID, KEY)
    with pytest.raises(ValueError):
        hp.encode_mirrorlimb(0, 0, 0, rows[:, :3], rows[:, 3:], 1 << 26, KEY)
    with pytest.raises(ValueError):
        hp.encode_legacy(0, rows[:25, :3], rows[:25, 3:])


# --- frame conversion -----------------------------------------------------------------------


def test_decoded_robot_rows_equal_frames_conversion() -> None:
    pkt = hp.decode_packet(packet(unity_rows(9)), KEY, False)
    np.testing.assert_allclose(
        pkt.positions_robot, frames.unity_to_robot_position(pkt.positions_unity), atol=0
    )
    np.testing.assert_allclose(
        pkt.quats_robot_xyzw, frames.unity_to_robot_quat(pkt.quats_unity_xyzw), atol=0
    )


def test_unity_axes_arrive_on_robot_axes() -> None:
    rows = unity_rows(1)
    rows[0, :3] = (0.0, 0.0, 1.0)  # Unity forward
    rows[1, :3] = (1.0, 0.0, 0.0)  # Unity right
    rows[2, :3] = (0.0, 1.0, 0.0)  # Unity up
    rows[3, 3:] = (0.0, 0.0, 0.0, 1.0)
    pkt = hp.decode_packet(packet(rows), KEY, False)
    np.testing.assert_array_equal(pkt.positions_robot[0], (1.0, 0.0, 0.0))  # +X forward
    np.testing.assert_array_equal(pkt.positions_robot[1], (0.0, -1.0, 0.0))  # right is -Y
    np.testing.assert_array_equal(pkt.positions_robot[2], (0.0, 0.0, 1.0))  # up is +Z
    np.testing.assert_array_equal(pkt.quats_robot_xyzw[3], (0.0, 0.0, 0.0, 1.0))


@pytest.mark.parametrize("seed", range(8))
def test_orientation_conjugation_property(seed: int) -> None:
    rows = unity_rows(100 + seed)
    pkt = hp.decode_packet(packet(rows), KEY, False)
    N = frames.T_ROBOT_FROM_UNITY
    expect = N @ matrix_from_xyzw(rows[:, 3:].astype(np.float64)) @ N.T
    np.testing.assert_allclose(matrix_from_xyzw(pkt.quats_robot_xyzw), expect, atol=1e-12)


# --- replay guard ---------------------------------------------------------------------------

MS = 1_000_000


def run_guard(
    events: list[tuple[int, int, int]], window: int = 4, max_age_ms: float = 100.0
) -> tuple[list[str | None], hp.ReplayGuard]:
    """Feed (seq, sender_ms, recv_ms) for one source and hand; verdicts in order."""
    g = hp.ReplayGuard(window, int(max_age_ms * MS), 1000 * MS)
    out = [g.check("s", 1, seq, s_ms * MS, r_ms * MS) for seq, s_ms, r_ms in events]
    return out, g


def test_guard_in_order_stream_has_no_loss() -> None:
    verdicts, g = run_guard([(i, 17 * i, 5000 + 17 * i) for i in range(100)])
    assert verdicts == [None] * 100
    assert g.totals() == {"received": 100, "lost": 0, "reordered": 0, "resyncs": 0}


def test_guard_duplicates_and_old_packets_are_replayed() -> None:
    ev = [(10, 0, 0), (11, 1, 1), (11, 1, 2), (10, 0, 3), (16, 6, 6), (11, 1, 7), (12, 2, 8)]
    verdicts, g = run_guard(ev, window=4)
    # 11 twice, 10 twice, then 11 is 5 behind 16 (outside the window); 12 is 4 behind: late ok.
    assert verdicts == [None, None, "replayed", "replayed", None, "replayed", "late"]
    t = g.totals()
    assert (t["lost"], t["reordered"]) == (3, 1)  # 13, 14, 15 missing; 12 filled its gap


def test_guard_window_zero_accepts_only_increasing() -> None:
    verdicts, _ = run_guard([(1, 0, 0), (3, 2, 2), (2, 1, 3), (4, 3, 4)], window=0)
    assert verdicts == [None, None, "replayed", None]
    verdicts, _ = run_guard([(1, 0, 0), (3, 2, 2), (2, 1, 3), (2, 1, 4)], window=1)
    assert verdicts == [None, None, "late", "replayed"]


def test_guard_stale_packets_by_relative_delay() -> None:
    # Offsets: 1000 ms baseline; packet 3 arrives 150 ms late (max 100): stale.
    ev = [(1, 0, 1000), (2, 10, 1010), (3, 20, 1170), (4, 30, 1031), (5, 40, 1140)]
    verdicts, g = run_guard(ev)
    assert verdicts == [None, None, "stale", None, None]
    assert g.totals()["lost"] == 0  # a stale packet arrived: it is not lost


def test_guard_tolerates_slow_sender_clock() -> None:
    # Sender clock 500 ppm slow over 10 minutes: the offset grows by 300 ms, never stale.
    ev = [(i, int(i * 16.667 * (1 - 5e-4)), int(2000 + i * 16.667)) for i in range(36000)]
    verdicts, _ = run_guard(ev)
    assert set(verdicts) == {None}


def test_guard_forgets_silent_streams() -> None:
    g = hp.ReplayGuard(4, 100 * MS, 1000 * MS)
    assert g.check("s", 0, 500, 0, 0) is None
    assert g.check("s", 0, 500, 0, 10 * MS) == "replayed"
    # Sender restarted after a pause (sequence and clock start again): a fresh stream.
    assert g.check("s", 0, 0, 0, 2000 * MS) is None
    assert g.totals()["received"] == 2


def test_guard_resync_on_huge_jump() -> None:
    verdicts, g = run_guard([(5, 0, 0), (5 + (1 << 20), 1, 1)])
    assert verdicts == [None, None]
    assert g.totals()["lost"] == 0 and g.totals()["resyncs"] == 1


def test_guard_one_source_per_hand() -> None:
    g = hp.ReplayGuard(4, 100 * MS, 1000 * MS)
    assert g.claim("a", 1, 0)
    g.accepted("a", 1, 0)
    assert g.claim("a", 1, 5 * MS)
    assert not g.claim("b", 1, 5 * MS)
    assert g.claim("b", 0, 5 * MS)  # the other hand is free
    assert g.claim("b", 1, 1001 * MS)  # "a" went silent


# --- fuzz -----------------------------------------------------------------------------------


def authentic(b: bytes) -> bytes:
    """A signed v1 packet with a valid header around arbitrary sequence, time and float bytes."""
    head = hp.MAGIC + bytes((1, 1, 0, 0)) + b[:16] + struct.pack("<I", hp.ALL_VALID)
    return resign(bytearray(head + b[16:] + bytes(hp.TAG_SIZE)))


@settings(max_examples=300, deadline=None)
@given(
    st.one_of(
        st.binary(min_size=hp.LEGACY_SIZE, max_size=hp.LEGACY_SIZE),
        st.binary(min_size=hp.BODY_SIZE - 12, max_size=hp.BODY_SIZE - 12).map(authentic),
        st.binary(max_size=2000),
    )
)
def test_arbitrary_bytes_decode_or_raise_protocol_error(data: bytes) -> None:
    """Random floats (huge, subnormal, NaN, inf) in an authentic packet: never another error."""
    try:
        pkt = hp.decode_packet(data, KEY, legacy_ok=True)
    except ProtocolError as e:
        assert e.reason in hp.REASONS
    else:
        assert np.isfinite(pkt.joints_robot).all()
