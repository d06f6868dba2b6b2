"""The daemon end to end, over real sockets on loopback: Socket.IO over TLS and UDP in, the
real control loop, IK and MuJoCo out."""

from __future__ import annotations

import asyncio
import io
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import AsyncIterator, Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.robots import Robot
from mirrorlimb.synthetic.hand import PRESETS, SyntheticHandSender
from mirrorlimb.synthetic.operator import ControllerOperator, ControllerState, webxr_delta
from support import loopback_overrides

TOKEN = "daemon-test-token-0123"
P0 = {"right": np.array([0.2, 1.0, -0.3]), "left": np.array([-0.2, 1.0, -0.3])}


@pytest.fixture
async def daemon(g1: Robot, tmp_path: Path) -> AsyncIterator[Daemon]:
    cfg = config.load(overrides=loopback_overrides(tmp_path / "rec", **{"server.token": TOKEN}))
    d = Daemon(cfg, robot=g1, out=io.StringIO())
    await d.start()
    try:
        yield d
    finally:
        await d.shutdown()


async def _operator(d: Daemon) -> ControllerOperator:
    assert d.web is not None and d.cert is not None
    op = ControllerOperator(f"https://127.0.0.1:{d.web.port}", TOKEN, cafile=d.cert.path)
    await op.connect()
    return op


def _ee(d: Daemon, side: str) -> np.ndarray:
    return d.pipeline.sim.ee_pose(side)[0].copy()


def _path(
    deltas: Mapping[str, np.ndarray], move_s: float, squeeze_until_s: float
) -> Callable[[float], dict[str, ControllerState]]:
    """Engage at 0.3 s, move each side's wrist by ``deltas`` (robot frame) over ``move_s``."""

    def script(t: float) -> dict[str, ControllerState]:
        out = {}
        for side, d in deltas.items():
            s = min(max((t - 0.3) / move_s, 0.0), 1.0)
            pos = P0[side] + webxr_delta(d * s)
            squeeze = 1.0 if 0.3 <= t <= squeeze_until_s else 0.0
            out[side] = ControllerState(pos, squeeze=squeeze)
        return out

    return script


async def test_engaged_controller_moves_wrist_then_release_holds(daemon: Daemon) -> None:
    start = _ee(daemon, "right")
    delta = np.array([0.04, 0.03, 0.03])
    op = await _operator(daemon)
    try:
        # engage, move 5.8 cm over 1.5 s, keep holding 1 s to settle
        await op.run(_path({"right": delta}, 1.5, squeeze_until_s=2.8), duration_s=2.8)
        settled = _ee(daemon, "right")
        # the robot moves the operator's motion times the robot's motion scale (G1: 0.6)
        scale = daemon.pipeline.motion_scale
        assert scale == daemon.robot.definition.motion_scale < 1.0
        assert np.linalg.norm(settled - (start + scale * delta)) < 0.01
        # release and keep moving the controller back: the robot holds
        await op.run(_path({"right": -delta}, 0.5, squeeze_until_s=-1.0), duration_s=1.0)
        held = _ee(daemon, "right")
        assert np.linalg.norm(held - settled) < 0.003
    finally:
        await op.close()
    status = daemon.status()
    assert status["streams"]["webxr_handle"]["frames"] >= 300
    assert status["gate"]["right"]["executed"] > 0
    assert status["recording"]["state"] == "idle" and status["engaged"] == {
        "left": False,
        "right": False,
    }
    rs = status["robot_state"]
    assert set(rs["wrists"]) == {"left", "right"} and len(rs["joints"]) == 28
    assert 0.0 <= rs["hands"]["right"]["closure"] <= 1.0
    # the collector is watched from start on; the models' objects were frozen out of its reach
    gcs = status["gc"]
    assert len(gcs["collections"]) == len(gcs["longest_ms"]) == 3 and gcs["frozen"] > 10_000
    assert all(t >= m >= 0.0 for t, m in zip(gcs["total_ms"], gcs["longest_ms"], strict=True))


async def test_stale_stream_holds(daemon: Daemon) -> None:
    op = await _operator(daemon)
    try:
        delta = np.array([0.0, 0.0, 0.04])
        await op.run(_path({"right": delta}, 0.6, squeeze_until_s=10.0), duration_s=1.2)
    finally:
        await op.close()  # the stream stops mid-engagement, squeeze still "held"
    await asyncio.sleep(0.3)  # past the 150 ms stale timeout
    a = _ee(daemon, "right")
    await asyncio.sleep(1.0)
    b = _ee(daemon, "right")
    assert np.linalg.norm(b - a) < 0.002  # holds, no drift
    # losing the stream ends the engagement: when it returns (squeeze still held) the arm
    # re-anchors where it stands instead of jumping after the controller
    assert not daemon.pipeline.engaged()["right"]


async def test_both_arms_together(daemon: Daemon) -> None:
    start = {s: _ee(daemon, s) for s in ("left", "right")}
    deltas = {"right": np.array([0.03, -0.02, 0.02]), "left": np.array([0.03, 0.02, 0.02])}
    op = await _operator(daemon)
    try:
        await op.run(_path(deltas, 1.0, squeeze_until_s=2.2), duration_s=2.2)
    finally:
        await op.close()
    scale = daemon.pipeline.motion_scale
    for side, d in deltas.items():
        assert np.linalg.norm(_ee(daemon, side) - (start[side] + scale * d)) < 0.01, side


def _tip_gap(d: Daemon, side: str) -> float:
    sim = d.pipeline.sim
    return float(
        np.linalg.norm(
            sim.site_position(f"{side}_thumb_tip") - sim.site_position(f"{side}_index_tip")
        )
    )


async def test_udp_hand_pinch_closes_dex3_thumb_and_index(daemon: Daemon) -> None:
    assert daemon.udp is not None
    wrist = np.array([0.3, -0.2, 0.95])
    ident = np.array([0.0, 0.0, 0.0, 1.0])
    phase = {"shape": PRESETS["open"]}

    def script(t: float) -> dict[str, Any]:
        return {"right": (phase["shape"], wrist, ident)}

    sender = SyntheticHandSender("127.0.0.1", daemon.udp.port, token=TOKEN, script=script)
    await sender.start()
    try:
        await asyncio.sleep(0.4)
        daemon.pipeline.request_engage("right", True)
        await asyncio.sleep(1.0)
        open_gap = _tip_gap(daemon, "right")
        phase["shape"] = PRESETS["pinch"]
        await asyncio.sleep(1.5)
        pinch_gap = _tip_gap(daemon, "right")
    finally:
        await sender.close()
    assert daemon.pipeline.engaged()["right"]
    assert pinch_gap < open_gap - 0.02, (open_gap, pinch_gap)
    assert daemon.status()["streams"]["udp_hand"]["frames"] > 100


async def test_api_engage_rejects_unknown_arm(daemon: Daemon) -> None:
    with pytest.raises(ValueError, match="arms are"):
        daemon._api_engage("middle", True)


@pytest.mark.slow
def test_serve_prints_url_and_exits_0_on_sigterm(tmp_path: Path) -> None:
    env = {**os.environ, "MIRRORLIMB_DATA_DIR": str(tmp_path / "data")}
    proc = subprocess.Popen(
        [sys.executable, "-m", "mirrorlimb.cli", "serve", "--robot", "panda",
         "--host", "127.0.0.1", "--port", "0", "--udp-port", "0",
         "--record-dir", str(tmp_path / "rec"), "--token", TOKEN],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        lines = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            lines.append(line)
            if line.startswith("episodes go to"):
                break
        text = "".join(lines)
        assert re.search(
            r"^open on the headset: https://127\.0\.0\.1:\d+/\?token=" + TOKEN, text, re.MULTILINE
        ), text
        assert "certificate SHA-256" in text and "UDP hand stream on port" in text
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


async def test_viewer_without_display_says_so_and_runs_headless(
    g1: Robot, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    cfg = config.load(overrides=loopback_overrides(tmp_path))
    out = io.StringIO()
    d = Daemon(cfg, robot=g1, viewer=True, out=out)
    await d.start()
    try:
        await asyncio.sleep(0.2)
        assert d.control.running and d.control.ticks > 5
    finally:
        await d.shutdown()
    assert "--viewer: no display here" in out.getvalue()


def test_control_loop_survives_a_failing_tick_and_logs_once(
    g1: Robot, caplog: pytest.LogCaptureFixture
) -> None:
    from mirrorlimb.control.pipeline import Pipeline
    from mirrorlimb.daemon import ControlLoop
    from mirrorlimb.inputs.hub import InputHub

    p = Pipeline(config.load(), g1, InputHub())
    calls = {"n": 0}

    def broken_tick(t_ns: int, started_ns: int | None = None) -> Any:
        calls["n"] += 1
        raise RuntimeError("a bug")

    p.tick = broken_tick  # type: ignore[method-assign]
    loop = ControlLoop(p)
    with caplog.at_level("WARNING"):
        loop.start()
        time.sleep(0.2)
        loop.stop()
    assert calls["n"] > 5 and loop.errors == calls["n"] and not loop.running
    failures = [r for r in caplog.records if "control tick failed" in r.getMessage()]
    assert 1 <= len(failures) <= 2


@pytest.mark.parametrize("isolate", [True, False])
async def test_control_thread_cpu_isolation_and_restore(
    g1: Robot, tmp_path: Path, isolate: bool
) -> None:
    before = os.sched_getaffinity(0)
    if isolate and len(before) < 2:
        pytest.skip("isolation needs two or more CPUs")
    overrides = loopback_overrides(tmp_path / "rec", **{"control.isolate_cpu": isolate})
    d = Daemon(config.load(overrides=overrides), robot=g1, out=io.StringIO())
    await d.start()
    try:
        control = d.status()["control"]
        assert control["thread_priority"] != "not started"
        thread = d.control._thread
        assert thread is not None and thread.native_id is not None
        if isolate:
            assert control["cpu"] == max(before)
            assert os.sched_getaffinity(thread.native_id) == {max(before)}
            assert os.sched_getaffinity(0) == before - {max(before)}  # this (event loop) thread
        else:
            assert control["cpu"] is None and os.sched_getaffinity(0) == before
    finally:
        await d.shutdown()
    assert os.sched_getaffinity(0) == before  # the caller's CPUs come back


async def test_failed_start_gives_the_cpus_back(g1: Robot, tmp_path: Path) -> None:
    import socket

    from mirrorlimb.errors import MirrorlimbError

    before = os.sched_getaffinity(0)
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    try:
        overrides = loopback_overrides(tmp_path / "rec", **{"udp.port": busy.getsockname()[1]})
        d = Daemon(config.load(overrides=overrides), robot=g1, out=io.StringIO())
        with pytest.raises(MirrorlimbError, match="cannot listen on UDP"):
            await d.start()
        assert os.sched_getaffinity(0) == before
        await d.shutdown()
    finally:
        busy.close()


async def test_reset_api_status_objects_and_task(daemon: Daemon) -> None:
    """POST /api/reset lays the scene out anew (token needed, refused while engaged); status
    shows every object, each arm's reachability and the task's progress."""
    from mirrorlimb.synthetic.operator import DaemonApi

    assert daemon.web is not None and daemon.cert is not None
    api = DaemonApi("127.0.0.1", daemon.web.port, daemon.token, cafile=daemon.cert.path)
    await asyncio.sleep(0.3)  # the status snapshot refreshes at 10 Hz
    rs = (await api.status())["robot_state"]
    assert set(rs["objects"]) == {"can", "box", "plate"}
    assert len(rs["objects"]["can"]["position"]) == 3
    assert len(rs["objects"]["can"]["orientation"]) == 4
    assert rs["arms"]["right"] == {"engaged": False, "reachable": True}
    assert rs["task"]["task"] == "put the can on the plate" and rs["task"]["state"] == "waiting"
    assert rs["motion_scale"] == daemon.robot.definition.motion_scale
    before = rs["objects"]["can"]["position"]
    answer = await api.reset(seed=11)
    assert answer["ok"] and answer["seed"] == 11
    await asyncio.sleep(0.3)
    rs = (await api.status())["robot_state"]
    assert rs["task"]["seed"] == 11 and rs["objects"]["can"]["position"] != before
    # the real-time factor counts the simulated time of every tick, not the reset's clock
    sim, loop = daemon.pipeline.sim, daemon.control
    stepped_s = sim.elapsed_s - daemon.sim_s_at_start
    assert sim.time_s < stepped_s - 0.2  # the sim's own clock restarted at the reset
    assert abs(stepped_s - loop.ticks * loop.period_ns / 1e9) <= 2 * loop.period_ns / 1e9
    bad = DaemonApi("127.0.0.1", daemon.web.port, "wrong-token", cafile=daemon.cert.path)
    with pytest.raises(RuntimeError, match="401"):
        await bad.reset()
    await api.engage("right", True)
    op = await _operator(daemon)  # engagement needs input to anchor on
    try:
        await op.run(_path({"right": np.zeros(3)}, 0.3, squeeze_until_s=10.0), duration_s=0.6)
        with pytest.raises(RuntimeError, match=r"409.*engaged"):
            await api.reset()
    finally:
        await op.close()


async def test_banner_pairing_code_qr_and_mirrorlimb_pair(
    daemon: Daemon, capsys: pytest.CaptureFixture[str]
) -> None:
    from mirrorlimb import cli
    from mirrorlimb.transport.pairing import PairStatus

    assert isinstance(daemon.out, io.StringIO) and daemon.web is not None
    banner = daemon.out.getvalue()
    port = daemon.web.port
    m = re.search(
        rf"or open https://127\.0\.0\.1:{port}/ and enter the pairing code (\d{{3}}) (\d{{3}})",
        banner,
    )
    assert m, banner
    first = m[1] + m[2]
    assert "▀" in banner or "▄" in banner  # the QR code of the token URL
    access = daemon.access_file
    assert access is not None and access.stat().st_mode & 0o777 == 0o600
    assert TOKEN in access.read_text()

    assert await asyncio.to_thread(cli.main, ["pair"]) == 0
    out = capsys.readouterr().out
    m2 = re.search(r"pairing code: (\d{3}) (\d{3})", out)
    assert m2, out
    second = m2[1] + m2[2]
    now = time.monotonic_ns()
    if first != second:  # the new code replaced the printed one
        assert daemon.web.pairing.exchange("test", first, now).status is PairStatus.WRONG
    assert daemon.web.pairing.exchange("test", second, now).status is PairStatus.OK

    await daemon.shutdown()
    assert not access.exists()
