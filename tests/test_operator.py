"""The synthetic operator's demo task stays inside the robot's reach."""

from __future__ import annotations

import numpy as np
import pytest

from mirrorlimb.config import IkConfig
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.robots import Robot
from mirrorlimb.synthetic.operator import TASK_DURATION_S, task_at


@pytest.mark.parametrize("side", ["left", "right"])
def test_demo_task_is_reachable_on_every_tick(g1: Robot, side: str) -> None:
    """Walk the task's wrist path at 100 Hz from home, as the daemon would: the IK converges on
    every tick, without restarts (an out-of-reach waypoint makes the IK best-effort and lets it
    hop between arm postures, which the gate then holds as IK jumps)."""
    ik = ArmIK(g1.pin_model, g1.arms, IkConfig())
    q = g1.q_home_rad.copy()
    p_home, quat = ik.fk(q, side)
    worst = 0.0
    for t in np.arange(0.0, TASK_DURATION_S, 0.01):
        delta, _ = task_at(float(t))
        res = ik.solve(q, {side: ArmTarget(p_home + delta, quat)})
        sol = res.arms[side]
        assert sol.converged and not sol.restarted, f"t={t:.2f} s: {sol}"
        worst = max(worst, sol.pos_err_m)
        q = res.q_rad
    assert worst <= IkConfig().tolerance_m
