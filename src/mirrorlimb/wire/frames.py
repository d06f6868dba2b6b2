"""Frame conventions: the robot frame and the two input conventions.

The robot (world) frame inside MirrorLimb is right-handed, +X forward, +Y left, +Z up
(ROS REP-103, MuJoCo). Inputs arrive in one of two conventions:

- WebXR ``local-floor`` (the browser page): right-handed, +X right, +Y up, -Z forward.
- Unity / PICO OpenXR hands (the UDP sender): left-handed, +X right, +Y up, +Z forward.

A position maps by a constant matrix, ``p_robot = T p_in``. An orientation maps by conjugation,
``R_robot = T R_in T^T``: this re-expresses both the parent frame and the body's own axes, so a
body held at the input's identity (pointing forward, up up) is at the robot's identity (pointing
+X, up +Z). For a proper ``T`` (det +1) a quaternion's vector part maps like a vector; for an
improper ``T`` (det -1, the handedness flip) it maps like an axial vector, ``v' = det(T) T v``.
The scalar part is unchanged either way.

These are the only axis remaps in the code base; nothing else flips signs inline.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from mirrorlimb.geometry import F64
from mirrorlimb.wire.hand_topology import WRIST
from mirrorlimb.wire.schema import Hand, HandFrame, Handle, HandleFrame, Pose

#: ``p_robot = R_ROBOT_FROM_WEBXR @ p_webxr``: robot (x, y, z) = webxr (-z, -x, y). det +1.
R_ROBOT_FROM_WEBXR: F64 = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
#: ``p_robot = T_ROBOT_FROM_UNITY @ p_unity``: robot (x, y, z) = unity (z, -x, y). det -1.
T_ROBOT_FROM_UNITY: F64 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])

R_ROBOT_FROM_WEBXR.setflags(write=False)
T_ROBOT_FROM_UNITY.setflags(write=False)

_DET_WEBXR = 1.0
_DET_UNITY = -1.0
# Quaternion vector-part maps, v' = det(T) T v, precomputed as one matrix each.
_QV_ROBOT_FROM_WEBXR = _DET_WEBXR * R_ROBOT_FROM_WEBXR
_QV_ROBOT_FROM_UNITY = _DET_UNITY * T_ROBOT_FROM_UNITY


def _map_positions(T: F64, p: NDArray[np.floating]) -> F64:
    return np.asarray(p, dtype=np.float64) @ T.T


def _map_quats(Qv: F64, q_xyzw: NDArray[np.floating]) -> F64:
    q = np.asarray(q_xyzw, dtype=np.float64)
    out = np.empty(q.shape)
    out[..., :3] = q[..., :3] @ Qv.T
    out[..., 3] = q[..., 3]
    return out


def webxr_to_robot_position(p_webxr: NDArray[np.floating]) -> F64:
    """Positions ``(..., 3)`` in WebXR local-floor -> robot frame (m)."""
    return _map_positions(R_ROBOT_FROM_WEBXR, p_webxr)


def webxr_to_robot_quat(q_webxr_xyzw: NDArray[np.floating]) -> F64:
    """Orientations ``(..., 4)`` xyzw in WebXR -> robot frame: ``(x,y,z,w) -> (-z,-x,y,w)``."""
    return _map_quats(_QV_ROBOT_FROM_WEBXR, q_webxr_xyzw)


def robot_to_webxr_position(p_robot: NDArray[np.floating]) -> F64:
    """Inverse of :func:`webxr_to_robot_position`."""
    return _map_positions(R_ROBOT_FROM_WEBXR.T, p_robot)


def robot_to_webxr_quat(q_robot_xyzw: NDArray[np.floating]) -> F64:
    """Inverse of :func:`webxr_to_robot_quat`."""
    return _map_quats(_QV_ROBOT_FROM_WEBXR.T, q_robot_xyzw)


def unity_to_robot_position(p_unity: NDArray[np.floating]) -> F64:
    """Positions ``(..., 3)`` in Unity (left-handed, Y up) -> robot frame (m)."""
    return _map_positions(T_ROBOT_FROM_UNITY, p_unity)


def unity_to_robot_quat(q_unity_xyzw: NDArray[np.floating]) -> F64:
    """Orientations ``(..., 4)`` xyzw in Unity -> robot frame: ``(x,y,z,w) -> (-z,x,-y,w)``."""
    return _map_quats(_QV_ROBOT_FROM_UNITY, q_unity_xyzw)


def robot_to_unity_position(p_robot: NDArray[np.floating]) -> F64:
    """Inverse of :func:`unity_to_robot_position` (``T`` is orthogonal: inverse = transpose)."""
    return _map_positions(T_ROBOT_FROM_UNITY.T, p_robot)


def robot_to_unity_quat(q_robot_xyzw: NDArray[np.floating]) -> F64:
    """Inverse of :func:`unity_to_robot_quat`."""
    return _map_quats(_QV_ROBOT_FROM_UNITY.T, q_robot_xyzw)


def webxr_to_robot_pose(
    p_webxr: NDArray[np.floating], q_webxr_xyzw: NDArray[np.floating]
) -> tuple[F64, F64]:
    """Whole poses (positions ``(..., 3)``, orientations ``(..., 4)``) WebXR -> robot."""
    return webxr_to_robot_position(p_webxr), webxr_to_robot_quat(q_webxr_xyzw)


def unity_to_robot_pose(
    p_unity: NDArray[np.floating], q_unity_xyzw: NDArray[np.floating]
) -> tuple[F64, F64]:
    """Whole poses (positions ``(..., 3)``, orientations ``(..., 4)``) Unity -> robot."""
    return unity_to_robot_position(p_unity), unity_to_robot_quat(q_unity_xyzw)


def _handle_to_robot(h: Handle) -> Handle:
    pose = Pose(*webxr_to_robot_pose(h.pose.position, h.pose.orientation_xyzw))
    trp = h.target_ray_pose
    ray = None if trp is None else Pose(*webxr_to_robot_pose(trp.position, trp.orientation_xyzw))
    return Handle(h.id, h.handedness, h.profiles, h.buttons, h.axes, pose, ray)


def handle_frame_webxr_to_robot(frame: HandleFrame) -> HandleFrame:
    """A decoded handle frame (WebXR local-floor) with every pose in the robot frame."""
    return HandleFrame(frame.timestamp, tuple(_handle_to_robot(h) for h in frame.data), frame.seq)


def _hand_to_robot(h: Hand, to_pose: Callable[[F64, F64], tuple[F64, F64]]) -> Hand:
    pos, quat = to_pose(h.joint_positions, h.joint_orientations_xyzw)
    return Hand(h.id, h.handedness, Pose(pos[WRIST].copy(), quat[WRIST].copy()), pos, quat)


def hand_frame_webxr_to_robot(frame: HandFrame) -> HandFrame:
    """A decoded hand frame (WebXR) in the robot frame; ``pose`` becomes the Wrist joint's."""
    hands = tuple(_hand_to_robot(h, webxr_to_robot_pose) for h in frame.data)
    return HandFrame(frame.timestamp, hands, frame.seq)


def hand_frame_unity_to_robot(frame: HandFrame) -> HandFrame:
    """A hand frame in Unity's left-handed frame converted to the robot frame."""
    hands = tuple(_hand_to_robot(h, unity_to_robot_pose) for h in frame.data)
    return HandFrame(frame.timestamp, hands, frame.seq)
