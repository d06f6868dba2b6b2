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
  (:mod:`mirrorlimb.wire.scene_poses`), ``rate_hz`` times a second to the controller's page
  while it is subscribed and the control loop has published a new snapshot; to every other
  subscribed page (an observer) at ``observer_rate_hz``, through the :class:`ObserverFanout`.

Observers are spread over the pose ticks: each is in one of ``observer_every`` groups and each
tick is one group's turn, so a tick writes to about ``1/observer_every`` of them instead of
every ``observer_every``-th tick writing to all. A turn is written in chunks of
``FANOUT_CHUNK`` observers by a task of its own (the controller's page never waits for it),
and a chunk starts only when no control step is running, requested or due
(:class:`~mirrorlimb.priority.TickPacer`) and, while input streams in, in the quiet right after
a step on input, when the next input is furthest away: while the event loop's thread holds the
interpreter lock writing to observers, a control step woken by input waits for it. The
feedback channel (:mod:`mirrorlimb.transport.feedback`) hands its observer messages (targets,
HUD) to the same fan-out, which writes them in the same turns.

Poses come from :class:`~mirrorlimb.sim.scene_export.BodyPoses`, which the control thread fills;
this module never touches MuJoCo.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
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
#: observers written per send call of a fan-out turn (the fan-out looks for room between
#: control steps before each chunk: an input step woken meanwhile waits at most one chunk)
FANOUT_CHUNK = 4
#: the room a chunk asks the pacer for (a chunk of poses, targets and HUD: ~0.2 ms here)
FANOUT_NEED_NS = 300_000
#: the longest a turn's chunks wait for room in all, in scene periods (a control thread that
#: is always busy delays observers by at most this, and no turn runs into the next)
FANOUT_WAIT_PERIODS = 0.5
#: while input streams in (a control step on input began less than ``FANOUT_INPUT_GONE_NS``
#: ago), chunks start only in the quiet after such a step: at most this long after it began.
#: Input comes at the headset's frame rate (90 Hz: every 11 ms), so the next one is furthest.
FANOUT_AFTER_STEP_NS = 5_000_000
FANOUT_INPUT_GONE_NS = 30_000_000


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


@dataclass(eq=False)
class _Observer:
    sid: str
    group: int
    slot: int  # its place in the group (the lowest free): spreads streams with every > 1
    seen: dict[str, int] = field(default_factory=dict)  # event -> the last post it got
    due_turn: dict[str, int] = field(default_factory=dict)  # event -> its next due turn

    def wants(self, event: str, post: int, turn: int, every: int) -> bool:
        """Whether post ``post`` of ``event`` is new to it and its group's turn ``turn`` is
        (or is past) its turn for ``event``; the first one by slot, so that a group's
        observers take turns."""
        if self.seen.get(event) == post:
            return False
        nxt = self.due_turn.get(event)
        return (turn + self.slot) % every == 0 if nxt is None else turn >= nxt

    def got(self, event: str, post: int, turn: int, every: int) -> None:
        self.seen[event] = post
        self.due_turn[event] = turn + every


class ObserverFanout(SenderTask):
    """The observers' share of the scene channel's streams, spread over its ticks.

    Each observer is in one of ``groups`` groups, assigned when it joins (the smallest group,
    and in it the lowest free slot) and kept until it leaves: observers joining and leaving
    never move the others, so every observer keeps its rate. :meth:`turn` (the scene's tick)
    hands a group its turn with that tick's poses message; the fan-out task then writes, to the
    group's observers, that message and the newest of every stream :meth:`post`-ed since each
    observer's last turn (posted with ``every`` > 1: on every ``every``-th of an observer's
    turns, the group's observers spread over those by slot). Turns are written oldest first; a
    group whose previous turn is still waiting (a loop far behind) has it replaced by the new
    one. The controller's page (``web.controller_sid``) is skipped: it has its own full-rate
    stream.
    """

    TASK_NAME = "scene-observers"

    def __init__(self, web_server: WebServer, groups: int, period_s: float) -> None:
        self.web = web_server
        self.groups = max(1, groups)
        self.max_wait_s = FANOUT_WAIT_PERIODS * period_s
        self._members: list[dict[str, _Observer]] = [{} for _ in range(self.groups)]
        self._by_sid: dict[str, _Observer] = {}
        self._turns = [0] * self.groups  # turns written per group
        self._due: dict[int, tuple[str, Any]] = {}  # group -> (event, data), oldest first
        self._posts: dict[str, tuple[int, Any, int]] = {}  # event -> (post count, data, every)
        self._ready = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self.sent: dict[str, int] = {}  # event -> messages written (one per observer)
        self.bytes_sent: dict[str, int] = {}  # event -> bytes of binary messages written
        self.turns = 0
        self.coalesced = 0  # turns replaced before they were written
        self.waits = 0  # chunks that waited for room between control steps
        self.largest_turn = 0  # the most observers one turn wrote to

    # -- membership (the scene room's, mirrored) -----------------------------------------------

    def add(self, sid: str) -> None:
        """``sid`` subscribed (idempotent)."""
        if sid in self._by_sid:
            return
        group = min(range(self.groups), key=lambda g: len(self._members[g]))
        members = self._members[group]
        taken = {ob.slot for ob in members.values()}
        ob = _Observer(sid, group, next(k for k in range(len(members) + 1) if k not in taken))
        members[sid] = ob
        self._by_sid[sid] = ob

    def discard(self, sid: str) -> None:
        """``sid`` left (idempotent)."""
        ob = self._by_sid.pop(sid, None)
        if ob is not None:
            del self._members[ob.group][sid]

    def group_of(self, sid: str) -> tuple[int, int] | None:
        """(group, slot) of a member, None if it is none."""
        ob = self._by_sid.get(sid)
        return None if ob is None else (ob.group, ob.slot)

    @property
    def group_sizes(self) -> list[int]:
        return [len(m) for m in self._members]

    def __len__(self) -> int:
        return len(self._by_sid)

    # -- what to send --------------------------------------------------------------------------

    def post(self, event: str, data: Any, every: int = 1) -> None:
        """The newest message of ``event`` for observers, written at their next turn (or every
        ``every``-th turn); a newer post replaces one not yet written."""
        count = self._posts[event][0] + 1 if event in self._posts else 1
        self._posts[event] = (count, data, max(1, every))

    def turn(self, group: int, event: str, data: Any) -> None:
        """Group ``group`` (mod ``groups``) is due ``event`` with ``data`` (and the posts)."""
        group %= self.groups
        if not self._members[group]:
            return
        if group in self._due:
            self.coalesced += 1
        self._due[group] = (event, data)
        self._ready.set()

    def snapshot(self) -> dict[str, Any]:
        return {
            "observers": len(self._by_sid),
            "groups": self.group_sizes,
            "turns": self.turns,
            "coalesced": self.coalesced,
            "waits": self.waits,
            "largest_turn": self.largest_turn,
            "sent": dict(self.sent),
        }

    # -- writing -------------------------------------------------------------------------------

    async def _sender(self) -> None:
        while True:
            await self._ready.wait()
            self._ready.clear()
            while self._due:
                group = next(iter(self._due))
                event, data = self._due.pop(group)
                try:
                    await self._write_turn(group, event, data)
                except Exception:
                    log.exception("observer fan-out failed")

    async def _write_turn(self, group: int, event: str, data: Any) -> None:
        ctl = self.web.controller_sid
        turn = self._turns[group]
        self._turns[group] += 1
        obs = [ob for ob in self._members[group].values() if ob.sid != ctl]
        if not obs:
            return
        self.turns += 1
        self.largest_turn = max(self.largest_turn, len(obs))
        posts = list(self._posts.items())
        deadline = asyncio.get_running_loop().time() + self.max_wait_s
        for start in range(0, len(obs), FANOUT_CHUNK):
            if start:
                await asyncio.sleep(0)  # the last chunk's writers run before the next
            await self._room(deadline)
            # who left, or took the controller's role (its own stream), while this turn waited
            ctl = self.web.controller_sid
            chunk = [
                ob
                for ob in obs[start : start + FANOUT_CHUNK]
                if ob.sid in self._by_sid and ob.sid != ctl
            ]
            if not chunk:
                continue
            await self._send(event, data, [ob.sid for ob in chunk])
            for name, (count, post, every) in posts:
                due = [ob for ob in chunk if ob.wants(name, count, turn, every)]
                if due:
                    await self._send(name, post, [ob.sid for ob in due])
                    for ob in due:
                        ob.got(name, count, turn, every)

    async def _send(self, event: str, data: Any, to: list[str]) -> None:
        await self.web.sio.emit(event, data, to=to)
        self.sent[event] = self.sent.get(event, 0) + len(to)
        if isinstance(data, bytes):
            self.bytes_sent[event] = self.bytes_sent.get(event, 0) + len(data) * len(to)

    async def _room(self, deadline: float) -> None:
        """Wait until no control step is running, requested or due within
        ``FANOUT_NEED_NS`` and, while input streams in, it is the quiet after a step on input
        (``FANOUT_AFTER_STEP_NS``); or until ``deadline`` (the loop's clock)."""
        pacer = self.web.pacer
        if pacer is None:
            return
        loop = asyncio.get_running_loop()
        waited = False
        while loop.time() < deadline:
            d = pacer.delay_ns(FANOUT_NEED_NS)
            if d <= 0:
                since = time.monotonic_ns() - pacer.taken_ns
                if since < FANOUT_AFTER_STEP_NS or since > FANOUT_INPUT_GONE_NS:
                    break
                d = 1_000_000  # until the next input's step has run
            waited = True
            # uvloop's timers have 1 ms resolution; a shorter sleep would be no sleep at all
            await asyncio.sleep(max(d / 1e9, 0.001))
        if waited:
            self.waits += 1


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
        # observers (every page but the controller's) get every n-th message: each observer in
        # one of n groups, one group's turn per tick
        self.observer_every = max(1, round(rate_hz / (observer_rate_hz or rate_hz)))
        self.observer_rate_hz = rate_hz / self.observer_every
        self.observers = ObserverFanout(web_server, self.observer_every, 1.0 / rate_hz)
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
        web_server.disconnect_hooks.append(self._unsubscribe)

    def _unsubscribe(self, sid: str) -> None:
        self._subscribers.discard(sid)
        self.observers.discard(sid)

    async def start(self) -> None:
        await super().start()
        await self.observers.start()

    async def close(self) -> None:
        await super().close()
        await self.observers.close()

    async def emit_controller(self, event: str, data: Any) -> bool:
        """Send ``event`` to the controller's page if it is subscribed; whether it was.
        Observers get theirs through :attr:`observers` (:meth:`ObserverFanout.post`)."""
        ctl = self.web.controller_sid
        if ctl is None or ctl not in self._subscribers:
            return False
        await self.web.sio.emit(event, data, to=ctl)
        return True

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
            # pose messages written (to the controller's page and to each observer), bytes
            "messages": self.sent + self.observers.sent.get(EVENT_POSES, 0),
            "bytes": self.bytes_sent + self.observers.bytes_sent.get(EVENT_POSES, 0),
            "message_bytes": pose_stream.message_bytes(self.poses.n),
            "rate_hz": self.rate_hz,
            "observer_rate_hz": self.observer_rate_hz,
            "fanout": self.observers.snapshot(),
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
        self.observers.add(sid)  # every subscriber: whoever controls is skipped when due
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
                if await self.emit_controller(EVENT_POSES, msg):
                    self.sent += 1
                    self.bytes_sent += len(msg)
                # this tick's group of observers, written by the fan-out's own task
                self.observers.turn(step, EVENT_POSES, msg)
            except Exception:
                log.exception("scene-poses send failed")
