"""Recorder benchmark: prints ONE JSON object.

Three phases, all with a realistic message mix per 100 Hz control tick: 8 tick topics (/gate,
/target/left, /target/right, /ik, /command/joints, /state/joints, /tf, /metrics), raw hand input
(a hand-data JSON text of a 25-joint hand) at 90 Hz, and a 320x240 JPEG at 15 Hz.

- ``realtime``: a producer thread runs the tick at 100 Hz in real time, writes the mix and a fixed
  ~1 ms pure-Python "control work" per tick. Reports producer cost per write (us p50/p99/max), the
  longest single write (the producer stall) and how much the control work is slowed while the
  writer thread runs (p99/max of the work duration vs. a baseline with no recorder).
- ``throughput``: the same mix written as fast as possible into a large queue; messages/s and
  MB/s from the first write until stop() has finished the file.
- ``replay``: replay speed (x real time, no cameras) of the checked-in daemon episode
  (tests/data/demo_episode.mcap), replayed with ``--check``.

Usage: python benchmarks/record.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import simplejpeg

from mirrorlimb.config import RecordConfig
from mirrorlimb.episodes import topics as ms
from mirrorlimb.episodes.writer import Recorder

TICK_NS = 10_000_000  # 100 Hz
RAW_PERIOD_NS = 1_000_000_000 // 90
CAMERA_PERIOD_NS = 1_000_000_000 // 15


def _jpegs(n: int = 32) -> list[bytes]:
    """Distinct 320x240 JPEGs (a repeated image would compress away inside a chunk)."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:240, 0:320]
    out = []
    for k in range(n):
        img = np.stack([x * 0.7 + k, y * 0.9, (x + y) * 0.4], axis=-1)
        img += rng.normal(0.0, 6.0, img.shape)
        out.append(bytes(simplejpeg.encode_jpeg(np.clip(img, 0, 255).astype(np.uint8), 85)))
    return out


def _raw_hand_text() -> str:
    rng = np.random.default_rng(1)
    joints = [
        {
            "name": f"joint{k}",
            "position": [round(float(v), 3) for v in rng.normal(0, 0.3, 3)],
            "orientation": [0.0, 0.0, 0.0, 1.0],
        }
        for k in range(25)
    ]
    frame = {
        "timestamp": 1_765_000_000_000,
        "seq": 1,
        "data": [{"id": "h", "handedness": "right", "joints": joints}],
    }
    return json.dumps(frame)


def _tick_messages(t_ns: int, k: int) -> list[tuple[str, dict[str, Any]]]:
    """One tick's messages (built by the 'control stage', outside the measured write)."""
    q = [0.01 * k, -0.2, 0.3, 0.1, 0.0, 0.5, -0.1]
    return [
        (
            "/gate",
            {
                "arm": "left",
                "t_ns": t_ns,
                "execute": True,
                "reason": "executed",
                "phi": q,
                "fresh": True,
                "finite": True,
                "l1_disp_m": 0.002,
                "l1_rot_rad": 0.001,
                "l1_pass": True,
                "jump_pos_m": 0.002,
                "jump_pos_pass": True,
                "l3_theta_jump_rad": 0.01,
                "l3_pass": True,
                "l2_target_disp_m": 0.002,
                "l2_target_rot_rad": 0.001,
                "l2_phi_step_rad": 0.003,
                "l2_pass": True,
                "l4_phi_jump_rad": 0.003,
                "l4_pass": True,
                "anchored": False,
                "recovery_count": 0,
                "ramping": False,
                "ik_rejects": 0,
            },
        ),
        ("/target/left", ms.pose_in_frame(t_ns, "world", (0.3, 0.2, 1.0), (0, 0, 0, 1))),
        ("/target/right", ms.pose_in_frame(t_ns, "world", (0.3, -0.2, 1.0), (0, 0, 0, 1))),
        (
            "/ik",
            {
                "q": q * 4,
                "solve_time_ms": 0.4,
                "arms": {
                    arm: {
                        "converged": True,
                        "pos_err_m": 1e-5,
                        "rot_err_rad": 1e-4,
                        "iterations": 3,
                        "restarted": False,
                        "held": False,
                    }
                    for arm in ("left", "right")
                },
            },
        ),
        ("/command/joints", {"position": q * 4}),
        ("/state/joints", {"position": q * 4, "velocity": q * 4}),
        (
            "/tf",
            ms.frame_transforms(
                t_ns,
                [
                    ("world", "pelvis", (0, 0, 0.8), (0, 0, 0, 1)),
                    ("pelvis", "left_wrist", (0.3, 0.2, 0.2), (0, 0, 0, 1)),
                    ("pelvis", "right_wrist", (0.3, -0.2, 0.2), (0, 0, 0, 1)),
                ],
            ),
        ),
        ("/metrics", {"tick_duration_ms": 1.1, "input_to_command_ms": 12.0, "input_age_ms": 4}),
    ]


def _work(n: int) -> float:
    acc = 0.0
    for i in range(n):
        acc += i * 0.5
    return acc


def _calibrate_work(target_s: float = 0.001) -> int:
    n = 10_000
    t = time.perf_counter()
    _work(n)
    dt_s = time.perf_counter() - t
    return max(1000, int(n * target_s / max(dt_s, 1e-9)))


def _pct(values_ns: list[int], scale: float = 1e-3) -> dict[str, float]:
    a = np.asarray(values_ns, dtype=np.float64) * scale
    return {
        "p50": round(float(np.percentile(a, 50)), 2),
        "p99": round(float(np.percentile(a, 99)), 2),
        "max": round(float(a.max()), 2),
    }


class _NoopSink:
    """The baseline's stand-in for the recorder: same calls, no work (shows OS jitter)."""

    def write(self, topic: str, log_time_ns: int, message: Any) -> bool:
        return True

    def write_raw(self, source: str, recv_ns: int, payload: bytes | str) -> bool:
        return True

    def write_image(self, camera: str, log_time_ns: int, jpeg: bytes, frame_id: str) -> bool:
        return True


def _realtime(
    rec: Recorder | _NoopSink, duration_s: float, jpeg: list[bytes], raw: str, work_n: int
) -> dict[str, Any]:
    write_ns: list[int] = []
    work_ns: list[int] = []
    tick_write_ns: list[int] = []
    n_ticks = int(duration_s * 100)
    t0 = time.monotonic_ns()
    next_raw = t0
    next_cam = t0
    pc = time.perf_counter_ns
    for k in range(n_ticks):
        t_ns = t0 + k * TICK_NS
        now = time.monotonic_ns()
        if t_ns > now:
            time.sleep((t_ns - now) / 1e9)
        w0 = pc()
        _work(work_n)
        work_ns.append(pc() - w0)
        msgs = _tick_messages(t_ns, k)
        tick_total = 0
        while next_raw <= t_ns:
            a = pc()
            rec.write_raw("socketio:hand-data", next_raw, raw)
            d = pc() - a
            write_ns.append(d)
            tick_total += d
            next_raw += RAW_PERIOD_NS
        for topic, msg in msgs:
            a = pc()
            rec.write(topic, t_ns, msg)
            d = pc() - a
            write_ns.append(d)
            tick_total += d
        if next_cam <= t_ns:
            a = pc()
            rec.write_image("head", t_ns, jpeg[k % len(jpeg)], "head_camera")
            d = pc() - a
            write_ns.append(d)
            tick_total += d
            next_cam += CAMERA_PERIOD_NS
        tick_write_ns.append(tick_total)
    return {
        "ticks": n_ticks,
        "control_work_us": _pct(work_ns),
        "writes": len(write_ns),
        "write_us": _pct(write_ns),
        "writes_over_1ms": sum(1 for d in write_ns if d > 1_000_000),
        "per_tick_recorder_us": _pct(tick_write_ns),
        "longest_producer_stall_ms": round(max(write_ns) / 1e6, 3),
    }


def _throughput(rec: Recorder, n_ticks: int, jpeg: list[bytes], raw: str) -> dict[str, Any]:
    ticks = [_tick_messages(k * TICK_NS, k) for k in range(200)]
    n = 0
    t_start = time.perf_counter()
    path = rec.start()
    next_raw = 0
    next_cam = 0
    for k in range(n_ticks):
        t_ns = k * TICK_NS
        while next_raw <= t_ns:
            rec.write_raw("socketio:hand-data", next_raw, raw)
            next_raw += RAW_PERIOD_NS
            n += 1
        for topic, msg in ticks[k % 200]:
            rec.write(topic, t_ns, msg)
            n += 1
        if next_cam <= t_ns:
            rec.write_image("head", t_ns, jpeg[k % len(jpeg)], "head_camera")
            next_cam += CAMERA_PERIOD_NS
            n += 1
    t_produced = time.perf_counter()
    rec.stop()
    elapsed = time.perf_counter() - t_start
    st = rec.stats()
    size = Path(path).stat().st_size
    return {
        "messages": st["messages_written"],
        "dropped": st["dropped"],
        "seconds": round(elapsed, 3),
        "producer_seconds": round(t_produced - t_start, 3),
        "messages_per_s": round(st["messages_written"] / elapsed),
        "file_MB_per_s": round(size / elapsed / 1e6, 2),
        "file_MB": round(size / 1e6, 2),
        "episode_s_per_wall_s": round(n_ticks / 100 / elapsed, 1),
        "chunks": st["chunks"],
    }


def _replay() -> dict[str, Any]:
    """Replay speed (x real time, no cameras) of the checked-in daemon episode, with --check."""
    from mirrorlimb.episodes.replay import replay

    path = Path(__file__).resolve().parents[1] / "tests" / "data" / "demo_episode.mcap"
    best = None
    for _ in range(2):  # best of two: the first pass also warms caches
        r = replay(path, check=True)
        if best is None or r.wall_s < best.wall_s:
            best = r
    assert best is not None
    return {
        "episode": path.name,
        "ticks": best.ticks,
        "episode_s": round(best.sim_duration_s, 3),
        "wall_s": round(best.wall_s, 3),
        "speed_x_real_time": round(best.speed_x, 1),
        "check_ok": best.ok,
        "target_x": 20,
    }


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="short run for development")
    ap.add_argument(
        "--switch-interval-ms",
        type=float,
        default=None,
        help="set sys.setswitchinterval (the GIL hand-over bound; Python's default is 5 ms)",
    )
    args = ap.parse_args()
    if args.switch_interval_ms is not None:
        sys.setswitchinterval(args.switch_interval_ms / 1e3)
    duration_s = 2.0 if args.quick else 10.0
    n_ticks = 1000 if args.quick else 6000
    jpeg = _jpegs()
    raw = _raw_hand_text()
    work_n = _calibrate_work()
    with tempfile.TemporaryDirectory() as d:
        baseline = _realtime(_NoopSink(), duration_s, jpeg, raw, work_n)
        cfg = RecordConfig(dir=d)
        rec = Recorder(cfg, robot="bench", config_text="", version="bench")
        path = rec.start()
        live = _realtime(rec, duration_s, jpeg, raw, work_n)
        rec.stop()
        live_stats = rec.stats()
        live["dropped"] = live_stats["dropped"]
        live["max_queue_depth"] = live_stats["max_queue_depth"]
        live["file_MB_per_episode_min"] = round(
            Path(path).stat().st_size / 1e6 * 60 / duration_s, 2
        )
        big = Recorder(
            RecordConfig(dir=d, queue_size=1_000_000),
            robot="bench",
            config_text="",
            version="bench",
        )
        thr = _throughput(big, n_ticks, jpeg, raw)
        replay = _replay()
    result = {
        "benchmark": "record",
        "quick": args.quick,
        "python": platform.python_version(),
        "gil_switch_interval_ms": sys.getswitchinterval() * 1e3,
        "mix": {
            "tick_hz": 100,
            "tick_topics": 8,
            "raw_input_hz": 90,
            "raw_input_bytes": len(raw),
            "camera_hz": 15,
            "jpeg_bytes": round(sum(map(len, jpeg)) / len(jpeg)),
            "compression": cfg.compression,
            "chunk_bytes": cfg.chunk_bytes,
            "chunk_max_age_s": cfg.chunk_max_age_s,
        },
        "realtime": live,
        "baseline_no_recorder": baseline,
        "throughput": thr,
        "replay": replay,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
