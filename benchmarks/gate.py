"""Gate benchmark: tremor suppression, added lag, overshoot and per-frame cost; prints ONE JSON.

    python benchmarks/gate.py [--quick]

Signals (90 Hz input, robot frame, metres):
* tremor: 1.5 mm RMS at rest (9 Hz and 8.3 Hz sinusoids on x and y, 0.3 mm white noise),
  several seeds (phases, noise); ``tremor_ratio`` = RMS of the commanded wrist motion / RMS
  of the input motion (mean over seeds; ``_worst`` the largest).
* sinusoid: 0.1 m amplitude at 0.5 Hz on x; ``lag_ms`` = phase delay of the commanded motion's
  0.5 Hz component behind the input's (least-squares fit), i.e. the lag the gate adds.
* reach: a 0.2 m minimum-jerk reach in 0.6 s; ``overshoot_mm`` past the end point.
* cost: ``pre`` + ``post`` per frame (the IK is a closed-form stand-in, not timed), us.

The smoothing sweep over ``kalman_accel_noise_m_s2`` chooses the default: the largest noise
(least lag) whose mean tremor ratio over ``TREMOR_SEEDS`` tremor signals is at most
``TREMOR_RATIO_GOAL``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

from mirrorlimb.config import GateConfig
from mirrorlimb.control.gate import ArmGate

RATE_HZ = 90.0
DT_NS = int(1e9 / RATE_HZ)
HOME = np.array([0.3, -0.2, 0.4])
QUAT = np.array([0.0, 0.0, 0.0, 1.0])
THETA = np.zeros(5)
N_PHI = 6
#: The acceptance goal (1.5 mm RMS tremor -> < 0.5 mm) is a ratio of 1/3; 20 % margin because
#: the deadband's 1 mm steps scatter one run's ratio by about +-0.1 between seeds.
TREMOR_RATIO_GOAL = round(0.8 / 3.0, 3)
TREMOR_SEEDS = 12
SWEEP = (0.05, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0)


def fake_ik(pos_m: np.ndarray) -> np.ndarray:
    """Closed-form stand-in for the arm IK: 2 rad per metre on three joints."""
    phi = np.zeros(N_PHI)
    phi[:3] = 2.0 * pos_m
    return phi


def run(cfg: GateConfig, pos: np.ndarray, timed: bool = False) -> tuple[np.ndarray, float]:
    """Commanded wrist positions (n, 3) for input positions (n, 3); mean gate cost in us."""
    gate = ArmGate(cfg, THETA.shape[0], N_PHI, 150_000_000)
    gate.reset(pos[0], QUAT, THETA, fake_ik(pos[0]))
    # A first sample anchors the gate at the input (no ramp in the measurement).
    out = np.empty_like(pos)
    phis = [fake_ik(p) for p in pos] if timed else []
    cost_ns = 0
    for k, p in enumerate(pos):
        t_ns = (k + 1) * DT_NS
        t0 = time.perf_counter_ns()
        pre = gate.pre(t_ns, p, QUAT, THETA)
        if pre.solve:
            if timed:
                t1 = time.perf_counter_ns()
                phi = phis[k]  # what the IK would return (targets are within 3 mm of input)
                t2 = time.perf_counter_ns()
                d = gate.post(t_ns, phi)
                cost_ns += time.perf_counter_ns() - t0 - (t2 - t1)
            else:
                d = gate.post(t_ns, fake_ik(pre.target_pos_m))
        else:
            assert pre.decision is not None
            d = pre.decision
            cost_ns += time.perf_counter_ns() - t0
        out[k] = d.phi[:3] / 2.0
    return out, cost_ns / len(pos) / 1000.0


def tremor(t: np.ndarray, seed: int) -> np.ndarray:
    """(n, 3) 1.5 mm RMS tremor; the seed varies phases and noise."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0.0, 2 * np.pi, 2)
    jitter = np.zeros((t.shape[0], 3))
    jitter[:, 0] = 0.0015 * np.sin(2 * np.pi * 9.0 * t + ph[0])
    jitter[:, 1] = 0.0015 * np.sin(2 * np.pi * 8.3 * t + ph[1])
    return jitter + rng.normal(0.0, 0.0003, jitter.shape)


def signals(seconds: float) -> dict[str, np.ndarray]:
    n = int(seconds * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    jitter = tremor(t, 0)
    s = np.clip(t / 0.6, 0.0, 1.0)
    return {
        "t": t,
        **{f"tremor{k}": HOME + tremor(t, k) for k in range(TREMOR_SEEDS)},
        "sine": HOME + np.outer(0.1 * np.sin(2 * np.pi * 0.5 * t), [1.0, 0.0, 0.0]),
        "reach": HOME + np.outer(0.2 * (10 * s**3 - 15 * s**4 + 6 * s**5), [1.0, 0.0, 0.0]),
        "cost": HOME + jitter + np.outer(0.1 * np.sin(2 * np.pi * 0.5 * t), [1.0, 1.0, 0.0]),
    }


def rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((x - x.mean(axis=0)) ** 2, axis=1))))


def phase_lag_ms(out: np.ndarray, inp: np.ndarray, t: np.ndarray, f_hz: float) -> float:
    basis = np.c_[np.sin(2 * np.pi * f_hz * t), np.cos(2 * np.pi * f_hz * t), np.ones_like(t)]
    a = np.linalg.lstsq(basis, out, rcond=None)[0]
    b = np.linalg.lstsq(basis, inp, rcond=None)[0]
    dphi = math.atan2(b[1], b[0]) - math.atan2(a[1], a[0])
    dphi = (dphi + math.pi) % (2 * math.pi) - math.pi
    return dphi / (2 * math.pi * f_hz) * 1000.0


def measure(cfg: GateConfig, sig: dict[str, np.ndarray], cost_reps: int) -> dict[str, float]:
    settle = int(RATE_HZ)  # skip the first second
    ratios = []
    for k in range(TREMOR_SEEDS):
        trem, _ = run(cfg, sig[f"tremor{k}"])
        ratios.append(rms(trem[settle:]) / rms(sig[f"tremor{k}"][settle:]))
    sine, _ = run(cfg, sig["sine"])
    reach, _ = run(cfg, sig["reach"])
    costs = [run(cfg, sig["cost"], timed=True)[1] for _ in range(cost_reps)]
    t = sig["t"]
    end = float(sig["reach"][-1, 0])
    return {
        "tremor_ratio": round(float(np.mean(ratios)), 3),
        "tremor_ratio_worst": round(float(np.max(ratios)), 3),
        "lag_ms": round(
            phase_lag_ms(sine[settle:, 0], sig["sine"][settle:, 0], t[settle:], 0.5), 2
        ),
        "sine_max_err_mm": round(
            float(np.max(np.abs(sine[settle:] - sig["sine"][settle:]))) * 1e3, 2
        ),
        "reach_overshoot_mm": round(max(0.0, float(reach[:, 0].max()) - end) * 1e3, 2),
        "cost_us_per_frame": round(min(costs), 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="shorter signals, smaller sweep")
    args = ap.parse_args()
    seconds = 6.0 if args.quick else 20.0
    reps = 1 if args.quick else 3
    sweep = (0.1, 0.15, 0.3) if args.quick else SWEEP
    sig = signals(seconds)
    base = GateConfig()
    results = {
        "without_smoothing": measure(dataclasses.replace(base, smoothing="none"), sig, reps),
        "with_smoothing": measure(base, sig, reps),
    }
    rows = {}
    for accel in sweep:
        cfg = dataclasses.replace(base, smoothing="kalman", kalman_accel_noise_m_s2=accel)
        rows[str(accel)] = measure(cfg, sig, 1)
    ok = [a for a in sweep if rows[str(a)]["tremor_ratio"] <= TREMOR_RATIO_GOAL]
    print(
        json.dumps(
            {
                "benchmark": "gate",
                "quick": args.quick,
                "input_rate_hz": RATE_HZ,
                "seconds_per_signal": seconds,
                "tremor_in_rms_mm": round(rms(sig["tremor0"][int(RATE_HZ) :]) * 1e3, 3),
                "tremor_seeds": TREMOR_SEEDS,
                "default_smoothing": base.smoothing,
                "default_kalman_accel_noise_m_s2": base.kalman_accel_noise_m_s2,
                "kalman_measurement_noise_m": base.kalman_measurement_noise_m,
                **results,
                "sweep_kalman_accel_noise_m_s2": rows,
                "tremor_ratio_goal": TREMOR_RATIO_GOAL,
                "chosen_kalman_accel_noise_m_s2": max(ok) if ok else None,
            }
        )
    )


if __name__ == "__main__":
    main()
