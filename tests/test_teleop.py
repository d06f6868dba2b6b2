"""Teleop intent: deadman, relative motion without jumps, fine-tune, closure, events, gestures."""

from __future__ import annotations

import numpy as np
import pytest

from mirrorlimb import config
from mirrorlimb.control.teleop import ArmTeleop, Event, Source
from mirrorlimb.geometry import angle_between_xyzw, xyzw_from_rotvec
from mirrorlimb.wire.schema import Button, Hand, Handle, Pose

ID = np.array([0.0, 0.0, 0.0, 1.0])
WRIST_P = np.array([0.3, -0.2, 1.0])
WRIST_Q = xyzw_from_rotvec(np.array([0.0, 0.3, 0.0]))
MS = 1_000_000


def handle(
    pos: list[float] | np.ndarray,
    quat: np.ndarray = ID,
    squeeze: float = 0.0,
    trigger: float = 0.0,
    pressed: tuple[int, ...] = (),
    axes: tuple[float, ...] = (0, 0, 0, 0),
    side: str = "right",
) -> Handle:
    buttons = []
    for i in range(7):
        value = {0: trigger, 1: squeeze}.get(i, 1.0 if i in pressed else 0.0)
        buttons.append(Button(value >= 1.0 or i in pressed, value > 0, value))
    return Handle(
        side,
        side,
        ("pico-4",),
        tuple(buttons),
        np.array(axes, dtype=float),
        Pose(np.asarray(pos, dtype=float), np.asarray(quat, dtype=float)),
        None,
    )


def make(side: str = "right", **kw: object) -> ArmTeleop:
    cfg = config.replace(config.load(), **{f"teleop__{k}": v for k, v in kw.items()})
    return ArmTeleop(cfg.teleop, side, home_pos_m=WRIST_P, rate_hz=100.0)


def step(t: ArmTeleop, i: int, h: Handle | None = None, hand: Hand | None = None):
    return t.step(i * 10 * MS, h, hand, h is not None, hand is not None, WRIST_P, WRIST_Q)


def test_engage_starts_at_robot_wrist_and_follows_relative_motion() -> None:
    t = make()
    it = step(t, 0, handle([1.0, 2.0, 3.0]))
    assert not it.engaged and it.source is Source.HANDLE
    it = step(t, 1, handle([1.0, 2.0, 3.0], squeeze=1.0))
    assert it.engaged and it.engaged_changed
    np.testing.assert_allclose(it.target_pos_m, WRIST_P)  # no jump on engage
    np.testing.assert_allclose(it.target_quat_xyzw, WRIST_Q)
    it = step(t, 2, handle([1.1, 2.0, 2.95], squeeze=1.0))
    np.testing.assert_allclose(it.target_pos_m, WRIST_P + [0.1, 0.0, -0.05], atol=1e-12)


def test_release_holds_and_reengage_reanchors() -> None:
    t = make()
    step(t, 0, handle([0, 0, 0], squeeze=1.0))
    step(t, 1, handle([0.1, 0, 0], squeeze=1.0))
    held = step(t, 2, handle([0.5, 0, 0], squeeze=0.0)).target_pos_m.copy()
    np.testing.assert_allclose(held, WRIST_P + [0.1, 0, 0])
    it = step(t, 3, handle([0.9, 0, 0], squeeze=0.0))
    np.testing.assert_allclose(it.target_pos_m, held)
    it = step(t, 4, handle([0.9, 0, 0], squeeze=1.0))
    np.testing.assert_allclose(it.target_pos_m, WRIST_P)  # anchored to the robot's wrist


def test_orientation_follows_relative_rotation() -> None:
    t = make()
    step(t, 0, handle([0, 0, 0], squeeze=1.0))
    q = xyzw_from_rotvec(np.array([0.0, 0.0, 0.4]))
    it = step(t, 1, handle([0, 0, 0], quat=q, squeeze=1.0))
    # 0.4 rad about world z applied on top of the anchored wrist
    assert float(angle_between_xyzw(it.target_quat_xyzw, WRIST_Q)) == pytest.approx(0.4)
    t2 = make(position_only=True)
    step(t2, 0, handle([0, 0, 0], squeeze=1.0))
    it = step(t2, 1, handle([0, 0, 0], quat=q, squeeze=1.0))
    np.testing.assert_allclose(it.target_quat_xyzw, WRIST_Q)


def test_thumbstick_and_roll_finetune_and_reset() -> None:
    t = make()
    step(t, 0, handle([0, 0, 0], squeeze=1.0))
    for i in range(1, 51):  # 0.5 s full right stick
        it = step(t, i, handle([0, 0, 0], squeeze=1.0, axes=(0, 0, 1.0, 0)))
    angle = float(angle_between_xyzw(it.target_quat_xyzw, WRIST_Q))
    assert angle == pytest.approx(0.8 * 0.5, rel=0.05)
    it = step(t, 51, handle([0, 0, 0], squeeze=1.0, pressed=(3,)))
    assert float(angle_between_xyzw(it.target_quat_xyzw, WRIST_Q)) < 1e-9
    for i in range(52, 62):
        it = step(t, i, handle([0, 0, 0], squeeze=1.0, pressed=(4,)))
    assert float(angle_between_xyzw(it.target_quat_xyzw, WRIST_Q)) == pytest.approx(0.08, rel=0.1)


def test_trigger_is_closure_only_while_engaged() -> None:
    t = make()
    assert step(t, 0, handle([0, 0, 0], squeeze=1.0, trigger=0.6)).closure == pytest.approx(0.6)
    assert step(t, 1, handle([0, 0, 0], squeeze=0.0, trigger=0.0)).closure == pytest.approx(0.6)


def test_stale_or_missing_input_holds() -> None:
    t = make()
    step(t, 0, handle([0, 0, 0], squeeze=1.0))
    before = step(t, 1, handle([0.05, 0, 0], squeeze=1.0)).target_pos_m.copy()
    it = step(t, 2, None)
    assert it.source is Source.NONE and not it.fresh
    np.testing.assert_allclose(it.target_pos_m, before)


def test_workspace_clips_targets() -> None:
    t = make(workspace_half_extent_m=0.2)
    step(t, 0, handle([0, 0, 0], squeeze=1.0))
    it = step(t, 1, handle([5.0, 0, -5.0], squeeze=1.0))
    np.testing.assert_allclose(it.target_pos_m, WRIST_P + [0.2, 0, -0.2])
    assert t.clipped == 1


def test_record_buttons_left_only_when_not_engaged() -> None:
    t = make("left")
    assert step(t, 0, handle([0, 0, 0], pressed=(4,), side="left")).events == [Event.RECORD_START]
    assert step(t, 1, handle([0, 0, 0], pressed=(4,), side="left")).events == []  # edge only
    assert step(t, 2, handle([0, 0, 0], pressed=(5,), side="left")).events == [Event.RECORD_STOP]
    events = [
        list(step(t, 3 + i, handle([0, 0, 0], pressed=(3,), side="left")).events)
        for i in range(150)
    ]
    assert sum(e == [Event.RECORD_DISCARD] for e in events) == 1
    r = make("right")
    assert step(r, 0, handle([0, 0, 0], pressed=(4,))).events == []
    t2 = make("left")
    assert step(t2, 0, handle([0, 0, 0], squeeze=1.0, pressed=(4,), side="left")).events == []


def test_home_chord() -> None:
    t = make()
    assert step(t, 0, handle([0, 0, 0], trigger=1.0, pressed=(3,))).home
    assert not step(t, 1, handle([0, 0, 0], trigger=1.0)).home


def test_api_disengage_needs_squeeze_release() -> None:
    t = make()
    assert step(t, 0, handle([0, 0, 0], squeeze=1.0)).engaged
    t.request_engage(False)
    assert not step(t, 1, handle([0, 0, 0], squeeze=1.0)).engaged
    assert not step(t, 2, handle([0, 0, 0], squeeze=1.0)).engaged
    step(t, 3, handle([0, 0, 0], squeeze=0.0))
    assert step(t, 4, handle([0, 0, 0], squeeze=1.0)).engaged


def _hand(wrist: np.ndarray, pinch_little: bool) -> Hand:
    pos = np.tile(wrist, (26, 1)) + np.linspace(0, 0.15, 26)[:, None] * np.array([1.0, 0, 0])
    if pinch_little:
        pos[25] = pos[5] + [0.005, 0, 0]
    quats = np.tile(ID, (26, 1))
    return Hand("right", "right", Pose(wrist.copy(), ID.copy()), pos, quats)


def test_gesture_toggles_engagement_and_follows_wrist() -> None:
    t = make()
    w = np.array([0.2, 0.0, 1.0])
    for i in range(60):  # 0.6 s little-thumb pinch toggles on
        it = step(t, i, hand=_hand(w, True))
    assert it.engaged and it.source is Source.HAND
    it = step(t, 61, hand=_hand(w + [0, 0.05, 0], False))
    np.testing.assert_allclose(it.target_pos_m, WRIST_P + [0, 0.05, 0], atol=1e-12)
    assert it.hand_joints_m is not None
    t.request_engage(False)
    assert not step(t, 62, hand=_hand(w, False)).engaged
