"""Episodes recorded by the real daemon: schemas, log times, replay (exact and deterministic),
`info`, the checked-in episode, SIGINT and a failing disk."""

from __future__ import annotations

import asyncio
import io
import json
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from mirrorlimb import cli, config
from mirrorlimb.daemon import Daemon
from mirrorlimb.episodes import topics as mcap_schemas
from mirrorlimb.episodes.reader import EpisodeReader, read_episode, read_metadata
from mirrorlimb.episodes.replay import replay
from mirrorlimb.episodes.writer import Recorder
from mirrorlimb.robots import Robot
from support import FakeFullDisk, loopback_overrides

DATA = Path(__file__).parent / "data"
TOKEN = "episode-test-token-0123"


def _cfg(tmp: Path) -> config.Config:
    extra = {"server.token": TOKEN, "record.camera_rate_hz": 0.0}
    return config.load(overrides=loopback_overrides(tmp, **extra))


async def _session(d: Daemon, *, reset: bool = True) -> None:
    """A short operator session: controllers (both arms), a scene reset (next seed), then the
    right hand over UDP."""
    from mirrorlimb.synthetic.hand import PRESETS, SyntheticHandSender, interpolate
    from mirrorlimb.synthetic.operator import ControllerOperator, ControllerState, webxr_delta

    assert d.web is not None and d.udp is not None and d.cert is not None
    p0 = {"right": np.array([0.2, 1.0, -0.3]), "left": np.array([-0.2, 1.0, -0.3])}

    def script(t: float) -> dict[str, ControllerState]:
        s = min(max((t - 0.2) / 1.2, 0.0), 1.0)
        out = {}
        for side, sign in (("right", -1.0), ("left", 1.0)):
            delta = np.array([0.03, sign * 0.02, 0.02]) * s
            out[side] = ControllerState(
                p0[side] + webxr_delta(delta),
                squeeze=1.0 if 0.2 <= t <= 1.8 else 0.0,
                trigger=s,
            )
        return out

    op = ControllerOperator(f"https://127.0.0.1:{d.web.port}", TOKEN, cafile=d.cert.path)
    await op.connect()
    try:
        await op.run(script, 2.0)
    finally:
        await op.close()
    if reset:
        await asyncio.sleep(0.2)  # both arms released: a reset is allowed
        d.pipeline.request_reset()
    t0 = time.monotonic()
    wrist = np.array([0.3, -0.16, 0.9])
    ident = np.array([0.0, 0.0, 0.0, 1.0])

    def hand_script(t: float) -> dict[str, Any]:
        s = min(max((time.monotonic() - t0 - 0.5) / 0.8, 0.0), 1.0)
        return {"right": (interpolate(PRESETS["open"], PRESETS["pinch"], s), wrist, ident)}

    sender = SyntheticHandSender("127.0.0.1", d.udp.port, token=TOKEN, script=hand_script)
    await sender.start()
    try:
        await asyncio.sleep(0.3)
        d.pipeline.request_engage("right", True)
        await asyncio.sleep(1.3)
        d.pipeline.request_engage("right", False)
        await asyncio.sleep(0.1)
    finally:
        await sender.close()


async def record_session(robot: Robot, out_dir: Path) -> Path:
    d = Daemon(_cfg(out_dir), robot=robot, record_on_start=True, out=io.StringIO())
    await d.start()
    try:
        await _session(d)
    finally:
        await d.shutdown()
    assert d.last_episode is not None
    return d.last_episode


@pytest.fixture(scope="module")
def episode(g1: Robot, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return asyncio.run(record_session(g1, tmp_path_factory.mktemp("episode")))


def test_every_topic_present_and_valid_against_its_schema(episode: Path) -> None:
    seen: dict[str, int] = defaultdict(int)
    for topic, _, msg in read_episode(episode):
        schema = mcap_schemas.schema_for(topic)
        assert schema is not None, topic
        if seen[topic] < 50:  # validating every message is slow; the first 50 of each
            jsonschema.validate(msg, schema)
        seen[topic] += 1
    expected = {
        "/input/raw", "/input/handle", "/input/hand", "/gate", "/target/left", "/target/right",
        "/ik", "/command/joints", "/command/input",
        "/state/joints", "/tf", "/metrics", "/task",
    }  # fmt: skip
    assert expected <= set(seen), sorted(seen)
    sources = {m["source"] for _, _, m in read_episode(episode, {"/input/raw"})}
    assert sources == {"socketio:controller-data", "udp"}


def test_log_times_monotonic_per_channel(episode: Path) -> None:
    last: dict[str, int] = {}
    for topic, t_ns, _ in read_episode(episode):
        assert t_ns >= last.get(topic, 0), topic
        last[topic] = t_ns


def test_metadata_names_robot_config_version_and_initial_state(episode: Path) -> None:
    meta = read_metadata(episode)
    assert meta["robot"] == "g1_dex" and meta["version"]
    assert config.from_dict(__import__("tomllib").loads(meta["config"])).robot == "g1_dex"
    state = json.loads(meta["initial_state"])
    assert len(state["q_cmd"]) == 28


def test_replay_check_passes_and_is_deterministic(episode: Path, tmp_path: Path) -> None:
    a = replay(episode, check=True, out=tmp_path / "a.mcap")
    assert a.ok and a.ticks > 300 and a.max_abs_diff_rad <= 1e-9, a.to_dict()
    # commands on input arrival (control.on_input): most fresh input went through them
    assert a.input_steps > a.ticks / 4, a.to_dict()
    replay(episode, out=tmp_path / "b.mcap")

    def commands(p: Path) -> list[list[float]]:
        return [m["position"] for _, _, m in read_episode(p, {"/command/joints"})]

    assert commands(tmp_path / "a.mcap") == commands(tmp_path / "b.mcap")
    assert len(commands(tmp_path / "a.mcap")) == a.ticks


def test_replay_check_detects_a_difference(episode: Path, tmp_path: Path) -> None:
    # Rewrite the episode with one recorded command changed: --check must fail and say where.
    from mirrorlimb.episodes.replay import format_diff

    reader = EpisodeReader(episode)
    msgs = list(reader.messages())
    meta = reader.metadata
    rec = Recorder(
        config.replace(config.load(), record__dir=str(tmp_path)).record,
        robot=meta["robot"],
        config_text=meta["config"],
        version=meta["version"],
    )
    rec.start(metadata={"initial_state": json.loads(meta["initial_state"])})
    n_cmd = 0
    for topic, t_ns, data in msgs:
        msg = json.loads(data)
        if topic == "/input/raw":
            payload = msg["payload"]
            if msg["encoding"] == "base64":
                import base64

                payload = base64.b64decode(payload)
            rec.write_raw(msg["source"], t_ns, payload)
            continue
        if topic == "/command/joints":
            n_cmd += 1
            if n_cmd == 100:
                msg["position"][3] += 0.01
        rec.write(topic, t_ns, msg)
        time.sleep(0) if n_cmd % 200 else time.sleep(0.01)  # let the writer keep up
    path = rec.stop()
    assert path is not None
    r = replay(path, check=True)
    assert not r.ok and r.mismatched_ticks >= 1
    text = format_diff(r)
    assert "tick 99" in text and "left_elbow_joint" in text


def test_info_reports_topics_and_gate(episode: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["info", str(episode)]) == 0
    out = capsys.readouterr().out
    assert "/command/joints" in out and "gate" in out.lower()


def test_checked_in_episode_replays_exactly() -> None:
    files = sorted(DATA.glob("*.mcap"))
    assert files, "tests/data holds a recorded demo episode (tests/data/make_episode.py)"
    out = subprocess.run(
        # 1e-6 rad absorbs last-bit differences of another CPU's BLAS; a real change in what
        # the pipeline commands differs by far more (see test_replay_check_detects_a_difference)
        [sys.executable, "-m", "mirrorlimb.cli", "replay", str(files[0]), "--check",
         "--tolerance", "1e-6"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "check passed" in out.stderr


async def test_failing_disk_stops_recording_and_teleop_goes_on(g1: Robot, tmp_path: Path) -> None:
    d = Daemon(_cfg(tmp_path), robot=g1, out=io.StringIO())
    rec = Recorder(
        d.cfg.record,
        robot=g1.name,
        config_text="",
        version="test",
        opener=lambda p: FakeFullDisk(p, 200_000),  # type: ignore[arg-type,return-value]
    )
    d.recorder = rec
    d.hub.raw_sink = rec.raw_sink
    d.pipeline.recorder = rec
    await d.start()
    try:
        await d._api_record("start")
        start = d.pipeline.sim.ee_pose("right")[0].copy()
        await _session(d, reset=False)
        status = d.status()
        assert status["recording"]["error"], status["recording"]
        assert "No space left" in status["recording"]["error"]
        ticks = d.control.ticks
        await asyncio.sleep(0.2)
        assert d.control.ticks > ticks and d.control.errors == 0  # the loop runs on
        moved = np.linalg.norm(d.pipeline.sim.ee_pose("right")[0] - start)
        assert moved > 0.01  # teleoperation went on after the disk filled
    finally:
        await d.shutdown()


@pytest.mark.slow
def test_sigint_finishes_the_open_episode(tmp_path: Path) -> None:
    env = {**os.environ, "MIRRORLIMB_DATA_DIR": str(tmp_path / "data")}
    rec_dir = tmp_path / "rec"
    proc = subprocess.Popen(
        [sys.executable, "-m", "mirrorlimb.cli", "serve", "--robot", "panda", "--record",
         "--host", "127.0.0.1", "--port", "0", "--udp-port", "0", "--record-dir", str(rec_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if proc.stdout.readline().startswith("episodes go to"):
                break
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    files = list(rec_dir.glob("*.mcap"))
    assert len(files) == 1
    reader = EpisodeReader(files[0])
    n = sum(1 for _ in reader.messages({"/command/joints"}))
    assert reader.complete and not reader.truncated and n >= 50


def test_metadata_joint_names_are_a_json_list(episode: Path) -> None:
    names = json.loads(read_metadata(episode)["joint_names"])
    assert isinstance(names, list) and len(names) == 28 and names[0].endswith("_joint")


async def test_unwritable_record_dir_is_a_clear_error_and_teleop_goes_on(
    g1: Robot, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the record directory should be")
    d = Daemon(_cfg(blocker / "rec"), robot=g1, out=io.StringIO())
    await d.start()
    try:
        with caplog.at_level("ERROR"):
            await asyncio.to_thread(d._button_record, "start")  # the left controller's X
        assert any("recording start failed" in r.getMessage() for r in caplog.records)
        status = d.status()
        assert status["recording"]["state"] == "error" and status["recording"]["error"]
        ticks = d.control.ticks
        await asyncio.sleep(0.2)
        assert d.control.ticks > ticks and d.control.errors == 0
    finally:
        await d.shutdown()


def _mcap_library_messages(path: Path, topics: set[str]) -> tuple[list[Any], dict[str, str]]:
    """The reference: mcap's own stream reader, stopping at the first error (a torn tail)."""
    from mcap.records import Channel, Chunk, Message, Metadata
    from mcap.stream_reader import StreamReader, breakup_chunk

    out: list[Any] = []
    meta: dict[str, str] = {}
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        records = StreamReader(f, emit_chunks=True, record_size_limit=1 << 31).records
        while True:
            try:
                record = next(records)
                inner = (
                    breakup_chunk(record, validate_crc=True)
                    if isinstance(record, Chunk)
                    else [record]
                )
            except Exception:  # StopIteration at the end, or the torn tail
                break
            for rec in inner:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and channels.get(rec.channel_id) in topics:
                    out.append((channels[rec.channel_id], rec.log_time, bytes(rec.data)))
                elif isinstance(rec, Metadata) and rec.name == "mirrorlimb":
                    meta.update(rec.metadata)
    return out, meta


@pytest.mark.parametrize("fraction", [1.0, 0.6, 0.2, 0.0])
def test_reader_matches_the_mcap_library(tmp_path: Path, fraction: float) -> None:
    """The episode reader yields what mcap's reader yields, whole or torn, metadata too."""
    data = sorted(DATA.glob("*.mcap"))[0].read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * fraction)])
    topics = {"/command/joints", "/input/raw", "/tf", "/gate"}
    reader = EpisodeReader(path)
    ours = [(t, n, bytes(d)) for t, n, d in reader.messages(topics)]
    theirs, meta = _mcap_library_messages(path, topics)
    assert ours == theirs
    assert reader.metadata == meta
    assert reader.complete == (fraction == 1.0)
    assert reader.truncated == (fraction < 1.0)
    if fraction < 1.0:
        assert reader.truncation and "stopped reading at byte" in reader.truncation
    if fraction == 1.0:
        assert len(ours) > 300 and meta["robot"]
