"""The simulated scene for the headset page, on the page's server.

:class:`SceneChannel` attaches to a :class:`~mirrorlimb.transport.web.WebServer` (before it
starts) and adds

- ``GET /api/scene.glb``: the scene exported once (:mod:`mirrorlimb.sim.scene_export`), with
  a content-hash ``ETag``; ``If-None-Match`` with it answers 304. Token required like every
  ``/api/`` route;
- Socket.IO ``scene-subscribe`` (page -> server, no payload): the client joins the scene room
  and is answered ``scene-info`` (JSON: GLB path and ETag, the body list in stream order, the
  arms' end-effector sites, the teleop's ``motion_scale``, the placement settings, the stream
  rate and format);
- Socket.IO ``scene-poses`` (server -> subscribed clients): the newest body poses, binary
  (:mod:`mirrorlimb.wire.scene_poses`), ``rate_hz`` times a second while someone is subscribed and
  the control loop has published a new snapshot.

Poses come from :class:`~mirrorlimb.sim.scene_export.BodyPoses`, which the control thread fills;
this module never touches MuJoCo.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from aiohttp import web

from mirrorlimb.sim.scene_export import BodyPoses, SceneExport
from mirrorlimb.transport.web import WebServer
from mirrorlimb.wire import scene_poses as pose_stream

log = logging.getLogger(__name__)

ROUTE_GLB = "/api/scene.glb"
EVENT_SUBSCRIBE = "scene-subscribe"
EVENT_INFO = "scene-info"
EVENT_POSES = "scene-poses"
ROOM = "scene"
GLB_MIME = "model/gltf-binary"


class SenderTask:
    """The life cycle of a channel's one sending task: :meth:`start` after the server started,
    :meth:`close` to stop; both idempotent. Subclasses define ``_sender`` and ``TASK_NAME``."""

    TASK_NAME = "sender"
    _task: asyncio.Task[None] | None = None

    async def _sender(self) -> None:
        raise NotImplementedError

    async def start(self) -> None:
        """Start sending (idempotent)."""
        if self._task is None:
            self._task = asyncio.create_task(self._sender(), name=self.TASK_NAME)

    async def close(self) -> None:
        """Stop sending (idempotent)."""
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


class SceneChannel(SenderTask):
    """GLB route, ``scene-info`` and the ``scene-poses`` stream on ``web`` (see the module
    docstring). ``extra_info`` is merged into ``scene-info`` (``motion_scale``, placement).
    ``wall_ms`` stamps messages (Unix ms, float)."""

    TASK_NAME = "scene-poses"

    def __init__(
        self,
        web_server: WebServer,
        export: SceneExport,
        poses: BodyPoses,
        *,
        rate_hz: float,
        observer_rate_hz: float | None = None,
        extra_info: Mapping[str, Any] | None = None,
        wall_ms: Callable[[], float] = lambda: time.time() * 1e3,
    ) -> None:
        if rate_hz <= 0:
            raise ValueError(f"rate_hz = {rate_hz}: must be > 0 (0 means no SceneChannel)")
        if poses.n != len(export.bodies):
            raise ValueError(f"{poses.n} poses for {len(export.bodies)} scene bodies")
        self.web = web_server
        self.export = export
        self.poses = poses
        self.rate_hz = rate_hz
        # observers (every page but the controller's) get every n-th message
        self.observer_every = max(1, round(rate_hz / (observer_rate_hz or rate_hz)))
        self._wall_ms = wall_ms
        self._encoder = pose_stream.PoseEncoder(poses.n)
        self._pos = np.zeros((poses.n, 3))
        self._quat = np.zeros((poses.n, 4))
        self._info: dict[str, Any] = {
            "version": pose_stream.VERSION,
            "glb": ROUTE_GLB,
            **export.info(),
            "rate_hz": rate_hz,
            "position_unit_m": pose_stream.POSITION_UNIT_M,
            "quat_scale": pose_stream.QUAT_SCALE,
            **(extra_info or {}),
        }
        self._task: asyncio.Task[None] | None = None
        self._subscribers: set[str] = set()
        self.sent = 0
        self.bytes_sent = 0
        web_server.app.router.add_get(ROUTE_GLB, self._glb)
        web_server.sio.on(EVENT_SUBSCRIBE, self._subscribe)
        # Socket.IO leaves rooms by itself on disconnect; the set only mirrors the room.
        web_server.disconnect_hooks.append(self._subscribers.discard)

    async def emit(self, event: str, data: Any, *, observers: bool = True) -> int:
        """Send ``event`` to the subscribed controller page, and to the subscribed observers
        when ``observers``; returns how many clients it went to."""
        subs = self._subscribers
        ctl = self.web.controller_sid
        sio = self.web.sio
        n = 0
        if ctl is not None and ctl in subs:
            await sio.emit(event, data, to=ctl)
            n = 1
        others = len(subs) - n
        if observers and others > 0:
            await sio.emit(event, data, room=ROOM, skip_sid=ctl)
            n += others
        return n

    @property
    def subscribers(self) -> int:
        """How many clients are in the scene room."""
        return len(self._subscribers)

    @property
    def info(self) -> dict[str, Any]:
        return dict(self._info)

    def snapshot(self) -> dict[str, Any]:
        return {
            "subscribers": len(self._subscribers),
            "messages": self.sent,
            "bytes": self.bytes_sent,
            "message_bytes": pose_stream.message_bytes(self.poses.n),
            "rate_hz": self.rate_hz,
            "observer_rate_hz": self.rate_hz / self.observer_every,
            "triangles": self.export.triangles,
            "glb_bytes": len(self.export.glb),
        }

    async def _glb(self, request: web.Request) -> web.StreamResponse:
        etag = self.export.etag
        headers = {"ETag": etag, "Cache-Control": "private, no-cache"}
        if etag in (t.strip() for t in request.headers.get("If-None-Match", "").split(",")):
            return web.Response(status=304, headers=headers)
        return web.Response(body=self.export.glb, content_type=GLB_MIME, headers=headers)

    async def _subscribe(self, sid: str, data: Any = None) -> None:
        if sid not in self.web.client_sids:
            return
        self._subscribers.add(sid)
        await self.web.sio.enter_room(sid, ROOM)
        await self.web.sio.emit(EVENT_INFO, self._info, to=sid)

    def encode_latest(self, last_seq: int) -> tuple[int, bytes | None]:
        """The newest snapshot as a message, or None when it is not newer than ``last_seq``."""
        seq, _t_ns, sim_t, flags = self.poses.read_into(self._pos, self._quat)
        if seq == 0 or seq == last_seq:
            return last_seq, None
        msg = self._encoder.encode(seq, flags, self._wall_ms(), sim_t, self._pos, self._quat)
        return seq, msg

    async def _sender(self) -> None:
        period_s = 1.0 / self.rate_hz
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        last_seq = 0
        step = 0
        while True:
            next_t += period_s
            delay = next_t - loop.time()
            if delay < -period_s:  # fell behind (a stalled loop): restart the grid
                next_t = loop.time()
            await asyncio.sleep(max(0.0, delay))
            step += 1
            if not self._subscribers:
                continue
            pacer = self.web.pacer
            if pacer is not None and (d := pacer.delay_ns(100_000)) > 0:
                await asyncio.sleep(d / 1e9)
            try:
                last_seq, msg = self.encode_latest(last_seq)
                if msg is None:
                    continue
                to = await self.emit(EVENT_POSES, msg, observers=step % self.observer_every == 0)
            except Exception:
                log.exception("scene-poses send failed")
                continue
            self.sent += 1
            self.bytes_sent += len(msg) * to
