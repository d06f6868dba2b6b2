"""Headset page -> server benchmark: throughput, loss, latency and server CPU per frame.

Usage: python benchmarks/web_latency.py [--quick] [--client browser|python]
       [--mode controllers|hands]   (prints one JSON object)

``--client browser`` (default when Debian chromium and the page's npm packages are present): the
real page in headless chromium with the iwer emulator (``?emulate=1``), streaming at the
emulated display rate; the controllers move every frame. Latency is the server's wall-clock
receive time minus the frame's ``timestamp`` (integer Unix ms from ``Date.now()``), so it has
1 ms resolution and reads up to 1 ms high. ``--client python``: a python-socketio client in
this process plays the page at 90 Hz; latency is measured with the monotonic clock per ``seq``.

``pose_stream`` (unless ``--no-pose-stream``): the other direction, daemon -> page: the real
daemon (G1, ``server.scene_rate_hz`` 60) streams ``scene-poses`` to a python-socketio
subscriber; latency = receive wall time minus the message's stamp (the daemon's wall clock
when it encoded it), same machine; ``benchmarks/scene_render.py`` measures the same to the real
page in chromium, where the software GPU delays the page's socket messages.

The server runs on 127.0.0.1 in its own event-loop thread; "server CPU" is that thread's CPU
time (Socket.IO, TLS, decoding, conversion, hub, pings, status polls) divided by frames
received. Frames produced = frames the client emitted; lost = produced - received after a
short drain.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import shutil
import ssl
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from mirrorlimb.config import ServerConfig
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.transport import tls
from mirrorlimb.transport.web import CLIENT_DIR, HEADLESS_CHROMIUM_ARGS, WebServer
from mirrorlimb.wire.schema import WEBXR_JOINT_NAMES
from mirrorlimb.wire.webxr import EVENT_HAND, EVENT_HANDLE

TOKEN = "bench-token"
# Moves both emulated controllers on a small circle every animation frame.
_MOTION_JS = """
(() => {
  const d = window.__xrDevice;
  const step = (t) => {
    const a = t / 1000;
    d.controllers.right.position.set(0.2 + 0.05 * Math.cos(a), 1.2, -0.4 + 0.05 * Math.sin(a));
    d.controllers.left.position.set(-0.2 + 0.05 * Math.sin(a), 1.2, -0.4);
    requestAnimationFrame(step);
  };
  requestAnimationFrame(step);
})();
"""


class ServerThread:
    def __init__(self, data_dir: Path, raw: list[tuple[int, int, str | bytes]]) -> None:
        self.cert = tls.ensure_certificate(data_dir)
        self.hub = InputHub()
        self.hub.raw_sink = lambda source, t, payload: raw.append(
            (time.time_ns(), time.monotonic_ns(), payload)
        )
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        cfg = dataclasses.replace(ServerConfig(), host="127.0.0.1", port=0, max_rate_hz=1000.0)
        self.server = WebServer(
            cfg,
            self.hub,
            token=TOKEN,
            cert_file=self.cert.path,
            key_file=self.cert.key_path,
            latest_dir=data_dir / "latest",
        )
        self.raw = raw
        self.call(self.server.start())

    def raw_mark(self) -> int:
        return len(self.raw)

    def raw_since(self, mark: int) -> list[tuple[int, int, str | bytes]]:
        return self.raw[max(0, mark) :]

    def call(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout=30)

    def thread_cpu_s(self) -> float:
        async def cpu() -> float:
            return time.thread_time()

        return float(self.call(cpu()))

    def close(self) -> None:
        self.call(self.server.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)


def _seq(payload: str | bytes) -> int:
    return int(json.loads(payload)["seq"])


def _timestamp_ms(payload: str | bytes) -> int:
    return int(json.loads(payload)["timestamp"])


def run_browser(st: ServerThread, duration_s: float, mode: str) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium")
    assert chromium is not None
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=list(HEADLESS_CHROMIUM_ARGS))
        page = browser.new_page()
        page.goto(f"https://127.0.0.1:{st.server.port}/?emulate=1&token={TOKEN}")
        page.wait_for_selector("body[data-ready='true'][data-role='controller']", timeout=30000)
        if mode == "hands":
            page.evaluate("window.__xrDevice.primaryInputMode = 'hand'")
        page.click("#enter-xr")
        page.wait_for_selector("body[data-in-xr='true']", timeout=30000)
        page.evaluate(_MOTION_JS)
        time.sleep(1.0)  # warm-up, not measured
        event = EVENT_HAND if mode == "hands" else EVENT_HANDLE
        sent0 = int(page.evaluate(f"window.__streamer.sent['{event}']"))
        cpu0, mark = st.thread_cpu_s(), st.raw_mark()
        t0 = time.monotonic()
        time.sleep(duration_s)
        page.evaluate("window.__streamer.visible = false")  # stop producing
        elapsed = time.monotonic() - t0
        sent1 = int(page.evaluate(f"window.__streamer.sent['{event}']"))
        time.sleep(0.5)  # drain
        cpu1 = st.thread_cpu_s()
        # The page's seq counts its sent frames: keep exactly the ones sent in the window.
        received = [r for r in st.raw_since(mark - 5) if sent0 < _seq(r[2]) <= sent1]
        browser.close()
    produced = sent1 - sent0
    lat_ms = np.array([(w_ns / 1e6) - _timestamp_ms(pl) for w_ns, _, pl in received])
    return _result(
        "chromium + iwer (the real page)", mode, elapsed, produced, received, lat_ms, cpu1 - cpu0
    ) | {"latency_resolution_ms": 1}


def _frame(seq: int, mode: str, t_s: float) -> dict[str, Any]:
    x = 0.2 + 0.05 * np.cos(t_s)
    if mode == "hands":
        joints = [
            {
                "name": n,
                "position": [round(x + 0.01 * k, 3), 1.0, -0.3],
                "orientation": [0, 0, 0, 1],
            }
            for k, n in enumerate(WEBXR_JOINT_NAMES)
        ]
        data: list[dict[str, Any]] = [
            {
                "id": f"{side}-hand",
                "handedness": side,
                "pose": {"position": joints[0]["position"], "orientation": [0, 0, 0, 1]},
                "joints": joints,
            }
            for side in ("left", "right")
        ]
    else:
        data = [
            {
                "id": f"{side}-0",
                "handedness": side,
                "profiles": ["meta-quest-touch-plus"],
                "buttons": [{"pressed": False, "touched": False, "value": 0.0}] * 7,
                "axes": [0.0, 0.0, 0.0, 0.0],
                "pose": {"position": [round(x, 3), 1.2, -0.4], "orientation": [0, 0, 0, 1]},
                "targetRayPose": {
                    "position": [round(x, 3), 1.2, -0.45],
                    "orientation": [0, 0, 0, 1],
                },
            }
            for side in ("left", "right")
        ]
    return {"timestamp": int(time.time() * 1000), "seq": seq, "data": data}


def run_python(st: ServerThread, duration_s: float, mode: str, rate_hz: float) -> dict[str, Any]:
    import aiohttp
    import socketio

    sent_ns: dict[int, int] = {}
    event = EVENT_HAND if mode == "hands" else EVENT_HANDLE

    async def client() -> tuple[int, float]:
        ctx = ssl.create_default_context(cafile=str(st.cert.path))
        async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx)) as session:
            sio = socketio.AsyncClient(http_session=session, reconnection=False)
            await sio.connect(
                f"https://127.0.0.1:{st.server.port}",
                auth={"token": TOKEN},
                transports=["websocket"],
            )
            period = 1.0 / rate_hz
            seq = 0
            t0 = time.monotonic()
            nxt = t0
            while time.monotonic() - t0 < duration_s:
                seq += 1
                payload = json.dumps(_frame(seq, mode, time.monotonic() - t0))
                sent_ns[seq] = time.monotonic_ns()
                await sio.emit(event, payload)
                nxt += period
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            elapsed = time.monotonic() - t0
            await asyncio.sleep(0.5)
            await sio.disconnect()
            return seq, elapsed

    cpu0, mark = st.thread_cpu_s(), st.raw_mark()
    produced, elapsed = asyncio.run(client())
    cpu1 = st.thread_cpu_s()
    received = st.raw_since(mark)
    lat_ms = np.array([(m_ns - sent_ns[_seq(pl)]) / 1e6 for _, m_ns, pl in received])
    return _result(
        "python-socketio client as the page", mode, elapsed, produced, received, lat_ms, cpu1 - cpu0
    )


def _result(
    client: str,
    mode: str,
    elapsed_s: float,
    produced: int,
    received: list[tuple[int, int, str | bytes]],
    lat_ms: Any,
    cpu_s: float,
) -> dict[str, Any]:
    n = len(received)
    return {
        "client": client,
        "mode": mode,
        "duration_s": round(elapsed_s, 2),
        "frames_produced": produced,
        "frames_received": n,
        "lost": produced - n,
        "produced_hz": round(produced / elapsed_s, 1),
        "received_hz": round(n / elapsed_s, 1),
        "latency_ms_p50": round(float(np.percentile(lat_ms, 50)), 2) if n else None,
        "latency_ms_p99": round(float(np.percentile(lat_ms, 99)), 2) if n else None,
        "server_cpu_us_per_frame": round(cpu_s / n * 1e6, 1) if n else None,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 s instead of 60 s")
    ap.add_argument("--client", choices=("browser", "python"), default=None)
    ap.add_argument("--mode", choices=("controllers", "hands"), default="controllers")
    ap.add_argument("--rate-hz", type=float, default=90.0, help="python client send rate")
    ap.add_argument(
        "--no-pose-stream", action="store_true", help="skip the daemon -> page pose stream"
    )
    args = ap.parse_args()
    duration_s = 10.0 if args.quick else 60.0
    have_browser = (
        shutil.which("chromium") is not None and (CLIENT_DIR / "node_modules" / "iwer").is_dir()
    )
    client = args.client or ("browser" if have_browser else "python")
    raw: list[tuple[int, int, str | bytes]] = []
    with tempfile.TemporaryDirectory() as tmp:
        st = ServerThread(Path(tmp), raw)
        try:
            if client == "browser":
                result = run_browser(st, duration_s, args.mode)
            else:
                result = run_python(st, duration_s, args.mode, args.rate_hz)
            stats = st.hub.stats["webxr_hand" if args.mode == "hands" else "webxr_handle"]
            result["server_drops"] = dict(stats.drops)
        finally:
            st.close()
    if not args.no_pose_stream:
        result["pose_stream"] = pose_stream_latency(5.0 if args.quick else 20.0)
    print(json.dumps(result))
    return 0


def pose_stream_latency(seconds: float) -> dict[str, Any]:
    """Daemon -> page: ``scene_render.py --client python`` (a python-socketio subscriber)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import scene_render

    ns = argparse.Namespace(
        robot="g1_dex",
        seconds=seconds,
        warmup=1.0,
        max_triangles=ServerConfig().scene_max_triangles,
    )
    out: dict[str, Any] = scene_render.run_python(ns)
    return out


if __name__ == "__main__":
    sys.exit(main())
