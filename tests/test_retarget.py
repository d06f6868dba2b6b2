"""Hand retargeting on the real G1 + Dex3 and Panda models (Pinocchio, example-robot-data)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mirrorlimb.config import RetargetConfig
from mirrorlimb.control.retarget import (
    DexRetargeter,
    GripperMapper,
    HandMapper,
    make_retargeter,
    synthesize_human_hand,
)
from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import xyzw_from_rotvec
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.synthetic import hand as synthetic_hand
from mirrorlimb.wire.hand_topology import INDEX_TIP, MIDDLE_TIP, THUMB_TIP, WRIST
from support import kept_bytes

SIDES = ("left", "right")
NO_PINCH = RetargetConfig(pinch_weight=0.0)


@pytest.fixture(scope="module")
def g1() -> Robot:
    return load_robot("g1_dex")


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


def dex(robot: Robot, side: str, cfg: RetargetConfig = NO_PINCH) -> DexRetargeter:
    hand = robot.hand(side)
    assert hand is not None
    return DexRetargeter(robot.pin_model, hand, cfg)


def random_wrist(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    return rng.uniform(-0.5, 0.5, 3) + [0.3, 0.0, 1.0], xyzw_from_rotvec(rng.normal(size=3))


def tip_distance(rt: DexRetargeter, q_a: np.ndarray, q_b: np.ndarray) -> float:
    return float(
        np.linalg.norm(rt.tip_positions_wrist_m(q_a) - rt.tip_positions_wrist_m(q_b), axis=1).max()
    )


@pytest.mark.parametrize("side", SIDES)
def test_recovers_pose_generated_by_the_robot_hand(g1: Robot, side: str) -> None:
    """Random q in limits -> robot tips -> scaled human hand anywhere -> retarget -> same tips."""
    cfg = dataclasses.replace(NO_PINCH, hand_scale=1.15)
    rt = dex(g1, side, cfg)
    assert rt.scale == pytest.approx(1.15)
    rng = np.random.default_rng(7)
    errs, q_errs = [], []
    for _ in range(40):
        q = rng.uniform(rt.lower_rad, rt.upper_rad)
        pos, quat = synthesize_human_hand(rt, q, 1.15, *random_wrist(rng))
        rt.reset()
        for _frame in range(5):  # a held pose: a few frames, restarts allowed
            res = rt.step(pos, quat)
        errs.append(tip_distance(rt, res.q_rad, q))
        assert res.tip_err_m == pytest.approx(errs[-1], abs=1e-6)
        # Index and middle (two parallel hinges, one-signed limits) have one solution.
        q_errs.append(np.abs(res.q_rad[3:] - q[3:]).max())
    errs_a, q_errs_a = np.array(errs), np.array(q_errs)
    assert np.median(errs_a) < 1e-4
    assert np.mean(errs_a < 2e-3) >= 0.95, np.sort(errs_a)[-5:]
    assert np.median(q_errs_a[errs_a < 1e-4]) < 1e-3


@pytest.mark.parametrize("side", SIDES)
def test_limits_always_respected(g1: Robot, side: str) -> None:
    rt = dex(g1, side, RetargetConfig())
    rng = np.random.default_rng(3)
    for _ in range(60):
        # Arbitrary points (mostly unreachable), random warm starts far outside the limits.
        pos = rng.normal(0.0, 0.15, (26, 3))
        quat = rng.normal(size=(26, 4))
        warm = rng.uniform(-4.0, 4.0, rt.lower_rad.size) if rng.random() < 0.3 else None
        res = rt.step(pos, quat, warm)
        assert np.all(np.isfinite(res.q_rad))
        assert np.all(res.q_rad >= rt.lower_rad) and np.all(res.q_rad <= rt.upper_rad)
        assert res.iterations <= 2 * rt.cfg.max_iterations


@pytest.mark.parametrize("side", SIDES)
def test_warm_start_needs_fewer_iterations_than_cold(g1: Robot, side: str) -> None:
    rt = dex(g1, side)
    rng = np.random.default_rng(11)
    warm_iters = cold_iters = 0
    for _ in range(15):
        q = rng.uniform(0.8 * rt.lower_rad, 0.8 * rt.upper_rad)
        wrist = random_wrist(rng)
        rt.reset()
        rt.step(*synthesize_human_hand(rt, q, 1.0, *wrist))
        q_next = q + rng.normal(0.0, 0.03, q.size)  # the next frame: a small motion
        frame = synthesize_human_hand(rt, np.clip(q_next, rt.lower_rad, rt.upper_rad), 1.0, *wrist)
        warm_iters += rt.step(*frame).iterations
        rt.reset()
        cold_iters += rt.step(*frame).iterations
    assert warm_iters < 0.8 * cold_iters, (warm_iters, cold_iters)


@pytest.mark.parametrize("side", SIDES)
def test_pinch_prior_brings_thumb_and_index_together(g1: Robot, side: str) -> None:
    pos, quat = synthetic_hand.hand_joints(side, synthetic_hand.PRESETS["pinch"])
    human_gap = float(np.linalg.norm(pos[THUMB_TIP] - pos[INDEX_TIP]))
    assert human_gap < RetargetConfig().pinch_threshold_m / 2
    gaps = {}
    for name, cfg in (("prior", RetargetConfig()), ("none", NO_PINCH)):
        rt = dex(g1, side, cfg)
        for _ in range(5):
            res = rt.step(pos, quat)
        tips = rt.tip_positions_wrist_m(res.q_rad)
        gaps[name] = float(np.linalg.norm(tips[0] - tips[1]))
        assert res.pinch == (1.0 if name == "prior" else pytest.approx(1.0))
    assert gaps["prior"] < 0.5 * gaps["none"], gaps
    assert gaps["prior"] < 0.01, gaps

    # An open hand: no pinch, the thumb stays away from the index.
    rt = dex(g1, side, RetargetConfig())
    open_pos, open_quat = synthetic_hand.hand_joints(side, synthetic_hand.PRESETS["open"])
    res = rt.step(open_pos, open_quat)
    assert res.pinch == 0.0
    tips = rt.tip_positions_wrist_m(res.q_rad)
    assert np.linalg.norm(tips[0] - tips[1]) > 0.04


def test_pinch_blend_is_smooth_and_monotone(g1: Robot) -> None:
    rt = dex(g1, "right", RetargetConfig())
    base_pos, quat = synthetic_hand.hand_joints("right", synthetic_hand.PRESETS["pinch"])
    direction = base_pos[THUMB_TIP] - base_pos[INDEX_TIP]
    direction /= np.linalg.norm(direction)
    thr = rt.cfg.pinch_threshold_m
    blends = []
    for gap in np.linspace(0.0, 1.5 * thr, 31):
        pos = base_pos.copy()
        pos[THUMB_TIP] = pos[INDEX_TIP] + gap * direction
        blends.append(rt.step(pos, quat).pinch)
    b = np.array(blends)
    assert b[0] == 1.0 and b[-1] == 0.0
    assert np.all(np.diff(b) <= 0.0)
    assert np.abs(np.diff(b)).max() < 0.25  # no jump


@pytest.mark.parametrize("side", SIDES)
def test_closure_spans_open_to_closed_monotonically(g1: Robot, side: str) -> None:
    rt = dex(g1, side)
    hand = g1.hand(side)
    assert hand is not None
    np.testing.assert_allclose(rt.closure(0.0), hand.open_q_rad)
    np.testing.assert_allclose(rt.closure(1.0), hand.closed_q_rad)
    np.testing.assert_allclose(rt.closure(-3.0), hand.open_q_rad)
    np.testing.assert_allclose(rt.closure(7.0), hand.closed_q_rad)
    qs = np.array([rt.closure(v) for v in np.linspace(0.0, 1.0, 21)])
    direction = np.sign(hand.closed_q_rad - hand.open_q_rad)
    assert np.all(np.diff(qs, axis=0) * direction >= -1e-12)
    # Fingertips approach the thumb as the hand closes.
    gaps = [np.linalg.norm(np.diff(rt.tip_positions_wrist_m(q)[:2], axis=0)) for q in qs]
    assert gaps[-1] < gaps[0]
    last = rt.closure(0.4)
    np.testing.assert_allclose(rt.closure(float("nan")), last)


@pytest.mark.parametrize("side", SIDES)
def test_synergy_from_limits_when_the_hand_gives_none(g1: Robot, side: str) -> None:
    hand = g1.hand(side)
    assert hand is not None
    bare = dataclasses.replace(hand, open_q_rad=np.zeros(0), closed_q_rad=np.zeros(0))
    rt = DexRetargeter(g1.pin_model, bare, NO_PINCH)
    lo, hi = rt.lower_rad, rt.upper_rad
    closed = rt.closure(1.0)
    np.testing.assert_allclose(rt.closure(0.0), np.clip(0.0, lo, hi))
    # Every joint with asymmetric limits ends at its limit farther from zero.
    for k in range(lo.size):
        if not np.isclose(abs(lo[k]), abs(hi[k])):
            assert closed[k] == (lo[k] if abs(lo[k]) > abs(hi[k]) else hi[k])
    # Closing curls index and middle towards the palm: the same side as the given synergy.
    given = dex(g1, side)
    d_bare = rt.tip_positions_wrist_m(closed) - rt.tip_positions_wrist_m(rt.closure(0.0))
    d_given = given.tip_positions_wrist_m(given.closure(1.0)) - given.tip_positions_wrist_m(
        given.closure(0.0)
    )
    assert np.all(np.sum(d_bare[1:] * d_given[1:], axis=1) > 0.0)
    np.testing.assert_allclose(rt.R_wrist_human, given.R_wrist_human, atol=0.2)


def test_left_and_right_are_mirror_images(g1: Robot) -> None:
    """Mirrored human hands give mirrored robot fingertips (the joint signs are not assumed)."""
    mirror = np.diag([1.0, -1.0, 1.0])
    for preset in ("relaxed", "pinch", "fist", "point"):
        tips = {}
        for side in SIDES:
            rt = dex(g1, side, RetargetConfig())
            pos, quat = synthetic_hand.hand_joints(side, synthetic_hand.PRESETS[preset])
            for _ in range(5):
                res = rt.step(pos, quat)
            tips[side] = rt.tip_positions_wrist_m(res.q_rad)
        np.testing.assert_allclose(tips["left"], tips["right"] @ mirror, atol=2e-3)


@pytest.mark.parametrize("side", SIDES)
def test_arm_motion_does_not_change_the_result(g1: Robot, side: str) -> None:
    rt = dex(g1, side)
    q = 0.5 * (rt.lower_rad + rt.upper_rad)
    rng = np.random.default_rng(5)
    results = []
    for _ in range(3):
        rt.reset()
        results.append(rt.step(*synthesize_human_hand(rt, q, 1.0, *random_wrist(rng))).q_rad)
    np.testing.assert_allclose(results[0], results[1], atol=1e-9)
    np.testing.assert_allclose(results[0], results[2], atol=1e-9)


@pytest.mark.parametrize("side", SIDES)
def test_non_finite_input_holds_the_last_output(g1: Robot, side: str) -> None:
    rt = dex(g1, side)
    pos, quat = synthetic_hand.hand_joints(side, synthetic_hand.PRESETS["relaxed"])
    for _ in range(10):
        good = rt.step(pos, quat)
    bad_inputs = []
    for joint in (WRIST, THUMB_TIP, INDEX_TIP, MIDDLE_TIP):
        for value in (np.nan, np.inf):
            p = pos.copy()
            p[joint, 1] = value
            bad_inputs.append((p, quat))
    q_nan = quat.copy()
    q_nan[1, 0] = np.nan
    bad_inputs += [(pos, q_nan), (pos, np.zeros_like(quat))]
    for p, qq in bad_inputs:
        res = rt.step(p, qq)
        assert np.all(np.isfinite(res.q_rad)) and np.isfinite(res.tip_err_m)
        np.testing.assert_array_equal(res.q_rad, good.q_rad)
        assert res.iterations == 0
    assert rt.held_count == len(bad_inputs)
    # A non-finite warm start is ignored; good input works again.
    res = rt.step(pos, quat, np.full(rt.lower_rad.size, np.nan))
    np.testing.assert_allclose(res.q_rad, good.q_rad, atol=1e-3)
    with pytest.raises(ValueError):
        rt.step(pos[:25], quat)


@pytest.mark.parametrize("side", SIDES)
def test_calibration_recovers_a_known_scale(g1: Robot, side: str) -> None:
    rt = dex(g1, side)
    rng = np.random.default_rng(2)
    for scale in (0.7, 1.0, 1.37):
        pos, _ = synthesize_human_hand(rt, rt.closure(0.0), scale, *random_wrist(rng))
        assert rt.calibrate(pos) == pytest.approx(scale, rel=1e-9)
        # Bone lengths do not change with flexion: a curled hand calibrates the same.
        curled, _ = synthesize_human_hand(rt, rt.closure(0.7), scale, *random_wrist(rng))
        assert rt.calibrate(curled) == pytest.approx(scale, rel=1e-9)
    # The synthetic adult hand is about the Dex3's size.
    open_pos, _ = synthetic_hand.hand_joints(side, synthetic_hand.PRESETS["open"])
    s = rt.calibrate(open_pos)
    assert 0.8 < s < 1.25
    # Bad input leaves the scale alone.
    assert rt.calibrate(np.full((26, 3), np.nan)) == s
    assert rt.calibrate(np.zeros((26, 3))) == s
    assert rt.calibrate(np.zeros((5, 3))) == s


def test_calibrated_scale_is_used(g1: Robot) -> None:
    rt = dex(g1, "right")
    q = 0.5 * (rt.lower_rad + rt.upper_rad)
    open_pos, _ = synthesize_human_hand(rt, rt.closure(0.0), 0.8, np.zeros(3), np.eye(4)[3])
    rt.calibrate(open_pos)
    res = rt.step(*synthesize_human_hand(rt, q, 0.8, np.zeros(3), np.eye(4)[3]))
    assert tip_distance(rt, res.q_rad, q) < 1e-3


def gripper_hand_with_gap(gap_m: float) -> tuple[np.ndarray, np.ndarray]:
    pos, quat = synthetic_hand.hand_joints("right", synthetic_hand.PRESETS["pinch"])
    pos = pos.copy()
    pos[THUMB_TIP] = pos[INDEX_TIP] + gap_m * np.array([0.0, 0.6, 0.8])
    return pos, quat


def test_gripper_mapping_is_monotonic_and_clipped(panda: Robot) -> None:
    hand = panda.hand("right")
    assert hand is not None
    cfg = RetargetConfig()
    gm = make_retargeter(panda.pin_model, hand, cfg)
    assert isinstance(gm, GripperMapper)
    idx = panda.indices(hand.joint_names)
    lo, hi = panda.q_lower_rad[idx], panda.q_upper_rad[idx]
    widths = []
    for gap in np.linspace(0.0, 0.15, 40):
        q = gm.from_pinch(gripper_hand_with_gap(float(gap))[0])
        assert np.all(q >= lo) and np.all(q <= hi)
        widths.append(q.sum())
    w = np.array(widths)
    assert np.all(np.diff(w) >= 0.0) and w[-1] > w[0]
    np.testing.assert_allclose(gm.from_pinch(gripper_hand_with_gap(0.0)[0]), hand.closed_q_rad)
    np.testing.assert_allclose(gm.from_pinch(gripper_hand_with_gap(0.2)[0]), hand.open_q_rad)

    triggers = np.array([gm.closure(v).sum() for v in np.linspace(0.0, 1.0, 21)])
    assert np.all(np.diff(triggers) <= 0.0)
    np.testing.assert_allclose(gm.closure(0.0), hand.open_q_rad)
    np.testing.assert_allclose(gm.closure(1.0), hand.closed_q_rad)
    np.testing.assert_allclose(gm.closure(2.0), hand.closed_q_rad)

    last = gm.closure(0.3)
    bad = gripper_hand_with_gap(0.05)[0]
    bad[THUMB_TIP] = np.nan
    np.testing.assert_allclose(gm.from_pinch(bad), last)
    np.testing.assert_allclose(gm.closure(float("nan")), last)


def test_both_mappers_drive_the_pipeline_the_same_way(g1: Robot, panda: Robot) -> None:
    # the HandMapper protocol: the pipeline calls these and nothing kind-specific
    for robot, side in ((g1, "left"), (panda, "right")):
        hand = robot.hand(side)
        assert hand is not None
        mapper: HandMapper = make_retargeter(robot.pin_model, hand, RetargetConfig())
        n = len(hand.joint_names)
        assert mapper.open_q_rad.shape == mapper.closed_q_rad.shape == (n,)
        np.testing.assert_allclose(mapper.closure(0.0), mapper.open_q_rad)
        np.testing.assert_allclose(mapper.closure(1.0), mapper.closed_q_rad, atol=1e-12)
        pos, quat = gripper_hand_with_gap(0.03)
        q = mapper.retarget(pos, quat, mapper.open_q_rad.copy())
        assert q.shape == (n,) and np.all(np.isfinite(q))
    gripper = panda.hand("right")
    assert gripper is not None
    gm = make_retargeter(panda.pin_model, gripper, RetargetConfig())
    assert isinstance(gm, GripperMapper)
    pos, quat = gripper_hand_with_gap(0.05)
    np.testing.assert_array_equal(gm.retarget(pos, quat, gm.open_q_rad), gm.from_pinch(pos))
    with pytest.raises(ValueError, match="'dex3' is now 'fingertips'"):
        dataclasses.replace(gripper, kind="dex3")


def test_make_retargeter_and_bad_specs(g1: Robot, panda: Robot) -> None:
    hand = g1.hand("left")
    assert hand is not None
    assert isinstance(make_retargeter(g1.pin_model, hand, RetargetConfig()), DexRetargeter)
    with pytest.raises(RobotError, match="tip_frames"):
        DexRetargeter(g1.pin_model, dataclasses.replace(hand, tip_frames={}), RetargetConfig())
    with pytest.raises(RobotError, match="not in the model"):
        DexRetargeter(
            g1.pin_model,
            dataclasses.replace(hand, joint_names=(*hand.joint_names[:-1], "nope")),
            RetargetConfig(),
        )
    right = g1.hand("right")
    assert right is not None
    with pytest.raises(RobotError, match="not below"):
        DexRetargeter(
            g1.pin_model, dataclasses.replace(hand, tip_frames=right.tip_frames), RetargetConfig()
        )
    gripper = panda.hand("right")
    assert gripper is not None
    with pytest.raises(RobotError):
        DexRetargeter(panda.pin_model, gripper, RetargetConfig())


def test_step_does_not_grow_memory(g1: Robot) -> None:
    rt = dex(g1, "right", RetargetConfig())
    frames = [
        synthetic_hand.hand_joints(
            "right",
            synthetic_hand.interpolate(
                synthetic_hand.PRESETS["open"], synthetic_hand.PRESETS["fist"], s
            ),
        )
        for s in np.linspace(0.0, 1.0, 50)
    ]
    for pos, quat in frames:
        rt.step(pos, quat)
    growth = kept_bytes(lambda: [rt.step(*frames[k % len(frames)]) for k in range(1000)])
    assert growth < 64 * 1024, growth


def test_restarts_back_off_when_targets_are_out_of_reach(g1: Robot) -> None:
    """A human-proportioned hand is never matched exactly: restarts must not run every frame."""
    rt = dex(g1, "right", RetargetConfig())
    script = synthetic_hand.cycling_script(period_s=1.0, sides=("right",))
    for k in range(900):
        shape, wrist_pos, wrist_quat = script(k / 90.0)["right"]
        res = rt.step(*synthetic_hand.hand_joints("right", shape, wrist_pos, wrist_quat))
        assert res.tip_err_m > rt.cfg.restart_tol_m or res.pinch > 0.0
    assert 0 < rt.restart_count < 60, rt.restart_count


def test_explicit_warm_start_is_used(g1: Robot) -> None:
    rt = dex(g1, "left")
    q = 0.5 * (rt.lower_rad + rt.upper_rad) + 0.1 * (rt.upper_rad - rt.lower_rad)
    frame = synthesize_human_hand(rt, q, rt.scale, np.zeros(3), np.eye(4)[3])
    res = rt.step(*frame, q_warm_rad=q)
    assert res.iterations == 0
    np.testing.assert_allclose(res.q_rad, q, atol=1e-12)
