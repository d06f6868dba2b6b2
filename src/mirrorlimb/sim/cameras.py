"""Camera images for episodes: offscreen rendering and JPEG encoding on a thread of their own.

The control thread calls :meth:`CameraRig.offer` once per tick with the simulation's MjData. The
call is cheap: unless a frame is due (``record.camera_rate_hz``) it returns at once; when one is
due and the camera thread is idle it copies the positions needed to draw the scene (``qpos``
and mocap poses; a few hundred bytes) into a preallocated buffer and wakes the thread. The
camera thread owns its own ``MjData`` and ``mujoco.Renderer`` (the control thread never touches
OpenGL), computes the kinematics, renders every camera, JPEG-encodes each image and hands it to
the sink (``Recorder.write_image``) with the log time of the offer whose state it shows.

Frames are scheduled on a grid of ``1 / camera_rate_hz`` from the first offer. A slot that comes
due while the thread is still busy stays pending and is served by the first offer after the
thread is free (its image shows that offer's state, with that offer's time; counted ``late``);
a slot still pending when the next one comes due is dropped (``dropped_busy``). Rendering never
slows the control loop down: the rig delivers ``min(rate, what this machine sustains)`` frames
per second and counts the rest.

A renderer that cannot be created (no EGL, no GPU driver) is logged once and disables the rig;
offers then count their slots as ``dropped_disabled`` and nothing else happens.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Any, Final, Protocol

import mujoco
import numpy as np
import simplejpeg
from numpy.typing import NDArray

from mirrorlimb import priority
from mirrorlimb.config import RecordConfig
from mirrorlimb.errors import ConfigError
from mirrorlimb.logs import RateLimitedLog
from mirrorlimb.sim.gl import ensure_headless_gl

log = logging.getLogger(__name__)

NS_PER_S: Final = 1_000_000_000

#: ``sink(camera, log_time_ns, jpeg, frame_id) -> accepted`` (signature of
#: :meth:`mirrorlimb.episodes.writer.Recorder.write_image`). Called on the camera thread.
ImageSink = Callable[[str, int, bytes, str], bool]


class RendererLike(Protocol):
    """The part of :class:`mujoco.Renderer` the rig uses (tests may pass a fake)."""

    def update_scene(self, data: mujoco.MjData, camera: Any = ...) -> None: ...

    def render(self, *, out: NDArray[np.uint8] | None = None) -> NDArray[np.uint8]: ...

    def close(self) -> None: ...


#: ``factory(model, height_px, width_px) -> renderer``; called once, on the camera thread.
RendererFactory = Callable[[mujoco.MjModel, int, int], RendererLike]


def default_renderer(model: mujoco.MjModel, height: int, width: int) -> RendererLike:
    """A :class:`mujoco.Renderer` with headless EGL selected when there is no display."""
    ensure_headless_gl()
    r: RendererLike = mujoco.Renderer(model, height=height, width=width)
    return r


#: Nice value of the camera thread (Linux: per thread). The software rasteriser's worker
#: threads, created with the renderer on this thread, inherit it, so the control thread wins
#: the CPU whenever it is runnable.
CAMERA_THREAD_NICE: Final = 10


def _percentiles_ms(values_ns: Sequence[int]) -> dict[str, float]:
    if not values_ns:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    a = np.asarray(values_ns, dtype=np.float64) / 1e6
    return {
        "p50": round(float(np.percentile(a, 50)), 3),
        "p99": round(float(np.percentile(a, 99)), 3),
        "max": round(float(a.max()), 3),
    }


class CameraRig:
    """Renders the robot's cameras at ``config.camera_rate_hz`` off the control thread.

    Args:
        model: the robot's compiled model (``Sim.model``). Shared and only read, except that
            ``model.vis.global_.offwidth/offheight`` are raised to the image size if smaller
            (the offscreen buffer size; physics does not use it).
        config: ``camera_rate_hz`` (0 = off: no thread, nothing rendered), ``camera_width`` x
            ``camera_height`` px, ``jpeg_quality``, ``cameras`` (empty = all of the model's).
        sink: receives each JPEG on the camera thread; its return value (accepted or not) is
            counted. It must not block for long: while it runs, frames are dropped.
        cameras: overrides ``config.cameras`` when given.
        renderer_factory: how the renderer is made (default :func:`default_renderer`).
        window: how many recent render/encode durations :meth:`stats` summarises.

    Raises:
        ConfigError: a camera name the model does not have.

    Lifecycle: :meth:`start` (creates the thread and the renderer), :meth:`offer` per control
    tick, :meth:`stats` from any thread, :meth:`close` (idempotent; joins the thread).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        config: RecordConfig,
        sink: ImageSink,
        *,
        cameras: Sequence[str] | None = None,
        renderer_factory: RendererFactory = default_renderer,
        window: int = 512,
    ) -> None:
        self.model = model
        self.config = config
        self.cpus: frozenset[int] | None = None  # the render thread's CPUs (None: inherited)
        self._sink = sink
        self._factory = renderer_factory
        available = tuple(
            mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(model.ncam)
        )
        wanted = tuple(cameras) if cameras is not None else tuple(config.cameras)
        if not wanted:
            wanted = available
        for name in wanted:
            if name not in available:
                raise ConfigError(
                    f"record.cameras: no camera {name!r} in this robot; "
                    f"cameras: {', '.join(available) or '(none)'}"
                )
        self.cameras: tuple[str, ...] = wanted
        self.rate_hz = float(config.camera_rate_hz)
        self.width_px = int(config.camera_width)
        self.height_px = int(config.camera_height)
        self.period_ns = round(NS_PER_S / self.rate_hz) if self.rate_hz > 0 else 0
        #: False when the rate is 0, there is no camera, or the renderer failed.
        self.enabled = self.rate_hz > 0 and bool(self.cameras)
        self.frame_ids: tuple[str, ...] = tuple(c + "_camera" for c in self.cameras)

        # handover buffer: written by the control thread only while the camera thread is idle
        self._qpos = np.zeros(model.nq)
        self._mocap_pos = np.zeros((model.nmocap, 3))
        self._mocap_quat = np.zeros((model.nmocap, 4))
        self._nmocap = int(model.nmocap)
        self._src: mujoco.MjData | None = None  # the MjData the views below belong to
        self._src_qpos = self._qpos
        self._src_mocap_pos = self._mocap_pos
        self._src_mocap_quat = self._mocap_quat
        self._job_t_ns = 0
        self._busy = False  # set by the control thread, cleared by the camera thread
        # A bare lock as a binary semaphore: held while the camera thread has nothing to do;
        # releasing it hands a frame set over (a third of the cost of Event.set()).
        self._go = threading.Lock()
        self._go.acquire()
        self._ready = threading.Event()
        self._stop = False
        self._thread: threading.Thread | None = None
        self._closed = False

        # schedule (control thread only)
        self._next_slot_ns: int | None = None
        self._grid_start_ns = 0
        self._slot_index = 0
        self._slot_ns = NS_PER_S / self.rate_hz if self.rate_hz > 0 else 0.0
        self._pending = False
        self._pending_fresh = False  # the pending slot came due in this very offer

        # counters: the first group is written by the control thread, the rest by the camera
        # thread; single writers, read by stats() from anywhere
        self.offers = 0
        self.slots = 0
        self.handed_over = 0
        self.late = 0
        self.dropped_busy = 0
        self.dropped_disabled = 0
        n = len(self.cameras)
        self.frame_sets = 0
        self._rendered = [0] * n
        self._encoded = [0] * n
        self._sent = [0] * n
        self._refused = [0] * n
        self._failed = [0] * n
        self._jpeg_bytes = [0] * n
        self.error: str | None = None
        self._stats_lock = threading.Lock()
        self._render_ns: list[deque[int]] = [deque(maxlen=window) for _ in range(n)]
        self._encode_ns: list[deque[int]] = [deque(maxlen=window) for _ in range(n)]
        self._set_ns: deque[int] = deque(maxlen=window)
        self._log = RateLimitedLog(log)

        if self.enabled:
            vis = model.vis.global_
            vis.offwidth = max(int(vis.offwidth), self.width_px)
            vis.offheight = max(int(vis.offheight), self.height_px)

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self, timeout_s: float = 30.0) -> bool:
        """Start the camera thread and wait until its renderer exists (or failed).

        Returns :attr:`enabled`. Idempotent; does nothing when the rig is off or closed. Creating
        the renderer uploads the meshes (about 0.1-1 s), so call it off the event loop.
        """
        if not self.enabled or self._thread is not None or self._closed:
            return self.enabled
        self._thread = threading.Thread(target=self._run, name="cameras", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            log.warning("cameras: renderer not ready after %.1f s; frames are dropped", timeout_s)
        return self.enabled

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the thread after its current frame and free the renderer (idempotent)."""
        self._closed = True
        self.enabled = False
        self._stop = True
        with contextlib.suppress(RuntimeError):  # already released: the thread is awake
            self._go.release()
        priority.join(self._thread, timeout_s)

    @property
    def running(self) -> bool:
        return priority.alive(self._thread)

    @property
    def busy(self) -> bool:
        """True while the camera thread works on a frame set."""
        return self._busy

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Block until the camera thread has finished its frame set (polls every 1 ms).

        For tests, benchmarks and a final frame before stopping; never call it from the
        control thread. Returns False on timeout.
        """
        deadline = time.monotonic() + timeout_s
        while self._busy and self.running:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
        return True

    # -- control thread -------------------------------------------------------------------------

    def offer(self, t_ns: int, data: mujoco.MjData) -> bool:
        """Offer the state of ``data`` at time ``t_ns`` (ns, the recorder's log-time clock).

        Returns True when a frame set was handed to the camera thread. Cheap when no frame is due
        (a comparison); a hand-over copies ``qpos`` (nq,) and the mocap poses. Never blocks.
        ``data`` must belong to a model with this rig's ``nq`` and ``nmocap``.
        """
        self.offers += 1
        if self.period_ns == 0 or self._closed:
            return False
        nxt = self._next_slot_ns
        if nxt is None or t_ns >= nxt:
            if self._pending:
                self.dropped_busy += 1  # superseded before the thread was free
            self._pending = True
            self._pending_fresh = True
            self.slots += 1
            if nxt is None or t_ns - nxt >= self.period_ns:
                # first offer, or offers paused for longer than a period: restart the grid
                self._grid_start_ns = t_ns
                self._slot_index = 0
            self._slot_index += 1
            # on the exact grid (no accumulated rounding): slot i at start + i / rate
            self._next_slot_ns = self._grid_start_ns + round(self._slot_index * self._slot_ns)
        elif not self._pending:
            return False
        fresh = self._pending_fresh
        self._pending_fresh = False
        if not self.enabled:
            self._pending = False
            self.dropped_disabled += 1
            return False
        if self._busy or not self._ready.is_set():
            return False
        if data is not self._src:
            self._bind(data)
        np.copyto(self._qpos, self._src_qpos)
        if self._nmocap:
            np.copyto(self._mocap_pos, self._src_mocap_pos)
            np.copyto(self._mocap_quat, self._src_mocap_quat)
        self._job_t_ns = t_ns
        self._pending = False
        if not fresh:
            self.late += 1
        self.handed_over += 1
        self._busy = True
        try:
            self._go.release()
        except RuntimeError:  # close() released it concurrently; the thread is stopping
            return False
        return True

    def _bind(self, data: mujoco.MjData) -> None:
        """Keep views of ``data``'s arrays: a binding's attribute access costs ~1 us warm and
        tens of us with cold caches, a view copy a fraction of that."""
        qpos, mocap_pos, mocap_quat = data.qpos, data.mocap_pos, data.mocap_quat
        if qpos.shape != self._qpos.shape or mocap_pos.shape != self._mocap_pos.shape:
            raise ValueError(
                f"MjData with nq={qpos.shape[0]}, nmocap={mocap_pos.shape[0]}: this rig's model "
                f"has nq={self._qpos.shape[0]}, nmocap={self._nmocap}"
            )
        self._src_qpos, self._src_mocap_pos, self._src_mocap_quat = qpos, mocap_pos, mocap_quat
        self._src = data

    # -- camera thread --------------------------------------------------------------------------

    def _run(self) -> None:
        priority.lower_current_thread(CAMERA_THREAD_NICE)
        if self.cpus:
            priority.set_current_thread_cpus(self.cpus)
        try:
            renderer = self._factory(self.model, self.height_px, self.width_px)
        except Exception as exc:
            self.error = f"{type(exc).__name__}: {exc}"
            self.enabled = False
            log.error("cameras disabled: cannot create an offscreen renderer (%s)", self.error)
            self._ready.set()
            return
        data = mujoco.MjData(self.model)
        images = [np.zeros((self.height_px, self.width_px, 3), np.uint8) for _ in self.cameras]
        views = []
        for name in self.cameras:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
            views.append(cam)
        self._ready.set()
        try:
            while not self._stop:
                self._go.acquire()
                if self._stop:
                    break
                if self._busy:
                    self._render_set(renderer, data, views, images)
                    self._busy = False
        finally:
            try:
                renderer.close()
            except Exception:  # freeing a broken GL context must not mask the real error
                log.exception("cameras: closing the renderer failed")

    def _render_set(
        self,
        renderer: RendererLike,
        data: mujoco.MjData,
        views: list[mujoco.MjvCamera],
        images: list[NDArray[np.uint8]],
    ) -> None:
        m = self.model
        t_set = time.perf_counter_ns()
        data.qpos[:] = self._qpos
        if m.nmocap:
            data.mocap_pos[:] = self._mocap_pos
            data.mocap_quat[:] = self._mocap_quat
        t_ns = self._job_t_ns
        # Only what drawing needs: body/geom poses, subtree centres (tracking cameras), camera
        # and light poses; no collision or dynamics.
        mujoco.mj_kinematics(m, data)
        mujoco.mj_comPos(m, data)
        mujoco.mj_camlight(m, data)
        if m.ntendon:
            mujoco.mj_tendon(m, data)
        if m.nflex:
            mujoco.mj_flex(m, data)
        quality = self.config.jpeg_quality
        for i, name in enumerate(self.cameras):
            t0 = time.perf_counter_ns()
            try:
                renderer.update_scene(data, camera=views[i])
                img = renderer.render(out=images[i])
            except Exception as exc:
                self._fail(i, "render", exc)
                continue
            t1 = time.perf_counter_ns()
            self._rendered[i] += 1
            try:
                jpeg = simplejpeg.encode_jpeg(img, quality=quality, colorspace="RGB")
            except Exception as exc:
                self._fail(i, "encode", exc)
                continue
            t2 = time.perf_counter_ns()
            self._encoded[i] += 1
            self._jpeg_bytes[i] += len(jpeg)
            with self._stats_lock:
                self._render_ns[i].append(t1 - t0)
                self._encode_ns[i].append(t2 - t1)
            try:
                accepted = self._sink(name, t_ns, jpeg, self.frame_ids[i])
            except Exception as exc:
                self._fail(i, "sink", exc)
                continue
            if accepted:
                self._sent[i] += 1
            else:
                self._refused[i] += 1
        self.frame_sets += 1
        with self._stats_lock:
            self._set_ns.append(time.perf_counter_ns() - t_set)

    def _fail(self, i: int, what: str, exc: Exception) -> None:
        self._failed[i] += 1
        self._log.warning(
            what,
            time.monotonic_ns(),
            "cameras: %s failed for %s: %s: %s",
            what,
            self.cameras[i],
            type(exc).__name__,
            exc,
        )

    # -- status ---------------------------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """Counters and recent timings (thread-safe; for status and benchmarks).

        ``slots`` frame times came due; ``handed_over`` went to the camera thread (``late`` of
        them after their slot, because the thread was busy then); ``dropped_busy`` were
        superseded while the thread was busy; ``dropped_disabled`` came due with the rig
        disabled. Per camera: ``rendered``, ``encoded``, ``sent`` (sink accepted), ``refused``
        (sink returned False, e.g. not recording), ``failed`` (render/encode/sink raised),
        ``jpeg_kb_mean``, ``render_ms`` and ``encode_ms`` ({p50, p99, max} over the last
        ``window`` frames). ``frame_set_ms``: state copy + kinematics + all cameras.
        """
        with self._stats_lock:
            render = [list(d) for d in self._render_ns]
            encode = [list(d) for d in self._encode_ns]
            sets = list(self._set_ns)
        per_camera: dict[str, Any] = {}
        for i, name in enumerate(self.cameras):
            enc = self._encoded[i]
            per_camera[name] = {
                "rendered": self._rendered[i],
                "encoded": enc,
                "sent": self._sent[i],
                "refused": self._refused[i],
                "failed": self._failed[i],
                "jpeg_kb_mean": round(self._jpeg_bytes[i] / enc / 1000.0, 2) if enc else 0.0,
                "render_ms": _percentiles_ms(render[i]),
                "encode_ms": _percentiles_ms(encode[i]),
            }
        return {
            "enabled": self.enabled,
            "running": self.running,
            "error": self.error,
            "rate_hz": self.rate_hz,
            "width": self.width_px,
            "height": self.height_px,
            "cameras": list(self.cameras),
            "offers": self.offers,
            "slots": self.slots,
            "handed_over": self.handed_over,
            "late": self.late,
            "dropped_busy": self.dropped_busy,
            "dropped_disabled": self.dropped_disabled,
            "frame_sets": self.frame_sets,
            "frame_set_ms": _percentiles_ms(sets),
            "per_camera": per_camera,
        }


__all__ = ["CameraRig", "ImageSink", "RendererFactory", "RendererLike", "default_renderer"]
