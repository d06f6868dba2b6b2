// Wire format: paper Table 1 (hand-data) and Table 2 (controller-data) objects plus `seq`,
// quantised as the paper specifies: positions to 1 mm (3 decimals), quaternions to 3 decimals,
// button values and axes to 2 decimals. Coordinates stay in the WebXR reference space
// (local-floor: +X right, +Y up, -Z forward); the server converts them to the robot frame.

/** WebXR XRHand joint names in XRHand iteration order (25 joints, no palm). */
export const WEBXR_JOINTS = [
  'wrist',
  'thumb-metacarpal', 'thumb-phalanx-proximal', 'thumb-phalanx-distal', 'thumb-tip',
];
for (const finger of ['index', 'middle', 'ring', 'pinky']) {
  for (const part of ['metacarpal', 'phalanx-proximal', 'phalanx-intermediate', 'phalanx-distal', 'tip']) {
    WEBXR_JOINTS.push(`${finger}-finger-${part}`);
  }
}

export const r3 = (v) => Math.round(v * 1000) / 1000;
export const r2 = (v) => Math.round(v * 100) / 100;
// Finite numbers only: a NaN from a glitching runtime must not reach the wire as null.
const finite = (v) => (typeof v === 'number' && Number.isFinite(v) ? v : 0);

/** {position:[x,y,z] m, orientation:[x,y,z,w]} from an XRRigidTransform. */
export function encodeTransform(t) {
  const p = t.position;
  const q = t.orientation;
  return {
    position: [r3(p.x), r3(p.y), r3(p.z)],
    orientation: [r3(q.x), r3(q.y), r3(q.z), r3(q.w)],
  };
}

export function encodeButtons(gamepad) {
  if (!gamepad) return [];
  return Array.from(gamepad.buttons.slice(0, 16), (b) => ({
    pressed: !!b.pressed,
    touched: !!b.touched,
    value: Math.min(1, Math.max(0, r2(finite(b.value)))),
  }));
}

export function encodeAxes(gamepad) {
  if (!gamepad) return [];
  return Array.from(gamepad.axes.slice(0, 16), (a) => Math.min(1, Math.max(-1, r2(finite(a)))));
}

/** One controller entry, or null when its grip pose is not tracked this frame. */
export function encodeController(frame, source, refSpace, index) {
  if (!source.gripSpace) return null;
  const grip = frame.getPose(source.gripSpace, refSpace);
  if (!grip) return null;
  const ray = source.targetRaySpace ? frame.getPose(source.targetRaySpace, refSpace) : null;
  return {
    id: `${source.handedness}-${index}`,
    handedness: source.handedness,
    profiles: Array.from(source.profiles || []).slice(0, 16),
    buttons: encodeButtons(source.gamepad),
    axes: encodeAxes(source.gamepad),
    pose: encodeTransform(grip.transform),
    targetRayPose: ray ? encodeTransform(ray.transform) : null,
  };
}

/** One hand entry with its 25 joints, or null when any joint is untracked this frame. */
export function encodeHand(frame, source, refSpace, index) {
  const hand = source.hand;
  if (!hand || typeof frame.getJointPose !== 'function') return null;
  const joints = new Array(WEBXR_JOINTS.length);
  for (let k = 0; k < WEBXR_JOINTS.length; k++) {
    const space = hand.get(WEBXR_JOINTS[k]);
    const pose = space ? frame.getJointPose(space, refSpace) : null;
    if (!pose) return null;
    const t = encodeTransform(pose.transform);
    joints[k] = { name: WEBXR_JOINTS[k], position: t.position, orientation: t.orientation };
  }
  return {
    id: `${source.handedness}-hand-${index}`,
    handedness: source.handedness,
    pose: { position: joints[0].position, orientation: joints[0].orientation },
    joints,
  };
}
