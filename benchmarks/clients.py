"""Many clients and a connection storm: does the controller's stream keep its rate and latency?

    python benchmarks/clients.py [--quick] [--robot g1_dex] [--observers 50] [--storm-hz 200]
                                 [--storms 2] [--no-connect-limit]
    (prints one JSON object; --quick: 3 s windows, ~50 s in all; full: 15 s windows, ~100 s)

The real :class:`mirrorlimb.daemon.Daemon` runs in this process on 127.0.0.1 (HTTPS +
Socket.IO, the 100 Hz control thread, the scene and feedback channels; recording and cameras
off). Three other processes speak to it over TLS:

- the **controller**: ``benchmarks/pipeline.py``'s operator (``--client handle``): both
  controllers at 90 Hz, squeeze held, wrists on a loop; both arms solve IK on every frame;
- the **observers** (this script, ``--observers-proc``): ``--observers`` python-socketio
  clients with the token, each doing what an observing headset page does: connect (told
  ``role: observer``) and ``scene-subscribe``, after which the daemon sends each of them
  ``scene-poses`` and ``scene-targets`` at ``server.observer_scene_rate_hz`` (15 Hz) and
  ``hud`` (5 Hz), spread over the scene's 60 Hz ticks (``transport.scene.ObserverFanout``).
  The GLB is not fetched (a page fetches it once; that is a file download, not a stream).
  Each observer counts what it got per event and checks the order (the binary messages'
  sequence numbers, the HUD's stamps);
- the **storm** (this script, ``--storm-proc``): ``--storm-hz`` connection attempts a second
  for ``STORM_S`` (5 s), in turn with no token, a wrong token and the right token (connect, then
  disconnect at once). It speaks Engine.IO 4 / Socket.IO 5 over a WebSocket by hand (open,
  ``40{auth}``, answer ``40`` or ``44``, ``41``, close): the server's whole path (TLS handshake,
  WebSocket upgrade, Engine.IO session, Socket.IO connect handler) at a fraction of a
  python-socketio client's cost, so that the
  load generator is less often the limit.
  It runs apart from the observers, whose pose decoding would slow its schedule.

Three measurement windows on the same daemon: ``alone`` (only the controller), ``observers``
(the observers connected and subscribed) and ``storm`` (the observers still there, during the
storm; with ``--storms 2`` a second storm follows, ``storm_2``: does memory grow again?).
Per window, with ``pipeline.py``'s probe (``pipeline.Probe``, ``pipeline._window``):
controller frames a second received by the daemon (``webxr_handle`` frames accepted),
``input_to_command_ms`` (receive time of the newest fresh sample driving a tick -> the moment the
actuator targets were set, wrapped ``sim.set_command``), the tick, event-loop lag (a 5 ms probe
sleep in the daemon's loop), CPU, and the daemon's RSS (``/proc/self/statm`` every 50 ms:
before, peak, after). ``delta_vs_alone``: each window's p99 and rate minus the alone window's;
``met``: input-to-command p99 within ``+1 ms`` of alone and the rate within 2 %. ``rss_mb``:
before the observers, the peak, after each storm and after everyone left.

``observers``: per event, each observer's rate (min and mean over the observers, while all
were connected: the three windows with observers and the pauses between them) and the
messages that came out of order or twice. ``fanout`` per window: the observer fan-out's turns,
turns replaced before they were written (a loop behind), chunks that waited for a control
step, and the most observers one turn wrote to.

``refusals``: ``web.rejected`` (by reason) and ``web.connections`` as ``GET /api/status``
reports them, before and after the storm; ``storm``: attempts launched, answered (accepted or
refused by the Socket.IO connect handler, or ``rate_limited``: HTTP 429 before any session,
over ``server.connect_rate_hz`` / ``connect_rate_total_hz``) and failed, answers per second
achieved, connect latency (of the Socket.IO answers; the 429s' apart); ``tables_after``: the
daemon's per-connection tables once everyone has left (clients, Engine.IO sessions, scene
subscribers: back to the controller's own).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import io
import json
import os
import platform
import shutil
import ssl
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import pipeline  # the sibling benchmark: its probe, window and operator

TOKEN = pipeline.TOKEN
STORM_S = 5.0
#: the storm's attempts cycle through these auths (None: no ``auth`` at all)
STORM_AUTHS: tuple[dict[str, str] | None, ...] = (None, {"token": "wrong-token"}, {"token": TOKEN})
RSS_PERIOD_S = 0.05
#: met: a loaded window's input-to-command p99 at most this much above the alone window's
I2C_P99_BUDGET_MS = 1.0
RATE_TOLERANCE = 0.02


# -- the observers process -------------------------------------------------------------------


EVENTS = ("scene-poses", "scene-targets", "hud")


async def _observers(port: int, cafile: str, n: int) -> None:
    """Connect ``n`` observers and subscribe them; print ``ready N``; on ``stop`` (stdin),
    disconnect and print one JSON line of what they received."""
    import struct

    import aiohttp
    import socketio

    ctx = ssl.create_default_context(cafile=cafile)
    counts: list[dict[str, Any]] = [
        {**dict.fromkeys(EVENTS, 0), "role": "", "disorder": 0, "last": {}} for _ in range(n)
    ]
    session = aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx, limit=0))
    clients: list[Any] = []

    def on(k: int, event: str) -> Any:
        mine = counts[k]
        last = mine["last"]

        async def handler(data: Any = None) -> None:
            if event == "role":
                mine["role"] = data.get("role", "")
                return
            mine[event] += 1
            # order: the binary messages' sequence number (u32 at offset 4), the HUD's stamp
            key = struct.unpack_from("<I", data, 4)[0] if event != "hud" else data["t_unix_ms"]
            if event in last and key <= last[event]:
                mine["disorder"] += 1
            last[event] = key

        return handler

    async def connect(k: int) -> None:
        c = socketio.AsyncClient(http_session=session, reconnection=False)
        for event in (*EVENTS, "role"):
            c.on(event, on(k, event))
        await c.connect(
            f"https://127.0.0.1:{port}",
            auth={"token": TOKEN},
            transports=["websocket"],
            wait_timeout=20,
        )
        await c.emit("scene-subscribe")
        clients.append(c)

    for start in range(0, n, 10):  # ten at a time, like pages opened in a room
        await asyncio.gather(*(connect(k) for k in range(start, min(n, start + 10))))
    print(f"ready {len(clients)}", flush=True)
    t0 = time.monotonic()
    first = [{e: c[e] for e in EVENTS} for c in counts]
    await asyncio.to_thread(sys.stdin.readline)
    held_s = time.monotonic() - t0
    got = [{e: c[e] - f[e] for e in EVENTS} for c, f in zip(counts, first, strict=True)]
    for c in clients:
        with contextlib.suppress(Exception):
            await c.disconnect()
    await session.close()
    print(
        json.dumps(
            {
                "connected": len(clients),
                "roles": sorted({str(c["role"]) for c in counts}),
                "held_s": round(held_s, 2),
                "per_s_per_observer": {
                    e: {
                        "min": round(min(g[e] for g in got) / held_s, 2),
                        "mean": round(float(np.mean([g[e] for g in got])) / held_s, 2),
                    }
                    for e in EVENTS
                },
                "out_of_order_or_twice": sum(int(c["disorder"]) for c in counts),
                "process_cpu_s": round(time.process_time(), 2),
            }
        ),
        flush=True,
    )


# -- the storm process -----------------------------------------------------------------------


async def _attempt(session: Any, url: str, auth: dict[str, str] | None) -> tuple[str, float]:
    """One connection attempt, Engine.IO 4 + Socket.IO 5 over a WebSocket: (outcome, s)."""
    import aiohttp

    t0 = time.perf_counter()
    try:
        timeout = aiohttp.ClientWSTimeout(ws_receive=10.0, ws_close=10.0)
        async with session.ws_connect(url, autoping=False, timeout=timeout) as ws:
            opened = await ws.receive(timeout=10)
            if opened.type != aiohttp.WSMsgType.TEXT or not opened.data.startswith("0"):
                return "error", time.perf_counter() - t0
            await ws.send_str("40" + (json.dumps(auth) if auth is not None else ""))
            while True:
                msg = await ws.receive(timeout=10)
                if msg.type != aiohttp.WSMsgType.TEXT:
                    return "error", time.perf_counter() - t0
                if msg.data == "2":  # an Engine.IO ping
                    await ws.send_str("3")
                    continue
                if msg.data.startswith("40"):
                    dt = time.perf_counter() - t0
                    await ws.send_str("41")  # leave at once
                    return "accepted", dt
                if msg.data.startswith("44"):
                    return "refused", time.perf_counter() - t0
    except aiohttp.WSServerHandshakeError as exc:
        # 429: over the new-connection rate (server.connect_rate_hz), refused before a session
        return ("rate_limited" if exc.status == 429 else "error"), time.perf_counter() - t0
    except (TimeoutError, aiohttp.ClientError, OSError):
        return "error", time.perf_counter() - t0


async def _storm(port: int, cafile: str, rate_hz: float, duration_s: float) -> None:
    """``rate_hz`` attempts a second for ``duration_s``; prints ``go``, then one JSON line."""
    import aiohttp

    ctx = ssl.create_default_context(cafile=cafile)
    url = f"wss://127.0.0.1:{port}/socket.io/?EIO=4&transport=websocket"
    n = int(rate_hz * duration_s)
    async with aiohttp.ClientSession(
        connector=aiohttp.TCPConnector(ssl=ctx, limit=0),
        timeout=aiohttp.ClientTimeout(total=20.0),
    ) as s:
        print("go", flush=True)
        t0 = time.perf_counter()
        tasks = []
        late = 0
        for k in range(n):
            delay = t0 + k / rate_hz - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            elif delay < -0.05:
                late += 1
            tasks.append(asyncio.create_task(_attempt(s, url, STORM_AUTHS[k % len(STORM_AUTHS)])))
        launched_s = time.perf_counter() - t0
        results = await asyncio.gather(*tasks)
        total_s = time.perf_counter() - t0
    by_kind: dict[str, dict[str, int]] = {}
    for k, (outcome, _) in enumerate(results):
        a = STORM_AUTHS[k % len(STORM_AUTHS)]
        kind = "no_token" if a is None else ("good_token" if a["token"] == TOKEN else "bad_token")
        by_kind.setdefault(kind, {}).setdefault(outcome, 0)
        by_kind[kind][outcome] += 1
    answered = [dt for o, dt in results if o in ("accepted", "refused", "rate_limited")]
    print(
        json.dumps(
            {
                "attempts": n,
                "rate_hz_asked": rate_hz,
                "launched_in_s": round(launched_s, 3),
                "launched_late": late,
                "answered": len(answered),
                "errors": sum(1 for o, _ in results if o == "error"),
                "answered_per_s": round(len(answered) / total_s, 1),
                "all_done_in_s": round(total_s, 3),
                "by_kind": by_kind,
                # the Socket.IO answers (accepted or refused) and the 429s, apart
                "connect_latency_ms": pipeline._ms(
                    np.asarray([dt for o, dt in results if o in ("accepted", "refused")]) * 1e9
                ),
                "rate_limited_latency_ms": pipeline._ms(
                    np.asarray([dt for o, dt in results if o == "rate_limited"]) * 1e9
                ),
                "process_cpu_s": round(time.process_time(), 2),
            }
        ),
        flush=True,
    )


# -- the daemon side -------------------------------------------------------------------------


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


class RssWatch:
    """The daemon process's resident memory, sampled every ``RSS_PERIOD_S`` in its loop."""

    def __init__(self) -> None:
        self.peak_mb = 0.0
        self._task: asyncio.Task[None] | None = None

    async def _run(self) -> None:
        while True:
            self.peak_mb = max(self.peak_mb, _rss_mb())
            await asyncio.sleep(RSS_PERIOD_S)

    def start(self) -> None:
        self._task = asyncio.create_task(self._run(), name="rss-watch")

    def reset(self) -> float:
        self.peak_mb = now = _rss_mb()
        return now

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task


async def _measure(
    d: Any, probe: Any, rss: RssWatch, duration_s: float, name: str
) -> dict[str, Any]:
    """One window: pipeline's measurement plus the controller's received rate and RSS."""
    from mirrorlimb.wire.webxr import STREAM_HANDLE

    stats = d.hub.stats[STREAM_HANDLE]
    frames0, drops0 = stats.frames, dict(stats.drops)
    scene0 = d.scene.snapshot()["messages"] if d.scene is not None else 0
    fan0 = _fanout(d)
    rss0 = rss.reset()
    t0 = time.perf_counter()
    w = await pipeline._window(d, probe, duration_s)
    wall = time.perf_counter() - t0
    drops = {r: n - drops0.get(r, 0) for r, n in stats.drops.items() if n - drops0.get(r, 0)}
    web = d.web.web_snapshot(time.monotonic_ns())
    return {
        "window": name,
        "duration_s": round(wall, 2),
        "controller_frames_per_s": round((stats.frames - frames0) / wall, 2),
        "controller_drops": drops,
        "input_to_command_ms": w["input_to_command_ms"],
        "tick_ms": w["tick_ms"],
        "tick_excl_physics_ms": w["tick_excl_physics_ms"],
        "overruns": w["overruns"],
        "real_time_factor": w["real_time_factor"],
        "loop_lag_ms": w["loop_lag_ms"],
        "loop_lag_run_queue_ms": w["loop_lag_run_queue_ms"],
        "cpu_percent": {
            k: w["cpu_percent"][k]
            for k in ("process", "control_thread", "event_loop_thread", "operator_process")
        },
        "gc_pauses": w["gc_pauses"],
        "rss_mb": {
            "start": round(rss0, 1),
            "peak": round(rss.peak_mb, 1),
            "end": round(_rss_mb(), 1),
        },
        "clients_at_end": web["clients"],
        "scene_messages": (d.scene.snapshot()["messages"] if d.scene is not None else 0) - scene0,
        "fanout": {k: v - fan0[k] if k != "largest_turn" else v for k, v in _fanout(d).items()},
    }


def _fanout(d: Any) -> dict[str, int]:
    """The observer fan-out's counters (transport.scene.ObserverFanout)."""
    if d.scene is None:
        return {}
    snap = d.scene.observers.snapshot()
    return {k: snap[k] for k in ("turns", "coalesced", "waits", "largest_turn")}


async def _line(proc: asyncio.subprocess.Process, timeout_s: float) -> str:
    assert proc.stdout is not None
    raw = await asyncio.wait_for(proc.stdout.readline(), timeout_s)
    if not raw:
        raise RuntimeError(f"load process {proc.pid} ended early (rc {proc.returncode})")
    return raw.decode().strip()


def _tables(d: Any) -> dict[str, int]:
    web = d.web
    rooms = web.sio.manager.rooms.get("/", {})
    return {
        "clients": len(web.client_sids),
        "engineio_sessions": len(web.sio.eio.sockets),
        "sio_environ": len(web.sio.environ),
        "sio_room_members": sum(len(m) for m in rooms.values()),
        "scene_subscribers": d.scene.subscribers if d.scene is not None else 0,
        "scene_fanout_members": len(d.scene.observers) if d.scene is not None else 0,
    }


def _deltas(windows: dict[str, Any]) -> tuple[dict[str, Any], dict[str, bool]]:
    base = windows["alone"]
    out: dict[str, Any] = {}
    met: dict[str, bool] = {}
    for name in [n for n in windows if n != "alone"]:
        w = windows[name]
        d99 = w["input_to_command_ms"].get("p99", 0.0) - base["input_to_command_ms"].get("p99", 0.0)
        d50 = w["input_to_command_ms"].get("p50", 0.0) - base["input_to_command_ms"].get("p50", 0.0)
        rate = w["controller_frames_per_s"] / base["controller_frames_per_s"] - 1.0
        out[name] = {
            "input_to_command_p50_ms": round(d50, 3),
            "input_to_command_p99_ms": round(d99, 3),
            "controller_rate_relative": round(rate, 4),
            "loop_lag_p99_ms": round(
                w["loop_lag_ms"].get("p99", 0.0) - base["loop_lag_ms"].get("p99", 0.0), 3
            ),
        }
        met[f"{name}_input_to_command_p99_within_1ms"] = d99 <= I2C_P99_BUDGET_MS
        met[f"{name}_controller_rate_kept"] = abs(rate) <= RATE_TOLERANCE
    return out, met


async def run(
    robot_name: str,
    window_s: float,
    n_observers: int,
    storm_hz: float,
    storms: int,
    tmp: Path,
    connect_limit: bool = True,
) -> dict[str, Any]:
    from mirrorlimb import config
    from mirrorlimb.daemon import Daemon
    from mirrorlimb.robots import load_robot
    from mirrorlimb.synthetic.operator import DaemonApi

    robot = load_robot(robot_name)
    cfg = config.load(
        overrides=config.loopback_overrides(
            str(tmp / "rec"),
            **{
                "robot": robot.name,
                "server.token": TOKEN,
                "control.rate_hz": pipeline.RATE_HZ,
                "teleop.mode_left": "handle",
                "teleop.mode_right": "handle",
                "record.camera_rate_hz": 0.0,
                **(
                    {}
                    if connect_limit
                    else {"server.connect_rate_hz": 0.0, "server.connect_rate_total_hz": 0.0}
                ),
            },
        )
    )
    d = Daemon(cfg, robot=robot, out=io.StringIO())
    probe = pipeline.Probe(d)
    rss = RssWatch()
    await d.start()
    rss.start()
    procs: list[asyncio.subprocess.Process] = []
    controller: subprocess.Popen[bytes] | None = None
    out: dict[str, Any] = {}
    try:
        assert d.web is not None and d.udp is not None and d.cert is not None
        port, ca = d.web.port, str(d.cert.path)
        api = DaemonApi("127.0.0.1", port, TOKEN, cafile=ca)
        here = str(Path(__file__).resolve())
        controller = subprocess.Popen(
            [sys.executable, pipeline.__file__, "--client", "handle", str(port),
             str(d.udp.port), ca, str(3 * window_s + 120)],
        )  # fmt: skip
        probe.client_pid = controller.pid
        await pipeline._wait_for(
            lambda: all(d.pipeline.engaged().values()), 30.0, "both arms engaged"
        )
        await asyncio.sleep(1.0)
        rss_start = _rss_mb()
        tables0 = _tables(d)
        windows: dict[str, Any] = {}
        windows["alone"] = await _measure(d, probe, rss, window_s, "alone")

        obs = await asyncio.create_subprocess_exec(
            sys.executable, here, "--observers-proc", str(port), ca, str(n_observers),
            stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
            preexec_fn=_load_generator,
        )  # fmt: skip
        procs.append(obs)
        t_obs = time.perf_counter()
        ready = await _line(obs, 120.0)
        out["observers_connect_s"] = round(time.perf_counter() - t_obs, 2)
        out["observers_ready"] = int(ready.split()[1])
        await asyncio.sleep(1.0)
        windows["observers"] = await _measure(d, probe, rss, window_s, "observers")

        before = await api.status()
        rss_after_storm = []
        for k in range(storms):
            name = "storm" if k == 0 else f"storm_{k + 1}"
            storm = await asyncio.create_subprocess_exec(
                sys.executable, here, "--storm-proc", str(port), ca, str(storm_hz), str(STORM_S),
                stdout=asyncio.subprocess.PIPE, preexec_fn=_load_generator,
            )  # fmt: skip
            procs.append(storm)
            await _line(storm, 30.0)  # "go"
            windows[name] = await _measure(d, probe, rss, STORM_S, name)
            out[name] = json.loads(await _line(storm, 180.0))
            await storm.wait()
            await asyncio.sleep(1.0)
            rss_after_storm.append(round(_rss_mb(), 1))
        after = await api.status()

        assert obs.stdin is not None
        obs.stdin.write(b"stop\n")
        await obs.stdin.drain()
        out["observers"] = json.loads(await _line(obs, 60.0))
        await obs.wait()
        await asyncio.sleep(1.0)
        out["tables_before"] = tables0
        out["tables_after"] = _tables(d)
        end = await api.status()
        out["controller_role_kept"] = bool(end["web"]["controller"]) and (
            end["web"]["connections"]["handovers"] == 0
        )
        out["refusals"] = {
            "before_storm": before["web"]["rejected"],
            "after_storm": after["web"]["rejected"],
            "storm": {
                r: n - before["web"]["rejected"].get(r, 0)
                for r, n in after["web"]["rejected"].items()
            },
            "connections_end": end["web"]["connections"],
        }
        out["rss_mb"] = {
            "before": round(rss_start, 1),
            "peak": round(max(w["rss_mb"]["peak"] for w in windows.values()), 1),
            "after_each_storm": rss_after_storm,
            "after_all_left": round(_rss_mb(), 1),
        }
        out["windows"] = windows
        out["delta_vs_alone"], out["met"] = _deltas(windows)
        controller.terminate()
        controller.wait(10)
    finally:
        for p in procs:
            if p.returncode is None:
                p.kill()
                await p.wait()
        if controller is not None and controller.poll() is None:
            controller.kill()
        await rss.close()
        await d.shutdown()
        probe.close()
    return out


async def main_async(args: argparse.Namespace) -> dict[str, Any]:
    window_s = 3.0 if args.quick else 15.0
    tmp = Path(tempfile.mkdtemp(prefix="mirrorlimb-bench-clients-"))
    os.environ.setdefault("MIRRORLIMB_DATA_DIR", str(tmp / "data"))  # its own certificate
    load0 = os.getloadavg()[0]
    try:
        result = await run(
            args.robot, window_s, args.observers, args.storm_hz, args.storms, tmp,
            connect_limit=not args.no_connect_limit,
        )  # fmt: skip
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "benchmark": "clients",
        "quick": args.quick,
        "robot": args.robot,
        "commit": pipeline._commit(),
        "observers_asked": args.observers,
        "storm_hz_asked": args.storm_hz,
        "storm_s": STORM_S,
        "connect_limit": not args.no_connect_limit,
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1m_start": round(load0, 2),
            "load_avg_1m_end": round(os.getloadavg()[0], 2),
        },
        **result,
    }


#: nice value of the observer and storm processes (--load-nice): they stand for other devices,
#: and on this one machine they would otherwise take the controller process's CPU (it stands
#: for the headset, a device of its own)
LOAD_NICE = 10


def _set_load_nice(nice: int) -> None:
    global LOAD_NICE
    LOAD_NICE = nice


def _load_generator() -> None:
    if LOAD_NICE > 0:
        os.nice(LOAD_NICE)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--loop", choices=("uvloop", "asyncio"), default="uvloop",
        help="the daemon's event loop (serve's default: uvloop)",
    )  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="3 s windows instead of 15 s")
    ap.add_argument("--robot", default="g1_dex")
    ap.add_argument("--observers", type=int, default=50)
    ap.add_argument("--storm-hz", type=float, default=200.0)
    ap.add_argument(
        "--storms", type=int, default=2, help="storms one after the other (RSS after each)"
    )
    ap.add_argument(
        "--no-connect-limit", action="store_true",
        help="the daemon without its new-connection rate limits (server.connect_rate_hz, "
        "connect_rate_total_hz = 0), to compare",
    )  # fmt: skip
    ap.add_argument(
        "--load-nice", type=int, default=10,
        help="nice value of the observer and storm processes (0: as this one)",
    )  # fmt: skip
    ap.add_argument("--observers-proc", nargs=3, metavar=("PORT", "CA", "N"),
                    help=argparse.SUPPRESS)  # fmt: skip
    ap.add_argument("--storm-proc", nargs=4, metavar=("PORT", "CA", "HZ", "S"),
                    help=argparse.SUPPRESS)  # fmt: skip
    args = ap.parse_args(argv)
    _set_load_nice(args.load_nice)
    if args.observers_proc:
        port, ca, n = args.observers_proc
        asyncio.run(_observers(int(port), ca, int(n)))
        return 0
    if args.storm_proc:
        port, ca, hz, secs = args.storm_proc
        asyncio.run(_storm(int(port), ca, float(hz), float(secs)))
        return 0
    from mirrorlimb import config
    from mirrorlimb.commands import run_loop

    # the daemon on the event loop `mirrorlimb serve` runs (uvloop; --loop asyncio: asyncio's)
    cfg = config.load(overrides={"server.event_loop": args.loop})
    result = run_loop(cfg, main_async(args))
    result["event_loop"] = args.loop
    result["load_generator_nice"] = LOAD_NICE
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
