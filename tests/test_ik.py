"""Arm IK on the real G1 (with Dex3 hands) Pinocchio model: convergence, limits, Jacobians,
bad targets, posture, recovery. No timing assertions (timings live in benchmarks/ik.py)."""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from mirrorlimb.config import IkConfig
from mirrorlimb.control.ik import ArmIK, ArmTarget
from mirrorlimb.errors import RobotError
from mirrorlimb.geometry import multiply_xyzw, xyzw_from_matrix, xyzw_from_rotvec
from mirrorlimb.robots import load_robot
from mirrorlimb.robots.spec import ArmSpec
from support import kept_bytes


class Robot:
    """The pieces of the G1 model the tests use."""

    def __init__(self) -> None:
        r = load_robot("g1_dex")
        self.model: pin.Model = r.pin_model
        self.arms: list[ArmSpec] = list(r.arms)
        self.q_home = np.asarray(r.q_home_rad, dtype=np.float64)
        self.lo = np.asarray(self.model.lowerPositionLimit, dtype=np.float64)
        self.hi = np.asarray(self.model.upperPositionLimit, dtype=np.float64)
        self.idx = {
            a.name: np.array(
                [self.model.joints[self.model.getJointId(j)].idx_q for j in a.joint_names]
            )
            for a in self.arms
        }
        self.data = self.model.createData()

    def fk(self, q: np.ndarray, arm: str) -> ArmTarget:
        spec = next(a for a in self.arms if a.name == arm)
        pin.framesForwardKinematics(self.model, self.data, q)
        T = self.data.oMf[self.model.getFrameId(spec.ee_frame)]
        return ArmTarget(np.array(T.translation), xyzw_from_matrix(np.array(T.rotation)))

    def random_q(self, rng: np.random.Generator, margin: float = 0.05) -> np.ndarray:
        q = self.q_home.copy()
        for i in self.idx.values():
            span = self.hi[i] - self.lo[i]
            q[i] = rng.uniform(self.lo[i] + margin * span, self.hi[i] - margin * span)
        return q


@pytest.fixture(scope="module")
def robot() -> Robot:
    return Robot()


@pytest.fixture(scope="module")
def ik(robot: Robot) -> ArmIK:
    return ArmIK(robot.model, robot.arms, IkConfig())


def smooth_walk(robot: Robot, n: int, seed: int) -> list[np.ndarray]:
    """Seeded smooth joint trajectory (about 0.5 rad/s at 100 Hz) inside the limits."""
    rng = np.random.default_rng(seed)
    q = robot.q_home.copy()
    vel = {k: np.zeros(len(i)) for k, i in robot.idx.items()}
    out = []
    for _ in range(n):
        for k, i in robot.idx.items():
            span = robot.hi[i] - robot.lo[i]
            lo, hi = robot.lo[i] + 0.05 * span, robot.hi[i] - 0.05 * span
            vel[k] = 0.97 * vel[k] + 0.03 * rng.normal(0.0, 1.5, len(i))
            nxt = q[i] + 0.01 * vel[k]
            vel[k][(nxt < lo) | (nxt > hi)] *= -1.0
            q[i] = np.clip(nxt, lo, hi)
        out.append(q.copy())
    return out


def within_limits(robot: Robot, q: np.ndarray) -> bool:
    return bool(np.all(q >= robot.lo) and np.all(q <= robot.hi))


# ------------------------------------------------------------------------------ convergence


def test_warm_started_sequence_converges(robot: Robot) -> None:
    ik = ArmIK(robot.model, robot.arms, IkConfig())
    q = robot.q_home.copy()
    converged = total = 0
    for q_t in smooth_walk(robot, 300, seed=3):
        targets = {a.name: robot.fk(q_t, a.name) for a in robot.arms}
        res = ik.solve(q, targets)
        q = res.q_rad
        assert within_limits(robot, q)
        for name, sol in res.arms.items():
            total += 1
            converged += sol.converged
            # the reported residual is the true one at the returned q
            got = robot.fk(q, name)
            assert sol.pos_err_m == pytest.approx(
                float(np.linalg.norm(got.pos_m - targets[name].pos_m)), abs=1e-9
            )
            if sol.converged:
                assert sol.pos_err_m <= ik.cfg.tolerance_m
                assert sol.rot_err_rad <= ik.cfg.tolerance_rad
    assert total == 600
    assert converged / total >= 0.99


def test_fk_round_trip(robot: Robot, ik: ArmIK) -> None:
    q = robot.random_q(np.random.default_rng(5))
    for a in robot.arms:
        pos, quat = ik.fk(q, a.name)
        ref = robot.fk(q, a.name)
        np.testing.assert_allclose(pos, ref.pos_m, atol=1e-12)
        assert abs(float(np.dot(quat, ref.quat_xyzw))) == pytest.approx(1.0, abs=1e-12)


def test_relocations_recover_with_restarts(robot: Robot) -> None:
    """Fresh random reachable poses from a warm start elsewhere: restarts find them."""
    rng = np.random.default_rng(11)
    ik = ArmIK(robot.model, robot.arms, IkConfig())
    q = robot.q_home.copy()
    ok = 0
    n = 12
    for _ in range(n):
        q_t = robot.random_q(rng)
        targets = {a.name: robot.fk(q_t, a.name) for a in robot.arms}
        # the target then holds still; allow the restart budget to spread over a few ticks
        for _tick in range(3):
            res = ik.solve(q, targets)
            q = res.q_rad
            if all(s.converged for s in res.arms.values()):
                break
        ok += all(s.converged for s in res.arms.values())
        assert within_limits(robot, q)
    assert ok == n


def test_target_at_a_joint_limit_converges_exactly_at_the_limit(robot: Robot) -> None:
    """The solution needs the elbow at its upper limit; the step must not stall there."""
    ik = ArmIK(robot.model, robot.arms, IkConfig(restarts=0))
    i = robot.idx["right"]
    q_t = robot.q_home.copy()
    q_t[i] = [0.3, -0.4, 0.2, robot.hi[i[3]], 0.3, -0.2, 0.1]
    target = robot.fk(q_t, "right")
    q = q_t.copy()
    q[i] += [0.15, 0.1, -0.1, -0.3, 0.1, 0.1, -0.1]
    for _ in range(5):
        res = ik.solve(q, {"right": target})
        q = res.q_rad
    assert res.arms["right"].converged
    assert q[i[3]] <= robot.hi[i[3]]
    assert q[i[3]] == pytest.approx(robot.hi[i[3]], abs=1e-3)


# ------------------------------------------------------------------------------ limits


def test_joint_limits_always_respected(robot: Robot) -> None:
    rng = np.random.default_rng(7)
    ik = ArmIK(robot.model, robot.arms, IkConfig())
    q = robot.q_home.copy()
    for k in range(40):
        targets = {}
        for a in robot.arms:
            # targets from configurations well beyond the limits, plus far away points
            q_t = robot.q_home.copy()
            i = robot.idx[a.name]
            span = robot.hi[i] - robot.lo[i]
            q_t[i] = rng.uniform(robot.lo[i] - 0.5 * span, robot.hi[i] + 0.5 * span)
            t = robot.fk(q_t, a.name)
            if k % 5 == 0:
                t = ArmTarget(t.pos_m + rng.normal(0.0, 0.5, 3), t.quat_xyzw)
            targets[a.name] = t
        res = ik.solve(q, targets)
        q = res.q_rad
        assert np.all(np.isfinite(q))
        assert within_limits(robot, q)


def test_warm_start_outside_limits_is_clipped(robot: Robot, ik: ArmIK) -> None:
    q = robot.q_home.copy()
    i = robot.idx["left"]
    q[i] = robot.hi[i] + 1.0
    res = ik.solve(q, {"left": robot.fk(robot.q_home, "left")})
    assert within_limits(robot, res.q_rad)


# ------------------------------------------------------------------------------ Jacobian


@pytest.mark.parametrize("arm", ["left", "right"])
def test_error_jacobian_matches_finite_differences(robot: Robot, ik: ArmIK, arm: str) -> None:
    rng = np.random.default_rng(13)
    i = robot.idx[arm]
    for _ in range(5):
        q = robot.random_q(rng, margin=0.1)
        base = robot.fk(robot.random_q(rng, margin=0.1), arm)
        # keep the rotation error below pi so log3 is smooth
        cur = robot.fk(q, arm)
        rot = xyzw_from_rotvec(rng.normal(0.0, 0.4, 3))
        target = ArmTarget(base.pos_m, multiply_xyzw(rot, cur.quat_xyzw))
        e, J = ik.error_and_jacobian(q, arm, target)
        assert e.shape == (6,) and J.shape == (6, len(i))
        J_fd = np.zeros_like(J)
        h = 1e-6
        for c in range(len(i)):
            qp, qm = q.copy(), q.copy()
            qp[i[c]] += h
            qm[i[c]] -= h
            J_fd[:, c] = (
                ik.error_and_jacobian(qp, arm, target)[0]
                - ik.error_and_jacobian(qm, arm, target)[0]
            ) / (2 * h)
        np.testing.assert_allclose(J, J_fd, atol=1e-6)
        # the error itself: position difference and the rotation angle
        got = robot.fk(q, arm)
        np.testing.assert_allclose(e[:3], got.pos_m - target.pos_m, atol=1e-12)


def test_error_and_jacobian_refuses_wrong_shapes(robot: Robot, ik: ArmIK) -> None:
    home = robot.fk(robot.q_home, "left")
    target = ArmTarget(home.pos_m, home.quat_xyzw)
    with pytest.raises(RobotError, match="need q"):
        ik.error_and_jacobian(robot.q_home[:-1], "left", target)
    with pytest.raises(RobotError, match="need q"):
        ik.error_and_jacobian(robot.q_home, "left", ArmTarget(home.pos_m[:2], home.quat_xyzw))
    with pytest.raises(RobotError, match="unknown arm"):
        ik.error_and_jacobian(robot.q_home, "middle", target)
    e, _ = ik.error_and_jacobian(robot.q_home, "left", target)
    assert float(np.abs(e).max()) < 1e-9


# ------------------------------------------------------------------------------ bad targets


def test_unreachable_target_is_best_effort(robot: Robot) -> None:
    ik = ArmIK(robot.model, robot.arms, IkConfig())
    home = robot.fk(robot.q_home, "right")
    far = ArmTarget(home.pos_m + np.array([2.0, -1.0, 0.5]), home.quat_xyzw)
    d0 = float(np.linalg.norm(home.pos_m - far.pos_m))
    q = robot.q_home.copy()
    for _ in range(3):
        res = ik.solve(q, {"right": far})
        q = res.q_rad
        sol = res.arms["right"]
        assert not sol.converged
        assert np.all(np.isfinite(q))
        assert within_limits(robot, q)
        assert math.isfinite(sol.pos_err_m) and sol.pos_err_m > 1.0
        # beyond the arm's reach: no restarts are spent on it
        assert sol.iterations <= ik.cfg.max_iterations
        assert not sol.restarted
    # best effort: the wrist got closer to the target than it started
    assert sol.pos_err_m < d0 - 0.05
    assert sol.pos_err_m == pytest.approx(
        float(np.linalg.norm(robot.fk(q, "right").pos_m - far.pos_m)), abs=1e-9
    )


@pytest.mark.parametrize(
    "pos, quat",
    [
        ([math.nan, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
        ([0.3, 0.1, 0.2], [math.inf, 0.0, 0.0, 1.0]),
        ([0.3, -math.inf, 0.2], [0.0, 0.0, 0.0, 1.0]),
        ([0.3, 0.1, 0.2], [0.0, 0.0, 0.0, 0.0]),
        ([0.3, 0.1], [0.0, 0.0, 0.0, 1.0]),
    ],
)
def test_bad_target_holds_the_arm(
    robot: Robot, ik: ArmIK, pos: list[float], quat: list[float]
) -> None:
    q = robot.random_q(np.random.default_rng(17))
    good = robot.fk(robot.q_home, "left")
    bad = ArmTarget(np.array(pos), np.array(quat))
    res = ik.solve(q, {"right": bad, "left": good})
    assert np.all(np.isfinite(res.q_rad))
    sol = res.arms["right"]
    assert sol.held and not sol.converged
    np.testing.assert_array_equal(res.q_rad[robot.idx["right"]], q[robot.idx["right"]])
    # the other arm is solved as usual
    assert res.arms["left"].converged and not res.arms["left"].held


def test_nan_warm_start_gives_finite_output(robot: Robot, ik: ArmIK) -> None:
    q = robot.q_home.copy()
    q[robot.idx["left"][2]] = math.nan
    res = ik.solve(q, {"left": robot.fk(robot.q_home, "left"), "right": None})
    assert np.all(np.isfinite(res.q_rad))
    assert res.arms["left"].converged
    assert "right" not in res.arms


def test_wrong_inputs_raise(robot: Robot, ik: ArmIK) -> None:
    with pytest.raises(RobotError, match="shape"):
        ik.solve(np.zeros(3), {})
    with pytest.raises(RobotError, match="unknown arm"):
        ik.solve(robot.q_home, {"middle": robot.fk(robot.q_home, "left")})
    bad_arm = replace(robot.arms[0], ee_frame="no_such_frame")
    with pytest.raises(RobotError, match="no_such_frame"):
        ArmIK(robot.model, [bad_arm], IkConfig())
    with pytest.raises(RobotError, match="shares joints"):
        ArmIK(robot.model, [robot.arms[0], replace(robot.arms[0], name="right")], IkConfig())


# ------------------------------------------------------------------------------ modes


def test_position_only_ignores_orientation(robot: Robot) -> None:
    ik = ArmIK(robot.model, robot.arms, IkConfig(orientation_weight=0.0))
    rng = np.random.default_rng(19)
    q_t = robot.random_q(rng, margin=0.15)
    pos = robot.fk(q_t, "right").pos_m
    outs = []
    for k in range(3):
        quat = xyzw_from_rotvec(rng.normal(0.0, 1.0, 3)) if k else np.array([0, 0, 0, 1.0])
        q = robot.q_home.copy()
        for _ in range(3):
            res = ik.solve(q, {"right": ArmTarget(pos, quat)})
            q = res.q_rad
        assert res.arms["right"].converged
        assert res.arms["right"].pos_err_m <= ik.cfg.tolerance_m
        outs.append(q)
    # the orientation asked for makes no difference at all
    np.testing.assert_array_equal(outs[0], outs[1])
    np.testing.assert_array_equal(outs[0], outs[2])


def test_both_arms_in_one_call_are_independent(robot: Robot) -> None:
    q_t = robot.random_q(np.random.default_rng(23), margin=0.1)
    q0 = robot.q_home.copy()
    tl, tr = robot.fk(q_t, "left"), robot.fk(q_t, "right")
    both = ArmIK(robot.model, robot.arms, IkConfig()).solve(q0, {"left": tl, "right": tr})
    only_l = ArmIK(robot.model, robot.arms, IkConfig()).solve(q0, {"left": tl})
    only_r = ArmIK(robot.model, robot.arms, IkConfig()).solve(q0, {"right": tr, "left": None})
    il, ir = robot.idx["left"], robot.idx["right"]
    np.testing.assert_allclose(both.q_rad[il], only_l.q_rad[il], atol=1e-12)
    np.testing.assert_allclose(both.q_rad[ir], only_r.q_rad[ir], atol=1e-12)
    # an untargeted arm (and every non-arm joint) is passed through untouched
    np.testing.assert_array_equal(only_l.q_rad[ir], q0[ir])
    other = np.setdiff1d(np.arange(robot.model.nq), np.concatenate([il, ir]))
    np.testing.assert_array_equal(both.q_rad[other], q0[other])
    assert set(only_l.arms) == {"left"}


def test_posture_term_returns_the_elbow_to_rest(robot: Robot) -> None:
    """Target = FK(rest). Start on the self-motion manifold away from rest: the null-space
    term walks the redundant joint back to rest while the wrist stays on target."""
    spec = next(a for a in robot.arms if a.name == "left")
    i = robot.idx["left"]
    target = robot.fk(robot.q_home, "left")
    rest = np.clip(spec.rest_q_rad, robot.lo[i], robot.hi[i])
    # reach the same pose with another elbow: no posture pull, from a perturbed start
    free = ArmIK(robot.model, robot.arms, IkConfig(posture_weight=0.0, restarts=0))
    q = robot.q_home.copy()
    q[i] += np.array([0.4, 0.3, -0.5, 0.2, 0.3, -0.3, 0.2])
    for _ in range(10):
        q = free.solve(q, {"left": target}).q_rad
    away = float(np.linalg.norm(q[i] - rest))
    assert away > 0.1
    ik = ArmIK(robot.model, robot.arms, IkConfig(posture_weight=0.1))
    for _ in range(200):
        res = ik.solve(q, {"left": target})
        q = res.q_rad
        assert res.arms["left"].pos_err_m < 2e-3
    assert res.arms["left"].converged
    assert float(np.linalg.norm(q[i] - rest)) < 0.05 * away


# ------------------------------------------------------------------------------ hot path


def test_solve_does_not_grow_memory(robot: Robot) -> None:
    ik = ArmIK(robot.model, robot.arms, IkConfig())
    walk = smooth_walk(robot, 1200, seed=29)
    targets = [{a.name: robot.fk(q_t, a.name) for a in robot.arms} for q_t in walk]
    q = robot.q_home.copy()
    for t in targets[:200]:
        q = ik.solve(q, t).q_rad

    def walk_on() -> None:
        q_k = q
        for t in targets[200:]:
            q_k = ik.solve(q_k, t).q_rad

    growth = kept_bytes(walk_on)
    assert growth < 20_000, growth


# ------------------------------------------------------------------------------ CasADi FK


def test_casadi_fk_matches_pinocchio(robot: Robot) -> None:
    pytest.importorskip("casadi")
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        from _peers_ik import CasadiIpoptIK
    finally:
        sys.path.pop(0)
    peer = CasadiIpoptIK(robot.model, robot.arms, robot.q_home)
    rng = np.random.default_rng(31)
    for _ in range(10):
        q = robot.random_q(rng, margin=0.0)
        for k, a in enumerate(robot.arms):
            pin.framesForwardKinematics(robot.model, robot.data, q)
            T_pin = robot.data.oMf[robot.model.getFrameId(a.ee_frame)].homogeneous
            T_ca = peer.fk(k, q[robot.idx[a.name]])
            np.testing.assert_allclose(T_ca, T_pin, atol=1e-10)
