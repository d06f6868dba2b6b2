// Feedback inside the immersive session: a small head-locked HUD (a canvas texture on a plane
// that follows the viewer, low in the field of view) and haptic pulses on the controllers.
//
// The HUD is fed by the daemon's `hud` event (5 Hz, docs/web.md) and redraws only when the
// text it shows changes; it sets `document.body.dataset.hud*` after every redraw (tests read
// them). The page adds its own stream-health line: the daemon stream is stale when no
// `scene-poses` / `hud` arrived for STALE_MS.
//
// Haptics: `pulse(side, kind)` plays on the controller of `side` with whatever the browser
// offers (gamepad.vibrationActuator.playEffect, else gamepad.hapticActuators[0].pulse), never
// throws, at most one pulse per side per MIN_PULSE_MS, and counts requests on
// window.__haptics (tests).
import { CanvasTexture, Group, Mesh, MeshBasicMaterial, PlaneGeometry, Quaternion, Vector3 } from 'three';

const W = 512;
const H = 256;
const PLANE_W_M = 0.32;
const STALE_MS = 1000;
const MIN_PULSE_MS = 150;
// where the HUD floats, in the viewer's frame (m): ahead, a little left and low
const OFFSET = new Vector3(-0.16, -0.2, -0.6);
// pulse strength (0..1) and duration (ms) per cue
const PULSES = {
  engage: [0.6, 40],
  release: [0.3, 30],
  contact: [0.8, 25],
  record_start: [1.0, 80],
  record_stop: [0.5, 80],
};

const _p = new Vector3();
const _q = new Quaternion();

export const haptics = { requested: 0, played: 0, limited: 0, last: null, bySide: { left: 0, right: 0 } };
window.__haptics = haptics;

export class Hud {
  /**
   * @param {{view: object, sent?: () => number, enabled?: boolean}} opts view: the SceneView
   *   (session, scene); sent: frames the page sent; enabled: draw the HUD (default true)
   */
  constructor(opts) {
    this.view = opts.view;
    this.sent = opts.sent || (() => 0);
    this.state = null; // the last `hud` message
    this.lastHudMs = 0;
    this.lastPosesMs = 0;
    this.enabled = opts.enabled !== false; // false: not drawn (?hud=0)
    this.lines = [];
    this.redraws = 0;
    this._key = '';
    this._dirty = true; // a `hud` message came since the text was last built
    this._wasStale = null;
    this._lastPulse = { left: -Infinity, right: -Infinity };
    this.canvas = document.createElement('canvas');
    this.canvas.width = W;
    this.canvas.height = H;
    this.ctx = this.canvas.getContext('2d');
    this.texture = new CanvasTexture(this.canvas);
    const mat = new MeshBasicMaterial({ map: this.texture, transparent: true, depthTest: false });
    this.mesh = new Mesh(new PlaneGeometry(PLANE_W_M, (PLANE_W_M * H) / W), mat);
    this.mesh.name = 'hud';
    this.mesh.renderOrder = 1000; // over the scene, never hidden inside the robot
    this.group = new Group();
    this.group.name = 'hud-anchor';
    this.group.add(this.mesh);
    this.group.visible = false;
    this.view.scene.add(this.group);
    this._draw();
  }

  /** A `hud` event from the daemon. */
  onHud(msg) {
    this.state = msg;
    this._dirty = true;
    this.lastHudMs = performance.now();
    // Rates, not counts: the text changes (and the HUD's texture is redrawn and uploaded, a few
    // ms in a software renderer) only when a rate moves by 5 Hz or the state changes.
    const now = this.lastHudMs;
    const frames = (msg.input && msg.input.frames) || 0;
    const sent = this.sent();
    if (this._prev && now > this._prev.t) {
      const dt = (now - this._prev.t) / 1000;
      this.ackHz = round5((frames - this._prev.frames) / dt);
      this.sentHz = round5((sent - this._prev.sent) / dt);
    }
    this._prev = { t: now, frames, sent };
  }

  /** A `scene-poses` message arrived (stream health). */
  onPoses() {
    this.lastPosesMs = performance.now();
  }

  /** A `haptic` event {side, kind} from the daemon. */
  onHaptic(msg) {
    if (msg && typeof msg.side === 'string') pulse(this.view.session, msg.side, msg.kind, this._lastPulse);
  }

  /** Every XR frame (scene.js): follow the viewer, redraw when the text changed. */
  update(frame, refSpace) {
    const viewer = frame.getViewerPose(refSpace);
    if (!viewer) return;
    const t = viewer.transform;
    _q.set(t.orientation.x, t.orientation.y, t.orientation.z, t.orientation.w);
    _p.copy(OFFSET).applyQuaternion(_q);
    _p.x += t.position.x; _p.y += t.position.y; _p.z += t.position.z;
    this.group.position.copy(_p);
    this.group.quaternion.copy(_q);
    this.group.visible = this.enabled;
    // The text is rebuilt only when a `hud` message came or the stream's health flipped:
    // nothing is allocated on the other frames (garbage collection pauses land in frames).
    const now = performance.now();
    const stale = this._stale(now);
    if (!this._dirty && stale === this._wasStale) return;
    this._dirty = false;
    this._wasStale = stale;
    const lines = this._lines(now);
    const key = lines.map((l) => l[0]).join('\n');
    if (key !== this._key) {
      this._key = key;
      this.lines = lines;
      this._draw();
    }
  }

  _stale(now) {
    return !this.lastHudMs || now - this.lastHudMs > STALE_MS
      || !this.lastPosesMs || now - this.lastPosesMs > STALE_MS;
  }

  _lines(now) {
    const s = this.state;
    const out = [];
    const stale = this._stale(now);
    if (!s) return [['waiting for the daemon…', '#fc6']];
    for (const [side, a] of Object.entries(s.arms || {})) {
      const reach = a.engaged && !a.reachable ? ' · OUT OF REACH' : '';
      out.push([`${side}: ${a.engaged ? 'ENGAGED' : 'released'}${reach}`, reach ? '#f66' : a.engaged ? '#fb4' : '#ccc']);
    }
    const r = s.recording || {};
    const rec = r.state === 'recording' ? `● REC ${fmtTime(r.elapsed_s)}` : r.state === 'error' ? 'recording ERROR' : 'not recording';
    out.push([`${rec} · ${r.episodes || 0} episodes`, r.state === 'recording' ? '#f55' : r.state === 'error' ? '#f66' : '#ccc']);
    const inp = s.input || {};
    out.push([`input ${this.ackHz || 0} Hz acked, ${this.sentHz || 0} Hz sent`, '#ccc']);
    if (inp.stale) out.push(['INPUT STALE: no fresh hand/controller data', '#f66']);
    if (stale) out.push(['DAEMON STREAM STALE', '#f66']);
    const task = s.task;
    if (task) {
      const done = task.success ? ' ✓ SUCCESS' : '';
      out.push([`task: ${task.task}`, '#9cf']);
      out.push([`  ${task.state}${done}`, task.success ? '#6e6' : '#9cf']);
    }
    return out;
  }

  _draw() {
    const c = this.ctx;
    c.clearRect(0, 0, W, H);
    c.fillStyle = 'rgba(10, 14, 20, 0.72)';
    c.beginPath();
    c.roundRect(2, 2, W - 4, H - 4, 18);
    c.fill();
    c.font = '26px system-ui, sans-serif';
    c.textBaseline = 'top';
    let y = 14;
    const lines = this.lines.length ? this.lines : [['waiting for the daemon…', '#fc6']];
    for (const [text, color] of lines.slice(0, 8)) {
      c.fillStyle = color;
      c.fillText(text, 18, y, W - 36);
      y += 30;
    }
    this.texture.needsUpdate = true;
    this.redraws += 1;
    const s = this.state || {};
    const ds = document.body.dataset;
    ds.hudRedraws = String(this.redraws);
    ds.hudRecording = (s.recording && s.recording.state) || '';
    ds.hudText = lines.map((l) => l[0]).join(' | ');
  }
}

function round5(hz) {
  return Math.max(0, Math.round(hz / 5) * 5);
}

/** m:ss in 5 s steps (the HUD redraws when its text changes: every second would cost). */
function fmtTime(sec) {
  const t = 5 * Math.floor(Math.max(0, Number(sec) || 0) / 5);
  return `${Math.floor(t / 60)}:${String(t % 60).padStart(2, '0')}`;
}

/**
 * Pulse the controller of `side` in `session` for cue `kind`; rate limited per side through
 * `last` ({side: ms}). Returns whether an actuator was found and asked.
 */
export function pulse(session, side, kind, last) {
  const now = performance.now();
  if (now - (last[side] ?? -Infinity) < MIN_PULSE_MS) {
    haptics.limited += 1;
    return false;
  }
  last[side] = now;
  haptics.requested += 1;
  haptics.bySide[side] = (haptics.bySide[side] || 0) + 1;
  haptics.last = { side, kind };
  const [strength, ms] = PULSES[kind] || [0.5, 40];
  if (!session) return false;
  for (const source of session.inputSources) {
    const pad = source.handedness === side ? source.gamepad : null;
    if (!pad) continue;
    try {
      const va = pad.vibrationActuator;
      if (va && typeof va.playEffect === 'function') {
        Promise.resolve(va.playEffect('dual-rumble', { duration: ms, strongMagnitude: strength, weakMagnitude: strength })).catch(() => {});
        haptics.played += 1;
        return true;
      }
      const ha = pad.hapticActuators && pad.hapticActuators[0];
      if (ha && typeof ha.pulse === 'function') {
        Promise.resolve(ha.pulse(strength, ms)).catch(() => {});
        haptics.played += 1;
        return true;
      }
    } catch (err) {
      // an actuator that throws is as good as none
    }
  }
  return false;
}

const CAM_W = 320;
const CAM_H = 240;
const CAM_PLANE_W_M = 0.3;
// the camera panel floats ahead, up and to the right of the HUD
const CAM_OFFSET = new Vector3(0.2, 0.04, -0.75);

/**
 * The robot's camera (the daemon's panel camera: the head camera when it has one) on a
 * head-locked panel. `on` asks the daemon for frames (`camera-subscribe` {on}); frames are
 * JPEG (`camera-frame`), decoded off the main thread by createImageBitmap, the newest only.
 */
export class CameraPanel {
  /** @param {{view: object, emit: (event: string, data: object) => void, on?: boolean}} opts */
  constructor(opts) {
    this.view = opts.view;
    this.emit = opts.emit;
    this.on = !!opts.on;
    this.info = null;
    this.frames = 0;
    this.decoding = false;
    this.button = null;
    this.canvas = document.createElement('canvas');
    this.canvas.width = CAM_W;
    this.canvas.height = CAM_H;
    this.ctx = this.canvas.getContext('2d');
    this.ctx.fillStyle = '#222';
    this.ctx.fillRect(0, 0, CAM_W, CAM_H);
    this.texture = new CanvasTexture(this.canvas);
    const mat = new MeshBasicMaterial({ map: this.texture, depthTest: false });
    this.mesh = new Mesh(new PlaneGeometry(CAM_PLANE_W_M, (CAM_PLANE_W_M * CAM_H) / CAM_W), mat);
    this.mesh.name = 'camera-panel';
    this.mesh.renderOrder = 1000;
    this.group = new Group();
    this.group.name = 'camera-panel-anchor';
    this.group.add(this.mesh);
    this.group.visible = false;
    this.view.scene.add(this.group);
  }

  /** A toggle button after `after` (the 2D page). */
  mountButton(after) {
    if (!after || this.button) return;
    const b = document.createElement('button');
    b.id = 'camera-panel';
    b.addEventListener('click', () => this.setOn(!this.on));
    after.after(b);
    this.button = b;
    this._label();
  }

  _label() {
    if (this.button) this.button.textContent = `Camera panel: ${this.on ? 'on' : 'off'}`;
    document.body.dataset.cameraPanel = this.on ? 'on' : 'off';
  }

  setOn(on) {
    this.on = !!on;
    this.emit('camera-subscribe', { on: this.on });
    if (!this.on) this.group.visible = false;
    this._label();
  }

  /** After a (re)connect: ask again when on. */
  resubscribe() {
    if (this.on) this.emit('camera-subscribe', { on: true });
    this._label();
  }

  onInfo(info) {
    this.info = info;
    document.body.dataset.cameraName = (info && info.camera) || '';
  }

  onFrame(buf) {
    if (!this.on || this.decoding || !(buf instanceof ArrayBuffer)) return;
    this.decoding = true;
    createImageBitmap(new Blob([buf], { type: 'image/jpeg' }))
      .then((bmp) => {
        this.ctx.drawImage(bmp, 0, 0, CAM_W, CAM_H);
        bmp.close();
        this.texture.needsUpdate = true;
        this.frames += 1;
        document.body.dataset.cameraFrames = String(this.frames);
      })
      .catch(() => {})
      .finally(() => { this.decoding = false; });
  }

  update(frame, refSpace) {
    if (!this.on || !this.frames) {
      this.group.visible = false;
      return;
    }
    const viewer = frame.getViewerPose(refSpace);
    if (!viewer) return;
    const t = viewer.transform;
    _q.set(t.orientation.x, t.orientation.y, t.orientation.z, t.orientation.w);
    _p.copy(CAM_OFFSET).applyQuaternion(_q);
    _p.x += t.position.x; _p.y += t.position.y; _p.z += t.position.z;
    this.group.position.copy(_p);
    this.group.quaternion.copy(_q);
    this.group.visible = true;
  }
}
