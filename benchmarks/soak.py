"""Soak: the live daemon for a set time under both input paths, garbage and a failing disk.

    python benchmarks/soak.py [--quick] [--minutes 30] [--robot g1_dex] [--fail-disk auto]
    (prints one JSON object; --quick: 60 s, for CI (tests/test_soak.py); full: 30 minutes)

The real :class:`mirrorlimb.daemon.Daemon` runs in this process on 127.0.0.1 (HTTPS +
Socket.IO, UDP, the 100 Hz control thread, the recorder), as in ``benchmarks/pipeline.py``.
The operator runs in a *separate process* (this script with ``--client``), speaking the real
protocols (:mod:`mirrorlimb.synthetic.operator`, :class:`~mirrorlimb.synthetic.hand.
SyntheticHandSender`) for the whole run:

- the left arm follows a controller over Socket.IO/TLS at 90 Hz (``teleop.mode_left =
  "handle"``: squeeze held, the wrist on pipeline.py's 2.5 cm loop, the trigger sweeping the
  closure); the controller **disconnects and reconnects every 20 s** (a new Socket.IO
  connection, squeeze released for its first 0.3 s, then held again);
- the right arm and hand follow a tracked hand over authenticated UDP at 60 Hz
  (``teleop.mode_right = "hand"``, engaged with ``POST /api/engage``);
- **every 10 s, garbage**: 32 datagrams of random bytes and 8 real hand packets with a flipped
  tag byte on the UDP port, and malformed payloads on both Socket.IO events from the
  controlling client (not JSON, wrong types, NaN, a zero quaternion, a payload above
  ``server.max_message_bytes``, random binary), then the same on its input socket (and two
  messages naming no event), 20 ms apart so they meet the decoder rather than the rate cap;
- **episodes rotate** every 60 s (--quick: 15 s) through ``POST /api/record/stop`` and
  ``/start``. Every other episode opens with both arms engaged and moving; before the
  others the operator releases both arms (squeeze let go, ``engage false``) and engages
  again 0.1 s into the episode. Both kinds must replay exactly (the stages' state is in the
  episode's ``initial_state``, docs/recording.md#replay);
- **one episode's disk fails** (the third; --quick: the second), a third of the way in. As
  root, episodes go to a tmpfs of their own, which is then remounted with a size 64 KiB above
  what it holds: a chunk flush soon fails with ENOSPC. Without root (or when
  mounting fails) the process's file-size limit (RLIMIT_FSIZE, SIGXFSZ ignored) is lowered
  to 64 KiB past the episode file's size: EFBIG. Either is a real kernel error on the real
  write path; the space (or limit) is given back as soon as the recorder reports the error.
  ``--fail-disk none`` skips it.

Measured (``summary``; targets for the 30-minute run in ``targets``):

- ``rss_growth_mb``: ``VmRSS`` (``/proc/self/status``, sampled every second) median of the
  last minute minus the median of the first minute after the warm-up (1 minute; --quick:
  10 s warm-up and 15 s windows). Target <= 20 MB over 30 minutes.
- ``overruns_2x``: ticks that ended more than two control periods after they were due
  (``ControlLoop.overruns_2x``, in ``/api/status``); target 0. ``skipped_ticks``: the loop's
  ``overruns`` (ticks skipped after falling more than one period behind).
- episodes: ``started`` (every ``record/start`` answered ok), ``lost`` (started and not
  complete on disk, the failing-disk episode excepted), ``replay_exact`` (every complete
  episode through :func:`mirrorlimb.episodes.replay.replay` with ``check=True``, as
  ``mirrorlimb replay FILE --check`` does: no tick differs by more than 1e-9 rad, no tick
  starved of input), the recorder's own drops per episode (``mirrorlimb.stats`` in each file).
  The failing-disk episode is reported apart (``failed_disk``): the error text ``/api/status``
  showed, whether its truncated file reads back, what replaying its prefix gives.
- ``drops``: ``/api/status`` at the end: per input stream the drops by reason, the UDP
  receiver's counters, the web server's refusals; ``injected``: what the operator sent.
- the daemon answers ``/api/status`` after the run (``alive_at_end``), the control loop's
  tick p50/p99/max over its last 1,000 ticks, its real-time factor and errors.

The replays run after the soak (the daemon shut down), so they do not load the measured run.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import os
import platform
import random
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pipeline as live  # the live-daemon benchmark: its operator motion and helpers

TOKEN = "bench-soak-token-0123456"
RATE_HZ = 100.0
KEEP_FREE_BYTES = 64 * 1024  # what the failing disk leaves free when it fills
TMPFS_BYTES = 4 << 30  # the episodes' tmpfs (memory is used only as files fill it)
TARGETS = {"rss_growth_mb_max": 20.0, "overruns_2x_max": 0, "episodes_lost_max": 0}


@dataclass(frozen=True)
class Plan:
    """The soak's schedule (s)."""

    duration_s: float
    rotate_s: float
    reconnect_s: float = 20.0
    garbage_s: float = 10.0
    warmup_s: float = 60.0
    rss_window_s: float = 60.0
    fail_episode: int = 3  # 1-based; 0: no failing disk

    @staticmethod
    def of(quick: bool, minutes: float, fail_disk: str) -> Plan:
        if quick:
            plan = Plan(60.0, 15.0, warmup_s=10.0, rss_window_s=15.0, fail_episode=2)
        else:
            plan = Plan(60.0 * minutes, 60.0)
        if fail_disk == "none":
            plan = Plan(**{**plan.__dict__, "fail_episode": 0})
        return plan


# -- the operator process ---------------------------------------------------------------------


@dataclass
class _Operator:
    """What the operator's tasks share: whether the arms should be engaged, the live
    Socket.IO connection, and the counts of what was sent."""

    engaged: bool = False
    sio: Any = None
    ws: Any = None
    counts: dict[str, int] = field(
        default_factory=lambda: {
            "controller_connections": 0,
            "controller_frames": 0,
            "hand_packets": 0,
            "garbage_bursts": 0,
            "udp_garbage_datagrams": 0,
            "udp_bad_tag_packets": 0,
            "sio_malformed_payloads": 0,
            "ws_malformed_messages": 0,
            "rotations": 0,
        }
    )


def _controller_script(op: _Operator) -> Callable[[float], Mapping[str, Any]]:
    """The left controller on pipeline.py's loop; squeeze held while ``op.engaged``, from
    0.3 s into each connection (the deadman needs a fresh press after a reconnect)."""
    from mirrorlimb.synthetic.operator import ControllerState, webxr_delta

    def script(t_s: float) -> Mapping[str, Any]:
        pos = live.P0_WEBXR_M["left"] + webxr_delta(live._loop_m(live.LOOP_RAD_S * t_s))
        squeeze = 1.0 if op.engaged and t_s >= 0.3 else 0.0
        trigger = 0.5 - 0.5 * np.cos(live.GRASP_RAD_S * t_s)
        return {"left": ControllerState(pos, squeeze=squeeze, trigger=float(trigger))}

    return script


def _malformed_sio() -> list[tuple[str, Any]]:
    """(event, payload) pairs the daemon must count and drop."""
    from mirrorlimb.synthetic.operator import ControllerState, controller_frame

    good = controller_frame(0, {"left": ControllerState(live.P0_WEBXR_M["left"], squeeze=1.0)})
    nan = json.loads(json.dumps(good))
    nan["data"][0]["pose"]["position"][1] = float("nan")
    zero_q = json.loads(json.dumps(good))
    zero_q["data"][0]["pose"]["orientation"] = [0.0, 0.0, 0.0, 0.0]
    short_q = json.loads(json.dumps(good))
    short_q["data"][0]["pose"]["orientation"] = [0.0, 0.0, 1.0]
    return [
        ("controller-data", "{not json"),
        ("controller-data", "[1, 2, 3]"),
        ("controller-data", json.dumps({"timestamp": 1, "seq": 1, "data": "x"})),
        ("controller-data", json.dumps(nan)),  # NaN as a JSON token
        ("controller-data", json.dumps(zero_q)),
        ("controller-data", json.dumps(short_q)),
        ("controller-data", "x" * 70_000),  # above max_message_bytes (64 KiB), below the close
        ("controller-data", random.randbytes(200)),
        ("hand-data", "null"),
        ("hand-data", json.dumps({"timestamp": 1, "seq": 1, "data": [{"joints": 3}]})),
        ("hand-data", random.randbytes(64)),
    ]


async def _controller_task(op: _Operator, port: int, cafile: str, plan: Plan, t_end: float) -> None:
    from mirrorlimb.synthetic.operator import ControllerOperator

    script = _controller_script(op)
    while time.monotonic() < t_end:
        ctl = ControllerOperator(f"https://127.0.0.1:{port}", TOKEN, cafile=cafile, rate_hz=90.0)
        await ctl.connect()
        op.counts["controller_connections"] += 1
        op.sio = ctl.sio
        op.ws = ctl.ws
        try:
            await ctl.run(script, min(plan.reconnect_s, t_end - time.monotonic()))
        finally:
            op.sio = None
            op.ws = None
            op.counts["controller_frames"] += ctl.sent
            await ctl.close()


async def _garbage_task(op: _Operator, udp_port: int, plan: Plan, t_end: float) -> None:
    import socket

    from mirrorlimb.synthetic.hand import SyntheticHandSender

    forger = SyntheticHandSender(token=TOKEN, script=_right_hand_script())  # packets() only
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        while True:
            await asyncio.sleep(plan.garbage_s)
            if time.monotonic() >= t_end:
                return
            op.counts["garbage_bursts"] += 1
            for _ in range(32):
                sock.sendto(random.randbytes(random.randint(1, 1400)), ("127.0.0.1", udp_port))
                op.counts["udp_garbage_datagrams"] += 1
            for _ in range(8):
                pkt = bytearray(forger.packets(1.0, time.monotonic_ns())[0])
                pkt[-1] ^= 0x5A  # the tag's last byte
                sock.sendto(bytes(pkt), ("127.0.0.1", udp_port))
                op.counts["udp_bad_tag_packets"] += 1
            for event, payload in _malformed_sio():
                sio = op.sio
                if sio is None:
                    break  # between connections: the next burst sends them
                with contextlib.suppress(Exception):  # a connection closing under us
                    await sio.emit(event, payload)
                    op.counts["sio_malformed_payloads"] += 1
                await asyncio.sleep(0.02)
            # the same on the input socket, and messages that are not "<event>\n<payload>"
            ws_messages = [*_malformed_sio(), ("", "no event name"), ("camera-data", "{}")]
            for event, payload in ws_messages:
                ws = op.ws
                if ws is None or ws.closed:
                    break
                with contextlib.suppress(Exception):
                    if isinstance(payload, bytes):
                        await ws.send_bytes(event.encode() + b"\n" + payload)
                    else:
                        await ws.send_str(f"{event}\n{payload}" if event else payload)
                    op.counts["ws_malformed_messages"] += 1
                await asyncio.sleep(0.02)
    finally:
        sock.close()


def _right_hand_script() -> Any:
    base = live._hand_script()
    return lambda t_s: {"right": base(t_s)["right"]}


async def _set_engaged(op: _Operator, api: Any, on: bool) -> None:
    op.engaged = on  # the controller's squeeze follows on its next frame
    await api.engage("right", on)


async def _released(api: Any, timeout_s: float = 5.0) -> bool:
    """Wait until ``/api/status`` shows both arms released (the controller's squeeze-off
    frames and the engage request travel on different connections: either may come first)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        await asyncio.sleep(0.2)
        if not any((await api.status())["engaged"].values()):
            await asyncio.sleep(0.1)
            return True
    return False


async def _client(port: int, udp_port: int, cafile: str, plan: Plan) -> dict[str, Any]:
    """The operator: both input paths, garbage, reconnects, episode rotation; returns what it
    did and what the API answered."""
    from mirrorlimb.synthetic.hand import SyntheticHandSender
    from mirrorlimb.synthetic.operator import DaemonApi

    api = DaemonApi("127.0.0.1", port, TOKEN, cafile=cafile)
    op = _Operator()
    t_end = time.monotonic() + plan.duration_s
    hand = SyntheticHandSender(
        "127.0.0.1", udp_port, token=TOKEN, rate_hz=60.0, script=_right_hand_script(),
        period_s=live.PERIOD_S,
    )  # fmt: skip
    await hand.start()
    tasks = [
        asyncio.create_task(_controller_task(op, port, cafile, plan, t_end)),
        asyncio.create_task(_garbage_task(op, udp_port, plan, t_end)),
    ]
    episodes: list[dict[str, Any]] = []
    try:
        await asyncio.sleep(1.0)  # both streams flowing
        await _set_engaged(op, api, True)
        await asyncio.sleep(0.5)
        k = 0
        while True:
            # every other episode opens with both arms engaged and moving, the others just
            # after both were released (and engage again 0.1 s in): either replays exactly
            hold = k % 2 == 1
            released = False
            if not hold:
                await _set_engaged(op, api, False)
                released = await _released(api)
            if episodes:
                st = (await api.status())["recording"]
                stopped = await api.record("stop")
                episodes[-1].update(
                    state_before_stop=st["state"], error=st.get("error"), stop=stopped
                )
            if time.monotonic() + 1.0 >= t_end:
                break
            started = await api.record("start")
            episodes.append(
                {"file": started.get("file"), "start": started, "released_at_start": released}
            )
            k += 1
            if not hold:
                await asyncio.sleep(0.1)
                await _set_engaged(op, api, True)
            # the episode's length, or what is left of the run
            t_next = min(t_end, time.monotonic() + plan.rotate_s - 0.4)
            await asyncio.sleep(max(0.0, t_next - 1.5 - time.monotonic()))
            engaged = (await api.status())["engaged"]
            episodes[-1]["engaged_before_stop"] = engaged
            await asyncio.sleep(max(0.0, t_next - time.monotonic()))
            op.counts["rotations"] = k
        final = await api.status()
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        op.counts["hand_packets"] = hand.sent
        await hand.close()
    return {"episodes": episodes, "sent": op.counts, "final_status": final}


# -- the failing disk (daemon process) --------------------------------------------------------


class FailingDisk:
    """Makes the recorder's writes fail with a real kernel error, on demand.

    ``tmpfs``: ``dir`` is a tmpfs mounted for the run (root); :meth:`fail` remounts it with a
    size ``KEEP_FREE_BYTES`` above what it holds (ENOSPC on a later chunk; no memory is
    allocated, unlike a file filling it, which took seconds and stalled the run).
    ``rlimit``: ``dir`` is an ordinary folder; :meth:`fail` lowers this process's RLIMIT_FSIZE
    to ``KEEP_FREE_BYTES`` past ``episode``'s size (EFBIG; SIGXFSZ is ignored, or it would
    kill the process). :meth:`heal` undoes either. :meth:`close` unmounts (idempotent).
    """

    def __init__(self, root: Path, mode: str) -> None:
        self.dir = root / "episodes"
        self.dir.mkdir(parents=True)
        self.mode = "rlimit" if mode == "rlimit" else "none" if mode == "none" else ""
        self.mounted = False
        self._limit = resource.getrlimit(resource.RLIMIT_FSIZE)
        if not self.mode:
            if os.geteuid() == 0 and shutil.which("mount"):
                opts = f"size={TMPFS_BYTES},mode=0700"
                cmd = ["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(self.dir)]
                self.mounted = subprocess.run(cmd, capture_output=True).returncode == 0
            if mode == "tmpfs" and not self.mounted:
                raise RuntimeError("--fail-disk tmpfs: cannot mount a tmpfs (needs root)")
            self.mode = "tmpfs" if self.mounted else "rlimit"
        self.failing = False
        self.how = ""

    def fail(self, episode: Path) -> None:
        if self.mode == "tmpfs":
            for _ in range(20):  # the episode grows meanwhile: a size below it is refused
                st = os.statvfs(self.dir)
                size = (st.f_blocks - st.f_bfree) * st.f_frsize + KEEP_FREE_BYTES
                if self._remount(size):
                    break
            else:
                raise RuntimeError(f"cannot shrink the tmpfs at {self.dir}")
            self.how = f"tmpfs shrunk to {KEEP_FREE_BYTES} bytes free (ENOSPC)"
        elif self.mode == "rlimit":
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            limit = episode.stat().st_size + KEEP_FREE_BYTES
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, self._limit[1]))
            self.how = f"RLIMIT_FSIZE {limit} bytes (EFBIG)"
        self.failing = self.mode != "none"

    def _remount(self, size: int) -> bool:
        cmd = ["mount", "-o", f"remount,size={size}", str(self.dir)]
        return subprocess.run(cmd, capture_output=True).returncode == 0

    def heal(self) -> None:
        if self.mode == "tmpfs" and self.failing:
            self._remount(TMPFS_BYTES)
        elif self.mode == "rlimit":
            resource.setrlimit(resource.RLIMIT_FSIZE, self._limit)
        self.failing = False

    def close(self) -> None:
        self.heal()
        if self.mounted:
            if subprocess.run(["umount", str(self.dir)], capture_output=True).returncode:
                subprocess.run(["umount", "-l", str(self.dir)], capture_output=True)
            self.mounted = False


async def _disk_watch(d: Any, disk: FailingDisk, plan: Plan, out: dict[str, Any]) -> None:
    """Fails the disk a third of the way into episode ``plan.fail_episode`` and heals it as
    soon as the recorder reports the error (before the next episode opens)."""
    rec = d.recorder
    seen: list[Path] = []
    opened_at = t_fail = 0.0
    while True:
        await asyncio.sleep(0.05)
        path = rec.path
        if rec.recording and path is not None and (not seen or seen[-1] != path):
            seen.append(path)
            opened_at = time.monotonic()
        if (
            len(seen) == plan.fail_episode
            and "file" not in out
            and rec.recording
            and time.monotonic() - opened_at >= plan.rotate_s / 3
        ):
            disk.fail(seen[-1])
            out.update(file=str(seen[-1]), how=disk.how, failed_after_s=plan.rotate_s / 3)
            t_fail = time.monotonic()
        if disk.failing:
            err = rec.stats().get("error")
            if err:
                out["error"] = err
                out["error_after_s"] = round(time.monotonic() - t_fail, 2)
                out["control_alive"] = d.control.running
            if err or not rec.recording:  # reported, or the episode ended before a write
                disk.heal()


# -- the daemon process -----------------------------------------------------------------------


def _rss_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


async def _sample(
    d: Any, samples: list[tuple[float, int]], events: list[list[Any]], t0: float
) -> None:
    """Every second: the RSS, and when a loss counter moved (the second, the counter, by
    how much) to line losses up with rotations, reconnects and garbage."""
    counters: dict[str, Callable[[], int]] = {
        "skipped_ticks": lambda: d.control.overruns,
        "overruns_2x": lambda: d.control.overruns_2x,
        "control_errors": lambda: d.control.errors,
        "udp_lost": lambda: int(d.udp.snapshot().get("lost", 0)) if d.udp else 0,
    }
    last = {k: f() for k, f in counters.items()}
    while True:
        t = round(time.monotonic() - t0, 1)
        samples.append((t, _rss_kb()))
        for k, f in counters.items():
            v = f()
            if v != last[k]:
                events.append([t, k, v - last[k]])
                last[k] = v
        await asyncio.sleep(1.0)


def _rss_summary(samples: list[tuple[float, int]], plan: Plan) -> dict[str, Any]:
    t = np.array([s[0] for s in samples])
    mb = np.array([s[1] for s in samples], dtype=np.float64) / 1024.0
    if mb.size == 0:
        return {"n": 0}
    first = mb[(t >= plan.warmup_s) & (t < plan.warmup_s + plan.rss_window_s)]
    last = mb[t >= t[-1] - plan.rss_window_s]
    growth = float(np.median(last) - np.median(first)) if first.size and last.size else None
    return {
        "n": int(mb.size),
        "start_mb": round(float(mb[0]), 1),
        "first_window_median_mb": round(float(np.median(first)), 1) if first.size else None,
        "last_window_median_mb": round(float(np.median(last)), 1) if last.size else None,
        "max_mb": round(float(mb.max()), 1),
        "growth_mb": None if growth is None else round(growth, 2),
        # one sample a minute (first, then every 60 s), to see the shape of any growth
        "per_minute_mb": [round(float(v), 1) for v in mb[::60]],
    }


def _check_episode(path: Path) -> dict[str, Any]:
    """Read ``path`` to its end and replay it with the check (after the soak)."""
    from mirrorlimb.episodes.reader import EpisodeReader
    from mirrorlimb.episodes.replay import replay
    from mirrorlimb.episodes.writer import STATS_METADATA_NAME

    out: dict[str, Any] = {"file": path.name, "exists": path.exists()}
    if not path.exists():
        return out
    reader = EpisodeReader(path)
    messages = sum(1 for _ in reader.messages())
    stats = reader.records.get(STATS_METADATA_NAME, {})
    dropped = json.loads(stats.get("dropped_by_topic", "{}"))
    out.update(
        size_bytes=path.stat().st_size,
        complete=reader.complete,
        truncation=reader.truncation,
        messages=messages,
        recorder_drops=sum(dropped.values()),
    )
    try:
        r = replay(path, check=True)
    except Exception as exc:  # a truncated file may not replay at all: say why
        out["replay"] = {"error": f"{type(exc).__name__}: {exc}"}
        return out
    out["replay"] = {
        "ok": r.ok,
        "ticks": r.ticks,
        "raw_payloads": r.raw_payloads,
        "duration_s": round(r.sim_duration_s, 2),
        "max_abs_diff_rad": r.max_abs_diff_rad,
        "mismatched_ticks": r.mismatched_ticks,
        "starved_ticks": r.starved_ticks,
    }
    return out


def _drops(status: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "streams": {k: v.get("drops", {}) for k, v in status.get("streams", {}).items()},
        "udp": {k: v for k, v in status.get("udp", {}).items() if k != "port"},
        "web": status.get("web", {}).get("refused", status.get("web")),
        "recorder_dropped_failed": status.get("recording", {}).get("dropped_failed"),
    }


async def run_soak(
    plan: Plan, robot_name: str, fail_mode: str, root: Path, keep: str | None = None
) -> dict[str, Any]:
    """The soak of ``plan``; episodes in ``root`` (copied to ``keep``)."""
    disk = FailingDisk(root, "none" if plan.fail_episode == 0 else fail_mode)
    try:  # unmounted whatever happens
        return await _soak(plan, robot_name, disk, root, keep)
    finally:
        disk.close()


async def _soak(
    plan: Plan, robot_name: str, disk: FailingDisk, root: Path, keep: str | None
) -> dict[str, Any]:
    from mirrorlimb import config
    from mirrorlimb.daemon import Daemon
    from mirrorlimb.robots import load_robot
    from mirrorlimb.synthetic.operator import DaemonApi

    robot = load_robot(robot_name)
    cfg = config.load(
        overrides=config.loopback_overrides(
            str(disk.dir),
            **{
                "robot": robot.name,
                "server.token": TOKEN,
                "server.latest_dir": str(root / "latest"),
                "control.rate_hz": RATE_HZ,
                "teleop.mode_left": "handle",
                "teleop.mode_right": "hand",
                # cameras render on a CPU-only machine's cores: benchmarks/cameras.py
                "record.camera_rate_hz": 0.0,
            },
        )
    )
    d = Daemon(cfg, robot=robot, out=io.StringIO())
    samples: list[tuple[float, int]] = []
    events: list[list[Any]] = []
    failed: dict[str, Any] = {}
    client_out: dict[str, Any] = {}
    alive_at_end = False
    end_status: dict[str, Any] = {}
    await d.start()
    t0 = time.monotonic()
    tasks = [asyncio.create_task(_sample(d, samples, events, t0))]
    if plan.fail_episode:
        tasks.append(asyncio.create_task(_disk_watch(d, disk, plan, failed)))
    at_warmup: dict[str, int] = {}
    try:
        assert d.web is not None and d.udp is not None and d.cert is not None
        client = await asyncio.create_subprocess_exec(
            sys.executable, __file__, "--client", str(d.web.port), str(d.udp.port),
            str(d.cert.path), json.dumps(plan.__dict__),
            stdout=asyncio.subprocess.PIPE,
        )  # fmt: skip

        async def warmup_mark() -> None:
            await asyncio.sleep(plan.warmup_s)
            at_warmup.update(overruns=d.control.overruns, overruns_2x=d.control.overruns_2x)

        tasks.append(asyncio.create_task(warmup_mark()))
        try:
            stdout, _ = await asyncio.wait_for(client.communicate(), plan.duration_s + 120.0)
        except TimeoutError:
            client.kill()
            await client.wait()
            raise
        if client.returncode != 0:
            raise RuntimeError(f"the operator process failed (exit {client.returncode})")
        client_out = json.loads(stdout.decode().strip().splitlines()[-1])
        api = DaemonApi("127.0.0.1", d.web.port, TOKEN, cafile=d.cert.path)
        end_status = await api.status()  # answered after everything the soak threw at it
        alive_at_end = d.control.running and end_status["control"]["ticks"] > 0
        wall_s = time.monotonic() - t0
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        await d.shutdown()
    started = [Path(e["file"]) for e in client_out["episodes"] if e["start"].get("ok")]
    checks = [await asyncio.to_thread(_check_episode, p) for p in started]
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        for p in started:
            if p.exists():
                shutil.copy2(p, Path(keep) / p.name)
    failed_name = Path(failed["file"]).name if "file" in failed else None
    good = [c for c in checks if c["file"] != failed_name]
    lost = [c["file"] for c in good if not (c.get("exists") and c.get("complete"))]
    exact = [c for c in good if c.get("replay", {}).get("ok")]
    if failed_name is not None:
        failed["episode"] = next((c for c in checks if c["file"] == failed_name), None)
        ep = next((e for e in client_out["episodes"] if Path(e["file"]).name == failed_name), {})
        failed["api_state_before_stop"] = ep.get("state_before_stop")
        failed["api_error_before_stop"] = ep.get("error")
    control = end_status["control"]
    control_keys = (
        "ticks", "overruns", "overruns_2x", "errors", "rate_hz", "tick_ms_p50", "tick_ms_p99",
        "tick_ms_max", "real_time_factor", "thread_priority", "cpu",
    )  # fmt: skip
    op_keys = ("file", "released_at_start", "state_before_stop", "error")
    rss = _rss_summary(samples, plan)
    after = {
        k: control[k] - at_warmup.get(k, 0) for k in ("overruns", "overruns_2x") if k in control
    }
    engaged_ok = sum(
        1 for e in client_out["episodes"] if all(e.get("engaged_before_stop", {}).values())
    )
    summary = {
        "rss_growth_mb": rss["growth_mb"],
        "overruns_2x": control.get("overruns_2x"),
        "overruns_2x_after_warmup": after.get("overruns_2x"),
        "skipped_ticks": control["overruns"],
        "control_errors": control["errors"],
        "episodes_started": len(started),
        "episodes_lost": len(lost),
        "episodes_replay_exact": len(exact),
        "episodes_checked": len(good),
        "episodes_both_arms_engaged": engaged_ok,
        "episodes_opened_released": sum(
            1 for e in client_out["episodes"] if e.get("released_at_start")
        ),
        "episodes_opened_engaged": sum(
            1 for e in client_out["episodes"] if not e.get("released_at_start")
        ),
        "recorder_drops_in_good_episodes": sum(c.get("recorder_drops", 0) for c in good),
        "failed_disk_reported": bool(failed.get("error")),
        "alive_at_end": alive_at_end,
    }
    met = {
        "rss_growth": rss["growth_mb"] is not None
        and rss["growth_mb"] <= TARGETS["rss_growth_mb_max"],
        "overruns_2x": control.get("overruns_2x", 1) <= TARGETS["overruns_2x_max"],
        "episodes_lost": len(lost) <= TARGETS["episodes_lost_max"],
        "replay_exact": len(exact) == len(good),
    }
    return {
        "wall_s": round(wall_s, 1),
        "summary": summary,
        "targets": TARGETS,
        "met": met,
        "rss": rss,
        "control": {k: control[k] for k in control_keys if k in control},
        "loss_events": events,
        "episodes": checks,
        "lost": lost,
        "failed_disk": {"mode": disk.mode, **failed},
        "drops": _drops(end_status),
        "drops_seen_by_operator": _drops(client_out["final_status"]),
        "injected": client_out["sent"],
        "operator_episodes": [
            {k: v for k, v in e.items() if k in op_keys} for e in client_out["episodes"]
        ],
    }


async def main_async(
    quick: bool, minutes: float, robot: str, fail_disk: str, keep: str | None = None
) -> dict[str, Any]:
    plan = Plan.of(quick, minutes, fail_disk)
    root = Path(tempfile.mkdtemp(prefix="mirrorlimb-soak-"))
    os.environ.setdefault("MIRRORLIMB_DATA_DIR", str(root / "data"))  # its own certificate
    load0 = os.getloadavg()[0]
    try:
        result = await run_soak(plan, robot, fail_disk, root, keep)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {
        "benchmark": "soak",
        "quick": quick,
        "robot": robot,
        "commit": live._commit(),
        "plan": plan.__dict__,
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1m_start": round(load0, 2),
            "load_avg_1m_end": round(os.getloadavg()[0], 2),
            "nice": os.nice(0),
        },
        **result,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="60 s with 15 s episodes (CI)")
    ap.add_argument("--minutes", type=float, default=30.0, help="length of the full soak")
    ap.add_argument("--robot", default="g1_dex", help="robot with two arms and two hands")
    ap.add_argument(
        "--fail-disk",
        choices=("auto", "tmpfs", "rlimit", "none"),
        default="auto",
        help="how one episode's disk fails (auto: tmpfs as root, else rlimit)",
    )
    ap.add_argument("--keep", metavar="DIR", help="copy the episodes here")
    ap.add_argument(
        "--loop", choices=("uvloop", "asyncio"), default="uvloop",
        help="the daemon's event loop (serve's default: uvloop)",
    )  # fmt: skip
    ap.add_argument("--client", nargs=4, metavar=("PORT", "UDP", "CA", "PLAN"),
                    help=argparse.SUPPRESS)  # fmt: skip
    args = ap.parse_args(argv)
    if args.client:
        port, udp_port, cafile, plan = args.client
        report = asyncio.run(_client(int(port), int(udp_port), cafile, Plan(**json.loads(plan))))
        print(json.dumps(report, separators=(",", ":")))
        return 0
    from mirrorlimb import config
    from mirrorlimb.commands import run_loop

    # the daemon on the event loop `mirrorlimb serve` runs (uvloop; --loop asyncio: asyncio's)
    cfg = config.load(overrides={"server.event_loop": args.loop})
    result = run_loop(
        cfg, main_async(args.quick, args.minutes, args.robot, args.fail_disk, args.keep)
    )
    result["event_loop"] = args.loop
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
