"""Arm IK benchmark: mirrorlimb.control.ik against CasADi/IPOPT (xr_teleoperate's formulation)
and Pink.

Usage: python benchmarks/ik.py --robot g1_dex [--quick]   (prints one JSON object)

Targets are reachable by construction: each arm follows a smooth random joint trajectory
(velocity-filtered noise, 100 Hz ticks, reflected inside the joint limits) and its wrist target
is the forward kinematics of it; at a few ticks both arms relocate to a fresh uniform random
configuration (a large jump of the target), then walk on from there. Every method starts from the
home posture and is warm started with its own previous output. Accuracy is measured with
Pinocchio FK on each output; a frame counts as converged below 1 mm and 1 degree. Times are
wall clock (perf_counter) around each both-arm call, plus the thread's CPU time for the same call.
Every method is deterministic, so the whole sequence is run ``--passes`` times (fresh solver each
time, outputs checked identical) and each tick keeps its fastest pass: a shared machine adds
spikes to single runs (``*_pass1`` are the first pass alone).
``limit_violations`` counts output joint values beyond a limit by more than 1e-9 rad (summed over
ticks); ``limit_violation_max_rad`` is the largest overshoot (<= 0 when none).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _peers_ik import CasadiIpoptIK, PinkIK, load_arm_model
from mirrorlimb.config import IkConfig
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.geometry import xyzw_from_matrix
from mirrorlimb.robots.spec import ArmSpec

CONV_POS_M = 1e-3
CONV_ROT_RAD = np.deg2rad(1.0)
LIMIT_EPS_RAD = 1e-9
RELOC_WINDOW_TICKS = 30


def make_sequence(
    model: pin.Model, arms: list[ArmSpec], q_home: np.ndarray, n_ticks: int, n_reloc: int, seed: int
) -> tuple[list[dict[str, ArmTarget]], list[int]]:
    """Target dicts per tick and the relocation tick indices."""
    rng = np.random.default_rng(seed)
    data = model.createData()
    idx = {
        a.name: np.array([model.joints[model.getJointId(j)].idx_q for j in a.joint_names])
        for a in arms
    }
    fids = {a.name: model.getFrameId(a.ee_frame) for a in arms}
    lo_all = np.asarray(model.lowerPositionLimit)
    hi_all = np.asarray(model.upperPositionLimit)
    margin = {k: 0.05 * (hi_all[i] - lo_all[i]) for k, i in idx.items()}
    gap = n_ticks // (n_reloc + 1)
    reloc = [gap * (k + 1) + int(rng.integers(-gap // 4, gap // 4 + 1)) for k in range(n_reloc)]
    q = q_home.copy()
    vel = {k: np.zeros(len(i)) for k, i in idx.items()}
    seq: list[dict[str, ArmTarget]] = []
    for t in range(n_ticks):
        for k, i in idx.items():
            lo, hi = lo_all[i] + margin[k], hi_all[i] - margin[k]
            if t in reloc:
                q[i] = rng.uniform(lo, hi)
                vel[k][:] = 0.0
            else:
                # ~0.5 rad/s typical joint speed at 100 Hz
                vel[k] = 0.97 * vel[k] + 0.03 * rng.normal(0.0, 1.5, len(i))
                nxt = q[i] + 0.01 * vel[k]
                bounce = (nxt < lo) | (nxt > hi)
                vel[k][bounce] *= -1.0
                q[i] = np.clip(nxt, lo, hi)
        pin.framesForwardKinematics(model, data, q)
        seq.append(
            {
                a.name: ArmTarget(
                    np.array(data.oMf[fids[a.name]].translation),
                    xyzw_from_matrix(np.array(data.oMf[fids[a.name]].rotation)),
                )
                for a in arms
            }
        )
    return seq, reloc


def run_method(
    make_solve: Callable[[], Callable[[np.ndarray, Mapping[str, ArmTarget]], np.ndarray]],
    model: pin.Model,
    arms: list[ArmSpec],
    q_home: np.ndarray,
    seq: list[dict[str, ArmTarget]],
    reloc: list[int],
    passes: int,
) -> dict[str, Any]:
    """Run a fresh solver over ``seq`` ``passes`` times; accuracy from pass 1, times per tick
    as the minimum over the (identical, deterministic) passes."""
    data = model.createData()
    fids = {a.name: model.getFrameId(a.ee_frame) for a in arms}
    lo = np.asarray(model.lowerPositionLimit)
    hi = np.asarray(model.upperPositionLimit)
    wall = np.full((passes, len(seq)), np.inf)
    cpu = np.full((passes, len(seq)), np.inf)  # thread CPU time of the same calls
    outputs: list[np.ndarray] = []
    deterministic = True
    pos_err: dict[str, list[float]] = {a.name: [] for a in arms}
    rot_err: dict[str, list[float]] = {a.name: [] for a in arms}
    violations = 0
    worst_violation = 0.0
    nonfinite = 0
    for p in range(passes):
        solve = make_solve()
        q = q_home.copy()
        for t, targets in enumerate(seq):
            c0 = time.thread_time_ns()
            t0 = time.perf_counter_ns()
            q_new = solve(q, targets)
            wall[p, t] = (time.perf_counter_ns() - t0) / 1e3
            cpu[p, t] = (time.thread_time_ns() - c0) / 1e3
            if p > 0:
                deterministic &= bool(np.array_equal(q_new, outputs[t]))
                q = q_new
                continue
            outputs.append(q_new.copy())
            if not np.all(np.isfinite(q_new)):
                nonfinite += 1
                q_new = q
            over = np.maximum(lo - q_new, q_new - hi)
            violations += int(np.sum(over > LIMIT_EPS_RAD))
            worst_violation = max(worst_violation, float(over.max()))
            q = q_new
            pin.framesForwardKinematics(model, data, q)
            for a in arms:
                T = data.oMf[fids[a.name]]
                tgt = targets[a.name]
                R_t = pin.Quaternion(np.asarray(tgt.quat_xyzw)).toRotationMatrix()
                pos_err[a.name].append(float(np.linalg.norm(T.translation - tgt.pos_m)))
                rot_err[a.name].append(float(np.linalg.norm(pin.log3(T.rotation @ R_t.T))))
    times_us = wall.min(axis=0)
    cpu_us = cpu.min(axis=0)
    pe = np.array([pos_err[a.name] for a in arms])  # arms x ticks
    re = np.array([rot_err[a.name] for a in arms])
    ok = (pe <= CONV_POS_M) & (re <= CONV_ROT_RAD)
    ticks_to: list[int] = []
    n_events = 0
    bounds = [*reloc, len(seq)]
    for k, t_r in enumerate(reloc):
        end = min(bounds[k + 1], t_r + RELOC_WINDOW_TICKS)
        for ai in range(len(arms)):
            n_events += 1
            hit = np.flatnonzero(ok[ai, t_r:end])
            if hit.size:
                ticks_to.append(int(hit[0]))
    t_arr = times_us
    tracking = np.ones(len(seq), dtype=bool)
    tracking[reloc] = False

    def pct(x: np.ndarray, q: float) -> float:
        return round(float(np.percentile(x, q)), 1)

    return {
        "solve_us_p50": pct(t_arr, 50),
        "solve_us_p99": pct(t_arr, 99),
        "solve_us_p99_without_relocation_ticks": pct(t_arr[tracking], 99),
        "solve_us_max": round(float(t_arr.max()), 1),
        "solve_cpu_us_p50": pct(cpu_us, 50),
        "solve_cpu_us_p99": pct(cpu_us, 99),
        "solve_us_p50_pass1": pct(wall[0], 50),
        "solve_us_p99_pass1": pct(wall[0], 99),
        "timing_passes": passes,
        "deterministic": deterministic,
        "converged_frac": round(float(ok.mean()), 4),
        "pos_err_mm_p50": round(float(np.percentile(pe, 50)) * 1e3, 4),
        "pos_err_mm_p99": round(float(np.percentile(pe, 99)) * 1e3, 4),
        "rot_err_deg_p50": round(float(np.rad2deg(np.percentile(re, 50))), 4),
        "rot_err_deg_p99": round(float(np.rad2deg(np.percentile(re, 99))), 4),
        "limit_violations": violations,
        "limit_violation_max_rad": float(f"{worst_violation:.3g}"),
        "nonfinite_outputs": nonfinite,
        "relocations": {
            "events": n_events,
            "converged_frac": round(len(ticks_to) / max(n_events, 1), 4),
            "same_tick_frac": round(sum(1 for t in ticks_to if t == 0) / max(n_events, 1), 4),
            "ticks_to_converge_max": max(ticks_to) if ticks_to else None,
            "window_ticks": RELOC_WINDOW_TICKS,
        },
    }


def check_casadi_fk(
    ik: CasadiIpoptIK, model: pin.Model, arms: list[ArmSpec], q_home: np.ndarray
) -> float:
    """Largest |T_casadi - T_pinocchio| entry over random arm configurations (asserted tiny)."""
    rng = np.random.default_rng(1)
    data = model.createData()
    worst = 0.0
    for _ in range(20):
        q = q_home.copy()
        for k, a in enumerate(arms):
            ids = [model.joints[model.getJointId(j)].idx_q for j in a.joint_names]
            q[ids] = rng.uniform(model.lowerPositionLimit[ids], model.upperPositionLimit[ids])
            pin.framesForwardKinematics(model, data, q)
            T_pin = data.oMf[model.getFrameId(a.ee_frame)].homogeneous
            worst = max(worst, float(np.abs(ik.fk(k, q[ids]) - T_pin).max()))
    assert worst < 1e-9, f"CasADi FK disagrees with Pinocchio by {worst}"
    return worst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robot", default="g1_dex")
    ap.add_argument("--quick", action="store_true", help="short sequences (< 30 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--passes", type=int, default=3, help="identical timing passes; per-tick minimum kept"
    )
    args = ap.parse_args(argv)
    n_ticks, n_reloc = (300, 3) if args.quick else (1000, 10)

    model, arms, q_home, source = load_arm_model(args.robot)
    seq, reloc = make_sequence(model, arms, q_home, n_ticks, n_reloc, args.seed)
    cfg = IkConfig()
    out: dict[str, Any] = {
        "robot": args.robot,
        "model_source": source,
        "ticks": n_ticks,
        "relocation_ticks": reloc,
        "arms": [a.name for a in arms],
        "converged_below": {"pos_mm": CONV_POS_M * 1e3, "rot_deg": 1.0},
        "ik_config": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
    }

    P = args.passes
    stats: dict[str, list[int]] = {"iterations": [], "restarted": []}

    def make_ours() -> Callable[[np.ndarray, Mapping[str, ArmTarget]], np.ndarray]:
        ours = ArmIK(model, arms, cfg)
        first = not stats["iterations"]

        def solve(q: np.ndarray, targets: Mapping[str, ArmTarget]) -> np.ndarray:
            r = ours.solve(q, targets)
            if first:
                for sol in r.arms.values():
                    stats["iterations"].append(sol.iterations)
                    stats["restarted"].append(int(sol.restarted))
            return r.q_rad

        return solve

    out["ours"] = run_method(make_ours, model, arms, q_home, seq, reloc, P)
    its = np.array(stats["iterations"])
    out["ours"]["iterations_p50"] = float(np.percentile(its, 50))
    out["ours"]["iterations_p99"] = float(np.percentile(its, 99))
    out["ours"]["iterations_max"] = int(its.max())
    out["ours"]["restarted_arm_ticks"] = int(sum(stats["restarted"]))

    def make_plain() -> Callable[[np.ndarray, Mapping[str, ArmTarget]], np.ndarray]:
        plain = ArmIK(model, arms, IkConfig(restarts=0))
        return lambda q, t: plain.solve(q, t).q_rad

    out["ours_no_restarts"] = run_method(make_plain, model, arms, q_home, seq, reloc, P)

    # The peers keep no state between calls (warm start = the q passed in): one object each.
    try:
        casadi_ik = CasadiIpoptIK(model, arms, q_home, max_iter=50, tol=1e-6)
        fk_err = check_casadi_fk(casadi_ik, model, arms, q_home)
        out["casadi_ipopt"] = run_method(
            lambda: casadi_ik.solve, model, arms, q_home, seq, reloc, P
        )
        out["casadi_ipopt"]["fk_check_max_abs"] = fk_err
        out["casadi_ipopt"]["options"] = "MX graph, max_iter 50, tol 1e-6"
        shipped = CasadiIpoptIK(model, arms, q_home, max_iter=30, tol=1e-4, expand=True)
        out["casadi_ipopt_shipped"] = run_method(
            lambda: shipped.solve, model, arms, q_home, seq, reloc, P
        )
        out["casadi_ipopt_shipped"]["options"] = "MX graph expanded to SX, max_iter 30, tol 1e-4"
    except ImportError as exc:
        out["casadi_ipopt"] = {"skipped": str(exc)}
    try:
        pink_ik = PinkIK(model, arms, q_home, orientation_cost=cfg.orientation_weight)
        out["pink"] = run_method(lambda: pink_ik.solve, model, arms, q_home, seq, reloc, P)
        out["pink"]["mode"] = "iterated to 0.1 mm / 1e-3 rad, at most 20 QPs per tick (daqp)"
        pink_1 = PinkIK(model, arms, q_home, orientation_cost=cfg.orientation_weight, max_iter=1)
        out["pink_one_step"] = run_method(lambda: pink_1.solve, model, arms, q_home, seq, reloc, P)
        out["pink_one_step"]["mode"] = "one QP per tick (daqp)"
    except ImportError as exc:
        out["pink"] = {"skipped": str(exc)}

    o = out["ours"]
    if "solve_us_p50" in out.get("casadi_ipopt", {}):
        out["speedup_p50_vs_casadi"] = round(
            out["casadi_ipopt"]["solve_us_p50"] / o["solve_us_p50"], 1
        )
    if "solve_us_p50" in out.get("pink", {}):
        out["speedup_p50_vs_pink"] = round(out["pink"]["solve_us_p50"] / o["solve_us_p50"], 1)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
