"""Feedback for the operator in the headset, on the scene channel's subscribers.

:class:`FeedbackChannel` sends to the clients in the scene room (``scene-subscribe``):

- ``scene-targets`` (binary, :mod:`mirrorlimb.wire.scene_targets`): per arm the teleop target
  and whether the arm reached it, ``TARGETS_RATE_HZ`` times a second to the controller's page
  when the control loop published a new snapshot; the page draws a ghost wrist at a target
  not reached;
- ``hud`` (JSON, ``HUD_RATE_HZ``): the HUD's subset of the status (arms, recording, input
  health, task), from the ``hud_state`` callable;
- ``haptic`` (JSON ``{side, kind}``): cues queued by :meth:`queue_haptic` (thread-safe; the
  control thread queues engage/release/contact, the API record start/stop), sent at the next
  ``TARGETS_RATE_HZ`` step.

- ``camera-frame`` (binary JPEG): the newest image of the panel camera (the robot's head
  camera, rendered by the :class:`~mirrorlimb.sim.cameras.CameraRig`), to the clients that
  asked with ``camera-subscribe`` ``{"on": true}`` (answered ``camera-info`` ``{camera,
  width, height, rate_hz}``, or ``{camera: null}`` when the robot has no camera or cameras
  are off); ``{"on": false}`` stops it. Images come from :meth:`offer_camera` (any thread),
  at most ``CAMERA_MAX_HZ`` a second.

Observers (every subscribed page but the controller's) get ``scene-targets`` and ``hud``
through the scene channel's observer fan-out (:class:`~mirrorlimb.transport.scene.
ObserverFanout`), in their turns: targets at the scene's observer rate (15 Hz), the HUD at
``HUD_RATE_HZ``; each time the newest, never one twice.

This module never touches MuJoCo or the control loop's state directly.
"""

from __future__ import annotations

import asyncio
import logging
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from mirrorlimb.control.feedback import ArmTargets
from mirrorlimb.transport.scene import SceneChannel, SenderTask
from mirrorlimb.wire.scene_targets import TargetEncoder

log = logging.getLogger(__name__)

EVENT_TARGETS = "scene-targets"
EVENT_HUD = "hud"
EVENT_HAPTIC = "haptic"
EVENT_CAMERA_SUBSCRIBE = "camera-subscribe"
EVENT_CAMERA_INFO = "camera-info"
EVENT_CAMERA_FRAME = "camera-frame"
CAMERA_ROOM = "camera"
#: camera frames to the headset at most this often (the rig may render faster for episodes)
CAMERA_MAX_HZ = 15.0
TARGETS_RATE_HZ = 30.0
HUD_RATE_HZ = 5.0
MAX_QUEUED_HAPTICS = 32


class FeedbackChannel(SenderTask):
    """``scene-targets``, ``hud`` and ``haptic`` to ``scene``'s subscribers (see the module
    docstring)."""

    TASK_NAME = "feedback"

    def __init__(
        self,
        scene: SceneChannel,
        targets: ArmTargets,
        hud_state: Callable[[], dict[str, Any]],
        *,
        camera_info: dict[str, Any] | None = None,
    ) -> None:
        self.scene = scene
        self.targets = targets
        self._hud_state = hud_state
        self._encoder = TargetEncoder(targets.sides)
        n = targets.n
        self._flags = np.zeros(n, dtype=np.uint8)
        self._pos = np.zeros((n, 3))
        self._quat = np.zeros((n, 4))
        # deque.append / popleft are atomic: the control thread appends, the loop pops
        self._haptics: deque[tuple[str, str]] = deque(maxlen=MAX_QUEUED_HAPTICS)
        self._task: asyncio.Task[None] | None = None
        self.sent = {EVENT_TARGETS: 0, EVENT_HUD: 0, EVENT_HAPTIC: 0, EVENT_CAMERA_FRAME: 0}
        self.camera_info: dict[str, Any] = camera_info or {"camera": None}
        self._camera_sids: set[str] = set()
        self._camera_jpeg: bytes | None = None  # newest image (replaced whole: atomic)
        self._camera_seq = 0
        web = scene.web
        web.sio.on(EVENT_CAMERA_SUBSCRIBE, self._camera_subscribe)
        web.disconnect_hooks.append(self._camera_sids.discard)

    @property
    def camera_viewers(self) -> int:
        """How many clients want camera frames (read by the control thread: render or not)."""
        return len(self._camera_sids)

    def offer_camera(self, jpeg: bytes) -> None:
        """The panel camera's newest image (any thread); sent at the next step."""
        self._camera_jpeg = jpeg
        self._camera_seq += 1

    async def _camera_subscribe(self, sid: str, data: Any = None) -> None:
        web = self.scene.web
        if sid not in web.client_sids:
            return
        on = not (isinstance(data, dict) and data.get("on") is False)
        if on and self.camera_info.get("camera") is not None:
            self._camera_sids.add(sid)
            await web.sio.enter_room(sid, CAMERA_ROOM)
        else:
            self._camera_sids.discard(sid)
            await web.sio.leave_room(sid, CAMERA_ROOM)
        await web.sio.emit(EVENT_CAMERA_INFO, {**self.camera_info, "on": on}, to=sid)

    def queue_haptic(self, side: str, kind: str) -> None:
        """Queue a cue (any thread; rate limiting is the caller's)."""
        self._haptics.append((side, kind))

    def encode_targets(self, last_seq: int) -> tuple[int, bytes | None]:
        """The newest targets as a message, or None when not newer than ``last_seq``."""
        seq = self.targets.read_into(self._flags, self._pos, self._quat)
        if seq == 0 or seq == last_seq:
            return last_seq, None
        return seq, self._encoder.encode(seq, self._flags, self._pos, self._quat)

    def hud(self) -> dict[str, Any]:
        return self._hud_state()

    def snapshot(self) -> dict[str, Any]:
        return {
            "sent": dict(self.sent),
            "queued_haptics": len(self._haptics),
            "camera_viewers": len(self._camera_sids),
        }

    async def _emit_controller(self, event: str, data: Any) -> None:
        if await self.scene.emit_controller(event, data):
            self.sent[event] += 1

    async def _emit(self, event: str, data: Any, room: str) -> None:
        await self.scene.web.sio.emit(event, data, room=room)
        self.sent[event] += 1

    async def _sender(self) -> None:
        period_s = 1.0 / TARGETS_RATE_HZ
        hud_every = max(1, round(TARGETS_RATE_HZ / HUD_RATE_HZ))
        observers = self.scene.observers
        # the HUD on every n-th of an observer's turns (15 Hz / 5 Hz)
        hud_turns = max(1, round(self.scene.observer_rate_hz / HUD_RATE_HZ))
        loop = asyncio.get_running_loop()
        next_t = loop.time()
        last_seq = 0
        last_camera = 0
        camera_next_t = 0.0
        step = 0
        while True:
            next_t += period_s
            delay = next_t - loop.time()
            if delay < -period_s:
                next_t = loop.time()
            await asyncio.sleep(max(0.0, delay))
            step += 1
            try:
                cam_seq, jpeg = self._camera_seq, self._camera_jpeg
                fresh = cam_seq != last_camera and jpeg is not None
                if self._camera_sids and fresh and loop.time() >= camera_next_t:
                    last_camera = cam_seq
                    camera_next_t = loop.time() + 1.0 / CAMERA_MAX_HZ
                    await self._emit(EVENT_CAMERA_FRAME, jpeg, CAMERA_ROOM)
            except Exception:
                log.exception("camera-frame send failed")
            if not self.scene.subscribers:
                self._haptics.clear()
                continue
            try:
                while self._haptics:  # the operator's controllers only
                    side, kind = self._haptics.popleft()
                    await self._emit_controller(EVENT_HAPTIC, {"side": side, "kind": kind})
                last_seq, msg = self.encode_targets(last_seq)
                if msg is not None:
                    await self._emit_controller(EVENT_TARGETS, msg)
                    observers.post(EVENT_TARGETS, msg)  # written in the observers' turns
                if step % hud_every == 0:
                    hud = self._hud_state()
                    await self._emit_controller(EVENT_HUD, hud)
                    observers.post(EVENT_HUD, hud, every=hud_turns)
            except Exception:
                log.exception("feedback send failed")
