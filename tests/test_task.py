"""The task: robot.toml [task] parsing, seeded layouts, the success rule, scene resets, and the
synthetic operator really picking and placing the can (judged from the recorded object poses).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mirrorlimb import config
from mirrorlimb.control.pipeline import Pipeline
from mirrorlimb.control.task import TaskMonitor
from mirrorlimb.episodes.reader import read_episode, read_metadata, read_outcome
from mirrorlimb.episodes.replay import replay
from mirrorlimb.errors import RobotError, StateError
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.robots import Robot, load_robot, load_robot_dir, robot_folder
from mirrorlimb.robots.task import TaskDef, sample_layout
from mirrorlimb.synthetic.offline import run_task
from support import offline_recorder, task_done_in_recording


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


def _task(robot: Robot) -> TaskDef:
    task = robot.definition.task
    assert task is not None
    return task


# ---------------------------------------------------------------------------------------------
# definition and layouts


@pytest.mark.parametrize("name", ["g1_dex", "panda"])
def test_every_shipped_robot_has_a_task_with_its_objects(name: str) -> None:
    robot = load_robot(name)
    task = _task(robot)
    assert task.text == "put the can on the plate"
    assert {r.name for r in task.layout} == {"can", "plate", "box"}
    assert task.arm in task.grasp_point_ee_m and task.arm in task.approach_ee_m
    assert robot.definition.motion_scale == (0.6 if name == "g1_dex" else 1.0)


@pytest.mark.parametrize("name", ["g1_dex", "panda"])
def test_layouts_are_seeded_inside_their_ranges_and_apart(name: str) -> None:
    task = _task(load_robot(name))
    a, b = sample_layout(task, 7), sample_layout(task, 7)
    assert all(np.array_equal(a[k][0], b[k][0]) for k in a)  # same seed, same layout
    assert any(not np.array_equal(a[k][0], sample_layout(task, 8)[k][0]) for k in a)
    for seed in range(50):
        lay = sample_layout(task, seed)
        for r in task.layout:
            p, q = lay[r.name]
            assert r.x_m[0] <= p[0] <= r.x_m[1] and r.y_m[0] <= p[1] <= r.y_m[1]
            assert p[2] == r.z_m and math.isclose(float(np.linalg.norm(q)), 1.0)
        xy = [p[:2] for p, _ in lay.values()]
        gaps = [np.linalg.norm(u - v) for i, u in enumerate(xy) for v in xy[i + 1 :]]
        assert min(gaps) >= task.min_separation_m


def test_impossible_layout_is_a_clear_error(g1: Robot) -> None:
    task = _task(g1)
    tight = replace(task, min_separation_m=5.0)
    with pytest.raises(RobotError, match="min_separation_m"):
        sample_layout(tight, 0)


@pytest.mark.parametrize(
    ("old", "new", "match"),
    [
        ('text = "put the can on the plate"', 'text = ""', "text must be"),
        ('target = "plate"', 'target = "bowl"', "no layout range"),
        ('arm = "right"\nlift_m', 'arm = "middle"\nlift_m', "not one of the robot's"),
        (
            "x_m = [0.40, 0.60]\ny_m = [-0.30, -0.12]",
            "x_m = [0.60, 0.40]\ny_m = [-0.30, -0.12]",
            "low <= high",
        ),
        ("grasp_height_m = 0.075", "grasp_height_m = 0.075\ncolour = 1", "unknown keys"),
    ],
)
def test_bad_task_tables_name_the_key(tmp_path: Path, old: str, new: str, match: str) -> None:
    folder = tmp_path / "panda"
    shutil.copytree(robot_folder("panda"), folder)
    toml = folder / "robot.toml"
    text = toml.read_text()
    assert old in text
    toml.write_text(text.replace(old, new, 1))
    with pytest.raises(RobotError, match=match):
        load_robot_dir(folder)


# ---------------------------------------------------------------------------------------------
# the success rule, on scripted poses (no physics)


def _poses(obj: tuple[float, float, float], tgt: tuple[float, float, float]) -> np.ndarray:
    out = np.zeros((3, 7))
    out[:, 6] = 1.0
    out[0, :3], out[1, :3] = obj, tgt  # object names ("can", "plate", "box")
    return out


def test_monitor_needs_a_lift_then_rest_on_the_target(g1: Robot) -> None:
    task = _task(g1)
    mon = TaskMonitor(task, ("can", "plate", "box"))
    still = np.zeros(3)
    rest = _poses((0.3, -0.2, 0.85), (0.3, -0.06, 0.806))
    mon.start(0, rest, seed=3)
    on_plate = _poses((0.3, -0.06, 0.862), (0.3, -0.06, 0.806))
    # resting on the plate without having been lifted (e.g. pushed there): not a success
    assert mon.step(10**8, on_plate, still) is None and mon.state == "waiting"
    mon.start(0, rest, seed=3)
    assert mon.step(10**8, _poses((0.3, -0.2, 0.95), (0.3, -0.06, 0.806)), still) == "lifted"
    moving = np.array([0.2, 0.0, 0.0])
    assert mon.step(2 * 10**8, on_plate, moving) is None  # still moving: not at rest
    t = 3 * 10**8
    assert mon.step(t, on_plate, still) is None  # at rest, but not for rest_s yet
    done = mon.step(t + int(task.rest_s * 1e9), on_plate, still)
    assert done == "success" and mon.success
    out = mon.outcome()
    assert out["success"] and out["seed"] == 3 and out["time_to_success_s"] > 0
    assert mon.step(t + 2 * 10**9, rest, still) is None and mon.success  # sticky


def test_monitor_dropped_beside_the_target_is_no_success(g1: Robot) -> None:
    task = _task(g1)
    mon = TaskMonitor(task, ("can", "plate", "box"))
    mon.start(0, _poses((0.3, -0.2, 0.85), (0.3, -0.06, 0.806)), seed=None)
    mon.step(10**8, _poses((0.3, -0.2, 0.95), (0.3, -0.06, 0.806)), np.zeros(3))
    beside = _poses((0.3, -0.2, 0.85), (0.3, -0.06, 0.806))  # back on the table
    assert mon.step(2 * 10**8, beside, np.zeros(3)) == "dropped"
    assert mon.state == "waiting" and not mon.success
    lying = _poses((0.3, -0.06, 0.82), (0.3, -0.06, 0.806))  # toppled onto the plate's edge
    for k in range(3, 20):
        mon.step(k * 10**8, lying, np.zeros(3))
    assert not mon.success


# ---------------------------------------------------------------------------------------------
# resets


def test_reset_is_refused_while_engaged_and_lays_out_the_next_seed(g1: Robot) -> None:
    cfg = config.Config()
    p = Pipeline(cfg, g1, InputHub())
    assert p.scene_seed == cfg.task.seed
    first = p.object_state()["can"]["position"]
    p.request_engage("right", True)
    p.tick(0)
    p.arms["right"].teleop.intent.engaged = True  # as if the operator held squeeze
    with pytest.raises(StateError, match="right arm is engaged"):
        p.request_reset()
    p.arms["right"].teleop.intent.engaged = False
    seed = p.request_reset()
    assert seed == cfg.task.seed + 1
    info = p.tick(10_000_000)
    assert info.reset_seed == seed and p.scene_seed == seed
    assert p.object_state()["can"]["position"] != first
    want = sample_layout(_task(g1), seed)["can"][0]
    np.testing.assert_allclose(p.object_state()["can"]["position"], want, atol=1e-4)
    np.testing.assert_allclose(p.q_cmd, g1.q_home_rad)


# ---------------------------------------------------------------------------------------------
# the task done with the synthetic operator, through the real codecs and the pipeline


def _recorded_run(tmp_path: Path, robot: Robot, seed: int, mode: str) -> tuple[Path, object]:
    cfg = config.Config(robot=robot.name)
    p = Pipeline(cfg, robot, InputHub())
    rec = offline_recorder(cfg, robot, tmp_path, p.hub)  # every payload, for replay
    rec.start(metadata={"initial_state": p.initial_state(), "scene": p.scene_state()})
    try:
        run = run_task(cfg, robot, seed, mode=mode, pipeline=p, recorder=rec)
    finally:
        assert p.task is not None
        path = rec.stop(final_metadata={"outcome": p.task.outcome()})
    assert path is not None and rec.stats()["dropped"] == 0, rec.stats()["dropped_by_topic"]
    return path, run


@pytest.mark.parametrize(
    ("name", "mode", "seed"),
    [("panda", "controller", 3), ("g1_dex", "controller", 4), ("g1_dex", "hand", 5)],
)
def test_the_operator_picks_the_can_and_puts_it_on_the_plate(
    tmp_path: Path, g1: Robot, panda: Robot, name: str, mode: str, seed: int
) -> None:
    robot = g1 if name == "g1_dex" else panda
    path, run = _recorded_run(tmp_path, robot, seed, mode)
    judged = task_done_in_recording(path, _task(robot))
    assert judged["lifted"] and judged["placed"], judged
    outcome = read_outcome(path)
    assert outcome is not None and outcome["success"] and outcome["task"] == _task(robot).text
    events = [m["event"] for _, _, m in read_episode(path, {"/task"})]
    assert events[0] == "reset" and "lifted" in events and events[-1] == "success"
    assert json.loads(read_metadata(path)["scene"])["seed"] == 0  # recorded before the reset
    assert run.slip_m < 0.01  # type: ignore[attr-defined]


def test_a_grasp_that_closes_on_air_is_no_success(panda: Robot) -> None:
    """The same operator aiming its grasp 15 cm beside the can: the gripper closes on air, the
    can is never lifted, and the monitor (from physics) says so."""
    cfg = config.Config(robot="panda")
    task = _task(panda)
    beside = replace(task, grasp_point_ee_m={"right": (0.0, 0.15, 0.1034)})
    run = run_task(cfg, panda, 3, task=beside)
    assert not run.success and run.outcome["state"] == "waiting" and run.lifted_m < 0.02


def test_replay_of_a_task_episode_with_a_reset_is_exact(tmp_path: Path, panda: Robot) -> None:
    path, _ = _recorded_run(tmp_path, panda, 6, "controller")
    result = replay(path, check=True)
    assert result.ticks > 500 and result.mismatched_ticks == 0
    assert result.max_abs_diff_rad == 0.0


def test_out_of_reach_target_holds_the_nearest_pose_and_says_so(g1: Robot) -> None:
    """The controller moves the target 50 cm forward (the G1's wrist reaches ~22 cm), holds it
    there and brings it back: the wrist stops at the edge of its reach and stays still (no
    posture hop), ``reachable`` is false meanwhile and true again once back in reach."""
    from mirrorlimb.inputs.webxr import ingest_payload
    from mirrorlimb.synthetic.operator import ControllerState, controller_frame, webxr_delta
    from mirrorlimb.wire.webxr import SOURCE_HANDLE

    hub = InputHub()
    p = Pipeline(config.Config(), g1, hub)
    p0 = np.array([0.2, 1.0, -0.3])

    def state(t: float) -> dict[str, ControllerState]:
        d = min(max((t - 0.2) / 3.0, 0.0), 1.0) if t < 5.2 else max(1.0 - (t - 5.2) / 3.0, 0.0)
        pos = p0 + webxr_delta(np.array([0.5, 0.0, 0.0]) * d / p.motion_scale)
        return {"right": ControllerState(pos, squeeze=1.0 if t > 0.2 else 0.0)}

    idx = p.arms["right"].idx
    prev = p.q_cmd[idx].copy()
    steps, held, reachable = [], [], []
    for k in range(900):
        t = k * 0.01
        ingest_payload(hub, SOURCE_HANDLE, json.dumps(controller_frame(k, state(t))), k * 10**7)
        p.tick(k * 10**7)
        steps.append(float(np.max(np.abs(p.q_cmd[idx] - prev))))
        prev = p.q_cmd[idx].copy()
        reachable.append(p.arm_reachable("right"))
        if 4.0 <= t <= 5.2:  # the target sits far out of reach
            held.append(p.sim.ee_pose("right")[0])
    assert not any(reachable[400:520]) and all(reachable[-50:])
    assert max(steps) <= 0.031  # the joint speed limit per tick: no jump anywhere
    wrists = np.array(held)
    assert float(np.max(np.ptp(wrists, axis=0))) < 0.002  # holds still at its nearest pose
    start, _ = Pipeline(config.Config(), g1, InputHub()).sim.ee_pose("right")
    assert wrists[0][0] - start[0] > 0.2  # it did go as far forward as it could
