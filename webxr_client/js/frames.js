// The page's one robot-frame <-> WebXR-frame conversion; mirrors src/mirrorlimb/frames.py.
//
// Robot frame (the daemon, the scene GLB, scene-poses): right-handed, +X forward, +Y left, +Z up.
// WebXR local-floor: right-handed, +X right, +Y up, -Z forward.
//   p_robot = R_ROBOT_FROM_WEBXR p_webxr,  i.e. (x, y, z)_robot = (-z, -x, y)_webxr
// so p_webxr = R_ROBOT_FROM_WEBXR^T p_robot. The scene is drawn under one group whose fixed
// rotation is that transpose: every body pose inside it stays in robot coordinates, and nothing
// else on the page remaps axes.
import { Matrix4, Quaternion, Vector3 } from 'three';

/** Row-major, as in frames.py: p_robot = R p_webxr (det +1). */
export const R_ROBOT_FROM_WEBXR = Object.freeze([
  [0, 0, -1],
  [-1, 0, 0],
  [0, 1, 0],
]);

/** The 4x4 rotation taking robot-frame coordinates to WebXR coordinates (R^T). */
export function webxrFromRobotMatrix() {
  const R = R_ROBOT_FROM_WEBXR;
  // Matrix4.set takes row-major arguments; row i of R^T is column i of R.
  return new Matrix4().set(
    R[0][0], R[1][0], R[2][0], 0,
    R[0][1], R[1][1], R[2][1], 0,
    R[0][2], R[1][2], R[2][2], 0,
    0, 0, 0, 1,
  );
}

const M_WEBXR_FROM_ROBOT = webxrFromRobotMatrix();

/** Robot-frame position (array of 3) -> WebXR position (Vector3). */
export function robotToWebxrPosition(p, out = new Vector3()) {
  return out.set(p[0], p[1], p[2]).applyMatrix4(M_WEBXR_FROM_ROBOT);
}

/** WebXR position (Vector3) -> robot-frame position (array of 3). */
export function webxrToRobotPosition(v) {
  const R = R_ROBOT_FROM_WEBXR;
  return [0, 1, 2].map((i) => R[i][0] * v.x + R[i][1] * v.y + R[i][2] * v.z);
}

/** The WebXR-frame rotation as a quaternion (for orientations: q_webxr = Q q_robot Q^-1). */
export function webxrFromRobotQuaternion(out = new Quaternion()) {
  return out.setFromRotationMatrix(webxrFromRobotMatrix());
}
