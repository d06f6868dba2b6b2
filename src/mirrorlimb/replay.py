"""Replay a recorded episode through the same pipeline, on a simulated clock.

An episode's ``/input/raw`` holds every wire payload the daemon took in (Socket.IO frames as
their JSON text, UDP datagrams as bytes) with its receive time. Replay feeds them through the
same decoders (``transport.web.ingest_payload``, ``UdpHandReceiver.replay_datagram``) into a
fresh :class:`~mirrorlimb.transport.streams.InputHub`, and runs
:class:`~mirrorlimb.pipeline.Pipeline` at the recorded tick times, as fast as it goes.

Exactness: every recorded tick (``/command/joints``) carries the hub's ingest count it saw;
before replaying that tick, payloads are fed until the replayed hub has taken in the same number
of samples, so each tick sees exactly the samples it saw live. The pipeline starts from the
state recorded in the episode's metadata (``initial_state``: commanded and simulated joints),
and engage requests from the page or the API are applied at the ticks that recorded them.
An episode that starts with the daemon (``serve --record``, ``demo``) or while both arms are
disengaged therefore replays identically: same input, same commands (the check's default
tolerance is 1e-9 rad). One started while an arm is engaged starts with teleop and gate state
replay cannot know (engage anchors, filters); its first engaged motion may then differ.
"""

from __future__ import annotations

import base64
import json
import math
import mmap
import struct
import tempfile
import time
import tomllib
import zlib
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
import zstandard
from mcap.opcode import Opcode

from mirrorlimb import __version__, config
from mirrorlimb.errors import RecordingError
from mirrorlimb.pipeline import Pipeline, TickInfo
from mirrorlimb.record import Recorder, _open_reader
from mirrorlimb.robots import load_robot
from mirrorlimb.transport.streams import InputHub
from mirrorlimb.transport.udp import UdpHandReceiver
from mirrorlimb.transport.web import SOURCE_HANDLE, STREAM_HAND, STREAM_HANDLE, ingest_payload

DEFAULT_TOLERANCE_RAD = 1e-9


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
            "raw_payloads": self.raw_payloads,
            "duration_s": round(self.sim_duration_s, 3),
            "wall_s": round(self.wall_s, 3),
            "speed_x_real_time": round(self.speed_x, 1),
            "max_abs_diff_rad": self.max_abs_diff_rad,
            "mismatched_ticks": self.mismatched_ticks,
            "starved_ticks": self.starved_ticks,
            "out": self.out,
        }


def read_metadata(path: str | Path) -> dict[str, str]:
    """The episode's ``mirrorlimb`` metadata record (written before any message)."""
    reader = _open_reader(path)
    for _ in reader.messages():
        break
    if not reader.metadata:
        raise RecordingError(f"{path}: no mirrorlimb metadata record (not a MirrorLimb episode)")
    return reader.metadata


_U8_U64 = struct.Struct("<BQ")
_CHANNEL_HEAD = struct.Struct("<HHI")  # id, schema id, topic length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size and CRC, compression len
_MAGIC = b"\x89MCAP0\r\n"


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "":
        return data
    if compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]  # mcap needs it; MirrorLimb writes zstd

        return bytes(lz4.frame.decompress(data))
    raise ValueError(f"unknown chunk compression {compression!r}")


def _episode_messages(path: Path, topics: set[str]) -> Iterator[tuple[str, int, bytes]]:
    """``(topic, log_time_ns, data)`` of ``topics`` in file order, stopping quietly at a torn
    tail: what ``EpisodeReader.messages`` yields, read straight from a memory map with
    ``struct`` (the MCAP record framing: opcode u8, length u64, body) instead of mcap's
    stream reader, which parses every record field by field and was most of a replay's
    reading time. Chunks are decompressed whole and their CRC checked."""
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        except ValueError:  # an empty file
            return
    with mm:
        end = len(mm)
        if mm[: len(_MAGIC)] != _MAGIC:
            return
        pos = len(_MAGIC)
        while pos + 9 <= end:
            opcode, length = _U8_U64.unpack_from(mm, pos)
            body = pos + 9
            pos = body + length
            if pos > end:
                return  # a torn tail: everything before it is intact
            if opcode == Opcode.CHUNK:
                try:
                    _, _, size, crc, n = _CHUNK_HEAD.unpack_from(mm, body)
                    at = body + _CHUNK_HEAD.size
                    compression = mm[at : at + n].decode()
                    (n_records,) = struct.unpack_from("<Q", mm, at + n)
                    start = at + n + 8
                    if start + n_records > pos:
                        return
                    data = _decompress(compression, mm[start : start + n_records], size)
                    if len(data) != size or (crc and zlib.crc32(data) != crc):
                        return
                    inner = _chunk_messages(data, channels, topics)
                except (ValueError, struct.error, zstandard.ZstdError):
                    return
                yield from inner
            elif opcode == Opcode.MESSAGE:
                channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(mm, body)
                topic = channels.get(channel_id)
                if topic is not None and topic in topics:
                    yield topic, log_time, mm[body + _MESSAGE_HEAD.size : pos]
            elif opcode == Opcode.CHANNEL:
                channel_id, _, n = _CHANNEL_HEAD.unpack_from(mm, body)
                at = body + _CHANNEL_HEAD.size
                channels[channel_id] = mm[at : at + n].decode()
            elif opcode in (Opcode.FOOTER, Opcode.DATA_END):
                return


def _chunk_messages(
    data: bytes, channels: dict[int, str], topics: set[str]
) -> list[tuple[str, int, bytes]]:
    """The wanted messages of one decompressed chunk (its channel records update
    ``channels``); raises ``struct.error`` / ``ValueError`` on a malformed chunk."""
    out: list[tuple[str, int, bytes]] = []
    pos = 0
    end = len(data)
    while pos < end:
        opcode, length = _U8_U64.unpack_from(data, pos)
        body = pos + 9
        pos = body + length
        if pos > end:
            raise ValueError("chunk record runs past the chunk")
        if opcode == Opcode.MESSAGE:
            channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, body)
            topic = channels.get(channel_id)
            if topic is not None and topic in topics:
                out.append((topic, log_time, data[body + _MESSAGE_HEAD.size : pos]))
        elif opcode == Opcode.CHANNEL:
            channel_id, _, n = _CHANNEL_HEAD.unpack_from(data, body)
            start = body + _CHANNEL_HEAD.size
            channels[channel_id] = data[start : start + n].decode()
    return out


class _TwoTopics:
    """Two topics of one episode read in a single pass over the file.

    :meth:`next` returns the next message of one topic (``(log_time_ns, message)``, or None at
    the end); messages of the other topic read on the way wait in a queue. Parsing the file
    once instead of once per topic halves the reading cost of a replay.
    """

    def __init__(self, path: Path, topics: tuple[str, str]) -> None:
        self._it = _episode_messages(path, set(topics))
        self._queues: dict[str, deque[tuple[int, bytes]]] = {t: deque() for t in topics}

    def next(self, topic: str) -> tuple[int, dict[str, Any]] | None:
        queue = self._queues[topic]
        while not queue:
            got = next(self._it, None)
            if got is None:
                return None
            self._queues[got[0]].append((got[1], got[2]))
        t_ns, data = queue.popleft()
        return t_ns, orjson.loads(data)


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

    ``on_tick`` (benchmarks, tests) sees each tick's :class:`~mirrorlimb.pipeline.TickInfo`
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
    if "initial_state" in meta:
        state = json.loads(meta["initial_state"])
        pipeline.restore(state)
        base = int(state.get("ingest_count", 0))
    udp = UdpHandReceiver(cfg.udp, hub, token="")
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

    topics = _TwoTopics(src, ("/command/joints", "/input/raw"))
    max_bytes = cfg.server.max_message_bytes
    t_first: int | None = None
    t_last = 0
    wall0 = time.perf_counter()
    try:
        while (tick := topics.next("/command/joints")) is not None:
            t_ns, cmd = tick
            target = int(cmd.get("ingest_count", 0)) - base
            while hub.ingest_count < target:
                nxt = topics.next("/input/raw")
                if nxt is None:
                    break
                recv_ns, raw = nxt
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
