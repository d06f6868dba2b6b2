"""A synthetic operator that speaks the real wire protocols to a running daemon.

- :class:`ControllerOperator`: a python-socketio client over TLS (trusting the daemon's
  certificate) that sends ``controller-data`` frames (paper Table 2, WebXR ``local-floor``
  coordinates, quantised like the page) at a fixed rate from a :data:`ControllerScript`.
- hands: :class:`mirrorlimb.synthetic.hand.SyntheticHandSender` sends MirrorLimb UDP packets
  from a hand script.
- :func:`demo_controller_script` / :func:`demo_hand_script`: a scripted reach, grasp, lift and
  place, with the controller and with hand tracking; :func:`run_demo_operator` runs both
  phases against a daemon (what ``mirrorlimb demo`` and the end-to-end tests use), and
  :func:`demo_operator_process` runs it in a process of its own, engaging through the HTTP API,
  as ``mirrorlimb demo`` does (a headset is another machine: an operator in the daemon's process
  would compete with the control thread for the interpreter lock).

Times here are wall-clock (``time.monotonic``): this is a client of the real daemon.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import logging
import ssl
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import socketio

from mirrorlimb.geometry import F64
from mirrorlimb.synthetic.hand import PRESETS, HandShape, SyntheticHandSender, interpolate
from mirrorlimb.wire import frames

log = logging.getLogger(__name__)

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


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


def _ramp(t: float, t0: float, t1: float) -> float:
    """0 before t0, 1 after t1, smooth in between."""
    if t <= t0:
        return 0.0
    if t >= t1:
        return 1.0
    x = (t - t0) / (t1 - t0)
    return x * x * (3.0 - 2.0 * x)


# Waypoints of the demo task for one wrist, robot-frame displacements from the engage point (m)
# with the hand closure at each: (time s, delta, closure). The whole path is inside the G1
# arms' reach at the home wrist orientation (tests/test_operator.py: the IK converges on every
# tick of it, either arm). It was sized for the old G1 home (6 cm of reach forward and down);
# from the current one the wrist walks >= 18 cm along every axis (docs/robots.md).
_TASK: tuple[tuple[float, tuple[float, float, float], float], ...] = (
    (0.0, (0.0, 0.0, 0.0), 0.0),
    (2.0, (0.02, 0.0, -0.03), 0.0),  # reach
    (3.0, (0.02, 0.0, -0.03), 1.0),  # grasp
    (4.5, (0.02, 0.0, 0.02), 1.0),  # lift
    (6.0, (0.01, 0.05, 0.02), 1.0),  # carry
    (7.0, (0.01, 0.05, -0.03), 1.0),  # place
    (8.0, (0.01, 0.05, -0.03), 0.0),  # release
    (9.5, (0.0, 0.02, 0.02), 0.0),  # retract
)
TASK_DURATION_S = _TASK[-1][0]


def task_at(t: float) -> tuple[F64, float]:
    """The task's robot-frame wrist displacement (m) and closure 0..1 at ``t`` seconds."""
    if t <= _TASK[0][0]:
        return np.array(_TASK[0][1]), _TASK[0][2]
    for (ta, da, ca), (tb, db, cb) in itertools.pairwise(_TASK):
        if t <= tb:
            s = _ramp(t, ta, tb)
            d = np.array(da) + s * (np.array(db) - np.array(da))
            return d, ca + s * (cb - ca)
    return np.array(_TASK[-1][1]), _TASK[-1][2]


def demo_controller_script(
    side: str = "right", engage_at_s: float = 0.5, start_webxr_m: F64 | None = None
) -> ControllerScript:
    """Hold squeeze from ``engage_at_s``, do the task with trigger as closure, then release."""
    p0 = (
        np.array([0.2 if side == "right" else -0.2, 1.0, -0.3])
        if start_webxr_m is None
        else np.asarray(start_webxr_m, dtype=np.float64)
    )
    end = engage_at_s + TASK_DURATION_S

    def script(t: float) -> dict[str, ControllerState]:
        if t < engage_at_s or t > end + 0.5:
            return {side: ControllerState(p0.copy())}
        d, closure = task_at(min(t, end) - engage_at_s)
        pos = p0 + webxr_delta(d)
        engaged = t <= end
        return {side: ControllerState(pos, squeeze=1.0 if engaged else 0.0, trigger=closure)}

    return script


def demo_hand_script(side: str = "right") -> Callable[[float], Mapping[str, Any]]:
    """Hand-tracking version of the task (robot frame, for SyntheticHandSender): the hand
    follows the same waypoints; closure blends open -> pinch."""
    base = {"left": np.array([0.30, 0.20, 0.95]), "right": np.array([0.30, -0.20, 0.95])}[side]

    def script(t: float) -> dict[str, tuple[HandShape, F64, F64]]:
        d, closure = task_at(t)
        shape = interpolate(PRESETS["open"], PRESETS["pinch"], closure)
        return {side: (shape, base + d, IDENTITY.copy())}

    return script


class ControllerOperator:
    """Sends ``controller-data`` from a script at ``rate_hz`` over Socket.IO + TLS."""

    def __init__(
        self,
        url: str,
        token: str,
        *,
        cafile: str | Path | None = None,
        rate_hz: float = 90.0,
    ) -> None:
        self.url = url
        self.token = token
        self.cafile = cafile
        self.rate_hz = rate_hz
        self.sent = 0
        self.role: str | None = None
        self._session: aiohttp.ClientSession | None = None
        self.sio: socketio.AsyncClient | None = None

    async def connect(self) -> None:
        ctx = _ssl_context(self.cafile)
        self._session = aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx))
        self.sio = socketio.AsyncClient(http_session=self._session, reconnection=False)
        self.sio.on("role", self._on_role)
        await self.sio.connect(
            self.url, auth={"token": self.token}, transports=["websocket"], wait_timeout=10
        )

    async def _on_role(self, data: dict[str, str]) -> None:
        self.role = data.get("role")

    async def run(self, script: ControllerScript, duration_s: float) -> None:
        """Send frames for ``duration_s`` seconds on a fixed schedule."""
        assert self.sio is not None, "connect() first"
        period = 1.0 / self.rate_hz
        t0 = time.monotonic()
        k = 0
        while True:
            t = time.monotonic() - t0
            if t > duration_s:
                break
            frame = controller_frame(self.sent, script(t))
            await self.sio.emit("controller-data", json.dumps(frame, separators=(",", ":")))
            self.sent += 1
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - time.monotonic()))

    async def close(self) -> None:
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


async def run_demo_operator(
    host: str,
    port: int,
    udp_port: int,
    token: str,
    *,
    cafile: str | Path | None,
    engage: Callable[[str, bool], Any] | None = None,
    side: str = "right",
    hands: bool = True,
) -> OperatorReport:
    """The demo: the task with the controller, then with hand tracking over UDP.

    ``engage(side, on)`` engages the arm for the hand phase (the daemon's API); hand-mode
    engagement by gesture is covered by the teleop tests.
    """
    report = OperatorReport()
    op = ControllerOperator(f"https://{host}:{port}", token, cafile=cafile)
    await op.connect()
    try:
        duration = 0.5 + TASK_DURATION_S + 1.0
        await op.run(demo_controller_script(side), duration)
        report.controller_frames = op.sent
        report.phases.append("controller")
    finally:
        await op.close()
    if not hands:
        return report
    # controller gone: after the stale timeout the arm falls back to the hand (auto mode)
    sender = SyntheticHandSender(host, udp_port, token=token, script=demo_hand_script(side))
    await sender.start()
    try:
        await asyncio.sleep(0.5)
        if engage is not None:
            await _maybe_await(engage(side, True))
        await asyncio.sleep(TASK_DURATION_S)
        if engage is not None:
            await _maybe_await(engage(side, False))
        await asyncio.sleep(0.3)
        report.hand_packets = sender.sent
        report.phases.append("hand")
    finally:
        await sender.close()
    return report


async def _maybe_await(x: Any) -> Any:
    if asyncio.iscoroutine(x) or isinstance(x, asyncio.Future):
        return await x
    return x


def _ssl_context(cafile: str | Path | None) -> ssl.SSLContext:
    if cafile is not None:
        return ssl.create_default_context(cafile=str(cafile))
    return ssl.create_default_context()


def api_engage(
    host: str, port: int, token: str, *, cafile: str | Path | None
) -> Callable[[str, bool], Any]:
    """An ``engage(side, on)`` that asks the daemon over HTTPS (``POST /api/engage``).

    Raises ``RuntimeError`` when the daemon answers with anything but 200.
    """

    async def engage(side: str, on: bool) -> None:
        url = f"https://{host}:{port}/api/engage"
        conn = aiohttp.TCPConnector(ssl=_ssl_context(cafile))
        async with (
            aiohttp.ClientSession(connector=conn) as session,
            session.post(
                url,
                json={"arm": side, "engaged": on},
                headers={"Authorization": f"Bearer {token}"},
            ) as resp,
        ):
            if resp.status != 200:
                raise RuntimeError(f"POST /api/engage: {resp.status} {await resp.text()}")

    return engage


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
                engage=api_engage(host, port, token, cafile=cafile),
                hands=hands,
            )
        )
    except BaseException as exc:  # reported to the parent, which raises it there
        conn.send(f"{type(exc).__name__}: {exc}")
        raise
    conn.send(report)
