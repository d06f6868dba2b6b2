"""The control tick on its own: scripted input, no sockets, no clock."""

from __future__ import annotations

import numpy as np

from mirrorlimb import config
from mirrorlimb.control.pipeline import Pipeline
from mirrorlimb.inputs.hub import InputHub, Sample
from mirrorlimb.robots import Robot
from mirrorlimb.wire.schema import Button, Handle, Pose
from support import kept_bytes

PERIOD_NS = 10_000_000


def _handle(side: str, pos: np.ndarray, squeeze: float, trigger: float = 0.0) -> Handle:
    buttons = [Button(False, False, 0.0) for _ in range(7)]
    buttons[0] = Button(trigger >= 1.0, trigger > 0, trigger)
    buttons[1] = Button(squeeze >= 1.0, squeeze > 0, squeeze)
    quat = np.array([0.0, 0.0, 0.0, 1.0])
    return Handle(side, side, ("pico-4",), tuple(buttons), np.zeros(4), Pose(pos, quat), None)


def _drive(p: Pipeline, hub: InputHub, k: int) -> None:
    t = k * PERIOD_NS
    x = 0.02 * np.sin(k * 0.02)
    for side, y in (("right", -0.2), ("left", 0.2)):
        pos = np.array([0.3 + x, y, 0.9 + 0.5 * x])
        hub.handle[side].put(Sample(_handle(side, pos, 1.0, 0.5 + x * 10), k, t - 2_000_000))
    p.tick(t)


def test_tick_allocates_nothing_that_stays(g1: Robot) -> None:
    hub = InputHub()
    p = Pipeline(config.load(), g1, hub)
    for k in range(200):  # warm up: engage, caches, first solves
        _drive(p, hub, k)
    grown = kept_bytes(lambda: [_drive(p, hub, k) for k in range(200, 1200)])
    assert grown < 64 * 1024, f"{grown} bytes kept over 1000 ticks"
    assert p.engaged() == {"left": True, "right": True}


def test_non_finite_desired_joints_never_reach_the_simulator(g1: Robot) -> None:
    hub = InputHub()
    p = Pipeline(config.load(), g1, hub)
    p.tick(0)
    before = p.sim.command().copy()
    p.q_des[3] = np.nan  # as if a stage produced garbage
    p.tick(PERIOD_NS)
    assert np.all(np.isfinite(p.sim.command()))
    assert p.info.nonfinite_blocked == 1
    np.testing.assert_allclose(p.sim.command(), before, atol=1e-12)


def test_commands_respect_the_joint_speed_limit(g1: Robot) -> None:
    cfg = config.load(overrides={"control.max_joint_speed_rad_s": 1.0})
    hub = InputHub()
    p = Pipeline(cfg, g1, hub)
    p.tick(0)
    q0 = p.q_cmd.copy()
    p.q_des[:] = np.clip(q0 + 1.0, g1.q_lower_rad, g1.q_upper_rad)  # a 1 rad jump everywhere
    p.tick(PERIOD_NS)
    assert float(np.max(np.abs(p.q_cmd - q0))) <= 1.0 * p.period_s + 1e-12


def test_a_step_on_input_arrival_commands_at_once_and_physics_keeps_its_step(g1: Robot) -> None:
    hub = InputHub()
    p = Pipeline(config.load(), g1, hub)
    dt_ns = round(g1.physics_dt_s * 1e9)
    assert p.react(0) is None  # no tick yet: no period open
    p.tick(0)
    t0 = p.sim.data.time
    cmd0 = p.sim.command().copy()
    assert p.react(3_000_000) is None  # nothing fresh: nothing done, no physics run
    assert p.sim.data.time == t0
    right = np.array([0.3, -0.2, 0.9])
    hub.handle["right"].put(Sample(_handle("right", right, 1.0), 1, 2_500_000))
    info = p.react(3_000_000)
    assert info is not None and info is p.input_info
    assert info.substep == 3_000_000 // dt_ns == 1  # in effect from the substep it arrived in
    assert p.sim.data.time == t0 + 1 * g1.physics_dt_s  # physics ran up to that substep only
    assert p.engaged()["right"]
    assert info.input_to_command_ns is not None and info.input_to_command_ns >= 500_000
    assert p.react(4_000_000) is None  # the same sample again: not fresh
    p.tick(PERIOD_NS)  # the rest of the period's physics, then the tick
    assert np.isclose(p.sim.data.time, t0 + p.n_substeps * g1.physics_dt_s)
    # a move: the step commands it at once, not at the next tick
    hub.handle["right"].put(Sample(_handle("right", right + [0.05, 0, 0], 1.0), 2, 12_600_000))
    before = p.q_cmd.copy()
    info = p.react(13_000_000)
    assert info is not None and info.substep == 1 and info.ik is not None
    assert not np.allclose(p.q_cmd, before)
    np.testing.assert_array_equal(p.sim.command(), p.q_cmd)
    assert p.input_steps == 2
    assert np.any(p.sim.command() != cmd0)
    # past the period's last substep the tick is due: it takes the input
    hub.handle["right"].put(Sample(_handle("right", right, 1.0), 3, 19_900_000))
    assert p.react(PERIOD_NS * 2 + 1) is None


def test_steps_on_input_keep_the_joint_speed_limit_per_period(g1: Robot) -> None:
    cfg = config.load(overrides={"control.max_joint_speed_rad_s": 1.0})
    hub = InputHub()
    p = Pipeline(cfg, g1, hub)
    p.tick(0)
    q0 = p.q_cmd.copy()
    p.q_des[:] = np.clip(q0 + 1.0, g1.q_lower_rad, g1.q_upper_rad)
    hub.handle["right"].put(Sample(_handle("right", np.array([0.3, -0.2, 0.9]), 0.0), 1, 0))
    assert p.react(3_000_000) is not None  # 3 ms after the last command: 30 % of a period's
    q_step = p.q_cmd.copy()
    assert float(np.max(np.abs(q_step - q0))) <= 1.0 * 0.003 + 1e-12
    assert float(np.max(np.abs(q_step - q0))) > 1.0 * 0.003 - 1e-9
    p.tick(PERIOD_NS)  # the rest: 7 ms
    assert float(np.max(np.abs(p.q_cmd - q0))) <= 1.0 * p.period_s + 1e-12
