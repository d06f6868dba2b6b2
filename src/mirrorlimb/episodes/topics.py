"""JSON Schemas of the episode topics, and builders for the Foxglove-shaped messages.

Every channel in an episode has a schema (encoding ``jsonschema``) and JSON messages. Three
topics use Foxglove's schema names and field layouts so an episode opens in Foxglove with the
robot's frames, the wrist targets and the cameras:

- ``/tf``: ``foxglove.FrameTransforms``
- ``/target/left``, ``/target/right``: ``foxglove.PoseInFrame``
- ``/camera/<name>``: ``foxglove.CompressedImage`` (``data`` is base64 in JSON encoding)

The other topics use ``mirrorlimb.*`` schemas defined here. Those schemas name the fields that
``mirrorlimb info`` and replay rely on and allow extra fields, so a stage can add diagnostics
without a schema change. Times inside messages are ``{sec, nsec}`` derived from the message's
log time in ns; positions are metres, quaternions ``{x, y, z, w}``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from importlib import resources
from typing import Any, Final

from mirrorlimb.control.records import (
    CommandRecord,
    GateRecord,
    IkRecord,
    InputCommandRecord,
    MetricsRecord,
    StateRecord,
    TargetRecord,
    TaskRecord,
    TransformsRecord,
)

JsonSchema = dict[str, Any]

_NUM: Final[JsonSchema] = {"type": "number"}
_INT: Final[JsonSchema] = {"type": "integer"}
_STR: Final[JsonSchema] = {"type": "string"}
_NUMS: Final[JsonSchema] = {"type": "array", "items": _NUM}

TIME: Final[JsonSchema] = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "required": ["sec", "nsec"],
}
VECTOR3: Final[JsonSchema] = {
    "type": "object",
    "title": "foxglove.Vector3",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM},
    "required": ["x", "y", "z"],
}
QUATERNION: Final[JsonSchema] = {
    "type": "object",
    "title": "foxglove.Quaternion",
    "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM},
    "required": ["x", "y", "z", "w"],
}
POSE: Final[JsonSchema] = {
    "type": "object",
    "title": "foxglove.Pose",
    "properties": {"position": VECTOR3, "orientation": QUATERNION},
    "required": ["position", "orientation"],
}
FRAME_TRANSFORM: Final[JsonSchema] = {
    "type": "object",
    "title": "foxglove.FrameTransform",
    "properties": {
        "timestamp": TIME,
        "parent_frame_id": _STR,
        "child_frame_id": _STR,
        "translation": VECTOR3,
        "rotation": QUATERNION,
    },
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}
FRAME_TRANSFORMS: Final[JsonSchema] = {
    "type": "object",
    "title": "foxglove.FrameTransforms",
    "properties": {"transforms": {"type": "array", "items": FRAME_TRANSFORM}},
    "required": ["transforms"],
}
POSE_IN_FRAME: Final[JsonSchema] = {
    "type": "object",
    "title": "foxglove.PoseInFrame",
    "properties": {"timestamp": TIME, "frame_id": _STR, "pose": POSE},
    "required": ["timestamp", "frame_id", "pose"],
}
COMPRESSED_IMAGE: Final[JsonSchema] = {
    "type": "object",
    "title": "foxglove.CompressedImage",
    "properties": {
        "timestamp": TIME,
        "frame_id": _STR,
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string", "enum": ["jpeg", "png", "webp", "avif"]},
    },
    "required": ["timestamp", "frame_id", "data", "format"],
}

RAW_INPUT: Final[JsonSchema] = {
    "type": "object",
    "title": "mirrorlimb.RawInput",
    "description": "A wire payload as received (what replay re-injects).",
    "properties": {
        "source": {"type": "string", "description": "socketio:controller-data | ... | udp"},
        "recv_ns": {"type": "integer", "description": "receive time, ns (daemon clock)"},
        "encoding": {"type": "string", "enum": ["json", "base64"]},
        "payload": {"type": "string", "description": "text as received, or base64 bytes"},
    },
    "required": ["source", "recv_ns", "encoding", "payload"],
    "additionalProperties": False,
}


def _packaged_schema(name: str) -> JsonSchema:
    """A JSON Schema shipped in ``mirrorlimb/schemas/`` (one definition for the codec's
    tests, the docs and the recordings)."""
    text = resources.files("mirrorlimb.schemas").joinpath(name).read_text(encoding="utf-8")
    doc: JsonSchema = json.loads(text)
    doc.pop("$schema", None)  # schema_bytes adds it
    return doc


#: Paper Table 2 + seq (controllers), robot frame in recordings.
HANDLE_FRAME: Final[JsonSchema] = _packaged_schema("handle-frame.schema.json")
#: Paper Table 1 + seq (hands), 26 OpenXR joints in recordings.
HAND_FRAME: Final[JsonSchema] = _packaged_schema("hand-frame.schema.json")
_OPT_NUM: Final[JsonSchema] = {"type": ["number", "null"]}
_OPT_BOOL: Final[JsonSchema] = {"type": ["boolean", "null"]}
GATE: Final[JsonSchema] = {
    "type": "object",
    "title": "mirrorlimb.GateDecision",
    "description": (
        "One arm's gate decision for one tick with every layer's value (gate.GateDecision "
        "+ arm). A layer not evaluated has value null and *_pass null."
    ),
    "properties": {
        "arm": {"type": "string"},
        "t_ns": _INT,
        "execute": {"type": "boolean", "description": "E_t: the frame is executed"},
        "reason": {"type": "string", "description": "the layer (or state) that decided"},
        "phi": {"type": "array", "items": _OPT_NUM, "description": "joint command, rad"},
        "fresh": {"type": "boolean"},
        "finite": _OPT_BOOL,
        "l1_disp_m": _OPT_NUM,
        "l1_rot_rad": _OPT_NUM,
        "l1_pass": _OPT_BOOL,
        "jump_pos_m": _OPT_NUM,
        "jump_pos_pass": _OPT_BOOL,
        "l3_theta_jump_rad": _OPT_NUM,
        "l3_pass": _OPT_BOOL,
        "l2_target_disp_m": _OPT_NUM,
        "l2_target_rot_rad": _OPT_NUM,
        "l2_phi_step_rad": _OPT_NUM,
        "l2_pass": _OPT_BOOL,
        "l4_phi_jump_rad": _OPT_NUM,
        "l4_pass": _OPT_BOOL,
        "anchored": {"type": "boolean"},
        "recovery_count": _INT,
        "ramping": {"type": "boolean"},
        "ik_rejects": _INT,
    },
    "required": ["arm", "execute", "reason"],
}
IK_ARM: Final[JsonSchema] = {
    "type": "object",
    "properties": {
        "converged": {"type": "boolean"},
        "pos_err_m": _OPT_NUM,
        "rot_err_rad": _OPT_NUM,
        "iterations": {"type": "integer", "minimum": 0},
        "restarted": {"type": "boolean"},
        "held": {"type": "boolean"},
        "solve_ns": {"type": "integer", "minimum": 0, "description": "this arm's solve time"},
    },
    "required": ["converged", "iterations"],
}
IK: Final[JsonSchema] = {
    "type": "object",
    "title": "mirrorlimb.IkSolution",
    "description": (
        "One IK solve: model configuration q (rad), solve time, and per arm the residuals "
        "(null when not finite), iterations and flags."
    ),
    "properties": {
        "q": {"type": "array", "items": _OPT_NUM},
        "solve_time_ms": {"type": "number", "minimum": 0},
        "arms": {"type": "object", "additionalProperties": IK_ARM},
    },
    "required": ["q", "solve_time_ms"],
}
_OPT_NUMS: Final[JsonSchema] = {"type": "array", "items": _OPT_NUM}
JOINTS: Final[JsonSchema] = {
    "type": "object",
    "title": "mirrorlimb.JointState",
    "description": (
        "Joint positions (rad or m) and velocities; names once or in metadata; "
        "null where a value was not finite."
    ),
    "properties": {
        "names": {"type": "array", "items": _STR},
        "position": _OPT_NUMS,
        "velocity": _OPT_NUMS,
    },
    "required": ["position"],
}
INPUT_COMMAND: Final[JsonSchema] = {
    "type": "object",
    "title": "mirrorlimb.InputCommand",
    "description": (
        "The command of a control step on input arrival, between two ticks: joint positions "
        "(rad or m; null where not finite), in effect from physics substep `substep` of the "
        "`substeps` of the period tick `tick` opened; computed from the input hub's first "
        "`ingest_count` samples."
    ),
    "properties": {
        "position": _OPT_NUMS,
        "tick": {"type": "integer", "minimum": 0},
        "substep": {"type": "integer", "minimum": 0},
        "substeps": {"type": "integer", "minimum": 1},
        "ingest_count": {"type": "integer", "minimum": 0},
    },
    "required": ["position", "tick", "substep", "ingest_count"],
}
METRICS: Final[JsonSchema] = {
    "type": "object",
    "title": "mirrorlimb.Metrics",
    "description": (
        'Per-tick metrics, and per control step on input arrival (`trigger` "input": '
        "`step_duration_ms` and `step_<stage>_ms` instead of `tick_duration_ms` and "
        "`<stage>_ms`); every *_ms number is summarised by `mirrorlimb info`; "
        "null where a value was not finite (e.g. no input yet)."
    ),
    "properties": {
        "trigger": {"enum": ["tick", "input"]},
        "tick_duration_ms": _OPT_NUM,
        "step_duration_ms": _OPT_NUM,
        "input_age_ms": _OPT_NUM,
        "input_to_command_ms": _OPT_NUM,
    },
    "additionalProperties": {"type": ["number", "integer", "boolean", "string", "null"]},
}

TASK: Final[JsonSchema] = {
    "type": "object",
    "title": "mirrorlimb.TaskEvent",
    "description": (
        "A task event (reset, lifted, dropped, success) judged from the simulated object "
        "poses, the outcome so far and, on a reset, the new scene (seed and layout)."
    ),
    "properties": {
        "event": {"enum": ["reset", "lifted", "dropped", "success"]},
        "outcome": {"type": "object"},
        "scene": {"type": "object"},
    },
    "required": ["event", "outcome"],
}

#: Fixed topics -> schema; ``/camera/<name>`` uses COMPRESSED_IMAGE.
TOPIC_SCHEMAS: Final[Mapping[str, JsonSchema]] = {
    "/input/raw": RAW_INPUT,
    "/input/handle": HANDLE_FRAME,
    "/input/hand": HAND_FRAME,
    "/gate": GATE,
    "/target/left": POSE_IN_FRAME,
    "/target/right": POSE_IN_FRAME,
    "/ik": IK,
    "/command/joints": JOINTS,
    "/command/input": INPUT_COMMAND,
    "/state/joints": JOINTS,
    "/tf": FRAME_TRANSFORMS,
    "/metrics": METRICS,
    "/task": TASK,
}
CAMERA_PREFIX: Final = "/camera/"


def schema_for(topic: str) -> JsonSchema | None:
    """The JSON Schema of ``topic``, or None if it is not an episode topic."""
    schema = TOPIC_SCHEMAS.get(topic)
    if schema is None and topic.startswith(CAMERA_PREFIX) and len(topic) > len(CAMERA_PREFIX):
        return COMPRESSED_IMAGE
    return schema


def schema_name(schema: JsonSchema) -> str:
    return str(schema["title"])


def schema_bytes(schema: JsonSchema) -> bytes:
    """The schema as the bytes stored in the MCAP Schema record (with ``$schema``)."""
    doc = {"$schema": "https://json-schema.org/draft/2020-12/schema", **schema}
    return json.dumps(doc, separators=(",", ":"), sort_keys=True).encode()


# ---------------------------------------------------------------------------------------------
# message builders (plain dicts, cheap; safe to call on the control thread)


def stamp(t_ns: int) -> dict[str, int]:
    """Foxglove ``time`` from a time in ns."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _vec(p: Sequence[float]) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _quat(q_xyzw: Sequence[float]) -> dict[str, float]:
    return {
        "x": float(q_xyzw[0]),
        "y": float(q_xyzw[1]),
        "z": float(q_xyzw[2]),
        "w": float(q_xyzw[3]),
    }


def pose_in_frame(
    t_ns: int, frame_id: str, pos_m: Sequence[float], quat_xyzw: Sequence[float]
) -> dict[str, Any]:
    """``foxglove.PoseInFrame``: pose (m, quaternion xyzw) of something in ``frame_id``."""
    return {
        "timestamp": stamp(t_ns),
        "frame_id": frame_id,
        "pose": {"position": _vec(pos_m), "orientation": _quat(quat_xyzw)},
    }


def frame_transform(
    t_ns: int,
    parent_frame_id: str,
    child_frame_id: str,
    pos_m: Sequence[float],
    quat_xyzw: Sequence[float],
) -> dict[str, Any]:
    """``foxglove.FrameTransform``: pose of ``child`` in ``parent`` (T_parent_child)."""
    return {
        "timestamp": stamp(t_ns),
        "parent_frame_id": parent_frame_id,
        "child_frame_id": child_frame_id,
        "translation": _vec(pos_m),
        "rotation": _quat(quat_xyzw),
    }


def frame_transforms(
    t_ns: int,
    transforms: Sequence[tuple[str, str, Sequence[float], Sequence[float]]],
) -> dict[str, Any]:
    """``foxglove.FrameTransforms`` from ``(parent, child, pos_m (3,), quat_xyzw (4,))`` rows."""
    return {"transforms": [frame_transform(t_ns, *row) for row in transforms]}


def _finite_or_none(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def gate_message(arm: str, decision: Any) -> dict[str, Any]:
    """``/gate`` message from a ``gate.GateDecision`` (anything with ``to_dict()``)."""
    out: dict[str, Any] = {"arm": arm}
    out.update(decision.to_dict())
    return out


def ik_message(result: Any) -> dict[str, Any]:
    """``/ik`` message from an ``ik.IkResult`` (``q_rad``, ``arms``, ``solve_ns``).

    Non-finite residuals (a held arm reports ``inf``) become null: JSON has no infinity.
    """
    q = [_finite_or_none(float(v)) for v in result.q_rad]
    arms = {
        name: {k: _finite_or_none(v) for k, v in sol._asdict().items()}
        for name, sol in result.arms.items()
    }
    return {"q": q, "solve_time_ms": result.solve_ns / 1e6, "arms": arms}


# -- the control tick's typed records -> messages (writer thread) ---------------------------


def _gate_record(r: GateRecord) -> dict[str, Any]:
    return gate_message(r.arm, r.decision)


def _target_record(r: TargetRecord) -> dict[str, Any]:
    return pose_in_frame(r.t_ns, "world", r.pos_m.tolist(), r.quat_xyzw.tolist())


def _ik_record(r: IkRecord) -> dict[str, Any]:
    return ik_message(r.result)


def _command_record(r: CommandRecord) -> dict[str, Any]:
    out: dict[str, Any] = {
        "position": r.position.tolist(),
        "tick": r.tick,
        "ingest_count": r.ingest_count,
    }
    if r.names is not None:
        out["names"] = r.names
    if r.engage:
        out["engage"] = dict(r.engage)
    if r.reset_seed is not None:
        out["reset"] = r.reset_seed
    return out


def _input_command_record(r: InputCommandRecord) -> dict[str, Any]:
    return {
        "position": r.position.tolist(),
        "tick": r.tick,
        "substep": r.substep,
        "substeps": r.substeps,
        "ingest_count": r.ingest_count,
    }


def _task_record(r: TaskRecord) -> dict[str, Any]:
    out: dict[str, Any] = {"event": r.event, "outcome": dict(r.outcome)}
    if r.scene is not None:
        out["scene"] = dict(r.scene)
    return out


def _state_record(r: StateRecord) -> dict[str, Any]:
    return {"position": r.position.tolist(), "velocity": r.velocity.tolist()}


def _transforms_record(r: TransformsRecord) -> dict[str, Any]:
    return frame_transforms(
        r.t_ns, [(p, c, pos.tolist(), quat.tolist()) for p, c, pos, quat in r.rows]
    )


def _metrics_record(r: MetricsRecord) -> dict[str, Any]:
    i2c = r.input_to_command_ns
    if r.trigger == "input":
        return {
            "trigger": "input",
            "step_duration_ms": r.tick_duration_ns / 1e6,
            "input_to_command_ms": None if i2c is None else i2c / 1e6,
            **{f"step_{k}_ms": v / 1e6 for k, v in r.stage_ns.items()},
        }
    return {
        "trigger": "tick",
        "tick_duration_ms": r.tick_duration_ns / 1e6,
        "input_to_command_ms": None if i2c is None else i2c / 1e6,
        **{f"{k}_ms": v / 1e6 for k, v in r.stage_ns.items()},
    }


#: Record type -> its message builder; the writer thread looks records up here.
RECORD_MESSAGES: dict[type, Callable[[Any], dict[str, Any]]] = {
    GateRecord: _gate_record,
    TargetRecord: _target_record,
    IkRecord: _ik_record,
    CommandRecord: _command_record,
    InputCommandRecord: _input_command_record,
    StateRecord: _state_record,
    TransformsRecord: _transforms_record,
    MetricsRecord: _metrics_record,
    TaskRecord: _task_record,
}


def message_of(record: Any) -> dict[str, Any] | None:
    """The JSON-ready message of a control record, or None if ``record`` is not one."""
    build = RECORD_MESSAGES.get(type(record))
    return None if build is None else build(record)
