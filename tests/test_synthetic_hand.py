"""synthetic_hand: geometry, presets, frame conventions, and the UDP sender end to end."""

from __future__ import annotations

import asyncio
import itertools

import numpy as np
import pytest

from mirrorlimb.config import UdpConfig
from mirrorlimb.geometry import matrix_from_xyzw, xyzw_from_rotvec
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.synthetic.hand import (
    FINGER_FIRST_JOINT,
    FINGERS,
    PRESETS,
    TIP_JOINTS,
    HandShape,
    SyntheticHandSender,
    bone_lengths_m,
    cycling_script,
    hand_joints,
    interpolate,
)
from mirrorlimb.transport.udp import UdpHandReceiver
from mirrorlimb.wire import frames
from mirrorlimb.wire.hand_topology import PALM, WRIST

SIDES = ("left", "right")


def chain(finger: str) -> list[int]:
    """OpenXR joint indices from the finger's first joint to its tip."""
    first = FINGER_FIRST_JOINT[finger]
    return list(range(first, first + (4 if finger == "thumb" else 5)))


def random_wrist(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-1, 1, 3), xyzw_from_rotvec(rng.uniform(-np.pi, np.pi, 3) / np.sqrt(3))


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_bone_lengths_constant(side: str, preset: str) -> None:
    expect = bone_lengths_m()
    pos, _ = hand_joints(side, PRESETS[preset], *random_wrist(sorted(PRESETS).index(preset)))
    for finger in FINGERS:
        js = chain(finger)
        lengths = np.linalg.norm(np.diff(pos[js], axis=0), axis=1)
        np.testing.assert_allclose(lengths, expect[finger], atol=1e-12)


def test_adult_hand_size() -> None:
    pos, _ = hand_joints("right", PRESETS["open"])
    assert 0.16 < np.linalg.norm(pos[TIP_JOINTS[2]] - pos[WRIST]) < 0.21  # wrist to middle tip
    assert 0.07 < np.linalg.norm(pos[TIP_JOINTS[1]] - pos[TIP_JOINTS[4]]) < 0.13  # span


@pytest.mark.parametrize("side", SIDES)
@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_joint_frames_follow_the_bones(side: str, preset: str) -> None:
    """Local +X of each joint points along its bone to the next joint; quaternions unit."""
    pos, quat = hand_joints(side, PRESETS[preset], *random_wrist(7))
    np.testing.assert_allclose(np.linalg.norm(quat, axis=1), 1.0, atol=1e-12)
    R = matrix_from_xyzw(quat)
    for finger in FINGERS:
        js = chain(finger)
        for a, b in itertools.pairwise(js):
            bone = (pos[b] - pos[a]) / np.linalg.norm(pos[b] - pos[a])
            assert R[a][:, 0] @ bone == pytest.approx(1.0, abs=1e-9)
        np.testing.assert_allclose(R[js[-1]], R[js[-2]], atol=1e-12)  # the tip takes the distal's


def test_right_hand_at_identity_points_forward_back_up_thumb_left() -> None:
    pos, quat = hand_joints("right", PRESETS["open"])
    np.testing.assert_array_equal(pos[WRIST], 0.0)
    np.testing.assert_allclose(quat[WRIST], (0, 0, 0, 1))
    middle_tip = pos[TIP_JOINTS[2]]
    assert middle_tip[0] > 0.15 and abs(middle_tip[1]) < 0.02 and abs(middle_tip[2]) < 0.01
    assert pos[TIP_JOINTS[0], 1] > 0.05  # thumb towards +Y
    assert pos[TIP_JOINTS[4], 1] < -0.03  # little finger towards -Y
    left, _ = hand_joints("left", PRESETS["open"])
    assert left[TIP_JOINTS[0], 1] < -0.05  # the left thumb towards -Y
    R = matrix_from_xyzw(quat)
    for j in (PALM, *chain("index"), *chain("middle")):
        assert R[j][:, 2] @ (0, 0, 1) > 0.99  # back of the (open) hand is +Z
    # Flexion curls towards the palm, i.e. -Z.
    fist, _ = hand_joints("right", PRESETS["fist"])
    assert fist[TIP_JOINTS[2], 2] < -0.01


@pytest.mark.parametrize("preset", sorted(PRESETS))
def test_left_hand_is_the_mirror_image(preset: str) -> None:
    pr, qr = hand_joints("right", PRESETS[preset])
    pl, ql = hand_joints("left", PRESETS[preset])
    np.testing.assert_allclose(pl, pr * (1, -1, 1), atol=1e-12)
    M = np.diag([1.0, -1.0, 1.0])
    np.testing.assert_allclose(matrix_from_xyzw(ql), M @ matrix_from_xyzw(qr) @ M, atol=1e-12)


def test_wrist_pose_moves_the_whole_hand() -> None:
    p_wrist, q_wrist = random_wrist(3)
    local, qlocal = hand_joints("left", PRESETS["relaxed"])
    placed, qplaced = hand_joints("left", PRESETS["relaxed"], p_wrist, q_wrist)
    R = matrix_from_xyzw(q_wrist)
    np.testing.assert_allclose(placed, local @ R.T + p_wrist, atol=1e-12)
    np.testing.assert_allclose(matrix_from_xyzw(qplaced), R @ matrix_from_xyzw(qlocal), atol=1e-12)


def tip_distance(preset: str, a: int, b: int) -> float:
    pos, _ = hand_joints("right", PRESETS[preset])
    return float(np.linalg.norm(pos[TIP_JOINTS[a]] - pos[TIP_JOINTS[b]]))


def test_pinch_brings_thumb_and_index_tips_together() -> None:
    assert tip_distance("pinch", 0, 1) < 0.01
    for other in ("open", "relaxed", "fist", "point"):
        assert tip_distance(other, 0, 1) > 0.03, other


def test_fist_tips_near_palm_open_tips_far() -> None:
    for preset, lo, hi in (("fist", 0.0, 0.045), ("open", 0.09, 1.0)):
        pos, _ = hand_joints("right", PRESETS[preset])
        d = np.linalg.norm(pos[list(TIP_JOINTS[1:])] - pos[PALM], axis=1)
        assert np.all((d >= lo) & (d <= hi)), (preset, d)
    pos, _ = hand_joints("right", PRESETS["point"])
    d = np.linalg.norm(pos[list(TIP_JOINTS[1:])] - pos[PALM], axis=1)
    assert d[0] > 0.1 and np.all(d[1:] < 0.045)  # the index stays out


def test_interpolate_and_shape_validation() -> None:
    a, b = PRESETS["open"], PRESETS["fist"]
    np.testing.assert_array_equal(interpolate(a, b, 0.0).flexion_rad, a.flexion_rad)
    np.testing.assert_array_equal(interpolate(a, b, 1.0).flexion_rad, b.flexion_rad)
    mid = interpolate(a, b, 0.5)
    np.testing.assert_allclose(mid.flexion_rad, 0.5 * (a.flexion_rad + b.flexion_rad))
    assert mid.thumb_abduction_rad == pytest.approx(0.5 * (a.thumb_abduction_rad - 0.30))
    with pytest.raises(ValueError):
        HandShape(np.zeros((4, 3)))
    with pytest.raises(ValueError):
        HandShape(np.full((5, 3), np.nan))
    with pytest.raises(ValueError):
        hand_joints("middle", a)


def test_sender_packets_are_deterministic_and_sequenced() -> None:
    s = SyntheticHandSender(token="t")
    first = s.packets(1.0, 5)
    assert len(first) == 2 and first[0][5] == 0 and first[1][5] == 1
    again = SyntheticHandSender(token="t").packets(1.0, 5)
    assert first == again
    assert s.packets(1.0, 5) != first  # sequence numbers moved on
    with pytest.raises(ValueError):
        SyntheticHandSender()  # MirrorLimb packets need a token


def test_periodic_sender_reuses_one_period_of_hands() -> None:
    calls: list[float] = []
    base = cycling_script(2.0)

    def script(t_s: float) -> dict[str, tuple[HandShape, np.ndarray, np.ndarray]]:
        calls.append(t_s)
        return base(t_s)

    cached = SyntheticHandSender(token="t", rate_hz=50.0, script=script, period_s=2.0)
    plain = SyntheticHandSender(token="t", rate_hz=50.0, script=base)
    # on the send grid the cache changes nothing; a period later the same hands come back
    for k in (0, 1, 37):
        assert cached.packets(k / 50.0, 9) == plain.packets(k / 50.0, 9)
    n = len(calls)
    assert cached.packets(2.0 + 37 / 50.0, 9) == plain.packets(37 / 50.0, 9)
    assert len(calls) == n  # from the cache: the script was not evaluated again


async def test_sender_drives_a_receiver_over_udp() -> None:
    shape = PRESETS["pinch"]
    wrist = (np.array([0.3, -0.2, 1.1]), xyzw_from_rotvec(np.array([0.0, 0.4, 0.2])))

    def script(t_s: float) -> dict[str, tuple[HandShape, np.ndarray, np.ndarray]]:
        return {"right": (shape, *wrist)}

    hub = InputHub()
    receiver = UdpHandReceiver(UdpConfig(host="127.0.0.1", port=0), hub, token="tok")
    await receiver.start()
    sender = SyntheticHandSender("127.0.0.1", receiver.port, token="tok", script=script)
    try:
        await sender.start()
        for _ in range(500):
            if receiver.accepted >= 5:
                break
            await asyncio.sleep(0.01)
    finally:
        await sender.close()
        await sender.close()
        await receiver.close()
    assert receiver.accepted >= 5 and receiver.snapshot()["dropped"] == 0
    sample = hub.hand["right"].get()
    assert sample is not None
    p, q = hand_joints("right", shape, *wrist)
    np.testing.assert_allclose(sample.frame.joint_positions, p, atol=1e-6)
    np.testing.assert_allclose(sample.frame.joint_orientations_xyzw, q, atol=1e-6)


async def test_legacy_sender() -> None:
    hub = InputHub()
    receiver = UdpHandReceiver(UdpConfig(host="127.0.0.1", port=0, legacy=True), hub, token="")
    await receiver.start()
    sender = SyntheticHandSender("127.0.0.1", receiver.port, legacy=True)
    try:
        await sender.start()
        for _ in range(500):
            if receiver.legacy_accepted >= 4:
                break
            await asyncio.sleep(0.01)
    finally:
        await sender.close()
        await receiver.close()
    assert receiver.legacy_accepted >= 4
    assert hub.hand["left"].get() is not None and hub.hand["right"].get() is not None


def test_in_unity_frame_joints_point_plus_z_along_bones_plus_y_back() -> None:
    """Re-expressed in Unity's frame (what the headset sends), XR Hands' convention holds."""
    pos, quat = hand_joints("right", PRESETS["open"], *random_wrist(11))
    pu = frames.robot_to_unity_position(pos)
    Ru = matrix_from_xyzw(frames.robot_to_unity_quat(quat))
    for a, b in itertools.pairwise(chain("index")):
        bone = (pu[b] - pu[a]) / np.linalg.norm(pu[b] - pu[a])
        assert Ru[a][:, 2] @ bone == pytest.approx(1.0, abs=1e-9)  # local +Z to the fingertip
    wrist_back = Ru[WRIST][:, 1]  # local +Y out of the back of the hand
    back_robot = matrix_from_xyzw(quat[WRIST])[:, 2]
    np.testing.assert_allclose(frames.unity_to_robot_position(wrist_back), back_robot, atol=1e-12)
