"""The state a control stage carries from one step to the next, as plain JSON values.

An episode can start at any moment of a session: both arms released, or one engaged and
mid-ramp with the IK three seeds into a restart. Replay starts a fresh pipeline, so everything
that decides the next commands must be in the episode's ``initial_state``: the teleop anchors
and latches, the gate's references and recovery counters, the smoother, the IK's restart
memory, the finger retargeter's warm start. Each stage names those attributes in a
``CARRIED`` tuple; :func:`capture` turns them into JSON-safe values (lists, numbers, None,
enum values; Python's float repr round-trips exactly) and :func:`apply` writes them back,
arrays and lists in place (other attributes may be views of them).

Configuration, scratch buffers and counters that only feed status stay out: a fresh stage has
them already, or they are rewritten before they are read.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from mirrorlimb.errors import RecordingError


def _encode(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, enum.Enum):
        return value.value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (tuple, list)):
        return [_encode(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    raise TypeError(f"cannot carry a {type(value).__name__}")


def capture(obj: object, names: Iterable[str]) -> dict[str, Any]:
    """``{name: JSON-safe value}`` of ``obj``'s attributes ``names``."""
    return {name: _encode(getattr(obj, name)) for name in names}


def apply(obj: object, names: Iterable[str], state: Mapping[str, Any], what: str) -> None:
    """Write :func:`capture`'s values back into ``obj`` (``what`` names it in errors).

    A missing name or an array of the wrong shape is a :class:`RecordingError` (the episode's
    initial state does not fit this robot or this version)."""
    for name in names:
        if name not in state:
            raise RecordingError(f"initial state of {what}: {name!r} is missing")
        value = state[name]
        current = getattr(obj, name)
        if isinstance(current, np.ndarray):
            arr = np.asarray(value, dtype=current.dtype)
            if arr.shape != current.shape:
                raise RecordingError(
                    f"initial state of {what}: {name!r} has shape {arr.shape}, "
                    f"expected {current.shape}"
                )
            current[...] = arr
        elif isinstance(current, enum.Enum):
            setattr(obj, name, type(current)(value))
        elif isinstance(current, list):
            if len(value) != len(current) and current:
                raise RecordingError(
                    f"initial state of {what}: {name!r} has {len(value)} values, "
                    f"expected {len(current)}"
                )
            current[:] = value
        elif isinstance(current, tuple):
            setattr(obj, name, tuple(value))
        else:
            setattr(obj, name, value)
