"""Hand retargeting benchmark: time per hand and fingertip error against a ground truth.

Ground truth: smooth random trajectories of the robot hand's own joints (sinusoids inside the
limits, 90 Hz); each frame the robot fingertips are turned into a 26-joint human hand (scaled by
1/scale, moving wrist) with ``retarget.synthesize_human_hand``; the retargeter, warm started
frame to frame, must put the robot tips back where the ground-truth pose had them. Also: cold
starts on fresh random poses, the synthetic_hand presets (a human-proportioned hand, no
ground truth: tip error is to the scaled human targets), and ``human_hands``: a 60 Hz stream of
blended synthetic_hand presets (``cycling_script``) with default settings, each step warm
started from the previous result as the control tick does (cost and iterations on targets the
three-finger hand cannot reach).

Usage: ``python benchmarks/retarget.py [--quick] [--robot g1_dex]``. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from typing import Any

import numpy as np

from mirrorlimb.config import RetargetConfig
from mirrorlimb.control.retarget import DexRetargeter, synthesize_human_hand
from mirrorlimb.geometry import xyzw_from_rotvec
from mirrorlimb.robots import load_robot
from mirrorlimb.synthetic import hand as synthetic_hand
from mirrorlimb.wire.hand_topology import INDEX_TIP, THUMB_TIP

RATE_HZ = 90.0
SCALE = 1.1


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def trajectory(
    rt: DexRetargeter, n: int, rng: np.random.Generator
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(q_true, positions, orientations) per frame of a smooth hand and wrist motion."""
    mid = 0.5 * (rt.lower_rad + rt.upper_rad)
    amp = 0.5 * 0.95 * (rt.upper_rad - rt.lower_rad)
    freq = rng.uniform(0.2, 1.0, mid.size)
    phase = rng.uniform(0.0, 2 * np.pi, mid.size)
    out = []
    for k in range(n):
        t = k / RATE_HZ
        q = mid + amp * np.sin(2 * np.pi * freq * t + phase)
        wrist_pos = np.array([0.35, 0.0, 1.0]) + 0.15 * np.sin([0.5 * t, 0.7 * t, 0.3 * t])
        wrist_quat = xyzw_from_rotvec(np.array([0.8 * np.sin(0.4 * t), 0.5, 1.2 * np.sin(0.2 * t)]))
        out.append((q, *synthesize_human_hand(rt, q, SCALE, wrist_pos, wrist_quat)))
    return out


def tip_err_m(rt: DexRetargeter, q: np.ndarray, q_true: np.ndarray) -> float:
    d = rt.tip_positions_wrist_m(q) - rt.tip_positions_wrist_m(q_true)
    return float(np.linalg.norm(d, axis=1).max())


def run_tracking(rt: DexRetargeter, frames: list[Any], repeats: int) -> dict[str, Any]:
    """Warm-started pass(es) over ``frames``; the same deterministic work each pass.

    ``us_*`` come from the first pass; ``us_*_best_of_n`` take each frame's fastest pass,
    which removes most preemption noise on a shared machine.
    """
    passes = []
    for _ in range(repeats):
        rt.reset()
        times_us, errs, iters = [], [], []
        for q_true, pos, quat in frames:
            t0 = time.perf_counter_ns()
            res = rt.step(pos, quat)
            times_us.append((time.perf_counter_ns() - t0) / 1e3)
            errs.append(tip_err_m(rt, res.q_rad, q_true))
            iters.append(res.iterations)
        passes.append(times_us)
    best = np.min(np.asarray(passes), axis=0).tolist()
    first = passes[0]
    return {
        "us_p50": round(pct(first, 50), 1),
        "us_p99": round(pct(first, 99), 1),
        "us_max": round(max(first), 1),
        f"us_p50_best_of_{repeats}": round(pct(best, 50), 1),
        f"us_p99_best_of_{repeats}": round(pct(best, 99), 1),
        "tip_err_mm_p50": round(pct(errs, 50) * 1e3, 4),
        "tip_err_mm_p95": round(pct(errs, 95) * 1e3, 4),
        "tip_err_mm_max": round(max(errs) * 1e3, 3),
        "iterations_mean": round(float(np.mean(iters)), 2),
        "iterations_max": int(max(iters)),
        "restarts": rt.restart_count,
    }


def run_cold(rt: DexRetargeter, n: int, rng: np.random.Generator) -> dict[str, Any]:
    times_us, errs = [], []
    for _ in range(n):
        q_true = rng.uniform(rt.lower_rad, rt.upper_rad)
        pos, quat = synthesize_human_hand(
            rt, q_true, SCALE, rng.uniform(-0.3, 0.3, 3), xyzw_from_rotvec(rng.normal(size=3))
        )
        rt.reset()
        t0 = time.perf_counter_ns()
        res = rt.step(pos, quat)
        times_us.append((time.perf_counter_ns() - t0) / 1e3)
        errs.append(tip_err_m(rt, res.q_rad, q_true))
    e = np.asarray(errs)
    return {
        "frames": n,
        "us_p50": round(pct(times_us, 50), 1),
        "us_p99": round(pct(times_us, 99), 1),
        "tip_err_mm_p50": round(float(np.median(e)) * 1e3, 4),
        "tip_err_mm_p95": round(pct(errs, 95) * 1e3, 3),
        "within_1mm": round(float(np.mean(e < 1e-3)), 3),
    }


def run_presets(rt: DexRetargeter, side: str, n: int) -> dict[str, Any]:
    """Cycle the synthetic human hand through its presets (wrist swaying), warm started."""
    script = synthetic_hand.cycling_script(period_s=1.0, sides=(side,))
    open_pos, _ = synthetic_hand.hand_joints(side, synthetic_hand.PRESETS["open"])
    scale = rt.calibrate(open_pos)
    rt.reset()
    times_us, errs = [], []
    for k in range(n):
        shape, wpos, wquat = script(k / RATE_HZ)[side]
        pos, quat = synthetic_hand.hand_joints(side, shape, wpos, wquat)
        t0 = time.perf_counter_ns()
        res = rt.step(pos, quat)
        times_us.append((time.perf_counter_ns() - t0) / 1e3)
        errs.append(res.tip_err_m)
    per_preset = {}
    for name, shape in synthetic_hand.PRESETS.items():
        pos, quat = synthetic_hand.hand_joints(side, shape)
        for _ in range(5):
            res = rt.step(pos, quat)
        tips = rt.tip_positions_wrist_m(res.q_rad)
        per_preset[name] = {
            "tip_err_mm": round(res.tip_err_m * 1e3, 1),
            "human_thumb_index_mm": round(
                float(np.linalg.norm(pos[THUMB_TIP] - pos[INDEX_TIP])) * 1e3, 1
            ),
            "robot_thumb_index_mm": round(float(np.linalg.norm(tips[0] - tips[1])) * 1e3, 1),
            "pinch": round(res.pinch, 2),
        }
    return {
        "calibrated_scale": round(scale, 4),
        "frames": n,
        "us_p50": round(pct(times_us, 50), 1),
        "us_p99": round(pct(times_us, 99), 1),
        "target_err_mm_p50": round(pct(errs, 50) * 1e3, 1),
        "target_err_mm_p95": round(pct(errs, 95) * 1e3, 1),
        "presets": per_preset,
    }


HUMAN_RATE_HZ = 60.0  # the hand stream's rate (UDP senders, synthetic_hand.SyntheticHandSender)


def human_stream(side: str, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` frames at 60 Hz of synthetic_hand.cycling_script (blended presets, wrist swaying)."""
    script = synthetic_hand.cycling_script(sides=(side,))
    out = []
    for k in range(n):
        shape, wpos, wquat = script(k / HUMAN_RATE_HZ)[side]
        out.append(synthetic_hand.hand_joints(side, shape, wpos, wquat))
    return out


def run_human_hands(
    rt: DexRetargeter, frames: list[tuple[np.ndarray, np.ndarray]], repeats: int
) -> dict[str, Any]:
    """A human-proportioned hand as the live daemon sees it: default settings, nominal scale,
    each step warm started from the previous result (as ``Pipeline`` passes ``q_des``).

    The targets are out of the Dex3's reach by centimetres, so ``target_err_mm`` (robot tip to
    scaled human tip) stays large; what matters is the cost and that the pose does not change.
    ``us_*`` from the first pass; ``*_best_of_n`` per frame over identical passes.
    """
    passes, errs, iters, pinch = [], [], [], []
    restarts = 0
    for rep in range(repeats):
        rt.reset()
        rt.restart_count = 0
        q: np.ndarray | None = None
        times_us = []
        for pos, quat in frames:
            t0 = time.perf_counter_ns()
            res = rt.step(pos, quat, q)
            times_us.append((time.perf_counter_ns() - t0) / 1e3)
            q = res.q_rad
            if rep == 0:
                errs.append(res.tip_err_m)
                iters.append(res.iterations)
                pinch.append(res.pinch)
        if rep == 0:
            restarts = rt.restart_count
        passes.append(times_us)
    first = passes[0]
    best = np.min(np.asarray(passes), axis=0).tolist()
    steady = first[int(HUMAN_RATE_HZ) :]  # after the first second (engage, restarts)
    return {
        "frames": len(frames),
        "rate_hz": HUMAN_RATE_HZ,
        "us_p50": round(pct(first, 50), 1),
        "us_p99": round(pct(first, 99), 1),
        "us_max": round(max(first), 1),
        f"us_p50_best_of_{repeats}": round(pct(best, 50), 1),
        f"us_p99_best_of_{repeats}": round(pct(best, 99), 1),
        "us_p99_after_first_s": round(pct(steady, 99), 1),
        "target_err_mm_p50": round(pct(errs, 50) * 1e3, 2),
        "target_err_mm_max": round(max(errs) * 1e3, 2),
        "iterations_mean": round(float(np.mean(iters)), 2),
        "iterations_p99": round(pct(iters, 99), 1),
        "iterations_max": int(max(iters)),
        "pinch_frames": int(np.count_nonzero(np.asarray(pinch) > 0.0)),
        "restarts": restarts,
    }


def dex_retargeting_status() -> dict[str, Any]:
    try:
        import dex_retargeting  # type: ignore[import-not-found]  # noqa: F401
    except ImportError as exc:
        return {"available": False, "skipped": f"not importable ({exc}); it needs torch"}
    return {"available": True, "skipped": "installed, but no comparison is wired up here"}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer frames (development)")
    ap.add_argument("--robot", default="g1_dex")
    args = ap.parse_args()
    n_track, n_cold, n_preset = (300, 100, 180) if args.quick else (3000, 1000, 1260)
    n_human = 720 if args.quick else 2160  # one or three 12 s cycles of the presets
    repeats = 3

    robot = load_robot(args.robot)
    cfg = RetargetConfig(hand_scale=SCALE)
    no_pinch = dataclasses.replace(cfg, pinch_weight=0.0)
    out: dict[str, Any] = {
        "benchmark": "retarget",
        "robot": args.robot,
        "quick": args.quick,
        "config": dataclasses.asdict(cfg),
        "ground_truth": f"robot-generated trajectories at {RATE_HZ:g} Hz, human scale 1/{SCALE}",
        "python": platform.python_version(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "hands": {},
        "dex_retargeting": dex_retargeting_status(),
    }
    for hand in robot.hands:
        if hand.kind != "fingertips":
            continue
        rng = np.random.default_rng(0 if hand.name == "left" else 1)
        rt = DexRetargeter(robot.pin_model, hand, cfg)
        frames = trajectory(rt, n_track, rng)
        tracking = run_tracking(rt, frames, repeats)
        tracking_no_pinch = run_tracking(DexRetargeter(robot.pin_model, hand, no_pinch), frames, 1)
        cold = run_cold(DexRetargeter(robot.pin_model, hand, no_pinch), n_cold, rng)
        presets = run_presets(
            DexRetargeter(robot.pin_model, hand, RetargetConfig()), hand.name, n_preset
        )
        human = run_human_hands(
            DexRetargeter(robot.pin_model, hand, RetargetConfig()),
            human_stream(hand.name, n_human),
            repeats,
        )
        out["hands"][hand.name] = {
            "frames": n_track,
            "us_p50": tracking["us_p50"],
            "us_p99": tracking["us_p99"],
            "us_p99_best_of_3": tracking["us_p99_best_of_3"],
            "tip_err_mm_p50": tracking_no_pinch["tip_err_mm_p50"],
            "tip_err_mm_p95": tracking_no_pinch["tip_err_mm_p95"],
            "tracking": tracking,
            "tracking_without_pinch_prior": tracking_no_pinch,
            "cold_start": cold,
            "synthetic_hand_presets": presets,
            "human_hands": human,
        }
    json.dump(out, sys.stdout, indent=1)
    sys.stdout.write("\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
