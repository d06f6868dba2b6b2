"""Robot definitions: a folder with robot.toml (+ an MJCF scene fragment) per robot.

A robot is data. ``robot_defs/<name>/robot.toml`` names a URDF from the example-robot-data
package, the joints to lock, the arms and hands (:class:`ArmSpec` / :class:`HandSpec`), extra
frames (end effectors, fingertips), the base pose, actuator gains, physics time step and cameras.
:func:`load_robot` turns it into a :class:`Robot` with

- ``pin_model``: the Pinocchio model with locked joints removed and the extra frames added, its
  universe placed at the world origin (the base pose is baked into the root joints), so its FK is
  in the world frame (+X forward, +Y left, +Z up, origin on the floor under the base);
- ``build_mjmodel()``: the MuJoCo model of the same robot in its scene (floor, light, table,
  objects, cameras), with position actuators on every controlled joint and a site at every extra
  frame, named as in Pinocchio.

Joint order everywhere (commands, measured state) is ``Robot.joint_names`` = Pinocchio order.
"""

from __future__ import annotations

import math
import os
import re
import sys
import sysconfig
import threading
import tomllib
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mirrorlimb.config import SimConfig
from mirrorlimb.errors import RobotError
from mirrorlimb.robot_spec import ArmSpec, HandSpec
from mirrorlimb.rotations import F64, xyzw_from_matrix

if TYPE_CHECKING:
    import mujoco
    import pinocchio

ERD_PACKAGE = "example-robot-data"

# Offscreen rendering without a display: EGL (Mesa's llvmpipe on CPU machines). MuJoCo reads
# MUJOCO_GL when it is first imported, which happens lazily after this module.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"

# Collision classes (contype bit of each class; conaffinity = the classes it touches).
COL_STATIC = 1  # floor, table, pedestal
COL_OBJECT = 2  # free objects in the scene
COL_TORSO = 4  # robot geoms that are not on an arm (pelvis, torso, legs, panda base)
COL_ARM = 8  # arm and hand geoms
GROUP_VISUAL = 2
GROUP_COLLISION = 3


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


def robot_defs_dir() -> Path:
    """Folder holding one sub-folder per robot definition (package data)."""
    return Path(str(resources.files("mirrorlimb") / "robot_defs"))


ROBOT_PATH_ENV = "MIRRORLIMB_ROBOT_PATH"
_NAME_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_-]*$")


def robot_search_dirs() -> list[Path]:
    """Where robot folders are looked up: each directory in ``$MIRRORLIMB_ROBOT_PATH``
    (os.pathsep-separated; first match wins), then the package's own ``robot_defs``."""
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
        "physics", "hand_contact",
    }  # fmt: skip
    extra = sorted(set(raw) - known)
    if extra:
        raise RobotError(f"{path}: unknown keys {extra}; valid: {sorted(known)}")
    w = f"{name}/robot.toml"
    try:
        base = _table(f"{w} [base]", raw.get("base", {}), {"pos_m", "rpy_rad"})
        lock = _table(f"{w} [lock]", raw.get("lock", {}), {"joints", "q_rad"})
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
                kind=str(h["kind"]),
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
        )
    except KeyError as exc:
        raise RobotError(f"{path}: missing key {exc}") from exc
    except (TypeError, ValueError) as exc:
        raise RobotError(f"{path}: {exc}") from exc


# ------------------------------------------------------------------------------------------
# URDF helpers


def _rpy_matrix(rpy: Sequence[float] | F64) -> F64:
    """URDF roll-pitch-yaw (fixed X, Y, Z) -> rotation matrix Rz(y) Ry(p) Rx(r)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = (
        math.cos(r),
        math.sin(r),
        math.cos(p),
        math.sin(p),
        math.cos(y),
        math.sin(y),
    )
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def _matrix_rpy(R: F64) -> F64:
    """Rotation matrix -> URDF roll-pitch-yaw (inverse of :func:`_rpy_matrix`)."""
    p = math.atan2(-R[2, 0], math.hypot(R[0, 0], R[1, 0]))
    r = math.atan2(R[2, 1], R[2, 2])
    y = math.atan2(R[1, 0], R[0, 0])
    return np.array([r, p, y])


def _axis_matrix(axis: F64, angle: float) -> F64:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    out: F64 = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)
    return out


def _floats(text: str | None, default: Sequence[float]) -> F64:
    return np.array([float(v) for v in text.split()]) if text else np.array(default, dtype=float)


def _lock_in_urdf(root: ET.Element, joint: ET.Element, q: float) -> None:
    """Turn ``joint`` into a fixed joint frozen at position ``q`` (rad or m)."""
    kind = joint.get("type")
    origin = joint.find("origin")
    if origin is None:
        origin = ET.SubElement(joint, "origin")
    xyz = _floats(origin.get("xyz"), (0, 0, 0))
    R = _rpy_matrix(_floats(origin.get("rpy"), (0, 0, 0)))
    axis_el = joint.find("axis")
    axis = _floats(axis_el.get("xyz") if axis_el is not None else None, (1, 0, 0))
    if q != 0.0:
        if kind in ("revolute", "continuous"):
            R = R @ _axis_matrix(axis, q)
        elif kind == "prismatic":
            xyz = xyz + R @ (axis / np.linalg.norm(axis)) * q
    origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
    origin.set("rpy", " ".join(repr(float(v)) for v in _matrix_rpy(R)))
    joint.set("type", "fixed")
    for tag in ("limit", "axis", "dynamics", "mimic", "calibration", "safety_controller"):
        for el in joint.findall(tag):
            joint.remove(el)


@dataclass(frozen=True)
class _UrdfInfo:
    """Per-joint URDF data: child link, parent link, effort limit."""

    parent: dict[str, str]
    child: dict[str, str]
    effort: dict[str, float]
    link_parent: dict[str, str]  # link -> parent link


def _urdf_info(root: ET.Element) -> _UrdfInfo:
    parent: dict[str, str] = {}
    child: dict[str, str] = {}
    effort: dict[str, float] = {}
    link_parent: dict[str, str] = {}
    for j in root.iter("joint"):
        name = j.get("name", "")
        p, c = j.find("parent"), j.find("child")
        if p is None or c is None:
            continue
        parent[name] = p.get("link", "")
        child[name] = c.get("link", "")
        link_parent[child[name]] = parent[name]
        lim = j.find("limit")
        if lim is not None and lim.get("effort"):
            effort[name] = float(lim.get("effort", "0"))
    return _UrdfInfo(parent, child, effort, link_parent)


# ------------------------------------------------------------------------------------------
# Robot


class Robot:
    """A loaded robot: specs, the reduced Pinocchio model and (lazily) its MuJoCo model.

    Arrays are in ``joint_names`` order, shape (n,): ``q_home_rad``, ``q_lower_rad``,
    ``q_upper_rad`` (rad, or m for prismatic joints) and ``v_max_rad_s``.
    """

    def __init__(self, definition: RobotDef, sim_cfg: SimConfig | None = None) -> None:
        import pinocchio as pin

        self.definition = definition
        self.sim_cfg = sim_cfg if sim_cfg is not None else SimConfig()
        self.name = definition.name
        self.description = definition.description
        self.arms = definition.arms
        self.hands = definition.hands
        self.physics_dt_s = definition.physics_dt_s
        self.share_dir = share_dir()
        self.urdf_path = self.share_dir / ERD_PACKAGE / definition.urdf
        if not self.urdf_path.is_file():
            raise RobotError(
                f"robot {self.name}: URDF {definition.urdf} not found under {ERD_PACKAGE}"
            )
        self.urdf_text = self.urdf_path.read_text(encoding="utf-8")
        self._urdf_root = ET.fromstring(self.urdf_text)
        self._info = _urdf_info(self._urdf_root)

        full = pin.buildModelFromXML(self.urdf_text)
        unknown = [j for j in definition.lock_joints if not full.existJointName(j)]
        if unknown:
            raise RobotError(f"robot {self.name}: lock.joints {unknown} not in the URDF")
        q_ref = pin.neutral(full)
        for jname, value in definition.lock_q_rad.items():
            if jname not in definition.lock_joints:
                raise RobotError(f"robot {self.name}: lock.q_rad.{jname} is not a locked joint")
            q_ref[full.joints[full.getJointId(jname)].idx_q] = value
        lock_ids = [full.getJointId(j) for j in definition.lock_joints]
        model = pin.buildReducedModel(full, lock_ids, q_ref) if lock_ids else full
        for j in range(1, model.njoints):
            if model.joints[j].nq != 1 or model.joints[j].nv != 1:
                raise RobotError(
                    f"robot {self.name}: joint {model.names[j]} has nq={model.joints[j].nq}; "
                    "only 1-DoF joints can be controlled (lock it)"
                )
        M_world_base = pin.SE3(_rpy_matrix(definition.base_rpy_rad), definition.base_pos_m.copy())
        for j in range(1, model.njoints):
            if model.parents[j] == 0:
                model.jointPlacements[j] = M_world_base * model.jointPlacements[j]
        for f in range(1, len(model.frames)):
            frame = model.frames[f]
            if frame.parentJoint == 0:
                frame.placement = M_world_base * frame.placement
                model.frames[f] = frame
        for fd in definition.frames:
            if model.existFrame(fd.name):
                raise RobotError(f"robot {self.name}: frame {fd.name} already exists in the URDF")
            if not model.existFrame(fd.parent, pin.BODY):
                raise RobotError(f"robot {self.name}: frame {fd.name}: no link {fd.parent!r}")
            pid = model.getFrameId(fd.parent, pin.BODY)
            parent_frame = model.frames[pid]
            offset = pin.SE3(_rpy_matrix(fd.rpy_rad), fd.pos_m.copy())
            model.addFrame(
                pin.Frame(
                    fd.name,
                    parent_frame.parentJoint,
                    pid,
                    parent_frame.placement * offset,
                    pin.FrameType.OP_FRAME,
                )
            )
        self.pin_model: pinocchio.Model = model
        self.joint_names: tuple[str, ...] = tuple(model.names[j] for j in range(1, model.njoints))
        self._index = {n: i for i, n in enumerate(self.joint_names)}
        n = len(self.joint_names)
        self.q_lower_rad: F64 = np.array(model.lowerPositionLimit, dtype=np.float64)
        self.q_upper_rad: F64 = np.array(model.upperPositionLimit, dtype=np.float64)
        v_max = np.array(model.velocityLimit, dtype=np.float64)
        for jname, value in definition.v_max_rad_s.items():
            v_max[self._check_names("v_max_rad_s", [jname])[0]] = value
        self.v_max_rad_s: F64 = v_max
        self._validate_specs()
        home = np.zeros(n)
        for arm in self.arms:
            if arm.rest_q_rad.size:
                home[self.indices(arm.joint_names)] = arm.rest_q_rad
        for hand in self.hands:
            if hand.open_q_rad.size:
                home[self.indices(hand.joint_names)] = hand.open_q_rad
        for jname, value in definition.home_q_rad.items():
            home[self._check_names("home_q_rad", [jname])[0]] = value
        self.q_home_rad: F64 = np.clip(home, self.q_lower_rad, self.q_upper_rad)
        self._mjmodel: mujoco.MjModel | None = None
        self._mj_lock = threading.Lock()
        self.mesh_stats: dict[str, int] = {}
        self.mj_compile_s = 0.0

    # -- lookups -------------------------------------------------------------------------

    def _check_names(self, where: str, names: Sequence[str]) -> list[int]:
        missing = [n for n in names if n not in self._index]
        if missing:
            raise RobotError(
                f"robot {self.name}: {where}: {missing} are not controlled joints; "
                f"controlled: {', '.join(self.joint_names)}"
            )
        return [self._index[n] for n in names]

    def indices(self, names: Sequence[str]) -> np.ndarray:
        """Positions of joints ``names`` in the q vector, shape (len(names),) int."""
        return np.array(self._check_names("indices", names), dtype=np.intp)

    def arm(self, side: str) -> ArmSpec:
        """The arm called ``side`` ("left"/"right"); RobotError if the robot has none."""
        for a in self.arms:
            if a.name == side:
                return a
        raise RobotError(
            f"robot {self.name} has no {side!r} arm; arms: {[a.name for a in self.arms]}"
        )

    def hand(self, side: str) -> HandSpec | None:
        """The hand on arm ``side``, or None."""
        for h in self.hands:
            if h.name == side:
                return h
        return None

    @property
    def frame_names(self) -> tuple[str, ...]:
        """Extra frames (EE, wrist, fingertips): Pinocchio OP_FRAMEs and MuJoCo sites."""
        return tuple(f.name for f in self.definition.frames)

    def _validate_specs(self) -> None:
        d = self.definition
        frames = set(self.frame_names) | {
            self.pin_model.frames[i].name for i in range(len(self.pin_model.frames))
        }
        for arm in self.arms:
            self._check_names(f"arm {arm.name}", arm.joint_names)
            if arm.ee_frame not in frames:
                raise RobotError(f"robot {self.name}: arm {arm.name}: no frame {arm.ee_frame!r}")
        for hand in self.hands:
            self._check_names(f"hand {hand.name}", hand.joint_names)
            for fname in (hand.wrist_frame, *hand.tip_frames.values()):
                if fname not in frames:
                    raise RobotError(f"robot {self.name}: hand {hand.name}: no frame {fname!r}")
            for label, arr in (
                ("open_q_rad", hand.open_q_rad),
                ("closed_q_rad", hand.closed_q_rad),
            ):
                if arr.size not in (0, len(hand.joint_names)):
                    raise RobotError(
                        f"robot {self.name}: hand {hand.name}: {label} has {arr.size} values for "
                        f"{len(hand.joint_names)} joints"
                    )
        seen: dict[str, int] = {}
        for g in d.actuators:
            for jname in self._check_names("actuators", g.joints):
                seen[self.joint_names[jname]] = seen.get(self.joint_names[jname], 0) + 1
        missing = [j for j in self.joint_names if j not in seen]
        twice = [j for j, c in seen.items() if c > 1]
        if missing or twice:
            raise RobotError(
                f"robot {self.name}: every controlled joint needs exactly one actuator group; "
                f"missing {missing}, in several {twice}"
            )
        for cam in d.cameras:
            if cam.body != "world" and not self.pin_model.existFrame(cam.body):
                raise RobotError(f"robot {self.name}: camera {cam.name}: no link {cam.body!r}")

    # -- MuJoCo --------------------------------------------------------------------------

    def _arm_links(self) -> set[str]:
        """Links on an arm: the child link of each arm's first joint and everything below it."""
        roots = {self._info.child[a.joint_names[0]] for a in self.arms if a.joint_names}
        out: set[str] = set()
        for link in set(self._info.link_parent) | set(self._info.link_parent.values()):
            cur: str | None = link
            while cur is not None:
                if cur in roots:
                    out.add(link)
                    break
                cur = self._info.link_parent.get(cur)
        return out

    def mujoco_urdf(self) -> str:
        """The URDF rewritten for MuJoCo: absolute (possibly decimated) mesh paths, locked joints
        fixed, and a ``<mujoco><compiler>`` element that keeps every link as a body."""
        from mirrorlimb.meshes import MeshCache

        root = ET.fromstring(self.urdf_text)
        cfg = self.sim_cfg
        cache = MeshCache(Path(cfg.mesh_cache_dir) if cfg.mesh_cache_dir else None)
        for mesh in root.iter("mesh"):
            fname = mesh.get("filename", "")
            if fname.startswith("package://"):
                fname = str(self.share_dir / fname[len("package://") :])
            for old, new in self.definition.mesh_replace:
                fname = fname.replace(old, new)
            path = Path(fname)
            if not path.is_file():
                raise RobotError(f"robot {self.name}: mesh {path.name} not found ({path})")
            if cfg.decimate_meshes:
                path = cache.decimated(path, cfg.decimate_faces)
            mesh.set("filename", str(path))
        self.mesh_stats = {
            "hits": cache.hits,
            "misses": cache.misses,
            "passthrough": cache.passthrough,
        }
        joints = {j.get("name"): j for j in root.iter("joint")}
        for jname in self.definition.lock_joints:
            _lock_in_urdf(root, joints[jname], self.definition.lock_q_rad.get(jname, 0.0))
        for stale in root.findall("mujoco"):
            root.remove(stale)
        mj = ET.Element("mujoco")
        ET.SubElement(mj, "compiler", fusestatic="false", discardvisual="false", strippath="false")
        root.insert(0, mj)
        return ET.tostring(root, encoding="unicode")

    def build_mjspec(self) -> mujoco.MjSpec:
        """The MuJoCo spec of robot + scene (uncompiled; see :meth:`build_mjmodel`)."""
        import mujoco

        d = self.definition
        spec = mujoco.MjSpec.from_string(self.mujoco_urdf())
        spec.modelname = self.name
        spec.option.timestep = d.physics_dt_s
        spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
        spec.option.cone = CONES[d.physics.cone]
        spec.option.impratio = d.physics.impratio
        spec.option.noslip_iterations = d.physics.noslip_iterations
        if self.sim_cfg.sleep:
            # resting objects drop out of collision and the solver until something touches
            # them (~35 % of a step with three objects on the table); actuated trees, the
            # robot's, never sleep
            spec.option.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)
        spec.compiler.autolimits = True
        root_body = spec.worldbody.first_body()
        root_body.pos = d.base_pos_m
        root_body.quat = _wxyz(_rpy_matrix(d.base_rpy_rad))

        arm_links = self._arm_links()
        self_col = self.sim_cfg.arm_self_collision
        arm_aff = COL_STATIC | COL_OBJECT | ((COL_ARM | COL_TORSO) if self_col else 0)
        torso_aff = COL_OBJECT | (COL_ARM if self_col else 0)
        for geom in spec.geoms:
            if geom.contype == 0 and geom.conaffinity == 0:
                geom.group = GROUP_VISUAL
                continue
            geom.group = GROUP_COLLISION
            if geom.parent.name in arm_links:
                geom.contype, geom.conaffinity = COL_ARM, arm_aff
            else:
                geom.contype, geom.conaffinity = COL_TORSO, torso_aff

        # Gravity compensation on the robot's bodies, as the real robots' joint controllers
        # do: without it the position actuators sag by several millimetres under the arm's
        # weight and the wrist misses its target. Scene objects keep their weight.
        for body in spec.bodies:
            if body.name and body.name != "world":
                body.gravcomp = 1.0

        groups = {j: g for g in d.actuators for j in g.joints}
        lo, hi = self.q_lower_rad, self.q_upper_rad
        for i, jname in enumerate(self.joint_names):
            g = groups[jname]
            joint = spec.joint(jname)
            if joint is None:
                raise RobotError(f"robot {self.name}: joint {jname} missing in the MuJoCo model")
            joint.armature = g.armature
            joint.frictionloss = g.frictionloss
            joint.damping = [g.damping, 0.0, 0.0]
            joint.range = [lo[i], hi[i]]
            act = spec.add_actuator()
            act.name = jname
            act.target = jname
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.set_to_position(kp=g.kp, kv=g.kv)
            act.ctrlrange = [lo[i], hi[i]]
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            effort = g.forcerange or self._info.effort.get(jname, 0.0)
            if effort > 0:
                act.forcerange = [-effort, effort]
                act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE

        self._set_hand_contact(spec)
        for fd in d.frames:
            body = spec.body(fd.parent)
            if body is None:
                raise RobotError(f"robot {self.name}: frame {fd.name}: no body {fd.parent!r}")
            body.add_site(
                name=fd.name,
                pos=fd.pos_m,
                quat=_wxyz(_rpy_matrix(fd.rpy_rad)),
                size=[0.005, 0.005, 0.005],
                rgba=[1, 0.2, 0.2, 1],
                group=4,
            )
        for cam in d.cameras:
            body = spec.worldbody if cam.body == "world" else spec.body(cam.body)
            x, y = cam.xyaxes[:3], cam.xyaxes[3:]
            x = x / np.linalg.norm(x)
            y = y - x * float(x @ y)
            y = y / np.linalg.norm(y)
            R = np.column_stack([x, y, np.cross(x, y)])
            body.add_camera(name=cam.name, pos=cam.pos_m, quat=_wxyz(R), fovy=cam.fovy_deg)
        self._add_scene(spec)
        return spec

    def hand_links(self) -> set[str]:
        """Links of the hands: each hand's wrist-frame link and every link below it."""
        frames = {f.name: f.parent for f in self.definition.frames}
        roots = {frames.get(h.wrist_frame, h.wrist_frame) for h in self.hands}
        out: set[str] = set()
        for link in set(self._info.link_parent) | set(self._info.link_parent.values()):
            cur: str | None = link
            while cur is not None:
                if cur in roots:
                    out.add(link)
                    break
                cur = self._info.link_parent.get(cur)
        return out

    def _set_hand_contact(self, spec: mujoco.MjSpec) -> None:
        c = self.definition.hand_contact
        links = self.hand_links()
        for geom in spec.geoms:
            if geom.group != GROUP_COLLISION or geom.parent.name not in links:
                continue
            if c.friction is not None:
                geom.friction = c.friction
            if c.condim is not None:
                geom.condim = c.condim
            if c.solref is not None:
                geom.solref = c.solref
            if c.solimp is not None:
                geom.solimp = c.solimp
            if c.margin is not None:
                geom.margin = c.margin

    def _add_scene(self, spec: mujoco.MjSpec) -> None:
        import mujoco

        spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
        spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]
        spec.visual.global_.offwidth = 640
        spec.visual.global_.offheight = 480
        spec.visual.quality.shadowsize = 0
        tex = spec.add_texture(
            name="mirrorlimb_grid",
            type=mujoco.mjtTexture.mjTEXTURE_2D,
            builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
            rgb1=[0.25, 0.28, 0.3],
            rgb2=[0.35, 0.38, 0.4],
            width=256,
            height=256,
        )
        mat = spec.add_material(name="mirrorlimb_floor", texrepeat=[8, 8], reflectance=0.0)
        mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = tex.name
        spec.worldbody.add_geom(
            name="floor",
            type=mujoco.mjtGeom.mjGEOM_PLANE,
            size=[5, 5, 0.05],
            material="mirrorlimb_floor",
            contype=COL_STATIC,
            conaffinity=COL_OBJECT | COL_ARM,
            group=0,
        )
        spec.worldbody.add_light(
            name="sun", pos=[0.5, 0, 3.0], dir=[0, 0, -1], diffuse=[0.7, 0.7, 0.7], castshadow=False
        )
        if not self.definition.scene:
            return
        path = self.definition.folder / self.definition.scene
        try:
            scene = mujoco.MjSpec.from_file(str(path))
        except Exception as exc:  # mujoco raises ValueError with the parser message
            raise RobotError(f"robot {self.name}: scene {path.name}: {exc}") from exc
        for geom in scene.geoms:
            if geom.contype == 0 and geom.conaffinity == 0:
                continue
            body = geom.parent
            free = body.name != "world" and any(
                j.type == mujoco.mjtJoint.mjJNT_FREE for j in body.joints
            )
            if free:
                geom.contype, geom.conaffinity = (
                    COL_OBJECT,
                    COL_STATIC | COL_OBJECT | COL_TORSO | COL_ARM,
                )
            else:
                geom.contype, geom.conaffinity = COL_STATIC, COL_OBJECT | COL_ARM
        unsupported = [
            kind
            for kind in (
                "actuators",
                "sensors",
                "tendons",
                "equalities",
                "keys",
                "pairs",
                "excludes",
            )
            if len(getattr(scene, kind))
        ]
        if unsupported:
            raise RobotError(
                f"robot {self.name}: scene {path.name} has {', '.join(unsupported)}; a scene "
                "fragment holds bodies, geoms, joints, sites, cameras, lights and assets only"
            )
        # Attached under a temporary prefix (an empty one makes MuJoCo warn and write a log
        # file), then the prefix is taken off again so objects keep the names written.
        spec.attach(scene, prefix=_SCENE_PREFIX, frame=spec.worldbody.add_frame())
        for kind in ("bodies", "geoms", "joints", "sites", "cameras", "lights", "materials",
                     "textures", "meshes", "hfields"):  # fmt: skip
            for el in getattr(spec, kind):
                el.name = _unprefix(el.name)
        for geom in spec.geoms:
            geom.material = _unprefix(geom.material)
            geom.meshname = _unprefix(geom.meshname)
            geom.hfieldname = _unprefix(geom.hfieldname)
        for site in spec.sites:
            site.material = _unprefix(site.material)
        for mat in spec.materials:
            mat.textures = [_unprefix(t) for t in mat.textures]

    def build_mjmodel(self) -> mujoco.MjModel:
        """The compiled MuJoCo model (built once per Robot; thread-safe)."""
        import time

        with self._mj_lock:
            if self._mjmodel is None:
                t0 = time.perf_counter()
                try:
                    self._mjmodel = self.build_mjspec().compile()
                except Exception as exc:
                    raise RobotError(f"robot {self.name}: MuJoCo compile failed: {exc}") from exc
                self.mj_compile_s = time.perf_counter() - t0
            return self._mjmodel


_SCENE_PREFIX = "mirrorlimb_scene__"


def _unprefix(name: str) -> str:
    return name[len(_SCENE_PREFIX) :] if name.startswith(_SCENE_PREFIX) else name


def _wxyz(R: F64) -> F64:
    q = xyzw_from_matrix(R)
    return np.array([q[3], q[0], q[1], q[2]])


def load_robot(name: str, sim_cfg: SimConfig | None = None) -> Robot:
    """Load robot definition ``name`` (RobotError listing the valid names if unknown)."""
    return Robot(parse_robot_toml(name, robot_folder(name)), sim_cfg)


def load_robot_dir(folder: Path, sim_cfg: SimConfig | None = None) -> Robot:
    """Load the robot defined by ``folder/robot.toml`` (a folder outside the package)."""
    folder = Path(folder)
    if not (folder / "robot.toml").is_file():
        raise RobotError(f"{folder}: no robot.toml")
    return Robot(parse_robot_toml(folder.name, folder), sim_cfg)


def describe(robot: Robot) -> Mapping[str, Any]:
    """A plain summary (name, description, arms, hands) for listings and status pages."""
    return {
        "name": robot.name,
        "description": robot.description,
        "arms": [a.name for a in robot.arms],
        "hands": [f"{h.name}:{h.kind}" for h in robot.hands],
        "joints": len(robot.joint_names),
    }
