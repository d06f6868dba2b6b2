"""UdpHandReceiver over real UDP sockets on 127.0.0.1."""

from __future__ import annotations

import asyncio
import logging
import socket
from collections.abc import AsyncIterator, Callable
from typing import Any

import numpy as np
import pytest

from mirrorlimb.config import UdpConfig
from mirrorlimb.errors import ConfigError
from mirrorlimb.geometry import xyzw_from_rotvec
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.synthetic.hand import PRESETS, hand_joints
from mirrorlimb.transport.udp import UdpHandReceiver
from mirrorlimb.wire import frames
from mirrorlimb.wire import hand_packet as hp
from mirrorlimb.wire.hand_topology import WRIST
from mirrorlimb.wire.schema import Hand
from support import kept_bytes

TOKEN = "udp-test-token"
KEY = hp.derive_key(TOKEN)
MS = 1_000_000


def robot_hand(side: str = "right", preset: str = "relaxed") -> tuple[np.ndarray, np.ndarray]:
    return hand_joints(
        side,
        PRESETS[preset],
        np.array([0.4, -0.2, 1.0]),
        xyzw_from_rotvec(np.array([0.1, 0.2, 0.3])),
    )


def ml_packet(
    hand_id: int = 1,
    seq: int = 0,
    sender_ns: int = 0,
    mask: int = hp.ALL_VALID,
    joints: tuple[np.ndarray, np.ndarray] | None = None,
    key: bytes = KEY,
) -> bytes:
    p, q = joints if joints is not None else robot_hand("left" if hand_id == 0 else "right")
    pu, qu = frames.robot_to_unity_position(p), frames.robot_to_unity_quat(q)
    return hp.encode_mirrorlimb(hand_id, seq, sender_ns, pu, qu, mask, key)


def legacy_packet(hand_id: int = 1) -> bytes:
    p, q = robot_hand("left" if hand_id == 0 else "right")
    return hp.encode_legacy(
        hand_id, frames.robot_to_unity_position(p), frames.robot_to_unity_quat(q)
    )


class Rig:
    """A receiver on 127.0.0.1:0 with its hub, a raw-sink log and a sending socket."""

    def __init__(self, receiver: UdpHandReceiver, hub: InputHub) -> None:
        self.receiver = receiver
        self.hub = hub
        self.raw: list[tuple[str, int, bytes | str]] = []
        hub.raw_sink = lambda src, t, payload: self.raw.append((src, t, payload))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.addr = ("127.0.0.1", receiver.port)

    async def send(self, *packets: bytes, sock: socket.socket | None = None) -> None:
        """Send and wait until the receiver has seen every datagram (no wall-clock sleeps)."""
        s = sock or self.sock
        target = self.receiver.datagrams + len(packets)
        for pkt in packets:
            s.sendto(pkt, self.addr)
        for _ in range(2000):
            if self.receiver.datagrams >= target:
                return
            await asyncio.sleep(0.001)
        raise AssertionError(f"receiver saw {self.receiver.datagrams} of {target} datagrams")

    def hand(self, side: str) -> Any:
        return self.hub.hand[side].get()


async def make_rig(**cfg_kw: Any) -> Rig:
    cfg = UdpConfig(**{"host": "127.0.0.1", "port": 0, **cfg_kw})
    hub = InputHub()
    receiver = UdpHandReceiver(cfg, hub, token=TOKEN)
    await receiver.start()
    return Rig(receiver, hub)


@pytest.fixture
async def rig() -> AsyncIterator[Rig]:
    r = await make_rig()
    yield r
    r.sock.close()
    await r.receiver.close()


@pytest.fixture
async def rig_factory() -> AsyncIterator[Callable[..., Any]]:
    made: list[Rig] = []

    async def factory(**kw: Any) -> Rig:
        r = await make_rig(**kw)
        made.append(r)
        return r

    yield factory
    for r in made:
        r.sock.close()
        await r.receiver.close()


async def test_hand_arrives_in_robot_frame(rig: Rig) -> None:
    p, q = robot_hand("right")
    await rig.send(ml_packet(1, seq=5, sender_ns=123, joints=(p, q)))
    sample = rig.hand("right")
    assert sample is not None and rig.hand("left") is None
    hand = sample.frame
    assert isinstance(hand, Hand) and hand.handedness == "right"
    np.testing.assert_allclose(hand.joint_positions, p, atol=1e-6)  # float32 on the wire
    np.testing.assert_allclose(hand.joint_orientations_xyzw, q, atol=1e-6)
    np.testing.assert_array_equal(hand.pose.position, hand.joint_positions[WRIST])
    np.testing.assert_array_equal(hand.pose.orientation_xyzw, hand.joint_orientations_xyzw[WRIST])
    assert sample.seq == 5
    assert sample.source == f"udp:127.0.0.1:{rig.sock.getsockname()[1]}"
    st = rig.hub.stats["udp_hand"].snapshot(sample.recv_ns)
    assert st["frames"] == 1 and st["dropped"] == 0


async def test_both_hands_fill_their_slots(rig: Rig) -> None:
    await rig.send(ml_packet(0, seq=0), ml_packet(1, seq=0))
    left, right = rig.hand("left"), rig.hand("right")
    assert left.frame.handedness == "left" and right.frame.handedness == "right"
    pl, _ = robot_hand("left")
    np.testing.assert_allclose(left.frame.joint_positions, pl, atol=1e-6)


async def test_legacy_refused_without_flag(rig: Rig) -> None:
    await rig.send(legacy_packet(1))
    assert rig.hand("right") is None
    assert rig.receiver.snapshot()["drops"] == {"legacy_disabled": 1}
    assert rig.hub.stats["udp_hand"].drops == {"legacy_disabled": 1}


async def test_legacy_accepted_with_flag(
    rig_factory: Callable[..., Any], caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING):
        r = await rig_factory(legacy=True)
    assert any("WITHOUT authentication" in m for m in caplog.messages)
    await r.send(legacy_packet(0), legacy_packet(0), legacy_packet(1))
    assert r.hand("left").seq == 1 and r.hand("right").seq == 0  # counted per hand
    p, _ = robot_hand("left")
    np.testing.assert_allclose(r.hand("left").frame.joint_positions, p, atol=1e-6)
    assert r.receiver.snapshot()["legacy_accepted"] == 3
    await r.send(ml_packet(1, seq=0))  # the authenticated packet still works
    assert r.receiver.snapshot()["accepted"] == 4


async def test_allow_list(rig_factory: Callable[..., Any]) -> None:
    r = await rig_factory(allow=("127.0.0.1",))
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        other.bind(("127.0.0.2", 0))  # all of 127/8 is loopback on Linux
        await r.send(ml_packet(1, seq=0), sock=other)
        assert r.hand("right") is None
        assert r.receiver.snapshot()["drops"] == {"not_allowed": 1}
        assert r.raw == []  # refused sources are not input: not recorded either
        await r.send(ml_packet(1, seq=0))
        assert r.hand("right") is not None
    finally:
        other.close()


def test_allow_list_must_hold_addresses() -> None:
    with pytest.raises(ConfigError):
        UdpHandReceiver(UdpConfig(allow=("headset.local",)), InputHub(), token=TOKEN)


async def test_garbage_never_raises_and_is_counted(rig: Rig) -> None:
    rng = np.random.default_rng(0)
    junk = [b"", b"\x00", rng.bytes(772), rng.bytes(729), rng.bytes(1500), b"MLHP" + bytes(768)]
    junk.append(ml_packet(1, key=hp.derive_key("wrong")))
    await rig.send(*junk)
    snap = rig.receiver.snapshot()
    assert snap["accepted"] == 0 and snap["dropped"] == len(junk)
    assert snap["drops"] == {
        "bad_length": 3,
        "bad_magic": 1,
        "legacy_disabled": 1,
        "bad_version": 1,
        "bad_tag": 1,
    }
    # Every datagram reached the raw sink, bad ones included, except the one that failed its
    # tag: a forged packet is not the operator's input, and replay has no key to reject it.
    assert [payload for _, _, payload in rig.raw] == junk[:-1]
    assert {src for src, _, _ in rig.raw} == {"udp"}
    await rig.send(ml_packet(1, seq=0))
    assert rig.hand("right") is not None


async def test_replay_reorder_and_loss_counters(rig: Rig) -> None:
    t0 = 10**12
    pk = [ml_packet(1, seq=s, sender_ns=t0 + s * 16_666_667) for s in range(6)]
    await rig.send(pk[0], pk[1], pk[3])
    assert rig.receiver.snapshot()["lost"] == 1
    await rig.send(pk[2])  # late, inside the window: fills the gap, not delivered
    snap = rig.receiver.snapshot()
    assert (snap["lost"], snap["reordered"], snap["accepted"], snap["late"]) == (0, 1, 3, 1)
    assert snap["dropped"] == 0
    assert rig.hand("right").seq == 3  # the newer pose stays
    await rig.send(pk[3], pk[0])  # exact replays
    assert rig.receiver.snapshot()["drops"] == {"replayed": 2}


async def test_stale_packets_dropped(rig: Rig) -> None:
    # Sender timestamps 16.7 ms apart but the third one is 600 ms older than its place in the
    # stream: it sat in a queue (or was held back) for longer than max_age (500 ms).
    t0 = 10**12
    await rig.send(ml_packet(1, seq=0, sender_ns=t0), ml_packet(1, seq=1, sender_ns=t0 + 16 * MS))
    await rig.send(ml_packet(1, seq=2, sender_ns=t0 + 33 * MS - 600 * MS))
    assert rig.receiver.snapshot()["drops"] == {"stale": 1}
    assert rig.hand("right").seq == 1


async def test_second_source_is_busy(rig: Rig) -> None:
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        other.bind(("127.0.0.1", 0))
        await rig.send(ml_packet(1, seq=0))
        await rig.send(ml_packet(1, seq=100), sock=other)
        await rig.send(ml_packet(0, seq=100), sock=other)  # the left hand is free
        assert rig.receiver.snapshot()["drops"] == {"source_busy": 1}
        assert rig.hand("right").seq == 0 and rig.hand("left").seq == 100
    finally:
        other.close()


async def test_invalid_joints(rig: Rig) -> None:
    no_wrist = hp.ALL_VALID & ~(1 << WRIST)
    no_tip = hp.ALL_VALID & ~(1 << 10)
    no_knuckle = hp.ALL_VALID & ~(1 << 7) & ~(1 << 0)  # IndexProximal and Palm
    await rig.send(ml_packet(1, seq=0, mask=no_knuckle))  # nothing to fill from yet
    await rig.send(ml_packet(1, seq=1, mask=no_wrist), ml_packet(1, seq=2, mask=no_tip))
    assert rig.receiver.snapshot()["drops"] == {"tracking_lost": 3}
    assert rig.hand("right") is None
    first = robot_hand("right", "open")
    await rig.send(ml_packet(1, seq=3, joints=first))
    second = robot_hand("right", "fist")
    p, q = second
    p_zeroed, q_zeroed = p.copy(), q.copy()
    p_zeroed[[0, 7]] = 0.0  # what a sender writes for joints it has no pose for
    q_zeroed[[0, 7]] = 0.0
    await rig.send(ml_packet(1, seq=4, mask=no_knuckle, joints=(p_zeroed, q_zeroed)))
    hand = rig.hand("right").frame
    assert rig.hand("right").seq == 4
    np.testing.assert_allclose(hand.joint_positions[[0, 7]], first[0][[0, 7]], atol=1e-6)
    np.testing.assert_allclose(hand.joint_positions[10], p[10], atol=1e-6)
    assert rig.receiver.snapshot()["filled_joints"] == 2


async def test_lifecycle_is_idempotent() -> None:
    hub = InputHub()
    r = UdpHandReceiver(UdpConfig(host="127.0.0.1", port=0), hub, token=TOKEN)
    assert r.port == 0
    await r.start()
    port = r.port
    assert port > 0
    await r.start()
    assert r.port == port
    await r.close()
    await r.close()


def test_handle_datagram_does_not_grow_memory() -> None:
    """The hot path (no socket): 1,000 accepted packets leave no growing allocations."""
    hub = InputHub()
    r = UdpHandReceiver(UdpConfig(), hub, token=TOKEN)
    rows = [ml_packet(1, seq=s, sender_ns=s * 16 * MS) for s in range(1200)]
    addr = ("127.0.0.1", 40000)
    for s in range(200):
        r.handle_datagram(rows[s], addr, 10**12 + s * 16 * MS)

    def receive_more() -> None:
        for s in range(200, 1200):
            assert r.handle_datagram(rows[s], addr, 10**12 + s * 16 * MS)

    growth = kept_bytes(receive_more)
    assert growth < 16_000, growth  # one hand in the slot and the stats window, nothing per tick


async def test_stream_600_packets_per_hand_fast_forward(rig: Rig) -> None:
    """10 s of a 60 Hz two-hand stream: sender timestamps 16.7 ms apart, sent without sleeping.

    The receiver never looks at wall-clock spacing (staleness is measured against the
    stream's least-delayed packet), so compressing time does not change what it accepts.
    """
    t0 = 5 * 10**12
    for s in range(600):
        t = t0 + s * 16_666_667
        await rig.send(ml_packet(0, seq=s, sender_ns=t), ml_packet(1, seq=s, sender_ns=t))
    snap = rig.receiver.snapshot()
    assert snap["accepted"] == 1200 and snap["lost"] == 0 and snap["dropped"] == 0
    assert rig.hand("left").seq == 599 and rig.hand("right").seq == 599


@pytest.mark.slow
async def test_stream_real_time_10_s(rig: Rig) -> None:
    from mirrorlimb.synthetic.hand import SyntheticHandSender

    sender = SyntheticHandSender("127.0.0.1", rig.receiver.port, token=TOKEN)
    await sender.start()
    await asyncio.sleep(10.0)
    await sender.close()
    await asyncio.sleep(0.05)
    snap = rig.receiver.snapshot()
    assert snap["accepted"] == sender.sent >= 1000
    assert snap["lost"] == 0 and snap["dropped"] == 0


def test_replay_of_recorded_payloads_gives_the_same_hands() -> None:
    """What the raw sink recorded, re-injected with its receive times, yields equal samples."""
    live_hub, replay_hub = InputHub(), InputHub()
    recorded: list[tuple[str, int, bytes | str]] = []
    live_hub.raw_sink = lambda src, t, payload: recorded.append((src, t, payload))
    live = UdpHandReceiver(UdpConfig(allow=("10.0.0.5",)), live_hub, token=TOKEN)
    replay = UdpHandReceiver(UdpConfig(allow=("10.0.0.5",)), replay_hub, token=TOKEN)
    t0 = 10**12
    stream = [ml_packet(1, seq=s, sender_ns=t0 + s * 16 * MS) for s in (0, 1, 3, 2, 3)]
    stream.insert(2, b"junk")
    live_out = [
        live.handle_datagram(pkt, ("10.0.0.5", 5000), t0 + i * 16 * MS)
        for i, pkt in enumerate(stream)
    ]
    live.handle_datagram(ml_packet(1, seq=9), ("10.0.0.6", 5000), t0 + 99 * MS)  # not allowed
    assert len(recorded) == len(stream)
    replay_out = [replay.replay_datagram(p, t) for _, t, p in recorded if isinstance(p, bytes)]
    assert replay_out == live_out == [True, True, False, True, False, False]
    a, b = live_hub.hand["right"].get(), replay_hub.hand["right"].get()
    assert a is not None and b is not None
    assert (a.seq, a.recv_ns) == (b.seq, b.recv_ns)
    np.testing.assert_array_equal(a.frame.joint_positions, b.frame.joint_positions)
    live_drops = dict(live.snapshot()["drops"])
    live_drops.pop("not_allowed")
    assert live_drops == replay.snapshot()["drops"] == {"bad_length": 1, "replayed": 1}
