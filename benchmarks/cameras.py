"""Camera benchmark: prints ONE JSON object.

- ``throughput``: what this machine sustains. For 1 and 3 cameras of the G1 at 320x240 and
  640x480, frame sets are rendered back to back (the next offered as soon as the camera thread
  is free; the arm moves between sets so every image differs). Reports frame sets/s, images/s,
  render and encode ms per image (p50/p99) and the JPEG size.
- ``control``: the control-tick impact. A 100 Hz loop in real time steps the real physics
  (5 x 2 ms steps per tick, as the pipeline does) and calls ``offer()`` every tick, first with
  no cameras (baseline), then with the default rig (3 cameras, 320x240, 15 Hz). Reports the cost
  of ``offer()`` (us p50/p99/max), the physics work per tick and the tick's start lateness
  (ms p50/p99/max) in each phase, and the frames delivered/dropped. A third phase records the
  head camera alone.

Usage: python benchmarks/cameras.py [--quick]   (--quick: under 30 s)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time
from typing import Any

import mujoco
import numpy as np

from mirrorlimb.config import RecordConfig
from mirrorlimb.robots import load_robot
from mirrorlimb.sim.cameras import CameraRig, default_renderer
from mirrorlimb.sim.simulation import Sim

TICK_NS = 10_000_000  # 100 Hz
SUBSTEPS = 5


def _pct(values: list[float] | np.ndarray, scale: float = 1.0, nd: int = 3) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64) * scale
    if a.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    return {
        "p50": round(float(np.percentile(a, 50)), nd),
        "p99": round(float(np.percentile(a, 99)), nd),
        "max": round(float(a.max()), nd),
    }


def _gl_renderer(model: mujoco.MjModel) -> str:
    try:
        from OpenGL import GL

        r = default_renderer(model, 24, 32)
        try:
            name = GL.glGetString(GL.GL_RENDERER)
            version = GL.glGetString(GL.GL_VERSION)
            return f"{name.decode()} / {version.decode()}"
        finally:
            r.close()
    except Exception as exc:  # reported, not fatal: the rig then reports its own error
        return f"unavailable ({type(exc).__name__}: {exc})"


class _Counter:
    def __init__(self) -> None:
        self.n = 0

    def __call__(self, camera: str, log_time_ns: int, jpeg: bytes, frame_id: str) -> bool:
        self.n += 1
        return True


def _pose(sim: Sim, k: int) -> None:
    """Move both arms a little (new images every set) without stepping physics."""
    r = sim.robot
    q = r.q_home_rad.copy()
    q[r.indices(["left_shoulder_pitch_joint", "right_shoulder_pitch_joint"])] -= 0.4 * np.sin(
        0.3 * k
    )
    sim.reset(q)


def throughput(sim: Sim, n_sets: int) -> list[dict[str, Any]]:
    out = []
    for width, height in ((320, 240), (640, 480)):
        for cameras in (("head",), sim.camera_names):
            cfg = RecordConfig(camera_rate_hz=120.0, camera_width=width, camera_height=height)
            sink = _Counter()
            rig = CameraRig(sim.model, cfg, sink, cameras=cameras, window=n_sets)
            t_start = time.perf_counter()
            enabled = rig.start()
            startup_s = time.perf_counter() - t_start
            row: dict[str, Any] = {"size": f"{width}x{height}", "cameras": len(cameras)}
            if not enabled:
                row["error"] = rig.stats()["error"]
                out.append(row)
                continue
            _pose(sim, 0)
            rig.offer(0, sim.data)  # warm-up set (first use of each camera)
            rig.wait_idle(60.0)
            t0 = time.perf_counter()
            for k in range(1, n_sets + 1):
                _pose(sim, k)
                rig.offer(k * 1_000_000_000, sim.data)  # always due (the grid restarts)
                rig.wait_idle(60.0)
            wall = time.perf_counter() - t0
            s = rig.stats()
            rig.close()
            cams = s["per_camera"]
            if sink.n != (n_sets + 1) * len(cameras):  # + the warm-up set
                row["error"] = f"{sink.n} images for {n_sets + 1} sets"
            row.update(
                {
                    "renderer_startup_s": round(startup_s, 3),
                    "frame_sets": n_sets,
                    "frame_sets_per_s": round(n_sets / wall, 2),
                    "images_per_s": round(n_sets * len(cameras) / wall, 2),
                    "frame_set_ms": s["frame_set_ms"],
                    "render_ms_p50": {c: v["render_ms"]["p50"] for c, v in cams.items()},
                    "render_ms_p99": {c: v["render_ms"]["p99"] for c, v in cams.items()},
                    "encode_ms_p50": {c: v["encode_ms"]["p50"] for c, v in cams.items()},
                    "encode_ms_p99": {c: v["encode_ms"]["p99"] for c, v in cams.items()},
                    "jpeg_kb_mean": {c: v["jpeg_kb_mean"] for c, v in cams.items()},
                    "sent": sink.n,
                }
            )
            out.append(row)
    return out


def _control_phase(sim: Sim, rig: CameraRig | None, duration_s: float) -> dict[str, Any]:
    """A real-time 100 Hz loop on its own thread: physics + offer() per tick."""
    n_ticks = int(duration_s * 100)
    offer_ns = np.zeros(n_ticks)
    work_ns = np.zeros(n_ticks)
    late_ns = np.zeros(n_ticks)
    handed = np.zeros(n_ticks, dtype=bool)
    r = sim.robot
    q = r.q_home_rad.copy()
    arm = r.indices(["left_shoulder_pitch_joint", "right_shoulder_pitch_joint"])
    sim.reset()

    def loop() -> None:
        start = time.monotonic_ns()
        for k in range(n_ticks):
            t_tick = start + k * TICK_NS
            now = time.monotonic_ns()
            if now < t_tick:
                time.sleep((t_tick - now) / 1e9)
            late_ns[k] = time.monotonic_ns() - t_tick
            w0 = time.perf_counter_ns()
            q[arm] = r.q_home_rad[arm] - 0.4 * np.sin(2.0 * np.pi * 0.5 * k / 100.0)
            sim.set_command(q)
            sim.step(SUBSTEPS)
            w1 = time.perf_counter_ns()
            if rig is not None:
                handed[k] = rig.offer(t_tick, sim.data)
            offer_ns[k] = time.perf_counter_ns() - w1
            work_ns[k] = w1 - w0

    th = threading.Thread(target=loop, name="control")
    th.start()
    th.join()
    row: dict[str, Any] = {
        "ticks": n_ticks,
        "physics_ms": _pct(work_ns, 1e-6),
        "tick_lateness_ms": _pct(late_ns, 1e-6),
        "offer_us": _pct(offer_ns, 1e-3, 2),
    }
    if rig is not None and rig.rate_hz > 0:
        rig.wait_idle(10.0)
        s = rig.stats()
        row.update(
            {
                "offer_us_handing_over": _pct(offer_ns[handed], 1e-3, 2),
                "offer_us_other_ticks": _pct(offer_ns[~handed], 1e-3, 2),
                "slots": s["slots"],
                "handed_over": int(handed.sum()),
                "late": s["late"],
                "dropped_busy": s["dropped_busy"],
                "delivered_hz_per_camera": round(s["frame_sets"] / duration_s, 2),
                "frame_set_ms": s["frame_set_ms"],
                "render_ms_p50": {c: v["render_ms"]["p50"] for c, v in s["per_camera"].items()},
            }
        )
    return row


def offer_idle_cost(sim: Sim, n: int = 20_000) -> dict[str, float]:
    """ns per offer() on an otherwise idle rig: no frame due, and a rate-0 rig."""
    out = {}
    for label, rate_hz in (("not_due_ns", 0.001), ("rate_0_ns", 0.0)):
        rig = CameraRig(
            sim.model, RecordConfig(camera_rate_hz=rate_hz), _Counter(), cameras=("head",)
        )
        data = sim.data
        rig.start()
        rig.offer(0, data)  # the first slot; the next is 1000 s later
        rig.wait_idle(30.0)
        t0 = time.perf_counter_ns()
        for k in range(1, n + 1):
            rig.offer(k, data)
        out[label] = round((time.perf_counter_ns() - t0) / n, 1)
        rig.close()
    return out


def control(sim: Sim, duration_s: float) -> dict[str, Any]:
    off = CameraRig(sim.model, RecordConfig(camera_rate_hz=0.0), _Counter())
    out: dict[str, Any] = {
        "config": {"rate_hz": 15.0, "size": "320x240"},
        # cameras off: offer() returns at once
        "baseline": _control_phase(sim, off, duration_s),
    }
    for label, cameras in (("with_cameras", None), ("with_head_only", ("head",))):
        rig = CameraRig(sim.model, RecordConfig(), _Counter(), cameras=cameras)
        if not rig.start():
            out["error"] = rig.stats()["error"]
            return out
        try:
            out[label] = _control_phase(sim, rig, duration_s)
        finally:
            rig.close()
        out[label]["cameras"] = list(rig.cameras)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short run (< 30 s)")
    args = ap.parse_args()
    n_sets = 6 if args.quick else 40
    duration_s = 3.0 if args.quick else 20.0
    t0 = time.perf_counter()
    robot = load_robot("g1_dex")
    sim = Sim(robot)
    result: dict[str, Any] = {
        "benchmark": "cameras",
        "quick": args.quick,
        "machine": {
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "mujoco": mujoco.__version__,
            "gl": _gl_renderer(sim.model),
            "mujoco_gl": os.environ.get("MUJOCO_GL", ""),
        },
        "robot": robot.name,
        "mesh_faces": int(sim.model.nmeshface),
        "throughput": throughput(sim, n_sets),
        "offer_idle": offer_idle_cost(sim),
        "control": control(sim, duration_s),
    }
    sim.close()
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
