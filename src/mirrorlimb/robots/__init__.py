"""Robots: definitions as data (``robots/<name>/robot.toml`` at the repository's top level,
installed with the package), their arm/hand specs and the Pinocchio model.

The names most callers need are re-exported here; the MuJoCo model of a robot is built by
:func:`mirrorlimb.sim.mjcf.build_mjmodel` (only ``mirrorlimb.sim`` imports mujoco).
"""

from mirrorlimb.robots.definition import (
    ROBOT_PATH_ENV,
    RobotDef,
    parse_robot_toml,
    robot_folder,
    robot_names,
    robot_search_dirs,
)
from mirrorlimb.robots.model import Robot, describe, load_robot, load_robot_dir
from mirrorlimb.robots.spec import ArmSpec, HandSpec

__all__ = [
    "ROBOT_PATH_ENV",
    "ArmSpec",
    "HandSpec",
    "Robot",
    "RobotDef",
    "describe",
    "load_robot",
    "load_robot_dir",
    "parse_robot_toml",
    "robot_folder",
    "robot_names",
    "robot_search_dirs",
]
