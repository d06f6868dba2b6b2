"""Working volume around the home posture: reach along the six axes and over a grid of a cube.

Usage: python benchmarks/workspace.py --robot g1_dex [--step 0.02] [--grid 5] [--half 0.15]
       [--max 0.5] [--rest left=-0.35,0.1,0,0.3,0,0.35,0] [--layout]   (prints one JSON object)

For each arm, from the home posture (the arms' rest_q_rad, or ``--rest`` to try another one) and
at the home wrist orientation: how far the wrist (the arm's ee_frame) moves along +x, -x, +y, -y,
+z, -z (robot frame: +X forward, +Y left, +Z up) in multiples of ``--step`` before a waypoint
fails, and which of the ``--grid``^3 points of a cube of half edge ``--half`` around home are
reachable. Reachable = the target walked there from home in 5 mm steps, the project's ArmIK
(default IkConfig, restarts included) converging to 1 mm / 1 deg at every step, inside the joint
limits, no joint jumping more than the gate's 30 deg, no robot-robot contact in the MuJoCo model
(the other arm at home): see mirrorlimb.control.workspace. ``--layout`` also checks the robot's
task layout (robot.toml [task]) and adds the report. ``stop`` names what
ended each axis walk (``ik``, ``jump``, ``collision a|b``, or ``max`` when ``--max`` was
reached).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from mirrorlimb.control.workspace import AXES, WorkspaceProbe, check_layout_ranges
from mirrorlimb.robots import load_robot, robot_names


def _rest(items: list[str]) -> dict[str, list[float]]:
    out: dict[str, list[float]] = {}
    for item in items:
        side, _, values = item.partition("=")
        out[side] = [float(v) for v in values.split(",")]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", required=True, choices=robot_names())
    ap.add_argument("--step", type=float, default=0.02, help="reach resolution, m")
    ap.add_argument("--grid", type=int, default=5, help="grid points per axis")
    ap.add_argument("--half", type=float, default=0.0, help="grid half edge, m (0: per robot)")
    ap.add_argument("--max", type=float, default=0.5, help="longest axis walk, m")
    ap.add_argument("--rest", action="append", default=[], help="SIDE=q1,...,q7 (rad)")
    ap.add_argument(
        "--layout", action="store_true", help="check the task layout ranges of robot.toml"
    )
    args = ap.parse_args()

    t0 = time.perf_counter()
    robot = load_robot(args.robot)
    probe = WorkspaceProbe(robot, rest_q_rad=_rest(args.rest))
    half = args.half or (0.25 if args.robot == "panda" else 0.15)
    out: dict[str, Any] = {
        "robot": args.robot,
        "step_m": args.step,
        "grid_half_m": half,
        "walk_step_m": probe.walk_step_m,
        "converged_pos_m": probe.pos_tol_m,
        "converged_rot_deg": math.degrees(probe.rot_tol_rad),
        "max_joint_jump_rad": probe.max_jump_rad,
        "arms": {},
    }
    for arm in robot.arms:
        side = arm.name
        pos, quat = probe.home_pose(side)
        reach: dict[str, float] = {}
        stop: dict[str, str] = {}
        for key, u in AXES.items():
            res = probe.walk(side, pos + args.max * np.asarray(u))
            reach[key] = round(args.step * math.floor((res.travelled_m + 1e-9) / args.step), 4)
            stop[key] = res.reason or "max"
        g = probe.grid(side, half, args.grid)
        out["arms"][side] = {
            "reach_m": reach,
            "stop": stop,
            "grid": {
                "points": g.points,
                "reachable": g.reachable,
                "fraction": round(g.fraction, 4),
            },
            "home": {
                "q_rad": [round(float(v), 4) for v in probe.arm_q_rad(probe.q_home_rad, side)],
                "pos_m": [round(float(v), 4) for v in pos],
                "quat_xyzw": [round(float(v), 4) for v in quat],
            },
        }
    if args.layout:
        task = robot.definition.task
        if task is None:
            raise SystemExit(f"robot {robot.name} has no [task] in its robot.toml")
        out["layout"] = check_layout_ranges(robot, task).as_dict()
    out["elapsed_s"] = round(time.perf_counter() - t0, 2)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
