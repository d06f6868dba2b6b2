"""Decoded WebXR frames into the :class:`~mirrorlimb.inputs.hub.InputHub` (live and replay)."""

from __future__ import annotations

from mirrorlimb.errors import ProtocolError
from mirrorlimb.inputs.hub import InputHub, Sample
from mirrorlimb.wire import schema
from mirrorlimb.wire.webxr import (
    SOURCE_HANDLE,
    STREAM_HAND,
    STREAM_HANDLE,
    decode_payload,
)


def put_frame(
    hub: InputHub,
    source: str,
    robot_frame: schema.HandleFrame | schema.HandFrame,
    recv_ns: int,
) -> None:
    """Put each side of a robot-frame frame into the hub's slots; count it as accepted."""
    seq, stamp = robot_frame.seq, robot_frame.timestamp
    if isinstance(robot_frame, schema.HandleFrame):
        hub.put_sides(
            hub.handle,
            [(h.handedness, Sample(h, seq, recv_ns, source, stamp)) for h in robot_frame.data],
        )
        hub.stats[STREAM_HANDLE].accepted(recv_ns)
    else:
        hub.put_sides(
            hub.hand,
            [(h.handedness, Sample(h, seq, recv_ns, source, stamp)) for h in robot_frame.data],
        )
        hub.stats[STREAM_HAND].accepted(recv_ns)


def ingest_payload(
    hub: InputHub, source: str, payload: str | bytes, recv_ns: int, max_bytes: int = 65536
) -> bool:
    """Decode one recorded wire payload and put it into ``hub`` (replay's entry point).

    No controller or rate checks (payloads failing those were never recorded); a bad payload
    is counted under its reason and dropped, as it was live. True when it reached the slots.
    """
    stream = STREAM_HANDLE if source == SOURCE_HANDLE else STREAM_HAND
    try:
        robot = decode_payload(source, payload, max_bytes)
    except ProtocolError as exc:
        hub.stats[stream].dropped(exc.reason)
        return False
    put_frame(hub, source, robot, recv_ns)
    return True
