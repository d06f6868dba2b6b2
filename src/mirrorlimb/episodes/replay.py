"""Replay a recorded episode through the same pipeline, on a simulated clock.

An episode's ``/input/raw`` holds every wire payload the daemon took in (Socket.IO frames as
their JSON text, UDP datagrams as bytes) with its receive time. Replay feeds them through the
same socket-free decoders (:func:`mirrorlimb.inputs.webxr.ingest_payload`,
:meth:`mirrorlimb.inputs.udp.HandStream.replay_datagram`) into a
fresh :class:`~mirrorlimb.inputs.hub.InputHub`, and runs
:class:`~mirrorlimb.control.pipeline.Pipeline` at the recorded tick times, as fast as it goes.

Exactness: every recorded tick (``/command/joints``) carries the hub's ingest count it saw;
before replaying that tick, payloads are fed until the replayed hub has taken in the same number
of samples, so each tick sees exactly the samples it saw live. Control steps on input arrival
between ticks (``/command/input``, ``control.on_input``) are replayed in the file's order the
same way, each at its recorded time and physics substep (``Pipeline.react``), and checked like
ticks. The pipeline starts from the
state recorded in the episode's metadata (``initial_state``: commanded and simulated joints and
what each stage carries into its next step, :meth:`Pipeline.carry_state`; the UDP stream's
sequence, clock and last pose, :meth:`HandStream.carry_state`), and engage and
scene-reset requests from the page or the API are applied at the ticks that recorded them.
An episode therefore replays identically wherever in a session it opened, an arm engaged or
not: same input, same commands (the check's default tolerance is 1e-9 rad). Files recorded
before the carried state was (no ``carry`` key) start from fresh stages: exact when the
episode opened with the daemon (``serve --record``, ``demo``), not always otherwise.
"""

from __future__ import annotations

import base64
import json
import math
import tempfile
import time
import tomllib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from mirrorlimb import __version__, config
from mirrorlimb.control.pipeline import Pipeline, TickInfo
from mirrorlimb.episodes.reader import EpisodeReader, read_metadata
from mirrorlimb.episodes.writer import Recorder
from mirrorlimb.errors import RecordingError
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.inputs.udp import HandStream
from mirrorlimb.inputs.webxr import ingest_payload
from mirrorlimb.robots import load_robot
from mirrorlimb.wire.webxr import SOURCE_HANDLE, STREAM_HAND, STREAM_HANDLE

DEFAULT_TOLERANCE_RAD = 1e-9
TICK = "/command/joints"
INPUT_STEP = "/command/input"
RAW = "/input/raw"


@dataclass
class Mismatch:
    tick: int
    t_ns: int
    joint: str
    recorded: float
    replayed: float


@dataclass
class ReplayResult:
    """What a replay did; ``ok`` is False when ``--check`` found a difference."""

    file: str
    robot: str
    ticks: int = 0
    raw_payloads: int = 0
    max_abs_diff_rad: float = 0.0
    mismatched_ticks: int = 0
    first_mismatches: list[Mismatch] = field(default_factory=list)
    sim_duration_s: float = 0.0
    wall_s: float = 0.0
    out: str | None = None
    starved_ticks: int = 0
    input_steps: int = 0  # control steps on input arrival (checked like ticks)

    @property
    def speed_x(self) -> float:
        return self.sim_duration_s / self.wall_s if self.wall_s > 0 else math.inf

    @property
    def ok(self) -> bool:
        return self.mismatched_ticks == 0 and self.starved_ticks == 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "file": self.file,
            "robot": self.robot,
            "ticks": self.ticks,
            "input_steps": self.input_steps,
            "raw_payloads": self.raw_payloads,
            "duration_s": round(self.sim_duration_s, 3),
            "wall_s": round(self.wall_s, 3),
            "speed_x_real_time": round(self.speed_x, 1),
            "max_abs_diff_rad": self.max_abs_diff_rad,
            "mismatched_ticks": self.mismatched_ticks,
            "starved_ticks": self.starved_ticks,
            "out": self.out,
        }


class _Topics:
    """Some topics of one episode read in a single pass over the file.

    :meth:`next` returns the next message, in file order, of one topic or of any of a few
    (``(topic, log_time_ns, message)``, or None at the end); messages of the other topics read
    on the way wait in their queues. Parsing the file once instead of once per topic cuts the
    reading cost of a replay.
    """

    def __init__(self, path: Path, topics: tuple[str, ...]) -> None:
        self._it = EpisodeReader(path).messages(set(topics))
        self._queues: dict[str, deque[tuple[int, int, bytes]]] = {t: deque() for t in topics}
        self._seq = 0

    def next(self, *topics: str) -> tuple[str, int, dict[str, Any]] | None:
        queues = self._queues
        while True:
            best: str | None = None
            for t in topics:
                q = queues[t]
                if q and (best is None or q[0][0] < queues[best][0][0]):
                    best = t
            if best is not None:
                _, t_ns, data = queues[best].popleft()
                return best, t_ns, orjson.loads(data)
            got = next(self._it, None)
            if got is None:
                return None
            self._seq += 1
            queues[got[0]].append((self._seq, got[1], got[2]))


def _ingest(hub: InputHub, source: str, payload: bytes | str, recv_ns: int, max_bytes: int) -> None:
    """``ingest_payload``, and an input the decoders fail on with something other than a
    ProtocolError is dropped as ``internal``, as the live server does (it was recorded)."""
    try:
        ingest_payload(hub, source, payload, recv_ns, max_bytes)
    except Exception:
        hub.stats[STREAM_HANDLE if source == SOURCE_HANDLE else STREAM_HAND].dropped("internal")


def _raw_payload(msg: dict[str, Any]) -> bytes | str:
    if msg.get("encoding") == "base64":
        return base64.b64decode(msg["payload"])
    return str(msg["payload"])


def replay(
    path: str | Path,
    *,
    out: str | Path | None = None,
    check: bool = False,
    tolerance_rad: float = DEFAULT_TOLERANCE_RAD,
    max_reported: int = 10,
    on_tick: Callable[[TickInfo], None] | None = None,
) -> ReplayResult:
    """Re-run ``path``'s input through the pipeline; compare commands when ``check``.

    ``on_tick`` (benchmarks, tests) sees each tick's :class:`~mirrorlimb.control.pipeline.TickInfo`
    right after the tick (the pipeline reuses it: read, do not keep).
    """
    src = Path(path)
    meta = read_metadata(src)
    try:
        cfg = config.from_dict(tomllib.loads(meta["config"]))
    except (KeyError, tomllib.TOMLDecodeError) as exc:
        raise RecordingError(f"{src}: the recorded configuration cannot be read: {exc}") from exc
    robot = load_robot(meta.get("robot", cfg.robot), cfg.sim)
    result = ReplayResult(file=str(src), robot=robot.name)
    hub = InputHub()
    pipeline = Pipeline(cfg, robot, hub)
    base = 0
    state: dict[str, Any] = {}
    if "initial_state" in meta:
        state = json.loads(meta["initial_state"])
        scene = json.loads(meta["scene"]) if "scene" in meta else None
        pipeline.restore(state, scene)
        base = int(state.get("ingest_count", 0))
    udp = HandStream(cfg.udp, hub)
    if "udp" in state:
        udp.restore_carry(state["udp"])  # the stream's sequence, clock and last pose
    names = robot.joint_names

    recorder: Recorder | None = None
    tmpdir: tempfile.TemporaryDirectory[str] | None = None
    if out is not None:
        tmpdir = tempfile.TemporaryDirectory(prefix="mirrorlimb-replay-", dir=Path(out).parent)
        rcfg = config.replace(cfg, record__dir=tmpdir.name)
        recorder = Recorder(
            rcfg.record,
            robot=robot.name,
            config_text=meta["config"],
            version=__version__,
            extra_metadata={"replayed_from": src.name, "joint_names": json.dumps(list(names))},
        )
        recorder.start(metadata={"initial_state": pipeline.initial_state()})
        pipeline.recorder = recorder

    topics = _Topics(src, (TICK, INPUT_STEP, RAW))
    max_bytes = cfg.server.max_message_bytes
    t_first: int | None = None
    t_last = 0
    wall0 = time.perf_counter()
    try:
        while (step := topics.next(TICK, INPUT_STEP)) is not None:
            topic, t_ns, cmd = step
            target = int(cmd.get("ingest_count", 0)) - base
            while hub.ingest_count < target:
                nxt = topics.next(RAW)
                if nxt is None:
                    break
                _, recv_ns, raw = nxt
                payload = _raw_payload(raw)
                source = str(raw.get("source", ""))
                if recorder is not None:
                    recorder.write_raw(source, recv_ns, payload)
                if source == "udp":
                    udp.replay_datagram(
                        payload if isinstance(payload, bytes) else payload.encode(), recv_ns
                    )
                else:
                    _ingest(hub, source, payload, recv_ns, max_bytes)
                result.raw_payloads += 1
            if hub.ingest_count != target:
                result.starved_ticks += 1
            if topic == INPUT_STEP:  # a control step on input arrival, between two ticks
                pipeline.react(t_ns, substep=int(cmd.get("substep", 0)), force=True)
                result.input_steps += 1
                if check:
                    _compare(result, cmd, pipeline.q_cmd, names, t_ns, tolerance_rad, max_reported)
                continue
            if cmd.get("reset") is not None:  # a scene reset recorded with this tick
                pipeline.queue_reset(int(cmd["reset"]))
            for arm, on in (cmd.get("engage") or {}).items():
                pipeline.request_engage(arm, bool(on))
            info = pipeline.tick(t_ns)
            if on_tick is not None:
                on_tick(info)
            if t_first is None:
                t_first = t_ns
            t_last = t_ns
            if check:
                _compare(result, cmd, pipeline.q_cmd, names, t_ns, tolerance_rad, max_reported)
            result.ticks += 1
    finally:
        result.wall_s = time.perf_counter() - wall0
        if recorder is not None:
            written = recorder.stop()
            recorder.close()
            if written is not None and out is not None:
                Path(written).replace(out)
                result.out = str(out)
        if tmpdir is not None:
            tmpdir.cleanup()
        pipeline.sim.close()
    if t_first is not None:
        result.sim_duration_s = (t_last - t_first) / 1e9 + pipeline.period_s
    return result


def _compare(
    result: ReplayResult,
    cmd: dict[str, Any],
    q: np.ndarray,
    names: tuple[str, ...],
    t_ns: int,
    tol: float,
    max_reported: int,
) -> None:
    position = cmd["position"]
    if type(position) is list and position == q.tolist():  # the usual case: identical
        result.max_abs_diff_rad = max(result.max_abs_diff_rad, 0.0)
        return
    if None in position:
        position = [np.nan if v is None else v for v in position]
    recorded = np.array(position, dtype=np.float64)
    if recorded.shape != q.shape:
        raise RecordingError(
            f"tick {result.ticks}: recorded command has {recorded.size} joints, "
            f"this robot has {q.size}"
        )
    diff = np.abs(recorded - q)
    diff[np.isnan(diff)] = np.inf
    worst = float(diff.max()) if diff.size else 0.0
    result.max_abs_diff_rad = max(result.max_abs_diff_rad, worst)
    if worst > tol:
        result.mismatched_ticks += 1
        if len(result.first_mismatches) < max_reported:
            j = int(np.argmax(diff))
            result.first_mismatches.append(
                Mismatch(result.ticks, t_ns, names[j], float(recorded[j]), float(q[j]))
            )


def format_diff(result: ReplayResult) -> str:
    """A readable account of where a checked replay differed."""
    lines = [
        f"replay differs from the recording: {result.mismatched_ticks} of {result.ticks} ticks "
        f"(largest difference {result.max_abs_diff_rad:.3g} rad)"
    ]
    if result.starved_ticks:
        lines.append(
            f"{result.starved_ticks} ticks could not be fed the samples they saw live "
            "(the recording lost /input/raw messages, or a decoder rejected what it accepted live)"
        )
    for m in result.first_mismatches:
        lines.append(
            f"  tick {m.tick} (t={m.t_ns / 1e9:.3f} s): {m.joint} recorded {m.recorded:.6f}, "
            f"replayed {m.replayed:.6f} (diff {abs(m.recorded - m.replayed):.3g})"
        )
    return "\n".join(lines)
