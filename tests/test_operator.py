"""The synthetic operator's plan of the task stays inside the robot's reach."""

from __future__ import annotations

import numpy as np
import pytest

from mirrorlimb.config import IkConfig
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.robots.task import sample_layout
from mirrorlimb.synthetic.task import PickPlacePlan


@pytest.mark.parametrize(("name", "seed"), [("g1_dex", 0), ("g1_dex", 7), ("panda", 2)])
def test_task_plan_is_reachable_on_every_tick(g1: Robot, name: str, seed: int) -> None:
    """Walk the plan's wrist path at 100 Hz from home, as the daemon would: the IK converges on
    every tick without restarts (an out-of-reach waypoint makes the IK best-effort and lets it
    hop between arm postures, which the gate then holds as IK jumps)."""
    robot = g1 if name == "g1_dex" else load_robot(name)
    task = robot.definition.task
    assert task is not None
    layout = sample_layout(task, seed)
    ik = ArmIK(robot.pin_model, robot.arms, IkConfig())
    q = robot.q_home_rad.copy()
    side = task.arm
    p_home, quat = ik.fk(q, side)
    plan = PickPlacePlan(task, side, p_home, quat, layout[task.object][0], layout[task.target][0])
    names = [w.name for w in plan.waypoints]
    assert names[:5] == ["engage", "clear", "pre-grasp", "grasp", "close"] and "lower" in names
    worst = 0.0
    for t in np.arange(0.0, plan.duration_s, 0.01):
        wrist, closure, _ = plan.at(float(t))
        assert 0.0 <= closure <= 1.0
        res = ik.solve(q, {side: ArmTarget(wrist, quat)})
        sol = res.arms[side]
        assert sol.converged and not sol.restarted, f"t={t:.2f} s: {sol}"
        worst = max(worst, sol.pos_err_m)
        q = res.q_rad
    assert worst <= IkConfig().tolerance_m


def test_observing_the_grasp_shifts_only_the_placing(g1: Robot) -> None:
    task = g1.definition.task
    assert task is not None
    plan = PickPlacePlan(
        task,
        "right",
        np.array([0.16, -0.24, 0.97]),
        np.array([0.0, 0.0, 0.0, 1.0]),
        np.array([0.28, -0.2, 0.85]),
        np.array([0.28, -0.07, 0.806]),
    )
    lift_wrist, _, _ = plan.at(plan.time_of("lift"))
    before = plan.at(plan.time_of("lower"))[0]
    # the object sits 1 cm further along x in the hand than planned: place 1 cm less far
    held = lift_wrist + plan._grasp_world + np.array([0.01, 0.0, 0.0])
    shift = plan.observe_grasp(held, lift_wrist)
    np.testing.assert_allclose(shift, [-0.01, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(plan.at(plan.time_of("lower"))[0], before + shift, atol=1e-12)
    np.testing.assert_allclose(plan.at(plan.time_of("lift"))[0], lift_wrist, atol=1e-12)
