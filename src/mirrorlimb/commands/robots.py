"""``mirrorlimb robots``: list the robot definitions (name, description, arms and hands)."""

from __future__ import annotations

import argparse

from mirrorlimb.robots import parse_robot_toml, robot_folder, robot_names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--joints", action="store_true", help="also list each arm's and hand's joints"
    )


def run(args: argparse.Namespace) -> int:
    for name in robot_names():
        d = parse_robot_toml(name, robot_folder(name))
        arms = ", ".join(f"{a.name} ({len(a.joint_names)} DoF)" for a in d.arms) or "none"
        hands = ", ".join(f"{h.name} {h.kind} ({len(h.joint_names)} DoF)" for h in d.hands)
        print(f"{name}: {d.description}")
        print(f"  arms: {arms}")
        print(f"  hands: {hands or 'none'}")
        if getattr(args, "joints", False):
            for a in d.arms:
                print(f"  {a.name} arm joints: {' '.join(a.joint_names)}")
            for h in d.hands:
                print(f"  {h.name} hand joints: {' '.join(h.joint_names)}")
    return 0
