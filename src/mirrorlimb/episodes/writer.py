"""MCAP episode recorder: one file per episode, written on its own thread.

The producer side (:meth:`Recorder.write`, :meth:`Recorder.write_raw`,
:meth:`Recorder.write_image`) appends a tuple to a bounded queue and returns: it never touches
the disk, never serialises, never blocks and never raises. A full queue drops the message and
counts it per topic (``stats()["dropped_overflow"]``). The writer thread serialises to JSON,
checks per-channel log-time order, and writes zstd-compressed chunks.

A chunk is closed, and the file flushed, when the chunk holds ``record.chunk_bytes`` of
uncompressed records or is ``record.chunk_max_age_s`` old, whichever comes first. A process
killed with SIGKILL therefore loses at most about ``chunk_max_age_s`` plus the queue backlog;
:func:`mirrorlimb.episodes.reader.read_episode` and
:func:`mirrorlimb.episodes.summary.summarize` read such a file up to its last whole chunk.

A write error (full disk, vanished directory) stops the episode: the error text goes to
``stats()["error"]`` and is logged once, later writes return False and are counted in
``dropped_failed``, and the file keeps every chunk written before the error.

Ownership: ``write`` hands the message object over to the writer thread. Do not mutate it (or
arrays inside it) afterwards; pass copies of reused buffers (``arr.copy()`` or ``tolist()``).
"""

from __future__ import annotations

import base64
import contextlib
import dataclasses
import datetime as dt
import json
import logging
import math
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import IO, Any, Final

import numpy as np
import orjson
from mcap.exceptions import McapError
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType, Writer

from mirrorlimb import priority
from mirrorlimb.config import RecordConfig
from mirrorlimb.episodes import topics as mcap_schemas
from mirrorlimb.episodes.reader import METADATA_NAME
from mirrorlimb.errors import RecordingError
from mirrorlimb.logs import RateLimitedLog
from mirrorlimb.wire.schema import HandFrame, HandleFrame, encode_hand_frame, encode_handle_frame

log = logging.getLogger(__name__)

#: Metadata record written when an episode finishes: the recorder's losses (JSON counts).
STATS_METADATA_NAME: Final = "mirrorlimb.stats"
PROFILE: Final = ""  # JSON + JSON Schema: no MCAP profile
_COMPRESSION: Final[Mapping[str, CompressionType]] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_POLL_S: Final = 0.002  # writer thread idle poll; bounds the delay of a wake-up
_YIELD_EVERY_NS: Final = 200_000  # writer thread releases the GIL this often while busy
# With a pacer (the daemon's control loop), work starts only with this much room before the
# next tick: one message (the largest, a hand frame, takes ~60 us), closing a chunk (~1 ms:
# mcap writes its message indexes in Python).
_MESSAGE_GIL_NS: Final = 300_000
_CHUNK_GIL_NS: Final = 2_000_000
_MAX_TIME_NS: Final = 1 << 63
_RECORD_OVERHEAD_BYTES: Final = 31  # MCAP message record header (opcode, length, fields)

_NAME_RE = re.compile(r"^(?P<robot>.+)_(?P<stamp>\d{8}-\d{6})_(?P<index>\d{3,})\.mcap$")

Opener = Callable[[Path], IO[bytes]]

# Queue item kinds (first tuple element after topic is the log time).
_DICT: Final = 0
_RAW: Final = 1
_IMAGE: Final = 2


def _open_exclusive(path: Path) -> IO[bytes]:
    return open(path, "xb")  # the recorder owns and closes it


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(obj)).decode("ascii")
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict):
        return to_dict()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


_ORJSON_OPTIONS: Final = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _has_nonfinite(obj: Any) -> bool:
    """Whether a JSON-ready tree holds a NaN or infinity (which JSON writes as null)."""
    if isinstance(obj, float):
        return not math.isfinite(obj)
    if isinstance(obj, dict):
        return any(_has_nonfinite(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        try:  # a list of numbers: one C-level sum says "all finite" almost always
            if math.isfinite(sum(obj)):
                return False
        except TypeError:
            pass
        return any(_has_nonfinite(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return obj.dtype.kind in "fc" and not bool(np.isfinite(obj).all())
    if isinstance(obj, np.floating):
        return not math.isfinite(float(obj))
    return False


def _message_object(kind: int, log_time_ns: int, a: Any, b: Any) -> Any:
    """The JSON-ready object of one queue item (writer thread)."""
    if kind == _RAW:
        if isinstance(a, str):
            return {"source": b, "recv_ns": log_time_ns, "encoding": "json", "payload": a}
        text = base64.b64encode(bytes(a)).decode("ascii")
        return {"source": b, "recv_ns": log_time_ns, "encoding": "base64", "payload": text}
    if kind == _IMAGE:
        return {
            "timestamp": mcap_schemas.stamp(log_time_ns),
            "frame_id": b,
            "data": base64.b64encode(bytes(a)).decode("ascii"),
            "format": "jpeg",
        }
    if isinstance(a, HandleFrame):
        return encode_handle_frame(a)
    if isinstance(a, HandFrame):
        return encode_hand_frame(a)
    msg = mcap_schemas.message_of(a)  # a control record: serialised here, off the control thread
    if msg is not None:
        return msg
    if callable(a):  # a deferred builder: called here, off the control thread
        a = a()
    to_dict = getattr(a, "to_dict", None)
    if callable(to_dict):
        return to_dict()
    if isinstance(a, tuple) and hasattr(a, "_asdict"):  # a NamedTuple
        return a._asdict()
    return a


def _encode(kind: int, log_time_ns: int, a: Any, b: Any) -> tuple[bytes, bool]:
    """JSON bytes of one queue item, and whether non-finite numbers were turned into null.

    orjson (~8x the standard library's speed on float-heavy messages, the writer thread's main
    cost) writes NaN and infinity as null; only a message that has a null at all is searched
    for them, to count it. Decoded input (frames, raw payloads) is finite by construction.
    """
    msg = _message_object(kind, log_time_ns, a, b)
    data = orjson.dumps(msg, default=_json_default, option=_ORJSON_OPTIONS)
    if kind != _DICT or isinstance(a, (HandleFrame, HandFrame)) or b"null" not in data:
        return data, False
    return data, _has_nonfinite(msg)


def episode_name(robot: str, wall_ns: int, index: int) -> str:
    """``<robot>_<YYYYmmdd-HHMMSS>_<index:03d>.mcap`` (UTC)."""
    when = dt.datetime.fromtimestamp(wall_ns / 1e9, tz=dt.UTC)
    return f"{robot}_{when:%Y%m%d-%H%M%S}_{index:03d}.mcap"


def next_index(directory: Path, robot: str) -> int:
    """One more than the highest episode index of ``robot`` in ``directory`` (1 if none)."""
    best = 0
    with contextlib.suppress(OSError):
        for p in directory.iterdir():
            m = _NAME_RE.match(p.name)
            if m is not None and m.group("robot") == robot:
                best = max(best, int(m.group("index")))
    return best + 1


class _Episode:
    """State of one open episode, owned by the writer thread after start()."""

    def __init__(self, path: Path, stream: IO[bytes], writer: Writer) -> None:
        self.path = path
        self.stream = stream
        self.writer = writer
        self.channels: dict[str, int] = {}
        self.schemas: dict[str, int] = {}
        self.last_log_ns: dict[int, int] = {}
        self.chunk_bytes = 0
        self.chunk_opened_s = 0.0
        self.stop_requested = False
        self.final_metadata: dict[str, str] = {}
        self.finished = False


class Recorder:
    """Records episodes to MCAP files in ``cfg.dir``; see the module docstring.

    ``robot``, ``config_text`` (the effective config, TOML) and ``version`` go into the
    ``mirrorlimb`` metadata record, with ``extra_metadata`` (e.g. ``joint_names`` as JSON).
    ``opener`` opens a new episode file exclusively (default ``open(path, "xb")``); tests pass
    fakes that fail or stall.
    """

    def __init__(
        self,
        cfg: RecordConfig,
        *,
        robot: str,
        config_text: str,
        version: str,
        extra_metadata: Mapping[str, str] | None = None,
        opener: Opener | None = None,
    ) -> None:
        if cfg.compression not in _COMPRESSION:
            raise RecordingError(
                f"record.compression = {cfg.compression!r}: must be one of {sorted(_COMPRESSION)}"
            )
        if not robot or "/" in robot:
            raise RecordingError(f"robot name {robot!r}: must be non-empty, without '/'")
        self.cfg = cfg
        self.robot = robot
        self.config_text = config_text
        self.version = version
        self.extra_metadata = dict(extra_metadata or {})
        self._opener: Opener = opener or _open_exclusive
        #: set by the daemon: the writer thread then keeps off the GIL around control ticks
        self.pacer: priority.TickPacer | None = None
        self._queue: deque[tuple[str, int, int, Any, Any]] = deque()
        self._queue_size = cfg.queue_size
        self._known_topics = frozenset(mcap_schemas.TOPIC_SCHEMAS)
        self._accepting = False  # producer fast-path flag
        self._failed = False
        self._lifecycle = threading.Lock()
        self._bad_log = RateLimitedLog(log)
        self._drop_log = RateLimitedLog(log)
        self._stats_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._episode: _Episode | None = None
        self._last_path: Path | None = None
        self._error: str | None = None
        self._reset_counters()

    # ----------------------------------------------------------------------------------------
    # producer side: cheap, never blocks, never raises

    def write(self, topic: str, log_time_ns: int, message: Any) -> bool:
        """Queue ``message`` on ``topic``; it is serialised later on the writer thread.

        ``message`` is a JSON-ready dict (numpy arrays and scalars allowed), a HandleFrame or
        HandFrame, an object with ``to_dict()`` or a NamedTuple, or a zero-argument callable
        returning one of those (a deferred builder, e.g. ``partial(gate_message, "left", d)``).
        NaN/inf become null (counted in ``nonfinite_to_null``).

        ``log_time_ns`` must not decrease per topic (a decrease is clamped and counted).
        Returns False when the message is not recorded: not recording (``idle_writes``), queue
        full (``dropped_overflow``), recording failed (``dropped_failed``), or ``topic`` is not
        an episode topic (``dropped_unknown_topic``).
        """
        if not self._accepting:
            return self._refuse(topic)
        if topic not in self._known_topics and not topic.startswith("/camera/"):
            return self._count_drop(self._dropped_unknown, topic)
        q = self._queue
        if len(q) >= self._queue_size:
            return self._overflow(topic)
        q.append((topic, _DICT, log_time_ns, message, None))
        return True

    def write_raw(self, source: str, recv_ns: int, payload: bytes | str) -> bool:
        """``/input/raw``: a wire payload as received (signature of ``InputHub.raw_sink``).

        ``str`` payloads are stored as text (``encoding: "json"``), bytes as base64.
        """
        if not self._accepting:
            return self._refuse("/input/raw")
        q = self._queue
        if len(q) >= self._queue_size:
            return self._overflow("/input/raw")
        q.append(("/input/raw", _RAW, recv_ns, payload, source))
        return True

    def raw_sink(self, source: str, recv_ns: int, payload: bytes | str) -> None:
        """:meth:`write_raw` typed as ``InputHub.raw_sink`` (``hub.raw_sink = rec.raw_sink``)."""
        self.write_raw(source, recv_ns, payload)

    def write_image(self, camera: str, log_time_ns: int, jpeg: bytes, frame_id: str) -> bool:
        """``/camera/<camera>``: one JPEG image as ``foxglove.CompressedImage``."""
        topic = "/camera/" + camera
        if not self._accepting:
            return self._refuse(topic)
        q = self._queue
        if len(q) >= self._queue_size:
            return self._overflow(topic)
        q.append((topic, _IMAGE, log_time_ns, jpeg, frame_id))
        return True

    def _refuse(self, topic: str) -> bool:
        if self._failed:
            return self._count_drop(self._dropped_failed, topic)
        self._idle_writes += 1  # not a loss: nothing is being recorded
        return False

    def _overflow(self, topic: str) -> bool:
        with self._stats_lock:
            n = self._dropped_overflow.get(topic, 0) + 1
            self._dropped_overflow[topic] = n
        self._drop_log.warning(
            "overflow",
            time.monotonic_ns(),
            "recorder queue full (%d): dropping messages (%s: %d so far)",
            self._queue_size,
            topic,
            n,
        )
        return False

    def _count_drop(self, counter: dict[str, int], topic: str) -> bool:
        with self._stats_lock:
            counter[topic] = counter.get(topic, 0) + 1
        return False

    # ----------------------------------------------------------------------------------------
    # lifecycle

    @property
    def recording(self) -> bool:
        """True between a successful start() and stop() (or a write failure)."""
        return self._accepting

    @property
    def path(self) -> Path | None:
        """The current (or last) episode file."""
        return self._last_path

    def start(self, t_ns: int | None = None, metadata: Mapping[str, Any] | None = None) -> Path:
        """Open a new episode file and start the writer thread; returns its path.

        ``t_ns`` is the wall-clock start time (Unix ns) used in the file name and metadata
        (default: now). ``metadata`` adds this episode's entries to the ``mirrorlimb``
        metadata record (non-string values are stored as JSON text, e.g. the pipeline's
        initial state that replay restores). An episode already open is stopped first.
        Raises RecordingError if the
        directory or file cannot be created (the error is also in ``stats()``).
        """
        with self._lifecycle:
            self._stop_locked()
            wall_ns = time.time_ns() if t_ns is None else int(t_ns)
            self._reset_counters()
            self._error = None
            self._failed = False
            directory = Path(self.cfg.dir)
            try:
                directory.mkdir(parents=True, exist_ok=True)
                episode = self._open_episode(directory, wall_ns, metadata or {})
            except (OSError, McapError, RecordingError) as exc:
                self._fail_text(f"cannot start an episode in {directory}: {exc}")
                raise RecordingError(self._error or str(exc)) from exc
            self._episode = episode
            self._last_path = episode.path
            # A fresh queue per episode: a writer thread that outlived stop()'s timeout keeps
            # its own queue and episode and never takes messages of the next one.
            self._queue = deque()
            self._thread = threading.Thread(
                target=self._run,
                args=(episode, self._queue),
                name="mirrorlimb-recorder",
                daemon=True,
            )
            self._accepting = True
            self._thread.start()
            log.info("recording %s", episode.path)
            return episode.path

    def _open_episode(self, directory: Path, wall_ns: int, metadata: Mapping[str, Any]) -> _Episode:
        index = next_index(directory, self.robot)
        for _ in range(1000):
            path = directory / episode_name(self.robot, wall_ns, index)
            try:
                stream = self._opener(path)
                break
            except FileExistsError:
                index += 1
        else:  # pragma: no cover - a thousand episodes in one second
            raise RecordingError(f"no free episode name in {directory}")
        try:
            writer = Writer(
                stream,
                chunk_size=1 << 62,  # chunks are closed by _run (size or age), never by mcap
                compression=_COMPRESSION[self.cfg.compression],
                index_types=IndexType.ALL,
            )
            writer.start(profile=PROFILE, library=f"mirrorlimb/{self.version}")
            meta = {
                "robot": self.robot,
                "version": self.version,
                "config": self.config_text,
                "config_format": "toml",
                "start_time_ns": str(wall_ns),
                "start_time_utc": dt.datetime.fromtimestamp(wall_ns / 1e9, tz=dt.UTC).isoformat(),
                "episode_index": str(index),
                "log_time_clock": "daemon monotonic or sim clock, ns",
                **self.extra_metadata,
                **{
                    k: v if isinstance(v, str) else json.dumps(v, default=_json_default)
                    for k, v in metadata.items()
                },
            }
            writer.add_metadata(METADATA_NAME, meta)
            episode = _Episode(path, stream, writer)
            for topic in mcap_schemas.TOPIC_SCHEMAS:
                self._channel(episode, topic)
            stream.flush()
        except BaseException:
            with contextlib.suppress(OSError):
                stream.close()
            raise
        return episode

    def stop(
        self, timeout_s: float = 30.0, final_metadata: Mapping[str, Any] | None = None
    ) -> Path | None:
        """Drain the queue, finish the file (summary, indexes, footer); idempotent.

        ``final_metadata`` (e.g. the task's ``outcome``) goes into a second ``mirrorlimb``
        metadata record at the end of the file, which readers merge into the first.

        Blocks until the writer thread is done, at most ``timeout_s`` (a hung disk): call it
        off the event loop. Returns the episode path (also after a write failure: the file
        then ends at its last good chunk), or None if no episode was started.
        """
        with self._lifecycle:
            if final_metadata and self._episode is not None:
                self._episode.final_metadata = {
                    k: v if isinstance(v, str) else json.dumps(v, default=_json_default)
                    for k, v in final_metadata.items()
                }
            return self._stop_locked(timeout_s)

    def _stop_locked(self, timeout_s: float = 30.0) -> Path | None:
        self._accepting = False
        self._failed = False  # after a stop, writes are idle again; the error text stays
        thread = self._thread
        if thread is not None:
            if self._episode is not None:
                self._episode.stop_requested = True
            thread.join(timeout_s)
            if thread.is_alive():
                self._fail_text(
                    f"the writer of {self._last_path} did not finish within {timeout_s} s "
                    "(disk stalled?); the file may lack its summary"
                )
                self._failed = False
            self._thread = None
        self._episode = None
        return self._last_path

    def discard(self) -> None:
        """Stop and delete the current (or last) episode file."""
        with self._lifecycle:
            path = self._stop_locked()
            self._last_path = None
            if path is not None:
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                log.info("discarded %s", path)

    def close(self) -> None:
        """Stop (finishing the file); idempotent."""
        self.stop()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------------------------------
    # stats

    def _reset_counters(self) -> None:
        with self._stats_lock:
            self._written: dict[str, int] = {}
            self._dropped_overflow: dict[str, int] = {}
            self._dropped_failed: dict[str, int] = {}
            self._dropped_unknown: dict[str, int] = {}
            self._dropped_unserialisable: dict[str, int] = {}
            self._clamped: dict[str, int] = {}
            self._nonfinite: dict[str, int] = {}
            self._chunks = 0
            self._bytes = 0
            self._max_queue_depth = 0
        self._idle_writes = 0

    def stats(self) -> dict[str, Any]:
        """JSON-ready snapshot: state, file, counts per topic, drops per reason, error text."""
        with self._stats_lock:
            drops: dict[str, int] = {}
            for counter in (
                self._dropped_overflow,
                self._dropped_failed,
                self._dropped_unknown,
                self._dropped_unserialisable,
            ):
                for topic, n in counter.items():
                    drops[topic] = drops.get(topic, 0) + n
            return {
                "recording": self._accepting,
                "file": None if self._last_path is None else str(self._last_path),
                "error": self._error,
                "messages_written": sum(self._written.values()),
                "written_by_topic": dict(self._written),
                "bytes_written": self._bytes,
                "chunks": self._chunks,
                "queue_depth": len(self._queue),
                "queue_size": self._queue_size,
                "max_queue_depth": self._max_queue_depth,
                "dropped": sum(drops.values()),
                "dropped_by_topic": drops,
                "dropped_overflow": dict(self._dropped_overflow),
                "dropped_failed": dict(self._dropped_failed),
                "dropped_unknown_topic": dict(self._dropped_unknown),
                "dropped_unserialisable": dict(self._dropped_unserialisable),
                "clamped_log_time": dict(self._clamped),
                "nonfinite_to_null": dict(self._nonfinite),
                "idle_writes": self._idle_writes,
            }

    # ----------------------------------------------------------------------------------------
    # writer thread

    def _channel(self, ep: _Episode, topic: str) -> int:
        cid = ep.channels.get(topic)
        if cid is None:
            schema = mcap_schemas.schema_for(topic)
            if schema is None:
                raise KeyError(topic)
            name = mcap_schemas.schema_name(schema)
            sid = ep.schemas.get(name)
            if sid is None:
                sid = ep.writer.register_schema(
                    name=name,
                    encoding=SchemaEncoding.JSONSchema,
                    data=mcap_schemas.schema_bytes(schema),
                )
                ep.schemas[name] = sid
            cid = ep.writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid
            )
            ep.channels[topic] = cid
        return cid

    def _run(self, ep: _Episode, q: deque[tuple[str, int, int, Any, Any]]) -> None:
        # below the control thread and the event loop: the queue absorbs the wait
        priority.lower_current_thread()
        max_age_s = self.cfg.chunk_max_age_s
        chunk_limit = self.cfg.chunk_bytes
        busy_since_ns = time.perf_counter_ns()
        try:
            while True:
                try:
                    item = q.popleft()
                except IndexError:
                    if ep.stop_requested:
                        break
                    if ep.chunk_bytes and time.monotonic() - ep.chunk_opened_s >= max_age_s:
                        self._close_chunk(ep)
                    time.sleep(_POLL_S)
                    busy_since_ns = time.perf_counter_ns()
                    continue
                depth = len(q) + 1
                if depth > self._max_queue_depth:
                    self._max_queue_depth = depth
                pacer = self.pacer
                if pacer is not None:
                    pacer.wait_for_room(_MESSAGE_GIL_NS)
                self._add(ep, item)
                if ep.chunk_bytes >= chunk_limit or (
                    ep.chunk_bytes and time.monotonic() - ep.chunk_opened_s >= max_age_s
                ):
                    if pacer is not None:
                        pacer.wait_for_room(_CHUNK_GIL_NS)
                    self._close_chunk(ep)
                now_ns = time.perf_counter_ns()
                if now_ns - busy_since_ns > _YIELD_EVERY_NS:
                    # Let the control thread take the GIL now rather than after the
                    # interpreter's switch interval (5 ms by default).
                    time.sleep(0)
                    busy_since_ns = time.perf_counter_ns()
            self._finish(ep)
        except Exception as exc:  # thread boundary: any failure stops the episode, loudly
            self._fail(ep, q, exc)

    def _add(self, ep: _Episode, item: tuple[str, int, int, Any, Any]) -> None:
        topic, kind, log_time_ns, a, b = item
        try:
            t = int(log_time_ns)
            if not 0 <= t < _MAX_TIME_NS:
                raise ValueError(f"log time {t} ns is outside [0, 2**63)")
            data, sanitised = _encode(kind, t, a, b)
            cid = self._channel(ep, topic)
        except Exception as exc:  # any bad message (or failing builder) is dropped, counted
            self._count_drop(self._dropped_unserialisable, topic)
            self._bad_log.warning(
                topic,
                time.monotonic_ns(),
                "dropped a %s message: %s: %s",
                topic,
                type(exc).__name__,
                exc,
            )
            return
        if sanitised:
            with self._stats_lock:
                self._nonfinite[topic] = self._nonfinite.get(topic, 0) + 1
        last = ep.last_log_ns.get(cid)
        if last is not None and t < last:
            t = last
            with self._stats_lock:
                self._clamped[topic] = self._clamped.get(topic, 0) + 1
        ep.last_log_ns[cid] = t
        ep.writer.add_message(channel_id=cid, log_time=t, data=data, publish_time=t)
        if not ep.chunk_bytes:
            ep.chunk_opened_s = time.monotonic()
        ep.chunk_bytes += len(data) + _RECORD_OVERHEAD_BYTES
        with self._stats_lock:
            self._written[topic] = self._written.get(topic, 0) + 1

    def _close_chunk(self, ep: _Episode) -> None:
        # Finalises the chunk (+ its message indexes) and flushes the stream to the OS.
        ep.writer.flush()  # type: ignore[no-untyped-call]
        ep.chunk_bytes = 0
        with self._stats_lock:
            self._chunks += 1
            self._bytes = ep.stream.tell()

    def _finish(self, ep: _Episode) -> None:
        if ep.final_metadata:  # a second "mirrorlimb" record: readers merge it (the outcome)
            ep.writer.add_metadata(METADATA_NAME, ep.final_metadata)
        # what was lost on the way in, so `mirrorlimb info DIR` can warn about it later
        st = self.stats()
        keys = ("written_by_topic", "dropped_by_topic", "nonfinite_to_null", "clamped_log_time")
        ep.writer.add_metadata(STATS_METADATA_NAME, {k: json.dumps(st[k]) for k in keys})
        ep.writer.finish()  # type: ignore[no-untyped-call]
        ep.stream.flush()
        with self._stats_lock:
            if ep.chunk_bytes:
                self._chunks += 1
            self._bytes = ep.stream.tell()
        ep.stream.close()
        ep.finished = True
        log.info("finished %s (%d messages)", ep.path, sum(self._written.values()))

    def _fail(
        self, ep: _Episode, q: deque[tuple[str, int, int, Any, Any]], exc: BaseException
    ) -> None:
        self._accepting = False
        self._failed = True
        self._fail_text(f"recording stopped: writing {ep.path} failed: {exc}")
        q.clear()
        with contextlib.suppress(Exception):
            ep.stream.close()

    def _fail_text(self, text: str) -> None:
        self._error = f"RecordingError: {text}"
        self._failed = True
        log.error("%s", text)


__all__ = ["METADATA_NAME", "STATS_METADATA_NAME", "Recorder", "episode_name", "next_index"]
