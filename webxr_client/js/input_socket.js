// The input socket: the page's input frames over a plain WebSocket (/ws/input) instead of
// Socket.IO events, at about a third of the daemon's CPU per frame. It speaks for this page's
// Socket.IO session (?sid=), so the daemon applies that session's role and rate limits; the
// daemon sends nothing back on it. One text message per frame: the event name, "\n", the JSON.
// Until it is open (and whenever it is not) the page sends over Socket.IO as before, so a
// daemon without it (server.input_socket = false answers 404) just gets Socket.IO.

const RETRY_MS = 2000;
// Like socket.io's volatile: a frame that would wait behind this much unsent data is dropped.
const MAX_BUFFERED_BYTES = 16 * 1024;

export class InputSocket {
  constructor({ token, enabled = true, onState = () => {} }) {
    this.token = token;
    this.enabled = enabled;
    this.onState = onState;
    this.ws = null;
    this.sid = null;
    this.timer = null;
    this.sent = 0; // frames sent over the input socket
    this.skipped = 0; // frames dropped because the socket was backed up
    this.opens = 0;
    this.lastClose = null;
  }

  get open() {
    return !!this.ws && this.ws.readyState === WebSocket.OPEN;
  }

  // Connect for Socket.IO session `sid` (call on every Socket.IO connect: the sid changes).
  start(sid) {
    this.stop();
    if (!this.enabled || !sid) return;
    this.sid = sid;
    this._connect();
  }

  stop() {
    this.sid = null;
    clearTimeout(this.timer);
    this.timer = null;
    const ws = this.ws;
    this.ws = null;
    if (ws) ws.close(1000, 'page closed it');
    this._state();
  }

  _connect() {
    const sid = this.sid;
    const q = new URLSearchParams({ token: this.token, sid });
    const ws = new WebSocket(`wss://${location.host}/ws/input?${q}`);
    this.ws = ws;
    ws.onopen = () => { if (this.ws === ws) { this.opens += 1; this._state(); } };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.ws = null;
      this.lastClose = ev.code;
      this._state();
      // 4000: the daemon closed it because our Socket.IO session left; the next connect
      // starts a new one. Anything else (daemon restarting, refused): try again later.
      if (this.sid === sid && ev.code !== 4000) {
        this.timer = setTimeout(() => { if (this.sid === sid) this._connect(); }, RETRY_MS);
      }
    };
    this._state();
  }

  // Send one frame; false when the socket is not open (the caller then uses Socket.IO).
  send(event, text) {
    const ws = this.ws;
    if (!ws || ws.readyState !== WebSocket.OPEN) return false;
    if (ws.bufferedAmount > MAX_BUFFERED_BYTES) {
      this.skipped += 1;
      return true;
    }
    ws.send(`${event}\n${text}`);
    this.sent += 1;
    return true;
  }

  _state() {
    this.onState({ open: this.open, enabled: this.enabled, sent: this.sent, opens: this.opens, lastClose: this.lastClose });
  }
}
