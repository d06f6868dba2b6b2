"""Task success over seeded layouts: the synthetic operator through the pipeline, offline.

    python benchmarks/task.py --robot g1_dex [--episodes 20] [--mode controller|hand] [--quick]

Each episode lays the scene out from its seed (robot.toml [task.layout]), lets it settle, and
the synthetic operator (mirrorlimb.synthetic.task) picks the object and places it on the target
with a controller (or a tracked hand), its frames going through the real codecs and pipeline
with no sockets (mirrorlimb.synthetic.offline). Success is the pipeline's TaskMonitor, judged
from the simulated object poses only. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from mirrorlimb import config
from mirrorlimb.control.pipeline import Pipeline
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.robots import load_robot
from mirrorlimb.synthetic.offline import run_task


def _stats(values: list[float]) -> dict[str, float] | None:
    if not values:
        return None
    a = np.asarray(values)
    return {
        "p50": round(float(np.percentile(a, 50)), 4),
        "p90": round(float(np.percentile(a, 90)), 4),
        "max": round(float(a.max()), 4),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="g1_dex")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--mode", choices=("controller", "hand"), default="controller")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="5 episodes")
    args = ap.parse_args()
    n = 5 if args.quick else args.episodes
    cfg = config.Config(robot=args.robot)
    robot = load_robot(args.robot, cfg.sim)
    pipeline = Pipeline(cfg, robot, InputHub())  # one pipeline, reset between episodes
    runs = []
    wall0 = time.perf_counter()
    for seed in range(args.first_seed, args.first_seed + n):
        runs.append(run_task(cfg, robot, seed, mode=args.mode, pipeline=pipeline))
    wall = time.perf_counter() - wall0
    ok = [r for r in runs if r.success]
    out = {
        "robot": args.robot,
        "mode": args.mode,
        "episodes": n,
        "successes": len(ok),
        "success_rate": round(len(ok) / n, 3),
        "time_to_success_s": _stats([float(r.outcome["time_to_success_s"]) for r in ok]),
        "grasp_slip_mm": _stats([1000.0 * r.slip_m for r in runs]),
        "lift_m": _stats([r.lifted_m for r in runs]),
        "sim_s": round(sum(r.sim_s for r in runs), 1),
        "wall_s": round(wall, 1),
        "speed_x_real_time": round(sum(r.sim_s for r in runs) / wall, 1),
        "failures": [
            {"seed": r.seed, "state": r.outcome["state"], "lifted_m": round(r.lifted_m, 3)}
            for r in runs
            if not r.success
        ],
    }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
