"""The quick soak (benchmarks/soak.py --quick, 60 s) with loose bounds; what it found (an
episode's input recorded from its very start); the control loop's count of ticks that ended
more than two periods late.

The soak runs the real daemon with both input paths from an operator process, rotates episodes,
reconnects the controller, sends garbage on UDP and Socket.IO and fails one episode's disk (see
the benchmark's docstring). The test fails on a leak (RSS growth past a loose bound), a lost or
incomplete episode, an episode that does not replay exactly, a disk failure that is not
reported or that the next episode does not survive, garbage that is not counted, or a daemon
that does not answer at the end. It asserts no timings (overruns are the benchmark's figures).
"""

from __future__ import annotations

import asyncio
import io
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import orjson
import pytest

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.episodes.reader import EpisodeReader, read_metadata
from mirrorlimb.robots import Robot
from mirrorlimb.synthetic.hand import SyntheticHandSender
from support import loopback_overrides

SOAK = Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py"
#: loose: the 30-minute target is 20 MB; a leak of a payload or a tick's buffers per message
#: grows by far more than this in 60 s
RSS_GROWTH_MB_MAX = 60.0


def _stage_info() -> Any:
    from mirrorlimb.control.pipeline import STAGES

    return SimpleNamespace(stage_ns=dict.fromkeys(STAGES, 0))


class _ScriptedPipeline:
    """What ControlLoop needs of a pipeline, on a fake clock: time moves only when the loop
    waits (by the time it asks to wait) and by ``jump_ns`` during tick ``jump_at`` (a tick
    that stalls). The loop stops itself after ``n_ticks``."""

    def __init__(self, period_ns: int, jump_at: int, jump_ns: int, n_ticks: int) -> None:
        self.period_ns = period_ns
        self.now_ns = 10**12
        self.ticks = 0
        self._jump_at, self._jump_ns, self._n = jump_at, jump_ns, n_ticks
        self._info = _stage_info()
        self.stop = threading.Event()

    def clock_ns(self) -> int:
        return self.now_ns

    def wait(self, timeout_s: float) -> bool:  # the loop's wake-up event, on fake time
        self.now_ns += round(timeout_s * 1e9)
        return False  # no input woke it: the timeout (the next grid point) passed

    def tick(self, t_ns: int, started_ns: int | None = None) -> Any:
        if self.ticks == self._jump_at:
            self.now_ns += self._jump_ns
        self.ticks += 1
        if self.ticks == self._n:
            self.stop.set()
        return self._info


@pytest.mark.parametrize(
    ("jump_s", "late_2x", "skipped"),
    # a 1 s period: the next tick due 0.5 s, 1.5 s, 2.5 s ago (what the real clock adds
    # to a tick's duration on a busy machine is far below these margins)
    [(0.0, 0, 0), (1.5, 0, 0), (2.5, 0, 1), (3.5, 1, 2)],
)
def test_overruns_2x_counts_ticks_more_than_two_periods_late(
    jump_s: float, late_2x: int, skipped: int
) -> None:
    from mirrorlimb.daemon import ControlLoop

    p = _ScriptedPipeline(1_000_000_000, jump_at=5, jump_ns=round(jump_s * 1e9), n_ticks=15)
    loop = ControlLoop(p, clock_ns=p.clock_ns, on_input=False)  # type: ignore[arg-type]
    # the loop waits for input or the next grid point on its wake-up event: here one that
    # waits on the fake clock
    loop._stop = SimpleNamespace(is_set=p.stop.is_set, set=p.stop.set)  # type: ignore[assignment]
    loop._wake = SimpleNamespace(wait=p.wait, set=lambda: None, clear=lambda: None)  # type: ignore[assignment]
    loop.start()
    assert p.stop.wait(10.0)
    loop.stop()
    assert p.ticks == 15
    assert loop.overruns_2x == late_2x
    assert loop.overruns == skipped
    assert loop.snapshot(p.now_ns)["overruns_2x"] == late_2x


def _send_hands(port: int, token: str, stop: threading.Event) -> None:
    """Valid hand packets at ~200 Hz from a thread of its own (they reach the daemon's socket
    whatever its event loop is doing)."""
    sender = SyntheticHandSender(token=token)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        t0 = time.monotonic()
        while not stop.is_set():
            for pkt in sender.packets(time.monotonic() - t0, time.monotonic_ns()):
                sock.sendto(pkt, ("127.0.0.1", port))
            time.sleep(0.005)


async def test_an_episode_records_every_payload_its_ingest_count_covers(
    g1: Robot, tmp_path: Path
) -> None:
    """Replay's base is the hub's ingest count in the start metadata: every sample counted after
    it must come from a payload in /input/raw. The episode file here takes 0.3 s to open while
    hand packets keep arriving (what a busy machine does to the few ms it takes); before the
    fix the packets taken in meanwhile were counted and not recorded, and the episode replayed
    shifted by them."""
    overrides = loopback_overrides(tmp_path / "rec", **{"record.camera_rate_hz": 0.0})
    d = Daemon(config.load(overrides=overrides), robot=g1, out=io.StringIO())
    await d.start()
    stop = threading.Event()
    files = []
    try:
        assert d.udp is not None
        opener = d.recorder._opener

        def slow_open(path: Path) -> Any:
            time.sleep(0.3)
            return opener(path)

        d.recorder._opener = slow_open
        thread = threading.Thread(target=_send_hands, args=(d.udp.port, d.token, stop))
        thread.start()
        while d.hub.ingest_count < 20:
            await asyncio.sleep(0.02)
        for _ in range(2):
            assert (await d._api_record("start"))["ok"]
            await asyncio.sleep(0.5)
            files.append(Path((await d._api_record("stop"))["file"]))
    finally:
        stop.set()
        await d.shutdown()
    for path in files:
        base = int(json.loads(read_metadata(path)["initial_state"])["ingest_count"])
        raw = counted = 0
        for topic, _, data in EpisodeReader(path).messages({"/input/raw", "/command/joints"}):
            if topic == "/input/raw":
                raw += 1
            else:
                counted = int(orjson.loads(data)["ingest_count"]) - base
        # each valid packet is one sample; packets after the last tick make raw the larger
        assert counted > 50, (path.name, counted)
        assert raw >= counted, (path.name, raw, counted)


@pytest.mark.slow
def test_quick_soak() -> None:
    proc = subprocess.run(
        [sys.executable, str(SOAK), "--quick"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    r = json.loads(proc.stdout)
    s = r["summary"]
    detail = json.dumps({k: r[k] for k in ("summary", "episodes", "failed_disk")}, indent=1)

    # the daemon took all of it and still answers
    assert s["alive_at_end"] and s["control_errors"] == 0, detail
    sent = r["injected"]
    assert sent["controller_connections"] >= 3 and sent["rotations"] >= 3, sent

    # no episode lost, every episode whose disk was fine complete and exact on replay
    assert s["episodes_started"] >= 3 and s["episodes_lost"] == 0 and not r["lost"], detail
    good = [e for e in r["episodes"] if e["file"] != r["failed_disk"]["episode"]["file"]]
    assert len(good) == s["episodes_started"] - 1, detail
    for ep in good:
        assert ep["complete"] and ep["recorder_drops"] == 0, ep
        rp = ep["replay"]
        assert rp["ok"] and rp["max_abs_diff_rad"] == 0.0 and rp["starved_ticks"] == 0, ep
        assert rp["ticks"] > 500 and rp["raw_payloads"] > 500, ep
    # the arms were driven (or the replays would check nothing moving); a sample can fall in a
    # controller reconnect, when the squeeze is pressed anew
    assert s["episodes_both_arms_engaged"] >= 2, detail
    # and they opened both ways: just after a release, and with both arms engaged and moving
    # (the failing-disk episode is one of them: its prefix must replay exactly too, below)
    opened = {bool(e["released_at_start"]) for e in r["operator_episodes"]}
    assert opened == {True, False}, r["operator_episodes"]

    # the failing disk: reported through the API, the daemon went on, the next episode recorded
    fd = r["failed_disk"]
    assert fd["error"] and ("No space left" in fd["error"] or "too large" in fd["error"]), fd
    assert fd["api_state_before_stop"] == "error" and fd["control_alive"], fd
    assert fd["episode"]["exists"] and not fd["episode"]["complete"], fd
    prefix = fd["episode"]["replay"]
    assert prefix["ok"] and prefix["max_abs_diff_rad"] == 0.0 and prefix["ticks"] > 100, fd
    names = [e["file"] for e in r["episodes"]]
    assert names.index(fd["episode"]["file"]) < len(names) - 1, "no episode after the failure"

    # no leak
    assert r["rss"]["growth_mb"] is not None and r["rss"]["growth_mb"] < RSS_GROWTH_MB_MAX, r["rss"]

    # the garbage was counted by reason, on every path it was sent to
    drops = r["drops"]["streams"]
    assert drops["udp_hand"].get("bad_length", 0) > 0 and drops["udp_hand"].get("bad_tag", 0) > 0
    for reason in ("bad_json", "bad_type", "bad_quaternion", "too_large"):
        assert drops["webxr_handle"].get(reason, 0) > 0, (reason, drops)
    assert sum(drops["webxr_hand"].values()) > 0, drops
