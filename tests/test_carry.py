"""The state each control stage carries into the next step is in an episode's initial state, so
an episode that opens at any moment of a session (an arm engaged and moving, just released,
the IK out of reach and pausing its restarts, the fingers mid-retarget) replays exactly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mirrorlimb import config
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.control.pipeline import Pipeline
from mirrorlimb.episodes.replay import replay
from mirrorlimb.errors import RecordingError
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.inputs.udp import HandStream
from mirrorlimb.inputs.webxr import ingest_payload
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.synthetic.hand import PRESETS, SyntheticHandSender, interpolate
from mirrorlimb.synthetic.operator import ControllerState, controller_frame, webxr_delta
from mirrorlimb.wire.webxr import SOURCE_HANDLE
from support import offline_recorder

NS = 1_000_000_000
TOKEN = "carry-test-token-0123"
P0_LEFT = np.array([-0.2, 1.0, -0.3])  # WebXR local-floor
#: the session's phases (s): engaged and moving with the thumbstick pushed; released; engaged
#: again, the controller turned half a turn; back
RELEASE_S, REENGAGE_S, FAR_S, BACK_S, END_S = 1.2, 1.5, 2.0, 2.6, 3.2
#: ticks at which an episode opens: engaged mid-motion, released (fine-tune and anchors of the
#: first engagement still held), engaged and the wrist turning
ROTATE_AT = (40, 135, 230)


def _left(t: float) -> ControllerState:
    engaged = t < RELEASE_S or t >= REENGAGE_S
    s = min(t / RELEASE_S, 1.0)
    delta = np.array([0.03 * s, 0.02 * np.sin(4 * t), 0.02 * s])
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    if FAR_S <= t < BACK_S:
        # the controller turned about the vertical: the gate ramps the wrist after it
        yaw = 3.0 * min((t - FAR_S) / 0.3, 1.0)
        quat = np.array([0.0, np.sin(yaw / 2), 0.0, np.cos(yaw / 2)])  # WebXR: Y up
    return ControllerState(
        P0_LEFT + webxr_delta(delta),
        quat,
        squeeze=1.0 if engaged else 0.0,
        trigger=0.5 * s,
        # thumbstick right and forward while first engaged: the wrist fine-tune moves
        axes=(0.0, 0.0, 0.8, -0.6) if t < 0.8 else (0.0, 0.0, 0.0, 0.0),
    )


def _session(robot: Robot, tmp_path: Path) -> list[Path]:
    """Left controller and right tracked hand at their real rates through the real decoders,
    a step on each arrival, an episode opening at each of ``ROTATE_AT``."""
    cfg = config.replace(config.Config(robot=robot.name), teleop__mode_right="hand")
    hub = InputHub()
    p = Pipeline(cfg, robot, hub)
    rec = offline_recorder(cfg, robot, tmp_path, hub)
    p.recorder = rec
    wrist = np.array([0.3, -0.16, 0.9])
    ident = np.array([0.0, 0.0, 0.0, 1.0])

    def hand_script(t: float) -> dict[str, Any]:
        s = 0.5 - 0.5 * np.cos(2.5 * t)
        pose = interpolate(PRESETS["open"], PRESETS["pinch"], s)
        return {"right": (pose, wrist + np.array([0.0, 0.0, 0.02 * s]), ident)}

    sender = SyntheticHandSender(token=TOKEN, script=hand_script, rate_hz=60.0)
    stream = HandStream(cfg.udp, hub, token=TOKEN)
    files: list[Path] = []
    t_ns, seq = 0, 0
    next_frame, next_pkt = 0, 0
    tick = 0
    while t_ns <= END_S * NS:
        while min(next_frame, next_pkt) <= t_ns:  # in order of arrival, as the daemon
            if next_frame <= next_pkt:
                frame = json.dumps(controller_frame(seq, {"left": _left(next_frame / NS)}))
                hub.raw(SOURCE_HANDLE, next_frame, frame)
                ingest_payload(hub, SOURCE_HANDLE, frame, next_frame)
                p.react(next_frame)
                seq += 1
                next_frame += NS // 90
            else:
                for data in sender.packets(next_pkt / NS, next_pkt):
                    stream.handle_datagram(data, ("127.0.0.1", 40000), next_pkt)
                    p.react(next_pkt)
                next_pkt += NS // 60
        if tick == 20:
            p.request_engage("right", True)
        p.tick(t_ns)
        tick += 1
        t_ns += p.period_ns
        if tick in ROTATE_AT:  # between ticks, as the daemon opens an episode
            if rec.recording:
                saved = rec.stop()
                assert saved is not None
                files.append(saved)
            state = p.initial_state()
            state["udp"] = stream.carry_state()  # as the daemon's episode metadata
            rec.start(metadata={"initial_state": state, "scene": p.scene_state()})
    saved = rec.stop()
    assert saved is not None and rec.stats()["dropped"] == 0, rec.stats()["dropped_by_topic"]
    files.append(saved)
    return files


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


@pytest.fixture(scope="module")
def episodes(g1: Robot, tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    return _session(g1, tmp_path_factory.mktemp("carry"))


@pytest.mark.parametrize("k", range(len(ROTATE_AT)))
def test_an_episode_opened_at_any_moment_replays_exactly(episodes: list[Path], k: int) -> None:
    result = replay(episodes[k], check=True)
    assert result.ticks > 50
    assert result.mismatched_ticks == 0 and result.max_abs_diff_rad == 0.0, result


def test_the_session_reaches_the_states_that_outlive_a_step(episodes: list[Path]) -> None:
    """What the episodes open with: the left arm engaged in the first and last and released in
    the second, its fine-tune held over the release, the right hand engaged with its gate
    holding a reference, and a sample in each slot that the arms have already taken."""
    from mirrorlimb.episodes.reader import read_metadata

    states = [json.loads(read_metadata(f)["initial_state"])["carry"] for f in episodes]
    engaged = [s["arms"]["left"]["teleop"]["intent"]["engaged"] for s in states]
    assert engaged == [True, False, True]
    finetune = np.array(states[1]["arms"]["left"]["teleop"]["_finetune_rad"])
    assert np.abs(finetune).max() > 0.05
    for s in states:
        assert s["arms"]["right"]["teleop"]["intent"]["engaged"]
        assert s["hands"]["right"]["gate"]["_last_sample_ns"] is not None
        assert s["inputs"]["handle"]["left"]["sample"] is not None
        assert s["inputs"]["hand"]["right"]["sample"] is not None
        assert not s["inputs"]["handle"]["left"]["fresh"]


def test_every_stage_round_trips_through_json(g1: Robot) -> None:
    cfg = config.replace(config.Config(robot=g1.name), teleop__mode_right="hand")
    a = Pipeline(cfg, g1, InputHub())
    a.arms["left"].teleop._finetune_rad[:] = [0.1, -0.2, 0.3]
    a.arms["left"].gate._smoother._kf._vel[:] = [0.5, 0.25, -1.0]
    a.ik._arms["left"].seed_cursor = 3
    a.hands["right"].mapper._q[0] += 0.125  # type: ignore[attr-defined]
    state = json.loads(json.dumps(a.carry_state()))
    b = Pipeline(cfg, g1, InputHub(), sim=a.sim)
    assert b.carry_state() != state
    b.restore_carry(state)
    assert b.carry_state() == state


def test_a_carried_state_that_does_not_fit_is_refused(g1: Robot) -> None:
    p = Pipeline(config.Config(robot=g1.name), g1, InputHub())
    state = p.carry_state()
    del state["arms"]["left"]
    with pytest.raises(RecordingError, match="left arm"):
        p.restore_carry(state)
    state = p.carry_state()
    state["ik"]["right"]["seeds"] = [[0.0]]
    with pytest.raises(RecordingError, match="seeds"):
        p.restore_carry(state)


def test_ik_restart_memory_carries_over(g1: Robot) -> None:
    """Two solvers, one restored from the other in the middle of its restarts (a wrist turned
    beyond the joints' limits): the same solutions and the same restart memory after; a
    solver without that memory answers the same targets differently."""
    cfg = config.Config(robot=g1.name).ik
    m = g1.pin_model
    q = np.clip(np.zeros(m.nq), m.lowerPositionLimit, m.upperPositionLimit)
    a = ArmIK(m, g1.arms, cfg)
    p0, q0 = a.fk(q, "right")
    turned = ArmTarget(p0 + np.array([0.05, 0.1, 0.05]), np.array([0.0, 0.0, 1.0, 0.0]))
    a.solve(q, {"right": turned})
    assert a.carry_state()["right"]["seed_cursor"] != 0  # restarts under way
    b = ArmIK(m, g1.arms, cfg)
    b.restore_carry(json.loads(json.dumps(a.carry_state())))
    fresh = ArmIK(m, g1.arms, cfg)
    diverged = False
    for target in (turned, ArmTarget(p0 + np.array([0.02, 0.0, 0.0]), q0), turned, turned):
        ra = a.solve(q, {"right": target})
        rb = b.solve(q, {"right": target})
        rf = fresh.solve(q, {"right": target})
        np.testing.assert_array_equal(ra.q_rad, rb.q_rad)
        assert ra.arms["right"][:6] == rb.arms["right"][:6]  # all but the time taken
        assert a.carry_state() == b.carry_state()
        diverged |= ra.arms["right"][:6] != rf.arms["right"][:6]
        diverged |= a.carry_state() != fresh.carry_state()
    assert diverged


def test_the_udp_stream_judges_datagrams_after_the_start_as_it_did_live() -> None:
    """A late packet, a packet with joints masked out and a delayed (stale) one right after an
    episode opens: the replayed stream, restored from the carried state, takes or drops each
    as the live one did; a fresh stream takes all three."""
    from mirrorlimb.inputs.udp import HandStream
    from mirrorlimb.wire.hand_packet import ALL_VALID, derive_key, encode_mirrorlimb
    from mirrorlimb.wire.hand_topology import NUM_JOINTS

    cfg = config.Config().udp
    key = derive_key(TOKEN)
    pos = np.tile([0.1, 1.0, 0.3], (NUM_JOINTS, 1))
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (NUM_JOINTS, 1))
    ms = 1_000_000

    def pkt(seq: int, mask: int = ALL_VALID) -> bytes:
        return encode_mirrorlimb(1, seq, seq * 16 * ms, pos + 0.001 * seq, quat, mask, key)

    live = HandStream(cfg, InputHub(), token=TOKEN)
    for seq in range(1, 51):  # before the episode: the clock baseline and the sequence
        assert live.handle_datagram(pkt(seq), ("127.0.0.1", 40000), 5 * ms + seq * 16 * ms)
    state = json.loads(json.dumps(live.carry_state()))
    replayed = HandStream(cfg, InputHub())
    replayed.restore_carry(state)
    fresh = HandStream(cfg, InputHub())
    one_joint_lost = ALL_VALID & ~(1 << 3)  # a thumb joint: filled from the last pose
    after = [
        (pkt(48), 5 * ms + 51 * 16 * ms),  # late: a newer pose is already in place
        (pkt(52, one_joint_lost), 5 * ms + 52 * 16 * ms),
        (pkt(53), 5 * ms + 53 * 16 * ms + 600 * ms),  # 600 ms later than its stream: stale
        (pkt(54), 5 * ms + 54 * 16 * ms),
    ]
    verdicts = {"live": [], "replayed": [], "fresh": []}
    for data, recv in after:
        verdicts["live"].append(live.handle_datagram(data, ("127.0.0.1", 40000), recv))
        verdicts["replayed"].append(replayed.replay_datagram(data, recv))
        verdicts["fresh"].append(fresh.replay_datagram(data, recv))
    assert verdicts["live"] == [False, True, False, True]
    assert verdicts["replayed"] == verdicts["live"]
    assert verdicts["fresh"] != verdicts["live"]
    a, b = live._hub.hand["right"].get(), replayed._hub.hand["right"].get()
    assert a is not None and b is not None
    np.testing.assert_array_equal(a.frame.joint_positions, b.frame.joint_positions)


def test_a_gripper_robot_carries_its_state_too(panda: Robot) -> None:
    a = Pipeline(config.Config(robot=panda.name), panda, InputHub())
    side = next(iter(a.hands))
    a.hands[side].mapper.closure(0.75)  # the gripper's last output
    state = json.loads(json.dumps(a.initial_state()))
    b = Pipeline(config.Config(robot=panda.name), panda, InputHub(), sim=a.sim)
    assert b.carry_state() != state["carry"]
    b.restore(state)
    assert b.carry_state() == state["carry"]


def test_physics_replays_from_an_episode_opened_with_the_can_in_the_hand(
    g1: Robot, tmp_path: Path
) -> None:
    """The simulated objects of a replay follow the live ones, sleeping ones included: the
    episode opens mid-carry, with the box and the plate asleep on the table. (Restored awake,
    a sleeping object settled anew and ended 0.4 mm from the live one.)"""
    from mirrorlimb.episodes.reader import read_episode
    from mirrorlimb.synthetic.offline import run_task

    cfg = config.Config(robot=g1.name)
    p = Pipeline(cfg, g1, InputHub())
    rec = offline_recorder(cfg, g1, tmp_path, p.hub)

    def on_tick(pp: Pipeline, phase: str) -> None:
        if phase == "carry" and not rec.recording:
            rec.start(metadata={"initial_state": pp.initial_state(), "scene": pp.scene_state()})

    run_task(cfg, g1, 4, pipeline=p, recorder=rec, on_tick=on_tick)
    path = rec.stop()
    assert path is not None and rec.stats()["dropped"] == 0, rec.stats()["dropped_by_topic"]
    out = tmp_path / "replayed.mcap"
    result = replay(path, check=True, out=out)
    assert result.mismatched_ticks == 0 and result.max_abs_diff_rad == 0.0

    def objects(f: Path) -> np.ndarray:
        last: dict[str, Any] = {}
        for _, _, m in read_episode(f, {"/tf"}):
            last = m
        return np.array(
            [
                [t["translation"][k] for k in "xyz"]
                for t in last["transforms"]
                if t["child_frame_id"].startswith("object/")
            ]
        )

    live, replayed = objects(path), objects(out)
    assert live.shape == replayed.shape and live.shape[0] >= 3
    assert np.abs(live - replayed).max() < 1e-5
