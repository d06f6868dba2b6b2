"""The headset page's server: HTTPS static files, Socket.IO input, and the HTTP API.

One aiohttp application on one TLS port serves

- the page (``webxr_client/``) at ``/`` and the npm packages it imports under ``/vendor/``
  (``/vendor/socket.io-client/`` = socket.io-client's ``dist/``, ``/vendor/iwer/`` = iwer's
  ``build/``, ``/vendor/three/`` and ``/vendor/three-addons/`` = three's ``build/`` and
  ``examples/jsm/``), straight from ``webxr_client/node_modules``; the page itself needs no
  token;
- Socket.IO (python-socketio, Engine.IO pings every ``ping_interval_s``): events
  ``controller-data`` (paper Table 2 + ``seq``) and ``hand-data`` (Table 1 + ``seq``), each a
  JSON object or a string holding one, in WebXR ``local-floor`` coordinates;
- the HTTP API: ``GET /api/status``, ``POST /api/record/{start,stop,discard}``,
  ``POST /api/engage``, ``GET /api/latest/{handle,hand}``, ``POST /api/pair/new``;
- the input socket (``GET /ws/input?token=T&sid=S``, unless ``input_socket`` is off): a plain
  WebSocket over which the page with Socket.IO session ``S`` sends the same two events, one per
  text message, ``<event>\n<payload>`` (``controller-data\n{...}``), at about a third of
  Socket.IO's CPU per frame. It speaks for that Socket.IO client (its role, its rate buckets)
  and is closed when that client leaves; nothing is sent back on it;
- pairing: ``POST /api/pair {"code": "123456"}`` exchanges the current pairing code
  (:mod:`mirrorlimb.transport.pairing`) for the token.

Every Socket.IO connection and API call but ``POST /api/pair`` carries the daemon's token
(``auth={"token": T}``; ``Authorization: Bearer T`` or ``?token=T``), compared in constant
time. Browser origins other than the server's own
(``https://<certificate name or address>:<port>``) are refused, and so is a connection beyond
``max_clients``. New connections (a Socket.IO session's first request, an input socket) are
held to ``connect_rate_hz`` per remote address and ``connect_rate_total_hz`` in all (token
buckets 3 s deep): one over either gets HTTP 429 with ``Retry-After: 1`` before any WebSocket
or session exists (``connect_rate_limited``); clients retry (socket.io-client's reconnection,
the page's input socket every 2 s), and open connections are never limited. Each refusal is
counted by reason (``web.rejected`` in ``/api/status``: ``sio_no_token``, ``sio_bad_token``,
``sio_bad_origin``, ``sio_too_many_clients``, ``connect_rate_limited``, ``ws_*``, ``api_*``,
``pair_*``) and logged at most once per 5 s per reason; accepted connections are
counted in ``web.connections``. Per-connection state lives in ``_clients`` only and leaves with the
client (``disconnect_hooks`` let the scene and feedback channels drop theirs).

Input path, per message (the same for both channels): first the connection-level checks,
``not_controller`` (only one client controls at a time, the others observe) and
``rate_limited`` (per client and event, a token bucket at ``max_rate_hz``); a message passing
them goes as received to :meth:`InputHub.raw` (the recorder: replay re-injects exactly these through
:func:`ingest_payload`, and decoding is deterministic, so it reproduces every accept and drop);
then ``too_large`` (``max_message_bytes``) and the decoder's reasons
(:mod:`mirrorlimb.wire.schema`).
Each failure is counted in the stream's :class:`StreamStats` under its reason and dropped.
Accepted frames are converted to the robot frame and put per side into the hub's latest
slots. Nothing raised by bad input leaves a handler.

The newest frames are also written as ``latest_handle.json`` / ``latest_hand.json`` (robot
frame, paper schema) by a background task at most ``latest_file_hz`` times per second, in a
worker thread, so file I/O never delays input handling.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import inspect
import ipaddress
import json
import logging
import time
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import orjson
import socketio
from aiohttp import WSCloseCode, WSMsgType, web

from mirrorlimb.config import ServerConfig
from mirrorlimb.errors import MirrorlimbError, ProtocolError
from mirrorlimb.files import rewrite_bytes_atomic
from mirrorlimb.inputs.hub import NS_PER_S, SIDES, InputHub, LatestSlot, Sample
from mirrorlimb.inputs.webxr import put_frame
from mirrorlimb.logs import RateLimitedLog
from mirrorlimb.priority import TickPacer
from mirrorlimb.transport import tls
from mirrorlimb.transport.pairing import PairCode, PairingCodes, PairStatus
from mirrorlimb.wire import schema
from mirrorlimb.wire.webxr import (
    EVENT_HAND,
    EVENT_HANDLE,
    EVENTS,
    STREAM_HAND,
    STREAM_HANDLE,
    decode_payload,
)

log = logging.getLogger(__name__)

#: Where the page lives in a source checkout (``webxr_client/`` beside ``src/``).
CLIENT_DIR = Path(__file__).resolve().parents[3] / "webxr_client"
#: Flags to run the page in headless Chromium with the iwer headset emulation (``?emulate=1``):
#: what the browser tests and benchmarks/web_latency.py launch.
HEADLESS_CHROMIUM_ARGS: tuple[str, ...] = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--ignore-certificate-errors",
)
#: URL prefix -> directory inside ``node_modules`` (only built browser bundles are exposed).
VENDOR_DIRS: dict[str, str] = {
    "socket.io-client": "socket.io-client/dist",
    "iwer": "iwer/build",
    "three": "three/build",
    "three-addons": "three/examples/jsm",
}
RECORD_ACTIONS = ("start", "stop", "discard")
#: Token-bucket depth in seconds of ``max_rate_hz``: absorbs frame-time jitter, not floods.
RATE_BURST_S = 0.25
#: API routes that need no token (the pairing exchange: the page has no token yet).
PUBLIC_API_PATHS = frozenset({"/api/pair"})
#: Engine.IO / Socket.IO packet framing around a payload (event name, brackets, prefixes).
ENGINEIO_OVERHEAD_BYTES = 1024
#: Socket.IO's route (python-socketio's default), and how much quiet between control steps a
#: new connection's request and its connect handler wait for (at most a few tries, ~5 ms).
SOCKETIO_PATH = "/socket.io/"
CONNECT_PACE_NS = 1_000_000
SIO_CONNECT_PACE_NS = 300_000
#: New-connection rate limits (``connect_rate_hz``, ``connect_rate_total_hz``): bucket depth in
#: seconds of the rate, and how many addresses' buckets are kept (the longest unused go first).
CONNECT_BURST_S = 3.0
CONNECT_TABLE_MAX = 4096
#: The input socket's route, and what separates a message's event name from its payload.
INPUT_SOCKET_PATH = "/ws/input"
INPUT_SOCKET_SEP = "\n"
#: Input-socket close codes: the Socket.IO client it spoke for left / a newer one replaced it.
WS_CLOSE_LEFT = 4000
WS_CLOSE_REPLACED = 4001

StatusFn = Callable[[], Mapping[str, Any]]
RecordFn = Callable[[str], Mapping[str, Any] | Awaitable[Mapping[str, Any]]]
EngageFn = Callable[[str, bool], Mapping[str, Any]]
ResetFn = Callable[[int | None], Mapping[str, Any]]


@dataclass(slots=True)
class _Bucket:
    tokens: float
    last_ns: int


class _ConnectLimit:
    """Token buckets for new connections: one per remote address and one for all of them
    (``rate_hz`` 0: that one off). A refusal takes no token from either."""

    def __init__(self, rate_hz: float, total_hz: float, now_ns: int) -> None:
        self.rate_hz = rate_hz
        self.total_hz = total_hz
        self.burst = max(1.0, rate_hz * CONNECT_BURST_S)
        self.total_burst = max(1.0, total_hz * CONNECT_BURST_S)
        self.total = _Bucket(self.total_burst, now_ns)
        self.by_address: dict[str, _Bucket] = {}

    @staticmethod
    def _refill(b: _Bucket, rate: float, burst: float, now_ns: int) -> None:
        b.tokens = min(burst, b.tokens + (now_ns - b.last_ns) * rate / NS_PER_S)
        b.last_ns = now_ns

    def admit(self, address: str, now_ns: int) -> str | None:
        """None when a new connection from ``address`` may go on (its tokens taken), else
        which limit refused it: ``"address"`` or ``"total"``."""
        b = None
        if self.rate_hz > 0:
            table = self.by_address
            b = table.pop(address, None)  # re-inserted last: the table is oldest-used first
            if b is None:
                b = _Bucket(self.burst, now_ns)
                while len(table) >= CONNECT_TABLE_MAX:
                    del table[next(iter(table))]
            table[address] = b
            self._refill(b, self.rate_hz, self.burst, now_ns)
            if b.tokens < 1.0:
                return "address"
        if self.total_hz > 0:
            self._refill(self.total, self.total_hz, self.total_burst, now_ns)
            if self.total.tokens < 1.0:
                return "total"
            self.total.tokens -= 1.0
        if b is not None:
            b.tokens -= 1.0
        return None


class _Client:
    """Per-connection state: role, rate buckets and the last accepted sequence numbers."""

    __slots__ = ("buckets", "connected_ns", "sid")

    def __init__(self, sid: str, now_ns: int, burst: float) -> None:
        self.sid = sid
        self.connected_ns = now_ns
        self.buckets = {
            EVENT_HANDLE: _Bucket(burst, now_ns),
            EVENT_HAND: _Bucket(burst, now_ns),
        }


def _format_host(host: str) -> str:
    try:
        if ipaddress.ip_address(host).version == 6:
            return f"[{host}]"
    except ValueError:
        pass
    return host


def _bearer(request: web.Request) -> str:
    header = request.headers.get("Authorization", "")
    if header.startswith("Bearer "):
        return header[len("Bearer ") :].strip()
    return request.query.get("token", "")


class WebServer:
    """HTTPS + Socket.IO server for the headset page and the HTTP API.

    ``status``, ``on_record`` and ``on_engage`` are the daemon's callbacks (run on the event
    loop; keep them quick); an API route whose callback is ``None`` answers 503. ``clock_ns``
    is the monotonic clock used for receive times, rates and the rate cap.
    """

    def __init__(
        self,
        cfg: ServerConfig,
        hub: InputHub,
        *,
        token: str,
        cert_file: str | Path,
        key_file: str | Path,
        status: StatusFn | None = None,
        on_record: RecordFn | None = None,
        on_engage: EngageFn | None = None,
        on_reset: ResetFn | None = None,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        client_dir: str | Path | None = None,
        latest_dir: str | Path | None = None,
    ) -> None:
        if not token:
            raise MirrorlimbError("the web server needs a non-empty token")
        self.cfg = cfg
        self.hub = hub
        self._token = token.encode()
        self._cert = tls.load_certificate(cert_file, key_file)
        self._ssl = tls.ssl_context(cert_file, key_file)
        self._status = status
        self._on_record = on_record
        self._on_engage = on_engage
        self._on_reset = on_reset
        self._clock_ns = clock_ns
        self.client_dir = Path(client_dir) if client_dir is not None else CLIENT_DIR
        if latest_dir is not None:
            self.latest_dir = Path(latest_dir)
        elif cfg.latest_dir:
            self.latest_dir = Path(cfg.latest_dir)
        else:
            self.latest_dir = tls.data_dir() / "latest"
        self.port = 0
        self._origins: frozenset[str] = frozenset()
        self._burst = max(2.0, cfg.max_rate_hz * RATE_BURST_S)
        self._clients: dict[str, _Client] = {}
        self._controller: str | None = None
        self._rejected: dict[str, int] = {}
        #: Socket.IO connections: ``accepted`` (as controller or observer), ``observers``
        #: (accepted while another client controlled), ``closed``, ``handovers`` (an observer
        #: became the controller), ``peak`` (most clients at once), ``paced`` (new connection
        #: requests that waited for a quiet moment between control steps)
        self._connections = dict.fromkeys(
            ("accepted", "observers", "closed", "handovers", "peak", "paced"), 0
        )
        self._closed_by: dict[str, int] = {}
        self._connect_limit = _ConnectLimit(
            cfg.connect_rate_hz, cfg.connect_rate_total_hz, clock_ns()
        )
        #: the open input sockets, by the Socket.IO sid they speak for
        self._input_sockets: dict[str, web.WebSocketResponse] = {}
        #: input-socket counters: ``opened``, ``closed``, ``replaced``, ``messages`` and drops
        #: that name no stream (``bad_event``, ``binary``, ``too_large_closed``)
        self._input_counts = dict.fromkeys(
            ("opened", "closed", "replaced", "messages", "bad_event", "binary", "too_large_closed"),
            0,
        )
        self._rlog = RateLimitedLog(log)
        self._runner: web.AppRunner | None = None
        self._latest_task: asyncio.Task[None] | None = None
        #: set by the daemon: periodic work here waits for room between control ticks
        self.pacer: TickPacer | None = None
        #: called with a client's sid when it disconnects (e.g. transport.scene)
        self.disconnect_hooks: list[Callable[[str], None]] = []
        self._closed = False
        self._background: set[asyncio.Future[Any]] = set()
        #: the pairing code (``serve`` prints one; ``POST /api/pair/new`` makes another)
        self.pairing = PairingCodes()
        # Last sender timestamp (Unix ms) per stream, for the latest-frame documents.
        self._last_timestamp_ms = {STREAM_HANDLE: 0, STREAM_HAND: 0}

        self.sio = socketio.AsyncServer(
            async_mode="aiohttp",
            cors_allowed_origins=self._origin_allowed,
            # Above this Engine.IO closes the connection; between max_message_bytes and this,
            # a message is dropped and counted as too_large, the client stays connected.
            max_http_buffer_size=2 * cfg.max_message_bytes + ENGINEIO_OVERHEAD_BYTES,
            ping_interval=cfg.ping_interval_s,
            ping_timeout=cfg.ping_timeout_s,
            logger=False,
            engineio_logger=False,
            # Run each event's handler inline, not as a task of its own: the handlers are
            # quick (the frame handlers never await), and a task per 90 Hz frame was pure
            # event-loop overhead (benchmarks/web_cost.py). A client's events stay in order.
            async_handlers=False,
        )
        self.sio.on("connect", self._sio_connect)
        self.sio.on("disconnect", self._sio_disconnect)
        self.sio.on(EVENT_HANDLE, self._sio_handle)
        self.sio.on(EVENT_HAND, self._sio_hand)
        self.app = web.Application(
            middlewares=[self._api_guard], client_max_size=cfg.max_message_bytes
        )
        self.sio.attach(self.app)
        self._add_routes()

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> None:
        """Bind and serve; afterwards :attr:`port` is the bound port."""
        if self._runner is not None:
            return
        runner = web.AppRunner(self.app, access_log=None, handle_signals=False)
        await runner.setup()
        site = web.TCPSite(
            runner, self.cfg.host, self.cfg.port, ssl_context=self._ssl, reuse_address=True
        )
        try:
            await site.start()
        except OSError as exc:
            await runner.cleanup()
            raise MirrorlimbError(
                f"cannot listen on {self.cfg.host}:{self.cfg.port}: {exc} "
                "(another mirrorlimb running? choose another --port)"
            ) from None
        self._runner = runner
        server = site._server
        sockets = getattr(server, "sockets", None) or []
        self.port = int(sockets[0].getsockname()[1]) if sockets else self.cfg.port
        hosts = set(self._cert.sans) | {"localhost", "127.0.0.1", "::1"}
        self._origins = frozenset(f"https://{_format_host(h)}:{self.port}" for h in hosts)
        if self.cfg.latest_file_hz > 0:
            self._latest_task = asyncio.create_task(self._latest_writer(), name="latest-files")

    async def close(self) -> None:
        """Stop serving (idempotent): disconnect clients, stop the file writer, unbind."""
        if self._closed:
            return
        self._closed = True
        task, self._latest_task = self._latest_task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        runner, self._runner = self._runner, None
        if runner is not None:
            for ws in list(self._input_sockets.values()):
                with contextlib.suppress(Exception):
                    await ws.close(code=WSCloseCode.GOING_AWAY, message=b"server closing")
            for sid in list(self._clients):
                with contextlib.suppress(Exception):
                    await self.sio.disconnect(sid)
            await runner.cleanup()

    def url(self, host: str) -> str:
        """The address to open on the headset, token included: ``https://HOST:PORT/?token=T``."""
        return f"https://{_format_host(host)}:{self.port}/?token={self._token.decode()}"

    @property
    def certificate(self) -> tls.CertInfo:
        return self._cert

    @property
    def controller_sid(self) -> str | None:
        return self._controller

    @property
    def client_sids(self) -> frozenset[str]:
        """The connected (authenticated) Socket.IO clients."""
        return frozenset(self._clients)

    # ------------------------------------------------------------------ auth

    def _token_ok(self, given: object) -> bool:
        if not isinstance(given, str) or not given:
            return False
        return hmac.compare_digest(given.encode(), self._token)

    def _origin_allowed(self, origin: str | None, environ: Any = None) -> bool:
        return origin is None or origin in self._origins

    def _reject(self, reason: str) -> None:
        self._rejected[reason] = self._rejected.get(reason, 0) + 1

    @web.middleware
    async def _api_guard(
        self, request: web.Request, handler: Callable[[web.Request], Awaitable[web.StreamResponse]]
    ) -> web.StreamResponse:
        # A new connection (TLS is done by now; the WebSocket upgrade, the Engine.IO session
        # and the connect handler are next) is held to the connection rate limits, then waits
        # for a quiet moment between control steps,
        # as the observers' fan-out does: in a storm these otherwise run right after an input
        # woke the control thread, which then waits for the GIL. Frames on open connections
        # never come through here.
        path = request.path
        new_connection = (
            path.startswith(SOCKETIO_PATH) and "sid" not in request.query
        ) or path == INPUT_SOCKET_PATH
        if new_connection:
            # Over the rate: refused here, before a WebSocket, an Engine.IO session or a
            # Socket.IO handshake exists (each leaves garbage the collector must trace, and
            # its pauses stop the control thread too). Open connections are never limited.
            refused = self._connect_limit.admit(request.remote or "?", self._clock_ns())
            if refused is not None:
                return self._refuse_connect(request, refused)
            if await self._pace(CONNECT_PACE_NS):
                self._connections["paced"] += 1
        if request.path.startswith("/api/"):
            origin = request.headers.get("Origin")
            if origin is not None and origin not in self._origins:
                self._reject("api_bad_origin")
                return web.json_response({"error": "cross-origin request refused"}, status=403)
            if request.path not in PUBLIC_API_PATHS and not self._token_ok(_bearer(request)):
                self._reject("api_bad_token")
                return web.json_response(
                    {"error": "missing or wrong token (Authorization: Bearer T or ?token=T)"},
                    status=401,
                    headers={"WWW-Authenticate": "Bearer"},
                )
        response = await handler(request)
        if request.path.startswith("/api/"):
            response.headers.setdefault("Cache-Control", "no-store")
        return response

    def _refuse_connect(self, request: web.Request, limit: str) -> web.Response:
        self._reject("connect_rate_limited")
        lim = self._connect_limit
        rate = lim.rate_hz if limit == "address" else lim.total_hz
        self._rlog.warning(
            "connect_rate_limited", self._clock_ns(),
            "new connection from %s refused: more than %.0f a second %s (server.%s)",
            request.remote or "?", rate,
            "from one address" if limit == "address" else "in all",
            "connect_rate_hz" if limit == "address" else "connect_rate_total_hz",
        )  # fmt: skip
        return web.json_response(
            {"error": "too many new connections; try again shortly"},
            status=429,
            headers={"Retry-After": "1"},
        )

    # ------------------------------------------------------------------ routes

    def _add_routes(self) -> None:
        r = self.app.router
        r.add_get("/", self._index)
        r.add_get("/index.html", self._index)
        r.add_get("/favicon.ico", self._no_content)
        r.add_get("/api/status", self._api_status)
        r.add_post("/api/record/{action}", self._api_record)
        r.add_post("/api/engage", self._api_engage)
        r.add_post("/api/reset", self._api_reset)
        r.add_get("/api/latest/handle", self._api_latest_handle)
        r.add_get("/api/latest/hand", self._api_latest_hand)
        if self.cfg.input_socket:
            r.add_get(INPUT_SOCKET_PATH, self._input_socket)
        self._add_pairing_routes()
        modules = self.client_dir / "js"
        if modules.is_dir():
            r.add_static("/js/", modules, follow_symlinks=False)
        node_modules = self.client_dir / "node_modules"
        for prefix, sub in VENDOR_DIRS.items():
            path = node_modules / sub
            if path.is_dir():
                r.add_static(f"/vendor/{prefix}/", path, follow_symlinks=False)

    async def _no_content(self, request: web.Request) -> web.StreamResponse:
        return web.Response(status=204)

    async def _index(self, request: web.Request) -> web.StreamResponse:
        page = self.client_dir / "index.html"
        if not page.is_file():
            return web.Response(status=404, text="page not installed")
        return web.FileResponse(page, headers={"Cache-Control": "no-cache"})

    def web_snapshot(self, now_ns: int) -> dict[str, Any]:
        """This server's own counters: clients, controller, refusals, per-stream counts."""
        return {
            "port": self.port,
            "clients": len(self._clients),
            "controller": self._controller is not None,
            "rejected": dict(self._rejected),
            "connections": {
                **self._connections,
                "closed_by_reason": dict(self._closed_by),
                # Engine.IO sessions, Socket.IO-connected or not (a refused client's lasts
                # until it closes it or misses a ping)
                "engineio_sessions": len(self.sio.eio.sockets),
                "rate_limit": {
                    "per_address_hz": self._connect_limit.rate_hz,
                    "total_hz": self._connect_limit.total_hz,
                    "addresses": len(self._connect_limit.by_address),
                },
            },
            "input_sockets": {
                "enabled": self.cfg.input_socket,
                "open": len(self._input_sockets),
                **self._input_counts,
            },
            "streams": {
                name: self.hub.stats[name].snapshot(now_ns) for name in (STREAM_HANDLE, STREAM_HAND)
            },
        }

    async def _api_status(self, request: web.Request) -> web.StreamResponse:
        now_ns = self._clock_ns()
        body: dict[str, Any] = {}
        if self._status is not None:
            try:
                body.update(self._status())
            except Exception:
                log.exception("status callback failed")
                body["status_error"] = "the daemon's status callback failed"
        body.setdefault("streams", self.hub.snapshot(now_ns))
        body["web"] = self.web_snapshot(now_ns)
        return web.json_response(body, dumps=_dumps)

    async def _read_json(self, request: web.Request) -> Any:
        if not request.can_read_body:
            return {}
        text = await request.text()
        if not text.strip():
            return {}
        return schema.parse_json(text, self.cfg.max_message_bytes)

    async def _call(
        self, fn: Callable[[], Mapping[str, Any] | Awaitable[Mapping[str, Any]]]
    ) -> web.Response:
        """Run an API callback; one returning an awaitable (slow work, e.g. finishing an
        episode file in a thread) is awaited."""
        try:
            out = fn()
            if inspect.isawaitable(out):
                out = await out
            result = dict(out)
        except MirrorlimbError as exc:
            return web.json_response({"ok": False, "error": str(exc)}, status=409)
        except Exception:
            log.exception("API callback failed")
            return web.json_response({"ok": False, "error": "internal error"}, status=500)
        result.setdefault("ok", True)
        return web.json_response(result, dumps=_dumps)

    async def _api_record(self, request: web.Request) -> web.StreamResponse:
        action = request.match_info["action"]
        if action not in RECORD_ACTIONS:
            return web.json_response(
                {"error": f"unknown action {action!r:.20}; valid: start, stop, discard"},
                status=404,
            )
        callback = self._on_record
        if callback is None:
            return web.json_response({"error": "recording not available"}, status=503)
        return await self._call(lambda: callback(action))

    async def _api_engage(self, request: web.Request) -> web.StreamResponse:
        try:
            body = await self._read_json(request)
        except ProtocolError as exc:
            return web.json_response({"error": str(exc)}, status=400)
        arm = body.get("arm") if isinstance(body, dict) else None
        engaged = body.get("engaged") if isinstance(body, dict) else None
        if arm not in SIDES or not isinstance(engaged, bool):
            return web.json_response(
                {"error": 'expected {"arm": "left"|"right", "engaged": true|false}'}, status=400
            )
        callback = self._on_engage
        if callback is None:
            return web.json_response({"error": "engage not available"}, status=503)
        return await self._call(lambda: callback(str(arm), bool(engaged)))

    async def _api_reset(self, request: web.Request) -> web.StreamResponse:
        try:
            body = await self._read_json(request)
        except ProtocolError as exc:
            return web.json_response({"error": str(exc)}, status=400)
        seed = body.get("seed") if isinstance(body, dict) else None
        if not isinstance(body, dict) or not (
            seed is None or (isinstance(seed, int) and not isinstance(seed, bool) and seed >= 0)
        ):
            return web.json_response(
                {"error": 'expected {} or {"seed": a non-negative integer}'}, status=400
            )
        callback = self._on_reset
        if callback is None:
            return web.json_response({"error": "reset not available"}, status=503)
        return await self._call(lambda: callback(seed))

    async def _api_latest_handle(self, request: web.Request) -> web.StreamResponse:
        doc = self.latest_handle_document()
        if doc is None:
            return web.json_response({"error": "no controller frame yet"}, status=404)
        return web.json_response(doc, dumps=_dumps)

    async def _api_latest_hand(self, request: web.Request) -> web.StreamResponse:
        doc = self.latest_hand_document()
        if doc is None:
            return web.json_response({"error": "no hand frame yet"}, status=404)
        return web.json_response(doc, dumps=_dumps)

    # ------------------------------------------------------------------ pairing

    def _add_pairing_routes(self) -> None:
        self.app.router.add_post("/api/pair", self._api_pair)
        self.app.router.add_post("/api/pair/new", self._api_pair_new)

    def new_pairing_code(self) -> PairCode:
        """A fresh pairing code (the previous one stops working)."""
        return self.pairing.new(self._clock_ns())

    async def _api_pair_new(self, request: web.Request) -> web.StreamResponse:
        code = self.new_pairing_code()
        return web.json_response(
            {"ok": True, "code": code.code, "expires_in_s": self.pairing.ttl_ns // 1_000_000_000}
        )

    async def _api_pair(self, request: web.Request) -> web.StreamResponse:
        """``{"code": "123456"}`` -> ``{"token": T}``; 403 for any wrong, used or expired code,
        429 (with ``Retry-After``) after too many wrong ones from this address."""
        try:
            body = await self._read_json(request)
        except ProtocolError:
            body = None
        given = body.get("code") if isinstance(body, dict) else None
        address = request.remote or "?"
        now_ns = self._clock_ns()
        outcome = self.pairing.exchange(address, given, now_ns)
        if outcome.status is PairStatus.OK:
            log.warning("paired a client from %s", address)
            return web.json_response({"ok": True, "token": self._token.decode()})
        if outcome.status is PairStatus.LIMITED:
            self._reject("pair_limited")
            self._rlog.warning(
                "pair_limited", now_ns, "pairing from %s refused: too many wrong codes", address
            )
            return web.json_response(
                {
                    "ok": False,
                    "error": "too many wrong codes from this address: try again in "
                    f"{outcome.retry_after_s} s (`mirrorlimb pair` prints a new code)",
                    "retry_after_s": outcome.retry_after_s,
                },
                status=429,
                headers={"Retry-After": str(outcome.retry_after_s)},
            )
        self._reject("pair_wrong_code")
        return web.json_response(
            {"ok": False, "error": "wrong or expired pairing code"}, status=403
        )

    # ------------------------------------------------------------------ latest frames

    def _latest_samples(self, slots: Mapping[str, LatestSlot[Any]]) -> list[Sample[Any]]:
        return [s for s in (slots[side].get() for side in SIDES) if s is not None]

    def latest_handle_document(self) -> dict[str, Any] | None:
        """The newest controller of each side as one paper Table 2 frame (robot frame)."""
        samples = self._latest_samples(self.hub.handle)
        if not samples:
            return None
        frame = schema.HandleFrame(
            timestamp=self._last_timestamp_ms[STREAM_HANDLE],
            data=tuple(s.frame for s in samples),
            seq=max(s.seq for s in samples),
        )
        return schema.encode_handle_frame(frame, decimals=4)

    def latest_hand_document(self) -> dict[str, Any] | None:
        """The newest hand of each side as one paper Table 1 frame (robot frame, 26 joints)."""
        samples = self._latest_samples(self.hub.hand)
        if not samples:
            return None
        frame = schema.HandFrame(
            timestamp=self._last_timestamp_ms[STREAM_HAND],
            data=tuple(s.frame for s in samples),
            seq=max(s.seq for s in samples),
        )
        return schema.encode_hand_frame(frame, decimals=4)

    def _versions(self, slots: Mapping[str, LatestSlot[Any]]) -> tuple[int, ...]:
        return tuple(slots[side].get_versioned()[0] for side in SIDES)

    async def _pace(self, need_ns: int = 200_000) -> bool:
        """Sleep until a control tick or step is neither running, requested nor due within
        ``need_ns`` (at most a few tries): this work holds the GIL, which the control thread
        would wait for. True when it waited."""
        pacer = self.pacer
        if pacer is None:
            return False
        waited = False
        for _ in range(3):
            d = pacer.delay_ns(need_ns)
            if d <= 0:
                break
            waited = True
            await asyncio.sleep(d / 1e9)
        return waited

    async def _latest_writer(self) -> None:
        period_s = 1.0 / self.cfg.latest_file_hz
        seen_handle = self._versions(self.hub.handle)
        seen_hand = self._versions(self.hub.hand)
        handle_path = self.latest_dir / "latest_handle.json"
        hand_path = self.latest_dir / "latest_hand.json"
        while True:
            await asyncio.sleep(period_s)
            try:
                v = self._versions(self.hub.handle)
                if v != seen_handle:
                    seen_handle = v
                    await self._pace()
                    doc = self.latest_handle_document()
                    if doc is not None:
                        data = orjson.dumps(doc)
                        await asyncio.to_thread(rewrite_bytes_atomic, handle_path, data)
                v = self._versions(self.hub.hand)
                if v != seen_hand:
                    seen_hand = v
                    await self._pace()
                    doc = self.latest_hand_document()
                    if doc is not None:
                        data = orjson.dumps(doc)
                        await asyncio.to_thread(rewrite_bytes_atomic, hand_path, data)
            except OSError as exc:
                self._rlog.warning(
                    "latest_file", self._clock_ns(), "cannot write latest files: %s", exc
                )

    # ------------------------------------------------------------------ Socket.IO

    def _refuse(self, reason: str, environ: Mapping[str, Any], message: str) -> NoReturn:
        """Count a refused Socket.IO connection under ``reason``, log it (at most once per
        5 s per reason) and refuse it with ``message`` (what the client is told)."""
        self._reject(reason)
        self._rlog.warning(
            reason,
            self._clock_ns(),
            "Socket.IO connection from %s refused (%s): %s",
            environ.get("REMOTE_ADDR", "?"),
            reason,
            message,
        )
        raise socketio.exceptions.ConnectionRefusedError(message)

    async def _sio_connect(self, sid: str, environ: Mapping[str, Any], auth: Any = None) -> None:
        await self._pace(SIO_CONNECT_PACE_NS)  # (see _api_guard)
        token = auth.get("token") if isinstance(auth, dict) else None
        # Missing and wrong tokens are counted apart but told the same.
        if not isinstance(token, str) or not token:
            self._refuse("sio_no_token", environ, "missing or wrong token")
        if not self._token_ok(token):
            self._refuse("sio_bad_token", environ, "missing or wrong token")
        origin = environ.get("HTTP_ORIGIN")
        if origin is not None and origin not in self._origins:
            self._refuse("sio_bad_origin", environ, "cross-origin connection refused")
        if len(self._clients) >= self.cfg.max_clients:
            self._refuse(
                "sio_too_many_clients",
                environ,
                f"too many clients ({self.cfg.max_clients}, server.max_clients)",
            )
        now_ns = self._clock_ns()
        self._clients[sid] = _Client(sid, now_ns, self._burst)
        conns = self._connections
        conns["accepted"] += 1
        conns["peak"] = max(conns["peak"], len(self._clients))
        if self._controller is None:
            self._controller = sid
        else:
            conns["observers"] += 1
        # Emitting inside the connect handler is delivered after the connect packet.
        role = "controller" if self._controller == sid else "observer"
        await self.sio.emit("role", {"role": role}, to=sid)

    async def _sio_disconnect(self, sid: str, reason: Any = None) -> None:
        if self._clients.pop(sid, None) is not None:
            self._connections["closed"] += 1
            # python-socketio's reasons: a handful of fixed strings
            key = str(reason)[:40] if reason is not None else "unknown"
            self._closed_by[key] = self._closed_by.get(key, 0) + 1
        self._close_input_socket(sid)
        for hook in self.disconnect_hooks:
            hook(sid)
        if self._controller == sid:
            self._controller = None
            self._rlog.warning(
                "controller_left", self._clock_ns(), "the controlling client left (%s)", reason
            )
            if self._clients:
                nxt = min(self._clients.values(), key=lambda c: c.connected_ns)
                self._controller = nxt.sid
                self._connections["handovers"] += 1
                with contextlib.suppress(Exception):
                    await self.sio.emit("role", {"role": "controller"}, to=nxt.sid)

    # ------------------------------------------------------------------ the input socket

    async def _input_socket(self, request: web.Request) -> web.StreamResponse:
        """``GET /ws/input?token=T&sid=S``: the page's input frames over a plain WebSocket,
        speaking for Socket.IO client ``S`` (see the module docstring)."""
        origin = request.headers.get("Origin")
        if origin is not None and origin not in self._origins:
            return self._refuse_ws("ws_bad_origin", request, 403, "cross-origin connection refused")
        token = request.query.get("token", "")
        if not token:
            return self._refuse_ws("ws_no_token", request, 401, "missing or wrong token")
        if not self._token_ok(token):
            return self._refuse_ws("ws_bad_token", request, 401, "missing or wrong token")
        sid = request.query.get("sid", "")
        if sid not in self._clients:
            return self._refuse_ws(
                "ws_unknown_sid", request, 409, "sid is not a connected Socket.IO client"
            )
        ws = web.WebSocketResponse(
            # frames are small and the link is local: inflating each costs more than it saves
            compress=False,
            max_msg_size=2 * self.cfg.max_message_bytes + ENGINEIO_OVERHEAD_BYTES,
            autoping=True,
        )
        await ws.prepare(request)
        old = self._input_sockets.get(sid)
        self._input_sockets[sid] = ws
        counts = self._input_counts
        counts["opened"] += 1
        if old is not None:
            counts["replaced"] += 1
            await old.close(code=WS_CLOSE_REPLACED, message=b"replaced by a newer input socket")
        try:
            await self._input_messages(sid, ws)
        finally:
            if self._input_sockets.get(sid) is ws:
                del self._input_sockets[sid]
            counts["closed"] += 1
        return ws

    async def _input_messages(self, sid: str, ws: web.WebSocketResponse) -> None:
        counts = self._input_counts
        clock = self._clock_ns
        events = EVENTS
        sep = INPUT_SOCKET_SEP
        while True:
            msg = await ws.receive()
            kind = msg.type
            if kind is WSMsgType.TEXT:
                now_ns = clock()
                counts["messages"] += 1
                event, found, payload = msg.data.partition(sep)
                if found and event in events:
                    self.handle_payload(sid, event, payload, now_ns)
                    continue
                counts["bad_event"] += 1
                self._rlog.warning(
                    "ws_bad_event", now_ns, "input socket of %s: message without a known "
                    "event name (expected controller-data or hand-data, a newline, the payload):"
                    " dropped", sid,
                )  # fmt: skip
            elif kind is WSMsgType.BINARY:
                counts["messages"] += 1
                counts["binary"] += 1
                self._rlog.warning(
                    "ws_binary", clock(), "input socket of %s: binary message dropped", sid
                )
            elif kind is WSMsgType.ERROR:
                # a message beyond max_msg_size (1009), a protocol error: close, say why
                exc = ws.exception()
                code = getattr(exc, "code", None)
                if code == WSCloseCode.MESSAGE_TOO_BIG:
                    counts["too_large_closed"] += 1
                self._rlog.warning("ws_error", clock(), "input socket of %s closed: %s", sid, exc)
                with contextlib.suppress(Exception):
                    await ws.close(
                        code=code if isinstance(code, int) else WSCloseCode.PROTOCOL_ERROR,
                        message=str(exc)[:100].encode(),
                    )
                return
            else:  # CLOSE, CLOSING, CLOSED
                return

    def _refuse_ws(
        self, reason: str, request: web.Request, status: int, message: str
    ) -> web.Response:
        self._reject(reason)
        self._rlog.warning(
            reason, self._clock_ns(), "input socket from %s refused (%s): %s",
            request.remote or "?", reason, message,
        )  # fmt: skip
        return web.json_response({"error": message}, status=status)

    def _close_input_socket(self, sid: str) -> None:
        ws = self._input_sockets.pop(sid, None)
        if ws is not None:
            task = asyncio.ensure_future(
                ws.close(code=WS_CLOSE_LEFT, message=b"the Socket.IO client left")
            )
            self._background.add(task)
            task.add_done_callback(self._background.discard)

    def _admit(self, sid: str, event: str, stream: str, now_ns: int) -> _Client | None:
        """Controller and rate checks; None (and counted) when the message is dropped."""
        client = self._clients.get(sid)
        stats = self.hub.stats[stream]
        if client is None or sid != self._controller:
            stats.dropped("not_controller")
            return None
        bucket = client.buckets[event]
        rate = self.cfg.max_rate_hz
        bucket.tokens = min(
            self._burst, bucket.tokens + (now_ns - bucket.last_ns) * rate / NS_PER_S
        )
        bucket.last_ns = now_ns
        if bucket.tokens < 1.0:
            stats.dropped("rate_limited")
            self._rlog.warning(
                "rate_limited", now_ns, "%s from %s above %.0f Hz: dropped", event, sid, rate
            )
            return None
        bucket.tokens -= 1.0
        return client

    def _wire(self, data: Any) -> str | bytes:
        """The payload as received: strings as-is, decoded objects re-encoded compactly."""
        if isinstance(data, str | bytes):
            return data
        try:
            return json.dumps(data, separators=(",", ":"))
        except (TypeError, ValueError):
            return repr(data)[: self.cfg.max_message_bytes + 1]

    def _drop(self, stream: str, reason: str, now_ns: int, sid: str, message: str) -> None:
        self.hub.stats[stream].dropped(reason)
        self._rlog.warning(reason, now_ns, "%s frame from %s dropped: %s", stream, sid, message)

    # A message with several arguments arrives as one list (dropped by the decoder, counted):
    # without ``*more`` python-socketio raised TypeError from the call, uncounted.
    async def _sio_handle(self, sid: str, data: Any = None, *more: Any) -> None:
        self.handle_payload(sid, EVENT_HANDLE, [data, *more] if more else data, self._clock_ns())

    async def _sio_hand(self, sid: str, data: Any = None, *more: Any) -> None:
        self.handle_payload(sid, EVENT_HAND, [data, *more] if more else data, self._clock_ns())

    def handle_payload(self, sid: str, event: str, data: Any, now_ns: int) -> bool:
        """Process one Socket.IO message of ``event``; True when it reached the hub."""
        source, stream = EVENTS[event]
        try:
            if self._admit(sid, event, stream, now_ns) is None:
                return False
            payload = self._wire(data)
            self.hub.raw(source, now_ns, payload)
            robot = decode_payload(source, payload, self.cfg.max_message_bytes)
        except ProtocolError as exc:
            self._drop(stream, exc.reason, now_ns, sid, str(exc))
            return False
        except Exception as exc:  # never let odd input escape into Socket.IO
            self._drop(stream, "internal", now_ns, sid, repr(exc))
            return False
        put_frame(self.hub, source, robot, now_ns)
        self._last_timestamp_ms[stream] = robot.timestamp
        return True


def _dumps(obj: Any) -> str:
    return json.dumps(obj, separators=(",", ":"), default=str)
