"""What ``mirrorlimb info`` prints about one episode: :func:`summarize`."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np

from mirrorlimb.episodes.reader import open_reader


def _is_number(v: Any) -> TypeGuard[float]:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _percentiles(values: list[float]) -> dict[str, float]:
    arr = np.asarray(values, dtype=np.float64)
    return {
        "n": int(arr.size),
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
    }


def summarize(path: str | Path) -> dict[str, Any]:
    """What ``mirrorlimb info`` prints, as a JSON-ready dict.

    Duration, message counts and rates per topic, gate decisions: executed, held, rejected
    (a layer failed: some ``*_pass`` is false, or ``finite`` is false), rejections per layer
    (``l1``, ``l2``, ``l3``, ``l4``, ``jump_pos``, ``finite``) and decisions per ``reason``;
    latency summaries in
    ms: ``/ik`` ``solve_time_ms`` (and per arm from ``arms.<arm>.solve_ns``) and every
    ``*_ms`` number in ``/metrics`` (e.g.
    ``input_to_command_ms``). Works on truncated files (``truncated`` is then True).
    """
    reader = open_reader(path)
    topics: dict[str, dict[str, Any]] = {}
    gate_frames = gate_accepted = gate_rejected = 0
    gate_by_layer: dict[str, int] = {}
    gate_by_reason: dict[str, int] = {}
    gate_by_arm: dict[str, dict[str, int]] = {}
    latency: dict[str, list[float]] = {}
    t_min: int | None = None
    t_max: int | None = None
    count = 0
    for topic, t_ns, data in reader.messages():
        count += 1
        st = topics.get(topic)
        if st is None:
            st = topics[topic] = {"count": 0, "first_ns": t_ns, "last_ns": t_ns, "bytes": 0}
        st["count"] += 1
        st["bytes"] += len(data)
        st["first_ns"] = min(st["first_ns"], t_ns)
        st["last_ns"] = max(st["last_ns"], t_ns)
        t_min = t_ns if t_min is None else min(t_min, t_ns)
        t_max = t_ns if t_max is None else max(t_max, t_ns)
        if topic not in ("/gate", "/ik", "/metrics"):
            continue
        try:
            msg = json.loads(data)
        except ValueError:
            continue
        if not isinstance(msg, dict):
            continue
        if topic == "/gate":
            gate_frames += 1
            arm = str(msg.get("arm", "?"))
            per_arm = gate_by_arm.setdefault(arm, {"decisions": 0, "executed": 0, "rejected": 0})
            per_arm["decisions"] += 1
            if msg.get("execute") is True:
                gate_accepted += 1
                per_arm["executed"] += 1
            reason = str(msg.get("reason", "?"))
            gate_by_reason[reason] = gate_by_reason.get(reason, 0) + 1
            failed = [
                key[: -len("_pass")]
                for key, v in msg.items()
                if v is False and key.endswith("_pass")
            ]
            if msg.get("finite") is False:
                failed.append("finite")
            if failed:
                gate_rejected += 1
                per_arm["rejected"] += 1
                for name in failed:
                    gate_by_layer[name] = gate_by_layer.get(name, 0) + 1
        elif topic == "/ik":
            v = msg.get("solve_time_ms")
            if _is_number(v):
                latency.setdefault("ik.solve_time_ms", []).append(float(v))
            arms = msg.get("arms")
            if isinstance(arms, dict):
                for arm, sol in arms.items():
                    ns = sol.get("solve_ns") if isinstance(sol, dict) else None
                    if _is_number(ns):
                        latency.setdefault(f"ik.{arm}.solve_time_ms", []).append(ns / 1e6)
        else:
            for key, v in msg.items():
                if key.endswith("_ms") and _is_number(v):
                    latency.setdefault(f"metrics.{key}", []).append(float(v))
    for st in topics.values():
        span_s = (st["last_ns"] - st["first_ns"]) / 1e9
        st["rate_hz"] = (st["count"] - 1) / span_s if span_s > 0 else 0.0
    duration_s = 0.0 if t_min is None or t_max is None else (t_max - t_min) / 1e9
    return {
        "file": str(reader.path),
        "size_bytes": reader.path.stat().st_size,
        "complete": reader.complete,
        "truncated": reader.truncated,
        "truncation": reader.truncation,
        "metadata": {
            k: v for k, v in reader.metadata.items() if k not in ("config", "initial_state")
        },
        "start_ns": t_min,
        "end_ns": t_max,
        "duration_s": duration_s,
        "messages": count,
        "topics": dict(sorted(topics.items())),
        "gate": {
            "decisions": gate_frames,
            "executed": gate_accepted,
            "held": gate_frames - gate_accepted,
            "rejected": gate_rejected,
            "rejected_by_layer": dict(sorted(gate_by_layer.items())),
            "by_reason": dict(sorted(gate_by_reason.items())),
            "by_arm": dict(sorted(gate_by_arm.items())),
        },
        "latency_ms": {k: _percentiles(v) for k, v in sorted(latency.items())},
    }
