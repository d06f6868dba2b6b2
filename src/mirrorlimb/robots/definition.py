"""Robot definitions are data: a folder per robot with ``robot.toml`` (+ an MJCF scene
fragment). This module finds the folders (the package's own ``robots/`` and
``$MIRRORLIMB_ROBOT_PATH``) and parses ``robot.toml`` into a validated :class:`RobotDef`."""

from __future__ import annotations

import logging
import math
import os
import re
import sys
import sysconfig
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64
from mirrorlimb.robots.spec import HAND_KIND_ALIASES, ArmSpec, HandSpec
from mirrorlimb.robots.task import TaskDef, parse_task

log = logging.getLogger(__name__)

ERD_PACKAGE = "example-robot-data"


def share_dir() -> Path:
    """The cmeel prefix's ``share`` directory holding ``example-robot-data`` (found at run time)."""
    candidates = [Path(sysconfig.get_paths()["purelib"]), Path(sysconfig.get_paths()["platlib"])]
    candidates += [Path(p) for p in sys.path if p]
    for base in candidates:
        share = base / "cmeel.prefix" / "share"
        if (share / ERD_PACKAGE / "robots").is_dir():
            return share
    raise RobotError(
        "example-robot-data not found: no cmeel.prefix/share/example-robot-data in "
        "site-packages (pip install example-robot-data)"
    )


ROBOT_DATA_PACKAGE = "mirrorlimb.robot_data"


def robot_defs_dir() -> Path:
    """Folder holding one sub-folder per robot definition: the repository's top-level
    ``robots/``, installed with the package as ``mirrorlimb.robot_data`` (pyproject.toml)."""
    return Path(str(resources.files(ROBOT_DATA_PACKAGE)))


ROBOT_PATH_ENV = "MIRRORLIMB_ROBOT_PATH"
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]*$")


def robot_search_dirs() -> list[Path]:
    """Where robot folders are looked up: each directory in ``$MIRRORLIMB_ROBOT_PATH``
    (os.pathsep-separated; first match wins), then the package's own ``robots/``."""
    extra = [Path(p) for p in os.environ.get(ROBOT_PATH_ENV, "").split(os.pathsep) if p]
    return [*extra, robot_defs_dir()]


def robot_folder(name: str) -> Path:
    """The folder of robot ``name`` (RobotError listing the valid names if there is none)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise _unknown(str(name))
    for root in robot_search_dirs():
        if (root / name / "robot.toml").is_file():
            return root / name
    raise _unknown(name)


def robot_names() -> list[str]:
    """Names of the robot definitions found in :func:`robot_search_dirs`, sorted."""
    names: set[str] = set()
    for root in robot_search_dirs():
        if root.is_dir():
            names.update(p.name for p in root.iterdir() if (p / "robot.toml").is_file())
    return sorted(names)


def _unknown(name: str) -> RobotError:
    return RobotError(f"unknown robot {name!r}; valid robots: {', '.join(robot_names())}")


# ------------------------------------------------------------------------------------------
# robot.toml


@dataclass(frozen=True)
class FrameDef:
    """An extra frame: ``parent`` link + offset (metres, URDF roll-pitch-yaw radians)."""

    name: str
    parent: str
    pos_m: F64
    rpy_rad: F64


@dataclass(frozen=True)
class ActuatorGroup:
    """Position-actuator gains and joint properties for a set of joints.

    ``forcerange`` (N m, or N for prismatic joints) caps the actuator force symmetrically;
    0 means the URDF effort limit (no cap if the URDF gives none).
    """

    joints: tuple[str, ...]
    kp: float
    kv: float
    armature: float
    frictionloss: float
    damping: float
    forcerange: float = 0.0


CONES = {"pyramidal": 0, "elliptic": 1}


@dataclass(frozen=True)
class PhysicsDef:
    """Solver options: friction cone, impedance ratio and noslip iterations (MuJoCo names)."""

    cone: str = "pyramidal"
    impratio: float = 1.0
    noslip_iterations: int = 0


@dataclass(frozen=True)
class ContactDef:
    """Contact properties of every collision geom of the hands (the wrist frame's link and all
    links below it), as MuJoCo geom attributes. None keeps MuJoCo's (or the URDF's) value."""

    friction: F64 | None = None  # sliding, torsional, rolling
    condim: int | None = None
    solref: F64 | None = None  # timeconst s, dampratio
    solimp: F64 | None = None  # dmin, dmax, width m, midpoint, power
    margin: float | None = None  # m


@dataclass(frozen=True)
class CameraDef:
    """A camera on ``body`` (``"world"`` for a fixed one).

    ``xyaxes`` are the camera's x (right) and y (up) axes in the body frame; it looks along -z.
    """

    name: str
    body: str
    pos_m: F64
    xyaxes: F64
    fovy_deg: float


@dataclass(frozen=True)
class RobotDef:
    """The parsed contents of one robot folder."""

    name: str
    folder: Path
    description: str
    urdf: str
    scene: str
    physics_dt_s: float
    base_pos_m: F64
    base_rpy_rad: F64
    mesh_replace: tuple[tuple[str, str], ...]
    lock_joints: tuple[str, ...]
    lock_q_rad: dict[str, float]
    frames: tuple[FrameDef, ...]
    arms: tuple[ArmSpec, ...]
    hands: tuple[HandSpec, ...]
    home_q_rad: dict[str, float]
    actuators: tuple[ActuatorGroup, ...]
    cameras: tuple[CameraDef, ...]
    v_max_rad_s: dict[str, float] = field(default_factory=dict)
    physics: PhysicsDef = field(default_factory=PhysicsDef)
    hand_contact: ContactDef = field(default_factory=ContactDef)
    #: operator motion -> robot motion for this robot (``teleop.motion_scale`` 0 takes it)
    motion_scale: float = 1.0
    task: TaskDef | None = None


def _vec(where: str, value: Any, n: int) -> F64:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise RobotError(f"{where} = {value!r}: must be {n} finite numbers")
    return arr


def _strs(where: str, value: Any) -> tuple[str, ...]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise RobotError(f"{where} = {value!r}: must be a list of strings")
    return tuple(value)


def _num(where: str, value: Any, lo: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= lo:
        raise RobotError(f"{where} = {value!r}: must be a number >= {lo}")
    return float(value)


def _num_table(where: str, value: Any) -> dict[str, float]:
    if not isinstance(value, dict):
        raise RobotError(f"{where}: must be a table of joint = number")
    return {str(k): _num(f"{where}.{k}", v, lo=-math.inf) for k, v in value.items()}


_SUBTABLE_KEYS = {
    "frames": {"name", "parent", "pos_m", "rpy_rad"},
    "arms": {"name", "joints", "ee_frame", "rest_q_rad"},
    "hands": {"name", "kind", "joints", "wrist_frame", "tip_frames", "open_q_rad", "closed_q_rad"},
    "actuators": {"joints", "kp", "kv", "armature", "frictionloss", "damping", "forcerange"},
    "cameras": {"name", "body", "pos_m", "xyaxes", "fovy_deg"},
}


def _hand_kind(where: str, value: Any) -> str:
    """A hand kind; an older name (``"dex3"``) is read as its new one, with a warning."""
    kind = str(value)
    new = HAND_KIND_ALIASES.get(kind)
    if new is None:
        return kind  # HandSpec checks it
    log.warning("%s = %r is deprecated: it is now %r", where, kind, new)
    return new


def _table(where: str, value: Any, allowed: set[str]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise RobotError(f"{where}: must be a table")
    extra = sorted(set(value) - allowed)
    if extra:
        raise RobotError(f"{where}: unknown keys {extra}; valid: {sorted(allowed)}")
    return value


def _physics(where: str, raw: Any) -> PhysicsDef:
    t = _table(where, raw, {"cone", "impratio", "noslip_iterations"})
    cone = t.get("cone", "pyramidal")
    if cone not in CONES:
        raise RobotError(f"{where}.cone = {cone!r}: must be one of {sorted(CONES)}")
    noslip = t.get("noslip_iterations", 0)
    if isinstance(noslip, bool) or not isinstance(noslip, int) or not 0 <= noslip <= 1000:
        raise RobotError(f"{where}.noslip_iterations = {noslip!r}: must be an integer 0..1000")
    return PhysicsDef(
        cone=str(cone),
        impratio=_num(f"{where}.impratio", t.get("impratio", 1.0), lo=1.0),
        noslip_iterations=noslip,
    )


def _contact(where: str, raw: Any) -> ContactDef:
    t = _table(where, raw, {"friction", "condim", "solref", "solimp", "margin"})
    friction = solref = solimp = None
    if "friction" in t:
        friction = _vec(f"{where}.friction", t["friction"], 3)
        if np.any(friction < 0) or friction[0] <= 0:
            raise RobotError(f"{where}.friction = {t['friction']!r}: sliding > 0, others >= 0")
    condim = t.get("condim")
    if condim is not None and (isinstance(condim, bool) or condim not in (1, 3, 4, 6)):
        raise RobotError(f"{where}.condim = {condim!r}: must be 1, 3, 4 or 6")
    if "solref" in t:
        solref = _vec(f"{where}.solref", t["solref"], 2)
        if not (solref[0] > 0 and solref[1] > 0):
            raise RobotError(
                f"{where}.solref = {t['solref']!r}: [timeconst_s, dampratio], both > 0"
            )
    if "solimp" in t:
        solimp = _vec(f"{where}.solimp", t["solimp"], 5)
        d0, d1, width, mid, power = solimp
        if not (0 < d0 <= d1 < 1 and width > 0 and 0 < mid < 1 and power >= 1):
            raise RobotError(
                f"{where}.solimp = {t['solimp']!r}: need 0 < dmin <= dmax < 1, width > 0, "
                "0 < midpoint < 1, power >= 1"
            )
    margin = _num(f"{where}.margin", t["margin"]) if "margin" in t else None
    return ContactDef(friction, condim, solref, solimp, margin)


def parse_robot_toml(name: str, folder: Path) -> RobotDef:
    """Parse and check ``folder/robot.toml`` (RobotError naming the bad key)."""
    path = folder / "robot.toml"
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise RobotError(f"{path}: {exc}") from exc
    known = {
        "description", "urdf", "scene", "physics_dt_s", "base", "mesh_replace", "lock",
        "frames", "arms", "hands", "home_q_rad", "actuators", "cameras", "v_max_rad_s",
        "teleop", "task", "physics", "hand_contact",
    }  # fmt: skip
    extra = sorted(set(raw) - known)
    if extra:
        raise RobotError(f"{path}: unknown keys {extra}; valid: {sorted(known)}")
    w = f"{name}/robot.toml"
    try:
        base = _table(f"{w} [base]", raw.get("base", {}), {"pos_m", "rpy_rad"})
        lock = _table(f"{w} [lock]", raw.get("lock", {}), {"joints", "q_rad"})
        teleop = _table(f"{w} [teleop]", raw.get("teleop", {}), {"motion_scale"})
        for key, allowed in _SUBTABLE_KEYS.items():
            for item in raw.get(key, []):
                _table(f"{w} [[{key}]]", item, allowed)
        frames = tuple(
            FrameDef(
                name=str(f["name"]),
                parent=str(f["parent"]),
                pos_m=_vec(f"{w} frames.pos_m", f.get("pos_m", [0, 0, 0]), 3),
                rpy_rad=_vec(f"{w} frames.rpy_rad", f.get("rpy_rad", [0, 0, 0]), 3),
            )
            for f in raw.get("frames", [])
        )
        arms = tuple(
            ArmSpec(
                name=str(a["name"]),
                joint_names=_strs(f"{w} arms.joints", a["joints"]),
                ee_frame=str(a["ee_frame"]),
                rest_q_rad=np.asarray(a.get("rest_q_rad", []), dtype=np.float64),
            )
            for a in raw.get("arms", [])
        )
        hands = tuple(
            HandSpec(
                name=str(h["name"]),
                kind=_hand_kind(f"{w} hands.kind", h["kind"]),
                joint_names=_strs(f"{w} hands.joints", h["joints"]),
                wrist_frame=str(h["wrist_frame"]),
                tip_frames={str(k): str(v) for k, v in h.get("tip_frames", {}).items()},
                open_q_rad=np.asarray(h.get("open_q_rad", []), dtype=np.float64),
                closed_q_rad=np.asarray(h.get("closed_q_rad", []), dtype=np.float64),
            )
            for h in raw.get("hands", [])
        )
        actuators = tuple(
            ActuatorGroup(
                joints=_strs(f"{w} actuators.joints", g["joints"]),
                kp=_num(f"{w} actuators.kp", g["kp"]),
                kv=_num(f"{w} actuators.kv", g.get("kv", 0.0)),
                armature=_num(f"{w} actuators.armature", g.get("armature", 0.0)),
                frictionloss=_num(f"{w} actuators.frictionloss", g.get("frictionloss", 0.0)),
                damping=_num(f"{w} actuators.damping", g.get("damping", 0.0)),
                forcerange=_num(f"{w} actuators.forcerange", g.get("forcerange", 0.0)),
            )
            for g in raw.get("actuators", [])
        )
        cameras = tuple(
            CameraDef(
                name=str(c["name"]),
                body=str(c["body"]),
                pos_m=_vec(f"{w} cameras.pos_m", c.get("pos_m", [0, 0, 0]), 3),
                xyaxes=_vec(f"{w} cameras.xyaxes", c["xyaxes"], 6),
                fovy_deg=_num(f"{w} cameras.fovy_deg", c.get("fovy_deg", 60.0), lo=1.0),
            )
            for c in raw.get("cameras", [])
        )
        return RobotDef(
            name=name,
            folder=folder,
            description=str(raw.get("description", "")),
            urdf=str(raw["urdf"]),
            scene=str(raw.get("scene", "")),
            physics_dt_s=_num(f"{w} physics_dt_s", raw.get("physics_dt_s", 0.002), lo=1e-5),
            base_pos_m=_vec(f"{w} base.pos_m", base.get("pos_m", [0, 0, 0]), 3),
            base_rpy_rad=_vec(f"{w} base.rpy_rad", base.get("rpy_rad", [0, 0, 0]), 3),
            mesh_replace=tuple((str(k), str(v)) for k, v in raw.get("mesh_replace", {}).items()),
            lock_joints=_strs(f"{w} lock.joints", lock.get("joints", [])),
            lock_q_rad=_num_table(f"{w} lock.q_rad", lock.get("q_rad", {})),
            frames=frames,
            arms=arms,
            hands=hands,
            home_q_rad=_num_table(f"{w} home_q_rad", raw.get("home_q_rad", {})),
            actuators=actuators,
            cameras=cameras,
            v_max_rad_s=_num_table(f"{w} v_max_rad_s", raw.get("v_max_rad_s", {})),
            physics=_physics(f"{w} [physics]", raw.get("physics", {})),
            hand_contact=_contact(f"{w} [hand_contact]", raw.get("hand_contact", {})),
            motion_scale=_num(f"{w} teleop.motion_scale", teleop.get("motion_scale", 1.0), lo=0.05),
            task=(
                parse_task(f"{w} [task]", raw["task"], {a.name for a in arms})
                if "task" in raw
                else None
            ),
        )
    except KeyError as exc:
        raise RobotError(f"{path}: missing key {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise RobotError(f"{path}: {exc}") from exc
