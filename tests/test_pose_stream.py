"""pose_stream: the scene-poses codec (round trip, quantisation bound, literal payloads)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mirrorlimb.errors import ProtocolError
from mirrorlimb.wire import scene_poses as ps


def _random_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    pos = rng.uniform(-3.0, 3.0, (n, 3))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return pos, q


def _angle_rad(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0.0, 1.0))


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 64))
def test_round_trip_within_the_quantisation_bound(seed: int, n: int) -> None:
    pos, q = _random_poses(np.random.default_rng(seed), n)
    data = ps.PoseEncoder(n).encode(123456, 3, 1.7e12 + 0.25, 42.5, pos, q)
    assert len(data) == ps.message_bytes(n) == 24 + 20 * n
    out = ps.decode_poses(data)
    header = (out.seq, out.flags, out.stamp_unix_ms, out.sim_time_s)
    assert header == (123456, 3, 1.7e12 + 0.25, 42.5)
    # half a 0.1 mm unit per axis
    assert np.all(np.abs(out.positions_m - pos) <= 0.5e-4 + 1e-12)
    # int16 components: at most ~6e-5 rad of rotation; w >= 0 on the wire
    assert np.all(_angle_rad(out.quats_xyzw, q) <= 1e-4)
    assert np.all(out.quats_xyzw[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(out.quats_xyzw, axis=1), 1.0, atol=1e-12)


def test_literal_message() -> None:
    """The exact bytes of one body at (1 m, -2 m, 0.5 mm) rotated 90 degrees about +Z: what
    the page's decoder (webxr_client/js/scene_wire.js) reads."""
    h = np.sqrt(0.5)
    data = ps.PoseEncoder(1).encode(
        7, ps.FLAG_RIGHT_ENGAGED, 1000.5, 2.0, np.array([[1.0, -2.0, 0.0005]]),
        np.array([[0.0, 0.0, -h, -h]]),  # the same rotation as (0, 0, h, h)
    )  # fmt: skip
    expected = struct.pack("<BBHIdd", 1, 2, 1, 7, 1000.5, 2.0) + struct.pack(
        "<3i4h", 10000, -20000, 5, 0, 0, 23170, 23170
    )
    assert data == expected


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "bad_length"),
        (b"\x01" * 23, "bad_length"),
        (struct.pack("<BBHIdd", 2, 0, 0, 0, 0.0, 0.0), "bad_version"),
        (struct.pack("<BBHIdd", 1, 0, 2, 0, 0.0, 0.0) + b"\x00" * 20, "bad_length"),
        (struct.pack("<BBHIdd", 1, 0, 1, 0, 0.0, 0.0) + b"\x00" * 21, "bad_length"),
    ],
)
def test_malformed_messages_are_refused(payload: bytes, reason: str) -> None:
    with pytest.raises(ProtocolError) as err:
        ps.decode_poses(payload)
    assert err.value.reason == reason


def test_encoder_normalises_and_guards_its_inputs() -> None:
    enc = ps.PoseEncoder(3)
    pos = np.array([[0.0, 0.0, 0.0], [1e9, -1e9, np.nan], [0.1, 0.2, 0.3]])
    q = np.array([[0.0, 0.0, 0.0, 2.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, np.nan]])
    out = ps.decode_poses(enc.encode(1, 0, 0.0, 0.0, pos, q))
    np.testing.assert_allclose(out.quats_xyzw[0], [0, 0, 0, 1])  # scaled quaternion
    np.testing.assert_allclose(out.quats_xyzw[1], [0, 0, 0, 1])  # zero -> identity
    assert np.all(np.isfinite(out.positions_m)) and np.all(np.isfinite(out.quats_xyzw))
    # out of range saturates at int32 instead of wrapping around
    assert out.positions_m[1, 0] > 2e5 and out.positions_m[1, 1] < -2e5
    with pytest.raises(ValueError, match=r"need \(3, 3\)"):
        enc.encode(1, 0, 0.0, 0.0, pos[:2], q)
    with pytest.raises(ValueError):
        ps.PoseEncoder(-1)


def test_sequence_wraps_at_32_bits() -> None:
    data = ps.PoseEncoder(0).encode(2**32 + 5, 0, 0.0, 0.0, np.zeros((0, 3)), np.zeros((0, 4)))
    assert ps.decode_poses(data).seq == 5
