"""Replay benchmark: speed of ``mirrorlimb replay`` and where a tick's time goes; prints ONE JSON.

    python benchmarks/replay.py [--quick]

1. Records a fresh demo episode (``mirrorlimb.commands.demo.run_demo``: real daemon, synthetic
   operator; controller phase, plus the tracked-hand phase unless ``--quick``) into a temporary
   directory.
2. Replays it with ``--check`` semantics (``replay(..., check=True)``, must stay exact) and
   reports ``speed_x_real_time`` (recorded duration / replay wall time, file reading and input
   decoding included), the best of ``REPEATS`` runs.
3. Per-stage tick cost during replay, from ``Pipeline.info.stage_ns``: p50 / p99 / mean per stage
   (us), ``tick_excl_physics`` (every stage but physics) and the whole tick.
4. The physics ceiling: the same number of MuJoCo steps per tick with nothing else, the robot
   resting at home (``physics_only_x_real_time``), and from the physics stage of the replay
   itself (``replay_physics_only_x_real_time``: moving arms and hands cost more): the fastest
   a replay could ever be. ``outside_tick_us_per_tick`` is the replay's own work per tick
   (reading the file, decoding the input, the check).
5. Decoding cost per input frame, us: a two-controller WebXR handle frame and a two-hand WebXR
   hand frame (25 joints each), JSON parse, schema validation and the robot-frame conversion
   separately; and a UDP hand packet (``decode_packet``, live with its tag check and as replay
   decodes it).
"""

from __future__ import annotations

import argparse
import asyncio
import copy
import json
import tempfile
import time
import timeit
from collections.abc import Callable
from typing import Any

import numpy as np

from mirrorlimb import config
from mirrorlimb.commands.demo import run_demo
from mirrorlimb.control.pipeline import STAGES, TickInfo
from mirrorlimb.episodes.reader import read_metadata
from mirrorlimb.episodes.replay import replay
from mirrorlimb.robots import load_robot
from mirrorlimb.sim.simulation import Sim
from mirrorlimb.wire import frames, schema
from mirrorlimb.wire.hand_packet import ALL_VALID, decode_packet, derive_key, encode_mirrorlimb

REPEATS = 3
TARGET_SPEED_X = 20.0


def _handle_frame_payload() -> dict[str, Any]:
    def handle(side: str, x: float) -> dict[str, Any]:
        return {
            "id": side,
            "handedness": side,
            "profiles": ["pico-4", "generic-trigger-squeeze-thumbstick"],
            "buttons": [
                {"pressed": False, "touched": True, "value": 0.25},
                {"pressed": True, "touched": True, "value": 1.0},
                {"pressed": False, "touched": False, "value": 0},
                {"pressed": False, "touched": False, "value": 0},
                {"pressed": False, "touched": False, "value": 0},
                {"pressed": False, "touched": False, "value": 0},
            ],
            "axes": [0.0, 0.0, 0.12, -0.5],
            "pose": {"position": [x, 1.213, -0.305], "orientation": [0.013, 0.0, 0.052, 0.999]},
            "targetRayPose": {
                "position": [x, 1.2, -0.3],
                "orientation": [0.0, 0.707, 0.0, 0.707],
            },
        }

    return {
        "timestamp": 1765630000123,
        "seq": 7,
        "data": [handle("left", -0.2), handle("right", 0.2)],
    }


def _hand_frame_payload() -> dict[str, Any]:
    def hand(side: str, x: float) -> dict[str, Any]:
        joints = [
            {
                "name": n,
                "position": [round(x + 0.01 * i, 3), 1.0, -0.3],
                "orientation": [0.0, 0.383, 0.0, 0.924],
            }
            for i, n in enumerate(schema.WEBXR_JOINT_NAMES)
        ]
        return {
            "id": side,
            "handedness": side,
            "pose": {"position": [x, 1.0, -0.3], "orientation": [0.0, 0.383, 0.0, 0.924]},
            "joints": joints,
        }

    return {"timestamp": 1765630000123, "seq": 3, "data": [hand("left", -0.2), hand("right", 0.2)]}


def _us(fn: Callable[[], object], number: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def decode_costs(quick: bool) -> dict[str, float]:
    """us per frame: parse / validate / convert for both WebXR frame kinds, UDP packet decode."""
    n = 200 if quick else 1000
    handle_obj = _handle_frame_payload()
    hand_obj = _hand_frame_payload()
    handle_text = json.dumps(handle_obj)
    hand_text = json.dumps(hand_obj)
    handle_frame = schema.decode_handle_frame(handle_obj)
    hand_frame = schema.decode_hand_frame(hand_obj)
    out = {
        "handle_frame_parse_us": _us(lambda: schema.parse_json(handle_text), n),
        "handle_frame_validate_us": _us(lambda: schema.decode_handle_frame(handle_obj), n),
        "handle_frame_to_robot_us": _us(
            lambda: frames.handle_frame_webxr_to_robot(handle_frame), n
        ),
        "hand_frame_parse_us": _us(lambda: schema.parse_json(hand_text), n),
        "hand_frame_validate_us": _us(lambda: schema.decode_hand_frame(hand_obj), n),
        "hand_frame_to_robot_us": _us(lambda: frames.hand_frame_webxr_to_robot(hand_frame), n),
    }
    # the reference (field-by-field) validation, for comparison
    slow_handle = copy.deepcopy(handle_obj)
    slow_hand = copy.deepcopy(hand_obj)
    out["handle_frame_validate_checked_path_us"] = _us(
        lambda: schema._checked_handle_frame(slow_handle), max(n // 5, 20)
    )
    out["hand_frame_validate_checked_path_us"] = _us(
        lambda: schema._checked_hand_frame(slow_hand), max(n // 10, 10)
    )
    out["handle_frame_total_us"] = (
        out["handle_frame_parse_us"]
        + out["handle_frame_validate_us"]
        + out["handle_frame_to_robot_us"]
    )
    out["hand_frame_total_us"] = (
        out["hand_frame_parse_us"] + out["hand_frame_validate_us"] + out["hand_frame_to_robot_us"]
    )
    key = derive_key("benchmark")
    positions = np.tile(np.array([0.1, 1.0, 0.3]), (26, 1)) + np.linspace(0, 0.1, 26)[:, None]
    quats = np.tile(np.array([0.0, 0.383, 0.0, 0.924]) / np.linalg.norm([0.383, 0.924]), (26, 1))
    packet = encode_mirrorlimb(0, 1, 1, positions, quats, ALL_VALID, key)
    out["udp_hand_packet_us"] = _us(lambda: decode_packet(packet, key, False), n)
    out["udp_hand_packet_replay_us"] = _us(
        lambda: decode_packet(packet, None, False, verify_tag=False), n
    )
    return {k: round(v, 1) for k, v in out.items()}


def _stats_us(values: list[int]) -> dict[str, float]:
    arr = np.asarray(values, dtype=np.float64) / 1e3
    return {
        "p50": round(float(np.percentile(arr, 50)), 1),
        "p99": round(float(np.percentile(arr, 99)), 1),
        "mean": round(float(arr.mean()), 1),
    }


def physics_ceiling(path: str, ticks: int) -> dict[str, float]:
    """Physics alone: ``ticks`` ticks of the pipeline's substeps on the episode's robot."""
    meta = read_metadata(path)
    import tomllib

    cfg = config.from_dict(tomllib.loads(meta["config"]))
    robot = load_robot(meta.get("robot", cfg.robot), cfg.sim)
    sim = Sim(robot)
    period_s = 1.0 / cfg.control.rate_hz
    n_sub = max(1, round(period_s / robot.physics_dt_s))
    sim.reset(robot.q_home_rad)
    sim.set_command(robot.q_home_rad)
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(ticks):
            sim.step(n_sub)
        best = min(best, time.perf_counter() - t0)
    sim.close()
    per_tick_us = best / ticks * 1e6
    return {
        "substeps_per_tick": n_sub,
        "physics_us_per_tick": round(per_tick_us, 1),
        "physics_steps_per_s": round(ticks * n_sub / best),
        "physics_only_x_real_time": round(period_s * 1e6 / per_tick_us, 1),
        "budget_us_per_tick_at_target": round(period_s * 1e6 / TARGET_SPEED_X, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="controller phase only, fewer repeats")
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="mirrorlimb-bench-replay-") as tmp:
        cfg = config.load(
            None,
            {
                "server.host": "127.0.0.1",
                "server.port": 0,
                "udp.host": "127.0.0.1",
                "udp.port": 0,
                "record.dir": tmp,
            },
        )
        summary = asyncio.run(run_demo(cfg, hands=not args.quick))
        episode = summary["episode"]
        if episode is None:
            raise SystemExit("the demo recorded no episode")

        runs = []
        for _ in range(1 if args.quick else REPEATS):
            stage_ns: dict[str, list[int]] = {s: [] for s in STAGES}

            def on_tick(info: TickInfo, into: dict[str, list[int]] = stage_ns) -> None:
                for s in STAGES:
                    into[s].append(info.stage_ns[s])

            result = replay(episode, check=True, on_tick=on_tick)
            if not result.ok:
                raise SystemExit(f"replay check failed: {result.to_dict()}")
            runs.append((result, stage_ns))
        best, best_stages = min(runs, key=lambda r: r[0].wall_s)
        totals = [sum(v) for v in zip(*best_stages.values(), strict=True)]
        excl = [t - p for t, p in zip(totals, best_stages["physics"], strict=True)]
        stages = {s: _stats_us(v) for s, v in best_stages.items()}
        stages["tick_excl_physics"] = _stats_us(excl)
        stages["tick"] = _stats_us(totals)
        period_us = 1e6 / cfg.control.rate_hz
        physics = physics_ceiling(episode, best.ticks)
        physics["replay_physics_mean_us"] = stages["physics"]["mean"]
        physics["replay_physics_only_x_real_time"] = round(period_us / stages["physics"]["mean"], 1)
        outside_us = best.wall_s / best.ticks * 1e6 - stages["tick"]["mean"]
        out: dict[str, Any] = {
            "benchmark": "replay",
            "quick": args.quick,
            "robot": best.robot,
            "episode_s": round(best.sim_duration_s, 2),
            "ticks": best.ticks,
            "raw_payloads": best.raw_payloads,
            "replay_wall_s": round(best.wall_s, 3),
            "speed_x_real_time": round(best.speed_x, 1),
            "speed_x_runs": [round(r.speed_x, 1) for r, _ in runs],
            "check_passed": all(r.ok for r, _ in runs),
            "wall_us_per_tick": round(best.wall_s / best.ticks * 1e6, 1),
            "outside_tick_us_per_tick": round(outside_us, 1),
            "stage_us": stages,
            "physics": physics,
            "decode_us": decode_costs(args.quick),
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
