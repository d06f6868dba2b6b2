"""Fuzzing the input decoders: the WebXR JSON frames and the UDP hand packets.

Inputs are (a) random: bytes, text and JSON values of any shape, and (b) valid frames built
with the project's own encoders (``schema.encode_*_frame``, ``synthetic.operator``,
``hand_packet.encode_*``) and then mutated: a field deleted or given the wrong type, NaN,
infinity, 1e308 or a 400-digit integer in a number, huge or deeply nested arrays, unicode
garbage (lone surrogates included), duplicate keys, truncated or flipped bytes, wrong lengths,
magic, version, hand id or mask, re-signed or not.

The properties, at the entry points the daemon and replay really call:

- nothing raises (warnings are errors too: a decoder that warns in a test raises);
- what is accepted holds only finite numbers: positions within ``MAX_COORD_M``, quaternions of
  unit norm (WebXR: renormalised; UDP: ``| |q|^2 - 1 | <= 2 * QUAT_NORM_TOLERANCE``), arrays of
  the documented shapes; and it can be serialised the way the recorder and the latest-frame
  files do (orjson), strings included;
- what is rejected increments exactly one drop counter, under a documented reason (never
  ``internal``, the catch-all that means a bug escaped a decoder): the sum of the drop counts
  equals the number of rejected inputs;
- valid, unmutated frames are accepted.

Hypothesis runs derandomised (a fixed sequence of examples, no example database), so CI sees
the same inputs on every run; a failure prints the input that caused it.
"""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import functools
import hmac
import itertools
import json
import math
import socket
import ssl
import struct
import sys
import time
import types
import warnings
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import orjson
import pytest
import socketio
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mirrorlimb.config import ServerConfig, UdpConfig
from mirrorlimb.errors import ProtocolError
from mirrorlimb.geometry import normalize_xyzw
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.inputs.udp import STATS_NAME, HandStream
from mirrorlimb.inputs.webxr import ingest_payload
from mirrorlimb.synthetic.hand import PRESETS, hand_joints
from mirrorlimb.synthetic.operator import ControllerState, controller_frame
from mirrorlimb.transport import tls
from mirrorlimb.transport.udp import UdpHandReceiver
from mirrorlimb.transport.web import WebServer
from mirrorlimb.wire import frames, schema
from mirrorlimb.wire import hand_packet as hp
from mirrorlimb.wire.hand_topology import NUM_JOINTS
from mirrorlimb.wire.webxr import (
    EVENT_HAND,
    EVENT_HANDLE,
    EVENTS,
    SOURCE_HAND,
    SOURCE_HANDLE,
    STREAM_HAND,
    STREAM_HANDLE,
    decode_payload,
)

TOKEN = "fuzz-token-0123456789"
KEY = hp.derive_key(TOKEN)

#: The decoder's drop reasons (docs/schema.md, "Validation at decode").
WEBXR_REASONS = frozenset(
    {
        "bad_json",
        "too_large",
        "bad_type",
        "missing_field",
        "bad_length",
        "out_of_range",
        "nonfinite",
        "bad_quaternion",
        "bad_handedness",
        "bad_joints",
        "duplicate_hand",
    }
)
#: The UDP stream's drop reasons (docs/protocol.md, "Receiver rules"), ``internal`` excluded.
UDP_REASONS = frozenset(hp.REASONS) - {"late"} | {"not_allowed"}

FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=400,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


@contextmanager
def strict_warnings() -> Iterator[None]:
    """Any warning raised inside is an error (a decoder must not warn on bad input either)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


# ---------------------------------------------------------------------------------------------
# valid frames, from the project's own encoders


def _unit_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    return normalize_xyzw(rng.normal(size=(n, 4)))


def valid_handle_payload(seed: int) -> dict[str, Any]:
    """A handle frame as the page sends it (3 decimals), 0-2 controllers, from ``seed``."""
    rng = np.random.default_rng(seed)
    sides = [("left",), ("right",), ("left", "right"), ()][seed % 4]
    if seed % 3 == 0:  # the synthetic operator's own payload builder
        ax = rng.uniform(-1, 1, 4)
        states = {
            s: ControllerState(
                rng.uniform(-2, 2, 3),
                _unit_quats(rng, 1)[0],
                squeeze=float(rng.uniform()),
                trigger=float(rng.uniform()),
                pressed=(4,),
                axes=(float(ax[0]), float(ax[1]), float(ax[2]), float(ax[3])),
            )
            for s in sides
        }
        return controller_frame(int(rng.integers(0, 2**40)), states)
    handles = []
    for s in sides:
        q = _unit_quats(rng, 2)
        handles.append(
            schema.Handle(
                id=s,
                handedness=s,
                profiles=("pico-4", "generic-trigger-squeeze-thumbstick"),
                buttons=tuple(
                    schema.Button(bool(v > 0.5), bool(v > 0.0), float(v))
                    for v in rng.uniform(0, 1, int(rng.integers(0, 8)))
                ),
                axes=rng.uniform(-1, 1, int(rng.integers(0, 5))),
                pose=schema.Pose(rng.uniform(-3, 3, 3), q[0]),
                target_ray_pose=None if seed % 5 == 0 else schema.Pose(rng.uniform(-3, 3, 3), q[1]),
            )
        )
    frame = schema.HandleFrame(int(rng.integers(0, 2**45)), tuple(handles), int(seed % 2**20))
    return schema.encode_handle_frame(frame, decimals=3)


def valid_hand_payload(seed: int) -> dict[str, Any]:
    """A hand frame (3 decimals) of 0-2 synthetic hands; 25 WebXR joints for odd seeds."""
    rng = np.random.default_rng(seed)
    sides = [("left",), ("right",), ("right", "left"), ()][seed % 4]
    hands = []
    for s in sides:
        shape = PRESETS[sorted(PRESETS)[int(rng.integers(0, len(PRESETS)))]]
        pos, quat = hand_joints(s, shape, rng.uniform(-1, 1, 3), _unit_quats(rng, 1)[0])
        hands.append(schema.Hand(s, s, schema.Pose(pos[1], quat[1]), pos, quat))
    frame = schema.HandFrame(int(rng.integers(0, 2**45)), tuple(hands), int(seed % 2**20))
    payload = schema.encode_hand_frame(frame, decimals=3)
    if seed % 2:
        for h in payload["data"]:
            h["joints"] = [
                dict(j, name=name)
                for j, name in zip(h["joints"][1:], schema.WEBXR_JOINT_NAMES, strict=True)
            ]
    return payload


# ---------------------------------------------------------------------------------------------
# random and mutated JSON

#: Values that break numbers and types: NaN, infinities, the float extremes, integers beyond
#: every range (and beyond float64), booleans, strings and containers where numbers belong.
BAD_VALUES: tuple[Any, ...] = (
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    5e-324,
    10**400,
    -(10**400),
    2**63,
    2**64,
    2**53 + 1,
    -1,
    True,
    False,
    None,
    "1",
    "",
    "left",
    [],
    {},
    [0.0, 0.0, 0.0, 1.0],
    [math.nan] * 3,
    0.5,
)

#: Numbers at and beyond every limit: float64 (1e308, 400 digits) and the integer ranges.
EXTREME_NUMBERS: tuple[Any, ...] = (
    math.nan,
    math.inf,
    -math.inf,
    1e308,
    -1e308,
    10**400,
    -(10**400),
    2**64,
    -(2**63) - 1,
    2**53 + 1,
)
bad_numbers = (st.sampled_from(BAD_VALUES) | st.floats() | st.integers()).map(copy.deepcopy)

#: Text from every plane, lone surrogates and controls included.
unicode_garbage = st.text(
    st.characters(codec=None, exclude_categories=[]) | st.characters(categories=["Cs"]),
    max_size=80,
)

json_scalars = (
    st.none()
    | st.booleans()
    | st.integers()
    | st.integers(-(10**500), 10**500)
    | st.floats()
    | unicode_garbage
)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.lists(inner, max_size=6) | st.dictionaries(unicode_garbage, inner, max_size=6),
    max_leaves=25,
)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every path (keys / indices) into a JSON tree, the root's children first."""
    out: list[tuple[Any, ...]] = []
    if isinstance(obj, dict | list):
        items: Any = obj.items() if isinstance(obj, dict) else enumerate(obj)
        for k, v in items:
            out.append((*prefix, k))
            out.extend(_paths(v, (*prefix, k)))
    return out


def _parent(obj: Any, path: tuple[Any, ...]) -> Any:
    for k in path[:-1]:
        obj = obj[k]
    return obj


def _nested(depth: int, leaf: Any, as_dict: bool) -> Any:
    for _ in range(depth):
        leaf = {"a": leaf} if as_dict else [leaf]
    return leaf


def _deep_text(depth: int, as_dict: bool) -> str:
    return ('{"a":' * depth + "0" + "}" * depth) if as_dict else ("[" * depth + "0" + "]" * depth)


replacements = st.one_of(  # deep-copied: later mutations must not change the shared values
    st.sampled_from(BAD_VALUES),
    json_values,
    unicode_garbage,
    st.integers(0, 20_000).map(lambda n: [0.0] * n),  # huge arrays
    st.integers(0, 20_000).map(lambda n: [{"name": "x"}] * n),
    st.integers(1, 50).map(lambda d: _nested(d, 0, d % 2 == 0)),
).map(copy.deepcopy)

#: Where a mutated tree's splice text goes: JSON the encoder cannot write (an object with a
#: duplicate key, nesting deeper than its recursion limit).
SPLICE = "\u0001splice\u0001"


@st.composite
def mutated_tree(draw: st.DrawFn, tree: Any) -> tuple[Any, str | None]:
    """1-4 mutations of a JSON tree; returns (tree, splice): when ``splice`` is set, the tree
    holds SPLICE where that JSON text (a duplicate key, deep nesting) goes."""
    tree = copy.deepcopy(tree)
    for _ in range(draw(st.sampled_from((1, 1, 1, 2, 3, 4)))):
        paths = _paths(tree)
        if not paths:
            return draw(replacements), None
        ops = ("delete", "replace", "number", "number", "string", "copy", "swap", "rekey", "dup")
        op = draw(st.sampled_from((*ops, "deep")))
        if op in ("number", "string"):  # aim at a leaf of that kind (most of a frame is numbers)
            kind = (int, float) if op == "number" else str
            leaves = [q for q in paths if isinstance(_parent(tree, q)[q[-1]], kind)]
            paths = leaves or paths
        path = draw(st.sampled_from(paths))
        parent = _parent(tree, path)
        key = path[-1]
        if op == "number":
            parent[key] = draw(st.sampled_from(EXTREME_NUMBERS) | bad_numbers)
        elif op == "string":
            parent[key] = draw(unicode_garbage)
        elif op == "delete":
            del parent[key]
        elif op == "replace":
            parent[key] = draw(replacements)
        elif op == "copy" and isinstance(parent, list):
            parent.insert(draw(st.integers(0, len(parent))), copy.deepcopy(parent[key]))
        elif op == "swap" and isinstance(parent, list):
            j = draw(st.integers(0, len(parent) - 1))
            parent[key], parent[j] = parent[j], parent[key]
        elif op == "rekey" and isinstance(parent, dict):
            parent[draw(unicode_garbage)] = parent.pop(key)
        elif op == "deep":
            parent[key] = SPLICE
            return tree, _deep_text(draw(st.integers(100, 30_000)), draw(st.booleans()))
        elif op == "dup" and isinstance(parent, dict):
            # the same key twice in one object, the bad value first or last (last one wins)
            text = json.dumps(parent)
            extra = f"{json.dumps(key)}:{json.dumps(draw(replacements))}"
            if draw(st.booleans()):
                splice = "{" + extra + ("," if parent else "") + text[1:]
            else:
                splice = text[:-1] + ("," if parent else "") + extra + "}"
            if len(path) == 1:
                return SPLICE, splice
            _parent(tree, path[:-1])[path[-2]] = SPLICE
            return tree, splice
    return tree, None


def to_text(tree: Any, splice: str | None, ascii_only: bool = True) -> str:
    text = json.dumps(tree, ensure_ascii=ascii_only)
    if splice is not None:
        text = text.replace(json.dumps(SPLICE, ensure_ascii=ascii_only), splice, 1)
    return text


@st.composite
def text_damage(draw: st.DrawFn, text: str) -> str | bytes:
    """JSON text as a str (lone surrogates kept) or as bytes (surrogates as invalid UTF-8),
    maybe truncated, with bytes flipped or garbage inserted."""
    op = draw(st.sampled_from(("none",) * 5 + ("truncate", "flip", "insert")))
    if op == "none" and draw(st.booleans()):
        return text
    raw = text.encode("utf-8", "surrogatepass")
    if op == "truncate":
        raw = raw[: draw(st.integers(0, max(0, len(raw) - 1)))]
    elif op == "flip" and raw:
        b = bytearray(raw)
        for _ in range(draw(st.integers(1, 8))):
            b[draw(st.integers(0, len(b) - 1))] ^= draw(st.integers(1, 255))
        raw = bytes(b)
    elif op == "insert":
        i = draw(st.integers(0, len(raw)))
        raw = raw[:i] + draw(st.binary(min_size=1, max_size=16)) + raw[i:]
    if draw(st.booleans()):
        return raw
    return raw.decode("utf-8", draw(st.sampled_from(("replace", "surrogateescape", "ignore"))))


def valid_payload(source: str, seed: int) -> dict[str, Any]:
    return valid_handle_payload(seed) if source == SOURCE_HANDLE else valid_hand_payload(seed)


sources = st.sampled_from((SOURCE_HANDLE, SOURCE_HAND))
seeds = st.integers(0, 2**32 - 1)


@st.composite
def wire_payloads(draw: st.DrawFn, source: str) -> str | bytes:
    """What a transport or a recording hands the decoder: JSON text or bytes, any content."""
    kind = draw(st.sampled_from(("mutated",) * 6 + ("random_json", "random")))
    if kind == "random":
        return draw(st.binary(max_size=300) | unicode_garbage)
    if kind == "random_json":
        return draw(text_damage(json.dumps(draw(json_values))))
    tree, splice = draw(mutated_tree(valid_payload(source, draw(seeds))))
    return draw(text_damage(to_text(tree, splice, draw(st.booleans()))))


@st.composite
def socketio_payloads(draw: st.DrawFn, source: str) -> Any:
    """What python-socketio hands an event handler: a parsed JSON value (bytes where binary
    attachments were), or a str, or bytes."""
    kind = draw(st.sampled_from(("object", "object", "wire", "attachment")))
    if kind == "wire":
        return draw(wire_payloads(source))
    tree, splice = draw(mutated_tree(valid_payload(source, draw(seeds))))
    if splice is not None:
        text = to_text(tree, splice)
        try:  # as python-socketio's parser (the standard one) hands it over
            tree = json.loads(text)
        except RecursionError:  # it refuses this too: the message never reaches a handler
            return text
    if kind == "attachment":
        paths = _paths(tree)
        if not paths:
            return draw(st.binary(max_size=64))
        path = draw(st.sampled_from(paths))
        _parent(tree, path)[path[-1]] = draw(st.binary(max_size=64))
    return tree


# ---------------------------------------------------------------------------------------------
# what an accepted frame must be


def _check_pose(pose: schema.Pose) -> None:
    assert pose.position.shape == (3,) and pose.orientation_xyzw.shape == (4,)
    assert np.isfinite(pose.position).all() and np.isfinite(pose.orientation_xyzw).all()
    assert np.abs(pose.position).max() <= schema.MAX_COORD_M
    assert abs(np.linalg.norm(pose.orientation_xyzw) - 1.0) < 1e-9


def check_accepted(frame: schema.HandleFrame | schema.HandFrame) -> None:
    """Finite numbers of the right shapes, unique sides, and it serialises like the recorder
    and the latest-frame files serialise it."""
    assert type(frame.timestamp) is int and 0 <= frame.timestamp < 2**63
    assert type(frame.seq) is int and 0 <= frame.seq <= 2**53
    assert len(frame.data) <= schema.MAX_HANDS
    assert len({h.handedness for h in frame.data}) == len(frame.data)
    if isinstance(frame, schema.HandleFrame):
        for h in frame.data:
            assert h.handedness in schema.HANDEDNESS
            _check_pose(h.pose)
            if h.target_ray_pose is not None:
                _check_pose(h.target_ray_pose)
            assert np.isfinite(h.axes).all() and np.abs(h.axes).max(initial=0) <= 1 + 1e-6
            for b in h.buttons:
                assert math.isfinite(b.value) and 0.0 <= b.value <= 1.0
        doc = schema.encode_handle_frame(frame)
    else:
        for hand in frame.data:
            assert hand.handedness in schema.HANDEDNESS
            _check_pose(hand.pose)
            p, q = hand.joint_positions, hand.joint_orientations_xyzw
            assert p.shape == (NUM_JOINTS, 3) and q.shape == (NUM_JOINTS, 4)
            assert np.isfinite(p).all() and np.isfinite(q).all()
            assert np.abs(p).max() <= schema.MAX_COORD_M  # the frames only permute axes
            assert np.allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
        doc = schema.encode_hand_frame(frame)
    orjson.dumps(doc)  # the recorder's and the latest files' encoder: refuses bad strings


def drops_total(hub: InputHub, stream: str) -> int:
    return sum(hub.stats[stream].drops.values())


# ---------------------------------------------------------------------------------------------
# WebXR: the decoder and replay's ingest


@settings(FUZZ, max_examples=800)
@given(st.data())
def test_webxr_decoder_accepts_or_names_a_reason(data: st.DataObject) -> None:
    """decode_payload (web transport and replay): a valid frame or a ProtocolError with a
    documented reason; never another exception."""
    source = data.draw(sources)
    payload = data.draw(wire_payloads(source))
    with strict_warnings():
        try:
            frame = decode_payload(source, payload)
        except ProtocolError as exc:
            assert exc.reason in WEBXR_REASONS, exc
        else:
            check_accepted(frame)


@settings(FUZZ, max_examples=250)
@given(st.data())
def test_webxr_ingest_counts_every_drop_once(data: st.DataObject) -> None:
    """Replay's entry point: per payload either one accepted frame or one drop by reason."""
    hub = InputHub()
    with strict_warnings():
        for k in range(data.draw(st.integers(1, 4))):
            source = data.draw(sources)
            payload = data.draw(wire_payloads(source))
            stream = STREAM_HANDLE if source == SOURCE_HANDLE else STREAM_HAND
            frames_before, drops_before = hub.stats[stream].frames, drops_total(hub, stream)
            ok = ingest_payload(hub, source, payload, recv_ns=k * 10**7)
            frames_after, drops_after = hub.stats[stream].frames, drops_total(hub, stream)
            assert (frames_after - frames_before, drops_after - drops_before) == (
                (1, 0) if ok else (0, 1)
            )
    for stream in (STREAM_HANDLE, STREAM_HAND):
        assert set(hub.stats[stream].drops) <= WEBXR_REASONS
    for slots in (hub.handle, hub.hand):
        for sample in (slots[s].get() for s in schema.HANDEDNESS):
            if sample is not None:
                _check_pose(sample.frame.pose)


@FUZZ
@given(sources, seeds, st.booleans())
def test_valid_webxr_frames_are_accepted(source: str, seed: int, as_bytes: bool) -> None:
    text = json.dumps(valid_payload(source, seed))
    payload: str | bytes = text.encode() if as_bytes else text
    with strict_warnings():
        frame = decode_payload(source, payload)
        check_accepted(frame)
        assert ingest_payload(InputHub(), source, payload, recv_ns=0)


def _frame_bits(frame: schema.HandleFrame | schema.HandFrame) -> list[Any]:
    """Everything in a decoded frame, numbers as their bytes (so -0.0 differs from 0.0)."""
    out: list[Any] = [type(frame).__name__, frame.timestamp, frame.seq]

    def bits(v: Any) -> Any:
        if isinstance(v, np.ndarray):
            return (v.shape, v.dtype.str, v.tobytes())
        if isinstance(v, float):
            return struct.pack("<d", v)
        if isinstance(v, schema.Pose):
            return (bits(v.position), bits(v.orientation_xyzw))
        if isinstance(v, tuple):
            return tuple(bits(x) for x in v)
        if dataclasses.is_dataclass(v):
            return (type(v).__name__, *(bits(getattr(v, f.name)) for f in dataclasses.fields(v)))
        return (type(v).__name__, v)

    out.extend(bits(h) for h in frame.data)
    return out


@settings(FUZZ, max_examples=800)
@given(st.data())
def test_the_compiled_decoder_agrees_with_the_reference_bit_for_bit(data: st.DataObject) -> None:
    """wire.typed (the common case, compiled) accepts only what the reference decoders accept,
    with the same numbers to the bit; valid frames take it (it is the fast path)."""
    from mirrorlimb.wire import typed
    from mirrorlimb.wire.webxr import decode_payload_reference

    source = data.draw(sources)
    valid = data.draw(st.booleans())
    if valid:
        text = json.dumps(valid_payload(source, data.draw(seeds)))
        payload: str | bytes = text.encode() if data.draw(st.booleans()) else text
    else:
        payload = data.draw(wire_payloads(source))
    fast_decode = typed.handle_frame if source == SOURCE_HANDLE else typed.hand_frame
    with strict_warnings():
        fast = fast_decode(payload)
        try:
            ref: Any = decode_payload_reference(source, payload)
        except ProtocolError as exc:
            ref = exc
    if valid:
        assert fast is not None
    if fast is not None:
        assert not isinstance(ref, ProtocolError), (ref, payload)
        assert _frame_bits(fast) == _frame_bits(ref)


def test_the_compiled_controller_poses_match_the_reference_on_signed_zeros_and_norm_edges() -> None:
    """The controller path converts poses in plain floats (typed._robot_row): every sign of
    zero in every slot, quaternions at and just past the norm tolerance, and a few thousand
    random ones give the reference's bits, or both refuse."""
    from mirrorlimb.wire import typed
    from mirrorlimb.wire.webxr import decode_payload_reference

    rng = np.random.default_rng(7)
    tol = schema.QUAT_NORM_TOLERANCE
    positions: list[list[float]] = [list(p) for p in itertools.product((0.0, -0.0, 1.25), repeat=3)]
    quats: list[list[float]] = [
        [0.0, -0.0, 0.0, 1.0],
        [-0.0, -0.0, -0.0, -1.0],
        [-0.0, 1.0, 0.0, 0.0],
    ]
    for scale in (1.0 - tol, 1.0 + tol, 1.0 - 1.01 * tol, 1.0 + 1.01 * tol):
        quats.append([0.0, 0.0, 0.0, scale])
        quats.append([-0.5 * scale, 0.5 * scale, -0.5 * scale, 0.5 * scale])
    for q in rng.normal(size=(3000, 4)):
        quats.append(list(q / np.linalg.norm(q) * (1.0 + rng.uniform(-1.2 * tol, 1.2 * tol))))
    agreed = refused = 0
    for k, q in enumerate(quats):
        p = positions[k % len(positions)]
        q2 = quats[(k * 7 + 3) % len(quats)]
        pose = {"position": p, "orientation": q}
        ray = {"position": positions[(k + 5) % len(positions)], "orientation": q2}
        handle = {
            "id": "right", "handedness": "right", "profiles": [], "buttons": [],
            "axes": [0.0, -0.0], "pose": pose, "targetRayPose": ray,
        }  # fmt: skip
        payload = json.dumps({"timestamp": k, "seq": k, "data": [handle]})
        fast = typed.handle_frame(payload)
        try:
            ref: Any = decode_payload_reference(SOURCE_HANDLE, payload)
        except ProtocolError:
            ref = None
        assert (fast is None) == (ref is None), payload
        if fast is not None:
            assert _frame_bits(fast) == _frame_bits(ref), payload
            agreed += 1
        else:
            refused += 1
    assert agreed > 2000 and refused > 100  # both sides of the tolerance were exercised


# The inputs the fuzz found, as regular cases (each raised or got through before its fix).
def _handle_with(path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    p = valid_handle_payload(1)
    _parent(p, path)[path[-1]] = value
    return p


def _hand_with(path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    p = valid_hand_payload(2)
    _parent(p, path)[path[-1]] = value
    return p


HANDLE_POS0 = ("data", 0, "pose", "position", 0)
FOUND: list[tuple[str, str, dict[str, Any], str]] = [
    # a 400-digit integer is a JSON number that no float holds: OverflowError from numpy
    ("huge int position", SOURCE_HANDLE, _handle_with(HANDLE_POS0, 10**400), "out_of_range"),
    (
        "huge int button",
        SOURCE_HANDLE,
        _handle_with(("data", 0, "buttons", 0, "value"), -(10**400)),
        "out_of_range",
    ),
    ("huge int axis", SOURCE_HANDLE, _handle_with(("data", 0, "axes", 0), 10**400), "out_of_range"),
    (
        "huge int joint",
        SOURCE_HAND,
        _hand_with(("data", 0, "joints", 7, "orientation", 3), 10**400),
        "out_of_range",
    ),
    # huge finite components overflowed the norm: a RuntimeWarning (an error under -W error)
    (
        "huge quaternion",
        SOURCE_HANDLE,
        _handle_with(("data", 0, "pose", "orientation"), [1e200, 1e200, 0, 0]),
        "bad_quaternion",
    ),
    (
        "huge joint quaternion",
        SOURCE_HAND,
        _hand_with(("data", 0, "joints", 3, "orientation"), [0, 0, 1e300, 1]),
        "bad_quaternion",
    ),
    # a lone surrogate is valid JSON to the standard parser, but no UTF-8 encoder takes it:
    # accepted, it broke orjson in the recorder and in the latest-frame writer
    ("lone surrogate id", SOURCE_HANDLE, _handle_with(("data", 0, "id"), "\ud800x"), "bad_type"),
    (
        "lone surrogate profile",
        SOURCE_HANDLE,
        _handle_with(("data", 0, "profiles", 1), "\udfff"),
        "bad_type",
    ),
    ("lone surrogate hand id", SOURCE_HAND, _hand_with(("data", 0, "id"), "a\udbff"), "bad_type"),
]


@pytest.mark.parametrize(("name", "source", "payload", "reason"), FOUND, ids=[f[0] for f in FOUND])
def test_fuzz_findings_are_dropped_by_reason(
    name: str, source: str, payload: dict[str, Any], reason: str
) -> None:
    text = json.dumps(payload)  # ensure_ascii: surrogates travel as \\u escapes, like Socket.IO
    with strict_warnings():
        with pytest.raises(ProtocolError) as exc:
            decode_payload(source, text)
        assert exc.value.reason == reason
        hub = InputHub()
        assert not ingest_payload(hub, source, text, recv_ns=0)
    stream = STREAM_HANDLE if source == SOURCE_HANDLE else STREAM_HAND
    assert hub.stats[stream].drops == {reason: 1}


def _at_stack_depth(frames_deeper: int, fn: Callable[[], str]) -> str:
    return fn() if frames_deeper == 0 else _at_stack_depth(frames_deeper - 1, fn)


def test_verdict_does_not_depend_on_the_callers_stack_depth() -> None:
    """A payload orjson refuses (a 400-digit integer in a field the decoder ignores) with an
    array nested nearly as deep as the recursion limit allows in another: the standard
    parser's recursion shares Python's stack, so it was accepted from a shallow stack and
    dropped as bad_json from a deeper one (live and replay call it from different depths)."""
    payload = valid_handle_payload(1)
    payload["extra"] = 10**400
    frame: types.FrameType | None = sys._getframe()
    here = 0
    while frame is not None:
        frame, here = frame.f_back, here + 1
    depth = sys.getrecursionlimit() - here - 40  # parses from here, not from 100 frames deeper
    text = json.dumps(payload)[:-1] + ',"deep":' + "[" * depth + "]" * depth + "}"

    def verdict() -> str:
        try:
            decode_payload(SOURCE_HANDLE, text)
        except ProtocolError as exc:
            return exc.reason
        return "accepted"

    assert [_at_stack_depth(n, verdict) for n in (0, 100)] == ["bad_json", "bad_json"]
    # what the standard parser does get still parses: the same extra integer, shallow
    assert decode_payload(SOURCE_HANDLE, json.dumps(payload)).seq == payload["seq"]


def test_non_ascii_strings_that_are_valid_unicode_are_kept() -> None:
    p = _handle_with(("data", 0, "id"), "contrôleur \U0001f3ae")
    frame = decode_payload(SOURCE_HANDLE, json.dumps(p, ensure_ascii=False).encode())
    assert frame.data[0].id == "contrôleur \U0001f3ae"


# ---------------------------------------------------------------------------------------------
# WebXR: the Socket.IO handlers' entry point


@pytest.fixture(scope="module")
def cert(tmp_path_factory: pytest.TempPathFactory) -> tls.CertInfo:
    return tls.ensure_certificate(tmp_path_factory.mktemp("fuzz-cert"))


@pytest.fixture
def client_ssl(cert: tls.CertInfo) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=str(cert.path))


async def _server(cert: tls.CertInfo, tmp_path: Path, hub: InputHub) -> WebServer:
    cfg = dataclasses.replace(
        ServerConfig(), host="127.0.0.1", port=0, max_rate_hz=10_000.0, latest_file_hz=0.0
    )
    server = WebServer(
        cfg, hub, token=TOKEN, cert_file=cert.path, key_file=cert.key_path, latest_dir=tmp_path
    )
    await server.start()
    return server


async def _client(port: int, client_ssl: ssl.SSLContext) -> tuple[socketio.AsyncClient, Any]:
    session = aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=client_ssl))
    sio = socketio.AsyncClient(http_session=session, reconnection=False)
    await sio.connect(
        f"https://127.0.0.1:{port}", auth={"token": TOKEN}, transports=["websocket"], wait_timeout=5
    )
    return sio, session


async def _until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, "timed out"
        await asyncio.sleep(0.01)


async def test_socketio_handler_entry_counts_every_drop(
    cert: tls.CertInfo, client_ssl: ssl.SSLContext, tmp_path: Path
) -> None:
    """``WebServer.handle_payload`` (what both Socket.IO handlers call) for everything
    python-socketio can hand it, from the connected controller: one accept or one drop by a
    decoder reason per message; and replaying what it recorded gives the same counts."""
    hub = InputHub()
    raw: list[tuple[str, int, bytes | str]] = []
    hub.raw_sink = lambda source, t, payload: raw.append((source, t, payload))
    server = await _server(cert, tmp_path, hub)
    sio, session = await _client(server.port, client_ssl)
    try:
        await _until(lambda: server.controller_sid is not None)
        sid = server.controller_sid
        assert sid is not None
        clock = [time.monotonic_ns()]  # the server's clock: the client's rate buckets use it
        messages = [0, 0]

        @FUZZ
        @given(st.sampled_from((EVENT_HANDLE, EVENT_HAND)), st.data())
        def one_message(event: str, data: st.DataObject) -> None:
            source, stream = EVENTS[event]
            payload = data.draw(socketio_payloads(source))
            clock[0] += 10**9  # a second apart: the rate cap never decides
            before = (hub.stats[stream].frames, drops_total(hub, stream))
            with strict_warnings():
                ok = server.handle_payload(sid, event, payload, clock[0])
            after = (hub.stats[stream].frames, drops_total(hub, stream))
            assert (after[0] - before[0], after[1] - before[1]) == ((1, 0) if ok else (0, 1))
            assert set(hub.stats[stream].drops) <= WEBXR_REASONS, hub.stats[stream].drops
            messages[event == EVENT_HAND] += 1

        one_message()
    finally:
        await sio.disconnect()
        await session.close()
        await server.close()
    live = {
        s: (hub.stats[s].frames, dict(hub.stats[s].drops)) for s in (STREAM_HANDLE, STREAM_HAND)
    }
    assert sum(f + sum(d.values()) for f, d in live.values()) == sum(messages) == len(raw)
    again = InputHub()
    with strict_warnings():
        for source, t, payload in raw:
            ingest_payload(again, source, payload, t)
    assert {
        s: (again.stats[s].frames, dict(again.stats[s].drops)) for s in (STREAM_HANDLE, STREAM_HAND)
    } == live


async def test_socketio_events_of_every_shape_over_a_real_connection(
    cert: tls.CertInfo, client_ssl: ssl.SSLContext, tmp_path: Path
) -> None:
    """What a real client can emit: no argument, every JSON type, binary, binary inside an
    object, and several arguments (which used to raise TypeError inside python-socketio,
    uncounted). Every message is counted once; valid frames still pass."""
    hub = InputHub()
    server = await _server(cert, tmp_path, hub)
    sio, session = await _client(server.port, client_ssl)
    shapes: list[tuple[Any, ...]] = [
        (),
        (None,),
        ({"timestamp": 1},),
        ([1, 2, 3],),
        ("not json",),
        (b"\xff\xfe\x00",),
        (7,),
        (1.5,),
        (True,),
        ({"data": b"\x00" * 8},),
        (valid_handle_payload(1), 2),
        (json.dumps(valid_handle_payload(1)), "extra", {"a": 1}),
    ]
    try:
        await _until(lambda: server.controller_sid is not None)
        for event, stream in ((EVENT_HANDLE, STREAM_HANDLE), (EVENT_HAND, STREAM_HAND)):
            for args in shapes:
                if not args:
                    await sio.emit(event)
                else:  # python-socketio sends a tuple as that many arguments
                    await sio.emit(event, args if len(args) > 1 else args[0])
            valid = valid_handle_payload(2) if event == EVENT_HANDLE else valid_hand_payload(2)
            await sio.emit(event, valid)
            await sio.emit(event, json.dumps(valid))
            n = len(shapes) + 2
            await _until(lambda: hub.stats[stream].frames + drops_total(hub, stream) >= n)  # noqa: B023
            assert hub.stats[stream].frames == 2
            assert drops_total(hub, stream) == len(shapes)
            assert set(hub.stats[stream].drops) <= WEBXR_REASONS
    finally:
        await sio.disconnect()
        await session.close()
        await server.close()


# ---------------------------------------------------------------------------------------------
# UDP: HandStream (what the receiver's socket callback and replay call)


@functools.lru_cache(maxsize=64)
def _unity_hand(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    side = ("left", "right")[seed % 2]
    shape = PRESETS[sorted(PRESETS)[seed % len(PRESETS)]]
    pos, quat = hand_joints(side, shape, rng.uniform(-1, 1, 3), _unit_quats(rng, 1)[0])
    return frames.robot_to_unity_position(pos), frames.robot_to_unity_quat(quat)


def unity_hand(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A synthetic hand's 26 joints in Unity's frame (what the Unity sender sends); one of 64
    hands, each computed once."""
    return _unity_hand(seed % 64)


def resign(data: bytes | bytearray) -> bytes:
    body = bytes(data[: hp.BODY_SIZE])
    return body + hmac.digest(KEY, body, "sha256")[: hp.TAG_SIZE]


def sender_ns(seq: int) -> int:
    """A sender clock for sequence number ``seq`` at 60 Hz (wrapping within uint64)."""
    return (10**9 + seq * 16_666_667) % 2**64


F32_BAD = (math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, 150.0, 0.0, 2.0, -0.97)


@st.composite
def datagrams(draw: st.DrawFn, seq: int) -> bytes:
    """A valid packet for sequence number ``seq`` (MirrorLimb or legacy), maybe mutated."""
    seed = draw(seeds)
    pos, quat = unity_hand(seed)
    hand_id = seed % 2
    legacy = draw(st.integers(0, 4)) == 0
    if legacy:
        pkt = bytearray(hp.encode_legacy(hand_id, pos, quat))
        base = 1
    else:
        mask = hp.ALL_VALID if draw(st.booleans()) else draw(st.integers(0, hp.ALL_VALID))
        pkt = bytearray(hp.encode_mirrorlimb(hand_id, seq, sender_ns(seq), pos, quat, mask, KEY))
        base = hp.HEADER_SIZE
    op = draw(
        st.sampled_from(
            ("none", "none", "float", "header", "flip", "truncate", "extend", "random", "exact")
        )
    )
    if op == "float":
        for _ in range(draw(st.integers(1, 6))):
            j, c = draw(st.integers(0, NUM_JOINTS - 1)), draw(st.integers(0, 6))
            struct.pack_into("<f", pkt, base + 28 * j + 4 * c, draw(st.sampled_from(F32_BAD)))
    elif op == "header" and not legacy:
        field = draw(st.sampled_from(("magic", "version", "hand", "mask", "seq", "time")))
        if field == "magic":
            pkt[0:4] = draw(st.binary(min_size=4, max_size=4))
        elif field == "version":
            pkt[4] = draw(st.integers(0, 255))
        elif field == "hand":
            pkt[5] = draw(st.integers(0, 255))
        elif field == "mask":
            struct.pack_into("<I", pkt, 24, draw(st.integers(0, 2**32 - 1)))
        elif field == "seq":
            struct.pack_into("<Q", pkt, 8, draw(st.integers(0, 2**64 - 1)))
        else:
            struct.pack_into("<Q", pkt, 16, draw(st.integers(0, 2**64 - 1)))
    elif op == "header":
        pkt[0] = draw(st.integers(0, 255))
    elif op == "flip":
        for _ in range(draw(st.integers(1, 8))):
            pkt[draw(st.integers(0, len(pkt) - 1))] ^= draw(st.integers(1, 255))
    elif op == "truncate":
        return bytes(pkt[: draw(st.integers(0, len(pkt) - 1))])
    elif op == "extend":
        return bytes(pkt) + draw(st.binary(min_size=1, max_size=64))
    elif op == "random":
        return draw(st.binary(max_size=1000))
    elif op == "exact":
        pkt = bytearray(draw(st.binary(min_size=len(pkt), max_size=len(pkt))))
        if not legacy:
            pkt[0:6] = hp.MAGIC + bytes((hp.VERSION, hand_id))
    if not legacy and draw(st.booleans()):  # a sender holding the key
        return resign(pkt)
    return bytes(pkt)


def _check_hub_hands(hub: InputHub) -> None:
    for side in schema.HANDEDNESS:
        sample = hub.hand[side].get()
        if sample is None:
            continue
        hand = sample.frame
        p, q = hand.joint_positions, hand.joint_orientations_xyzw
        assert p.shape == (NUM_JOINTS, 3) and q.shape == (NUM_JOINTS, 4)
        assert np.isfinite(p).all() and np.isfinite(q).all()
        assert np.abs(p).max() <= schema.MAX_COORD_M
        # the receiver keeps the wire's norm: |q|^2 within 1 +- 2 tol, plus float32 rounding
        assert np.abs((q * q).sum(axis=1) - 1.0).max() <= 2 * schema.QUAT_NORM_TOLERANCE + 1e-6
        assert np.array_equal(hand.pose.position, p[1])


@settings(FUZZ, max_examples=300)
@given(st.data(), st.booleans(), st.booleans())
def test_udp_stream_counts_every_rejection_once(
    data: st.DataObject, legacy: bool, replay: bool
) -> None:
    """A sequence of (mostly mutated) datagrams from a few sources, live or replayed: each is
    accepted, late (a tolerated reordering, counted apart), or dropped under one reason."""
    hub = InputHub()
    stream = HandStream(UdpConfig(legacy=legacy, allow=("127.0.0.1", "::1")), hub, token=TOKEN)
    addrs = [("127.0.0.1", 5000), ("127.0.0.1", 5001), ("10.0.0.9", 7), ("::1", 9, 0, 0)]
    n = data.draw(st.integers(1, 12))
    seq = data.draw(st.integers(0, 2**64 - 100))
    with strict_warnings():
        for k in range(n):
            seq += data.draw(st.sampled_from((1, 1, 1, 0, -1, -3, 5, 2**20)))
            dgram = data.draw(datagrams(max(0, min(seq, 2**64 - 1))))
            recv_ns = 10**9 + k * data.draw(st.sampled_from((16_666_667, 1, 2 * 10**9)))
            before = (stream.accepted, stream.late, sum(stream.drops.values()))
            if replay:
                ok = stream.replay_datagram(dgram, recv_ns)
            else:
                ok = stream.handle_datagram(dgram, data.draw(st.sampled_from(addrs)), recv_ns)
            after = (stream.accepted, stream.late, sum(stream.drops.values()))
            delta = tuple(a - b for a, b in zip(after, before, strict=True))
            assert delta in ((1, 0, 0), (0, 1, 0), (0, 0, 1)), delta
            assert ok == (delta == (1, 0, 0))
    assert set(stream.drops) <= UDP_REASONS, stream.drops
    assert hub.stats[STATS_NAME].drops == stream.drops
    assert hub.stats[STATS_NAME].frames == stream.accepted
    assert stream.datagrams == n == stream.accepted + stream.late + sum(stream.drops.values())
    _check_hub_hands(hub)


@settings(FUZZ, max_examples=100)
@given(seeds, st.integers(0, 2**63), st.booleans())
def test_valid_udp_streams_are_accepted(seed: int, seq0: int, legacy: bool) -> None:
    """Valid packets in order, both hands, from one source: every one accepted."""
    hub = InputHub()
    stream = HandStream(UdpConfig(legacy=legacy), hub, token=TOKEN)
    with strict_warnings():
        for k in range(6):
            pos, quat = unity_hand(seed + k)
            hand_id = k % 2
            if legacy:
                pkt = hp.encode_legacy(hand_id, pos, quat)
            else:
                pkt = hp.encode_mirrorlimb(
                    hand_id, seq0 + k // 2, 10**9 + k * 8_000_000, pos, quat, hp.ALL_VALID, KEY
                )
            assert stream.handle_datagram(pkt, ("127.0.0.1", 4000), 10**9 + k * 8_000_000)
    assert stream.accepted == 6 and not stream.drops
    _check_hub_hands(hub)


def test_huge_float32_quaternion_is_dropped_without_a_warning() -> None:
    """Found by the fuzz: the quat_norm message took the norm in float32, which overflowed
    (a RuntimeWarning; an error under -W error) for components near float32's maximum."""
    pos, quat = unity_hand(3)
    pkt = bytearray(hp.encode_mirrorlimb(1, 1, 10**9, pos, quat, hp.ALL_VALID, KEY))
    struct.pack_into("<f", pkt, hp.HEADER_SIZE + 28 * 4 + 12, 3.4e38)
    with strict_warnings(), pytest.raises(ProtocolError) as exc:
        hp.decode_packet(resign(pkt), KEY, legacy_ok=False)
    assert exc.value.reason == "quat_norm"


async def test_udp_receiver_over_a_real_socket_counts_every_datagram() -> None:
    """The receiver's socket path (stamp, handle, catch-all) with mutated datagrams sent over
    loopback: every datagram is counted once, and none under ``internal``."""
    hub = InputHub()
    receiver = UdpHandReceiver(
        UdpConfig(host="127.0.0.1", port=0, legacy=True, reorder_window=8), hub, token=TOKEN
    )
    await receiver.start()
    sent: list[bytes] = []

    @settings(FUZZ, max_examples=60)
    @given(st.integers(0, 20).flatmap(datagrams))
    def collect(d: bytes) -> None:
        sent.append(d)

    collect()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for d in sent:
            sock.sendto(d, ("127.0.0.1", receiver.port))
            await asyncio.sleep(0)  # let the loop read (the socket buffer is small)
        await _until(lambda: receiver.datagrams >= len(sent))
    finally:
        sock.close()
        await receiver.close()
    snap = receiver.snapshot()
    assert snap["datagrams"] == len(sent)
    assert snap["accepted"] + snap["late"] + snap["dropped"] == len(sent)
    assert "internal" not in snap["drops"] and set(snap["drops"]) <= UDP_REASONS
    _check_hub_hands(hub)
