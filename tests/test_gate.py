"""The four-layer gate: scripted sample sequences, no clock, no sleeps (t_ns passed in).

The arm IK used here is a FAKE (``FakeArmIK``): the real solver lives in
``mirrorlimb.control.ik`` and is built separately; the gate only needs the
``solve(q_warm, targets) -> q`` call, and a fake with a closed form lets a test script exactly
when the solver jumps branches.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pytest

import mirrorlimb
from mirrorlimb import config
from mirrorlimb.config import GateConfig
from mirrorlimb.control.gate import (
    NUM_HAND_THETA,
    ArmGate,
    GateDecision,
    HandGate,
    hand_theta,
    handle_theta,
    paper_e_t,
)
from mirrorlimb.errors import ConfigError
from mirrorlimb.geometry import rotvec_from_xyzw, xyzw_from_rotvec
from support import kept_bytes

DT_NS = 11_111_111  # 90 Hz input
RATE_HZ_IN = 1e9 / DT_NS
STALE_NS = 150_000_000
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
HOME = np.array([0.30, -0.20, 0.40])
#: The other IK branch: the fake's "elbow flip" offsets on the last three joints (rad).
FLIP = np.array([0.0, 0.0, 0.0, 1.2, -1.0, 0.8])
N_PHI = 6
N_THETA = 5  # handle mode: rotation vector (3) + two analog axes


class FakeArmIK:
    """FAKE arm IK with a closed form: ``phi = [2 * pos_m, rotvec(quat)]`` (rad per m / rad).

    ``flip_calls``: call indices that return the other branch (``+ FLIP``); ``flip_from``: every
    call from that index on returns the other branch (a solver stuck on it);
    ``max_step_m``: a target farther than this from the pose of ``q_warm`` lands on the other
    branch (a solver that jumps branches on large steps).
    """

    def __init__(
        self,
        flip_calls: Sequence[int] = (),
        flip_from: int | None = None,
        max_step_m: float | None = None,
    ) -> None:
        self.calls = 0
        self.flip_calls = set(flip_calls)
        self.flip_from = flip_from
        self.max_step_m = max_step_m

    @staticmethod
    def exact(pos_m: np.ndarray, quat_xyzw: np.ndarray) -> np.ndarray:
        return np.concatenate([2.0 * np.asarray(pos_m), rotvec_from_xyzw(quat_xyzw)])

    @staticmethod
    def fk_pos_m(phi: np.ndarray) -> np.ndarray:
        return np.asarray(phi[:3]) / 2.0

    def solve(self, q_warm: np.ndarray, targets: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        k = self.calls
        self.calls += 1
        phi = self.exact(*targets)
        flip = k in self.flip_calls or (self.flip_from is not None and k >= self.flip_from)
        if self.max_step_m is not None:
            flip = flip or float(np.linalg.norm(targets[0] - self.fk_pos_m(q_warm))) > (
                self.max_step_m
            )
        return phi + FLIP if flip else phi


class Sample(NamedTuple):
    t_ns: int
    pos_m: np.ndarray
    quat_xyzw: np.ndarray
    theta: np.ndarray


def samples_from(pos_seq: np.ndarray, quat_seq: np.ndarray | None = None) -> list[Sample]:
    out = []
    for k, p in enumerate(pos_seq):
        q = IDENTITY if quat_seq is None else quat_seq[k]
        out.append(Sample((k + 1) * DT_NS, np.asarray(p, float), q, handle_theta(q, [0.0, 0.0])))
    return out


def make_gate(
    cfg: GateConfig | None = None, pos_m: np.ndarray = HOME, quat: np.ndarray = IDENTITY
) -> ArmGate:
    gate = ArmGate(cfg or GateConfig(), N_THETA, N_PHI, STALE_NS)
    gate.reset(pos_m, quat, handle_theta(quat, [0.0, 0.0]), FakeArmIK.exact(pos_m, quat))
    return gate


def drive(gate: ArmGate, ik: FakeArmIK, samples: Sequence[Sample | int]) -> list[GateDecision]:
    """One control tick per entry: a Sample, or an int t_ns for a tick without input."""
    out = []
    for s in samples:
        if isinstance(s, int):
            out.append(gate.tick_without_input(s))
            continue
        pre = gate.pre(s.t_ns, s.pos_m, s.quat_xyzw, s.theta)
        if pre.solve:
            out.append(
                gate.post(s.t_ns, ik.solve(pre.q_warm, (pre.target_pos_m, pre.target_quat_xyzw)))
            )
        else:
            assert pre.decision is not None
            out.append(pre.decision)
    return out


def robot_pos(decisions: Sequence[GateDecision]) -> np.ndarray:
    """(n, 3) wrist position the robot is commanded to, per tick (fake FK of decision.phi)."""
    return np.array([FakeArmIK.fk_pos_m(d.phi) for d in decisions])


def literal_paper(
    cfg: GateConfig, samples: Sequence[Sample], ik: FakeArmIK, phi0: np.ndarray, ref: str
) -> np.ndarray:
    """The paper's E_t applied literally; returns (n, N_PHI) commanded joints per frame.

    ``ref="prev"``: p_t-1, theta_t-1, phi_t-1 are the previous frame's values (the formula as
    written; IK warm-started from its previous solution). ``ref="exec"``: the last executed
    frame's values (the reading that keeps a deadband from swallowing slow motion)."""
    p_prev, th_prev, phi_prev = samples[0].pos_m, samples[0].theta, phi0
    phi_cmd = phi0.copy()
    out = []
    for s in samples:
        phi = ik.solve(phi_prev if ref == "prev" else phi_cmd, (s.pos_m, s.quat_xyzw))
        e = paper_e_t(cfg, p_prev, s.pos_m, th_prev, s.theta, phi_prev, phi).e_t
        if e:
            phi_cmd = phi.copy()
        if ref == "prev" or e:
            p_prev, th_prev, phi_prev = s.pos_m, s.theta, phi
        out.append(phi_cmd.copy())
    return np.array(out)


def max_step(pos: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(np.diff(pos, axis=0), axis=1), initial=0.0))


# ---------------------------------------------------------------------------------------------
# config and the literal formula


def test_defaults_are_realmirror_values() -> None:
    cfg = GateConfig()
    assert cfg.delta1_m == 0.001 and cfg.delta2_m == 0.001
    assert cfg.position_jump_m == 0.10
    assert math.isclose(math.degrees(cfg.epsilon2_rad), 30.0, abs_tol=0.01)
    assert cfg.ik_deadband_rad == 1e-3
    with pytest.raises(ConfigError, match=r"gate\.recovery_frames"):
        config.replace(config.load(), gate__recovery_frames=0)


def test_paper_e_t_literal() -> None:
    cfg = GateConfig()
    z3, z2 = np.zeros(3), np.zeros(2)
    ok = paper_e_t(cfg, z3, np.array([0.002, 0, 0]), z2, z2 + 0.1, z2, z2 + 0.1)
    assert ok.e_t and ok.layer1 and ok.layer2 and ok.layer3 and ok.layer4
    still = paper_e_t(cfg, z3, np.array([0.0005, 0, 0]), z2, z2, z2, z2)
    assert not still.layer1 and not still.e_t
    jump = paper_e_t(cfg, z3, np.array([0.002, 0, 0]), z2, z2, z2, np.array([0.0, 0.6]))
    assert jump.layer1 and not jump.layer4 and not jump.e_t
    nan = paper_e_t(cfg, z3, np.array([0.002, 0, 0]), z2, np.array([np.nan, 0]), z2, z2)
    assert not nan.layer3 and not nan.e_t


# ---------------------------------------------------------------------------------------------
# jitter


def tremor(n: int, seed: int = 0) -> np.ndarray:
    """1.5 mm RMS physiological tremor: 8-9 Hz sinusoids on x and y plus 0.3 mm sensor noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * DT_NS * 1e-9
    out = np.zeros((n, 3))
    out[:, 0] = 0.0015 * np.sin(2 * np.pi * 9.0 * t)
    out[:, 1] = 0.0015 * np.sin(2 * np.pi * 8.3 * t + 1.0)
    return out + rng.normal(0.0, 0.0003, (n, 3))


def test_tremor_at_rest_barely_moves_the_target() -> None:
    n = 900
    jitter = tremor(n)
    in_rms = float(np.sqrt(np.mean(np.sum((jitter - jitter.mean(0)) ** 2, axis=1))))
    assert 1.4e-3 < in_rms < 1.7e-3
    out = robot_pos(drive(make_gate(), FakeArmIK(), samples_from(HOME + jitter)))[90:]
    out_rms = float(np.sqrt(np.mean(np.sum((out - out.mean(0)) ** 2, axis=1))))
    assert out_rms < 0.5e-3
    # Without the smoother, the deadbands alone do not stop a 1.5 mm tremor.
    cfg = GateConfig(smoothing="none")
    raw = robot_pos(drive(make_gate(cfg), FakeArmIK(), samples_from(HOME + jitter)))[90:]
    assert float(np.sqrt(np.mean(np.sum((raw - raw.mean(0)) ** 2, axis=1)))) > 1e-3


@pytest.mark.parametrize("smoothing", ["none", "kalman"])
def test_slow_drift_literal_swallows_it_fixed_gate_follows(smoothing: str) -> None:
    """Fix (a): 3 cm/s at 90 Hz is 0.33 mm per frame, under the 1 mm deadband."""
    cfg = GateConfig(smoothing=smoothing)
    n = 270
    t = np.arange(n) * DT_NS * 1e-9
    pos = HOME + np.outer(0.03 * t, [1.0, 0.0, 0.0])
    samples = samples_from(pos)
    phi0 = FakeArmIK.exact(HOME, IDENTITY)
    literal = literal_paper(cfg, samples, FakeArmIK(), phi0, ref="prev")
    assert np.allclose(literal, phi0)  # the robot never moves
    out = robot_pos(drive(make_gate(cfg), FakeArmIK(), samples))
    lag = np.linalg.norm(out[45:] - pos[45:], axis=1)
    assert float(lag.max()) < 2.5e-3  # bounded lag: deadband + filter
    assert out[-1, 0] - HOME[0] > 0.95 * (pos[-1, 0] - HOME[0])


def test_orientation_only_motion_is_followed() -> None:
    """Layer 1 on position alone would swallow a wrist rotating in place."""
    n = 180
    t = np.arange(n) * DT_NS * 1e-9
    quats = xyzw_from_rotvec(np.outer(0.5 * t, [0.0, 0.0, 1.0]))
    decisions = drive(make_gate(), FakeArmIK(), samples_from(np.tile(HOME, (n, 1)), quats))
    yaw = np.array([d.phi[5] for d in decisions])
    assert yaw[-1] > 0.9 * 0.5 * t[-1]
    assert float(np.max(np.abs(yaw[30:] - 0.5 * t[30:]))) < 0.03


# ---------------------------------------------------------------------------------------------
# jumps


def test_one_frame_spike_is_rejected_and_the_target_does_not_move() -> None:
    pos = np.tile(HOME, (60, 1))
    pos[30] = HOME + [0.3, 0.0, 0.0]
    decisions = drive(make_gate(), FakeArmIK(), samples_from(pos))
    assert decisions[30].reason == "position_jump" and not decisions[30].execute
    assert decisions[30].jump_pos_m == pytest.approx(0.3)
    assert decisions[30].jump_pos_pass is False
    out = robot_pos(decisions)
    assert float(np.max(np.linalg.norm(out - HOME, axis=1))) < 1e-9


def test_orientation_spike_is_rejected_by_layer_3() -> None:
    quats = np.tile(IDENTITY, (40, 1))
    quats[20] = xyzw_from_rotvec([0.0, 0.0, 1.5])
    decisions = drive(make_gate(), FakeArmIK(), samples_from(np.tile(HOME, (40, 1)), quats))
    assert decisions[20].reason == "theta_jump" and decisions[20].l3_pass is False
    assert all(np.allclose(d.phi, decisions[0].phi) for d in decisions)


def test_ik_branch_flip_is_rejected() -> None:
    n = 90
    t = np.arange(n) * DT_NS * 1e-9
    pos = HOME + np.outer(0.1 * t, [0.0, 1.0, 0.0])
    ik = FakeArmIK(flip_calls=[20])
    decisions = drive(make_gate(), ik, samples_from(pos))
    flips = [d for d in decisions if d.reason == "ik_jump"]
    assert len(flips) == 1 and flips[0].l4_pass is False and flips[0].l4_phi_jump_rad > 0.5
    phis = np.array([d.phi for d in decisions])
    assert float(np.max(np.abs(np.diff(phis, axis=0)))) < 0.05  # never a flip on the robot
    assert np.allclose(phis[:, 3:], 0.0)


def test_relocation_literal_jumps_or_freezes_fixed_gate_ramps() -> None:
    """Fix (b): the operator's tracked hand genuinely moves 0.3 m between two frames."""
    cfg = GateConfig()
    new = HOME + [0.3, 0.0, 0.0]
    pos = np.array([HOME] * 20 + [new] * 20 + [new + [0.0, 0.001 * k, 0.0] for k in range(200)])
    samples = samples_from(pos)
    phi0 = FakeArmIK.exact(HOME, IDENTITY)
    # As written (previous-frame references): frozen while the hand rests, then the robot
    # jumps 0.3 m in one frame as soon as it moves again.
    lit = np.array(
        [FakeArmIK.fk_pos_m(p) for p in literal_paper(cfg, samples, FakeArmIK(), phi0, "prev")]
    )
    assert max_step(lit) > 0.25
    # With last-executed references: rejected forever.
    lit_exec = literal_paper(cfg, samples, FakeArmIK(), phi0, "exec")
    assert np.allclose(lit_exec, phi0)
    decisions = drive(make_gate(cfg), FakeArmIK(), samples)
    first_exec = next(k for k, d in enumerate(decisions) if k >= 20 and d.execute)
    assert first_exec - 20 <= cfg.recovery_frames
    assert any(d.anchored for d in decisions[20 : first_exec + 1])
    out = robot_pos(decisions)
    ramp_step = cfg.recovery_speed_m_s * DT_NS * 1e-9
    assert max_step(out) <= ramp_step * 1.001
    assert float(np.linalg.norm(out[-1] - pos[-1])) < 3e-3


def test_ik_jump_is_re_solved_towards_an_interpolated_target() -> None:
    """Fix (c): a 4 cm input step (under the 10 cm jump layer) makes this solver jump
    branches; holding alone would freeze 4 cm short, re-solving in small steps gets there."""
    cfg = GateConfig(smoothing="none")
    target = HOME + [0.04, 0.0, 0.0]
    pos = np.array([HOME] * 10 + [target] * 80)
    samples = samples_from(pos)
    phi0 = FakeArmIK.exact(HOME, IDENTITY)
    lit = literal_paper(cfg, samples, FakeArmIK(max_step_m=0.02), phi0, "exec")
    assert np.allclose(lit, phi0)  # frozen 4 cm short, forever
    decisions = drive(make_gate(cfg), FakeArmIK(max_step_m=0.02), samples)
    assert decisions[10].reason == "ik_jump"
    phis = np.array([d.phi for d in decisions])
    assert np.allclose(phis[:, 3:], 0.0)  # the other branch never reached the robot
    assert float(np.linalg.norm(robot_pos(decisions)[-1] - target)) < 1e-6


def test_persistent_ik_jump_ramps_the_joints_instead_of_freezing() -> None:
    cfg = GateConfig()
    n = 200
    t = np.arange(n) * DT_NS * 1e-9
    pos = HOME + np.outer(0.05 * t, [0.0, 0.0, 1.0])
    samples = samples_from(pos)
    phi0 = FakeArmIK.exact(HOME, IDENTITY)
    lit = literal_paper(cfg, samples, FakeArmIK(flip_from=30), phi0, "exec")
    assert np.allclose(lit[-1], lit[29])  # frozen from the flip on
    decisions = drive(make_gate(cfg), FakeArmIK(flip_from=30), samples)
    phis = np.array([d.phi for d in decisions])
    limit = cfg.recovery_speed_rad_s * DT_NS * 1e-9
    rejects = [k for k, d in enumerate(decisions) if d.reason == "ik_jump"]
    assert len(rejects) == cfg.recovery_frames
    assert float(np.max(np.abs(np.diff(phis[:, 3:], axis=0)))) <= limit * 1.001
    assert np.allclose(phis[-1, 3:], FLIP[3:], atol=1e-6)
    assert float(np.linalg.norm(robot_pos(decisions)[-1] - pos[-1])) < 5e-3


# ---------------------------------------------------------------------------------------------
# bad input, stale input, engage


@pytest.mark.parametrize("where", ["pos", "quat", "theta", "phi", "inf", "zero_quat"])
def test_nan_never_passes(where: str) -> None:
    n = 40
    t = np.arange(n) * DT_NS * 1e-9
    samples = samples_from(HOME + np.outer(0.2 * t, [1.0, 0.0, 0.0]))
    k = 20
    s = samples[k]
    if where == "pos":
        samples[k] = s._replace(pos_m=np.array([np.nan, 0.0, 0.0]))
    elif where == "inf":
        samples[k] = s._replace(pos_m=np.array([np.inf, 0.0, 0.0]))
    elif where == "quat":
        samples[k] = s._replace(quat_xyzw=np.array([0.0, np.nan, 0.0, 1.0]))
    elif where == "zero_quat":
        samples[k] = s._replace(quat_xyzw=np.zeros(4))
    elif where == "theta":
        samples[k] = s._replace(theta=np.array([0.0, 0.0, 0.0, np.nan, 0.0]))

    class NanIK(FakeArmIK):
        def solve(self, q_warm: np.ndarray, targets: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
            phi = super().solve(q_warm, targets)
            if self.calls == 15:
                phi[2] = np.nan
            return phi

    decisions = drive(make_gate(), NanIK() if where == "phi" else FakeArmIK(), samples)
    for d in decisions:
        assert np.isfinite(d.phi).all()
    bad = [d for d in decisions if d.reason in ("not_finite", "ik_not_finite")]
    assert len(bad) == 1 and not bad[0].execute and bad[0].finite is False
    assert decisions[-1].execute  # and the stream carries on


def test_stale_input_holds_and_the_next_frame_does_not_jump() -> None:
    cfg = GateConfig()
    gate = make_gate(cfg)
    ticks: list[Sample | int] = list(samples_from(np.tile(HOME, (20, 1))))
    t_last = 20 * DT_NS
    ticks += [t_last + k * 10_000_000 for k in range(1, 31)]  # 300 ms of nothing at 100 Hz
    moved = HOME + [0.08, 0.0, 0.0]  # the hand moved 8 cm meanwhile
    t0 = t_last + 31 * 10_000_000
    ticks += [
        Sample(t0 + k * DT_NS, moved, IDENTITY, handle_theta(IDENTITY, [0, 0])) for k in range(120)
    ]
    decisions = drive(gate, FakeArmIK(), ticks)
    reasons = [d.reason for d in decisions[20:50]]
    assert "no_sample" in reasons and "stale" in reasons
    assert not any(d.execute for d in decisions[20:50])
    assert decisions[50].anchored
    out = robot_pos(decisions)
    assert max_step(out) <= cfg.recovery_speed_m_s * DT_NS * 1e-9 * 1.001
    assert float(np.linalg.norm(out[-1] - moved)) < 1e-3


def test_engage_anchors_at_the_robot_pose_and_ramps_to_the_hand() -> None:
    cfg = GateConfig()
    robot_home = HOME + [0.0, 0.0, -0.15]
    gate = make_gate(cfg, pos_m=robot_home)
    decisions = drive(gate, FakeArmIK(), samples_from(np.tile(HOME, (120, 1))))
    out = np.vstack([robot_home, robot_pos(decisions)])
    assert max_step(out) <= cfg.recovery_speed_m_s * DT_NS * 1e-9 * 1.001
    assert float(np.linalg.norm(out[-1] - HOME)) < 1e-3


def test_decision_record_is_json_ready() -> None:
    pos = np.tile(HOME, (5, 1))
    pos[3] = HOME + [0.5, 0, 0]
    for d in drive(make_gate(), FakeArmIK(), samples_from(pos)):
        rec = d.to_dict()
        json.dumps(rec, allow_nan=False)
        assert set(rec) >= {"execute", "reason", "l1_pass", "l2_pass", "l3_pass", "l4_pass"}
    assert rec["reason"] == "position_jump" or rec["reason"] in ("deadband", "executed")


def test_post_without_pre_holds() -> None:
    gate = make_gate()
    d = gate.post(DT_NS, np.zeros(N_PHI))
    assert d.reason == "no_pre" and not d.execute


def test_hot_path_does_not_grow_memory() -> None:
    gate = make_gate()
    ik = FakeArmIK()
    n = 2000
    jitter = tremor(n)
    samples = samples_from(HOME + jitter + np.outer(np.arange(n) * 1e-4, [1, 0, 0]))
    drive(gate, ik, samples[:1000])
    package = Path(mirrorlimb.__file__).parent  # what the test itself keeps does not count
    growth = kept_bytes(lambda: drive(gate, ik, samples[1000:2000]), package)
    assert growth < 4096, growth


# ---------------------------------------------------------------------------------------------
# hands


def straight_hand() -> np.ndarray:
    """(26, 3) an open hand: every finger a straight line from the wrist."""
    p = np.zeros((26, 3))  # wrist (joint 1) at the origin
    for f, base in enumerate((2, 6, 11, 16, 21)):
        direction = np.array([math.cos(0.2 * (f - 2)), math.sin(0.2 * (f - 2)), 0.0])
        for j in range(4 if f == 0 else 5):
            p[base + j] = 0.03 * (j + 1) * direction
    return p


def test_hand_theta_flexion_angles() -> None:
    p = straight_hand()
    th = hand_theta(p, IDENTITY)
    assert th.shape == (NUM_HAND_THETA,)
    assert np.allclose(th[:19], 0.0, atol=1e-9) and np.allclose(th[19:], 0.0)
    # Bend the index finger 90 degrees at the proximal joint (index 7): bones after it go -z.
    p[8:11] = p[7] + np.outer([1, 2, 3], [0.0, 0.0, -0.03])  # index finger: joints 6..10
    th = hand_theta(p, xyzw_from_rotvec([0.0, 0.0, 0.3]))
    index = th[3:7]  # wrist-meta-prox, meta-prox-inter, prox-inter-dist, inter-dist-tip
    assert index[1] == pytest.approx(math.pi / 2) and np.allclose(index[[0, 2, 3]], 0.0, atol=1e-9)
    assert np.allclose(th[19:], [0.0, 0.0, 0.3])
    p[9] = p[8]  # zero-length bone
    assert np.isnan(hand_theta(p, IDENTITY)).any()


def test_hand_gate_rejects_a_finger_glitch_and_ramps_after_engage() -> None:
    cfg = GateConfig()
    n_phi = 7
    gate = HandGate(cfg, NUM_HAND_THETA, n_phi, STALE_NS)
    gate.reset(np.zeros(NUM_HAND_THETA), np.zeros(n_phi))

    def retarget(theta: np.ndarray) -> np.ndarray:  # fake retargeting: the first 7 angles
        return np.asarray(theta[:n_phi]).copy()

    cmds, reasons = [], []
    for k in range(120):
        theta = np.full(NUM_HAND_THETA, 0.8)  # a closed hand, far from the robot's open hand
        if k == 60:
            theta[2] = 2.5  # one-frame tracking glitch
        pre = gate.pre((k + 1) * DT_NS, theta)
        d = gate.post((k + 1) * DT_NS, retarget(theta)) if pre.solve else pre.decision
        assert d is not None
        cmds.append(d.phi)
        reasons.append(d.reason)
    cmds_a = np.array(cmds)
    limit = cfg.recovery_speed_rad_s * DT_NS * 1e-9
    assert (
        float(np.max(np.abs(np.diff(np.vstack([np.zeros(n_phi), cmds_a]), axis=0))))
        <= limit * 1.001
    )
    assert reasons[60] == "theta_jump"
    assert np.allclose(cmds_a[-1], 0.8)
    assert "joint_ramp" in reasons


def test_gate_config_rejects_inconsistent_sizes() -> None:
    with pytest.raises(ValueError, match="n_phi"):
        ArmGate(GateConfig(), 0, 0, STALE_NS)
    gate = ArmGate(GateConfig(), 2, 3, STALE_NS)
    with pytest.raises(ValueError, match="reset phi"):
        gate.reset(HOME, IDENTITY, np.zeros(2), np.array([np.nan, 0.0, 0.0]))
    assert dataclasses.is_dataclass(GateConfig())


def test_without_smoothing_the_gate_is_the_paper_formula_with_accepted_references() -> None:
    """Fix (d) changes nothing when there is no smoother: same execute flags as E_t."""
    cfg = GateConfig(smoothing="none")
    rng = np.random.default_rng(3)
    speed = np.repeat(rng.uniform(0.0, 0.2, 30), 10)  # m/s, piecewise constant
    steps = rng.normal(size=(300, 3))
    steps *= (speed / RATE_HZ_IN / np.linalg.norm(steps, axis=1))[:, None]
    pos = HOME + np.cumsum(steps, axis=0)
    samples = samples_from(pos)
    gate = make_gate(cfg, pos_m=pos[0])
    decisions = drive(gate, FakeArmIK(), samples)
    phi0 = FakeArmIK.exact(pos[0], IDENTITY)
    lit = literal_paper(cfg, samples, FakeArmIK(), phi0, "exec")
    lit_exec = [True] + [not np.array_equal(lit[k], lit[k - 1]) for k in range(1, len(lit))]
    assert [d.execute for d in decisions][1:] == lit_exec[1:]
    assert 50 < sum(lit_exec) < 290  # both outcomes occur
