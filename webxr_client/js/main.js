// The 2D page: connection, daemon status, "Enter XR", engage toggles.
// The token: ?token= in its own URL, else localStorage, else the pairing code form
// (pairing.js); ?emulate=1 installs the iwer WebXR emulator.
import { io } from '/vendor/socket.io-client/socket.io.esm.min.js';
import { XrStreamer } from './xr.js';
import { SceneView } from './scene.js';
import { CameraPanel, Hud } from './hud.js';
import { forgetToken, obtainToken } from './pairing.js';
import { InputSocket } from './input_socket.js';

const params = new URLSearchParams(location.search);
const { token, source: tokenSource } = await obtainToken(params);
const $ = (id) => document.getElementById(id);

const state = { connected: false, role: null, error: null, xr: null, input: null, engaged: { left: false, right: false } };

async function installEmulator() {
  const iwer = await import('/vendor/iwer/iwer.module.js');
  const device = new iwer.XRDevice(iwer.metaQuest3);
  device.installRuntime({ forceInstall: true });
  window.__xrDevice = device;
  window.__iwer = iwer;
}

function render() {
  const conn = state.connected ? 'connected' : state.error ? `not connected: ${state.error}` : 'connecting…';
  $('conn-state').textContent = conn;
  $('conn-state').className = state.connected ? 'ok' : 'bad';
  $('role').textContent = state.role || '-';
  const inp = state.input;
  $('input-channel').textContent = inp && inp.open ? 'websocket' : 'socket.io';
  document.body.dataset.inputChannel = inp && inp.open ? 'websocket' : 'socketio';
  const xr = state.xr;
  $('xr-state').textContent = xr && xr.inSession
    ? `${xr.sessionType}, space ${xr.refSpace}${xr.visible ? '' : ', hidden (not sending)'}`
    : 'not in XR';
  const tracking = xr && xr.inSession ? xr.tracking : '-';
  $('tracking').textContent = tracking === 'lost' ? 'TRACKING LOST'
    : tracking === 'tracked' ? xr.inputs : tracking;
  $('tracking').className = tracking === 'lost' ? 'bad' : '';
  $('enter-xr').textContent = xr && xr.inSession ? 'Exit XR' : 'Enter XR';
  for (const arm of ['left', 'right']) {
    const b = $(`engage-${arm}`);
    b.textContent = `${arm}: ${state.engaged[arm] ? 'engaged' : 'released'}`;
    b.className = state.engaged[arm] ? 'on' : '';
  }
  document.body.dataset.connected = String(state.connected);
  document.body.dataset.role = state.role || '';
  document.body.dataset.inXr = String(!!(xr && xr.inSession));
  const sc = state.scene;
  $('scene-state').textContent = !sc ? 'waiting for the daemon'
    : sc.error ? `error: ${sc.error}`
    : sc.loaded ? `${sc.bodies} bodies, ${sc.triangles} triangles, ${sc.placement}${sc.placed ? ` (placed: ${sc.placed})` : ''}`
    : 'loading…';
  document.body.dataset.sceneLoaded = String(!!(sc && sc.loaded));
}

const socket = io({
  auth: { token },
  transports: ['websocket'],
  reconnection: true,
  reconnectionDelay: 500,
  reconnectionDelayMax: 3000,
});
// input frames over the input socket when it is open (?input=socketio: Socket.IO only)
const inputSocket = new InputSocket({
  token,
  enabled: params.get('input') !== 'socketio',
  onState: (s) => { state.input = s; render(); },
});
window.__inputSocket = inputSocket;
socket.on('connect', () => { state.connected = true; state.error = null; inputSocket.start(socket.id); render(); });
socket.on('disconnect', (reason) => {
  inputSocket.stop();
  state.connected = false;
  state.role = null;
  state.error = reason;
  render();
  // A server-side disconnect is not retried by socket.io-client on its own.
  if (reason === 'io server disconnect') setTimeout(() => socket.connect(), 1000);
});
socket.on('connect_error', (err) => {
  state.connected = false;
  state.error = err.message;
  render();
  // A kept token from an earlier daemon run (tokens change per start): pair again.
  if (tokenSource === 'storage' && err.message === 'missing or wrong token') {
    forgetToken();
    location.reload();
    return;
  }
  // A refusal (bad token) is final for socket.io-client: retry slowly in case the daemon restarts.
  if (!socket.active) setTimeout(() => socket.connect(), 3000);
});
socket.on('role', (msg) => { state.role = msg && msg.role; render(); });

// The simulated scene: geometry once, poses as they come (every client, controller or observer).
const place = params.get('place');
const view = new SceneView({
  token,
  placement: place === 'overlay' || place === 'front' ? place : null,
  antialias: params.get('aa') !== '0',
  onState: (s) => { state.scene = s; render(); },
});
window.__scene = view;
socket.on('connect', () => socket.emit('scene-subscribe'));
socket.on('scene-info', (info) => { view.setInfo(info); });
socket.on('scene-poses', (buf) => { view.onPoses(buf); hud.onPoses(); });
// feedback in the headset (hud.js): ghost target, HUD, haptics
const hud = new Hud({
  view,
  enabled: params.get('hud') !== '0',
  sent: () => { const s = window.__streamer; return s ? s.sent['controller-data'] + s.sent['hand-data'] : 0; },
});
window.__hud = hud;
// the robot's head camera on a floating panel (?camera=1 or the button)
const cameraPanel = new CameraPanel({ view, emit: (e, d) => socket.emit(e, d), on: params.get('camera') === '1' });
view.overlays.push(hud, cameraPanel);
window.__cameraPanel = cameraPanel;
socket.on('connect', () => cameraPanel.resubscribe());
socket.on('camera-info', (info) => cameraPanel.onInfo(info));
socket.on('camera-frame', (buf) => cameraPanel.onFrame(buf));
socket.on('scene-targets', (buf) => view.onTargets(buf));
socket.on('hud', (msg) => hud.onHud(msg));
socket.on('haptic', (msg) => hud.onHaptic(msg));

function send(event, frame) {
  // Only fresh frames: nothing is queued while disconnected (volatile, and checked here).
  if (!socket.connected || state.role !== 'controller') return false;
  const text = JSON.stringify(frame);
  if (!inputSocket.send(event, text)) socket.volatile.emit(event, text);
  return true;
}

const streamer = new XrStreamer({ send, view, onState: (s) => { state.xr = s; render(); } });
window.__streamer = streamer;

async function api(path, body) {
  const init = { headers: { Authorization: `Bearer ${token}` } };
  if (body !== undefined) {
    init.method = 'POST';
    init.headers['Content-Type'] = 'application/json';
    init.body = JSON.stringify(body);
  }
  const r = await fetch(path, init);
  const json = await r.json().catch(() => ({}));
  if (!r.ok) throw new Error(json.error || `HTTP ${r.status}`);
  return json;
}

function fmt(v) {
  if (v === null || v === undefined) return '-';
  if (typeof v === 'object') return JSON.stringify(v);
  return String(v);
}

function renderStatus(s) {
  $('robot').textContent = fmt(s.robot && s.robot.name !== undefined ? s.robot.name : s.robot);
  $('recording').textContent = fmt(s.recording && s.recording.state !== undefined ? s.recording.state : s.recording);
  const streams = Object.assign({}, s.streams || {}, (s.web && s.web.streams) || {});
  const rows = Object.entries(streams).map(([name, st]) => {
    const tr = document.createElement('tr');
    for (const v of [name, st.rate_hz, st.frames, st.dropped]) {
      const td = document.createElement('td');
      td.textContent = fmt(v);
      tr.appendChild(td);
    }
    return tr;
  });
  $('streams').replaceChildren(...rows);
  if (s.engaged && typeof s.engaged === 'object') {
    for (const arm of ['left', 'right']) {
      if (typeof s.engaged[arm] === 'boolean') state.engaged[arm] = s.engaged[arm];
    }
  }
  render();
}

async function pollStatus() {
  try {
    renderStatus(await api('/api/status'));
    $('status-error').textContent = '';
  } catch (err) {
    $('status-error').textContent = `status: ${err.message}`;
  }
  setTimeout(pollStatus, 1000);
}

async function main() {
  if (params.get('emulate') === '1') await installEmulator();
  $('enter-xr').addEventListener('click', async () => {
    try {
      if (state.xr && state.xr.inSession) await streamer.end();
      else await streamer.start();
      $('xr-error').textContent = '';
    } catch (err) {
      $('xr-error').textContent = err.message;
    }
  });
  $('placement').addEventListener('change', () => {
    const v = $('placement').value;
    view.placementOverride = v || null;
    view.requestPlacement();
    render();
  });
  $('replace').addEventListener('click', () => view.requestPlacement());
  cameraPanel.mountButton($('replace'));
  for (const arm of ['left', 'right']) {
    $(`engage-${arm}`).addEventListener('click', async () => {
      try {
        await api('/api/engage', { arm, engaged: !state.engaged[arm] });
        state.engaged[arm] = !state.engaged[arm];
        $('status-error').textContent = '';
      } catch (err) {
        $('status-error').textContent = `engage: ${err.message}`;
      }
      render();
    });
  }
  const type = await XrStreamer.sessionType();
  $('enter-xr').disabled = !type;
  $('xr-error').textContent = type ? '' : 'No immersive WebXR here (open this page on the headset, or add &emulate=1).';
  document.addEventListener('visibilitychange', render);
  render();
  pollStatus();
  document.body.dataset.ready = 'true';
}

main();
