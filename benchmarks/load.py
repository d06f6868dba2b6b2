"""Robot load, physics and render timings; prints one JSON object.

    python benchmarks/load.py [--quick]

For each robot: Pinocchio model build; MuJoCo compile with full meshes, with decimated meshes
from a cold cache (simplification included; skipped with --quick) and from a warm cache;
physics steps per second holding home and while tracking a moving command; offscreen render
frames per second at 320x240 from one camera (needs EGL or OSMesa).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from mirrorlimb.config import SimConfig
from mirrorlimb.robots import load_robot, robot_names
from mirrorlimb.sim.mjcf import build_mjmodel
from mirrorlimb.sim.simulation import Sim


def _measure_build(name: str, cfg: SimConfig) -> dict[str, Any]:
    t0 = time.perf_counter()
    robot = load_robot(name, cfg)
    t1 = time.perf_counter()
    model = build_mjmodel(robot)
    t2 = time.perf_counter()
    return {"pin_s": t1 - t0, "mj_s": t2 - t1, "stats": robot.mesh_stats, "faces": model.nmeshface}


def _build_s(name: str, cfg: SimConfig) -> tuple[float, float, dict[str, int], int]:
    """Build in a fresh process: MuJoCo caches processed meshes within a process."""
    fields = json.dumps(dataclasses.asdict(cfg))
    proc = subprocess.run(
        [sys.executable, __file__, "--measure-build", name, fields],
        check=True,
        capture_output=True,
        text=True,
    )
    r = json.loads(proc.stdout)
    return float(r["pin_s"]), float(r["mj_s"]), dict(r["stats"]), int(r["faces"])


def bench_robot(name: str, quick: bool) -> dict[str, Any]:
    out: dict[str, Any] = {}
    pin_s, full_s, _, full_faces = _build_s(name, SimConfig(decimate_meshes=False))
    out["pinocchio_build_s"] = round(pin_s, 4)
    out["mujoco_compile_full_meshes_s"] = round(full_s, 3)
    out["mesh_faces_full"] = full_faces
    faces = SimConfig().decimate_faces
    if not quick:
        with tempfile.TemporaryDirectory() as tmp:
            cold = SimConfig(mesh_cache_dir=tmp)
            _, cold_s, stats, _ = _build_s(name, cold)
            out["mujoco_compile_decimated_cold_cache_s"] = round(cold_s, 3)
            out["meshes_simplified_cold"] = stats["misses"]
            _, warm_s, stats, dec_faces = _build_s(name, cold)
    else:
        _build_s(name, SimConfig())  # make sure the per-user cache is warm
        _, warm_s, stats, dec_faces = _build_s(name, SimConfig())
    out["mujoco_compile_decimated_warm_cache_s"] = round(warm_s, 3)
    out["mesh_cache_hits_warm"] = stats["hits"]
    out["mesh_faces_decimated"] = dec_faces
    out["decimate_faces"] = faces

    robot = load_robot(name)
    sim = Sim(robot)
    n_steps = 2000 if quick else 20000
    t0 = time.perf_counter()
    sim.step(n_steps)
    out["steps_per_s_hold"] = round(n_steps / (time.perf_counter() - t0))
    sim.reset()
    amp = 0.1 * (robot.q_upper_rad - robot.q_lower_rad)
    cmd = np.empty_like(robot.q_home_rad)
    ticks = n_steps // 10
    t0 = time.perf_counter()
    for k in range(ticks):  # a new command every 10 physics steps (20 ms at dt 2 ms)
        np.multiply(amp, np.sin(2 * np.pi * 0.5 * k * 0.02), out=cmd)
        cmd += robot.q_home_rad
        sim.set_command(cmd)
        sim.step(10)
    out["steps_per_s_tracking"] = round(ticks * 10 / (time.perf_counter() - t0))
    out["physics_dt_s"] = robot.physics_dt_s
    cam = sim.camera_names[0]
    try:
        sim.render(cam, 320, 240)
        frames = 10 if quick else 60
        t0 = time.perf_counter()
        for _ in range(frames):
            sim.step(10)
            sim.render(cam, 320, 240)
        out["render_fps_320x240"] = round(frames / (time.perf_counter() - t0), 1)
        out["render_camera"] = cam
    except Exception as exc:  # no EGL/OSMesa on this machine
        out["render_error"] = str(exc)[:200]
    sim.close()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer steps, skip the cold cache")
    parser.add_argument("--robot", action="append", help="robot(s) to measure (default: all)")
    parser.add_argument(
        "--measure-build", nargs=2, metavar=("ROBOT", "SIMCONFIG_JSON"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(argv)
    if args.measure_build:
        name, fields = args.measure_build
        print(json.dumps(_measure_build(name, SimConfig(**json.loads(fields)))))
        return 0
    names = args.robot or robot_names()
    result = {
        "benchmark": "load",
        "quick": bool(args.quick),
        "python": sys.version.split()[0],
        "machine": platform.machine(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "robots": {name: bench_robot(name, args.quick) for name in names},
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
