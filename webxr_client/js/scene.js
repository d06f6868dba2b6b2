// The simulated scene, drawn inside the immersive session with three.js.
//
// The daemon sends the scene's geometry once (GET /api/scene.glb, robot frame, one node per
// moving body) and then `scene-poses` (binary, scene_wire.js) at its stream rate. The page
// merges the geometry for few draw calls: every moving body's meshes into ONE mesh whose
// vertices carry their body's index, moved in the vertex shader by that body's matrix (a uniform
// array filled from one bone per body, which takes the body's streamed pose: a rigid skinning,
// one matrix per vertex instead of three.js's four blended bone-texture fetches), the static
// geometry into one mesh, the floor into another (hidden in passthrough). Colours become vertex
// colours; faces are shaded flat (the GLB has no normals).
//
// Object tree:  scene > content > placement (where the scene stands for the operator: overlay
//                                  or front)
//                                > robotFrame (fixed robot -> WebXR rotation, frames.js)
//                                > bones (one per body, robot-frame poses) + static meshes
//                      > content > body meshes (identity: the bones' matrices carry the whole
//                                   transform)
import {
  AmbientLight, BoxGeometry, BufferAttribute, BufferGeometry, Color, DirectionalLight, Group,
  HemisphereLight, Matrix4, Mesh, MeshBasicMaterial, MeshLambertMaterial, Object3D, Quaternion,
  Scene, SphereGeometry, Vector3, WebGLRenderer,
} from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { webxrFromRobotMatrix } from './frames.js';
import { FLAG_ENGAGED, decodePoses, decodeTargets, posesBuffers } from './scene_wire.js';

const STATIC_NODE = 'world';
const FLOOR_NODE = 'floor';
const SIDES = ['left', 'right'];
// xr-standard button indices of the re-place chord: A + B on the right controller.
const CHORD = { side: 'right', buttons: [4, 5] };
const STATS_N = 4096;
const PHASES = ['input', 'apply', 'overlays', 'render'];
// the ghost wrist at a target the arm cannot reach (robot frame, m; drawn over everything)
const GHOST_COLOR = 0xff33cc;
const GHOST_RADIUS_M = 0.05;

const _v = new Vector3();
const _q = new Quaternion();
const _m = new Matrix4();
const _m2 = new Matrix4();
const _s = new Vector3();
const _UP = new Vector3(0, 1, 0);

/** Yaw (rotation about WebXR +Y, rad) of the horizontal part of direction `d`, measured from -Z. */
function yawOf(d) {
  return Math.atan2(-d.x, -d.z);
}

/** Merge mesh parts into one geometry with vertex colours (and each vertex's body index, the
 * `body` attribute, if `skinned`). */
function mergeParts(parts, skinned) {
  let nv = 0;
  let ni = 0;
  for (const p of parts) {
    nv += p.geometry.attributes.position.count;
    ni += p.geometry.index ? p.geometry.index.count : p.geometry.attributes.position.count;
  }
  const pos = new Float32Array(3 * nv);
  const col = new Float32Array(3 * nv);
  const index = nv > 65535 ? new Uint32Array(ni) : new Uint16Array(ni);
  const body = skinned ? new Float32Array(nv) : null;
  let v0 = 0;
  let i0 = 0;
  for (const p of parts) {
    const src = p.geometry.attributes.position;
    for (let k = 0; k < src.count; k++) {
      _v.fromBufferAttribute(src, k).applyMatrix4(p.matrix);
      const o = 3 * (v0 + k);
      pos[o] = _v.x; pos[o + 1] = _v.y; pos[o + 2] = _v.z;
      col[o] = p.color.r; col[o + 1] = p.color.g; col[o + 2] = p.color.b;
      if (skinned) body[v0 + k] = p.bone;
    }
    const idx = p.geometry.index;
    if (idx) {
      for (let k = 0; k < idx.count; k++) index[i0 + k] = v0 + idx.getX(k);
      i0 += idx.count;
    } else {
      for (let k = 0; k < src.count; k++) index[i0 + k] = v0 + k;
      i0 += src.count;
    }
    v0 += src.count;
  }
  const g = new BufferGeometry();
  g.setAttribute('position', new BufferAttribute(pos, 3));
  g.setAttribute('color', new BufferAttribute(col, 3));
  if (skinned) g.setAttribute('body', new BufferAttribute(body, 1));
  g.setIndex(new BufferAttribute(index, 1));
  return g;
}

// Fragments nearer to the eye than this are not drawn (overlay: the robot's own head and
// torso stand around the operator's head and would block the view), m; shared by all materials.
const NEAR_CUT = { value: 0 };
const OVERLAY_NEAR_CUT_M = 0.35;

/** Flat-shaded vertex-coloured Lambert; with `bodies` ({value: Float32Array(16 n)}, column-major
 * world matrices) each vertex is moved by the matrix of its `body` attribute. */
function material(transparent, bodies = null) {
  const m = new MeshLambertMaterial({
    vertexColors: true, flatShading: true, transparent, opacity: transparent ? 0.5 : 1,
  });
  // the program differs with the body matrices (three.js would otherwise share one program)
  const key = bodies ? `bodies-${bodies.value.length / 16}` : 'plain';
  m.customProgramCacheKey = () => key;
  m.onBeforeCompile = (shader) => {
    shader.uniforms.nearCut = NEAR_CUT;
    if (bodies) {
      const n = bodies.value.length / 16;
      shader.uniforms.bodyMatrices = bodies;
      shader.vertexShader = shader.vertexShader
        .replace('void main() {', `attribute float body;\nuniform mat4 bodyMatrices[${n}];\nvoid main() {`)
        .replace('#include <begin_vertex>',
          'vec3 transformed = ( bodyMatrices[ int( body + 0.5 ) ] * vec4( position, 1.0 ) ).xyz;');
    }
    shader.fragmentShader = shader.fragmentShader
      .replace('void main() {', 'uniform float nearCut;\nvoid main() {')
      .replace('#include <clipping_planes_fragment>',
        '#include <clipping_planes_fragment>\n\tif ( length( vViewPosition ) < nearCut ) discard;');
  };
  return m;
}

export class SceneView {
  /**
   * @param {{token: string, onState?: (s: object) => void, placement?: string,
   *          antialias?: boolean}} opts  placement overrides the daemon's `overlay` /
   *   `front` (e.g. from ?place=); antialias (default true; ?aa=0 turns it off)
   */
  constructor(opts) {
    this.token = opts.token;
    this.onState = opts.onState || (() => {});
    this.placementOverride = opts.placement || null;
    this.antialias = opts.antialias !== false;
    this.info = null;
    this.etag = null;
    this.bodies = [];
    this.bones = [];
    this.boneByName = new Map();
    this.loaded = false;
    this.error = null;
    this.renderer = null;
    this.session = null;
    this.sessionType = null;
    this.refSpace = null;
    this.onFrame = null; // set by the streamer: sample input in the same XR frame
    this._pending = null; // newest scene-poses buffer not yet applied
    this._poses = null;
    this._flags = 0;
    this._placeRequest = null; // side to anchor on, or 'any', at the next XR frame
    this._placed = false;
    this._chordDown = false;
    this.placedWith = null;
    this.anchor = null; // {side, position} of the last overlay placement (WebXR)
    this.placements = 0;
    this._readback = null;
    this._readbackPoints = null;
    this.targets = null; // the last decoded `scene-targets`
    this._pendingTargets = null;
    this.ghosts = {}; // side -> Group in robotFrame
    this.overlays = []; // head-locked panels (hud.js: Hud, CameraPanel), updated every XR frame
    this.scene = new Scene();
    this.placement = new Group();
    this.placement.name = 'placement';
    this.placement.matrixAutoUpdate = false;
    this.robotFrame = new Group();
    this.robotFrame.name = 'robotFrame';
    this.robotFrame.matrixAutoUpdate = false;
    this.robotFrame.matrix.copy(webxrFromRobotMatrix());
    this.placement.add(this.robotFrame);
    // everything drawn of the simulation (hide it with content.visible = false)
    this.content = new Group();
    this.content.name = 'content';
    this.content.add(this.placement);
    this.scene.add(this.content);
    this.scene.add(new HemisphereLight(0xffffff, 0x404040, 2.0));
    this.scene.add(new AmbientLight(0xffffff, 0.4));
    const sun = new DirectionalLight(0xffffff, 1.6);
    sun.position.set(0.5, 2, 1);
    this.scene.add(sun);
    this.floor = null;
    this.traceMarks = false;
    this.stats = {
      frames: 0,
      frameMs: new Float64Array(STATS_N),
      // per phase of the frame (input, poses+placement, overlays, render), for the breakdown
      phaseMs: PHASES.map(() => new Float64Array(STATS_N)),
      latencyMs: new Float64Array(STATS_N),
      messages: 0,
      applied: 0,
      messageMs: 0,
      calls: 0,
      triangles: 0,
    };
    this._loop = this._loop.bind(this);
  }

  get placementMode() {
    return this.placementOverride || (this.info && this.info.placement && this.info.placement.mode) || 'overlay';
  }

  get motionScale() {
    const s = this.info && Number(this.info.motion_scale);
    return s > 0 ? s : 1.0;
  }

  _state() {
    this.onState({
      loaded: this.loaded,
      error: this.error,
      bodies: this.bodies.length,
      triangles: this.info ? this.info.triangles : 0,
      placement: this.placementMode,
      placed: this.placedWith,
    });
  }

  // ------------------------------------------------------------------ geometry

  /** `scene-info` from the daemon: (re)load the GLB when its ETag changed. */
  async setInfo(info) {
    this.info = info;
    if (info.etag === this.etag && this.loaded) return;
    try {
      const r = await fetch(info.glb, { headers: { Authorization: `Bearer ${this.token}` }, cache: 'no-cache' });
      if (!r.ok) throw new Error(`scene.glb: HTTP ${r.status}`);
      const gltf = await new GLTFLoader().parseAsync(await r.arrayBuffer(), '');
      this._build(gltf, info);
      this.etag = info.etag;
      this.loaded = true;
      this.error = null;
    } catch (err) {
      this.error = err.message;
    }
    this._state();
  }

  _build(gltf, info) {
    const json = gltf.parser.json;
    const nodeName = new Map();
    gltf.scene.traverse((o) => {
      const a = gltf.parser.associations.get(o);
      if (a && a.nodes !== undefined) nodeName.set(o, json.nodes[a.nodes].name);
    });
    gltf.scene.updateMatrixWorld(true);
    for (const b of this.bones) b.removeFromParent();
    this.robotFrame.clear();
    for (const m of this.bodyMeshes || []) m.removeFromParent();
    this.bodies = info.bodies.slice();
    this.bones = this.bodies.map((name) => {
      const bone = new Object3D();
      bone.name = name;
      return bone;
    });
    this.boneByName = new Map(this.bones.map((b, i) => [b.name, i]));
    const parts = { opaque: [], transparent: [], static: [], staticT: [], floor: [] };
    for (const [obj, name] of nodeName) {
      const boneIdx = this.boneByName.get(name);
      if (boneIdx === undefined && name !== STATIC_NODE && name !== FLOOR_NODE) continue;
      if (boneIdx !== undefined) {
        this.bones[boneIdx].position.copy(obj.position);
        this.bones[boneIdx].quaternion.copy(obj.quaternion);
      }
      const inv = _m2.copy(obj.matrixWorld).invert();
      obj.traverse((c) => {
        if (!c.isMesh || c === obj) return;
        const m = c.material;
        const part = {
          geometry: c.geometry,
          matrix: new Matrix4().multiplyMatrices(inv, c.matrixWorld),
          color: new Color().copy(m.color),
          bone: boneIdx || 0,
        };
        const transparent = m.transparent || m.opacity < 1;
        if (name === FLOOR_NODE) parts.floor.push(part);
        else if (name === STATIC_NODE) (transparent ? parts.staticT : parts.static).push(part);
        else (transparent ? parts.transparent : parts.opaque).push(part);
      });
    }
    for (const b of this.bones) this.robotFrame.add(b);
    // every body's world matrix, refreshed once per frame after three.js updated the graph
    const bodies = { value: new Float32Array(16 * Math.max(1, this.bones.length)) };
    const bones = this.bones;
    const fill = () => {
      if (this._bodiesFrame === this.stats.frames) return; // once per frame, not per eye
      this._bodiesFrame = this.stats.frames;
      const a = bodies.value;
      for (let k = 0; k < bones.length; k++) a.set(bones[k].matrixWorld.elements, 16 * k);
    };
    this._bodiesFrame = -1;
    this.bodyMeshes = [];
    for (const [key, transparent] of [['opaque', false], ['transparent', true]]) {
      if (!parts[key].length) continue;
      const mesh = new Mesh(mergeParts(parts[key], true), material(transparent, bodies));
      mesh.name = `bodies-${key}`;
      mesh.frustumCulled = false; // bounds follow the bodies, not the geometry as merged
      mesh.onBeforeRender = fill;
      this.content.add(mesh);
      this.bodyMeshes.push(mesh);
    }
    for (const [key, transparent] of [['static', false], ['staticT', true]]) {
      if (!parts[key].length) continue;
      const mesh = new Mesh(mergeParts(parts[key], false), material(transparent));
      mesh.name = `static-${key}`;
      this.robotFrame.add(mesh);
    }
    if (parts.floor.length) {
      const floorMat = material(false);
      floorMat.side = 2; // DoubleSide
      this.floor = new Mesh(mergeParts(parts.floor, false), floorMat);
      this.floor.name = 'floor';
      this.robotFrame.add(this.floor);
    }
    this._makeGhosts();
    this._poses = posesBuffers(this.bodies.length);
    this._placed = false;
    this._updateFloor();
  }

  _makeGhosts() {
    const mat = new MeshBasicMaterial({
      color: GHOST_COLOR, transparent: true, opacity: 0.55, depthTest: false, depthWrite: false,
    });
    for (const side of SIDES) {
      const g = new Group();
      g.name = `ghost-${side}`;
      const ball = new Mesh(new SphereGeometry(GHOST_RADIUS_M, 16, 12), mat);
      // a stub along the end effector's +Z shows the target's orientation
      const stub = new Mesh(new BoxGeometry(0.012, 0.012, 0.08), mat);
      stub.position.z = 0.04 + GHOST_RADIUS_M * 0.5;
      for (const m of [ball, stub]) {
        m.renderOrder = 999;
        g.add(m);
      }
      g.visible = false;
      this.robotFrame.add(g);
      this.ghosts[side] = g;
    }
  }

  /** A `scene-targets` message (ArrayBuffer): applied at the next XR frame. */
  onTargets(buf) {
    this._pendingTargets = buf;
  }

  _applyTargets() {
    const buf = this._pendingTargets;
    if (!buf) return;
    this._pendingTargets = null;
    const t = decodeTargets(buf);
    if (!t) return;
    this.targets = t;
    for (const side of SIDES) {
      const g = this.ghosts[side];
      const a = t.arms[side];
      if (!g) continue;
      g.visible = !!(a && a.hasTarget && a.engaged && !a.reached);
      if (a && a.hasTarget) {
        g.position.fromArray(a.position);
        g.quaternion.fromArray(a.quat);
      }
    }
  }

  /** World (WebXR reference space) position of the ghost of `side`, or null when hidden. */
  ghostPosition(side) {
    const g = this.ghosts[side];
    if (!g || !g.visible) return null;
    this.scene.updateMatrixWorld(true);
    return new Vector3().setFromMatrixPosition(g.matrixWorld).toArray();
  }

  _updateFloor() {
    // In passthrough the real floor is there; a drawn one would hide it.
    if (this.floor) this.floor.visible = this.sessionType !== 'immersive-ar';
  }

  // ------------------------------------------------------------------ poses

  /** A `scene-poses` message (ArrayBuffer): kept until the next XR frame draws it. */
  onPoses(buf) {
    const t0 = performance.now();
    if (this.loaded && buf instanceof ArrayBuffer && buf.byteLength >= 16) {
      // Receive-time latency: the stamp is the daemon's wall clock when it encoded the message.
      const lat = performance.timeOrigin + t0 - new DataView(buf).getFloat64(8, true);
      this.stats.latencyMs[this.stats.messages % STATS_N] = lat;
      this.stats.messages += 1;
      this._pending = buf;
    }
    this.stats.messageMs += performance.now() - t0;
  }

  _applyPending() {
    const buf = this._pending;
    if (!buf) return;
    this._pending = null;
    const p = decodePoses(buf, this.bones.length, this._poses);
    if (!p) return;
    const P = p.positions;
    const Q = p.quats;
    for (let k = 0; k < this.bones.length; k++) {
      const b = this.bones[k];
      b.position.set(P[3 * k], P[3 * k + 1], P[3 * k + 2]);
      b.quaternion.set(Q[4 * k], Q[4 * k + 1], Q[4 * k + 2], Q[4 * k + 3]);
    }
    this.stats.applied += 1;
    this.simTimeS = p.simTimeS;
    const prev = this._flags;
    this._flags = p.flags;
    for (const side of SIDES) {
      const bit = FLAG_ENGAGED[side];
      if ((p.flags & bit) && !(prev & bit) && this.placementMode === 'overlay') this._placeRequest = side;
    }
    if (!this._placed && !this._placeRequest) this._placeRequest = 'any';
  }

  // ------------------------------------------------------------------ placement

  /** Re-place the scene at the next XR frame (button, chord). */
  requestPlacement(side = 'any') {
    this._placeRequest = side;
  }

  /** End-effector pose of `side` in robotFrame's parent space without placement (WebXR axes). */
  _eeUnplaced(side, outPos, outQuat) {
    const ee = this.info && this.info.end_effectors && this.info.end_effectors[side];
    if (!ee) return false;
    const k = this.boneByName.get(ee.body);
    if (k === undefined) return false;
    const bone = this.bones[k];
    _m.compose(bone.position, bone.quaternion, _s.set(1, 1, 1));
    _m2.compose(_v.fromArray(ee.position), _q.fromArray(ee.orientation), _s.set(1, 1, 1));
    _m.multiply(_m2).premultiply(this.robotFrame.matrix);
    _m.decompose(outPos, outQuat, _s);
    return true;
  }

  /** World (WebXR reference space) pose of the drawn end effector of `side`. */
  drawnEndEffector(side) {
    const ee = this.info && this.info.end_effectors && this.info.end_effectors[side];
    if (!ee || !this.boneByName.has(ee.body)) return null;
    this.scene.updateMatrixWorld(true);
    const bone = this.bones[this.boneByName.get(ee.body)];
    _m2.compose(_v.fromArray(ee.position), _q.fromArray(ee.orientation), _s.set(1, 1, 1));
    const m = new Matrix4().multiplyMatrices(bone.matrixWorld, _m2);
    const pos = new Vector3();
    const quat = new Quaternion();
    m.decompose(pos, quat, new Vector3());
    return { position: pos.toArray(), orientation: quat.toArray() };
  }

  _anchorPose(frame, side) {
    for (const source of frame.session.inputSources) {
      if (source.handedness !== side) continue;
      let pose = null;
      if (source.hand) {
        const wrist = source.hand.get('wrist');
        pose = wrist && frame.getJointPose ? frame.getJointPose(wrist, this.refSpace) : null;
      } else if (source.gripSpace) {
        pose = frame.getPose(source.gripSpace, this.refSpace);
      }
      if (pose) return pose.transform;
    }
    return null;
  }

  _place(frame, request) {
    const mode = this.placementMode;
    if (mode === 'overlay') {
      const sides = request === 'any' ? ['right', 'left'] : [request];
      for (const side of sides) {
        const anchor = this._anchorPose(frame, side);
        const wrist = new Vector3();
        const wristQ = new Quaternion();
        if (!anchor || !this._eeUnplaced(side, wrist, wristQ)) continue;
        // Draw the robot's wrist at the hand, the scene at 1/s about it: moving the hand by d
        // moves the robot by s d, drawn as d. The heading stays the teleop's (robot +X along
        // the reference space's -Z), the only one in which drawn motion follows the hand.
        const s = 1 / this.motionScale;
        const c = anchor.position;
        this.placement.matrix
          .makeTranslation(c.x, c.y, c.z)
          .multiply(_m.makeScale(s, s, s))
          .multiply(_m2.makeTranslation(-wrist.x, -wrist.y, -wrist.z));
        this.anchor = { side, position: [c.x, c.y, c.z] };
        this._placedDone(`overlay:${side}`);
        return true;
      }
      if (request !== 'any') return false;
    }
    const viewer = frame.getViewerPose(this.refSpace);
    if (!viewer) return false;
    const p = this.info && this.info.placement ? this.info.placement : {};
    const dist = Number.isFinite(p.front_distance_m) ? p.front_distance_m : 1.2;
    const yawDeg = Number.isFinite(p.front_yaw_deg) ? p.front_yaw_deg : 180;
    const h = viewer.transform.position;
    const o = viewer.transform.orientation;
    const fwd = _v.set(0, 0, -1).applyQuaternion(_q.set(o.x, o.y, o.z, o.w));
    fwd.y = 0;
    if (fwd.lengthSq() < 1e-6) fwd.set(0, 0, -1);
    fwd.normalize();
    const yaw = yawOf(fwd) + (yawDeg * Math.PI) / 180;
    this.placement.matrix
      .makeTranslation(h.x + dist * fwd.x, 0, h.z + dist * fwd.z)
      .multiply(_m.makeRotationAxis(_UP, yaw));
    this._placedDone('front');
    return true;
  }

  _placedDone(how) {
    this.placements += 1;
    NEAR_CUT.value = how.startsWith('overlay') ? OVERLAY_NEAR_CUT_M : 0;
    this.placement.matrixWorldNeedsUpdate = true;
    this._placed = true;
    this.placedWith = how;
    this._state();
  }

  _chord(frame) {
    let down = false;
    for (const source of frame.session.inputSources) {
      if (source.handedness !== CHORD.side || !source.gamepad) continue;
      const b = source.gamepad.buttons;
      down = CHORD.buttons.every((i) => b[i] && b[i].pressed);
    }
    if (down && !this._chordDown) {
      this._placeRequest = this._flags & FLAG_ENGAGED.left && !(this._flags & FLAG_ENGAGED.right) ? 'left' : 'right';
    }
    this._chordDown = down;
  }

  // ------------------------------------------------------------------ XR session

  /** Take over the session's rendering; false when WebGL is not available. */
  async attach(session, sessionType, refSpaceType) {
    if (!this.renderer) {
      const canvas = document.createElement('canvas');
      const antialias = this.antialias;
      const context = canvas.getContext('webgl2', { xrCompatible: true, alpha: true, antialias });
      if (!context) return false;
      this.renderer = new WebGLRenderer({ canvas, context, alpha: true, antialias });
      this.renderer.xr.enabled = true;
      this.renderer.info.autoReset = true;
    }
    this.session = session;
    this.sessionType = sessionType;
    this._updateFloor();
    this.renderer.setClearColor(0x202428, sessionType === 'immersive-ar' ? 0 : 1);
    this.renderer.xr.setReferenceSpaceType(refSpaceType);
    await this.renderer.xr.setSession(session);
    this._placed = false;
    this.renderer.setAnimationLoop(this._loop);
    return true;
  }

  setReferenceSpace(space) {
    this.refSpace = space;
    if (this.renderer && this.session) {
      this.renderer.xr.setReferenceSpace(space);
      this._placed = false; // a recentred space moves the operator: place again
    }
  }

  detach() {
    if (this.renderer) this.renderer.setAnimationLoop(null);
    this.session = null;
  }

  _loop(t, frame) {
    if (!frame) return;
    // benchmarks: a user-timing mark per XR frame finds this callback in a chromium trace
    if (this.traceMarks) performance.mark('mirrorlimb-xr-frame');
    const t0 = performance.now();
    if (this.onFrame) this.onFrame(t, frame);
    const t1 = performance.now();
    if (this.loaded && this.refSpace) {
      this._applyPending();
      this._chord(frame);
      if (this._placeRequest && this._place(frame, this._placeRequest)) this._placeRequest = null;
      this._applyTargets();
    }
    const t2 = performance.now();
    if (this.refSpace) for (const o of this.overlays) o.update(frame, this.refSpace);
    const t3 = performance.now();
    this.renderer.render(this.scene, this.renderer.xr.getCamera());
    const t4 = performance.now();
    if (this._readback) this._doReadback();
    const st = this.stats;
    st.calls = this.renderer.info.render.calls;
    st.triangles = this.renderer.info.render.triangles;
    const k = st.frames % STATS_N;
    st.frameMs[k] = t4 - t0;
    st.phaseMs[0][k] = t1 - t0;
    st.phaseMs[1][k] = t2 - t1;
    st.phaseMs[2][k] = t3 - t2;
    st.phaseMs[3][k] = t4 - t3;
    st.frames += 1;
  }

  /**
   * Read back the frame just drawn (tests): resolves to {width, height, drawn} (pixels with
   * alpha > 0: in passthrough the clear colour is transparent) and, per side, whether the pixel
   * where the drawn end effector projects in the first view is drawn; `at`: the RGBA at the
   * world points `points` ({name: [x, y, z]}); `png`: the frame as a data URL when `image`.
   */
  readback(points = null, image = false) {
    this._readbackPoints = points;
    this._readbackImage = image;
    return new Promise((resolve) => { this._readback = resolve; });
  }

  _doReadback() {
    const resolve = this._readback;
    this._readback = null;
    const gl = this.renderer.getContext();
    const w = gl.drawingBufferWidth;
    const h = gl.drawingBufferHeight;
    const px = new Uint8Array(4 * w * h);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, px);
    let drawn = 0;
    for (let i = 3; i < px.length; i += 4) if (px[i] > 0) drawn += 1;
    const cams = this.renderer.xr.getCamera().cameras;
    const atEndEffector = {};
    for (const side of SIDES) {
      const ee = this.drawnEndEffector(side);
      const cam = cams[0];
      if (!ee || !cam) continue;
      const ndc = new Vector3().fromArray(ee.position).project(cam);
      const vp = cam.viewport; // in framebuffer pixels
      const x = Math.round(vp.x + ((ndc.x + 1) / 2) * vp.z);
      const y = Math.round(vp.y + ((ndc.y + 1) / 2) * vp.w);
      const inside = x >= 0 && y >= 0 && x < w && y < h && Math.abs(ndc.z) <= 1;
      atEndEffector[side] = { x, y, inside, drawn: inside && px[4 * (y * w + x) + 3] > 0 };
    }
    // RGBA at extra world points ({name: [x, y, z]}) projected into the first view
    const at = {};
    const cam = cams[0];
    for (const [name, p] of Object.entries(this._readbackPoints || {})) {
      if (!cam || !p) continue;
      const ndc = new Vector3().fromArray(p).project(cam);
      const vp = cam.viewport;
      const x = Math.round(vp.x + ((ndc.x + 1) / 2) * vp.z);
      const y = Math.round(vp.y + ((ndc.y + 1) / 2) * vp.w);
      const inside = x >= 0 && y >= 0 && x < w && y < h && Math.abs(ndc.z) <= 1;
      const o = 4 * (y * w + x);
      at[name] = { x, y, inside, rgba: inside ? Array.from(px.subarray(o, o + 4)) : null };
    }
    this._readbackPoints = null;
    let png = null;
    if (this._readbackImage) { // the frame as a PNG data URL (screenshots; rows flipped)
      const c = document.createElement('canvas');
      c.width = w;
      c.height = h;
      const ctx = c.getContext('2d');
      const img = ctx.createImageData(w, h);
      for (let y = 0; y < h; y++) img.data.set(px.subarray(4 * w * (h - 1 - y), 4 * w * (h - y)), 4 * w * y);
      ctx.putImageData(img, 0, 0);
      // passthrough is transparent: show it on a dark grey, as a stand-in for the room
      const out = document.createElement('canvas');
      out.width = w;
      out.height = h;
      const octx = out.getContext('2d');
      octx.fillStyle = '#3a3f46';
      octx.fillRect(0, 0, w, h);
      octx.drawImage(c, 0, 0);
      png = out.toDataURL('image/png');
    }
    resolve({ width: w, height: h, drawn, atEndEffector, at, png });
  }

  /** Render statistics for tests and benchmarks (percentiles over the last frames). */
  summary() {
    const st = this.stats;
    const pct = (arr, count, q) => {
      const n = Math.min(count, STATS_N);
      if (!n) return null;
      const v = Array.from(arr.subarray(0, n)).sort((a, b) => a - b);
      return v[Math.min(n - 1, Math.floor(q * n))];
    };
    return {
      frames: st.frames,
      messages: st.messages,
      applied: st.applied,
      calls: st.calls,
      triangles: st.triangles,
      frame_ms_p50: pct(st.frameMs, st.frames, 0.5),
      frame_ms_p99: pct(st.frameMs, st.frames, 0.99),
      phase_ms_p50: Object.fromEntries(PHASES.map((n, i) => [n, pct(st.phaseMs[i], st.frames, 0.5)])),
      phase_ms_p99: Object.fromEntries(PHASES.map((n, i) => [n, pct(st.phaseMs[i], st.frames, 0.99)])),
      // the slowest frames, each as its phases (where a p99 comes from)
      slowest: slowest(st, 5),
      latency_ms_p50: pct(st.latencyMs, st.messages, 0.5),
      latency_ms_p99: pct(st.latencyMs, st.messages, 0.99),
      message_ms_total: st.messageMs,
      placed: this.placedWith,
    };
  }

  /** Reset the rolling statistics (benchmarks: after warm-up). */
  resetStats() {
    this.stats.frames = 0;
    this.stats.messages = 0;
    this.stats.applied = 0;
    this.stats.messageMs = 0;
  }
}

function slowest(st, n) {
  const count = Math.min(st.frames, STATS_N);
  const idx = Array.from({ length: count }, (_, i) => i).sort((a, b) => st.frameMs[b] - st.frameMs[a]);
  return idx.slice(0, n).map((i) => Object.fromEntries([['total', st.frameMs[i]], ...PHASES.map((p, j) => [p, st.phaseMs[j][i]])]));
}
