// The immersive session: samples input every XR frame and hands finished frames to `send`.
// With a `view` (scene.js) the view renders the session (three.js owns the XR layer and the
// frame loop and calls sample() first in every frame); without one, or when the view cannot
// render, this clears a transparent base layer, which a session needs before it delivers
// frames. Passthrough ('immersive-ar') where supported, so the operator sees the room.
import { encodeController, encodeHand } from './wire.js';

export class XrStreamer {
  /**
   * @param {{send: (event: string, frame: object) => boolean, onState: (s: object) => void,
   *          view?: object}} hooks  view: a SceneView that renders the session
   */
  constructor(hooks) {
    this.hooks = hooks;
    this.session = null;
    this.refSpace = null;
    this.refSpaceType = null;
    this.gl = null;
    this.visible = true;
    this.seq = { 'controller-data': 0, 'hand-data': 0 };
    this.sent = { 'controller-data': 0, 'hand-data': 0 };
    this.tracking = 'none';
    this.inputs = '';
    this.viewRenders = false;
    this._onFrame = this._onFrame.bind(this);
    this.sample = this.sample.bind(this);
  }

  static async sessionType() {
    if (!navigator.xr) return null;
    if (await navigator.xr.isSessionSupported('immersive-ar').catch(() => false)) return 'immersive-ar';
    if (await navigator.xr.isSessionSupported('immersive-vr').catch(() => false)) return 'immersive-vr';
    return null;
  }

  async start() {
    const type = await XrStreamer.sessionType();
    if (!type) throw new Error('this browser offers no immersive WebXR session');
    const session = await navigator.xr.requestSession(type, {
      optionalFeatures: ['local-floor', 'hand-tracking'],
    });
    this.session = session;
    this.sessionType = type;
    await this._referenceSpace();
    const view = this.hooks.view;
    this.viewRenders = false;
    if (view) {
      try {
        this.viewRenders = await view.attach(session, type, this.refSpaceType);
      } catch (err) {
        console.warn('scene view cannot render; the session draws nothing', err);
      }
    }
    if (this.viewRenders) {
      view.onFrame = this.sample;
      view.setReferenceSpace(this.refSpace);
    } else {
      const canvas = document.createElement('canvas');
      const gl = canvas.getContext('webgl2', { xrCompatible: true, alpha: true })
        || canvas.getContext('webgl', { xrCompatible: true, alpha: true });
      if (!gl) throw new Error('no WebGL context for the XR layer');
      this.gl = gl;
      session.updateRenderState({ baseLayer: new XRWebGLLayer(session, gl, { alpha: true }) });
    }
    session.addEventListener('end', () => {
      if (this.viewRenders) view.detach();
      this.session = null;
      this.refSpace = null;
      this._state();
    });
    session.addEventListener('visibilitychange', () => {
      this.visible = session.visibilityState !== 'hidden';
      this._state();
    });
    if (!this.viewRenders) session.requestAnimationFrame(this._onFrame);
    this._state();
  }

  async end() {
    if (this.session) await this.session.end().catch(() => {});
  }

  async _referenceSpace() {
    const session = this.session;
    let space;
    try {
      space = await session.requestReferenceSpace('local-floor');
      this.refSpaceType = 'local-floor';
    } catch {
      space = await session.requestReferenceSpace('local');
      this.refSpaceType = 'local';
    }
    // A recentre or a tracking-origin jump invalidates the old space: take a fresh one.
    space.addEventListener('reset', () => {
      if (this.session === session) this._referenceSpace().catch(() => {});
    });
    this.refSpace = space;
    if (this.viewRenders) this.hooks.view.setReferenceSpace(space);
  }

  _clear(session) {
    const gl = this.gl;
    const layer = session.renderState.baseLayer;
    if (!gl || !layer) return;
    gl.bindFramebuffer(gl.FRAMEBUFFER, layer.framebuffer);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
  }

  _onFrame(t, frame) {
    frame.session.requestAnimationFrame(this._onFrame);
    this._clear(frame.session);
    this.sample(t, frame);
  }

  /**
   * Sample the input sources of this XR frame (called once per frame) and send what the
   * runtime reports, per side: a `controller-data` entry for a source holding a controller
   * (a gamepad and a grip pose, no hand), a `hand-data` entry for a tracked hand. Both events
   * go out in the same frame when both kinds are tracked. session.inputSources is read afresh
   * every frame, so putting the controllers down (the runtime switches to hand tracking) and
   * picking them up again needs no page action; the daemon picks per arm (docs/teleop.md).
   */
  sample(t, frame) {
    const session = frame.session;
    const ref = this.refSpace;
    if (!ref || !this.visible || document.visibilityState === 'hidden') return;
    const controllers = [];
    const hands = [];
    let sources = 0;
    let index = 0;
    for (const source of session.inputSources) {
      index += 1;
      if (source.hand) {
        sources += 1;
        const item = encodeHand(frame, source, ref, index);
        if (item && !hands.some((d) => d.handedness === item.handedness)) hands.push(item);
      } else if (source.gamepad && source.gripSpace) {
        sources += 1;
        const item = encodeController(frame, source, ref, index);
        if (item && !controllers.some((d) => d.handedness === item.handedness)) controllers.push(item);
      }
    }
    const inputs = [
      ...controllers.map((d) => `${d.handedness} controller`),
      ...hands.map((d) => `${d.handedness} hand`),
    ].sort().join(', ');
    const tracking = inputs ? 'tracked' : sources ? 'lost' : 'none';
    if (tracking !== this.tracking || inputs !== this.inputs) {
      this.tracking = tracking;
      this.inputs = inputs;
      this._state();
    }
    const now = Date.now();
    if (controllers.length) this._send('controller-data', now, controllers);
    if (hands.length) this._send('hand-data', now, hands);
  }

  _send(event, timestamp, data) {
    const next = this.seq[event] + 1;
    if (this.hooks.send(event, { timestamp, seq: next, data })) {
      this.seq[event] = next;
      this.sent[event] += 1;
    }
  }

  _state() {
    this.hooks.onState({
      inSession: !!this.session,
      sessionType: this.session ? this.sessionType : null,
      refSpace: this.refSpaceType,
      visible: this.visible,
      tracking: this.tracking,
      inputs: this.inputs,
    });
  }
}
