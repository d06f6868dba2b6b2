"""The web path's own CPU cost per controller frame, event-loop lag, and where the time goes.

    python benchmarks/web_cost.py [--quick] [--channel websocket|socketio|both]
                                  [--mode handler|floor|both|all] [--runs N] [--no-profile]
                                  [--no-compress] [--loop uvloop|asyncio]
    (prints one JSON object; full: 15 s windows, quick: 5 s)

The daemon's web server (:class:`mirrorlimb.transport.web.WebServer`, configured from the
daemon's defaults, TLS over aiohttp) and its :class:`InputHub` run in this process, on this
process's main thread's event loop, with a raw sink attached (what the recorder sees; here it
only counts). There is no control thread: every CPU second this process spends is the web
path's (the websocket, TLS, Socket.IO / Engine.IO, decode, the hub, pings, the latest-frame
file writer). The operator runs in a *separate process* (this script started with
``--client``): a python-socketio client over TLS sending both controllers at 90 Hz, as the page
does (the wrists on a small loop, the trigger sweeping), as the page's JSON text, offering
permessage-deflate as browsers do (``--no-compress``: not). ``--channel``: it sends them on the
input socket (``websocket``: ``/ws/input``, ``controller-data\n<payload>`` messages, the page's
way) or as Socket.IO ``controller-data`` events (``socketio``), or both in turn.

Per channel two modes (``--mode``, alternating run by run): ``<channel>``, the daemon's own
handler (checks, raw sink, decode, hub); ``<channel>_floor``, the same server with that handler
replaced by one that only counts the frame: what the websocket / TLS / asyncio stack (and for
Socket.IO, its layers) costs by itself, which no change to our handler can remove.
``--mode all`` adds ``bare``: the same payload text, the same TLS certificate and event loop,
but a plain TLS stream (``asyncio.Protocol`` counting each ``data_received``) with no
websocket, HTTP or handler at all: what this machine charges the process for one small TLS
record arriving every 11 ms, the floor below any server of this design. (For reference, not
a mode the daemon can run.)

Per mode and run, two measurement windows (after a warm-up second):

- a CPU window, nothing else in the loop: ``cpu_ms_per_frame``, CPU time (user + system) /
  controller frames accepted by the hub, for the whole process (``time.process_time``), the
  event-loop thread (``time.thread_time``) and the rest (``other``: the default executor
  writing the latest-frame files, and any thread a library starts);
- a lag window: ``loop_lag_ms``, a probe task sleeps 5 ms in a loop; lag = actual sleep - 5 ms
  (p50/p99/max); ``loop_lag_run_queue_ms``: the event-loop thread's wait on the OS run queue
  during each of those sleeps (the part of the lag others' load caused),
  ``loop_lag_excl_run_queue_ms``: the lag without it (what this process's own work caused).
  (The probe wakes 200 times a second, which costs CPU of its own: hence its own window.)
- ``frames``, ``rate_hz``, ``dropped`` (by reason) and ``payload_bytes`` (mean wire payload);
  ``idle_cpu_percent``: the process's CPU before the client connects.
- ``in_place_us`` (the handler's modes): one more window, the handler timed in place per frame
  in thread CPU time: ``handle_payload_us`` (checks, raw sink, decode, hub), ``decode_us``
  (its decode), ``decode_again_at_once_us`` (the same payload decoded again right after: the
  same instructions with warm caches; the gap to ``decode_us`` is what arriving after the idle
  wait between frames costs on this machine).

``profile`` (unless ``--no-profile``): one more window with cProfile (timing the thread's CPU
time, so idle waits and preemption do not count) on the event-loop thread; the functions' own
time (``tottime``) grouped by where they live: ``tls`` (ssl, asyncio's
sslproto), ``aiohttp`` (its websocket reader/writer and HTTP), ``engineio``, ``socketio``,
``json`` (json, orjson), ``decode`` (mirrorlimb.wire), ``handler`` (the web transport's
handler and mirrorlimb.inputs), ``asyncio`` (the event loop itself, selectors), ``other``;
a builtin that names no owner (``numpy.array``, ``len``) is split over its callers' groups;
as ms per frame (inflated by the profiler's own overhead: compare shares, not totals) and the
top functions. The profiled window is not part of the CPU figures.

The machine's 1-minute load average is reported: on a shared machine the figures move with
others' load, so compare modes from the same invocation (they alternate run by run).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import cProfile
import dataclasses
import json
import os
import platform
import pstats
import shutil
import ssl
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

TOKEN = "bench-web-cost-token-0123"
RATE_HZ = 90.0
P0_WEBXR_M = {"left": np.array([-0.2, 1.0, -0.3]), "right": np.array([0.2, 1.0, -0.3])}
LOOP_RAD_S = 2.0 * np.pi / 1.5
GRASP_RAD_S = 2.0 * np.pi / 3.0
LAG_PERIOD_S = 0.005
CATEGORIES = (
    "tls", "aiohttp", "engineio", "socketio", "json", "decode", "handler", "asyncio", "other",
)  # fmt: skip


# -- the operator process ---------------------------------------------------------------------


def _script(t_s: float) -> dict[str, Any]:
    from mirrorlimb.synthetic.operator import ControllerState

    out = {}
    for k, side in enumerate(("left", "right")):
        a = LOOP_RAD_S * t_s + k * 0.5
        d = 0.025 * np.array([np.sin(a), np.cos(a) - 1.0, 0.5 * np.sin(2.0 * a)])
        trigger = 0.5 - 0.5 * np.cos(GRASP_RAD_S * t_s)
        out[side] = ControllerState(P0_WEBXR_M[side] + d, squeeze=1.0, trigger=float(trigger))
    return out


async def _client(port: int, cafile: str, seconds: float, compress: bool, channel: str) -> None:
    """Send both controllers at RATE_HZ for ``seconds``, as the page does (``volatile`` only
    changes what happens while disconnected). ``compress``: offer permessage-deflate, as
    browsers do (python-socketio's client does not by default). ``channel``: ``socketio``
    (``controller-data`` events) or ``websocket`` (the input socket, ``/ws/input``, for this
    Socket.IO session: ``controller-data\n<payload>`` text messages)."""
    import aiohttp
    import socketio

    from mirrorlimb.synthetic import operator

    ctx = ssl.create_default_context(cafile=cafile)
    if channel == "bare":
        await _bare_client(port, ctx, seconds)
        return
    session = aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx))
    sio = socketio.AsyncClient(
        http_session=session,
        reconnection=False,
        websocket_extra_options={"compress": 15} if compress else {},
    )
    await sio.connect(
        f"https://127.0.0.1:{port}", auth={"token": TOKEN}, transports=["websocket"],
        wait_timeout=10,
    )  # fmt: skip
    ws = None
    if channel == "websocket":
        ws = await session.ws_connect(
            f"https://127.0.0.1:{port}/ws/input?token={TOKEN}&sid={sio.get_sid()}",
            compress=15 if compress else 0,
        )
    try:
        period = 1.0 / RATE_HZ
        t0 = time.monotonic()
        k = 0
        while (t := time.monotonic() - t0) <= seconds:
            states = _script(t)
            payload = json.dumps(operator.controller_frame(k, states), separators=(",", ":"))
            if ws is not None:
                await ws.send_str("controller-data\n" + payload)
            else:
                await sio.emit("controller-data", payload)
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - time.monotonic()))
    finally:
        if ws is not None:
            await ws.close()
        await sio.disconnect()
        await session.close()


async def _bare_client(port: int, ctx: ssl.SSLContext, seconds: float) -> None:
    """The same frames as :func:`_client`'s input socket, written to a plain TLS stream."""
    from mirrorlimb.synthetic import operator

    _reader, writer = await asyncio.open_connection("127.0.0.1", port, ssl=ctx)
    try:
        period = 1.0 / RATE_HZ
        t0 = time.monotonic()
        k = 0
        while (t := time.monotonic() - t0) <= seconds:
            payload = json.dumps(operator.controller_frame(k, _script(t)), separators=(",", ":"))
            writer.write(("controller-data\n" + payload).encode())
            await writer.drain()
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - time.monotonic()))
    finally:
        writer.close()
        with contextlib.suppress(Exception):
            await writer.wait_closed()


# -- measurement in the daemon process -------------------------------------------------------


def _ms(values: list[int]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64) / 1e6
    if a.size == 0:
        return {"n": 0}
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
        "n": int(a.size),
    }


async def _loop_lag(lag_ns: list[int], rq_ns: list[int], stop: asyncio.Event) -> None:
    """pipeline.py's probe: sleep LAG_PERIOD_S in a loop; how late each wake-up was, and how
    much of that the thread spent on the OS run queue (others' load)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import pipeline

    await pipeline._loop_lag(lag_ns, rq_ns, stop, LAG_PERIOD_S)


def _category(filename: str, name: str) -> str | None:
    """The group of a profiled function, or None for a builtin nobody in particular owns (its
    time then goes to its callers' groups)."""
    where = filename.replace("\\", "/")
    if where == "~":  # a builtin: its name may say whose it is
        where = name
    for key, cat in (
        ("ssl", "tls"),
        ("aiohttp", "aiohttp"),
        ("engineio", "engineio"),
        ("socketio", "socketio"),
        ("orjson", "json"),
        ("/json/", "json"),
        ("mirrorlimb/wire", "decode"),
        ("mirrorlimb/transport/web", "handler"),
        ("mirrorlimb/inputs", "handler"),
        ("mirrorlimb/logs", "handler"),
        ("asyncio", "asyncio"),
        ("selectors", "asyncio"),
        ("epoll", "asyncio"),
        ("_contextvars", "asyncio"),
    ):
        if key in where:
            return cat
    return None if filename == "~" else "other"


def _profile_summary(prof: cProfile.Profile, frames: int) -> dict[str, Any]:
    st = pstats.Stats(prof)
    stats: dict[Any, Any] = st.stats  # type: ignore[attr-defined]
    by_cat = dict.fromkeys(CATEGORIES, 0.0)
    rows = []
    for func, (_cc, _nc, tottime, _ct, callers) in stats.items():
        filename, _line, name = func
        if name == "_loop_lag" or name.startswith("_window"):
            continue  # the probe's own work
        cat = _category(filename, name)
        short = name if filename == "~" else f"{Path(filename).name}:{name}"
        if cat is not None:
            by_cat[cat] += tottime
            rows.append((tottime, cat, short))
            continue
        # an anonymous builtin (numpy.array, len, ...): split its time over its callers
        caller_tt = {c: v[2] for c, v in callers.items()}
        total = sum(caller_tt.values())
        main = "other"
        for c, t in caller_tt.items():
            ccat = _category(c[0], c[2]) or "other"
            by_cat[ccat] += tottime * (t / total if total else 1.0 / len(caller_tt))
            if t == max(caller_tt.values()):
                main = ccat
        rows.append((tottime, main + " (callers)", short))
    total = sum(by_cat.values())
    rows.sort(reverse=True)
    per = 1e3 / max(frames, 1)
    return {
        "frames": frames,
        "total_ms_per_frame": round(total * per, 4),
        "ms_per_frame": {k: round(v * per, 4) for k, v in by_cat.items()},
        "share": {k: round(v / total, 3) if total else 0.0 for k, v in by_cat.items()},
        "top": [
            {"fn": fn, "category": cat, "us_per_frame": round(t * per * 1e3, 2)}
            for t, cat, fn in rows[:25]
        ],
    }


def _thread_cpu_s() -> dict[str, float]:
    """pipeline.py's: CPU seconds of each Python thread of this process by name."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import pipeline

    return pipeline._thread_cpu_s()


class Server:
    """The daemon's web server and hub in this process, and the operator process."""

    def __init__(self, data_dir: Path) -> None:
        from mirrorlimb import config
        from mirrorlimb.inputs.hub import InputHub
        from mirrorlimb.transport import tls
        from mirrorlimb.transport.web import WebServer

        cfg = config.load(overrides={"server.host": "127.0.0.1", "server.port": 0})
        self.cert = tls.ensure_certificate(data_dir)
        self.hub = InputHub()
        self.raw_count = 0
        self.raw_bytes = 0
        self.hub.raw_sink = self._raw
        self.web = WebServer(
            dataclasses.replace(cfg.server, token=TOKEN),
            self.hub,
            token=TOKEN,
            cert_file=self.cert.path,
            key_file=self.cert.key_path,
            latest_dir=data_dir / "latest",
        )

    def _raw(self, source: str, recv_ns: int, payload: str | bytes) -> None:
        self.raw_count += 1
        self.raw_bytes += len(payload)

    def frames(self) -> int:
        from mirrorlimb.wire.webxr import STREAM_HANDLE

        return int(self.hub.stats[STREAM_HANDLE].frames)

    def dropped(self) -> dict[str, int]:
        from mirrorlimb.wire.webxr import STREAM_HANDLE

        snap = self.hub.stats[STREAM_HANDLE].snapshot(time.monotonic_ns())
        return dict(snap["drops"])


async def _window(
    srv: Server, seconds: float, profile: bool, probe: bool = False
) -> dict[str, Any]:
    """CPU per frame (``probe`` False: nothing else runs in the loop) or loop lag (``probe``:
    the 5 ms sleep probe, whose own wake-ups cost CPU; the window's CPU is then not reported)."""
    lag_ns: list[int] = []
    rq_ns: list[int] = []
    stop = asyncio.Event()
    lag_task = asyncio.create_task(_loop_lag(lag_ns, rq_ns, stop)) if probe else None
    # CPU time, not wall time: the loop's idle wait in epoll and preemption are not its cost
    prof = cProfile.Profile(time.thread_time) if profile else None
    threads0 = _thread_cpu_s()
    f0, r0, b0 = srv.frames(), srv.raw_count, srv.raw_bytes
    w0, p0, t0 = time.perf_counter(), time.process_time(), time.thread_time()
    if prof is not None:
        prof.enable()
    await asyncio.sleep(seconds)
    if prof is not None:
        prof.disable()
    w1, p1, t1 = time.perf_counter(), time.process_time(), time.thread_time()
    f1, r1, b1 = srv.frames(), srv.raw_count, srv.raw_bytes
    threads1 = _thread_cpu_s()
    stop.set()
    if lag_task is not None:
        await lag_task
    frames = f1 - f0
    if prof is not None:
        return _profile_summary(prof, frames)
    if probe:
        return {
            "loop_lag_ms": _ms(lag_ns),
            "loop_lag_run_queue_ms": _ms(rq_ns),
            "loop_lag_excl_run_queue_ms": _ms([a - b for a, b in zip(lag_ns, rq_ns, strict=True)]),
        }
    per = 1e3 / max(frames, 1)
    return {
        "frames": frames,
        "rate_hz": round(frames / (w1 - w0), 1),
        "payload_bytes": round((b1 - b0) / max(r1 - r0, 1), 1),
        "cpu_ms_per_frame": {
            "process": round((p1 - p0) * per, 4),
            "event_loop_thread": round((t1 - t0) * per, 4),
            "other": round(((p1 - p0) - (t1 - t0)) * per, 4),
        },
        "cpu_percent_process": round(100.0 * (p1 - p0) / (w1 - w0), 1),
        "cpu_ms_per_frame_by_thread": {
            k: round((v - threads0.get(k, 0.0)) * per, 3)
            for k, v in sorted(threads1.items())
            if v - threads0.get(k, 0.0) > 0
        },
    }


def _us(values: list[int]) -> dict[str, float]:
    v = sorted(values)
    if not v:
        return {}
    return {
        "p50": round(v[len(v) // 2] / 1e3, 1),
        "p90": round(v[int(0.9 * (len(v) - 1))] / 1e3, 1),
        "n": len(v),
    }


async def _breakdown_window(srv: Server, seconds: float) -> dict[str, Any]:
    """Where the daemon's handler spends a frame, timed in place (thread CPU time): the whole
    ``handle_payload`` (checks, raw sink, decode, hub), its ``decode_payload`` call, and the
    same payload decoded once more right after (the decoder with its caches warm). The gap
    between the last two is what arriving after ~11 ms of idle costs the same instructions on
    this machine. (The extra decode costs CPU: hence a window of its own.)"""
    import mirrorlimb.transport.web as web_mod

    handler = srv.web.handle_payload
    decode = web_mod.decode_payload
    clock = time.thread_time_ns
    total_ns: list[int] = []
    decode_ns: list[int] = []
    again_ns: list[int] = []

    def timed_decode(source: str, payload: Any, max_bytes: int) -> Any:
        t = clock()
        try:
            return decode(source, payload, max_bytes)
        finally:
            decode_ns.append(clock() - t)

    def timed_handler(sid: str, event: str, data: Any, now_ns: int) -> bool:
        t = clock()
        ok = handler(sid, event, data, now_ns)
        total_ns.append(clock() - t)
        if ok and isinstance(data, str):
            t = clock()
            decode(web_mod.EVENTS[event][0], data, 1 << 20)
            again_ns.append(clock() - t)
        return ok

    web_mod.decode_payload = timed_decode  # type: ignore[assignment]
    srv.web.handle_payload = timed_handler  # type: ignore[method-assign]
    try:
        await asyncio.sleep(seconds)
    finally:
        web_mod.decode_payload = decode
        del srv.web.handle_payload  # the bound method again
    return {
        "handle_payload_us": _us(total_ns),
        "decode_us": _us(decode_ns),
        "decode_again_at_once_us": _us(again_ns),
    }


async def _idle_cpu_percent(seconds: float = 2.0) -> float:
    """Process CPU (% of a core) with no client: the server's own background work."""
    w0, p0 = time.perf_counter(), time.process_time()
    await asyncio.sleep(seconds)
    w1, p1 = time.perf_counter(), time.process_time()
    return round(100.0 * (p1 - p0) / (w1 - w0), 2)


async def run_mode(
    mode: str, data_dir: Path, seconds: float, profile: bool, compress: bool, warmup_s: float = 1.0
) -> dict[str, Any]:
    """One server and one operator process: a CPU window, a loop-lag window (and a profiled
    one). ``mode``: ``<channel>`` (the daemon's handler) or ``<channel>_floor`` (a handler that
    only counts the frame), channel ``socketio`` or ``websocket``."""
    channel, _, floor = mode.partition("_")
    srv = Server(data_dir)
    bare = await _start_bare(srv) if channel == "bare" else None
    if bare is None:
        await srv.web.start()
    port = srv.web.port if bare is None else bare.sockets[0].getsockname()[1]
    idle = await _idle_cpu_percent()
    if floor:
        from mirrorlimb.wire.webxr import EVENT_HANDLE, STREAM_HANDLE

        stats = srv.hub.stats[STREAM_HANDLE]

        async def count_only(sid: str, data: Any = None) -> None:
            stats.accepted(0)

        def count_only_payload(sid: str, event: str, data: Any, now_ns: int) -> bool:
            stats.accepted(0)
            return True

        srv.web.sio.on(EVENT_HANDLE, count_only)
        srv.web.handle_payload = count_only_payload  # type: ignore[method-assign]
    handler = not floor and bare is None
    client_s = seconds * (2 + handler + profile) + warmup_s + 10.0
    client = subprocess.Popen(
        [sys.executable, __file__, "--client", str(port), str(srv.cert.path),
         str(client_s), "1" if compress else "0", channel],
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30.0
        while srv.frames() == 0:
            if time.monotonic() > deadline or client.poll() is not None:
                raise RuntimeError("the operator sent no accepted frame")
            await asyncio.sleep(0.02)
        await asyncio.sleep(warmup_s)
        out = await _window(srv, seconds, profile=False)
        out.update(await _window(srv, seconds, profile=False, probe=True))
        if handler:
            out["in_place_us"] = await _breakdown_window(srv, seconds)
        if profile:
            out["profile"] = await _window(srv, seconds, profile=True)
        out["dropped"] = srv.dropped()
        out["idle_cpu_percent"] = idle
    finally:
        client.terminate()
        client.wait(10)
        if bare is None:
            await srv.web.close()
        else:
            bare.close()
            await bare.wait_closed()
    return out


async def _start_bare(srv: Server) -> asyncio.Server:
    """``bare``: a TLS server with the daemon's certificate whose protocol only counts each
    chunk of received bytes as a frame (each of the client's writes arrives as one)."""
    from mirrorlimb.wire.webxr import STREAM_HANDLE

    stats = srv.hub.stats[STREAM_HANDLE]

    class Count(asyncio.Protocol):
        def data_received(self, data: bytes) -> None:
            stats.accepted(0)

    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.load_cert_chain(srv.cert.path, srv.cert.key_path)
    return await asyncio.get_running_loop().create_server(Count, "127.0.0.1", 0, ssl=ctx)


def _commit() -> str | None:
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "../src", "."],
            cwd=here,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return None
    return (head + ("+dirty" if dirty else "")) or None


async def main_async(
    modes: list[str], seconds: float, runs: int, profile: bool, compress: bool
) -> dict[str, Any]:
    tmp = Path(tempfile.mkdtemp(prefix="mirrorlimb-webcost-"))
    os.environ.setdefault("MIRRORLIMB_DATA_DIR", str(tmp / "data"))
    load0 = os.getloadavg()[0]
    results: dict[str, list[dict[str, Any]]] = {m: [] for m in modes}
    try:
        for run in range(runs):
            for mode in modes:
                results[mode].append(
                    await run_mode(mode, tmp / "data", seconds, profile and run == 0, compress)
                )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    summary = {}
    for mode, rs in results.items():
        cpu = [r["cpu_ms_per_frame"]["process"] for r in rs]
        loop = [r["cpu_ms_per_frame"]["event_loop_thread"] for r in rs]
        lag = [r["loop_lag_ms"].get("p99", 0.0) for r in rs]
        summary[mode] = {
            "process_cpu_ms_per_frame": [min(cpu), max(cpu)],
            "event_loop_cpu_ms_per_frame": [min(loop), max(loop)],
            "loop_lag_p99_ms": [min(lag), max(lag)],
            "met": {
                "cpu_le_0.25_ms": max(cpu) <= 0.25,
                "loop_lag_p99_le_2_ms": max(lag) <= 2.0,
            },
        }
    return {
        "benchmark": "web_cost",
        "commit": _commit(),
        "rate_hz": RATE_HZ,
        "window_s": seconds,
        "runs": runs,
        "client_offers_compression": compress,
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1m": [round(load0, 2), round(os.getloadavg()[0], 2)],
        },
        "summary": summary,
        "modes": results,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="5 s windows instead of 15 s")
    ap.add_argument(
        "--channel", choices=("socketio", "websocket", "both"), default="both",
        help="how the operator sends: Socket.IO events or the input socket (/ws/input)",
    )  # fmt: skip
    ap.add_argument(
        "--mode", choices=("handler", "floor", "both", "all"), default="both",
        help="the daemon's handler, the stack alone (floor), both; all: both and bare TLS",
    )  # fmt: skip
    ap.add_argument("--runs", type=int, default=1, help="windows per mode (alternating)")
    ap.add_argument("--no-profile", action="store_true", help="skip the profiled window")
    ap.add_argument(
        "--no-compress", action="store_true",
        help="the client does not offer permessage-deflate (browsers do)",
    )  # fmt: skip
    ap.add_argument(
        "--loop", choices=("uvloop", "asyncio"), default="uvloop",
        help="the server's event loop (serve's default: uvloop; the profile sees into asyncio's "
        "only)",
    )  # fmt: skip
    ap.add_argument("--client", nargs=5, metavar=("PORT", "CA", "SECONDS", "COMPRESS", "CHANNEL"),
                    help=argparse.SUPPRESS)  # fmt: skip
    args = ap.parse_args(argv)
    if args.client:
        port, cafile, secs, compress, channel = args.client
        asyncio.run(_client(int(port), cafile, float(secs), compress == "1", channel))
        return 0
    channels = ["websocket", "socketio"] if args.channel == "both" else [args.channel]
    kinds = {"handler": [""], "floor": ["_floor"]}.get(args.mode, ["", "_floor"])
    modes = [c + k for c in channels for k in kinds]
    if args.mode == "all":
        modes.append("bare")
    seconds = 5.0 if args.quick else 15.0
    loop_factory = None
    if args.loop == "uvloop":
        import uvloop

        loop_factory = uvloop.new_event_loop
    with asyncio.Runner(loop_factory=loop_factory) as runner:
        result = runner.run(
            main_async(modes, seconds, args.runs, not args.no_profile, not args.no_compress)
        )
    result["event_loop"] = args.loop
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
