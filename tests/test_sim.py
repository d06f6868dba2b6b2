"""MuJoCo simulation: tracking, command validation, contacts, cameras, poses."""

from __future__ import annotations

import tracemalloc
from collections.abc import Iterator

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from mirrorlimb.config import IkConfig, SimConfig
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import matrix_from_xyzw, xyzw_from_rotvec
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.sim.mjcf import build_mjmodel
from mirrorlimb.sim.simulation import Sim
from support import require


@pytest.fixture(scope="module")
def g1() -> tuple[Robot, mujoco.MjModel]:
    r = load_robot("g1_dex")
    return r, build_mjmodel(r)


@pytest.fixture(scope="module")
def panda() -> tuple[Robot, mujoco.MjModel]:
    r = load_robot("panda")
    return r, build_mjmodel(r)


@pytest.fixture(params=["g1_dex", "panda"])
def robot_and_model(
    request: pytest.FixtureRequest,
    g1: tuple[Robot, mujoco.MjModel],
    panda: tuple[Robot, mujoco.MjModel],
) -> tuple[Robot, mujoco.MjModel]:
    """Each shipped robot with its compiled model (built once per module)."""
    return g1 if request.param == "g1_dex" else panda


@pytest.fixture
def sim(g1: tuple[Robot, mujoco.MjModel]) -> Iterator[Sim]:
    s = Sim(*g1)
    yield s
    s.close()


def _step_targets(r: Robot, size: float) -> np.ndarray:
    """Home plus ``size`` of each joint's range, towards the farther limit."""
    span = r.q_upper_rad - r.q_lower_rad
    up = (r.q_upper_rad - r.q_home_rad) >= (r.q_home_rad - r.q_lower_rad)
    return r.q_home_rad + np.where(up, 1.0, -1.0) * size * span


def test_every_joint_tracks_a_step(robot_and_model: tuple[Robot, mujoco.MjModel]) -> None:
    r, m = robot_and_model
    s = Sim(r, m)
    target = _step_targets(r, 0.15)
    s.set_command(target)
    peak_speed = 0.0
    for _ in range(150):  # 1.5 s at 2 ms
        s.step(5)
        peak_speed = max(peak_speed, float(np.abs(s.qd_rad_s()).max()))
        assert np.all(np.isfinite(s.data.qpos))
    span = r.q_upper_rad - r.q_lower_rad
    error = np.abs(s.q_rad() - target)
    assert np.all(error < 0.05 * span + 0.01), dict(zip(r.joint_names, error.round(4), strict=True))
    assert float(np.abs(s.qd_rad_s()).max()) < 0.05  # settled
    assert peak_speed < 40.0  # no blow-up (a light finger may briefly reach ~20 rad/s)
    assert s.time_s == pytest.approx(1.5)


def test_nan_command_raises_and_changes_nothing(sim: Sim) -> None:
    r = sim.robot
    good = r.q_home_rad.copy()
    good[0] += 0.1
    sim.set_command(good)
    sim.step(10)
    qpos, qvel, ctrl = sim.data.qpos.copy(), sim.data.qvel.copy(), sim.data.ctrl.copy()
    for bad_value in (np.nan, np.inf, -np.inf):
        bad = good.copy()
        bad[3] = bad_value
        with pytest.raises(ValueError, match="non-finite"):
            sim.set_command(bad)
    with pytest.raises(ValueError, match="shape"):
        sim.set_command(good[:-1])
    with pytest.raises(ValueError):
        sim.reset(np.full(len(good), np.nan))
    assert np.array_equal(sim.data.qpos, qpos) and np.array_equal(sim.data.qvel, qvel)
    assert np.array_equal(sim.data.ctrl, ctrl)
    assert np.array_equal(sim.command(), good)


def test_commands_are_clipped_to_limits(sim: Sim) -> None:
    r = sim.robot
    sim.set_command(r.q_upper_rad + 1.0)
    assert np.array_equal(sim.command(), r.q_upper_rad)
    sim.set_command(r.q_lower_rad - 1.0)
    assert np.array_equal(sim.command(), r.q_lower_rad)
    sim.step(300)
    q = sim.q_rad()
    assert np.all(q >= r.q_lower_rad - 0.02) and np.all(q <= r.q_upper_rad + 0.02)


def test_reset_restores_home_and_objects(sim: Sim) -> None:
    r = sim.robot
    box0 = sim.body_position("box")
    sim.data.qvel[:] = 0.0
    sim.data.qpos[
        sim.model.jnt_qposadr[mujoco.mj_name2id(sim.model, mujoco.mjtObj.mjOBJ_JOINT, "box")]
    ] += 0.1
    sim.set_command(r.q_lower_rad)
    elapsed0 = sim.elapsed_s
    sim.step(50)
    sim.reset()
    assert np.allclose(sim.q_rad(), r.q_home_rad)
    assert np.allclose(sim.command(), r.q_home_rad)
    assert np.allclose(sim.body_position("box"), box0)
    assert sim.time_s == 0.0
    # what a real-time factor needs keeps counting across the reset
    assert sim.elapsed_s - elapsed0 == pytest.approx(50 * sim.model.opt.timestep)
    q = r.q_home_rad.copy()
    q[1] += 0.2
    sim.reset(q)
    assert np.allclose(sim.q_rad(), q)
    out = np.zeros(len(q))
    assert sim.q_rad(out) is out and np.allclose(out, q)


def _awake(s: Sim, body: str) -> bool:
    bid = mujoco.mj_name2id(s.model, mujoco.mjtObj.mjOBJ_BODY, body)
    return bool(s.data.tree_awake[s.model.body_treeid[bid]])


def test_objects_rest_on_the_table_then_sleep(sim: Sim) -> None:
    z0 = sim.body_position("can")[2]
    sim.step(20)
    assert ("can", "table") in sim.contacts() or ("table", "can") in sim.contacts()
    sim.step(1000)
    assert abs(sim.body_position("can")[2] - z0) < 0.01  # it neither sinks nor flies
    # at rest the objects sleep (no contacts computed); the actuated robot never does
    assert not _awake(sim, "can") and not sim.contacts()
    assert _awake(sim, "left_hand_palm_link") and _awake(sim, "right_hand_palm_link")


def test_objects_never_sleep_without_the_option() -> None:
    s = Sim(load_robot("g1_dex", SimConfig(sleep=False)))
    s.step(1000)
    assert _awake(s, "can")
    assert any(set(c) == {"can", "table"} for c in s.contacts())
    s.close()


def test_ee_pose_matches_pinocchio(robot_and_model: tuple[Robot, mujoco.MjModel]) -> None:
    r, m = robot_and_model
    s = Sim(r, m)
    pd = r.pin_model.createData()
    pin.framesForwardKinematics(r.pin_model, pd, s.q_rad())
    for arm in r.arms:
        pos_m, quat_xyzw = s.ee_pose(arm.name)
        oMf = pd.oMf[r.pin_model.getFrameId(arm.ee_frame)]
        assert np.allclose(pos_m, oMf.translation, atol=1e-9)
        assert np.isclose(np.linalg.norm(quat_xyzw), 1.0)
        assert np.allclose(matrix_from_xyzw(quat_xyzw), oMf.rotation, atol=1e-9)
    with pytest.raises(RobotError, match="no arm"):
        s.ee_pose("middle")


def _hand_object_contacts(s: Sim, side: str, obj: str) -> set[str]:
    return {
        b1 if b2 == obj else b2
        for b1, b2 in s.contacts()
        if obj in (b1, b2) and (b1.startswith(f"{side}_hand") or b2.startswith(f"{side}_hand"))
    }


def test_lowering_the_hand_touches_the_box(sim: Sim) -> None:
    r = sim.robot
    sim.step(1000)
    assert not _hand_object_contacts(sim, "left", "box")  # clear of it at home
    assert not _awake(sim, "box")  # asleep on the table: the hand must wake it
    # lower the hand onto the box, fingers pitched down (the box sits 25 cm below the home
    # wrist height): the wrist target walked there from home, as the operator would move it
    ik = ArmIK(r.pin_model, r.arms, IkConfig())
    q = r.q_home_rad.copy()
    p_home, _ = ik.fk(q, "left")
    p_goal, pitch_rad = np.array([0.30, 0.22, 0.82]), 0.9
    for k in range(1, 41):
        s = k / 40
        down = xyzw_from_rotvec(np.array([0.0, s * pitch_rad, 0.0]))
        res = ik.solve(q, {"left": ArmTarget(p_home + s * (p_goal - p_home), down)})
        q = res.q_rad
    assert res.arms["left"].converged
    sim.set_command(q)
    sim.step(500)
    assert _hand_object_contacts(sim, "left", "box") and _awake(sim, "box")
    assert not _hand_object_contacts(sim, "right", "box")


def _egl_works(s: Sim) -> bool:
    try:
        s.render(s.camera_names[0], 32, 24)
    except Exception:
        return False
    return True


@pytest.mark.parametrize("camera", ["head", "left_wrist", "right_wrist"])
def test_render_returns_an_image(sim: Sim, camera: str) -> None:
    require(_egl_works(sim), "offscreen rendering (MUJOCO_GL=egl) unavailable")
    sim.step(20)
    img = sim.render(camera, 320, 240)
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    assert img.std() > 10.0  # not blank
    assert sim.render(camera, 320, 240) is not None  # the cached renderer is reused
    with pytest.raises(RobotError, match="no camera"):
        sim.render("nope", 320, 240)


def test_panda_cameras(panda: tuple[Robot, mujoco.MjModel]) -> None:
    s = Sim(*panda)
    assert s.camera_names == ("overview", "right_wrist")
    require(_egl_works(s), "offscreen rendering (MUJOCO_GL=egl) unavailable")
    img = s.render("right_wrist", 160, 120)
    assert img.shape == (120, 160, 3) and img.std() > 10.0
    s.close()
    s.close()  # idempotent


def test_g1_cameras_and_sites(sim: Sim) -> None:
    assert sim.camera_names == ("head", "left_wrist", "right_wrist")
    tip = sim.site_position("left_index_tip")
    assert tip.shape == (3,) and tip[0] > 0.1  # in front of the robot
    with pytest.raises(RobotError, match="no site"):
        sim.site_position("nope")


def test_control_tick_does_not_allocate(sim: Sim) -> None:
    r = sim.robot
    cmd = r.q_home_rad.copy()
    q = np.zeros(len(cmd))
    pos, quat = np.zeros(3), np.zeros(4)

    def tick(k: int) -> None:
        cmd[0] = r.q_home_rad[0] + 0.001 * (k % 7)
        sim.set_command(cmd)
        sim.step(2)
        sim.q_rad(q)
        sim.ee_pose("left", pos, quat)

    for k in range(50):
        tick(k)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for k in range(1000):
        tick(k)
    grown = tracemalloc.get_traced_memory()[0] - before
    tracemalloc.stop()
    assert grown < 4096
    assert np.isclose(np.linalg.norm(quat), 1.0)


@pytest.mark.parametrize("self_collision", [False, True])
def test_arm_self_collision_option(g1: tuple[Robot, mujoco.MjModel], self_collision: bool) -> None:
    if self_collision:
        r = load_robot("g1_dex", SimConfig(arm_self_collision=True))
        s = Sim(r)
    else:
        r = g1[0]
        s = Sim(*g1)
    q = r.q_home_rad.copy()
    roll = r.indices(["left_shoulder_roll_joint"])[0]
    q[r.indices(["left_shoulder_pitch_joint", "left_elbow_joint"])] = [0.0, 1.0]
    q[roll] = r.q_lower_rad[roll]  # swing the left arm across the chest
    s.set_command(q)
    s.step(500)
    touching = {p for p in s.contacts() if "torso_link" in p and any("left_" in b for b in p)}
    if self_collision:
        assert touching and s.q_rad()[roll] > r.q_lower_rad[roll] + 0.5  # the torso stops it
    else:
        assert not touching and s.q_rad()[roll] == pytest.approx(r.q_lower_rad[roll], abs=0.05)
