"""Plain descriptions of a robot's arms and hands, shared by robots, sim, ik and retarget.

These carry names only (no pinocchio or mujoco objects), so every stage can be built from them.
``robots`` fills them from a robot folder's robot.toml.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mirrorlimb.geometry import F64


@dataclass(frozen=True)
class ArmSpec:
    """One arm.

    ``joint_names`` are the arm's joints from shoulder to wrist (URDF names); ``ee_frame`` names
    the end-effector frame in the Pinocchio model (a MuJoCo site of the same name sits at the
    same place); ``rest_q_rad`` is the natural posture the null-space term pulls towards.
    """

    name: str
    joint_names: tuple[str, ...]
    ee_frame: str
    rest_q_rad: F64 = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.name not in ("left", "right"):
            raise ValueError(f"arm name {self.name!r} must be 'left' or 'right'")
        if self.rest_q_rad.size not in (0, len(self.joint_names)):
            raise ValueError(
                f"arm {self.name}: rest_q_rad has {self.rest_q_rad.size} values for "
                f"{len(self.joint_names)} joints"
            )


#: Hand kinds: how a hand is driven from the operator's hand.
HAND_KINDS = ("fingertips", "gripper")
#: Older names of hand kinds, still read from robot.toml (with a warning).
HAND_KIND_ALIASES = {"dex3": "fingertips"}


@dataclass(frozen=True)
class HandSpec:
    """One end effector's fingers.

    ``kind`` is one of :data:`HAND_KINDS`: ``"fingertips"`` (a multi-finger hand, retargeted
    from the operator's fingertips, the fingers those of ``tip_frames``) or ``"gripper"``
    (parallel jaw, one width). ``tip_frames`` maps ``"thumb"``, ``"index"``, ``"middle"`` to
    Pinocchio frame names (MuJoCo sites of the same names); ``wrist_frame`` is the frame
    fingertip vectors are measured from. ``open_q_rad`` / ``closed_q_rad`` span the grasp
    synergy (closure 0 -> open, 1 -> closed).
    """

    name: str
    kind: str
    joint_names: tuple[str, ...]
    wrist_frame: str
    tip_frames: dict[str, str] = field(default_factory=dict)
    open_q_rad: F64 = field(default_factory=lambda: np.zeros(0))
    closed_q_rad: F64 = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        if self.name not in ("left", "right"):
            raise ValueError(f"hand name {self.name!r} must be 'left' or 'right'")
        if self.kind not in HAND_KINDS:
            hint = " ('dex3' is now 'fingertips')" if self.kind == "dex3" else ""
            raise ValueError(
                f"hand {self.name}: kind {self.kind!r} must be one of {HAND_KINDS}{hint}"
            )
