// Decoder of the daemon's binary `scene-poses` message (format: docs/web.md, reference codec:
// src/mirrorlimb/pose_stream.py). Little-endian; 24-byte header, 20 bytes per body:
//   u8 version, u8 flags (bit 0 left engaged, bit 1 right engaged), u16 n, u32 seq,
//   f64 stamp (daemon wall clock, Unix ms), f64 simulated time (s),
//   then per body: i32 x, y, z (0.1 mm, robot frame), i16 qx, qy, qz, qw (/ 32767).

export const POSES_VERSION = 1;
export const HEADER_BYTES = 24;
export const RECORD_BYTES = 20;
export const POSITION_UNIT_M = 1e-4;
export const QUAT_SCALE = 32767;
export const FLAG_ENGAGED = { left: 1, right: 2 };

/**
 * Decode `buf` (ArrayBuffer) into `out` = {positions: Float64Array(3n), quats: Float64Array(4n)}
 * (robot frame, xyzw, normalised), reusing `out` and its arrays. Returns `out` with header
 * fields set, or null when the message is malformed or not for `n` bodies.
 */
export function decodePoses(buf, n, out) {
  if (!(buf instanceof ArrayBuffer) || buf.byteLength !== HEADER_BYTES + RECORD_BYTES * n) return null;
  const dv = new DataView(buf);
  if (dv.getUint8(0) !== POSES_VERSION || dv.getUint16(2, true) !== n) return null;
  out.flags = dv.getUint8(1);
  out.seq = dv.getUint32(4, true);
  out.stampMs = dv.getFloat64(8, true);
  out.simTimeS = dv.getFloat64(16, true);
  const P = out.positions;
  const Q = out.quats;
  for (let k = 0, o = HEADER_BYTES; k < n; k++, o += RECORD_BYTES) {
    P[3 * k] = dv.getInt32(o, true) * POSITION_UNIT_M;
    P[3 * k + 1] = dv.getInt32(o + 4, true) * POSITION_UNIT_M;
    P[3 * k + 2] = dv.getInt32(o + 8, true) * POSITION_UNIT_M;
    const x = dv.getInt16(o + 12, true);
    const y = dv.getInt16(o + 14, true);
    const z = dv.getInt16(o + 16, true);
    const w = dv.getInt16(o + 18, true);
    const norm = Math.hypot(x, y, z, w);
    if (norm === 0) {
      Q[4 * k] = 0; Q[4 * k + 1] = 0; Q[4 * k + 2] = 0; Q[4 * k + 3] = 1;
      continue;
    }
    Q[4 * k] = x / norm;
    Q[4 * k + 1] = y / norm;
    Q[4 * k + 2] = z / norm;
    Q[4 * k + 3] = w / norm;
  }
  return out;
}

export function posesBuffers(n) {
  return { flags: 0, seq: 0, stampMs: 0, simTimeS: 0, positions: new Float64Array(3 * n), quats: new Float64Array(4 * n) };
}

// `scene-targets` (reference codec: src/mirrorlimb/wire/scene_targets.py): 8-byte header
//   u8 version, u8 n, u16 0, u32 seq; then per arm 32 bytes: u8 side (0 left, 1 right),
//   u8 flags (bit 0 has target, bit 1 engaged, bit 2 reached), u16 0,
//   f32 x, y, z (m, robot frame), f32 qx, qy, qz, qw.
export const TARGETS_VERSION = 1;
export const TARGET_FLAGS = { target: 1, engaged: 2, reached: 4 };
const TARGET_SIDES = ['left', 'right'];

/** Decode a `scene-targets` buffer into {seq, arms: {side: {hasTarget, engaged, reached,
 *  position: [3], quat: [4]}}}, or null when malformed. */
export function decodeTargets(buf) {
  if (!(buf instanceof ArrayBuffer) || buf.byteLength < 8) return null;
  const dv = new DataView(buf);
  const n = dv.getUint8(1);
  if (dv.getUint8(0) !== TARGETS_VERSION || n > 2 || buf.byteLength !== 8 + 32 * n) return null;
  const out = { seq: dv.getUint32(4, true), arms: {} };
  for (let k = 0, o = 8; k < n; k++, o += 32) {
    const side = TARGET_SIDES[dv.getUint8(o)];
    if (!side) return null;
    const f = dv.getUint8(o + 1);
    const v = (i) => dv.getFloat32(o + 4 + 4 * i, true);
    out.arms[side] = {
      hasTarget: !!(f & TARGET_FLAGS.target),
      engaged: !!(f & TARGET_FLAGS.engaged),
      reached: !!(f & TARGET_FLAGS.reached),
      position: [v(0), v(1), v(2)],
      quat: [v(3), v(4), v(5), v(6)],
    };
  }
  return out;
}
