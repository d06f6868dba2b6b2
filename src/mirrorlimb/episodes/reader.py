"""Reading an episode: the one MCAP reader of replay, ``info``, exports and tests.

It reads the file through a memory map with ``struct`` (the MCAP record framing: opcode u8,
length u64, body), decompresses each chunk whole and checks its CRC: several times faster than
the mcap library's stream reader, which parses every record field by field (tests compare the
two on the checked-in episode, whole and torn). A file cut short by a killed recorder is read up
to its last whole record or chunk and stops quietly; ``truncated`` and ``truncation`` then say
so. Only what MirrorLimb needs is parsed: channels, messages, the ``mirrorlimb`` metadata record
and whether the footer is there.
"""

from __future__ import annotations

import base64
import json
import mmap
import struct
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import zstandard
from mcap.opcode import Opcode

from mirrorlimb.errors import RecordingError

METADATA_NAME: Final = "mirrorlimb"
MAGIC: Final = b"\x89MCAP0\r\n"
_U8_U64 = struct.Struct("<BQ")
_U32 = struct.Struct("<I")
_CHANNEL_HEAD = struct.Struct("<HHI")  # id, schema id, topic length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size and CRC, compression len


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "":
        return data
    if compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]  # mcap needs it; MirrorLimb writes zstd

        return bytes(lz4.frame.decompress(data))
    raise ValueError(f"unknown chunk compression {compression!r}")


def _string(buf: Any, at: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, at)
    start = at + 4
    return bytes(buf[start : start + n]).decode(), start + n


def _metadata(buf: Any, at: int) -> tuple[str, dict[str, str]]:
    """A Metadata record's name and its string map."""
    name, at = _string(buf, at)
    (size,) = _U32.unpack_from(buf, at)
    at += 4
    end = at + size
    out: dict[str, str] = {}
    while at < end:
        key, at = _string(buf, at)
        value, at = _string(buf, at)
        out[key] = value
    return name, out


@dataclass
class EpisodeReader:
    """Reads an episode sequentially, stopping quietly at a truncated tail.

    Iterate :meth:`messages`; afterwards ``complete`` says whether the footer was reached,
    ``truncated`` whether the file ended without one (killed recorder), ``truncation`` why the
    reading stopped, and ``metadata`` holds the ``mirrorlimb`` metadata: the record written at
    the start, updated by the one written at the end (``outcome``), if the reading got there;
    ``records`` every metadata record by name (e.g. ``mirrorlimb.stats``, the recorder's losses
    written when the episode finished).
    """

    path: Path
    metadata: dict[str, str] = field(default_factory=dict)
    records: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    truncation: str | None = None
    complete: bool = False

    def messages(self, topics: set[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
        """``(topic, log_time_ns, json_bytes)`` of ``topics`` (all when None), in file order."""
        self.complete = self.truncated = False
        self.truncation = None
        self.metadata = {}
        self.records = {}
        with open(self.path, "rb") as f:
            try:
                mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except ValueError:  # an empty file
                self._stop(0, "empty file")
                return
        with mm:
            yield from self._scan(mm, topics)
        self.truncated = not self.complete

    def _stop(self, where: int, why: str) -> None:
        self.truncated = True
        self.truncation = f"stopped reading at byte {where}: {why}"

    def _scan(self, mm: mmap.mmap, topics: set[str] | None) -> Iterator[tuple[str, int, bytes]]:
        channels: dict[int, str] = {}
        end = len(mm)
        if mm[: len(MAGIC)] != MAGIC:
            self._stop(0, "no MCAP magic")
            return
        pos = len(MAGIC)
        while True:
            if pos + 9 > end:
                self._stop(pos, "EndOfFile")
                return
            opcode, length = _U8_U64.unpack_from(mm, pos)
            body = pos + 9
            nxt = body + length
            if nxt > end:
                self._stop(pos, f"record of {length} bytes runs past the end")
                return  # a torn tail: everything before it is intact
            try:
                if opcode == Opcode.MESSAGE:
                    channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(mm, body)
                    topic = channels.get(channel_id)
                    if topic is not None and (topics is None or topic in topics):
                        yield topic, log_time, mm[body + _MESSAGE_HEAD.size : nxt]
                elif opcode == Opcode.CHUNK:
                    inner = self._chunk(mm, body, nxt, channels, topics)
                    if inner is None:
                        self._stop(pos, "bad chunk (torn, CRC mismatch or corrupt)")
                        return
                    yield from inner
                elif opcode == Opcode.CHANNEL:
                    channel_id, _, n = _CHANNEL_HEAD.unpack_from(mm, body)
                    at = body + _CHANNEL_HEAD.size
                    channels[channel_id] = mm[at : at + n].decode()
                elif opcode == Opcode.METADATA:
                    name, values = _metadata(mm, body)
                    self.records.setdefault(name, {}).update(values)
                    if name == METADATA_NAME:  # a later one (the outcome) adds to the first
                        self.metadata.update(values)
                elif opcode == Opcode.FOOTER:
                    if mm[nxt : nxt + len(MAGIC)] != MAGIC:
                        self._stop(nxt, "no closing MCAP magic after the footer")
                        return
                    self.complete = True
                    return
            except (ValueError, struct.error, UnicodeDecodeError) as exc:
                self._stop(pos, f"{type(exc).__name__}: {exc}")
                return
            pos = nxt

    @staticmethod
    def _chunk(
        mm: mmap.mmap, body: int, end: int, channels: dict[int, str], topics: set[str] | None
    ) -> list[tuple[str, int, bytes]] | None:
        """The wanted messages of one chunk (its channels update ``channels``); None if bad."""
        try:
            _, _, size, crc, n = _CHUNK_HEAD.unpack_from(mm, body)
            at = body + _CHUNK_HEAD.size
            compression = mm[at : at + n].decode()
            (n_records,) = struct.unpack_from("<Q", mm, at + n)
            start = at + n + 8
            if start + n_records > end:
                return None
            data = _decompress(compression, mm[start : start + n_records], size)
            if len(data) != size or (crc and zlib.crc32(data) != crc):
                return None
            out: list[tuple[str, int, bytes]] = []
            pos, stop = 0, len(data)
            while pos < stop:
                opcode, length = _U8_U64.unpack_from(data, pos)
                rec = pos + 9
                pos = rec + length
                if pos > stop:
                    return None
                if opcode == Opcode.MESSAGE:
                    channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, rec)
                    topic = channels.get(channel_id)
                    if topic is not None and (topics is None or topic in topics):
                        out.append((topic, log_time, data[rec + _MESSAGE_HEAD.size : pos]))
                elif opcode == Opcode.CHANNEL:
                    channel_id, _, k = _CHANNEL_HEAD.unpack_from(data, rec)
                    s = rec + _CHANNEL_HEAD.size
                    channels[channel_id] = data[s : s + k].decode()
            return out
        except (ValueError, struct.error, UnicodeDecodeError, zstandard.ZstdError):
            return None


def open_reader(path: str | Path) -> EpisodeReader:
    """A reader of episode ``path``; RecordingError if it cannot be read or is not MCAP."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            magic = f.read(8)
    except OSError as exc:
        raise RecordingError(f"cannot read episode {p}: {exc}") from exc
    if magic != MAGIC:
        raise RecordingError(f"{p} is not an MCAP file (starts with {magic!r})")
    return EpisodeReader(p)


def read_episode(
    path: str | Path, topics: set[str] | None = None
) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """``(topic, log_time_ns, message)`` for each message, in file order.

    Works on a file cut short by a killed recorder: it yields every message of every whole
    chunk and stops without raising. Raises RecordingError if the file is not an MCAP file.
    """
    reader = open_reader(path)
    for topic, t_ns, data in reader.messages(topics):
        yield topic, t_ns, json.loads(data)


def read_metadata(path: str | Path) -> dict[str, str]:
    """The episode's ``mirrorlimb`` metadata record (written before any message)."""
    reader = open_reader(path)
    for _ in reader.messages():
        if reader.metadata:
            break
    if not reader.metadata:
        raise RecordingError(f"{path}: no mirrorlimb metadata record (not a MirrorLimb episode)")
    return reader.metadata


def read_outcome(path: str | Path) -> dict[str, Any] | None:
    """The episode's task outcome (written when it was finished), or None if it has none."""
    reader = open_reader(path)
    for _ in reader.messages(set()):
        pass
    text = reader.metadata.get("outcome")
    return None if text is None else dict(json.loads(text))


def image_bytes(message: Mapping[str, Any]) -> bytes:
    """The image bytes of a ``/camera/<name>`` message read back."""
    return base64.b64decode(message["data"])
