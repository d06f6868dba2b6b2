"""The live daemon under load: tick stages, input-to-command latency, real time, loop lag, CPU.

    python benchmarks/pipeline.py [--quick] [--robot g1_dex] [--profile]
    (prints one JSON object; --quick: 3 s windows, ~25 s in all; full: 15 s windows, ~75 s)

The real :class:`mirrorlimb.daemon.Daemon` runs in this process on 127.0.0.1 (HTTPS +
Socket.IO, UDP, the 100 Hz control thread, the recorder). The operator runs in a *separate
process* (this script started with ``--client``) so that its Socket.IO/TLS encoding and hand
synthesis do not count against the daemon's CPU or event loop. Two phases, one daemon each:

- ``handle``: both controllers at 90 Hz over Socket.IO/TLS, squeeze held, each wrist on a 3-D
  loop of 2.5 cm radius every 1.5 s (~11 cm/s: past the gate's 1 mm deadband most frames), the
  trigger sweeping the closure every 3 s: both arms solve IK on every fresh frame, both hands
  follow the grasp synergy. Teleop mode ``handle``.
- ``hand``: both hands over authenticated UDP at 60 Hz (right open <-> pinch, left open <->
  fist, every 3 s; wrists on the same loop), both arms engaged through
  ``Pipeline.request_engage``: both arms solve IK and both hands are retargeted on every fresh
  frame. Teleop mode ``hand``.

Each phase has two measurement windows on the same daemon, each a whole number of the
operator's 3 s motion period: recording off, then recording on (the episode opened the way
``record_on_start`` opens it, between ticks). A window starts when both arms are engaged and
the streams have been flowing for a warm-up second.

Per window, from the control thread (``pipeline.tick`` and ``ControlLoop``'s after-tick hook,
both wrapped):

- ``tick_ms``: whole tick (ControlLoop's measurement); ``tick_excl_physics_ms``: the sum of the
  non-physics stages; ``stage_ms``: per stage (``Pipeline.STAGES``); ``ik_when_solved_ms``: the
  IK stage over the ticks that solved.
- ``control_thread_per_tick_ms``: the tick's CPU time, its wait on the OS run queue (preempted
  or not yet scheduled; ``/proc/.../schedstat``) and the rest of its wall time (blocked: the GIL
  or a lock). ``tick_excl_physics_uncontended_ms``, ``tick_uncontended_ms``,
  ``stage_uncontended_ms``: the working ticks (IK solved on fresh input) with less than 20 us
  of either, i.e. what the code costs on a core of its own (biased a little low: long ticks
  are preempted more often).
- ``input_to_command_ms``: receive time of the newest fresh sample that drove the tick ->
  the moment the actuator targets were set (``sim.set_command``, wrapped to read the monotonic
  clock). ``input_to_command_pipeline_ms`` is the pipeline's own figure (receive -> the
  tick's real start plus its stages before the command, what ``/metrics`` records; the two
  agree to a few microseconds); ``grid_to_command_ms``:
  the tick's grid time -> the command (start lateness + the stages before the command).
- ``real_time_factor``: simulated seconds / wall seconds over the window (capped at 1 by the
  loop, which skips ticks rather than catching up: ``overruns``); ``physics_headroom``: tick
  period / physics stage p99.
- ``loop_lag_ms``: a probe task in the daemon's event loop sleeps 5 ms; lag = actual - 5 ms;
  ``loop_lag_run_queue_ms``: the event loop thread's run-queue wait during each of those
  sleeps (the part of the lag the OS caused).
- ``cpu_percent``: process CPU time / wall (100 = one core), the control thread's and the
  event loop thread's, and every thread's by name (``/proc``, 10 ms resolution; ``asyncio``
  is the default executor, where the web server writes its latest-frame files).
- ``gc_pauses``: Python garbage-collector runs by generation, the longest and the sum (all
  threads stop while one collects), and ``threads``: which thread's allocation started them.

``offline_reference_hand``: the hand phase's work ticked back to back in this process with no
daemon (same packets, simulated time): the code's own cost on this machine at this moment, to
read the live windows against (a shared VM's speed drifts by tens of percent between runs).

``--profile`` runs cProfile on the control thread during each phase's first window and prints
the top functions to stderr (that window's timings then include the profiler's overhead).
"""

from __future__ import annotations

import argparse
import asyncio
import cProfile
import gc
import io
import json
import os
import platform
import pstats
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

#: the operator process reads its channel (--channel) from here
CHANNEL_ENV = "MIRRORLIMB_BENCH_CHANNEL"
TOKEN = "bench-pipeline-token-0123"
RATE_HZ = 100.0
ON_INPUT = True  # control.on_input (--no-on-input: commands on the tick grid only)
P0_WEBXR_M = {"right": np.array([0.2, 1.0, -0.3]), "left": np.array([-0.2, 1.0, -0.3])}
HAND_WRIST_M = {"left": np.array([0.35, 0.20, 0.95]), "right": np.array([0.35, -0.20, 0.95])}
LOOP_RAD_S = 2.0 * np.pi / 1.5  # the wrists' loop: one every 1.5 s
GRASP_RAD_S = 2.0 * np.pi / 3.0  # the hands open and close every 3 s
PERIOD_S = 3.0  # the operator's motion repeats every 3 s; windows span whole periods
TARGETS = {
    "tick_excl_physics_p99_ms_max": 2.0,
    "input_to_command_p99_ms_max": 3.0,
    "real_time_factor_min": 1.0,
}


# -- the operator process ---------------------------------------------------------------------


def _controller_script(t_s: float) -> dict[str, Any]:
    """Both controllers: squeeze from 0.3 s, a 3-D loop of 2.5 cm radius every 1.5 s
    (~11 cm/s, above the gate's 1 mm deadband at 90 Hz), the trigger sweeping the closure."""
    from mirrorlimb.synthetic.operator import ControllerState, webxr_delta

    out = {}
    for k, side in enumerate(("left", "right")):
        a = LOOP_RAD_S * t_s + k * 0.5
        pos = P0_WEBXR_M[side] + webxr_delta(_loop_m(a))
        squeeze = 1.0 if t_s >= 0.3 else 0.0
        trigger = 0.5 - 0.5 * np.cos(GRASP_RAD_S * t_s)
        out[side] = ControllerState(pos, squeeze=squeeze, trigger=float(trigger))
    return out


def _loop_m(a: float) -> np.ndarray:
    """A robot-frame displacement (m) on a 3-D loop through 0 at phase ``a`` = 0 (any two
    points of it are at most ~5 cm apart)."""
    r = 0.025
    return np.array([r * np.sin(a), r * (np.cos(a) - 1.0), 0.5 * r * np.sin(2.0 * a)])


def _hand_script() -> Any:
    """Both hands opening and closing (right: open <-> pinch, left: open <-> fist) every 3 s,
    wrists on the loop: the same work in every ``PERIOD_S``."""
    from mirrorlimb.synthetic.hand import PRESETS, interpolate

    closed = {"left": PRESETS["fist"], "right": PRESETS["pinch"]}
    ident = np.array([0.0, 0.0, 0.0, 1.0])

    def script(t_s: float) -> dict[str, Any]:
        s = 0.5 - 0.5 * np.cos(GRASP_RAD_S * t_s)
        out = {}
        for k, side in enumerate(("left", "right")):
            shape = interpolate(PRESETS["open"], closed[side], float(s))
            out[side] = (shape, HAND_WRIST_M[side] + _loop_m(LOOP_RAD_S * t_s + k * 0.5), ident)
        return out

    return script


async def _client(mode: str, port: int, udp_port: int, cafile: str, duration_s: float) -> None:
    if mode == "handle":
        from mirrorlimb.synthetic.operator import ControllerOperator

        channel = os.environ.get(CHANNEL_ENV, "websocket")
        op = ControllerOperator(
            f"https://127.0.0.1:{port}", TOKEN, cafile=cafile, rate_hz=90.0, channel=channel
        )
        await op.connect()
        try:
            await op.run(_controller_script, duration_s)
        finally:
            await op.close()
    else:
        from mirrorlimb.synthetic.hand import SyntheticHandSender

        sender = SyntheticHandSender(
            "127.0.0.1", udp_port, token=TOKEN, rate_hz=60.0, script=_hand_script(),
            period_s=PERIOD_S,
        )  # fmt: skip
        await sender.start()
        try:
            await asyncio.sleep(duration_s)
        finally:
            await sender.close()


# -- measurement in the daemon process -------------------------------------------------------


class Probe:
    """Collects per-tick figures on the control thread while ``active``.

    Wraps ``pipeline.tick`` (to read the control thread's CPU time and run-queue wait around
    each tick: ``time.thread_time`` and ``/proc/<pid>/task/<tid>/schedstat``) and the control
    loop's after-tick hook (stage times, latency). A tick's wall time minus its CPU time minus
    its run-queue wait is time blocked: the GIL (the event loop thread holds it while it
    decodes input) or a lock.
    """

    def __init__(self, d: Any) -> None:
        from mirrorlimb.control.pipeline import STAGES

        self.d = d
        self.stages = STAGES
        self.active = False
        self.tick_ns: list[int] = []
        self.stage_ns: dict[str, list[int]] = {s: [] for s in STAGES}
        self.i2c_pipeline_ns: list[int] = []
        self.i2c_applied_ns: list[int] = []
        self.grid_to_command_ns: list[int] = []
        self.input_steps = 0  # control steps on input arrival
        self.input_step_ns: list[int] = []
        self.i2c_on_input_ns: list[int] = []  # input-to-command of those steps alone
        self.lateness_ns: list[int] = []
        self.ik_solve_ns: list[int] = []
        self.cpu_ns: list[int] = []
        self.rq_wait_ns: list[int] = []
        self.blocked_ns: list[int] = []
        self.ik_ticks = 0
        self.hand_retarget_ticks = 0
        self.control_cpu_s = 0.0  # time.thread_time() of the control thread, last tick
        self.profile: cProfile.Profile | None = None  # set: profile the control thread
        self.client_pid = 0  # the operator process, for its CPU time
        self._profiling = False
        self._fd = -1
        self._last = (0, 0, 0)  # wall, cpu, run-queue wait of the last tick (ns)
        self._applied_ns = 0  # when the last tick set the actuator targets (monotonic ns)
        inner_tick = d.pipeline.tick
        inner_hook: Callable[[Any], None] | None = d.control._after_tick

        def tick(t_ns: int, started_ns: int | None = None) -> Any:
            prof = self.profile
            if prof is not None and self.active != self._profiling:
                if self.active:
                    prof.enable()
                else:
                    prof.disable()
                self._profiling = self.active
            if self._fd < 0:
                path = f"/proc/self/task/{threading.get_native_id()}/schedstat"
                self._fd = os.open(path, os.O_RDONLY) if os.path.exists(path) else 0
            w0, c0, q0 = time.perf_counter_ns(), time.thread_time_ns(), self._rq_wait_ns()
            info = inner_tick(t_ns, started_ns)
            w1, c1, q1 = time.perf_counter_ns(), time.thread_time_ns(), self._rq_wait_ns()
            self._last = (w1 - w0, c1 - c0, q1 - q0)
            return info

        def hook(info: Any) -> None:
            if inner_hook is not None:
                inner_hook(info)
            self.control_cpu_s = time.thread_time()
            if self.active:
                self._collect(info)

        inner_set_command = d.pipeline.sim.set_command

        def set_command(q_cmd_rad: Any) -> None:
            inner_set_command(q_cmd_rad)
            self._applied_ns = time.monotonic_ns()  # the receive times' clock

        inner_step_hook: Callable[[Any], None] | None = d.control._after_input_step

        def step_hook(info: Any) -> None:
            if inner_step_hook is not None:
                inner_step_hook(info)
            if self.active:
                self._collect_input_step(info)

        d.pipeline.tick = tick
        d.control._after_tick = hook
        d.control._after_input_step = step_hook
        d.pipeline.sim.set_command = set_command

    def _rq_wait_ns(self) -> int:
        if self._fd <= 0:
            return 0
        return int(os.pread(self._fd, 96, 0).split()[1])

    def _collect(self, info: Any) -> None:
        ctl = self.d.control
        st = info.stage_ns
        self.tick_ns.append(ctl.durations_ns[-1])
        for s in self.stages:
            self.stage_ns[s].append(st[s])
        late = ctl.lateness_ns[-1]
        self.lateness_ns.append(late)
        wall, cpu, rq = self._last
        self.cpu_ns.append(cpu)
        self.rq_wait_ns.append(rq)
        self.blocked_ns.append(max(0, wall - cpu - rq))
        if info.ik is not None:
            self.ik_ticks += 1
            self.ik_solve_ns.append(st["ik"])
        if any(v is not None for v in info.hand_decisions.values()):
            self.hand_retarget_ticks += 1
        i2c = info.input_to_command_ns
        if i2c is not None:
            self.i2c_pipeline_ns.append(i2c)
            self.i2c_applied_ns.append(self._applied_ns - info.input_recv_ns)
            self.grid_to_command_ns.append(self._applied_ns - info.t_ns)

    def _collect_input_step(self, info: Any) -> None:
        """A control step on input arrival (``Pipeline.react``; ``control.on_input``)."""
        self.input_steps += 1
        self.input_step_ns.append(self.d.control.input_step_ns[-1])
        if info.ik is not None:
            self.ik_solve_ns.append(info.stage_ns["ik"])
        i2c = info.input_to_command_ns
        if i2c is not None:
            self.i2c_pipeline_ns.append(i2c)
            self.i2c_applied_ns.append(self._applied_ns - info.input_recv_ns)
            self.i2c_on_input_ns.append(self._applied_ns - info.input_recv_ns)

    def reset(self) -> None:
        self.input_steps = 0
        for lst in (
            self.input_step_ns, self.i2c_on_input_ns,
            self.tick_ns, self.i2c_pipeline_ns, self.i2c_applied_ns, self.grid_to_command_ns,
            self.lateness_ns,
            self.ik_solve_ns, self.cpu_ns, self.rq_wait_ns, self.blocked_ns,
            *self.stage_ns.values(),
        ):  # fmt: skip
            lst.clear()
        self.ik_ticks = 0
        self.hand_retarget_ticks = 0

    def close(self) -> None:
        if self._fd > 0:
            os.close(self._fd)
        self._fd = -1


def _ms(values: list[int] | np.ndarray) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64) / 1e6
    if a.size == 0:
        return {"n": 0}
    return {
        "min": round(float(a.min()), 3),
        "p50": round(float(np.percentile(a, 50)), 3),
        "p95": round(float(np.percentile(a, 95)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
        "n": int(a.size),
    }


async def _loop_lag(
    lag_ns: list[int], rq_ns: list[int], stop: asyncio.Event, period_s: float = 0.005
) -> None:
    """Sleep ``period_s`` in a loop; ``lag_ns``: how late each wake-up was; ``rq_ns``: how
    much of that the event loop thread spent on the OS run queue (preempted)."""
    path = f"/proc/self/task/{threading.get_native_id()}/schedstat"
    fd = os.open(path, os.O_RDONLY) if os.path.exists(path) else -1

    def rq() -> int:
        return int(os.pread(fd, 96, 0).split()[1]) if fd >= 0 else 0

    period_ns = int(period_s * 1e9)
    try:
        while not stop.is_set():
            t0, q0 = time.perf_counter_ns(), rq()
            await asyncio.sleep(period_s)
            lag_ns.append(time.perf_counter_ns() - t0 - period_ns)
            rq_ns.append(rq() - q0)
    finally:
        if fd >= 0:
            os.close(fd)


def _gate_counts(d: Any) -> dict[str, dict[str, int]]:
    p = d.pipeline
    out = {side: dict(a.gate.counts) for side, a in p.arms.items()}
    out.update({side + "_hand": dict(h.gate.counts) for side, h in p.hands.items()})
    return out


def _diff_counts(
    a: dict[str, dict[str, int]], b: dict[str, dict[str, int]]
) -> dict[str, dict[str, int]]:
    return {
        k: {r: n - a[k].get(r, 0) for r, n in v.items() if n - a[k].get(r, 0)} for k, v in b.items()
    }


class GcWatch:
    """Pauses of Python's garbage collector (any thread), by generation, while installed."""

    def __init__(self) -> None:
        self.pauses_ns: dict[int, list[int]] = {0: [], 1: [], 2: []}
        self.threads: dict[str, int] = {}
        self._t0 = 0

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter_ns()
            name = threading.current_thread().name
            self.threads[name] = self.threads.get(name, 0) + 1
        else:
            self.pauses_ns[info["generation"]].append(time.perf_counter_ns() - self._t0)

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            f"gen{g}": {
                "n": len(v),
                "max_ms": round(max(v) / 1e6, 3) if v else 0.0,
                "total_ms": round(sum(v) / 1e6, 3),
            }
            for g, v in self.pauses_ns.items()
        }
        out["threads"] = dict(self.threads)  # which thread's allocation started each
        return out


async def _window(d: Any, probe: Probe, duration_s: float) -> dict[str, Any]:
    """Measure ``duration_s`` of the running daemon."""
    gcw = GcWatch()
    gc.callbacks.append(gcw)
    lag_ns: list[int] = []
    lag_rq_ns: list[int] = []
    stop = asyncio.Event()
    lag_task = asyncio.create_task(_loop_lag(lag_ns, lag_rq_ns, stop))
    sim = d.pipeline.sim
    counts0 = _gate_counts(d)
    overruns0, errors0 = d.control.overruns, d.control.errors
    probe.reset()
    wall0 = time.perf_counter()
    proc0, loop0, ctl0 = time.process_time(), time.thread_time(), probe.control_cpu_s
    threads0 = _thread_cpu_s()
    operator0 = _process_cpu_s(probe.client_pid) if probe.client_pid else 0.0
    sim0 = sim.time_s
    probe.active = True
    await asyncio.sleep(duration_s)
    probe.active = False
    wall1 = time.perf_counter()
    proc1, loop1, ctl1 = time.process_time(), time.thread_time(), probe.control_cpu_s
    threads1 = _thread_cpu_s()
    operator1 = _process_cpu_s(probe.client_pid) if probe.client_pid else 0.0
    sim1 = sim.time_s
    stop.set()
    await lag_task
    gc.callbacks.remove(gcw)
    wall = wall1 - wall0
    stages = {s: _ms(v) for s, v in probe.stage_ns.items()}
    excl = np.sum([np.asarray(v) for s, v in probe.stage_ns.items() if s != "physics"], axis=0)
    # working ticks (IK solved: fresh input) that the OS did not preempt (< 20 us on the run
    # queue) and the GIL did not hold up
    quiet = (
        (np.asarray(probe.rq_wait_ns) < 20_000)
        & (np.asarray(probe.blocked_ns) < 20_000)
        & (np.asarray(probe.stage_ns["ik"]) > 0)
    )
    phys_p99_ms = stages["physics"].get("p99", 0.0)
    return {
        "duration_s": round(wall, 2),
        "ticks": len(probe.tick_ns),
        "ik_ticks": probe.ik_ticks,
        "hand_retarget_ticks": probe.hand_retarget_ticks,
        "overruns": d.control.overruns - overruns0,
        "errors": d.control.errors - errors0,
        "tick_ms": _ms(probe.tick_ns),
        "tick_excl_physics_ms": _ms(excl),
        "tick_excl_physics_uncontended_ms": _ms(excl[quiet] if excl.size else excl),
        "tick_uncontended_ms": _ms(np.asarray(probe.tick_ns)[quiet]),
        "stage_uncontended_ms": {
            name: {k: x for k, x in _ms(np.asarray(ns)[quiet]).items() if k in ("p50", "p99")}
            for name, ns in probe.stage_ns.items()
        },
        "stage_ms": stages,
        "ik_when_solved_ms": _ms(probe.ik_solve_ns),
        "control_thread_per_tick_ms": {
            "cpu": _ms(probe.cpu_ns),
            "run_queue_wait": _ms(probe.rq_wait_ns),
            "blocked_gil_or_lock": _ms(probe.blocked_ns),
        },
        "tick_start_lateness_ms": _ms(probe.lateness_ns),
        "input_steps": probe.input_steps,
        "input_steps_per_s": round(probe.input_steps / wall, 1),
        "input_step_ms": _ms(probe.input_step_ns),
        "input_to_command_ms": _ms(probe.i2c_applied_ns),
        "input_to_command_on_input_ms": _ms(probe.i2c_on_input_ns),
        "input_to_command_pipeline_ms": _ms(probe.i2c_pipeline_ns),
        "grid_to_command_ms": _ms(probe.grid_to_command_ns),
        "real_time_factor": round((sim1 - sim0) / wall, 4),
        "physics_headroom": round(1e3 / RATE_HZ / phys_p99_ms, 1) if phys_p99_ms else None,
        "loop_lag_ms": _ms(lag_ns),
        "loop_lag_run_queue_ms": _ms(lag_rq_ns),
        "cpu_percent": {
            "process": round(100.0 * (proc1 - proc0) / wall, 1),
            "control_thread": round(100.0 * (ctl1 - ctl0) / wall, 1),
            "event_loop_thread": round(100.0 * (loop1 - loop0) / wall, 1),
            "by_thread": {
                k: round(100.0 * (v - threads0.get(k, 0.0)) / wall, 1)
                for k, v in sorted(threads1.items())
                if v - threads0.get(k, 0.0) > 0
            },
            # the operator process (another core's load on this machine; a headset in use)
            "operator_process": round(100.0 * (operator1 - operator0) / wall, 1),
        },
        "gc_pauses": gcw.summary(),
        "gate": _diff_counts(counts0, _gate_counts(d)),
    }


def _process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of process ``pid`` (``/proc``), 0.0 if unknown."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _thread_cpu_s() -> dict[str, float]:
    """CPU seconds (user + system) of each Python thread of this process, by thread name
    (``/proc``; 10 ms resolution). Threads of the same name are summed."""
    tick_s = 1.0 / os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    for t in threading.enumerate():
        try:
            with open(f"/proc/self/task/{t.native_id}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        name = re.sub(r"[-_]\d+$", "", t.name.split(" (")[0])
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) * tick_s
    return out


async def _wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        await asyncio.sleep(0.02)


async def run_phase(
    mode: str,
    robot: Any,
    window_s: float,
    rec_dir: Path,
    warmup_s: float = 1.0,
    profile: bool = False,
) -> dict[str, Any]:
    """One daemon in teleop mode ``mode`` ("handle" or "hand"): a window without recording,
    then one with recording. ``profile``: cProfile the control thread during the first window
    and print the top functions to stderr (that window's timings then include the profiler)."""
    from mirrorlimb import config
    from mirrorlimb.daemon import Daemon

    cfg = config.load(
        overrides=config.loopback_overrides(
            str(rec_dir / mode),
            **{
                "robot": robot.name,
                "server.token": TOKEN,
                "control.rate_hz": RATE_HZ,
                "teleop.mode_left": mode,
                "teleop.mode_right": mode,
                # cameras render on a CPU-only machine's cores: benchmarks/cameras.py
                "record.camera_rate_hz": 0.0,
                "control.on_input": ON_INPUT,
            },
        )
    )
    d = Daemon(cfg, robot=robot, out=io.StringIO())
    probe = Probe(d)
    await d.start()
    client: subprocess.Popen[bytes] | None = None
    out: dict[str, Any] = {}
    try:
        assert d.web is not None and d.udp is not None and d.cert is not None
        client_s = 2.0 * window_s + 4.0 * warmup_s + 15.0
        client = subprocess.Popen(
            [sys.executable, __file__, "--client", mode, str(d.web.port), str(d.udp.port),
             str(d.cert.path), str(client_s)],
        )  # fmt: skip
        probe.client_pid = client.pid
        arms = list(d.pipeline.arms)
        if mode == "hand":
            await _wait_for(
                lambda: all(d.hub.hand[s].get() is not None for s in arms), 30.0, "hand stream"
            )
            for side in arms:
                d.pipeline.request_engage(side, True)
        await _wait_for(lambda: all(d.pipeline.engaged().values()), 30.0, "both arms engaged")
        await asyncio.sleep(warmup_s)
        probe.profile = cProfile.Profile() if profile else None
        out["recording_off"] = await _window(d, probe, window_s)
        await asyncio.sleep(0.05)  # the next tick turns the profiler off
        if probe.profile is not None:
            print(f"== control thread profile, phase {mode}, recording off ==", file=sys.stderr)
            st = pstats.Stats(probe.profile, stream=sys.stderr)
            st.sort_stats("tottime").print_stats(30)
            probe.profile = None
        await asyncio.to_thread(d._record_action, "start")
        await asyncio.sleep(warmup_s)
        out["recording_on"] = await _window(d, probe, window_s)
        out["recording_on"]["recorder"] = {
            k: v
            for k, v in d.recorder.stats().items()
            if k in ("messages_written", "bytes_written", "chunks", "queue_depth", "drops")
        }
        if not all(d.pipeline.engaged().values()):
            out["warning"] = "an arm disengaged during the measurement"
        out["streams"] = {
            k: {"frames": v["frames"], "rate_hz": v["rate_hz"], "dropped": v["dropped"]}
            for k, v in d.hub.snapshot(time.monotonic_ns()).items()
            if v["frames"]
        }
    finally:
        if client is not None:
            client.terminate()
            client.wait(10)
        await d.shutdown()
        probe.close()
    return out


def _summary(phases: dict[str, Any]) -> dict[str, Any]:
    """Worst case over the four windows, the targets, and the recording overhead."""
    windows = [ph[k] for ph in phases.values() for k in ("recording_off", "recording_on")]

    def worst(path: tuple[str, ...], fn: Callable[..., float] = max) -> float:
        vals = []
        for w in windows:
            v: Any = w
            for key in path:
                v = v.get(key, 0.0) if isinstance(v, dict) else 0.0
            vals.append(float(v))
        return round(fn(vals), 3)

    period_ms = 1e3 / RATE_HZ
    w: dict[str, Any] = {
        "tick_p99_ms": worst(("tick_ms", "p99")),
        "tick_excl_physics_p99_ms": worst(("tick_excl_physics_ms", "p99")),
        "tick_excl_physics_uncontended_p99_ms": worst(("tick_excl_physics_uncontended_ms", "p99")),
        "tick_cpu_p50_ms": worst(("control_thread_per_tick_ms", "cpu", "p50")),
        "tick_cpu_p99_ms": worst(("control_thread_per_tick_ms", "cpu", "p99")),
        "physics_p99_ms": worst(("stage_ms", "physics", "p99")),
        "input_to_command_p50_ms": worst(("input_to_command_ms", "p50")),
        "input_to_command_p99_ms": worst(("input_to_command_ms", "p99")),
        "input_steps_per_s_min": worst(("input_steps_per_s",), min),
        "real_time_factor_min": worst(("real_time_factor",), min),
        "overruns": int(worst(("overruns",), sum)),
        "loop_lag_p99_ms": worst(("loop_lag_ms", "p99")),
        "cpu_percent_process_max": worst(("cpu_percent", "process")),
        "control_thread_run_queue_wait_p99_ms": worst(
            ("control_thread_per_tick_ms", "run_queue_wait", "p99")
        ),
    }
    w["tick_headroom"] = round(period_ms / w["tick_p99_ms"], 2) if w["tick_p99_ms"] else None
    met = {
        "tick_excl_physics_p99": w["tick_excl_physics_p99_ms"]
        <= TARGETS["tick_excl_physics_p99_ms_max"],
        "tick_excl_physics_uncontended_p99": w["tick_excl_physics_uncontended_p99_ms"]
        <= TARGETS["tick_excl_physics_p99_ms_max"],
        "input_to_command_p99": w["input_to_command_p99_ms"]
        <= TARGETS["input_to_command_p99_ms_max"],
        # the loop never runs physics faster than real time to catch up, so the factor is 1
        # when no tick is skipped; the window edges make it read +-1 tick off
        "real_time_factor": w["real_time_factor_min"] >= 0.99 and w["overruns"] == 0,
    }
    overhead = {}
    for name, ph in phases.items():
        off, on = ph["recording_off"], ph["recording_on"]
        overhead[name] = {
            "record_stage_p50_ms": on["stage_ms"]["record"].get("p50"),
            "record_stage_p99_ms": on["stage_ms"]["record"].get("p99"),
            "tick_p50_ms_delta": round(on["tick_ms"]["p50"] - off["tick_ms"]["p50"], 3),
            "recorder_thread_cpu_percent": on["cpu_percent"]["by_thread"].get(
                "mirrorlimb-recorder", 0.0
            ),
            "process_cpu_percent_delta": round(
                on["cpu_percent"]["process"] - off["cpu_percent"]["process"], 1
            ),
        }
    return {"worst": w, "targets": TARGETS, "met": met, "recording_overhead": overhead}


def _commit() -> str | None:
    """The checkout's commit (``+dirty`` when src/ has changes), if this runs from git."""
    here = Path(__file__).resolve().parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", "../src"],
            cwd=here,
            capture_output=True,
            text=True,
        ).stdout.strip()
    except OSError:
        return None
    return (head + ("+dirty" if dirty else "")) or None


def _reference(robot: Any, n_ticks: int) -> dict[str, Any]:
    """The hand phase's work with no daemon around it: a Pipeline ticked back to back on
    simulated time, fed the same UDP hand packets (60 Hz, both arms engaged). Its cost is the
    code's own on this machine at this moment (a shared VM's speed drifts by tens of percent
    between runs); the live windows add waking from sleep, other threads and the GIL."""
    from mirrorlimb import config
    from mirrorlimb.control.pipeline import STAGES, Pipeline
    from mirrorlimb.inputs.hub import InputHub
    from mirrorlimb.synthetic.hand import SyntheticHandSender
    from mirrorlimb.transport.udp import UdpHandReceiver

    cfg = config.replace(config.from_dict({}), teleop__mode_left="hand", teleop__mode_right="hand")
    hub = InputHub()
    pipe = Pipeline(cfg, robot, hub)
    udp = UdpHandReceiver(cfg.udp, hub, token="")
    sender = SyntheticHandSender(token=TOKEN, rate_hz=60.0, script=_hand_script())
    for side in pipe.arms:
        pipe.request_engage(side, True)
    excl: list[int] = []
    period = pipe.period_ns
    t0 = next_pkt = 10**12
    for i in range(n_ticks + 100):
        t = t0 + i * period
        while next_pkt <= t:
            for pkt in sender.packets((next_pkt - t0) / 1e9, next_pkt):
                udp.replay_datagram(pkt, next_pkt)
            next_pkt += 16_666_667
        info = pipe.tick(t)
        if i >= 100:  # past the engage ramps
            excl.append(sum(v for k, v in info.stage_ns.items() if k != "physics"))
    pipe.sim.close()
    assert set(STAGES) >= set(info.stage_ns)
    return {"ticks": n_ticks, "tick_excl_physics_ms": _ms(excl)}


async def main_async(quick: bool, robot_name: str, profile: bool = False) -> dict[str, Any]:
    from mirrorlimb.robots import load_robot

    window_s = (1 if quick else 5) * PERIOD_S
    tmp = Path(tempfile.mkdtemp(prefix="mirrorlimb-bench-"))
    os.environ.setdefault("MIRRORLIMB_DATA_DIR", str(tmp / "data"))  # its own certificate
    t0 = time.perf_counter()
    robot = load_robot(robot_name)
    load_s = time.perf_counter() - t0
    phases: dict[str, Any] = {}
    reference = _reference(robot, 500 if quick else 2000)
    try:
        for mode in ("handle", "hand"):
            phases[mode] = await run_phase(
                mode, robot, window_s, tmp / "rec", 0.5 if quick else 1.0, profile
            )
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {
        "benchmark": "pipeline",
        "quick": quick,
        "profiled": profile,
        "robot": robot_name,
        "commit": _commit(),
        "rate_hz": RATE_HZ,
        "on_input": ON_INPUT,
        "offline_reference_hand": reference,
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_avg_1m": round(os.getloadavg()[0], 2),
        },
        "robot_load_s": round(load_s, 2),
        "summary": _summary(phases),
        "phases": phases,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--loop", choices=("uvloop", "asyncio"), default="uvloop",
        help="the daemon's event loop (serve's default: uvloop)",
    )  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="3 s windows instead of 15 s")
    ap.add_argument("--robot", default="g1_dex", help="robot with two arms and two hands")
    ap.add_argument(
        "--profile", action="store_true", help="cProfile the control thread (to stderr)"
    )
    ap.add_argument(
        "--no-on-input",
        action="store_true",
        help="control.on_input = false: commands on the tick grid only (the before figure)",
    )
    ap.add_argument(
        "--channel", choices=("websocket", "socketio"), default="websocket",
        help="how the controller operator sends: the input socket (the page's way) or "
        "Socket.IO events",
    )  # fmt: skip
    ap.add_argument("--client", nargs=5, metavar=("MODE", "PORT", "UDP", "CA", "SECONDS"),
                    help=argparse.SUPPRESS)  # fmt: skip
    args = ap.parse_args(argv)
    os.environ[CHANNEL_ENV] = args.channel  # (read by the operator process)
    if args.client:
        mode, port, udp_port, cafile, secs = args.client
        asyncio.run(_client(mode, int(port), int(udp_port), cafile, float(secs)))
        return 0
    global ON_INPUT
    ON_INPUT = not args.no_on_input
    from mirrorlimb import config
    from mirrorlimb.commands import run_loop

    # the daemon on the event loop `mirrorlimb serve` runs (uvloop; --loop asyncio: asyncio's)
    cfg = config.load(overrides={"server.event_loop": args.loop})
    result = run_loop(cfg, main_async(args.quick, args.robot, args.profile))
    result["event_loop"] = args.loop
    result["channel"] = args.channel
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
