"""A synthetic operator that speaks the real wire protocols to a running daemon.

- :class:`ControllerOperator`: a python-socketio client over TLS (trusting the daemon's
  certificate) that sends ``controller-data`` frames (paper Table 2, WebXR ``local-floor``
  coordinates, quantised like the page) at a fixed rate from a :data:`ControllerScript`; like
  the page, over the daemon's input socket (``/ws/input``) when it has one, else as Socket.IO
  events.
- hands: :class:`mirrorlimb.synthetic.hand.SyntheticHandSender` sends MirrorLimb UDP packets
  from a hand script.
- :class:`DaemonApi`: the HTTP API (status, engage, reset, record) over HTTPS with the token.
- :func:`run_demo_operator`: the robot's task (:mod:`mirrorlimb.synthetic.task` plans it from
  what ``/api/status`` shows of the scene) with a controller, then, for a dexterous hand, a
  second episode with the tracked hand (what ``mirrorlimb demo`` and the end-to-end tests use);
  :func:`demo_operator_process` runs it in a process of its own, as ``mirrorlimb demo`` does
  (a headset is another machine: an operator in the daemon's process would compete with the
  control thread for the interpreter lock).

Times here are wall-clock (``time.monotonic``): this is a client of the real daemon.
"""

from __future__ import annotations

import asyncio
import json
import logging
import ssl
import time
import urllib.parse
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import socketio

from mirrorlimb.geometry import F64
from mirrorlimb.synthetic.hand import SyntheticHandSender
from mirrorlimb.wire import frames

log = logging.getLogger(__name__)

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])
#: When the demo operator squeezes, s after it starts sending.
ENGAGE_AT_S = 0.5


@dataclass(frozen=True)
class ControllerState:
    """One controller at one instant, in WebXR ``local-floor`` (m, quat xyzw)."""

    pos_webxr_m: F64
    quat_webxr_xyzw: F64 = field(default_factory=lambda: IDENTITY.copy())
    squeeze: float = 0.0
    trigger: float = 0.0
    pressed: tuple[int, ...] = ()
    axes: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


#: Maps seconds since start to the controllers that are tracked (by side).
ControllerScript = Callable[[float], Mapping[str, ControllerState]]


def controller_frame(seq: int, states: Mapping[str, ControllerState]) -> dict[str, Any]:
    """A ``controller-data`` payload as the page sends it (quantised like the page)."""
    data = []
    for side, st in states.items():
        buttons = [{"pressed": False, "touched": False, "value": 0.0} for _ in range(7)]
        for i, v in ((0, st.trigger), (1, st.squeeze)):
            buttons[i] = {"pressed": v >= 0.99, "touched": v > 0.0, "value": round(v, 2)}
        for i in st.pressed:
            buttons[i] = {"pressed": True, "touched": True, "value": 1.0}
        pose = {
            "position": [round(float(v), 3) for v in st.pos_webxr_m],
            "orientation": [round(float(v), 3) for v in st.quat_webxr_xyzw],
        }
        data.append(
            {
                "id": side,
                "handedness": side,
                "profiles": ["pico-4", "generic-trigger-squeeze-thumbstick"],
                "buttons": buttons,
                "axes": [round(a, 2) for a in st.axes],
                "pose": pose,
                "targetRayPose": pose,
            }
        )
    return {"timestamp": time.time_ns() // 1_000_000, "seq": seq, "data": data}


def webxr_delta(robot_delta_m: F64) -> F64:
    """A displacement in the robot frame expressed in WebXR (the operator moves the controller
    by this to move the wrist by ``robot_delta_m``)."""
    return frames.robot_to_webxr_position(np.asarray(robot_delta_m, dtype=np.float64))


class ControllerOperator:
    """Sends ``controller-data`` from a script at ``rate_hz`` over TLS: on the input socket
    (``channel="websocket"``, the page's way; Socket.IO events when the daemon has no input
    socket) or as Socket.IO events (``channel="socketio"``)."""

    def __init__(
        self,
        url: str,
        token: str,
        *,
        cafile: str | Path | None = None,
        rate_hz: float = 90.0,
        channel: str = "websocket",
    ) -> None:
        if channel not in ("websocket", "socketio"):
            raise ValueError(f"channel {channel!r}: websocket or socketio")
        self.url = url
        self.token = token
        self.cafile = cafile
        self.rate_hz = rate_hz
        self.channel = channel
        self.sent = 0
        self.role: str | None = None
        self._session: aiohttp.ClientSession | None = None
        self.sio: socketio.AsyncClient | None = None
        #: the input socket, when open (None: frames go as Socket.IO events)
        self.ws: aiohttp.ClientWebSocketResponse | None = None

    async def connect(self) -> None:
        ctx = _ssl_context(self.cafile)
        self._session = aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx))
        self.sio = socketio.AsyncClient(http_session=self._session, reconnection=False)
        self.sio.on("role", self._on_role)
        await self.sio.connect(
            self.url, auth={"token": self.token}, transports=["websocket"], wait_timeout=10
        )
        if self.channel == "websocket":
            q = urllib.parse.urlencode({"token": self.token, "sid": self.sio.get_sid()})
            try:
                self.ws = await self._session.ws_connect(f"{self.url}/ws/input?{q}")
            except aiohttp.WSServerHandshakeError as exc:  # (server.input_socket = false)
                log.warning("no input socket (%s): sending Socket.IO events", exc.status)

    async def send(self, payload: str) -> None:
        """One ``controller-data`` payload, on the input socket if open, else Socket.IO."""
        ws = self.ws
        if ws is not None and not ws.closed:
            await ws.send_str("controller-data\n" + payload)
        else:
            assert self.sio is not None, "connect() first"
            await self.sio.emit("controller-data", payload)

    async def _on_role(self, data: dict[str, str]) -> None:
        self.role = data.get("role")

    async def run(self, script: ControllerScript, duration_s: float, t_from: float = 0.0) -> None:
        """Send frames on a fixed schedule, of script time ``t_from`` to ``duration_s``."""
        assert self.sio is not None, "connect() first"
        period = 1.0 / self.rate_hz
        t0 = time.monotonic() - t_from
        k = 0
        while True:
            t = time.monotonic() - t0
            if t > duration_s:
                break
            frame = controller_frame(self.sent, script(t))
            await self.send(json.dumps(frame, separators=(",", ":")))
            self.sent += 1
            k += 1
            await asyncio.sleep(max(0.0, t0 + t_from + k * period - time.monotonic()))

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
            self.ws = None
        if self.sio is not None:
            await self.sio.disconnect()
            self.sio = None
        if self._session is not None:
            await self._session.close()
            self._session = None


@dataclass
class OperatorReport:
    controller_frames: int = 0
    hand_packets: int = 0
    phases: list[str] = field(default_factory=list)
    #: the task's progress as the daemon reported it after each phase (what the operator saw)
    progress: dict[str, Any] = field(default_factory=dict)


class DaemonApi:
    """The daemon's HTTP API over HTTPS with the token (what a page or a script calls)."""

    def __init__(self, host: str, port: int, token: str, *, cafile: str | Path | None) -> None:
        self.base = f"https://{host}:{port}"
        self._headers = {"Authorization": f"Bearer {token}"}
        self._ssl = _ssl_context(cafile)

    async def _request(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        conn = aiohttp.TCPConnector(ssl=self._ssl)
        async with (
            aiohttp.ClientSession(connector=conn) as session,
            session.request(method, self.base + path, json=body, headers=self._headers) as resp,
        ):
            text = await resp.text()
            if resp.status != 200:
                raise RuntimeError(f"{method} {path}: {resp.status} {text}")
            out: dict[str, Any] = json.loads(text)
            return out

    async def status(self) -> dict[str, Any]:
        return await self._request("GET", "/api/status")

    async def engage(self, side: str, on: bool) -> None:
        await self._request("POST", "/api/engage", {"arm": side, "engaged": on})

    async def reset(self, seed: int | None = None) -> dict[str, Any]:
        return await self._request("POST", "/api/reset", {} if seed is None else {"seed": seed})

    async def record(self, action: str) -> dict[str, Any]:
        return await self._request("POST", f"/api/record/{action}")


async def run_demo_operator(
    host: str,
    port: int,
    udp_port: int,
    token: str,
    *,
    cafile: str | Path | None,
    hands: bool = True,
) -> OperatorReport:
    """The demo: the robot's task (pick the object, put it on the target) with a controller,
    planned from what ``/api/status`` shows of the scene; then, for a robot with a dexterous
    hand, a second episode (record stop, scene reset, record start) in which the tracked hand
    does it again over UDP, engaged through the API.
    """
    from mirrorlimb.robots import parse_robot_toml, robot_folder
    from mirrorlimb.synthetic.task import controller_script, hand_script, plan_from_status

    api = DaemonApi(host, port, token, cafile=cafile)
    report = OperatorReport()
    status = await _settled_status(api)
    robot = str(status["robot"])
    definition = parse_robot_toml(robot, robot_folder(robot))
    task = definition.task
    if task is None:
        raise RuntimeError(f"robot {robot} has no task to demonstrate")
    side = task.arm
    scale = float(status["robot_state"]["motion_scale"])
    plan = plan_from_status(task, status, side)
    script, duration = controller_script(plan, side, scale, engage_at_s=ENGAGE_AT_S)
    op = ControllerOperator(f"https://{host}:{port}", token, cafile=cafile)
    await op.connect()
    try:
        # after the lift, a look at where the object sits in the hand, and the placing is
        # aimed at that (as a person watching the robot would); the controller keeps
        # streaming meanwhile, as a headset does
        t_look = ENGAGE_AT_S + plan.time_of("lift") + 0.2
        t_start = time.monotonic()
        run = asyncio.create_task(op.run(script, duration + 1.0))
        try:
            await asyncio.sleep(max(0.0, t_start + t_look - time.monotonic()))
            if not run.done():
                await _look_at_grasp(api, plan, task.object, side)
        except BaseException:
            run.cancel()
            raise
        await run
        report.controller_frames = op.sent
        report.phases.append("controller")
    finally:
        await op.close()
    report.progress["controller"] = (await api.status())["robot_state"]["task"]
    hand = next((h for h in definition.hands if h.name == side), None)
    if not hands or hand is None or hand.kind == "gripper":
        return report
    # a second episode: the scene laid out anew, the tracked hand does the task
    await api.record("stop")
    await asyncio.sleep(0.3)  # the controller's stream goes stale: the arm takes the hand
    await api.reset()
    status = await _settled_status(api)
    await api.record("start")
    plan = plan_from_status(task, status, side)
    base = hand_script(plan, side, scale)

    def delayed(t: float) -> Mapping[str, Any]:
        # the plan's clock starts when the engage request is answered (the sender's earlier)
        return base(max(0.0, time.monotonic() - t_engaged)) if t_engaged else base(0.0)

    t_engaged = 0.0
    sender = SyntheticHandSender(host, udp_port, token=token, script=delayed)
    await sender.start()
    try:
        await asyncio.sleep(ENGAGE_AT_S)
        await api.engage(side, True)
        t_engaged = time.monotonic()
        await asyncio.sleep(max(0.0, plan.time_of("lift") + 0.2 - (time.monotonic() - t_engaged)))
        await _look_at_grasp(api, plan, task.object, side)
        await asyncio.sleep(max(0.0, plan.duration_s + 0.8 - (time.monotonic() - t_engaged)))
        await api.engage(side, False)
        await asyncio.sleep(0.3)
        report.hand_packets = sender.sent
        report.phases.append("hand")
    finally:
        await sender.close()
    report.progress["hand"] = (await api.status())["robot_state"]["task"]
    return report


async def _look_at_grasp(api: DaemonApi, plan: Any, obj: str, side: str) -> None:
    await asyncio.sleep(0.15)  # the status snapshot is refreshed at 10 Hz
    rs = (await api.status())["robot_state"]
    plan.observe_grasp(
        np.array(rs["objects"][obj]["position"]), np.array(rs["wrists"][side]["position"])
    )


async def _settled_status(api: DaemonApi, settle_s: float = 1.0) -> dict[str, Any]:
    """The status once the objects rest (as an operator looks before reaching)."""
    await asyncio.sleep(settle_s)
    return await api.status()


def _ssl_context(cafile: str | Path | None) -> ssl.SSLContext:
    if cafile is not None:
        return ssl.create_default_context(cafile=str(cafile))
    return ssl.create_default_context()


def demo_operator_process(
    host: str,
    port: int,
    udp_port: int,
    token: str,
    cafile: str | None,
    hands: bool,
    conn: Any,
) -> None:
    """Entry point of the demo's operator process: the demo over the network, engagement by the
    HTTP API; sends the :class:`OperatorReport` (or the error as text) through ``conn``."""
    try:
        report = asyncio.run(
            run_demo_operator(
                host,
                port,
                udp_port,
                token,
                cafile=cafile,
                hands=hands,
            )
        )
    except BaseException as exc:  # reported to the parent, which raises it there
        conn.send(f"{type(exc).__name__}: {exc}")
        raise
    conn.send(report)
