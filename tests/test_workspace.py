"""Working volume around home (mirrorlimb.control.workspace) on the real G1 and Panda models: the
home postures reach far enough, the task layout ranges of robot.toml are reachable at every
corner, and the checks do reject what is out of reach, in collision or through the table."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mirrorlimb.control.workspace import (
    AXES,
    WorkspaceProbe,
    check_layout_ranges,
    is_reachable,
    reach_along_axes,
)
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.robots.task import ObjectRange, Table, TaskDef


def _task(robot: Robot) -> TaskDef:
    task = robot.definition.task
    assert task is not None
    return task


# Required reach from home along each axis at the home wrist orientation (issue 14).
MIN_REACH_M = {"g1_dex": 0.15, "panda": 0.25}


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


@pytest.fixture(scope="module")
def probes(g1: Robot, panda: Robot) -> dict[str, WorkspaceProbe]:
    return {
        name: WorkspaceProbe(robot, table=_task(robot).table)
        for name, robot in (("g1_dex", g1), ("panda", panda))
    }


@pytest.mark.parametrize("name", ["g1_dex", "panda"])
def test_home_is_clear_of_self_and_table(probes: dict[str, WorkspaceProbe], name: str) -> None:
    pairs, table = probes[name].contacts(probes[name].q_home_rad)
    assert pairs == [] and table == []


@pytest.mark.parametrize("name", ["g1_dex", "panda"])
def test_home_reaches_far_enough_along_every_axis(g1: Robot, panda: Robot, name: str) -> None:
    """One walk per axis direction to the required distance, at the home orientation (no
    table: -z is the arm's own reach)."""
    robot = g1 if name == "g1_dex" else panda
    need = MIN_REACH_M[name]
    for arm in robot.arms:
        reach = reach_along_axes(robot, arm.name, max_m=need, step_m=0.01)
        assert set(reach) == set(AXES)
        short = {k: v for k, v in reach.items() if v < need - 1e-9}
        assert not short, f"{name} {arm.name}: reaches only {short} m"


@pytest.mark.parametrize("name", ["g1_dex", "panda"])
def test_task_layout_is_reachable_at_every_corner(
    probes: dict[str, WorkspaceProbe], name: str
) -> None:
    report = check_layout_ranges(probes[name], _task(probes[name].robot))
    # 3 objects x 4 corners x (grasp, lifted)
    assert len(report.checks) == 24
    assert report.ok, report.as_dict()


def test_layout_check_fails_out_of_reach_and_through_the_table(
    probes: dict[str, WorkspaceProbe],
) -> None:
    probe = probes["g1_dex"]
    task = _task(probe.robot)
    can = task.range("can")
    far = replace(task, layout=(replace(can, x_m=(0.24, 0.60)),))
    report = check_layout_ranges(probe, far)
    assert not report.ok
    assert {c.corner_xy_m[0] for c in report.failures()} == {0.60}
    # the hand reaches 4.7 cm below the palm origin: grasping 2 cm above the table touches it
    low = replace(
        task,
        layout=(ObjectRange("can", (0.24, 0.24), (-0.16, -0.16), 0.85, (0.0, 0.0), "right", 0.02),),
    )
    failures = check_layout_ranges(probe, low).failures()
    assert failures and all(f.reason.startswith("table ") and not f.lifted for f in failures)


def test_is_reachable_rejects_self_collision_and_posture_hops(g1: Robot) -> None:
    # the right hand walked through the left one (which stays at home)
    p_left, _ = WorkspaceProbe(g1).home_pose("left")
    assert not is_reachable(g1, "right", p_left)
    probe = WorkspaceProbe(g1)
    res = probe.walk("right", p_left)
    assert not res.reached and res.reason.startswith(("collision", "ik"))
    # a home pose is reachable; the same point behind the back is not
    p_right, quat_right = probe.home_pose("right")
    assert is_reachable(g1, "right", p_right, quat_right)
    assert not is_reachable(g1, "right", p_right + np.array([-0.4, 0.0, 0.0]))


def test_table_box_rejects_a_hand_below_its_top(g1: Robot) -> None:
    table = _task(g1).table
    probe = WorkspaceProbe(g1, table=Table(0.95, table.x_m, table.y_m))
    # at home the hand is above a table at 0.95 m only by the palm's half height: it touches
    _, table = probe.contacts(probe.q_home_rad)
    assert table and all(b.startswith(("left_", "right_")) for b in table)
