"""What one control tick records, as typed records: built on the control thread (copies of
the tick's buffers, nothing serialised), turned into the episode's Foxglove/JSON messages on the
recorder's writer thread (:func:`mirrorlimb.episodes.topics.message_of`).

Arrays here are copies the tick no longer touches; positions in metres, angles in radians,
quaternions ``quat_xyzw``, times in ns.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple

from mirrorlimb.geometry import F64


class GateRecord(NamedTuple):
    """``/gate``: one gate's decision this tick (``arm`` is a side, or ``<side>_hand``)."""

    arm: str
    decision: Any  # control.gate.GateDecision (immutable)


class TargetRecord(NamedTuple):
    """``/target/<side>``: the wrist target of an engaged arm, world frame."""

    t_ns: int
    pos_m: F64
    quat_xyzw: F64


class IkRecord(NamedTuple):
    """``/ik``: the tick's arm IK result."""

    result: Any  # control.ik.IkResult (immutable)


class CommandRecord(NamedTuple):
    """``/command/joints``: commanded joints; names on the first tick; engage requests applied."""

    position: F64
    tick: int
    ingest_count: int
    names: tuple[str, ...] | None
    engage: Mapping[str, bool] | None
    reset_seed: int | None = None


class InputCommandRecord(NamedTuple):
    """``/command/input``: the command of a step on input arrival, between ticks: it took
    effect at physics substep ``substep`` (of ``substeps``) of the period tick ``tick``
    opened, computed from the hub's first ``ingest_count`` samples."""

    position: F64
    tick: int
    substep: int
    ingest_count: int
    substeps: int


class TaskRecord(NamedTuple):
    """``/task``: a task event (``reset``, ``lifted``, ``dropped``, ``success``), the outcome so
    far and, on a reset, the new scene (seed and layout)."""

    event: str
    outcome: Mapping[str, Any]
    scene: Mapping[str, Any] | None


class StateRecord(NamedTuple):
    """``/state/joints``: measured joint positions and velocities."""

    position: F64
    velocity: F64


class TransformsRecord(NamedTuple):
    """``/tf``: (parent, child, position (3,), quat_xyzw (4,)) rows at ``t_ns``."""

    t_ns: int
    rows: tuple[tuple[str, str, F64, F64], ...]


class MetricsRecord(NamedTuple):
    """``/metrics``: the tick's duration, input-to-command latency and stage times (ns)."""

    tick_duration_ns: int
    input_to_command_ns: int | None
    stage_ns: Mapping[str, int]
    trigger: str = "tick"  # "tick", or "input": a step on input arrival
