"""A loaded robot: its definition, the reduced Pinocchio model and the URDF it came from.

:func:`load_robot` turns a robot definition (:mod:`mirrorlimb.robots.definition`) into a
:class:`Robot` with ``pin_model``: the Pinocchio model with locked joints removed and the
extra frames added, its universe placed at the world origin (the base pose is baked into the
root joints), so its FK is in the world frame (+X forward, +Y left, +Z up, origin on the floor
under the base). Its MuJoCo model is built by :func:`mirrorlimb.sim.mjcf.build_mjmodel`.

Joint order everywhere (commands, measured state) is ``Robot.joint_names`` = Pinocchio order.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mirrorlimb.config import SimConfig
from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import F64, matrix_from_axis_angle, matrix_from_rpy, rpy_from_matrix
from mirrorlimb.robots.definition import (
    ERD_PACKAGE,
    RobotDef,
    parse_robot_toml,
    robot_folder,
    share_dir,
)
from mirrorlimb.robots.spec import ArmSpec, HandSpec

if TYPE_CHECKING:
    import pinocchio


# ------------------------------------------------------------------------------------------
# URDF helpers


def _floats(text: str | None, default: Sequence[float]) -> F64:
    return np.array([float(v) for v in text.split()]) if text else np.array(default, dtype=float)


def lock_in_urdf(root: ET.Element, joint: ET.Element, q: float) -> None:
    """Turn ``joint`` into a fixed joint frozen at position ``q`` (rad or m)."""
    kind = joint.get("type")
    origin = joint.find("origin")
    if origin is None:
        origin = ET.SubElement(joint, "origin")
    xyz = _floats(origin.get("xyz"), (0, 0, 0))
    R = matrix_from_rpy(_floats(origin.get("rpy"), (0, 0, 0)))
    axis_el = joint.find("axis")
    axis = _floats(axis_el.get("xyz") if axis_el is not None else None, (1, 0, 0))
    if q != 0.0:
        if kind in ("revolute", "continuous"):
            R = R @ matrix_from_axis_angle(axis, q)
        elif kind == "prismatic":
            xyz = xyz + R @ (axis / np.linalg.norm(axis)) * q
    origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
    origin.set("rpy", " ".join(repr(float(v)) for v in rpy_from_matrix(R)))
    joint.set("type", "fixed")
    for tag in ("limit", "axis", "dynamics", "mimic", "calibration", "safety_controller"):
        for el in joint.findall(tag):
            joint.remove(el)


@dataclass(frozen=True)
class UrdfInfo:
    """Per-joint URDF data: child link, parent link, effort limit."""

    parent: dict[str, str]
    child: dict[str, str]
    effort: dict[str, float]
    link_parent: dict[str, str]  # link -> parent link


def urdf_info(root: ET.Element) -> UrdfInfo:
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
    return UrdfInfo(parent, child, effort, link_parent)


# ------------------------------------------------------------------------------------------
# Robot


class Robot:
    """A loaded robot: specs and the reduced Pinocchio model.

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
        self.urdf_info = urdf_info(self._urdf_root)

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
        M_world_base = pin.SE3(
            matrix_from_rpy(definition.base_rpy_rad), definition.base_pos_m.copy()
        )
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
            offset = pin.SE3(matrix_from_rpy(fd.rpy_rad), fd.pos_m.copy())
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
        # filled in by the MJCF builder (mirrorlimb.sim.mjcf) when it builds the MuJoCo model
        self.mesh_stats: dict[str, int] = {}
        self.mj_compile_s = 0.0

    def hand_links(self) -> set[str]:
        """Links of the hands: each hand's wrist-frame link and every link below it."""
        frames = {f.name: f.parent for f in self.definition.frames}
        roots = {frames.get(h.wrist_frame, h.wrist_frame) for h in self.hands}
        return self._links_below(roots)

    def arm_links(self) -> set[str]:
        """Links on an arm: the child link of each arm's first joint and everything below it."""
        return self._links_below(
            {self.urdf_info.child[a.joint_names[0]] for a in self.arms if a.joint_names}
        )

    def _links_below(self, roots: set[str]) -> set[str]:
        info = self.urdf_info
        out: set[str] = set()
        for link in set(info.link_parent) | set(info.link_parent.values()):
            cur: str | None = link
            while cur is not None:
                if cur in roots:
                    out.add(link)
                    break
                cur = info.link_parent.get(cur)
        return out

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
