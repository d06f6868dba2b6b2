"""Schema codec: literal payload tables, JSON Schema agreement, round trips."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from mirrorlimb.errors import ProtocolError
from mirrorlimb.wire import hand_topology, schema

DOCS = Path(__file__).resolve().parents[1] / "src" / "mirrorlimb" / "schemas"
HANDLE_SCHEMA = json.loads((DOCS / "handle-frame.schema.json").read_text())
HAND_SCHEMA = json.loads((DOCS / "hand-frame.schema.json").read_text())


def handle_payload() -> dict[str, Any]:
    return {
        "timestamp": 1765630000123,
        "seq": 7,
        "data": [
            {
                "id": "right",
                "handedness": "right",
                "profiles": ["pico-4", "generic-trigger-squeeze-thumbstick"],
                "buttons": [
                    {"pressed": False, "touched": True, "value": 0.25},
                    {"pressed": True, "touched": True, "value": 1.0},
                ],
                "axes": [0.0, 0.0, 0.5, -0.5],
                "pose": {"position": [0.1, 1.2, -0.3], "orientation": [0.0, 0.0, 0.0, 1.0]},
                "targetRayPose": {
                    "position": [0.1, 1.2, -0.3],
                    "orientation": [0.0, 0.707, 0.0, 0.707],
                },
            }
        ],
    }


def hand_payload(webxr: bool = False) -> dict[str, Any]:
    names = schema.WEBXR_JOINT_NAMES if webxr else hand_topology.OPENXR_JOINT_NAMES
    joints = [
        {"name": n, "position": [0.01 * i, 1.0, -0.3], "orientation": [0.0, 0.0, 0.0, 1.0]}
        for i, n in enumerate(names)
    ]
    return {
        "timestamp": 1765630000123,
        "seq": 3,
        "data": [
            {
                "id": "left",
                "handedness": "left",
                "pose": {"position": [0.0, 1.0, -0.3], "orientation": [0.0, 0.0, 0.0, 1.0]},
                "joints": joints,
            }
        ],
    }


def test_valid_handle_decodes() -> None:
    f = schema.decode_handle_frame(handle_payload())
    assert f.seq == 7 and f.timestamp == 1765630000123
    h = f.data[0]
    assert h.handedness == "right" and h.profiles[0] == "pico-4"
    assert h.buttons[1].pressed and h.buttons[0].value == 0.25
    np.testing.assert_allclose(h.axes, [0, 0, 0.5, -0.5])
    assert h.target_ray_pose is not None
    assert np.linalg.norm(h.target_ray_pose.orientation_xyzw) == pytest.approx(1.0)


def test_handle_round_trip_and_schema() -> None:
    f = schema.decode_handle_frame(handle_payload())
    out = schema.encode_handle_frame(f)
    jsonschema.validate(out, HANDLE_SCHEMA)
    again = schema.decode_handle_frame(json.loads(json.dumps(out)))
    np.testing.assert_allclose(again.data[0].pose.position, f.data[0].pose.position)
    assert schema.encode_handle_frame(again) == out


@pytest.mark.parametrize("webxr", [False, True])
def test_hand_decodes_to_26_openxr_joints(webxr: bool) -> None:
    payload = hand_payload(webxr)
    jsonschema.validate(payload, HAND_SCHEMA)
    f = schema.decode_hand_frame(payload)
    h = f.data[0]
    assert h.joint_positions.shape == (26, 3)
    assert h.joint_orientations_xyzw.shape == (26, 4)
    out = schema.encode_hand_frame(f)
    jsonschema.validate(out, HAND_SCHEMA)
    assert [j["name"] for j in out["data"][0]["joints"]] == list(hand_topology.OPENXR_JOINT_NAMES)


def test_webxr_palm_is_middle_metacarpal_midpoint() -> None:
    f = schema.decode_hand_frame(hand_payload(webxr=True))
    h = f.data[0]
    # WebXR joint k sits at x = 0.01 k; middle metacarpal is WebXR 10, proximal 11.
    assert h.joint_positions[hand_topology.PALM][0] == pytest.approx(0.105)
    # and every other joint shifted by one index (WebXR i == OpenXR i + 1)
    np.testing.assert_allclose(h.joint_positions[1:, 0], 0.01 * np.arange(25))


def _mut(path: list[Any], value: Any, base: dict[str, Any] | None = None) -> dict[str, Any]:
    p = copy.deepcopy(base if base is not None else handle_payload())
    node: Any = p
    for k in path[:-1]:
        node = node[k]
    if value is _DELETE:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return p


_DELETE = object()
H = ["data", 0]

BAD_HANDLES = [
    ("not an object", [1, 2, 3], "bad_type"),
    ("missing data", _mut(["data"], _DELETE), "missing_field"),
    ("missing seq", _mut(["seq"], _DELETE), "missing_field"),
    ("negative seq", _mut(["seq"], -1), "out_of_range"),
    ("bool timestamp", _mut(["timestamp"], True), "bad_type"),
    ("string timestamp", _mut(["timestamp"], "now"), "bad_type"),
    ("three handles", _mut(["data"], handle_payload()["data"] * 3), "bad_length"),
    ("bad handedness", _mut([*H, "handedness"], "middle"), "bad_handedness"),
    ("missing pose", _mut([*H, "pose"], _DELETE), "missing_field"),
    ("short position", _mut([*H, "pose", "position"], [0.0, 1.0]), "bad_length"),
    ("NaN position", _mut([*H, "pose", "position"], [0.0, math.nan, 0.0]), "nonfinite"),
    ("inf axis", _mut([*H, "axes"], [math.inf]), "nonfinite"),
    ("string in position", _mut([*H, "pose", "position"], [0, "1", 0]), "bad_type"),
    ("zero quaternion", _mut([*H, "pose", "orientation"], [0, 0, 0, 0]), "bad_quaternion"),
    ("long quaternion", _mut([*H, "pose", "orientation"], [0, 0, 0, 1.2]), "bad_quaternion"),
    ("button value > 1", _mut([*H, "buttons", 0, "value"], 1.5), "out_of_range"),
    ("button pressed not bool", _mut([*H, "buttons", 0, "pressed"], 1), "bad_type"),
    ("axes not a list", _mut([*H, "axes"], "0,0"), "bad_type"),
    ("far position", _mut([*H, "pose", "position"], [0, 1e6, 0]), "out_of_range"),
    ("duplicate hands", _mut(["data"], handle_payload()["data"] * 2), "duplicate_hand"),
    ("id too long", _mut([*H, "id"], "x" * 1000), "bad_length"),
]


@pytest.mark.parametrize(
    ("name", "payload", "reason"), BAD_HANDLES, ids=[b[0] for b in BAD_HANDLES]
)
def test_bad_handles_rejected_with_reason(name: str, payload: Any, reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        schema.decode_handle_frame(payload)
    assert info.value.reason == reason


def _hand_mut(path: list[Any], value: Any) -> dict[str, Any]:
    return _mut(path, value, hand_payload())


BAD_HANDS = [
    (
        "25 openxr-named joints",
        _hand_mut([*H, "joints"], hand_payload()["data"][0]["joints"][:25]),
        "bad_joints",
    ),
    (
        "24 joints",
        _hand_mut([*H, "joints"], hand_payload()["data"][0]["joints"][:24]),
        "bad_length",
    ),
    ("wrong joint name", _hand_mut([*H, "joints", 3, "name"], "Thumb"), "bad_joints"),
    ("swapped joints", _hand_mut([*H, "joints", 1, "name"], "Palm"), "bad_joints"),
    ("NaN joint", _hand_mut([*H, "joints", 5, "position"], [0, math.nan, 0]), "nonfinite"),
    (
        "bad joint quaternion",
        _hand_mut([*H, "joints", 5, "orientation"], [1, 1, 0, 0]),
        "bad_quaternion",
    ),
    ("missing joints", _hand_mut([*H, "joints"], _DELETE), "missing_field"),
]


@pytest.mark.parametrize(("name", "payload", "reason"), BAD_HANDS, ids=[b[0] for b in BAD_HANDS])
def test_bad_hands_rejected_with_reason(name: str, payload: Any, reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        schema.decode_hand_frame(payload)
    assert info.value.reason == reason


@pytest.mark.parametrize(
    ("payload", "reason"),
    [(b"{", "bad_json"), (b'{"a": NaN}', "bad_json"), (b" " * 2000, "too_large")],
)
def test_parse_json_rejects(payload: bytes, reason: str) -> None:
    with pytest.raises(ProtocolError) as info:
        schema.parse_json(payload, max_bytes=1000)
    assert info.value.reason == reason


def test_quaternions_are_renormalised() -> None:
    p = _mut([*H, "pose", "orientation"], [0.0, 0.0, 0.0, 1.009])
    f = schema.decode_handle_frame(p)
    assert np.linalg.norm(f.data[0].pose.orientation_xyzw) == pytest.approx(1.0)


def test_schema_files_reject_what_decoder_rejects() -> None:
    for _, payload, _ in BAD_HANDLES:
        if isinstance(payload, dict) and payload.get("seq") == -1:
            with pytest.raises(jsonschema.ValidationError):
                jsonschema.validate(payload, HANDLE_SCHEMA)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(_hand_mut([*H, "joints", 3, "name"], "Thumb"), HAND_SCHEMA)
