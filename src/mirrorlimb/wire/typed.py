"""The common case of a WebXR payload, parsed, checked and converted in one compiled pass.

:func:`handle_frame` and :func:`hand_frame` take a payload as received (JSON text) and return
the frame already in the robot frame, or None. They parse with msgspec straight into typed
structs whose field types and bounds are :mod:`mirrorlimb.wire.schema`'s checks (exact JSON
types, lengths, coordinates within ``MAX_COORD_M``, quaternion components within +-2, axes
within -1..1, integer ranges), so a payload that reaches Python here needs only what a type
cannot say: button values within 0..1, unique handedness, the joint names and their order,
quaternion norms. Then the poses go to the robot frame: a controller frame's few poses in plain
float arithmetic (:func:`_robot_row`), a hand's 26 joints as arrays, all at once.

None means "not sure": anything the types refuse, any field the paper does not name (the
reference parses and judges those too: a 400-digit integer, deep nesting), any non-ASCII
string, any norm off. The
caller then runs the reference decoders (:func:`mirrorlimb.wire.schema.parse_json`, the
``decode_*_frame`` functions, :mod:`mirrorlimb.wire.frames`), which accept or raise the precise
:class:`~mirrorlimb.errors.ProtocolError`. What this module accepts, they accept too, with the
same numbers bit for bit (``tests/test_schema.py`` and ``tests/test_fuzz_decoders.py`` hold it
to that); it is 5-10x faster than they are on a real frame.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import msgspec
import numpy as np

from mirrorlimb.wire import frames
from mirrorlimb.wire.hand_topology import OPENXR_JOINT_NAMES, WRIST
from mirrorlimb.wire.schema import (
    MAX_AXES,
    MAX_BUTTONS,
    MAX_COORD_M,
    MAX_HANDS,
    MAX_ID_CHARS,
    MAX_PROFILES,
    QUAT_NORM_TOLERANCE,
    WEBXR_JOINT_NAMES,
    Button,
    Hand,
    HandFrame,
    Handle,
    HandleFrame,
    Pose,
    openxr_joints,
)

_Coord = Annotated[float, msgspec.Meta(ge=-MAX_COORD_M, le=MAX_COORD_M)]
_QuatPart = Annotated[float, msgspec.Meta(ge=-2.0, le=2.0)]
_Unit = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
_Axis = Annotated[float, msgspec.Meta(ge=-1.0 - 1e-6, le=1.0 + 1e-6)]
_Id = Annotated[str, msgspec.Meta(max_length=MAX_ID_CHARS)]
_Timestamp = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1)]
_Seq = Annotated[int, msgspec.Meta(ge=0, le=2**53)]
_Side = Literal["left", "right"]


class _Pose(msgspec.Struct, forbid_unknown_fields=True):
    position: tuple[_Coord, _Coord, _Coord]
    orientation: tuple[_QuatPart, _QuatPart, _QuatPart, _QuatPart]


class _Handle(msgspec.Struct, forbid_unknown_fields=True):
    id: _Id
    handedness: _Side
    profiles: Annotated[list[_Id], msgspec.Meta(max_length=MAX_PROFILES)]
    # decoded straight into the frame's own buttons (values checked below)
    buttons: Annotated[list[Button], msgspec.Meta(max_length=MAX_BUTTONS)]
    axes: Annotated[list[_Axis], msgspec.Meta(max_length=MAX_AXES)]
    pose: _Pose
    targetRayPose: _Pose | None = None  # (the wire's name)


class _HandleFrame(msgspec.Struct, forbid_unknown_fields=True):
    timestamp: _Timestamp
    seq: _Seq
    data: Annotated[list[_Handle], msgspec.Meta(max_length=MAX_HANDS)]


class _Joint(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    position: tuple[_Coord, _Coord, _Coord]
    orientation: tuple[_QuatPart, _QuatPart, _QuatPart, _QuatPart]


class _Hand(msgspec.Struct, forbid_unknown_fields=True):
    id: _Id
    handedness: _Side
    pose: _Pose
    joints: Annotated[list[_Joint], msgspec.Meta(min_length=25, max_length=26)]


class _HandFrame(msgspec.Struct, forbid_unknown_fields=True):
    timestamp: _Timestamp
    seq: _Seq
    data: Annotated[list[_Hand], msgspec.Meta(max_length=MAX_HANDS)]


_HANDLE_DECODER = msgspec.json.Decoder(_HandleFrame)
_HAND_DECODER = msgspec.json.Decoder(_HandFrame)
_OPENXR_NAMES = list(OPENXR_JOINT_NAMES)
_WEBXR_NAMES = list(WEBXR_JOINT_NAMES)
_sqrt = math.sqrt


def _unit_quats(rows: list[tuple[float, float, float, float]]) -> np.ndarray | None:
    """(n, 4) normalised as :func:`schema._fast_quats` does (same numbers), None if a norm is
    off. (The norm test runs on Python floats: ``abs(n - 1.0)`` is the same IEEE arithmetic
    there as in numpy, and one ``tolist`` costs less than three array operations.)"""
    q = np.array(rows, dtype=np.float64)
    norms = np.sqrt(np.vecdot(q, q))
    tol = QUAT_NORM_TOLERANCE
    for n in norms.tolist():
        if not abs(n - 1.0) <= tol:
            return None
    q /= norms[:, None]
    return q


def _robot_row(
    p: tuple[float, float, float], q: tuple[float, float, float, float]
) -> tuple[float, float, float, float, float, float, float] | None:
    """One WebXR pose in the robot frame as 7 Python floats (position, quaternion xyzw), its
    quaternion normalised; None if the norm is off. Bit for bit what the reference's arrays
    give, in plain float arithmetic (on a few poses it costs a fraction of numpy's per-call
    overhead, and after an idle wait a fraction of its cold-cache cost):

    - the norm: ``np.vecdot`` of four numbers sums the squares in order, as ``x*x + y*y +
      z*z + w*w`` does, and both square roots are IEEE's (``math.sqrt``, ``np.sqrt``);
    - the division: IEEE either way;
    - the frame change, robot (x, y, z) = WebXR (-z, -x, y): the reference multiplies by the
      matrix, so each output is one product by -1 or +1 (exact) plus products by zero, summed
      from numpy's +0.0; that is exactly ``-v + 0.0`` (which only turns -0.0 into +0.0). The
      quaternion's vector part maps the same way (det +1), its scalar part is unchanged.

    ``tests/test_fuzz_decoders.py`` and ``tests/test_schema.py`` hold it to the reference.
    """
    x, y, z, w = q
    n = _sqrt(x * x + y * y + z * z + w * w)
    if not abs(n - 1.0) <= QUAT_NORM_TOLERANCE:
        return None
    return (
        -p[2] + 0.0,
        -p[0] + 0.0,
        p[1] + 0.0,
        -(z / n) + 0.0,
        -(x / n) + 0.0,
        y / n + 0.0,
        w / n,
    )


def _ascii_only(payload: str | bytes) -> bool:
    """Every string in the payload is ASCII: the text is, and holds no escape (``\\u00e9``
    is ASCII text for a non-ASCII string). O(1) and one ``memchr`` for a str."""
    if isinstance(payload, str):
        return payload.isascii() and "\\" not in payload
    return payload.isascii() and b"\\" not in payload


def handle_frame(payload: str | bytes) -> HandleFrame | None:
    """A controller payload in the robot frame, or None (then the reference decoder decides)."""
    try:
        wire = _HANDLE_DECODER.decode(payload)
    except Exception:  # whatever it is, the reference decoder names it
        return None
    data = wire.data
    if len(data) == 2 and data[0].handedness == data[1].handedness:
        return None
    if not data:
        return HandleFrame(wire.timestamp, (), wire.seq)
    ascii_only = _ascii_only(payload)
    rows = []
    axes: list[float] = []
    for h in data:
        if not ascii_only and (not h.id.isascii() or not all(p.isascii() for p in h.profiles)):
            return None
        for b in h.buttons:
            if not 0.0 <= b.value <= 1.0:  # (also NaN and infinity)
                return None
        row = _robot_row(h.pose.position, h.pose.orientation)
        if row is None:
            return None
        rows.append(row)
        ray = h.targetRayPose
        if ray is not None:
            row = _robot_row(ray.position, ray.orientation)
            if row is None:
                return None
            rows.append(row)
        axes.extend(h.axes)
    # two arrays for the whole frame; every pose and axes vector is a view of one of them
    poses = np.array(rows, dtype=np.float64)
    all_axes = np.array(axes, dtype=np.float64)
    handles = []
    k = a = 0
    for h in data:
        row_k = poses[k]
        pose = Pose(row_k[:3], row_k[3:])
        k += 1
        ray_pose = None
        if h.targetRayPose is not None:
            row_k = poses[k]
            ray_pose = Pose(row_k[:3], row_k[3:])
            k += 1
        n_axes = len(h.axes)
        handles.append(
            Handle(
                h.id, h.handedness, tuple(h.profiles), tuple(h.buttons),
                all_axes[a : a + n_axes], pose, ray_pose,
            )
        )  # fmt: skip
        a += n_axes
    return HandleFrame(wire.timestamp, tuple(handles), wire.seq)


def hand_frame(payload: str | bytes) -> HandFrame | None:
    """A WebXR hand payload in the robot frame, or None (then the reference decoder decides)."""
    try:
        wire = _HAND_DECODER.decode(payload)
    except Exception:  # whatever it is, the reference decoder names it
        return None
    data = wire.data
    if len(data) == 2 and data[0].handedness == data[1].handedness:
        return None
    ascii_only = _ascii_only(payload)
    hands = []
    for h in data:
        if not ascii_only and not h.id.isascii():  # (joint names are compared below)
            return None
        joints = h.joints
        n = len(joints)
        if [j.name for j in joints] != (_OPENXR_NAMES if n == 26 else _WEBXR_NAMES):
            return None
        pos_rows = [j.position for j in joints]
        quat_rows = [j.orientation for j in joints]
        # the hand's own pose is checked like the joints (and then replaced by the wrist's)
        pos_rows.append(h.pose.position)
        quat_rows.append(h.pose.orientation)
        qa = _unit_quats(quat_rows)
        if qa is None:
            return None
        pos_w, quat_w = openxr_joints(np.array(pos_rows, dtype=np.float64), qa, n)
        pos, quat = frames.webxr_to_robot_pose(pos_w, quat_w)
        wrist = Pose(pos[WRIST].copy(), quat[WRIST].copy())
        hands.append(Hand(h.id, h.handedness, wrist, pos, quat))
    return HandFrame(wire.timestamp, tuple(hands), wire.seq)
