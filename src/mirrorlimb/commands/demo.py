"""``mirrorlimb demo``: the whole pipeline with a synthetic operator, no headset needed.

Starts the real daemon on loopback (HTTPS + Socket.IO, UDP, control loop, recorder), records
from its first tick, and runs the synthetic operator, in a process of its own, against it over
the real protocols: it looks at the scene (``/api/status``) and does the robot's task (pick the
can, put it on the plate) with the controller (Socket.IO over TLS); then, with a dexterous
hand, it stops that episode, resets the scene, starts another and does the task with hand
tracking (authenticated UDP hand packets, engaged through the HTTP API). Prints each episode's
outcome as recorded in it (judged from the simulated objects) and exits 0.
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import logging
import multiprocessing
from typing import Any

from mirrorlimb import config
from mirrorlimb.commands import overrides_from_args, run_loop
from mirrorlimb.errors import MirrorlimbError
from mirrorlimb.synthetic.operator import OperatorReport


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-hands", action="store_true", help="only the controller phase (shorter)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")


async def run_demo(cfg: config.Config, *, hands: bool = True) -> dict[str, Any]:
    """Run the demo; returns the summary (what ``mirrorlimb demo`` prints). Each episode's
    outcome is the one recorded in it, judged from the simulated object poses."""
    from mirrorlimb.daemon import Daemon
    from mirrorlimb.episodes.reader import read_metadata, read_outcome
    from mirrorlimb.episodes.summary import summarize

    banner = io.StringIO()
    daemon = Daemon(cfg, record_on_start=True, out=banner)
    await daemon.start()
    try:
        assert daemon.web is not None and daemon.udp is not None and daemon.cert is not None
        report = await _run_operator(
            daemon.web.port, daemon.udp.port, daemon.token, str(daemon.cert.path), hands
        )
        status = daemon.status()
    finally:
        await daemon.shutdown()
    episodes = []
    for phase, path in zip(report.phases, daemon.episodes, strict=False):
        info = summarize(path)
        meta = read_metadata(path)
        episodes.append(
            {
                "phase": phase,
                "file": str(path),
                "task": meta.get("task"),
                "outcome": read_outcome(path),
                "duration_s": info.get("duration_s"),
                "messages": info.get("messages"),
                "latency_ms": info.get("latency_ms", {}),
            }
        )
    return {
        "robot": daemon.robot.name,
        "operator": {
            "phases": report.phases,
            "controller_frames_sent": report.controller_frames,
            "hand_packets_sent": report.hand_packets,
        },
        "streams": status["streams"],
        "control": status["control"],
        "gate": {
            side: {k: v for k, v in counts.items() if v} for side, counts in status["gate"].items()
        },
        "episodes": episodes,
    }


async def _run_operator(
    port: int, udp_port: int, token: str, cafile: str | None, hands: bool
) -> OperatorReport:
    """The synthetic operator in a process of its own, like a headset on another machine: in the
    daemon's process its Python would compete with the control thread for the interpreter lock
    and show up in the demo's tick and latency figures. It engages through ``POST /api/engage``.
    """
    from mirrorlimb.synthetic.operator import demo_operator_process

    ctx = multiprocessing.get_context("spawn")  # no fork of a process with running threads
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(
        target=demo_operator_process,
        args=("127.0.0.1", port, udp_port, token, cafile, hands, send),
        name="mirrorlimb-demo-operator",
        daemon=True,
    )
    proc.start()
    send.close()
    # both phases (about 15 s each), the interpreter's start-up and a wide margin
    await asyncio.to_thread(proc.join, 180.0)
    if proc.is_alive():
        proc.terminate()
        await asyncio.to_thread(proc.join, 5.0)
        raise MirrorlimbError("the demo operator did not finish in time")
    msg = recv.recv() if recv.poll() else None
    recv.close()
    if isinstance(msg, OperatorReport):
        return msg
    raise MirrorlimbError(f"the demo operator failed (exit code {proc.exitcode}): {msg}")


def _print_summary(s: dict[str, Any]) -> None:
    c = s["control"]
    print(
        f"demo finished: robot {s['robot']}, operator phases {', '.join(s['operator']['phases'])}"
    )
    print(
        f"  operator sent {s['operator']['controller_frames_sent']} controller frames, "
        f"{s['operator']['hand_packets_sent']} hand packets"
    )
    for name, st in s["streams"].items():
        if st["frames"] or st["dropped"]:
            print(f"  stream {name}: {st['frames']} frames, {st['dropped']} dropped")
    print(
        f"  control: {c['ticks']} ticks at {c['rate_hz']} Hz, tick p50 {c['tick_ms_p50']} ms "
        f"p99 {c['tick_ms_p99']} ms, real-time factor {c['real_time_factor']}"
    )
    for side, counts in s["gate"].items():
        if counts:
            print(f"  gate {side}: " + ", ".join(f"{k} {v}" for k, v in sorted(counts.items())))
    for ep in s["episodes"]:
        out = ep["outcome"] or {}
        if out.get("success"):
            verdict = f"SUCCESS in {out.get('time_to_success_s')} s"
        else:
            verdict = f"not done (state {out.get('state', 'unknown')})"
        print(f"  episode ({ep['phase']}): {ep['task'] or 'no task'}: {verdict}")
        lat = ep.get("latency_ms", {}).get("metrics.input_to_command_ms")
        if lat:
            print(f"    input-to-command latency p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms")
        print(f"    {ep['file']} ({ep['duration_s']:.1f} s, {ep['messages']} messages)")
        print(f"    replay it: mirrorlimb replay {ep['file']} --check")


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    overrides = {
        "server.host": "127.0.0.1",
        "server.port": 0,
        "udp.host": "127.0.0.1",
        "udp.port": 0,
        **overrides_from_args(args),
    }
    cfg = config.load(args.config, overrides)
    summary = run_loop(cfg, run_demo(cfg, hands=not args.no_hands))
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        _print_summary(summary)
    return 0
