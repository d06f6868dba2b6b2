"""The scene in the headset page: rendering cost, pose-stream bandwidth and latency.

Usage: python benchmarks/scene_render.py [--quick] [--robot g1_dex] [--seconds S]
       [--no-antialias] [--width W --height H] [--max-triangles N]
       [--client browser|python]   (prints one JSON object)

A real daemon (robot in MuJoCo, control loop, TLS, Socket.IO, ``server.scene_rate_hz`` = 60)
runs on 127.0.0.1 in a thread of this process; the real page runs in headless chromium with
the iwer emulator (``?emulate=1``), enters the immersive session, engages the right arm
(squeeze) and moves the controller on a circle every frame, so the robot moves and every
``scene-poses`` message changes the drawing.

Measured on the page (``window.__scene.summary()``), over the measuring window:
- JavaScript time per XR frame: the whole animation-frame callback (input sampling and
  sending, applying the newest poses, placement, three.js ``render`` of both eyes), p50/p99;
  plus the total time spent in the ``scene-poses`` message handler;
- draw calls and triangles per frame (``renderer.info.render``, both eyes);
- pose-stream latency: page receive time (``performance.timeOrigin + performance.now()``)
  minus the message's stamp (the daemon's wall clock when it encoded the message), same
  machine, same clock.
Measured on the daemon: messages and payload bytes per second, and the exact Socket.IO wire
size of one message (the event packet plus its binary attachment, before WebSocket and TLS
framing).

Note: headless chromium rasterises with SwiftShader (on the CPU); the GPU work of a frame is
not JavaScript time, but on a busy 2-core machine it slows the frame rate.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.transport.scene import EVENT_POSES
from mirrorlimb.transport.web import CLIENT_DIR, HEADLESS_CHROMIUM_ARGS
from mirrorlimb.wire import scene_poses as pose_stream

TOKEN = "bench-scene-token"
_MOTION_JS = """
(() => {
  const d = window.__xrDevice;
  const c = d.controllers.right;
  const x0 = c.position.x, y0 = c.position.y, z0 = c.position.z;
  const step = (t) => {
    const a = t / 1000;
    const dx = 0.06 * Math.cos(a) - 0.06;
    c.position.set(x0 + dx, y0 + 0.04 * Math.sin(2 * a), z0 + 0.06 * Math.sin(a));
    requestAnimationFrame(step);
  };
  requestAnimationFrame(step);
})();
"""


def socketio_wire_bytes(payload: bytes) -> int:
    """Bytes Socket.IO puts on the WebSocket for one binary event (packet text + attachment)."""
    from socketio import packet

    pkt = packet.Packet(packet.EVENT, data=[EVENT_POSES, payload], namespace="/")
    encoded = pkt.encode()
    parts = encoded if isinstance(encoded, list) else [encoded]
    # Engine.IO prefixes the text packet with its type ("4": message); binary goes as is.
    return sum(len(p) + 1 if isinstance(p, str) else len(p) for p in parts)


class DaemonThread:
    def __init__(self, robot: str, record_dir: Path, max_triangles: int) -> None:
        cfg = config.load(
            overrides={
                "robot": robot,
                "server.host": "127.0.0.1",
                "server.port": 0,
                "server.token": TOKEN,
                "server.scene_rate_hz": 60.0,
                "server.scene_max_triangles": max_triangles,
                "udp.host": "127.0.0.1",
                "udp.port": 0,
                "record.dir": str(record_dir),
                "record.camera_rate_hz": 0.0,
            }
        )
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.daemon = Daemon(cfg, out=io.StringIO())
        self.call(self.daemon.start(), 600)

    def call(self, coro: Any, timeout_s: float = 60) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout=timeout_s)

    def close(self) -> None:
        self.call(self.daemon.shutdown())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)


def run_python(args: argparse.Namespace) -> dict[str, Any]:
    """A python-socketio subscriber instead of the page: the stream alone (no rendering)."""
    import ssl

    import aiohttp
    import numpy as np
    import socketio

    with tempfile.TemporaryDirectory() as tmp:
        dt = DaemonThread(args.robot, Path(tmp) / "rec", args.max_triangles)
        try:
            d = dt.daemon
            assert d.web is not None and d.cert is not None and d.scene is not None
            lat_ms: list[float] = []

            async def client() -> float:
                ctx = ssl.create_default_context(cafile=str(d.cert.path))  # type: ignore[union-attr]
                conn = aiohttp.TCPConnector(ssl=ctx)
                async with aiohttp.ClientSession(connector=conn) as http:
                    sio = socketio.AsyncClient(http_session=http)
                    measuring = False

                    def on_poses(msg: bytes) -> None:
                        if measuring:
                            stamp = pose_stream.decode_poses(msg).stamp_unix_ms
                            lat_ms.append(time.time() * 1e3 - stamp)

                    sio.on("scene-poses", on_poses)
                    url = f"https://127.0.0.1:{d.web.port}"  # type: ignore[union-attr]
                    await sio.connect(url, auth={"token": TOKEN}, transports=["websocket"])
                    await sio.emit("scene-subscribe")
                    await asyncio.sleep(args.warmup)
                    measuring = True
                    t0 = time.monotonic()
                    await asyncio.sleep(args.seconds)
                    measuring = False
                    await sio.disconnect()
                    return time.monotonic() - t0

            elapsed = asyncio.run(client())
            lat = np.array(lat_ms)
            return {
                "robot": args.robot,
                "client": "python-socketio (no rendering)",
                "seconds": round(elapsed, 1),
                "bodies": d.scene.poses.n,
                "pose_messages_received_hz": round(len(lat) / elapsed, 1),
                "pose_latency_ms_p50": _r(float(np.percentile(lat, 50))),
                "pose_latency_ms_p99": _r(float(np.percentile(lat, 99))),
                "message_payload_bytes": pose_stream.message_bytes(d.scene.poses.n),
            }
        finally:
            dt.close()


def run(args: argparse.Namespace) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium")
    if chromium is None or not (CLIENT_DIR / "node_modules" / "three").is_dir():
        raise SystemExit("needs Debian chromium and `npm ci` in webxr_client/")
    with tempfile.TemporaryDirectory() as tmp:
        dt = DaemonThread(args.robot, Path(tmp) / "rec", args.max_triangles)
        try:
            d = dt.daemon
            assert d.web is not None and d.scene is not None
            scene = d.scene
            url = f"https://127.0.0.1:{d.web.port}/?emulate=1&token={TOKEN}{args.page_params}"
            if args.no_antialias:
                url += "&aa=0"
            with sync_playwright() as p:
                browser = p.chromium.launch(
                    executable_path=chromium, args=list(HEADLESS_CHROMIUM_ARGS)
                )
                page = browser.new_page(viewport={"width": args.width, "height": args.height})
                page.goto(url)
                page.wait_for_selector("body[data-ready='true'][data-role='controller']")
                page.wait_for_selector("body[data-scene-loaded='true']", timeout=120000)
                page.click("#enter-xr")
                page.wait_for_selector("body[data-in-xr='true']", timeout=30000)
                reniced = renice_gpu_process(args.gpu_nice, args.gpu_cpu)
                page.evaluate("window.__xrDevice.controllers.right.updateButtonValue('squeeze', 1)")
                page.evaluate(_MOTION_JS)
                if args.page_eval:
                    page.evaluate(args.page_eval)
                time.sleep(args.warmup)
                if args.trace:
                    page.evaluate("window.__scene.traceMarks = true")
                    browser.start_tracing(
                        page=page, categories=["devtools.timeline", "blink.user_timing"]
                    )
                page.evaluate("window.__scene.resetStats()")
                sent0, bytes0 = scene.sent, scene.bytes_sent
                t0 = time.monotonic()
                time.sleep(args.seconds)
                summary = page.evaluate("window.__scene.summary()")
                trace = animation_frames(browser.stop_tracing()) if args.trace else None
                elapsed = time.monotonic() - t0
                sent1, bytes1 = scene.sent, scene.bytes_sent
                browser.close()
            msg_bytes = pose_stream.message_bytes(scene.poses.n)
            wire = socketio_wire_bytes(bytes(msg_bytes))
            rate = (sent1 - sent0) / elapsed
            return {
                "robot": args.robot,
                "viewport": [args.width, args.height],
                "antialias": not args.no_antialias,
                "seconds": round(elapsed, 1),
                "bodies": scene.poses.n,
                "glb_bytes": len(scene.export.glb),
                "glb_triangles": scene.export.triangles,
                "gpu_process_nice": args.gpu_nice if reniced else None,
                "gpu_process_cpu": args.gpu_cpu if reniced else None,
                "gpu_process_threads_reniced": reniced,
                "xr_frames": summary["frames"],
                "xr_frame_rate_hz": round(summary["frames"] / elapsed, 1),
                "js_ms_per_frame_p50": _r(summary["frame_ms_p50"]),
                "js_ms_per_frame_p99": _r(summary["frame_ms_p99"]),
                "js_cpu_ms_per_frame": trace,
                "js_ms_by_phase_p50": {k: _r(v) for k, v in summary["phase_ms_p50"].items()},
                "js_ms_by_phase_p99": {k: _r(v) for k, v in summary["phase_ms_p99"].items()},
                "slowest_frames_ms": [{k: _r(v) for k, v in f.items()} for f in summary["slowest"]],
                "message_handler_ms_per_frame": _r(
                    summary["message_ms_total"] / max(1, summary["frames"])
                ),
                "draw_calls_per_frame": summary["calls"],
                "triangles_per_frame": summary["triangles"],
                "pose_messages_sent_hz": round(rate, 1),
                "pose_messages_received": summary["messages"],
                "pose_messages_drawn": summary["applied"],
                "pose_latency_ms_p50": _r(summary["latency_ms_p50"]),
                "pose_latency_ms_p99": _r(summary["latency_ms_p99"]),
                "message_payload_bytes": msg_bytes,
                "message_socketio_bytes": wire,
                "payload_bytes_per_s": round((bytes1 - bytes0) / elapsed),
                "socketio_bytes_per_s_at_60hz": wire * 60,
            }
        finally:
            dt.close()


def animation_frames(trace: bytes) -> dict[str, Any] | None:
    """From a chromium trace (``devtools.timeline``, ``blink.user_timing``): the animation-frame
    callbacks (``FireAnimationFrame``) that ran an XR frame (they hold the page's
    ``mirrorlimb-xr-frame`` mark; each wraps the emulator's frame work and the page's XR frame
    callback, so it bounds the page's own from above) as wall time (``dur``) and the main
    thread's CPU time (``tdur``), ms, p50/p99.

    CPU time is what the JavaScript costs; wall time adds the moments the thread waited for a
    CPU (here: the software GPU's threads, which a headset runs on its GPU)."""
    import numpy as np

    events = json.loads(trace).get("traceEvents", [])
    marks = sorted(
        (e["ts"], e.get("tid")) for e in events if e.get("name") == "mirrorlimb-xr-frame"
    )
    fired = sorted(
        (e for e in events if e.get("name") == "FireAnimationFrame" and e.get("ph") == "X"),
        key=lambda e: e["ts"],
    )
    # the callbacks that hold an XR frame's mark (the page's other animation frames do not)
    frames = []
    i = 0
    for e in fired:
        end = e["ts"] + e.get("dur", 0)
        while i < len(marks) and marks[i][0] < e["ts"]:
            i += 1
        if i < len(marks) and marks[i][0] <= end and marks[i][1] == e.get("tid"):
            frames.append(e)
    if not frames:
        return None
    wall = np.array([e.get("dur", 0) for e in frames], dtype=np.float64) / 1e3
    cpu = np.array([e.get("tdur", e.get("dur", 0)) for e in frames], dtype=np.float64) / 1e3

    def pct(a: Any, q: float) -> float:
        return round(float(np.percentile(a, q)), 2)

    return {
        "frames": len(frames),
        "cpu_ms_p50": pct(cpu, 50),
        "cpu_ms_p99": pct(cpu, 99),
        "cpu_ms_max": round(float(cpu.max()), 2),
        "wall_ms_p50": pct(wall, 50),
        "wall_ms_p99": pct(wall, 99),
    }


def renice_gpu_process(nice: int, cpu: int | None = None) -> int:
    """Lower the priority of every thread of chromium's GPU process (SwiftShader rasterises
    on the CPU there) to ``nice``; returns how many threads were changed (0: none found, or
    ``nice`` is 0).

    On a headset the GPU is a chip of its own; here the software GPU's raster threads take
    both cores and preempt the page's main thread in the middle of its frame callback, which
    then counts their work as JavaScript time. At a lower priority they run when the page's
    JavaScript does not (the frame rate, GPU-bound, barely changes).
    """
    if nice <= 0 and cpu is None:
        return 0
    changed = 0
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            cmdline = (proc / "cmdline").read_bytes()
            if b"--type=gpu-process" not in cmdline:
                continue
            for task in (proc / "task").iterdir():
                tid = int(task.name)
                if nice > 0:
                    os.setpriority(os.PRIO_PROCESS, tid, nice)
                if cpu is not None:
                    os.sched_setaffinity(tid, {cpu})
                changed += 1
        except (OSError, ValueError):
            continue
    return changed


def _r(v: float | None) -> float | None:
    return None if v is None else round(float(v), 2)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robot", default="g1_dex")
    ap.add_argument("--quick", action="store_true", help="5 s instead of 30 s")
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--warmup", type=float, default=3.0)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--no-antialias", action="store_true")
    ap.add_argument("--client", choices=("browser", "python"), default="browser")
    ap.add_argument(
        "--gpu-nice",
        type=int,
        default=10,
        help="nice value for chromium's GPU process threads (0: leave them as they are)",
    )
    ap.add_argument(
        "--gpu-cpu",
        type=int,
        default=None,
        help="pin chromium's GPU process threads to this CPU (the software GPU off the page's)",
    )
    ap.add_argument(
        "--no-trace",
        dest="trace",
        action="store_false",
        help="skip chromium's trace (the frame callbacks' CPU time)",
    )
    ap.add_argument(
        "--page-eval",
        default="",
        help="JavaScript run in the page once in XR (experiments, e.g. "
        "'window.__scene.content.visible = false')",
    )
    ap.add_argument("--page-params", default="", help="appended to the page URL, e.g. &hud=0")
    ap.add_argument("--max-triangles", type=int, default=config.ServerConfig().scene_max_triangles)
    args = ap.parse_args(argv)
    if args.seconds is None:
        args.seconds = 5.0 if args.quick else 30.0
    json.dump(run(args) if args.client == "browser" else run_python(args), sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
