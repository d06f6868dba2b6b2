"""Operator feedback: the scene-targets codec, haptic rate limiting and edge detection, hand-object
contacts on a real Sim, and the hud / haptic / scene-targets events from a real daemon (TLS,
Socket.IO) on loopback."""

from __future__ import annotations

import asyncio
import io
import ssl
import struct
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest
import socketio

from mirrorlimb import config
from mirrorlimb.control.feedback import ArmTargets, EdgeDetector, HapticLimiter
from mirrorlimb.daemon import HAPTIC_MIN_INTERVAL_NS, Daemon
from mirrorlimb.errors import ProtocolError
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.sim.contacts import HandContacts
from mirrorlimb.sim.simulation import Sim
from mirrorlimb.wire import scene_targets as st
from support import kept_bytes, loopback_overrides

TOKEN = "feedback-test-token-01"
MS = 1_000_000


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


# -- scene-targets codec --------------------------------------------------------------------


def test_targets_round_trip() -> None:
    enc = st.TargetEncoder(("left", "right"))
    flags = np.array([st.FLAG_TARGET | st.FLAG_ENGAGED, st.FLAG_REACHED], dtype=np.uint8)
    pos = np.array([[0.5, -0.25, 1.125], [0.0, 0.0, 0.0]])
    q = np.array([[0.0, 0.0, 0.6, 0.8], [0.0, 0.0, 0.0, 1.0]])
    msg = enc.encode(7, flags, pos, q)
    assert len(msg) == st.message_bytes(2) == 72
    got = st.decode_targets(msg)
    assert got.seq == 7
    left, right = got.arms
    assert (left.side, left.has_target, left.engaged, left.reached) == ("left", True, True, False)
    assert (right.side, right.has_target, right.engaged, right.reached) == (
        "right", False, False, True
    )  # fmt: skip
    np.testing.assert_allclose(left.target_pos_m, pos[0], atol=1e-6)
    np.testing.assert_allclose(left.target_quat_xyzw, q[0], atol=1e-6)
    # one arm: its side index is written, not its position in the message
    one = st.decode_targets(st.TargetEncoder(("right",)).encode(1, flags[:1], pos[:1], q[:1]))
    assert [a.side for a in one.arms] == ["right"]


GOOD = st.TargetEncoder(("right",)).encode(
    3, np.array([1], dtype=np.uint8), np.zeros((1, 3)), np.array([[0.0, 0.0, 0.0, 1.0]])
)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "bad_length"),
        (GOOD[:7], "bad_length"),
        (GOOD[:-1], "bad_length"),
        (GOOD + b"\0", "bad_length"),
        (bytes([2]) + GOOD[1:], "bad_version"),
        (GOOD[:1] + bytes([3]) + GOOD[2:], "bad_length"),
        (GOOD[:8] + bytes([2]) + GOOD[9:], "bad_value"),
    ],
)
def test_targets_decoder_rejects_bad_payloads(payload: bytes, reason: str) -> None:
    with pytest.raises(ProtocolError) as exc:
        st.decode_targets(payload)
    assert exc.value.reason == reason


def test_targets_encoder_checks_shapes_and_sides() -> None:
    with pytest.raises(ValueError, match="sides"):
        st.TargetEncoder(("left", "left"))
    with pytest.raises(ValueError, match="sides"):
        st.TargetEncoder(("middle",))
    enc = st.TargetEncoder(("left",))
    with pytest.raises(ValueError, match="need"):
        enc.encode(1, np.zeros(2, dtype=np.uint8), np.zeros((1, 3)), np.zeros((1, 4)))


def test_arm_targets_snapshot_keeps_the_last_target_and_allocates_nothing() -> None:
    t = ArmTargets(("left", "right"))
    flags = np.zeros(2, dtype=np.uint8)
    pos = np.zeros((2, 3))
    quat = np.zeros((2, 4))
    assert t.read_into(flags, pos, quat) == 0
    p = np.array([0.1, 0.2, 0.3])
    q = np.array([0.0, 1.0, 0.0, 0.0])
    t.publish(1, True, True, False, p, q)
    t.publish(0, False, False, True, np.full(3, np.nan), np.full(4, np.nan))
    t.commit()
    assert t.read_into(flags, pos, quat) == 1
    assert flags.tolist() == [st.FLAG_REACHED, st.FLAG_TARGET | st.FLAG_ENGAGED]
    np.testing.assert_array_equal(pos[1], p)
    np.testing.assert_array_equal(quat[0], [0, 0, 0, 1])  # no target: the old pose stays
    for _ in range(100):
        t.publish(1, True, True, False, p, q)
        t.commit()

    def publish_more() -> None:
        for _ in range(1000):
            t.publish(1, True, True, False, p, q)
            t.commit()

    grown = kept_bytes(publish_more)
    assert grown < 4096, grown


# -- haptic limiting and edges --------------------------------------------------------------


def test_haptic_limiter_allows_one_cue_per_side_per_interval() -> None:
    lim = HapticLimiter(("left", "right"), 150 * MS)
    assert lim.allow("left", 0)
    assert not lim.allow("left", 149 * MS)
    assert lim.allow("right", 149 * MS)  # sides are independent
    assert lim.allow("left", 150 * MS)
    assert not lim.allow("left", 299 * MS)
    assert lim.allow("left", 300 * MS)
    assert not lim.allow("middle", 10**12)  # unknown side: never
    assert lim.dropped == 2
    with pytest.raises(ValueError, match="min_interval_ns"):
        HapticLimiter(("left",), -1)


def test_edge_detector_reports_onsets_and_ends_once() -> None:
    e = EdgeDetector(2)
    assert not e.update(np.array([False, False]))
    assert e.update(np.array([True, False]))
    assert e.rose.tolist() == [True, False] and e.fell.tolist() == [False, False]
    assert not e.update(np.array([True, False]))  # still touching: no new onset
    assert e.update(np.array([False, True]))
    assert e.rose.tolist() == [False, True] and e.fell.tolist() == [True, False]


def test_hand_contacts_on_a_real_sim(panda: Robot) -> None:
    sim = Sim(panda)
    hc = HandContacts(panda, sim.model)
    assert hc.sides == ("right",)
    out = np.zeros(1, dtype=bool)
    sim.step(1)
    assert not hc.touching(sim.data, out)[0]  # objects on the table, hand above it
    assert sim.data.ncon > 0  # ... while other contacts exist (objects on the table)
    tcp = sim.site_position("right_tcp")
    sim.set_object_poses({"can": (tcp, [0.0, 0.0, 0.0, 1.0])})
    sim.step(1)
    assert hc.touching(sim.data, out)[0]
    sim.set_object_poses({"can": (tcp + [0.0, 0.6, -0.2], [0.0, 0.0, 0.0, 1.0])})
    sim.step(1)
    assert not hc.touching(sim.data, out)[0]
    sim.close()


# -- the daemon's events --------------------------------------------------------------------


@pytest.fixture
async def daemon(panda: Robot, tmp_path: Path) -> AsyncIterator[Daemon]:
    cfg = config.load(
        overrides=loopback_overrides(
            tmp_path / "rec", **{"server.token": TOKEN, "record.camera_rate_hz": 0.0}
        )
    )
    d = Daemon(cfg, robot=panda, out=io.StringIO())
    await d.start()
    try:
        yield d
    finally:
        await d.shutdown()


async def _until(cond: Callable[[], Any], steps: int = 1000) -> Any:
    for _ in range(steps):
        if v := cond():
            return v
        await asyncio.sleep(0.01)
    raise AssertionError("condition not reached")


def _controller_frame(seq: int, pos: list[float]) -> dict[str, Any]:
    buttons = [{"pressed": False, "touched": False, "value": 0.0} for _ in range(7)]
    buttons[1] = {"pressed": True, "touched": True, "value": 1.0}  # squeeze: engaged
    identity = [0.0, 0.0, 0.0, 1.0]
    item = {
        "id": "right-0",
        "handedness": "right",
        "profiles": ["meta-quest-touch-plus"],
        "buttons": buttons,
        "axes": [0.0, 0.0, 0.0, 0.0],
        "pose": {"position": list(pos), "orientation": identity},
        "targetRayPose": {"position": list(pos), "orientation": identity},
    }
    return {"timestamp": 1_700_000_000_000 + seq, "seq": seq, "data": [item]}


async def _feed(client: socketio.AsyncClient, pos: list[float]) -> None:
    """Controller frames at ~50 Hz, from ``pos`` as it is when each is sent."""
    seq = 0
    while True:
        seq += 1
        await client.emit("controller-data", _controller_frame(seq, pos))
        await asyncio.sleep(0.02)


def _unreached(msgs: list[bytes]) -> st.ArmTargetState | None:
    if not msgs:
        return None
    arm = st.decode_targets(msgs[-1]).arms[0]
    return arm if arm.has_target and arm.engaged and not arm.reached else None


async def test_hud_haptic_and_targets_events(daemon: Daemon, tmp_path: Path) -> None:
    assert daemon.cert is not None and daemon.web is not None
    base = f"https://127.0.0.1:{daemon.web.port}"
    ctx = ssl.create_default_context(cafile=str(daemon.cert.path))
    got: dict[str, list[Any]] = {"hud": [], "haptic": [], "targets": [], "other": []}
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx)) as http:
        sub = socketio.AsyncClient(http_session=http, reconnection=False)
        bystander = socketio.AsyncClient(http_session=http, reconnection=False)
        sub.on("hud", lambda m: got["hud"].append(m))
        sub.on("haptic", lambda m: got["haptic"].append(m))
        sub.on("scene-targets", lambda m: got["targets"].append(m))
        for ev in ("hud", "haptic", "scene-targets"):
            bystander.on(ev, lambda m: got["other"].append(m))
        for c in (sub, bystander):
            await c.connect(base, auth={"token": TOKEN}, transports=["websocket"])
        headers = {"Authorization": f"Bearer {TOKEN}"}
        pos = [0.1, 1.2, -0.3]
        feeder: asyncio.Task[None] | None = None
        try:
            await sub.emit("scene-subscribe")
            await _until(lambda: got["hud"] and got["targets"])
            hud = got["hud"][-1]
            assert hud["robot"] == "panda"
            assert hud["arms"] == {"right": {"engaged": False, "reachable": True}}
            assert hud["recording"]["state"] == "idle"
            assert hud["input"]["stale"] is True and hud["input"]["age_ms"] is None
            assert hud["task"]["task"] == daemon.pipeline.task_def.text  # type: ignore[union-attr]
            t = st.decode_targets(got["targets"][-1])
            assert [(a.side, a.has_target, a.engaged, a.reached) for a in t.arms] == [
                ("right", False, False, True)
            ]
            # the controller, squeezed: engaging pulses the arm's controller once
            feeder = asyncio.create_task(_feed(sub, pos))
            await _until(lambda: got["haptic"])
            assert got["haptic"] == [{"side": "right", "kind": "engage"}]
            hud = await _until(
                lambda: got["hud"][-1]["arms"]["right"]["engaged"] and got["hud"][-1]
            )
            assert hud["input"]["stale"] is False and hud["input"]["frames"] > 0
            # 1.5 m up and to the side (clipped to the workspace box): out of reach
            pos[0] += 1.5
            pos[1] += 1.5
            t = await _until(lambda: _unreached(got["targets"]), steps=4000)
            want = daemon.pipeline.arms["right"].teleop.intent.target_pos_m
            np.testing.assert_allclose(t.target_pos_m, want, atol=0.05)
            assert np.linalg.norm(t.target_pos_m - daemon.pipeline.sim.ee_pose("right")[0]) > 0.2
            # recording (after the limiter's interval): a cue, and the HUD shows it
            n_hud = len(got["hud"])
            await asyncio.sleep(HAPTIC_MIN_INTERVAL_NS / 1e9)
            async with http.post(base + "/api/record/start", headers=headers) as r:
                assert r.status == 200
            await _until(lambda: len(got["haptic"]) >= 2)
            assert got["haptic"][1] == {"side": "right", "kind": "record_start"}
            rec = await _until(
                lambda: next(
                    (h["recording"] for h in got["hud"][n_hud:] if h["recording"]["elapsed_s"] > 0),
                    None,
                )
            )
            assert rec["state"] == "recording"
            assert got["other"] == []  # not subscribed: nothing
            assert daemon.status()["feedback"]["sent"]["haptic"] == 2
            # the robot's fingers touch an object (the can held between them, in the real
            # physics): a contact cue, once per onset
            await asyncio.sleep(HAPTIC_MIN_INTERVAL_NS / 1e9)
            sim = daemon.pipeline.sim
            for _ in range(50):
                with daemon.control.lock:  # between ticks
                    sim.set_object_poses({"can": (sim.site_position("right_tcp"), [0, 0, 0, 1])})
                if len(got["haptic"]) >= 3:
                    break
                await asyncio.sleep(0.01)
            await _until(lambda: len(got["haptic"]) >= 3)
            assert got["haptic"][2] == {"side": "right", "kind": "contact"}
        finally:
            if feeder is not None:
                feeder.cancel()
            await sub.disconnect()
            await bystander.disconnect()


def test_targets_wire_layout_is_the_documented_one() -> None:
    msg = st.TargetEncoder(("right",)).encode(
        0x01020304,
        np.array([st.FLAG_TARGET | st.FLAG_REACHED], dtype=np.uint8),
        np.array([[1.0, 2.0, 3.0]]),
        np.array([[0.0, 0.0, 0.0, 1.0]]),
    )
    assert msg[:8] == bytes([1, 1, 0, 0, 4, 3, 2, 1])
    assert msg[8:12] == bytes([1, 5, 0, 0])
    assert struct.unpack_from("<7f", msg, 12) == (1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0)


def test_feedback_after_tick_allocates_nothing(panda: Robot, tmp_path: Path) -> None:
    cfg = config.load(overrides=loopback_overrides(tmp_path / "rec", **{"server.token": TOKEN}))
    d = Daemon(cfg, robot=panda, out=io.StringIO())
    p = d.pipeline
    try:
        t_ns = 0
        for _ in range(200):
            t_ns += p.period_ns
            d._feedback_after_tick(p.tick(t_ns))
        info = p.info

        def feed_more() -> None:
            for _ in range(1000):
                info.index += 1
                d._feedback_after_tick(info)

        grown = kept_bytes(feed_more)
        assert grown < 4096, grown
        assert d.arm_targets.seq == 1200
    finally:
        d.recorder.close()
        p.sim.close()


async def test_the_head_camera_panel_streams_jpeg_to_who_asks(panda: Robot, tmp_path: Path) -> None:
    from mirrorlimb.sim.cameras import default_renderer

    sim = Sim(panda)
    try:
        default_renderer(sim.model, 24, 32).close()
    except Exception:
        pytest.skip("offscreen rendering (MUJOCO_GL=egl) unavailable")
    finally:
        sim.close()
    cfg = config.load(
        overrides=loopback_overrides(
            tmp_path / "rec",
            **{
                "server.token": TOKEN,
                "record.camera_rate_hz": 15.0,
                "record.cameras": ["overview"],
            },
        )
    )
    d = Daemon(cfg, robot=panda, out=io.StringIO())
    await d.start()
    got: dict[str, list[Any]] = {"info": [], "frames": [], "other": []}
    try:
        assert d.cert is not None and d.web is not None
        assert d.panel_camera == "overview"  # no head camera on the Panda: the first one
        base = f"https://127.0.0.1:{d.web.port}"
        ctx = ssl.create_default_context(cafile=str(d.cert.path))
        async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx)) as http:
            viewer = socketio.AsyncClient(http_session=http, reconnection=False)
            other = socketio.AsyncClient(http_session=http, reconnection=False)
            viewer.on("camera-info", lambda m: got["info"].append(m))
            viewer.on("camera-frame", lambda m: got["frames"].append(m))
            other.on("camera-frame", lambda m: got["other"].append(m))
            for c in (viewer, other):
                await c.connect(base, auth={"token": TOKEN}, transports=["websocket"])
                await c.emit("scene-subscribe")
            # nobody asked: the rig renders nothing (not recording either)
            await _until(lambda: d.feedback is not None and d.feedback.sent["hud"] >= 2)
            assert d.cameras.stats()["handed_over"] == 0
            await viewer.emit("camera-subscribe", {"on": True})
            await _until(lambda: len(got["frames"]) >= 3)
            assert got["info"][0] == {
                "camera": "overview", "width": 320, "height": 240, "rate_hz": 15.0, "on": True
            }  # fmt: skip
            jpeg = got["frames"][-1]
            assert jpeg[:2] == b"\xff\xd8" and jpeg[-2:] == b"\xff\xd9"
            assert got["other"] == []
            await viewer.emit("camera-subscribe", {"on": False})
            await _until(lambda: d.feedback is not None and d.feedback.camera_viewers == 0)
            await viewer.disconnect()
            await other.disconnect()
    finally:
        await d.shutdown()
