"""The compiled retargeting kernel against Pinocchio: kinematics, Jacobians and the solve."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pinocchio as pin
import pytest

from mirrorlimb.config import IkConfig, RetargetConfig
from mirrorlimb.control import kernels as kernel
from mirrorlimb.control.ik import ArmIK
from mirrorlimb.control.retarget import DexRetargeter
from mirrorlimb.errors import RobotError
from mirrorlimb.robots import Robot

SIDES = ("left", "right")


def pin_tips(model: pin.Model, q: np.ndarray, fids: tuple[int, ...]) -> tuple[np.ndarray, ...]:
    """Tip positions (k, 3) and the kernel's Jacobian layout (6k, n), computed by Pinocchio."""
    data = model.createData()
    pin.computeJointJacobians(model, data, q)
    pos = np.array([pin.updateFramePlacement(model, data, f).translation for f in fids])
    J = [pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED) for f in fids]
    jac = np.vstack([j[:3] for j in J] + [j[3:] for j in J])
    return pos, jac


def random_q(model: pin.Model, rng: np.random.Generator) -> np.ndarray:
    lo = np.maximum(model.lowerPositionLimit, -3.0)
    hi = np.minimum(model.upperPositionLimit, 3.0)
    return rng.uniform(lo, hi)


def check_against_pinocchio(model: pin.Model, fids: tuple[int, ...], seed: int) -> None:
    chain, topo, tips = kernel.chain_from_model(model, fids)
    rng = np.random.default_rng(seed)
    for _ in range(25):
        q = random_q(model, rng)
        pos, jac = kernel.kinematics(q, chain, topo, tips)
        pos_ref, jac_ref = pin_tips(model, q, fids)
        np.testing.assert_allclose(pos, pos_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(jac, jac_ref, rtol=0, atol=1e-12)


@pytest.mark.parametrize("side", SIDES)
def test_dex3_kinematics_equal_pinocchio(g1: Robot, side: str) -> None:
    hand = g1.hand(side)
    assert hand is not None
    rt = DexRetargeter(g1.pin_model, hand, RetargetConfig())
    check_against_pinocchio(rt._m, rt._tip_fids, seed=1)


def test_whole_arm_chain_equals_pinocchio(g1: Robot) -> None:
    """Long chains with rotated placements: the G1's reduced model, tips at the wrists."""
    model = g1.pin_model
    fids = tuple(int(model.getFrameId(a.ee_frame)) for a in g1.arms)
    check_against_pinocchio(model, fids, seed=2)


def test_unaligned_and_prismatic_joints_equal_pinocchio() -> None:
    rng = np.random.default_rng(3)
    model = pin.Model()

    def placement() -> pin.SE3:
        return pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(scale=0.05, size=3))

    joints = [
        pin.JointModelRevoluteUnaligned(*rng.normal(size=3)),
        pin.JointModelPrismaticUnaligned(*rng.normal(size=3)),
        pin.JointModelPX(),
        pin.JointModelRY(),
        pin.JointModelRevoluteUnaligned(*rng.normal(size=3)),
    ]
    parent = 0
    for k, jm in enumerate(joints):
        parent = model.addJoint(parent, jm, placement(), f"j{k}")
        model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
    # a branch off the second joint, so two tips share part of their chain
    side = model.addJoint(2, pin.JointModelRZ(), placement(), "side")
    model.lowerPositionLimit[:] = -1.0
    model.upperPositionLimit[:] = 1.0
    f_end = model.addFrame(pin.Frame("end", parent, 0, placement(), pin.FrameType.OP_FRAME))
    f_side = model.addFrame(pin.Frame("side_tip", side, 0, placement(), pin.FrameType.OP_FRAME))
    check_against_pinocchio(model, (f_end, f_side), seed=4)


def test_unsupported_joint_and_tip_on_the_world_are_refused() -> None:
    model = pin.Model()
    j = model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    f = model.addFrame(pin.Frame("tip", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(RobotError, match="JointModelSpherical"):
        kernel.chain_from_model(model, (f,))
    model = pin.Model()
    model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), "hinge")
    f = model.addFrame(pin.Frame("fixed", 0, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(RobotError, match="not moved by any joint"):
        kernel.chain_from_model(model, (f,))


def hand_tables(
    g1: Robot, side: str
) -> tuple[pin.Model, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A Dex3 hand's sub-model, its kernel tables and its joint limits."""
    hand = g1.hand(side)
    assert hand is not None
    rt = DexRetargeter(g1.pin_model, hand, RetargetConfig())
    chain, topo, tips = kernel.chain_from_model(rt._m, rt._tip_fids)
    lo = np.array(rt._m.lowerPositionLimit)
    hi = np.array(rt._m.upperPositionLimit)
    return rt._m, chain, topo, tips, lo, hi


@pytest.mark.parametrize("side", SIDES)
def test_solve_reaches_reachable_tips_within_limits(g1: Robot, side: str) -> None:
    model, chain, topo, tips, lo, hi = hand_tables(g1, side)
    rng = np.random.default_rng(5)
    err = np.zeros(9)
    W, b = np.eye(9), np.zeros(9)
    worst = []
    for _ in range(20):
        q_goal = random_q(model, rng)
        targets, _ = kernel.kinematics(q_goal, chain, topo, tips)
        q = np.clip(q_goal + rng.normal(scale=0.1, size=q_goal.size), lo, hi)  # local
        cost, iters = kernel.solve(
            q, lo, hi, targets, W, b, 0.0, chain, topo, tips, 50, 1e-4, 1e-9, err
        )
        assert np.all(q >= lo) and np.all(q <= hi)
        assert 0 < iters <= 50
        reached, _ = kernel.kinematics(q, chain, topo, tips)
        # the error it reports is the pose it returns, and it is small
        np.testing.assert_allclose(err, (reached - targets).reshape(9), atol=1e-15)
        assert cost == pytest.approx(0.5 * float(err @ err), abs=1e-18)
        worst.append(float(np.abs(err).max()))
    # the stopping rules are relative (a stalled decrease ends the solve): near a singular
    # finger that can leave a fraction of a millimetre
    assert max(worst) < 5e-4
    assert float(np.median(worst)) < 5e-5


def test_solve_stays_in_limits_when_targets_are_beyond_them(g1: Robot) -> None:
    _, chain, topo, tips, lo, hi = hand_tables(g1, "left")
    # the tips of a pose 0.5 rad past every upper limit: the answer is at the limits
    targets, _ = kernel.kinematics(hi + 0.5, chain, topo, tips)
    q = 0.5 * (lo + hi)
    err = np.zeros(9)
    cost0 = 0.5 * float(np.sum((kernel.kinematics(q, chain, topo, tips)[0] - targets) ** 2))
    cost, _ = kernel.solve(
        q, lo, hi, targets, np.eye(9), np.zeros(9), 0.0, chain, topo, tips, 30, 1e-4, 1e-6, err
    )
    assert np.all(q >= lo) and np.all(q <= hi)
    assert cost < 0.5 * cost0
    assert int(np.sum(np.isclose(q, hi) | np.isclose(q, lo))) >= 1


def test_solve_without_iterations_only_measures(g1: Robot) -> None:
    _, chain, topo, tips, lo, hi = hand_tables(g1, "right")
    q = 0.5 * (lo + hi)
    q0 = q.copy()
    targets = np.zeros((3, 3))
    err = np.zeros(9)
    cost, iters = kernel.solve(
        q, lo, hi, targets, np.eye(9), np.zeros(9), 0.25, chain, topo, tips, 0, 1e-4, 1e-6, err
    )
    pos, _ = kernel.kinematics(q0, chain, topo, tips)
    assert iters == 0
    np.testing.assert_array_equal(q, q0)
    np.testing.assert_allclose(err, pos.reshape(9), atol=1e-15)
    assert cost == pytest.approx(0.25 + 0.5 * float(pos.reshape(9) @ pos.reshape(9)))


def rotations_to_test(rng: np.random.Generator) -> list[np.ndarray]:
    """Random rotations, and angles near 0 and near pi where log3 needs care."""
    out = [pin.exp3(rng.normal(size=3)) for _ in range(50)]
    for angle in (0.0, 1e-9, 1e-5, 1e-3, np.pi - 1e-2, np.pi - 1e-5, np.pi - 1e-9, np.pi):
        for _ in range(5):
            axis = rng.normal(size=3)
            out.append(pin.exp3(angle * axis / np.linalg.norm(axis)))
    return out


def test_log3_and_jlog3_equal_pinocchio() -> None:
    rng = np.random.default_rng(6)
    for R in rotations_to_test(rng):
        r = np.zeros(3)
        th = kernel._log3(R, r)
        r_ref = pin.log3(R)
        assert th == pytest.approx(np.linalg.norm(r_ref), abs=1e-9)
        if th < np.pi - 1e-6:
            np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-9)
        else:  # at pi, r and -r are the same rotation
            assert min(np.abs(r - r_ref).max(), np.abs(r + r_ref).max()) < 1e-6
        # whatever the branch, exp(r) gives R back
        np.testing.assert_allclose(pin.exp3(r), R, rtol=0, atol=1e-9)
        J = np.zeros((3, 3))
        kernel._jlog3(th, r, J)
        if th < np.pi - 1e-3:  # Jlog3 is singular at pi
            np.testing.assert_allclose(J, pin.Jlog3(R), rtol=0, atol=1e-8)


def test_ik_step_keeps_limits_and_reduces_the_error(g1: Robot) -> None:
    """The compiled descent on the real arm: within limits, error down, q only on the arm."""
    ik = ArmIK(g1.pin_model, g1.arms, IkConfig())
    arm = ik._arms["left"]
    rng = np.random.default_rng(7)
    model = g1.pin_model
    for _ in range(10):
        q = np.clip(pin.neutral(model), model.lowerPositionLimit, model.upperPositionLimit)
        q_goal = q.copy()
        q_goal[arm.q_idx] = rng.uniform(arm.lo, arm.hi)
        data = model.createData()
        pin.framesForwardKinematics(model, data, q_goal)
        T = data.oMf[arm.frame_id]
        arm.p_t[:] = T.translation
        arm.R_t[:] = T.rotation
        q[arm.q_idx] = np.clip(
            q_goal[arm.q_idx] + rng.normal(scale=0.2, size=arm.n), arm.lo, arm.hi
        )
        before = q.copy()
        e0 = np.zeros(6)
        cost0 = kernel.pose_error(
            q, arm.p_t, arm.R_t, arm.chain, arm.topo, arm.tips, 0.3, e0, arm.A, ik._rot, ik._pos
        )[0]
        _, cost, _, _, steps = ik._descend(arm, q, 20)
        others = np.setdiff1d(np.arange(model.nq), arm.q_idx)
        np.testing.assert_array_equal(q[others], before[others])
        assert np.all(q[arm.q_idx] >= arm.lo) and np.all(q[arm.q_idx] <= arm.hi)
        assert cost < cost0 and steps >= 1


def test_kernels_work_without_a_writable_cache() -> None:
    """No cache location at all (numba would refuse cache=True): compiled per process instead."""
    code = (
        "import logging, numpy as np\n"
        "logging.basicConfig(level=logging.INFO)\n"
        "from numba.core import caching\n"
        "caching.CacheImpl._locator_classes = []\n"
        "from mirrorlimb.control import kernels\n"
        "r = np.zeros(3)\n"
        "th = kernels._log3(np.eye(3), r)\n"
        "assert th == 0.0 and not r.any()\n"
        "print('ok')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
    assert "numba cache unavailable" in out.stderr
