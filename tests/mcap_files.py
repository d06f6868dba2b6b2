"""Episode files written with the mcap package alone, for formats the recorder does not write
yet (``/task`` events, ``object/<name>`` frames, several metadata records) and for torn files."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from mcap.writer import Writer

from mirrorlimb.episodes import topics as ms

_ANY_SCHEMA = b'{"type": "object"}'


def write_mcap(
    path: Path,
    messages: Iterable[tuple[str, int, Mapping[str, Any]]],
    metadata: Iterable[tuple[str, Mapping[str, str]]] = (),
    end_metadata: Iterable[tuple[str, Mapping[str, str]]] = (),
) -> Path:
    """An indexed MCAP file: ``metadata`` records first, then ``(topic, log_time_ns, message)``
    in the order given, then ``end_metadata`` records, then the summary and footer."""
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="mirrorlimb-tests")
        for name, data in metadata:
            w.add_metadata(name, dict(data))
        channels: dict[str, int] = {}
        for topic, t_ns, msg in messages:
            cid = channels.get(topic)
            if cid is None:
                schema = ms.schema_for(topic)
                sid = w.register_schema(
                    name=ms.schema_name(schema) if schema else "test.Any",
                    encoding="jsonschema",
                    data=ms.schema_bytes(schema) if schema else _ANY_SCHEMA,
                )
                cid = channels[topic] = w.register_channel(topic, "json", sid)
            w.add_message(cid, t_ns, json.dumps(msg).encode(), t_ns)
        for name, data in end_metadata:
            w.add_metadata(name, dict(data))
        w.finish()
    return path


def torn_copy(src: Path, dst: Path, fraction: float = 0.6) -> Path:
    """``dst`` holds the first ``fraction`` of ``src``: a recorder killed mid-episode."""
    data = src.read_bytes()
    dst.write_bytes(data[: int(len(data) * fraction)])
    return dst
