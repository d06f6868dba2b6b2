"""The WebXR page's Socket.IO payloads: event names, recorded sources and the decoder.

A payload (paper Table 1 / Table 2 JSON + ``seq``) is parsed and validated by
:mod:`mirrorlimb.wire.schema` and converted to the robot frame by :mod:`mirrorlimb.wire.frames`.
No sockets: the web transport and replay both call :func:`decode_payload`, which tries the
compiled common case first (:mod:`mirrorlimb.wire.typed`) and otherwise the reference decoders.
"""

from __future__ import annotations

from mirrorlimb.errors import ProtocolError
from mirrorlimb.wire import frames, schema, typed

EVENT_HANDLE = "controller-data"
EVENT_HAND = "hand-data"
SOURCE_HANDLE = "socketio:controller-data"
SOURCE_HAND = "socketio:hand-data"
STREAM_HANDLE = "webxr_handle"
STREAM_HAND = "webxr_hand"


#: Socket.IO event -> (recorded source, stream name).
EVENTS: dict[str, tuple[str, str]] = {
    EVENT_HANDLE: (SOURCE_HANDLE, STREAM_HANDLE),
    EVENT_HAND: (SOURCE_HAND, STREAM_HAND),
}


def decode_payload(
    source: str, payload: str | bytes, max_bytes: int = 65536
) -> schema.HandleFrame | schema.HandFrame:
    """Parse, validate and convert one wire payload of ``source`` to the robot frame.

    ``source`` is ``"socketio:controller-data"`` or ``"socketio:hand-data"`` (as recorded by
    :meth:`InputHub.raw`). Raises :class:`ProtocolError` (with ``.reason``) on bad input.
    """
    if len(payload) > max_bytes:
        raise ProtocolError("too_large", f"payload of {len(payload)} bytes exceeds {max_bytes}")
    # the common case in one compiled pass; None: the reference decoders below decide
    if source == SOURCE_HANDLE:
        fast: schema.HandleFrame | schema.HandFrame | None = typed.handle_frame(payload)
    elif source == SOURCE_HAND:
        fast = typed.hand_frame(payload)
    else:
        fast = None
    if fast is not None:
        return fast
    return decode_payload_reference(source, payload, max_bytes)


def decode_payload_reference(
    source: str, payload: str | bytes, max_bytes: int = 65536
) -> schema.HandleFrame | schema.HandFrame:
    """:func:`decode_payload` without the compiled fast path (:mod:`mirrorlimb.wire.typed`):
    the reference it must agree with."""
    obj = schema.parse_json(payload, max_bytes)
    if source == SOURCE_HANDLE:
        return frames.handle_frame_webxr_to_robot(schema.decode_handle_frame(obj))
    if source == SOURCE_HAND:
        return frames.hand_frame_webxr_to_robot(schema.decode_hand_frame(obj))
    raise ProtocolError("bad_source", f"unknown Socket.IO source {source!r:.40}")
