"""Frame conventions: named cases and property tests over random rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mirrorlimb.geometry import (
    matrix_from_xyzw,
    multiply_xyzw,
    normalize_xyzw,
    xyzw_from_matrix,
    xyzw_from_rotvec,
)
from mirrorlimb.wire import frames

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = (
    arrays(np.float64, 4, elements=finite)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(normalize_xyzw)
)
points = arrays(np.float64, 3, elements=st.floats(-10, 10, allow_nan=False))

M = frames.R_ROBOT_FROM_WEBXR
N = frames.T_ROBOT_FROM_UNITY


def test_matrices_are_orthogonal_with_expected_handedness() -> None:
    np.testing.assert_allclose(M @ M.T, np.eye(3))
    np.testing.assert_allclose(N @ N.T, np.eye(3))
    assert np.linalg.det(M) == pytest.approx(1.0)
    assert np.linalg.det(N) == pytest.approx(-1.0)


@pytest.mark.parametrize(
    ("p_webxr", "p_robot"),
    [
        ((0, 0, -1), (1, 0, 0)),  # forward
        ((0, 1, 0), (0, 0, 1)),  # up
        ((1, 0, 0), (0, -1, 0)),  # right
        ((-1, 0, 0), (0, 1, 0)),  # left
    ],
)
def test_webxr_named_directions(p_webxr: tuple[int, ...], p_robot: tuple[int, ...]) -> None:
    np.testing.assert_allclose(frames.webxr_to_robot_position(np.array(p_webxr)), p_robot)


@pytest.mark.parametrize(
    ("p_unity", "p_robot"),
    [((0, 0, 1), (1, 0, 0)), ((1, 0, 0), (0, -1, 0)), ((0, 1, 0), (0, 0, 1))],
)
def test_unity_named_directions(p_unity: tuple[int, ...], p_robot: tuple[int, ...]) -> None:
    np.testing.assert_allclose(frames.unity_to_robot_position(np.array(p_unity)), p_robot)


def test_level_controller_pointing_forward_is_identity() -> None:
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    np.testing.assert_allclose(frames.webxr_to_robot_quat(identity), identity)
    np.testing.assert_allclose(frames.unity_to_robot_quat(identity), identity)


def test_webxr_yaw_left_is_robot_yaw_left() -> None:
    # Turning left in WebXR is +90 deg about +Y (Y up); in the robot frame +90 deg about +Z.
    q_xr = xyzw_from_rotvec(np.array([0.0, np.pi / 2, 0.0]))
    q_robot = frames.webxr_to_robot_quat(q_xr)
    np.testing.assert_allclose(
        q_robot, xyzw_from_rotvec(np.array([0.0, 0.0, np.pi / 2])), atol=1e-12
    )
    # and the controller's pointing direction (-Z in WebXR) becomes robot +Y (left)
    forward = matrix_from_xyzw(q_robot) @ np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(forward, [0.0, 1.0, 0.0], atol=1e-12)


def test_unity_pitch_down_is_robot_pitch_down() -> None:
    # In Unity (left-handed) a positive rotation about +X pitches the nose (+Z) down (-Y).
    q_u = xyzw_from_rotvec(np.array([np.pi / 2, 0.0, 0.0]))
    nose_u = matrix_from_xyzw(q_u) @ np.array([0.0, 0.0, 1.0])
    # Unity's rotation matrices act on left-handed coordinates the same way numerically.
    np.testing.assert_allclose(nose_u, [0.0, -1.0, 0.0], atol=1e-12)
    q_r = frames.unity_to_robot_quat(q_u)
    nose_r = matrix_from_xyzw(q_r) @ np.array([1.0, 0.0, 0.0])
    np.testing.assert_allclose(nose_r, [0.0, 0.0, -1.0], atol=1e-12)


def test_facts_quaternion_component_maps() -> None:
    q = np.array([0.1, 0.2, 0.3, 0.9])
    x, y, z, w = q
    np.testing.assert_allclose(frames.webxr_to_robot_quat(q), [-z, -x, y, w])
    np.testing.assert_allclose(frames.unity_to_robot_quat(q), [-z, x, -y, w])


@settings(max_examples=200, deadline=None)
@given(quats)
def test_webxr_quat_is_conjugation(q: np.ndarray) -> None:
    q2 = frames.webxr_to_robot_quat(q)
    np.testing.assert_allclose(matrix_from_xyzw(q2), M @ matrix_from_xyzw(q) @ M.T, atol=1e-12)
    assert np.linalg.norm(q2) == pytest.approx(1.0)


@settings(max_examples=200, deadline=None)
@given(quats)
def test_unity_quat_is_conjugation(q: np.ndarray) -> None:
    q2 = frames.unity_to_robot_quat(q)
    R2 = matrix_from_xyzw(q2)
    np.testing.assert_allclose(R2, N @ matrix_from_xyzw(q) @ N.T, atol=1e-12)
    assert np.linalg.det(R2) == pytest.approx(1.0)
    assert np.linalg.norm(q2) == pytest.approx(1.0)


@settings(max_examples=100, deadline=None)
@given(points, quats)
def test_round_trips(p: np.ndarray, q: np.ndarray) -> None:
    np.testing.assert_allclose(frames.robot_to_webxr_position(frames.webxr_to_robot_position(p)), p)
    np.testing.assert_allclose(frames.robot_to_webxr_quat(frames.webxr_to_robot_quat(q)), q)
    np.testing.assert_allclose(frames.robot_to_unity_position(frames.unity_to_robot_position(p)), p)
    np.testing.assert_allclose(frames.robot_to_unity_quat(frames.unity_to_robot_quat(q)), q)


@settings(max_examples=100, deadline=None)
@given(points, quats, points)
def test_pose_transform_commutes(p: np.ndarray, q: np.ndarray, v: np.ndarray) -> None:
    # A point v in a body's local frame lands at the same robot point either way.
    for to_p, to_q, T in (
        (frames.webxr_to_robot_position, frames.webxr_to_robot_quat, M),
        (frames.unity_to_robot_position, frames.unity_to_robot_quat, N),
    ):
        world_in = p + matrix_from_xyzw(q) @ v
        expected = T @ world_in
        got = to_p(p) + matrix_from_xyzw(to_q(q)) @ (T @ v)
        np.testing.assert_allclose(got, expected, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(quats, quats)
def test_conversion_is_a_homomorphism(a: np.ndarray, b: np.ndarray) -> None:
    ab = frames.webxr_to_robot_quat(multiply_xyzw(a, b))
    a_b = multiply_xyzw(frames.webxr_to_robot_quat(a), frames.webxr_to_robot_quat(b))
    # equal up to sign (q and -q are one rotation; w == 0 leaves the sign open)
    assert abs(float(np.dot(normalize_xyzw(ab), normalize_xyzw(a_b)))) == pytest.approx(1.0)


def test_vectorised_26_joints_match_one_by_one() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(26, 3))
    q = normalize_xyzw(rng.normal(size=(26, 4)))
    P, Q = frames.unity_to_robot_pose(p, q)
    for i in range(26):
        np.testing.assert_allclose(P[i], N @ p[i])
        np.testing.assert_allclose(Q[i], frames.unity_to_robot_quat(q[i]))


@settings(max_examples=200, deadline=None)
@given(quats)
def test_matrix_quaternion_round_trip(q: np.ndarray) -> None:
    # q and -q are the same rotation: compare up to sign.
    back = xyzw_from_matrix(matrix_from_xyzw(q))
    assert abs(float(np.dot(back, q))) == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(quats, quats, arrays(np.float64, 3, elements=st.floats(-3, 3, allow_nan=False)))
def test_single_quaternion_fast_paths_match_batched(
    a: np.ndarray, b: np.ndarray, v: np.ndarray
) -> None:
    from mirrorlimb.geometry import rotvec_from_xyzw

    np.testing.assert_allclose(multiply_xyzw(a, b), multiply_xyzw(a[None], b[None])[0], atol=1e-12)
    np.testing.assert_allclose(normalize_xyzw(-a), normalize_xyzw((-a)[None])[0], atol=1e-12)
    np.testing.assert_allclose(rotvec_from_xyzw(a), rotvec_from_xyzw(a[None])[0], atol=1e-9)
    np.testing.assert_allclose(xyzw_from_rotvec(v), xyzw_from_rotvec(v[None])[0], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(quats)
def test_single_matrix_fast_path_matches_batched(q: np.ndarray) -> None:
    R = matrix_from_xyzw(q)
    one, batched = xyzw_from_matrix(R), xyzw_from_matrix(R[None])[0]
    assert abs(float(np.dot(one, batched))) == pytest.approx(1.0, abs=1e-12)  # same rotation
    np.testing.assert_allclose(matrix_from_xyzw(one), R, atol=1e-12)
