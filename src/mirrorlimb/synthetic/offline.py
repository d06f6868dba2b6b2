"""The task run offline: the synthetic operator's frames through the real codecs and pipeline,
on a simulated clock, with no sockets (``benchmarks/task.py``, tests).

Each tick the operator's script is evaluated; controller frames are encoded as the page sends
them and go through :func:`mirrorlimb.inputs.webxr.ingest_payload` (JSON decode, validation,
WebXR -> robot frame), hand frames as MirrorLimb UDP packets through
:class:`mirrorlimb.inputs.udp.HandStream` (tag check, sequence checks, Unity -> robot frame),
exactly as the daemon's transports hand them over. The outcome is the pipeline's
:class:`~mirrorlimb.control.task.TaskMonitor`, judged from the simulated object poses.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mirrorlimb.config import Config
from mirrorlimb.control.pipeline import Pipeline
from mirrorlimb.geometry import F64, matrix_from_xyzw
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.inputs.udp import HandStream
from mirrorlimb.inputs.webxr import ingest_payload
from mirrorlimb.robots import Robot
from mirrorlimb.robots.task import TaskDef
from mirrorlimb.synthetic.hand import SyntheticHandSender
from mirrorlimb.synthetic.operator import controller_frame
from mirrorlimb.synthetic.task import PickPlacePlan, controller_script, hand_script
from mirrorlimb.wire.webxr import SOURCE_HANDLE

NS = 1_000_000_000
_TOKEN = "offline-operator"
_CONTROLLER_HZ = 90.0


@dataclass
class TaskRun:
    """One offline episode: the outcome and what the grasp did (m, s)."""

    seed: int
    mode: str
    success: bool
    outcome: dict[str, Any]
    sim_s: float
    ticks: int
    slip_m: float  # largest drift of the object in the hand frame while carried
    lifted_m: float
    events: list[tuple[float, str]] = field(default_factory=list)


def _object_in_hand(p: Pipeline, side: str, obj: int) -> F64:
    pos, quat = p.sim.ee_pose(side)
    poses = p.sim.object_poses()
    out: F64 = matrix_from_xyzw(quat).T @ (poses[obj, :3] - pos)
    return out


def run_task(
    cfg: Config,
    robot: Robot,
    seed: int,
    *,
    mode: str = "controller",
    place: bool = True,
    settle_s: float = 1.0,
    pipeline: Pipeline | None = None,
    recorder: Any = None,
    on_tick: Callable[[Pipeline, str], None] | None = None,
    task: TaskDef | None = None,
) -> TaskRun:
    """Lay the scene out from ``seed``, let it settle, do the task with the synthetic operator
    (``mode`` "controller" or "hand") and report the outcome. ``task`` replaces the robot's
    task for the operator's plan (the pipeline still judges the robot's own)."""
    task = task if task is not None else robot.definition.task
    if task is None:
        raise ValueError(f"robot {robot.name} has no [task]")
    if mode not in ("controller", "hand"):
        raise ValueError(f"mode {mode!r}: controller or hand")
    hub = pipeline.hub if pipeline is not None else InputHub()
    p = pipeline if pipeline is not None else Pipeline(cfg, robot, hub)
    p.recorder = recorder
    period = p.period_ns
    t_ns = p.info.t_ns + period if p.ticks else 0  # a reused pipeline's clock goes on
    p.queue_reset(seed)
    for _ in range(max(1, round(settle_s * p.rate_hz))):
        p.tick(t_ns)
        t_ns += period
    side = task.arm
    rs_wrist = p.sim.ee_pose(side)
    poses = p.sim.object_poses()
    names = p.sim.object_names
    obj, tgt = names.index(task.object), names.index(task.target)
    plan = PickPlacePlan(
        task, side, rs_wrist[0], rs_wrist[1], poses[obj, :3], poses[tgt, :3], place=place
    )
    scale = p.motion_scale
    events: list[tuple[float, str]] = []
    on_input = cfg.control.on_input  # commands on input arrival, as the live daemon does
    t0 = t_ns
    carried: list[F64] = []
    t_seen = plan.time_of("lift") if place else None  # when the operator looks at the grasp
    lift_start = float(poses[obj, 2])
    lifted = 0.0
    if mode == "controller":
        script, duration = controller_script(plan, side, scale)
        next_frame_ns = t0
        seq = 0
        while t_ns - t0 <= duration * NS:
            while next_frame_ns <= t_ns:
                frame = json.dumps(controller_frame(seq, script((next_frame_ns - t0) / NS)))
                hub.raw(SOURCE_HANDLE, next_frame_ns, frame)  # as the web transport does
                ingest_payload(hub, SOURCE_HANDLE, frame, next_frame_ns)
                if on_input:  # as the daemon's control loop: a step on its arrival
                    p.react(next_frame_ns)
                seq += 1
                next_frame_ns += int(NS / _CONTROLLER_HZ)
            info = p.tick(t_ns)
            t_ns += period
            t_seen = _look(p, plan, (t_ns - t0) / NS - 0.5, t_seen, side, obj)
            _observe(p, plan, (t_ns - t0) / NS - 0.5, side, obj, carried)
            if on_tick is not None:
                on_tick(p, plan.at((t_ns - t0) / NS - 0.5)[2])
            lifted = max(lifted, float(p.sim.object_poses()[obj, 2]) - lift_start)
            if info.task_event is not None:
                events.append(((t_ns - t0) / NS, info.task_event))
    else:
        sender = SyntheticHandSender(
            token=_TOKEN, script=hand_script(plan, side, scale), rate_hz=60.0
        )
        stream = HandStream(cfg.udp, hub, token=_TOKEN)
        engage_at = t0 + NS // 2
        engaged = False
        next_pkt_ns = t0
        duration_ns = int((plan.duration_s + 1.0) * NS)
        while t_ns - t0 <= duration_ns:
            while next_pkt_ns <= t_ns:
                t_plan = max(0.0, (next_pkt_ns - engage_at) / NS)
                for data in sender.packets(t_plan, next_pkt_ns):
                    stream.handle_datagram(data, ("127.0.0.1", 40000), next_pkt_ns)
                    if on_input:
                        p.react(next_pkt_ns)
                next_pkt_ns += NS // 60
            if not engaged and t_ns >= engage_at:
                p.request_engage(side, True)
                engaged = True
            info = p.tick(t_ns)
            t_ns += period
            t_seen = _look(p, plan, (t_ns - engage_at) / NS, t_seen, side, obj)
            _observe(p, plan, (t_ns - engage_at) / NS, side, obj, carried)
            if on_tick is not None:
                on_tick(p, plan.at((t_ns - engage_at) / NS)[2])
            lifted = max(lifted, float(p.sim.object_poses()[obj, 2]) - lift_start)
            if info.task_event is not None:
                events.append(((t_ns - t0) / NS, info.task_event))
        p.request_engage(side, False)
        p.tick(t_ns)
    assert p.task is not None
    outcome = p.task.outcome()
    slip = 0.0
    if carried:
        ref = carried[0]
        slip = max(float(np.linalg.norm(c - ref)) for c in carried)
    return TaskRun(
        seed=seed,
        mode=mode,
        success=bool(outcome["success"]),
        outcome=outcome,
        sim_s=(t_ns - t0) / NS,
        ticks=(t_ns - t0) // period,
        slip_m=slip,
        lifted_m=lifted,
        events=events,
    )


def _look(
    p: Pipeline, plan: PickPlacePlan, t_plan: float, t_seen: float | None, side: str, obj: int
) -> float | None:
    """At ``t_seen`` (the end of the lift) the operator looks where the object sits in the hand
    and aims the placing accordingly (as a person watching would); once."""
    if t_seen is None or t_plan < t_seen:
        return t_seen
    wrist, _ = p.sim.ee_pose(side)
    plan.observe_grasp(p.sim.object_poses()[obj, :3], wrist)
    return None


def _observe(p: Pipeline, plan: PickPlacePlan, t_plan: float, side: str, obj: int,
             carried: list[F64]) -> None:  # fmt: skip
    """Collect the object's position in the hand frame while it is carried (lift..lower)."""
    _, _, phase = plan.at(t_plan)
    if phase in ("carry", "lower", "hold") or (phase == "lift" and carried):
        carried.append(_object_in_hand(p, side, obj))
    elif phase == "lift":
        _, closure, _ = plan.at(t_plan)
        if closure >= 1.0:
            carried.append(_object_in_hand(p, side, obj))
