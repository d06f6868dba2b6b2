"""The paper's data frames (Table 1: hand, Table 2: handle) as typed objects with a JSON codec.

Field names on the wire are exactly the paper's (``timestamp``, ``data``, ``id``, ``handedness``,
``profiles``, ``buttons[{pressed, touched, value}]``, ``axes``, ``pose{position, orientation}``,
``targetRayPose``, ``joints[{name, position, orientation}]``) plus ``seq``. Quaternions on the
wire are ``[x, y, z, w]``. ``timestamp`` is Unix time in milliseconds.

Decoding validates everything (types, lengths, finiteness, quaternion norm, handedness, joint
names and order) and raises :class:`~mirrorlimb.errors.ProtocolError` with a stable ``reason``
for drop counters. Decoded quaternions are renormalised. Each decoder first tries a fast path
(plain Python checks on the parsed lists, then one numpy array per kind of number); anything it
is not sure of (any invalid or unusual value) goes through the field-by-field checks, which
produce the error. Both give bit-identical frames. A hand may arrive with OpenXR's 26
joints or WebXR's 25 (no palm): the latter is converted to 26 with a derived palm
(:func:`palm_from_webxr`), so a decoded :class:`Hand` always has the 26 OpenXR joints.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import chain
from typing import Any, TypeGuard

import numpy as np
import orjson

from mirrorlimb.errors import ProtocolError
from mirrorlimb.geometry import F64
from mirrorlimb.wire.hand_topology import (
    MIDDLE_METACARPAL,
    MIDDLE_PROXIMAL,
    NUM_JOINTS,
    OPENXR_JOINT_NAMES,
)

#: WebXR XRHand joint order (25 joints); WebXR index i is OpenXR index i + 1.
WEBXR_JOINT_NAMES: tuple[str, ...] = (
    "wrist",
    "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
    *(
        f"{finger}-finger-{part}"
        for finger in ("index", "middle", "ring", "pinky")
        for part in ("metacarpal", "phalanx-proximal", "phalanx-intermediate",
                     "phalanx-distal", "tip")
    ),
)  # fmt: skip

HANDEDNESS = ("left", "right")
QUAT_NORM_TOLERANCE = 0.02  # wire quaternions are rounded to 3 decimals: |q| error <= ~0.001
MAX_PROFILES = 16
MAX_BUTTONS = 16
MAX_AXES = 16
MAX_HANDS = 2
MAX_ID_CHARS = 64
MAX_COORD_M = 100.0  # a tracked pose further than this from the origin is not a real pose
#: The most ``[`` and ``{`` (in strings too) a payload orjson refused may hold for the standard
#: parser (a frame has < 200; nesting this deep stays far inside Python's recursion limit).
MAX_FALLBACK_CONTAINERS = 256


@dataclass(frozen=True, slots=True)
class Pose:
    """A pose: ``position`` (3,) in m, ``orientation_xyzw`` (4,) unit quaternion."""

    position: F64
    orientation_xyzw: F64


@dataclass(frozen=True, slots=True)
class Button:
    """One gamepad button (xr-standard index order)."""

    pressed: bool
    touched: bool
    value: float


@dataclass(frozen=True, slots=True)
class Handle:
    """One controller ("handle") in a handle frame (paper Table 2)."""

    id: str
    handedness: str
    profiles: tuple[str, ...]
    buttons: tuple[Button, ...]
    axes: F64
    pose: Pose
    target_ray_pose: Pose | None


@dataclass(frozen=True, slots=True)
class HandleFrame:
    """Paper Table 2 root object plus ``seq``."""

    timestamp: int
    data: tuple[Handle, ...]
    seq: int


@dataclass(frozen=True, slots=True)
class Hand:
    """One tracked hand (paper Table 1): 26 OpenXR joints, names in OPENXR_JOINT_NAMES order.

    ``joint_positions`` is (26, 3) m; ``joint_orientations_xyzw`` is (26, 4). ``pose`` is the
    Wrist joint's pose (the paper takes it as the pose of the whole hand).
    """

    id: str
    handedness: str
    pose: Pose
    joint_positions: F64
    joint_orientations_xyzw: F64


@dataclass(frozen=True, slots=True)
class HandFrame:
    """Paper Table 1 root object plus ``seq``."""

    timestamp: int
    data: tuple[Hand, ...]
    seq: int


# ---------------------------------------------------------------------------------------------
# decoding


def _fail(reason: str, message: str) -> ProtocolError:
    return ProtocolError(reason, message)


def _get(obj: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise _fail("missing_field", f"{where}: missing field {key!r}")
    return obj[key]


def _as_object(value: Any, where: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise _fail("bad_type", f"{where}: expected an object, got {type(value).__name__}")
    return value


def _as_int(value: Any, where: str, lo: int = 0, hi: int = 2**63 - 1) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail("bad_type", f"{where}: expected an integer, got {value!r:.40}")
    if not lo <= value <= hi:
        raise _fail("out_of_range", f"{where}: {value} is outside {lo}..{hi}")
    return value


def _as_str(value: Any, where: str, max_len: int = MAX_ID_CHARS) -> str:
    if not isinstance(value, str):
        raise _fail("bad_type", f"{where}: expected a string, got {type(value).__name__}")
    if len(value) > max_len:
        raise _fail("bad_length", f"{where}: string longer than {max_len} characters")
    if not value.isascii():
        try:  # the standard parser lets lone surrogates through; no UTF-8 encoder takes them
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise _fail("bad_type", f"{where}: not a valid Unicode string") from None
    return value


def _as_floats(value: Any, n: int | None, where: str, max_len: int = 64) -> F64:
    if not isinstance(value, list | tuple):
        raise _fail("bad_type", f"{where}: expected an array of numbers")
    if n is not None and len(value) != n:
        raise _fail("bad_length", f"{where}: expected {n} numbers, got {len(value)}")
    if len(value) > max_len:
        raise _fail("bad_length", f"{where}: more than {max_len} numbers")
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise _fail("bad_type", f"{where}: expected numbers, got {v!r:.40}")
    try:
        arr = np.array(value, dtype=np.float64)
    except OverflowError:  # an integer beyond every float (a JSON number may have 400 digits)
        raise _fail("out_of_range", f"{where}: an integer too large for a float") from None
    if not np.all(np.isfinite(arr)):
        raise _fail("nonfinite", f"{where}: NaN or infinite value")
    return arr


def _as_quat(value: Any, where: str) -> F64:
    q = _as_floats(value, 4, where)
    # (components beyond 2 would overflow the norm of huge values; no unit quaternion has one)
    norm = float(np.linalg.norm(q)) if float(np.max(np.abs(q))) <= 2.0 else math.inf
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise _fail(
            "bad_quaternion",
            f"{where}: quaternion norm {norm:.4f} is not 1 +- {QUAT_NORM_TOLERANCE}",
        )
    return q / norm


def _as_position(value: Any, where: str) -> F64:
    p = _as_floats(value, 3, where)
    if float(np.max(np.abs(p))) > MAX_COORD_M:
        raise _fail("out_of_range", f"{where}: coordinate beyond {MAX_COORD_M} m")
    return p


def _as_pose(value: Any, where: str) -> Pose:
    obj = _as_object(value, where)
    return Pose(
        _as_position(_get(obj, "position", where), where + ".position"),
        _as_quat(_get(obj, "orientation", where), where + ".orientation"),
    )


def _as_handedness(value: Any, where: str) -> str:
    if value not in HANDEDNESS:
        raise _fail("bad_handedness", f"{where}: handedness {value!r:.20} is not left or right")
    return str(value)


def _as_list(value: Any, where: str, lo: int, hi: int) -> Sequence[Any]:
    if not isinstance(value, list | tuple):
        raise _fail("bad_type", f"{where}: expected an array")
    if not lo <= len(value) <= hi:
        raise _fail("bad_length", f"{where}: expected {lo}..{hi} items, got {len(value)}")
    return value


def _check_unique_handedness(items: Sequence[Handle | Hand], where: str) -> None:
    seen = [h.handedness for h in items]
    if len(set(seen)) != len(seen):
        raise _fail("duplicate_hand", f"{where}: handedness appears twice")


def _decode_root(obj: Any, kind: str) -> tuple[int, int, Sequence[Any]]:
    root = _as_object(obj, kind)
    timestamp = _as_int(_get(root, "timestamp", kind), kind + ".timestamp")
    seq = _as_int(_get(root, "seq", kind), kind + ".seq", hi=2**53)
    data = _as_list(_get(root, "data", kind), kind + ".data", 0, MAX_HANDS)
    return timestamp, seq, data


def decode_handle_frame(obj: Any) -> HandleFrame:
    """Validate a parsed JSON object as a handle frame (WebXR frame, not yet converted)."""
    frame = _fast_handle_frame(obj)
    return frame if frame is not None else _checked_handle_frame(obj)


def _checked_handle_frame(obj: Any) -> HandleFrame:
    """Field-by-field validation: raises the first problem found (the reference decoder)."""
    timestamp, seq, data = _decode_root(obj, "handle-frame")
    handles = []
    for i, item in enumerate(data):
        where = f"data[{i}]"
        h = _as_object(item, where)
        profiles = _as_list(_get(h, "profiles", where), where + ".profiles", 0, MAX_PROFILES)
        buttons_raw = _as_list(_get(h, "buttons", where), where + ".buttons", 0, MAX_BUTTONS)
        buttons = []
        for j, b in enumerate(buttons_raw):
            bw = f"{where}.buttons[{j}]"
            bo = _as_object(b, bw)
            pressed, touched = _get(bo, "pressed", bw), _get(bo, "touched", bw)
            if not isinstance(pressed, bool) or not isinstance(touched, bool):
                raise _fail("bad_type", f"{bw}: pressed and touched must be booleans")
            value = _as_floats([_get(bo, "value", bw)], 1, bw + ".value")[0]
            if not 0.0 <= value <= 1.0:
                raise _fail("out_of_range", f"{bw}.value: {value} is outside 0..1")
            buttons.append(Button(pressed, touched, float(value)))
        axes = _as_floats(_get(h, "axes", where), None, where + ".axes", MAX_AXES)
        if axes.size and float(np.max(np.abs(axes))) > 1.0 + 1e-6:
            raise _fail("out_of_range", f"{where}.axes: values must be within -1..1")
        trp = h.get("targetRayPose")
        handles.append(
            Handle(
                id=_as_str(_get(h, "id", where), where + ".id"),
                handedness=_as_handedness(_get(h, "handedness", where), where),
                profiles=tuple(_as_str(p, f"{where}.profiles") for p in profiles),
                buttons=tuple(buttons),
                axes=axes,
                pose=_as_pose(_get(h, "pose", where), where + ".pose"),
                target_ray_pose=None if trp is None else _as_pose(trp, where + ".targetRayPose"),
            )
        )
    _check_unique_handedness(handles, "handle-frame.data")
    return HandleFrame(timestamp, tuple(handles), seq)


def palm_from_webxr(positions: F64, orientations_xyzw: F64) -> tuple[F64, F64]:
    """The OpenXR Palm joint derived from WebXR's 25 joints (arrays in WebXR order).

    OpenXR places the palm at the centre of the middle finger's metacarpal, oriented like it:
    so its position is the midpoint of the middle metacarpal and middle proximal joints, and
    its orientation is the middle metacarpal's.
    """
    mid_meta = MIDDLE_METACARPAL - 1
    mid_prox = MIDDLE_PROXIMAL - 1
    return (
        0.5 * (positions[mid_meta] + positions[mid_prox]),
        orientations_xyzw[mid_meta].copy(),
    )


def _decode_joints(value: Any, where: str) -> tuple[F64, F64]:
    joints = _as_list(value, where, 25, 26)
    names = OPENXR_JOINT_NAMES if len(joints) == 26 else WEBXR_JOINT_NAMES
    pos = np.empty((len(joints), 3))
    quat = np.empty((len(joints), 4))
    for k, j in enumerate(joints):
        jw = f"{where}[{k}]"
        jo = _as_object(j, jw)
        name = _get(jo, "name", jw)
        if name != names[k]:
            raise _fail("bad_joints", f"{jw}: joint name {name!r:.30}, expected {names[k]!r}")
        pos[k] = _as_position(_get(jo, "position", jw), jw + ".position")
        quat[k] = _as_quat(_get(jo, "orientation", jw), jw + ".orientation")
    if len(joints) == 25:
        palm_p, palm_q = palm_from_webxr(pos, quat)
        pos = np.vstack([palm_p, pos])
        quat = np.vstack([palm_q, quat])
    return pos, quat


def decode_hand_frame(obj: Any) -> HandFrame:
    """Validate a parsed JSON object as a hand frame (26 OpenXR or 25 WebXR joints)."""
    frame = _fast_hand_frame(obj)
    return frame if frame is not None else _checked_hand_frame(obj)


def _checked_hand_frame(obj: Any) -> HandFrame:
    """Field-by-field validation: raises the first problem found (the reference decoder)."""
    timestamp, seq, data = _decode_root(obj, "hand-frame")
    hands = []
    for i, item in enumerate(data):
        where = f"data[{i}]"
        h = _as_object(item, where)
        pos, quat = _decode_joints(_get(h, "joints", where), where + ".joints")
        pose = _as_pose(_get(h, "pose", where), where + ".pose")
        hands.append(
            Hand(
                id=_as_str(_get(h, "id", where), where + ".id"),
                handedness=_as_handedness(_get(h, "handedness", where), where),
                pose=pose,
                joint_positions=pos,
                joint_orientations_xyzw=quat,
            )
        )
    _check_unique_handedness(hands, "hand-frame.data")
    return HandFrame(timestamp, tuple(hands), seq)


# ---------------------------------------------------------------------------------------------
# fast paths: accept exactly what the checked decoders accept, with the same numbers, or
# return None (then the checked decoder runs and raises the precise error). They look only at
# exact JSON types (dict, list, str, float, int, bool), so anything unusual takes the checked
# path. Quaternion norms come from one row-wise dot product, ``np.vecdot``, which computes
# exactly what ``np.linalg.norm`` of each row computes (both are BLAS dot products).

_NUMBER_TYPES = frozenset((float, int))
_FLOAT_TYPES = frozenset((float,))
_DICT_TYPE = {dict}
_LIST_TYPE = {list}
_LEN3 = {3}
_LEN4 = {4}
_OPENXR_NAMES = list(OPENXR_JOINT_NAMES)
_WEBXR_NAMES = list(WEBXR_JOINT_NAMES)
_SMALL_INT = 1 << 52  # ints beyond this are beyond every range check: leave them to the checks


def _numbers_ok(values: Sequence[Any]) -> bool:
    """Every item is a float or a (small) int, never a bool."""
    types = set(map(type, values))
    if types <= _FLOAT_TYPES:
        return True
    if not types <= _NUMBER_TYPES:
        return False
    return all(-_SMALL_INT < v < _SMALL_INT for v in values if type(v) is int)


def _fast_root(obj: Any) -> tuple[int, int, list[Any] | tuple[Any, ...]] | None:
    if type(obj) is not dict:
        return None
    timestamp = obj.get("timestamp")
    seq = obj.get("seq")
    data = obj.get("data")
    if type(timestamp) is not int or not 0 <= timestamp <= 2**63 - 1:
        return None
    if type(seq) is not int or not 0 <= seq <= 2**53:
        return None
    if (type(data) is not list and type(data) is not tuple) or len(data) > MAX_HANDS:
        return None
    return timestamp, seq, data


def _fast_str(value: Any) -> TypeGuard[str]:
    return type(value) is str and len(value) <= MAX_ID_CHARS and value.isascii()


def _fast_pose_lists(value: Any) -> tuple[list[Any], list[Any]] | None:
    """(position, orientation) lists of a pose object whose shapes and types are right."""
    if type(value) is not dict:
        return None
    pos = value.get("position")
    quat = value.get("orientation")
    if type(pos) is not list or len(pos) != 3 or type(quat) is not list or len(quat) != 4:
        return None
    return pos, quat


def _fast_pose_values(pos: list[Any], quat: list[Any]) -> bool:
    """Numbers, coordinates within MAX_COORD_M, quaternion components within +-2 (finite)."""
    if not _numbers_ok(pos) or not _numbers_ok(quat):
        return False
    for v in pos:
        if not -MAX_COORD_M <= v <= MAX_COORD_M:
            return False
    return all(-2.0 <= v <= 2.0 for v in quat)


def _fast_quats(rows: list[list[Any]]) -> F64 | None:
    """(n, 4) normalised quaternions, or None when a norm is off (or not a number)."""
    q = np.array(rows, dtype=np.float64)
    norms = np.sqrt(np.vecdot(q, q))
    if not (np.abs(norms - 1.0) <= QUAT_NORM_TOLERANCE).all():
        return None
    q /= norms[:, None]
    return q


_FastHandle = tuple[str, str, tuple[str, ...], tuple[Button, ...], list[Any], list[list[Any]]]

#: Buttons at rest or fully pressed recur in every frame; they are immutable, so share them.
_BUTTON_CACHE: dict[tuple[bool, bool, float], Button] = {
    (p, t, v): Button(p, t, v) for p in (False, True) for t in (False, True) for v in (0.0, 1.0)
}


def _fast_handle(h: Any) -> _FastHandle | None:
    """A handle's checked parts (id, handedness, profiles, buttons, axes, pose lists
    [pos, quat, ray_pos?, ray_quat?]); None when anything needs the checked path."""
    if type(h) is not dict:
        return None
    profiles = h.get("profiles")
    buttons_raw = h.get("buttons")
    axes_raw = h.get("axes")
    hid = h.get("id")
    handedness = h.get("handedness")
    if type(profiles) is not list or len(profiles) > MAX_PROFILES:
        return None
    if type(buttons_raw) is not list or len(buttons_raw) > MAX_BUTTONS:
        return None
    if type(axes_raw) is not list or len(axes_raw) > MAX_AXES or not _numbers_ok(axes_raw):
        return None
    if not _fast_str(hid) or type(handedness) is not str or handedness not in HANDEDNESS:
        return None
    for p in profiles:
        if not _fast_str(p):
            return None
    buttons = []
    cache = _BUTTON_CACHE
    for b in buttons_raw:
        if type(b) is not dict:
            return None
        pressed = b.get("pressed")
        touched = b.get("touched")
        value = b.get("value")
        if type(pressed) is not bool or type(touched) is not bool:
            return None
        if type(value) is float:
            pass
        elif type(value) is int and -_SMALL_INT < value < _SMALL_INT:
            value = float(value)
        else:
            return None
        if not 0.0 <= value <= 1.0:
            return None
        # (-0.0 == 0.0 would find the +0.0 button: keep the sign the checked path keeps)
        button = cache.get((pressed, touched, value)) if value or value.hex()[0] != "-" else None
        buttons.append(button if button is not None else Button(pressed, touched, value))
    for a in axes_raw:
        if not -1.0 - 1e-6 <= a <= 1.0 + 1e-6:
            return None
    pose = _fast_pose_lists(h.get("pose"))
    if pose is None or not _fast_pose_values(*pose):
        return None
    lists = [pose[0], pose[1]]
    trp = h.get("targetRayPose")
    if trp is not None:
        ray = _fast_pose_lists(trp)
        if ray is None or not _fast_pose_values(*ray):
            return None
        lists += [ray[0], ray[1]]
    return hid, handedness, tuple(profiles), tuple(buttons), axes_raw, lists


def _fast_handle_frame(obj: Any) -> HandleFrame | None:
    root = _fast_root(obj)
    if root is None:
        return None
    timestamp, seq, data = root
    parts = []
    pos_rows: list[list[Any]] = []
    quat_rows: list[list[Any]] = []
    for item in data:
        got = _fast_handle(item)
        if got is None:
            return None
        parts.append(got)
        pos_rows.extend(got[5][0::2])
        quat_rows.extend(got[5][1::2])
    if len(parts) == 2 and parts[0][1] == parts[1][1]:
        return None
    if not parts:
        return HandleFrame(timestamp, (), seq)
    quats = _fast_quats(quat_rows)
    if quats is None:
        return None
    positions = np.array(pos_rows, dtype=np.float64)
    handles = []
    k = 0
    for hid, handedness, profiles, buttons, axes_raw, lists in parts:
        pose = Pose(positions[k], quats[k])
        ray = None
        if len(lists) == 4:
            ray = Pose(positions[k + 1], quats[k + 1])
        k += len(lists) // 2
        axes = np.array(axes_raw, dtype=np.float64)
        handles.append(Handle(hid, handedness, profiles, buttons, axes, pose, ray))
    return HandleFrame(timestamp, tuple(handles), seq)


def _fast_hand(h: Any) -> Hand | None:
    if type(h) is not dict:
        return None
    joints = h.get("joints")
    hid = h.get("id")
    handedness = h.get("handedness")
    if type(joints) is not list or not 25 <= len(joints) <= 26:
        return None
    if not _fast_str(hid) or type(handedness) is not str or handedness not in HANDEDNESS:
        return None
    pose = _fast_pose_lists(h.get("pose"))
    if pose is None:
        return None
    n = len(joints)
    if set(map(type, joints)) != _DICT_TYPE:
        return None
    names = _OPENXR_NAMES if n == 26 else _WEBXR_NAMES
    if [j.get("name") for j in joints] != names:
        return None
    pos_rows = [j.get("position") for j in joints]
    quat_rows = [j.get("orientation") for j in joints]
    pos_rows.append(pose[0])
    quat_rows.append(pose[1])
    if set(map(type, pos_rows)) != _LIST_TYPE or set(map(len, pos_rows)) != _LEN3:
        return None
    if set(map(type, quat_rows)) != _LIST_TYPE or set(map(len, quat_rows)) != _LEN4:
        return None
    if not _numbers_ok(list(chain.from_iterable(pos_rows))) or not _numbers_ok(
        list(chain.from_iterable(quat_rows))
    ):
        return None
    pos_all = np.array(pos_rows, dtype=np.float64)
    if not (np.abs(pos_all) <= MAX_COORD_M).all():  # also rejects NaN and inf
        return None
    qa = np.array(quat_rows, dtype=np.float64)
    if not (np.abs(qa) <= 2.0).all():
        return None
    norms = np.sqrt(np.vecdot(qa, qa))
    if not (np.abs(norms - 1.0) <= QUAT_NORM_TOLERANCE).all():
        return None
    qa /= norms[:, None]
    pos, quat = openxr_joints(pos_all, qa, n)
    return Hand(hid, handedness, Pose(pos_all[n], qa[n]), pos, quat)


def openxr_joints(positions: F64, orientations_xyzw: F64, n: int) -> tuple[F64, F64]:
    """The 26 OpenXR joints from the first ``n`` rows (26: OpenXR order already; 25: WebXR
    order, the palm derived by :func:`palm_from_webxr` and put first)."""
    if n == 26:
        return positions[:26], orientations_xyzw[:26]
    palm_p, palm_q = palm_from_webxr(positions, orientations_xyzw)
    pos = np.empty((NUM_JOINTS, 3))
    quat = np.empty((NUM_JOINTS, 4))
    pos[0] = palm_p
    quat[0] = palm_q
    pos[1:] = positions[:25]
    quat[1:] = orientations_xyzw[:25]
    return pos, quat


def _fast_hand_frame(obj: Any) -> HandFrame | None:
    root = _fast_root(obj)
    if root is None:
        return None
    timestamp, seq, data = root
    hands = []
    for item in data:
        hand = _fast_hand(item)
        if hand is None:
            return None
        hands.append(hand)
    if len(hands) == 2 and hands[0].handedness == hands[1].handedness:
        return None
    return HandFrame(timestamp, tuple(hands), seq)


def parse_json(payload: str | bytes, max_bytes: int = 1 << 20) -> Any:
    """Parse a JSON payload; raises ProtocolError('bad_json' / 'too_large')."""
    if len(payload) > max_bytes:
        raise _fail("too_large", f"payload of {len(payload)} bytes exceeds {max_bytes}")
    try:
        return orjson.loads(payload)  # ~4x the standard parser on good input
    except orjson.JSONDecodeError:
        pass
    # What orjson refuses, the standard parser judges, so the verdicts stay its own (an
    # overflowing 1e999 is a number, infinite, dropped as non-finite; a 400-digit integer is
    # an integer); NaN and Infinity are not JSON. Its recursion shares Python's stack, so
    # deep nesting would pass or fail with the caller's stack depth (live and replay differ):
    # it gets only payloads with few enough arrays and objects never to reach the limit.
    if isinstance(payload, bytes):
        containers = payload.count(b"[") + payload.count(b"{")
    else:
        containers = payload.count("[") + payload.count("{")
    if containers > MAX_FALLBACK_CONTAINERS:
        raise _fail(
            "bad_json",
            f"not JSON that orjson reads, and more than {MAX_FALLBACK_CONTAINERS} arrays and "
            "objects for the standard parser",
        )
    try:
        return json.loads(payload, parse_constant=_reject_constant)
    except (ValueError, RecursionError) as exc:
        raise _fail("bad_json", f"not valid JSON: {exc}") from None


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not allowed")


# ---------------------------------------------------------------------------------------------
# encoding


def _r(values: F64, decimals: int | None) -> Any:
    """``values`` as (nested) lists of Python floats, rounded to ``decimals`` if given (the
    nearest double to the rounded decimal, as ``round``; ties may go either way)."""
    a = np.asarray(values, dtype=np.float64)
    if decimals is not None:
        a = np.round(a, decimals)
    return a.tolist()


def encode_pose(pose: Pose, decimals: int | None = None) -> dict[str, Any]:
    return {
        "position": _r(pose.position, decimals),
        "orientation": _r(pose.orientation_xyzw, decimals),
    }


def encode_handle_frame(frame: HandleFrame, decimals: int | None = None) -> dict[str, Any]:
    """JSON-ready dict with the paper's field names; ``decimals`` rounds poses (3 = wire)."""
    return {
        "timestamp": frame.timestamp,
        "seq": frame.seq,
        "data": [
            {
                "id": h.id,
                "handedness": h.handedness,
                "profiles": list(h.profiles),
                "buttons": [
                    {"pressed": b.pressed, "touched": b.touched, "value": b.value}
                    for b in h.buttons
                ],
                "axes": _r(h.axes, None if decimals is None else 2),
                "pose": encode_pose(h.pose, decimals),
                "targetRayPose": (
                    None if h.target_ray_pose is None else encode_pose(h.target_ray_pose, decimals)
                ),
            }
            for h in frame.data
        ],
    }


def encode_hand_frame(frame: HandFrame, decimals: int | None = None) -> dict[str, Any]:
    """JSON-ready dict (paper Table 1 + seq), always 26 OpenXR joints."""
    return {
        "timestamp": frame.timestamp,
        "seq": frame.seq,
        "data": [
            {
                "id": h.id,
                "handedness": h.handedness,
                "pose": encode_pose(h.pose, decimals),
                "joints": [
                    {"name": name, "position": p, "orientation": q}
                    for name, p, q in zip(
                        OPENXR_JOINT_NAMES,
                        _r(h.joint_positions, decimals),
                        _r(h.joint_orientations_xyzw, decimals),
                        strict=True,
                    )
                ],
            }
            for h in frame.data
        ],
    }
