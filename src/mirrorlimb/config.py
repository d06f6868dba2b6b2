"""Configuration: nested frozen dataclasses, loaded from one TOML file.

Every default lives here, once. Each field carries its valid range (``min``/``max``) or its
``choices`` in the dataclass field metadata; :func:`load` checks every field against them and
raises :class:`~mirrorlimb.errors.ConfigError` naming the field (``gate.delta1_m``), the bad
value and what would be valid. Units are part of field names (``_m``, ``_rad``, ``_hz``, ``_ms``).

Sections belong to stages: ``server`` (HTTPS/Socket.IO), ``udp`` (hand stream), ``control``
(the tick), ``teleop`` (operator intent), ``gate`` (the four-layer filter), ``ik`` (arm IK),
``retarget`` (hands), ``sim`` (MuJoCo), ``record`` (MCAP episodes).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mirrorlimb.errors import ConfigError

log = logging.getLogger(__name__)


def _f(
    default: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    choices: tuple[Any, ...] | None = None,
    doc: str = "",
) -> Any:
    """A config field with its default, valid range or choices, and a one-line description."""
    meta: dict[str, Any] = {"doc": doc}
    if lo is not None:
        meta["min"] = lo
    if hi is not None:
        meta["max"] = hi
    if choices is not None:
        meta["choices"] = choices
    if isinstance(default, (list, tuple)):
        default_tuple = tuple(default)
        return field(default_factory=lambda: default_tuple, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ServerConfig:
    """HTTPS + Socket.IO server for the headset page and the HTTP API."""

    host: str = _f("0.0.0.0", doc="address to listen on")
    port: int = _f(8443, lo=0, hi=65535, doc="HTTPS port (0 picks a free one)")
    token: str = _f("", doc="shared secret; empty means a random one per start")
    cert_file: str = _f("", doc="PEM certificate to use instead of the generated one")
    key_file: str = _f("", doc="PEM private key for cert_file")
    max_message_bytes: int = _f(
        65536, lo=1024, hi=16 * 1024 * 1024, doc="larger Socket.IO messages are dropped"
    )
    max_rate_hz: float = _f(
        200.0, lo=1.0, hi=10000.0, doc="per-client, per-event frame rate cap; excess is dropped"
    )
    max_clients: int = _f(
        64, lo=1, hi=4096, doc="Socket.IO connections at once; more are refused (too_many_clients)"
    )
    connect_rate_hz: float = _f(
        20.0,
        lo=0.0,
        hi=100000.0,
        doc="new connections (Socket.IO sessions, input sockets) a second from one address, "
        "after a burst of 3 s' worth; more get HTTP 429 (connect_rate_limited) before any "
        "session is made; 0 = no limit",
    )
    connect_rate_total_hz: float = _f(
        60.0,
        lo=0.0,
        hi=100000.0,
        doc="the same over all addresses together (a storm from many); 0 = no limit",
    )
    input_socket: bool = _f(
        True,
        doc="also take the page's input frames over a plain WebSocket (/ws/input: a third "
        "of Socket.IO's CPU per frame); false: Socket.IO only (the page falls back by itself)",
    )
    latest_dir: str = _f("", doc="where latest-frame JSON files go; empty = user data dir")
    latest_file_hz: float = _f(
        10.0, lo=0.0, hi=200.0, doc="latest-frame files are rewritten at most this often; 0 = off"
    )
    event_loop: str = _f(
        "uvloop",
        choices=("uvloop", "asyncio"),
        doc="the daemon's event loop (serve, demo): uvloop (libuv: less CPU per message and "
        "less loop lag; asyncio's own when uvloop is not installed) or asyncio",
    )
    ping_interval_s: float = _f(
        10.0, lo=1.0, hi=120.0, doc="Engine.IO ping period (keeps idle headset links alive)"
    )
    ping_timeout_s: float = _f(
        20.0, lo=1.0, hi=300.0, doc="a client silent this long after a ping is dropped"
    )
    scene_rate_hz: float = _f(
        60.0, lo=0.0, hi=240.0, doc="scene body poses sent to the page per second; 0 = no scene"
    )
    observer_scene_rate_hz: float = _f(
        15.0,
        lo=1.0,
        hi=240.0,
        doc="scene poses and targets per second to pages other than the controller "
        "(observers); the controller's page gets scene_rate_hz",
    )
    scene_max_triangles: int = _f(
        100_000, lo=1000, hi=5_000_000, doc="triangle budget of the scene GLB sent to the page"
    )
    scene_placement: str = _f(
        "overlay",
        choices=("overlay", "front"),
        doc="overlay: the robot's wrist drawn at the operator's hand on engage; "
        "front: the scene stands in front of the operator",
    )
    scene_front_distance_m: float = _f(
        1.2, lo=0.0, hi=20.0, doc="front placement: robot base this far ahead of the operator"
    )
    scene_front_yaw_deg: float = _f(
        180.0, lo=-360.0, hi=360.0, doc="front placement: robot heading; 180 = facing the operator"
    )


@dataclass(frozen=True)
class UdpConfig:
    """UDP receiver for 26-joint OpenXR hand packets."""

    host: str = _f("0.0.0.0", doc="address to listen on")
    port: int = _f(8090, lo=0, hi=65535, doc="UDP port (0 picks a free one)")
    legacy: bool = _f(False, doc="accept RealMirror's unauthenticated 729-byte packets")
    allow: tuple[str, ...] = _f((), doc="source addresses allowed; empty = any")
    reorder_window: int = _f(
        8, lo=0, hi=1024, doc="late packets within this many sequence numbers are accepted"
    )
    max_age_ms: float = _f(
        500.0,
        lo=1.0,
        hi=60000.0,
        doc="packets delayed this much more than the stream's least-delayed packet are dropped",
    )
    expiry_ms: float = _f(
        1000.0,
        lo=50.0,
        hi=60000.0,
        doc="a stream silent this long is forgotten; another source may then drive its hand",
    )


@dataclass(frozen=True)
class ControlConfig:
    """The fixed-rate control tick."""

    rate_hz: float = _f(100.0, lo=10.0, hi=1000.0, doc="control tick rate")
    max_joint_speed_rad_s: float = _f(
        3.0, lo=0.1, hi=50.0, doc="every joint command is rate-limited to this (and the URDF's)"
    )
    stale_timeout_ms: float = _f(
        150.0, lo=10.0, hi=5000.0, doc="an input stream older than this holds the robot"
    )
    gil_switch_interval_ms: float = _f(
        1.0,
        lo=0.0,
        hi=100.0,
        doc="sys.setswitchinterval while the daemon runs: how long another thread may hold "
        "Python's interpreter lock once the control thread wants it (Python's default is 5; "
        "0 = leave it)",
    )
    on_input: bool = _f(
        True,
        doc="commands on input arrival: a fresh sample is taken through the control stages "
        "as soon as it arrives, physics keeps its fixed step (false: only on the tick grid)",
    )
    thread_priority: str = _f(
        "auto",
        choices=("auto", "realtime", "normal"),
        doc="control thread scheduling: auto = real-time FIFO where allowed, else nice -10, "
        "else normal; realtime = FIFO or refuse to start; normal = leave it",
    )
    realtime_priority: int = _f(
        10, lo=1, hi=99, doc="SCHED_FIFO priority of the control thread (auto, realtime)"
    )
    isolate_cpu: bool = _f(
        True,
        doc="with two or more CPUs, the control thread runs alone on the last one and the "
        "daemon's other threads (event loop, recorder) on the rest",
    )


@dataclass(frozen=True)
class TeleopConfig:
    """Operator intent: clutch, relative motion, fine-tune, closure."""

    mode_left: str = _f(
        "auto",
        choices=("auto", "handle", "hand"),
        doc="input of the left arm; auto = controller when one is tracked, else the hand",
    )
    mode_right: str = _f(
        "auto",
        choices=("auto", "handle", "hand"),
        doc="input of the right arm; auto = controller when one is tracked, else the hand",
    )
    motion_scale: float = _f(
        0.0,
        lo=0.0,
        hi=10.0,
        doc="robot motion per metre of operator motion (rotations stay 1:1); "
        "0 = the robot definition's [teleop] motion_scale",
    )
    position_only: bool = _f(
        False,
        doc="ignore the input's orientation: the wrist keeps its orientation from the engage "
        "point (for IK that ignores orientation altogether: ik.orientation_weight = 0)",
    )
    engage_button: int = _f(1, lo=0, hi=15, doc="xr-standard button held to engage (1 squeeze)")
    engage_threshold: float = _f(0.5, lo=0.05, hi=1.0, doc="button value that counts as held")
    closure_button: int = _f(0, lo=0, hi=15, doc="analog button driving hand closure (0 trigger)")
    roll_plus_button: int = _f(4, lo=0, hi=15, doc="held while engaged: wrist roll + (A/X)")
    roll_minus_button: int = _f(5, lo=0, hi=15, doc="held while engaged: wrist roll - (B/Y)")
    reset_button: int = _f(3, lo=0, hi=15, doc="thumbstick press: reset the wrist fine-tune")
    finetune_rate_rad_s: float = _f(
        0.8, lo=0.0, hi=10.0, doc="wrist fine-tune speed at full thumbstick deflection"
    )
    finetune_max_rad: float = _f(1.2, lo=0.0, hi=3.14, doc="largest fine-tune per axis")
    stick_deadzone: float = _f(0.15, lo=0.0, hi=0.9, doc="thumbstick deflection ignored")
    home_speed_m_s: float = _f(0.10, lo=0.01, hi=1.0, doc="speed of the move-home chord")
    home_speed_rad_s: float = _f(0.5, lo=0.01, hi=5.0, doc="joint speed of the move-home chord")
    discard_hold_ms: float = _f(
        1000.0,
        lo=100.0,
        hi=10000.0,
        doc="left thumbstick press held this long discards the episode",
    )
    reset_hold_ms: float = _f(
        1000.0,
        lo=100.0,
        hi=10000.0,
        doc="right A + B held this long (arm released) resets the robot and the scene",
    )
    gesture_pinch_m: float = _f(
        0.025, lo=0.005, hi=0.1, doc="thumb-little tip distance that counts as the engage pinch"
    )
    gesture_hold_ms: float = _f(
        500.0, lo=50.0, hi=5000.0, doc="engage pinch held this long toggles engagement"
    )
    workspace_half_extent_m: float = _f(
        0.6, lo=0.05, hi=5.0, doc="wrist targets are clipped to this box around the home pose"
    )
    workspace_min_z_m: float = _f(0.0, lo=-5.0, hi=5.0, doc="wrist targets stay above this z")


@dataclass(frozen=True)
class GateConfig:
    """The paper's four-layer jitter/jump gate plus the extra position-jump layer.

    Defaults are RealMirror's shipped values where it has one (1 mm deadband, 0.10 m position
    jump, 30 deg IK joint jump, 1e-3 rad IK output deadband); see docs/gate.md.
    """

    delta1_m: float = _f(0.001, lo=0.0, hi=0.05, doc="layer 1: raw end-effector deadband")
    delta1_rad: float = _f(
        0.01, lo=0.0, hi=0.5, doc="layer 1: raw orientation / hand-angle deadband"
    )
    delta2_m: float = _f(0.001, lo=0.0, hi=0.05, doc="layer 2: IK-side target deadband")
    delta2_rad: float = _f(0.01, lo=0.0, hi=0.5, doc="layer 2: IK-side target rotation deadband")
    ik_deadband_rad: float = _f(
        1e-3, lo=0.0, hi=0.5, doc="layer 2: IK output deadband, L2 norm of the joint step"
    )
    epsilon1_rad: float = _f(
        0.5236, lo=0.01, hi=math.pi, doc="layer 3: max raw joint-angle jump per frame"
    )
    epsilon2_rad: float = _f(
        0.5236, lo=0.01, hi=math.pi, doc="layer 4: max IK joint jump per frame (RealMirror 30 deg)"
    )
    position_jump_m: float = _f(
        0.10, lo=0.005, hi=2.0, doc="extra layer: max raw end-effector jump per frame"
    )
    recovery_frames: int = _f(
        10, lo=1, hi=1000, doc="consecutive consistent frames that re-accept a relocation"
    )
    recovery_speed_m_s: float = _f(
        0.25, lo=0.01, hi=5.0, doc="speed of the ramp towards a re-accepted relocation"
    )
    recovery_speed_rad_s: float = _f(
        1.5, lo=0.05, hi=20.0, doc="angular / joint speed of the recovery ramps"
    )
    smoothing: str = _f("kalman", choices=("none", "kalman"), doc="smoother after layer 1")
    kalman_accel_noise_m_s2: float = _f(
        0.1, lo=1e-6, hi=1e6, doc="constant-velocity model acceleration noise (1 sigma)"
    )
    kalman_measurement_noise_m: float = _f(
        0.001, lo=1e-6, hi=1.0, doc="expected input position noise (1 sigma)"
    )


@dataclass(frozen=True)
class IkConfig:
    """Arm inverse kinematics."""

    orientation_weight: float = _f(
        0.3,
        lo=0.0,
        hi=100.0,
        doc="metres of position error worth one radian; 0 solves for position only",
    )
    max_iterations: int = _f(20, lo=1, hi=1000, doc="iterations per arm per tick")
    damping: float = _f(
        1e-6, lo=1e-12, hi=10.0, doc="base damping (m^2); the squared error is added to it"
    )
    posture_weight: float = _f(0.05, lo=0.0, hi=10.0, doc="null-space pull to the rest posture")
    tolerance_m: float = _f(1e-4, lo=1e-7, hi=0.1, doc="converged below this position error")
    tolerance_rad: float = _f(1e-3, lo=1e-7, hi=1.0, doc="converged below this rotation error")
    restarts: int = _f(4, lo=0, hi=64, doc="multi-start seeds tried when the warm start fails")
    restart_budget_iterations: int = _f(
        60, lo=0, hi=10000, doc="iterations per arm per tick spent on restart seeds"
    )
    max_step_rad: float = _f(0.5, lo=0.01, hi=3.2, doc="largest joint change per iteration")


@dataclass(frozen=True)
class RetargetConfig:
    """Hand retargeting."""

    max_iterations: int = _f(10, lo=1, hi=200, doc="optimiser iterations per hand per tick")
    pinch_threshold_m: float = _f(
        0.03, lo=0.0, hi=0.2, doc="human thumb-index distance below which pinch is driven"
    )
    hand_scale: float = _f(
        0.0, lo=0.0, hi=5.0, doc="robot/human hand size ratio; 0 = calibrate from an open hand"
    )
    pair_weight: float = _f(
        1.0, lo=0.0, hi=100.0, doc="weight of thumb-index/middle vectors vs wrist-tip vectors"
    )
    pinch_weight: float = _f(
        10.0, lo=0.0, hi=1000.0, doc="weight of the pinch prior (robot thumb-index together)"
    )
    damping: float = _f(1e-4, lo=1e-9, hi=1.0, doc="initial Levenberg-Marquardt damping, m^2/rad^2")
    step_tol_rad: float = _f(
        5e-4, lo=1e-9, hi=0.1, doc="the optimiser stops when no joint step exceeds this"
    )
    restart_tol_m: float = _f(
        0.002,
        lo=0.0,
        hi=1.0,
        doc="tip error after which the optimiser retries from another seed; 0 = never",
    )
    gripper_closed_pinch_m: float = _f(
        0.015, lo=0.0, hi=0.2, doc="human thumb-index tip distance mapped to a closed gripper"
    )
    gripper_open_pinch_m: float = _f(
        0.08, lo=0.005, hi=0.3, doc="human thumb-index tip distance mapped to a fully open gripper"
    )


@dataclass(frozen=True)
class SimConfig:
    """MuJoCo simulation."""

    decimate_meshes: bool = _f(True, doc="simplify meshes (cached per user) for faster loads")
    decimate_faces: int = _f(2000, lo=100, hi=1_000_000, doc="target faces per mesh")
    arm_self_collision: bool = _f(False, doc="arms collide with the torso")
    mesh_cache_dir: str = _f("", doc="decimated-mesh cache directory ('' = per-user cache)")
    sleep: bool = _f(
        True,
        doc="objects at rest sleep (MuJoCo island sleeping; they wake when touched); "
        "robots never sleep",
    )


@dataclass(frozen=True)
class RecordConfig:
    """MCAP episodes."""

    dir: str = _f("recordings", doc="directory episodes are written to")
    queue_size: int = _f(4096, lo=16, hi=1_000_000, doc="writer queue; overflow is counted")
    chunk_bytes: int = _f(262144, lo=4096, hi=64 * 1024 * 1024, doc="MCAP chunk size")
    camera_rate_hz: float = _f(15.0, lo=0.0, hi=120.0, doc="camera frame rate (0 = off)")
    camera_width: int = _f(320, lo=16, hi=3840, doc="camera image width, px")
    camera_height: int = _f(240, lo=16, hi=2160, doc="camera image height, px")
    jpeg_quality: int = _f(85, lo=1, hi=100, doc="JPEG quality")
    cameras: tuple[str, ...] = _f(
        (), doc="cameras to record (names in the robot's model); empty = all of them"
    )
    chunk_max_age_s: float = _f(
        0.5,
        lo=0.01,
        hi=10.0,
        doc="an open chunk older than this is closed and flushed (bounds the loss on a crash)",
    )
    compression: str = _f("zstd", choices=("zstd", "lz4", "none"), doc="chunk compression")


@dataclass(frozen=True)
class TaskConfig:
    """The robot's task and its scene layouts."""

    seed: int = _f(
        0, lo=0, hi=2**31 - 1, doc="layout seed of the first episode; a reset takes the next"
    )


@dataclass(frozen=True)
class Config:
    """The effective configuration of one daemon."""

    robot: str = _f("g1_dex", doc="robot definition under robots/")
    server: ServerConfig = field(default_factory=ServerConfig)
    udp: UdpConfig = field(default_factory=UdpConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    teleop: TeleopConfig = field(default_factory=TeleopConfig)
    gate: GateConfig = field(default_factory=GateConfig)
    ik: IkConfig = field(default_factory=IkConfig)
    retarget: RetargetConfig = field(default_factory=RetargetConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    task: TaskConfig = field(default_factory=TaskConfig)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(path: str, tp: Any, value: Any, meta: Mapping[str, Any]) -> Any:
    """Return ``value`` converted to ``tp`` or raise ConfigError naming ``path``."""
    origin = typing.get_origin(tp)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} = {value!r}: must be true or false")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} = {value!r}: must be an integer")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} = {value!r}: must be a number")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{path} = {value!r}: must be a finite number")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} = {value!r}: must be a string")
    elif origin is tuple:
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{path} = {value!r}: must be a list of strings")
        value = tuple(value)
    else:  # pragma: no cover - a new field type needs a rule here
        raise ConfigError(f"{path}: unsupported field type {_type_name(tp)}")
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and value < lo:
        raise ConfigError(f"{path} = {value!r}: must be >= {lo} (valid: {_range_text(meta)})")
    if hi is not None and value > hi:
        raise ConfigError(f"{path} = {value!r}: must be <= {hi} (valid: {_range_text(meta)})")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{path} = {value!r}: must be one of {', '.join(map(str, choices))}")
    return value


def _range_text(meta: Mapping[str, Any]) -> str:
    lo, hi = meta.get("min"), meta.get("max")
    return f"{'-inf' if lo is None else lo} .. {'inf' if hi is None else hi}"


def _build(cls: type[Any], data: Mapping[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        where = f"[{prefix.rstrip('.')}]" if prefix else "the top level"
        raise ConfigError(
            f"unknown key {prefix}{unknown[0]!s} in {where}; valid keys: {', '.join(fields)}"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        tp = hints[name]
        path = prefix + name
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, Mapping):
                raise ConfigError(f"{path} must be a table ([{path}]), got {value!r}")
            kwargs[name] = _build(typing.cast(type[Any], tp), value, path + ".")
        else:
            kwargs[name] = _check_value(path, tp, value, fields[name].metadata)
    return cls(**kwargs)


def _upgrade(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """Read keys of older files (and recorded episodes) that have moved, with a warning.

    ``ik.position_only`` duplicated ``ik.orientation_weight = 0`` (what it did) next to
    ``teleop.position_only`` (which keeps the wrist's orientation): ``true`` becomes
    ``ik.orientation_weight = 0``, ``false`` is dropped.
    """
    ik = data.get("ik")
    if not (isinstance(ik, Mapping) and "position_only" in ik):
        return data
    value = ik["position_only"]
    if not isinstance(value, bool):
        raise ConfigError(
            f"ik.position_only must be true or false, got {value!r}; it is replaced by "
            "ik.orientation_weight = 0 (position-only IK)"
        )
    ik = {k: v for k, v in ik.items() if k != "position_only"}
    if value:
        ik["orientation_weight"] = 0.0
    log.warning(
        "config: ik.position_only is replaced by ik.orientation_weight = 0 (position-only IK); "
        "read ik.position_only = %s as %s",
        str(value).lower(),
        "ik.orientation_weight = 0" if value else "nothing (it did nothing)",
    )
    return {**data, "ik": ik}


def from_dict(data: Mapping[str, Any]) -> Config:
    """Build and validate a :class:`Config` from a nested mapping (as TOML gives)."""
    cfg: Config = _build(Config, _upgrade(data), "")
    validate(cfg)
    return cfg


def validate(cfg: Config) -> None:
    """Check every field of ``cfg`` (also the defaults and programmatic replacements)."""

    def walk(obj: Any, prefix: str) -> None:
        hints = typing.get_type_hints(type(obj))
        for f in dataclasses.fields(obj):
            value = getattr(obj, f.name)
            if dataclasses.is_dataclass(value):
                walk(value, prefix + f.name + ".")
            else:
                _check_value(prefix + f.name, hints[f.name], value, f.metadata)

    walk(cfg, "")


def load(path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> Config:
    """Load the effective configuration: defaults, then ``path`` (TOML), then ``overrides``.

    ``overrides`` maps dotted names (``"server.port"``) to values, e.g. from CLI flags.
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"cannot read config file {p}: {exc.strerror}") from exc
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {p} is not valid TOML: {exc}") from exc
    for dotted, value in (overrides or {}).items():
        node = data
        *parents, leaf = dotted.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return from_dict(data)


def replace(cfg: Config, **dotted: Any) -> Config:
    """Return a validated copy of ``cfg`` with dotted fields replaced (``gate__delta1_m=...``).

    Double underscores separate sections so names stay valid keyword arguments.
    """
    data = to_dict(cfg)
    for key, value in dotted.items():
        node = data
        *parents, leaf = key.split("__")
        for part in parents:
            node = node[part]
        node[leaf] = value
    return from_dict(data)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (tuples become lists)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(cfg: Config) -> str:
    """The configuration as TOML that :func:`load` reads back to an equal Config."""
    lines: list[str] = []
    sections: list[tuple[str, Any]] = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            sections.append((f.name, value))
        else:
            lines.append(f"{f.name} = {_toml_value(value)}  # {f.metadata.get('doc', '')}")
    for name, section in sections:
        lines.append("")
        doc = (type(section).__doc__ or "").strip().splitlines()[0]
        lines.append(f"[{name}]  # {doc}")
        for f in dataclasses.fields(section):
            value = getattr(section, f.name)
            comment = f.metadata.get("doc", "")
            if "min" in f.metadata or "max" in f.metadata:
                comment += f" [{_range_text(f.metadata)}]"
            if "choices" in f.metadata:
                comment += f" [{' | '.join(map(str, f.metadata['choices']))}]"
            lines.append(f"{f.name} = {_toml_value(value)}  # {comment}")
    return "\n".join(lines) + "\n"


def loopback_overrides(record_dir: str | os.PathLike[str], **extra: Any) -> dict[str, Any]:
    """Overrides for a daemon on 127.0.0.1 with OS-chosen ports (tests and benchmarks never
    bind other addresses), recording into ``record_dir``; ``extra`` adds dotted overrides."""
    return {
        "server.host": "127.0.0.1",
        "server.port": 0,
        "udp.host": "127.0.0.1",
        "udp.port": 0,
        "record.dir": str(record_dir),
        **extra,
    }
