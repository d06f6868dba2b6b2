"""The daemon: one asyncio process with the web server, the UDP receiver, the control loop and
the recorder.

Threads and what runs where:

- the **event loop** (main thread): HTTPS + Socket.IO (``transport.web``), UDP
  (``transport.udp``), the HTTP API callbacks, signal handling. Input is decoded, validated and
  converted here and put into the :class:`~mirrorlimb.inputs.hub.InputHub`.
- the **control thread** (:class:`ControlLoop`): the fixed-rate tick of
  :class:`~mirrorlimb.control.pipeline.Pipeline` (teleop, gate, IK, retarget, physics). It
  runs off the event loop so that input handling never waits behind a tick; the tick holds the
  GIL for most of its time (the compiled kernels included), which is why the thread is paced
  against the others (:mod:`mirrorlimb.priority`).
- the **recorder's writer thread**: MCAP serialisation, compression and disk I/O.
- the **camera thread** (when cameras are on): offscreen rendering and JPEG encoding.

Shutdown (SIGINT/SIGTERM): stop accepting input (web, UDP), stop the control loop, finish the
open episode, exit 0. Every close is idempotent.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import io
import json
import logging
import os
import secrets
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import segno

from mirrorlimb import __version__, config, priority
from mirrorlimb.config import Config
from mirrorlimb.control import feedback
from mirrorlimb.control.feedback import ArmTargets, EdgeDetector, HapticLimiter
from mirrorlimb.control.pipeline import STAGES, Pipeline, TickInfo
from mirrorlimb.control.teleop import Event
from mirrorlimb.episodes.writer import Recorder
from mirrorlimb.errors import ConfigError, MirrorlimbError, StateError
from mirrorlimb.gcwatch import GcWatch
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.logs import RateLimitedLog
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.sim.cameras import CameraRig
from mirrorlimb.sim.contacts import HandContacts
from mirrorlimb.sim.scene_export import BodyPoses, load_or_export_scene
from mirrorlimb.sim.viewer import Viewer
from mirrorlimb.transport import local_daemon, tls
from mirrorlimb.transport.feedback import FeedbackChannel
from mirrorlimb.transport.scene import SceneChannel
from mirrorlimb.transport.udp import UdpHandReceiver
from mirrorlimb.transport.web import WebServer

log = logging.getLogger(__name__)

NS = 1_000_000_000
#: at most one haptic cue per side this often
HAPTIC_MIN_INTERVAL_NS = 150_000_000
#: hand-object contacts are checked every this many control ticks
CONTACT_EVERY_TICKS = 4


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q)) if values.size else 0.0


class ControlLoop:
    """Runs ``pipeline.tick`` at a fixed rate on its own thread.

    Ticks are scheduled on an absolute grid (``start + k * period``); a tick that starts late
    still uses its own time, and when the loop falls more than one period behind it skips to the
    next grid point and counts the skipped ticks (``overruns``), so physics never runs faster
    than real time to catch up. Durations (whole tick and per stage) are kept for the last
    ``window`` ticks for status and benchmarks. ``overruns_2x`` counts the ticks that ended more
    than two periods after the grid point they were due at (start lateness, skipped ticks
    included, plus the tick's own duration): the control lag an operator could feel.
    """

    def __init__(
        self,
        pipeline: Pipeline,
        *,
        clock_ns: Callable[[], int] = time.monotonic_ns,
        window: int = 1000,
        after_tick: Callable[[TickInfo], None] | None = None,
        thread_priority: str = "normal",
        realtime_priority: int = 10,
        on_input: bool = True,
        after_input_step: Callable[[TickInfo], None] | None = None,
    ) -> None:
        self.pipeline = pipeline
        self.thread_priority = thread_priority
        self.realtime_priority = realtime_priority
        self.priority = "not started"  # what the thread got (priority.raise_current_thread)
        self.cpu: int | None = None  # the CPU the thread is pinned to (None: any)
        # background threads keep off the GIL around ticks (on the monotonic clock only)
        self.pacer = priority.TickPacer()
        self._pace = clock_ns is time.monotonic_ns
        self._priority_error: BaseException | None = None
        self._started = threading.Event()
        self._clock_ns = clock_ns
        self.period_ns = pipeline.period_ns
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.durations_ns: deque[int] = deque(maxlen=window)
        self.stage_ns: dict[str, deque[int]] = {s: deque(maxlen=window) for s in STAGES}
        self.lateness_ns: deque[int] = deque(maxlen=window)
        self.overruns = 0
        self.overruns_2x = 0
        self.ticks = 0
        self.errors = 0
        self.start_ns = 0
        self.last_tick_ns = 0
        self._after_tick = after_tick
        self._after_input_step = after_input_step
        # commands on input arrival: the hub wakes the loop, which runs Pipeline.react
        self.on_input = on_input
        self._wake = threading.Event()
        self.input_steps = 0
        self.input_step_ns: deque[int] = deque(maxlen=window)
        self.input_to_command_ns: deque[int] = deque(maxlen=window)
        self.lock = threading.Lock()  # held during a tick; status readers may take it briefly
        self._error_log = RateLimitedLog(log)

    def start(self) -> None:
        """Start the thread (idempotent); raises :class:`ConfigError` when the thread
        priority asked for cannot be had (``control.thread_priority = "realtime"``)."""
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="control", daemon=True)
        self._thread.start()
        self._started.wait(5.0)
        if self._priority_error is not None:
            self._thread.join(1.0)
            raise self._priority_error

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop after the current tick (idempotent)."""
        self._stop.set()
        self._wake.set()
        priority.join(self._thread, timeout_s)

    @property
    def running(self) -> bool:
        return priority.alive(self._thread)

    def _run(self) -> None:
        # FIFO only with a CPU of its own or another CPU left for the rest of the daemon
        getaff = getattr(os, "sched_getaffinity", None)
        fifo_safe = self.cpu is not None or (getaff is not None and len(getaff(0)) >= 2)
        try:
            self.priority = priority.raise_current_thread(
                self.thread_priority, self.realtime_priority, fifo_safe=fifo_safe
            )
        except ConfigError as exc:
            self._priority_error = exc
            self._started.set()
            return
        if self.cpu is not None and not priority.set_current_thread_cpus({self.cpu}):
            self.cpu = None
        self._started.set()
        if self.priority != "normal" or self.cpu is not None:
            log.info("control thread: %s, CPU %s", self.priority, self.cpu)
        try:
            self._loop()
        finally:
            self.pacer.stopped()  # however the loop ends, nobody waits on its ticks any more

    def wake(self) -> None:
        """A sample arrived (the input hub calls this): run a control step on it now."""
        if self._pace:
            self.pacer.request()  # the event loop's work waits for that step (TickPacer)
        self._wake.set()

    def _loop(self) -> None:
        clock = self._clock_ns
        period = self.period_ns
        wake = self._wake
        self.start_ns = next_ns = clock()
        while not self._stop.is_set():
            now = clock()
            if now < next_ns:
                if wake.wait((next_ns - now) / NS):
                    wake.clear()  # before the step's snapshot: a later sample wakes again
                    if self._pace:
                        self.pacer.take_requests()
                    if self.on_input and not self._stop.is_set():
                        self._input_step(next_ns)
                continue
            behind = now - next_ns
            if behind > period:
                skipped = behind // period
                self.overruns += int(skipped)
                next_ns += skipped * period
            t_tick = next_ns
            self.lateness_ns.append(now - t_tick)
            t0 = time.perf_counter_ns()
            if self._pace:
                self.pacer.tick_started()
            try:
                with self.lock:
                    info = self.pipeline.tick(t_tick, started_ns=clock())
            except Exception:  # a bug must not kill the loop silently; hold and report
                self.errors += 1
                # the first failure with its traceback, then a count at most every 5 s
                if self.errors == 1:
                    log.exception("control tick failed (tick %d); the robot holds", self.ticks)
                else:
                    self._error_log.warning(
                        "tick", now, "control tick failed again (%d failures)", self.errors
                    )
                next_ns += period
                if self._pace:
                    self.pacer.tick_finished(next_ns)
                continue
            duration_ns = time.perf_counter_ns() - t0
            self.durations_ns.append(duration_ns)
            if behind + duration_ns > 2 * period:
                self.overruns_2x += 1
            for s in STAGES:
                self.stage_ns[s].append(info.stage_ns[s])
            self.ticks += 1
            self.last_tick_ns = t_tick
            if self._after_tick is not None:
                try:
                    self._after_tick(info)
                except Exception:
                    log.exception("after-tick hook failed")
            next_ns += period
            if self._pace:
                self.pacer.tick_finished(next_ns)

    def _input_step(self, next_ns: int) -> None:
        """A control step on input arrival between ticks (``Pipeline.react``)."""
        clock = self._clock_ns
        t0 = time.perf_counter_ns()
        if self._pace:
            self.pacer.tick_started()
        try:
            with self.lock:
                now = clock()
                info = self.pipeline.react(now, started_ns=now)
        except Exception:  # as a failed tick: hold and report
            self.errors += 1
            if self.errors == 1:
                log.exception("control step on input failed; the robot holds")
            else:
                self._error_log.warning(
                    "tick", clock(), "control step failed again (%d failures)", self.errors
                )
            info = None
        finally:
            if self._pace:
                self.pacer.tick_finished(next_ns)
        if info is not None:
            self.input_steps += 1
            self.input_step_ns.append(time.perf_counter_ns() - t0)
            if info.input_to_command_ns is not None:
                self.input_to_command_ns.append(info.input_to_command_ns)
            if self._after_input_step is not None:
                try:
                    self._after_input_step(info)
                except Exception:
                    log.exception("after-input-step hook failed")

    def snapshot(self, now_ns: int) -> dict[str, Any]:
        d = np.array(self.durations_ns, dtype=np.float64) / 1e6
        s = np.array(self.input_step_ns, dtype=np.float64) / 1e6
        i2c = np.array(self.input_to_command_ns, dtype=np.float64) / 1e6
        elapsed = (now_ns - self.start_ns) / NS if self.start_ns else 0.0
        return {
            "rate_hz": round(self.ticks / elapsed, 2) if elapsed > 0 else 0.0,
            "target_rate_hz": 1e9 / self.period_ns,
            "thread_priority": self.priority,
            "cpu": self.cpu,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "overruns_2x": self.overruns_2x,
            "errors": self.errors,
            "tick_ms_p50": round(_pct(d, 50), 3),
            "tick_ms_p99": round(_pct(d, 99), 3),
            "tick_ms_max": round(float(d.max()), 3) if d.size else 0.0,
            "stage_ms_p99": {
                s: round(_pct(np.array(v, dtype=np.float64) / 1e6, 99), 3)
                for s, v in self.stage_ns.items()
            },
            "on_input": self.on_input,
            "input_steps": self.input_steps,
            "input_step_ms_p50": round(_pct(s, 50), 3),
            "input_step_ms_p99": round(_pct(s, 99), 3),
            "input_to_command_ms_p50": round(_pct(i2c, 50), 3) if i2c.size else None,
            "input_to_command_ms_p99": round(_pct(i2c, 99), 3) if i2c.size else None,
        }


class Daemon:
    """Everything ``mirrorlimb serve`` runs. ``run()`` until a signal or ``request_stop()``.

    ``record_on_start`` opens an episode as soon as the control loop runs (what ``demo`` and
    ``serve --record`` use: such an episode replays exactly, see docs/recording.md).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        viewer: bool = False,
        record_on_start: bool = False,
        out: TextIO | None = None,
        robot: Robot | None = None,
    ) -> None:
        self.cfg = cfg
        self.viewer = viewer
        self.record_on_start = record_on_start
        self.out = out if out is not None else sys.stdout
        self.gc_watch = GcWatch()
        self.token = cfg.server.token or secrets.token_urlsafe(18)
        self.robot = robot if robot is not None else load_robot(cfg.robot, cfg.sim)
        self.hub = InputHub()
        self.pipeline = Pipeline(cfg, self.robot, self.hub, on_event=self._on_event_threadsafe)
        self.recorder = Recorder(
            cfg.record,
            robot=self.robot.name,
            config_text=config.to_toml(cfg),
            version=__version__,
            extra_metadata={"joint_names": json.dumps(list(self.robot.joint_names))},
        )
        self.hub.raw_sink = self.recorder.raw_sink
        self.pipeline.recorder = self.recorder
        self.cameras = CameraRig(self.pipeline.sim.model, cfg.record, self._camera_sink)
        # the camera shown on the headset's panel: the head camera, else the first one
        cams = self.cameras.cameras
        self.panel_camera: str | None = (
            ("head" if "head" in cams else cams[0]) if cams and self.cameras.enabled else None
        )
        self.control = ControlLoop(
            self.pipeline,
            after_tick=self._after_tick,
            thread_priority=cfg.control.thread_priority,
            realtime_priority=cfg.control.realtime_priority,
            on_input=cfg.control.on_input,
        )
        if cfg.control.on_input:
            self.hub.set_notify(self.control.wake)
        self.recorder.pacer = self.control.pacer
        self.web: WebServer | None = None
        self.scene: SceneChannel | None = None
        self.scene_poses: BodyPoses | None = None
        # (flag bit, arm teleop) for the scene-poses header, read after every tick
        self._engage_bits = [
            (1 << i, self.pipeline.arms[side].teleop)
            for i, side in enumerate(("left", "right"))
            if side in self.pipeline.arms
        ]
        # operator feedback (ghost target, HUD, haptics): buffers for the control thread
        self._arm_sides: tuple[str, ...] = tuple(
            s for s in ("left", "right") if s in self.pipeline.arms
        )
        self.arm_targets = ArmTargets(self._arm_sides)
        self._arm_teleops = [self.pipeline.arms[s].teleop for s in self._arm_sides]
        self._engaged_now = np.zeros(len(self._arm_sides), dtype=bool)
        self._engage_edges = EdgeDetector(len(self._arm_sides))
        self._hand_contacts = HandContacts(self.robot, self.pipeline.sim.model)
        self._touching = np.zeros(len(self._hand_contacts.sides), dtype=bool)
        self._contact_edges = EdgeDetector(len(self._hand_contacts.sides))
        self.haptics = HapticLimiter(
            tuple({*self._arm_sides, *self._hand_contacts.sides}), HAPTIC_MIN_INTERVAL_NS
        )
        self.feedback: FeedbackChannel | None = None
        self._record_started_ns: int | None = None
        self.udp: UdpHandReceiver | None = None
        self._cpus_before: frozenset[int] | None = None
        self.cert: tls.CertInfo | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._switch_interval_s: float | None = None  # Python's, while the daemon changed it
        self.sim_s_at_start = 0.0  # the sim's elapsed_s when the control loop started
        self._robot_state: dict[str, Any] = {}
        self._viewer = Viewer()
        self.url = ""
        #: the access file `mirrorlimb pair` reads (transport/local_daemon.py), while serving
        self.access_file: Path | None = None
        self.last_episode: Path | None = None
        self.episodes: list[Path] = []

    # -- lifecycle ----------------------------------------------------------------------------

    async def start(self) -> None:
        """Bind the servers, start the control loop and print the banner."""
        self._loop = asyncio.get_running_loop()
        if self._stop is None:
            self._stop = asyncio.Event()
        interval_ms = self.cfg.control.gil_switch_interval_ms
        if interval_ms > 0 and self._switch_interval_s is None:
            # a control step woken by input waits at most this for the interpreter lock
            self._switch_interval_s = sys.getswitchinterval()
            sys.setswitchinterval(interval_ms / 1e3)
        self._isolate_control_cpu()
        try:
            await self._start()
        except BaseException:
            self._restore_cpus()  # a failed start leaves the caller's thread as it found it
            raise

    async def _start(self) -> None:
        cfg = self.cfg
        self.cert = await asyncio.to_thread(
            tls.resolve_certificate, cfg.server.cert_file, cfg.server.key_file
        )
        self.web = WebServer(
            cfg.server,
            self.hub,
            token=self.token,
            cert_file=self.cert.path,
            key_file=self.cert.key_path,
            status=self.status,
            on_record=self._api_record,
            on_engage=self._api_engage,
            on_reset=self._api_reset,
        )
        self.web.pacer = self.control.pacer
        if cfg.server.scene_rate_hz > 0:
            await self._attach_scene(self.web)
        await self.web.start()
        if self.scene is not None:
            await self.scene.start()
        if self.feedback is not None:
            await self.feedback.start()
        self.udp = UdpHandReceiver(cfg.udp, self.hub, token=self.token)
        try:
            await self.udp.start()
        except OSError as exc:
            await self.web.close()
            raise MirrorlimbError(
                f"cannot listen on UDP {cfg.udp.host}:{cfg.udp.port}: {exc} "
                "(another mirrorlimb running? choose another --udp-port)"
            ) from None
        self._write_access_file()
        self._open_viewer()
        # The loaded models leave ~10^5 long-lived objects; a full garbage collection over them
        # stops every thread for ~40 ms (a skipped tick, an event-loop stall). Move them out of
        # the collector's reach once; later collections only scan what is new.
        if cfg.record.camera_rate_hz > 0:
            await asyncio.to_thread(self.cameras.start)
        gc.collect()
        gc.freeze()
        self.gc_watch.install()  # what collections are left from here on: /api/status gc
        self.sim_s_at_start = self.pipeline.sim.elapsed_s  # only the control thread steps it
        self.control.start()
        if self.record_on_start:
            self._record_action("start")  # on the event loop: see _api_record
        self._banner()

    def _write_access_file(self) -> None:
        assert self.web is not None and self.cert is not None
        access = local_daemon.DaemonAccess(
            port=self.web.port,
            token=self.token,
            pid=os.getpid(),
            fingerprint_sha256=self.cert.fingerprint_sha256,
        )
        try:
            self.access_file = local_daemon.write_access(access)
        except OSError as exc:
            log.warning("cannot write the access file (`mirrorlimb pair` needs --token): %s", exc)

    async def _attach_scene(self, web_server: WebServer) -> None:
        """Export the scene (cached per model) and attach its GLB route and pose stream."""
        cfg = self.cfg
        sim = self.pipeline.sim
        cache = Path(cfg.sim.mesh_cache_dir) / "scenes" if cfg.sim.mesh_cache_dir else None
        export = await asyncio.to_thread(
            load_or_export_scene,
            sim.model,
            cache_dir=cache,
            max_triangles=cfg.server.scene_max_triangles,
            ee_sites={arm.name: arm.ee_frame for arm in self.robot.arms},
        )
        self.scene_poses = BodyPoses(sim.data.xpos, sim.data.xquat, export.body_ids)
        self.scene_poses.publish(0, sim.time_s)
        self.scene = SceneChannel(
            web_server,
            export,
            self.scene_poses,
            rate_hz=cfg.server.scene_rate_hz,
            observer_rate_hz=cfg.server.observer_scene_rate_hz,
            extra_info={
                "robot": self.robot.name,
                "motion_scale": self.pipeline.motion_scale,
                "placement": {
                    "mode": cfg.server.scene_placement,
                    "front_distance_m": cfg.server.scene_front_distance_m,
                    "front_yaw_deg": cfg.server.scene_front_yaw_deg,
                },
            },
        )
        rig = self.cameras
        self.feedback = FeedbackChannel(
            self.scene,
            self.arm_targets,
            self.hud_state,
            camera_info={
                "camera": self.panel_camera,
                "width": rig.width_px,
                "height": rig.height_px,
                "rate_hz": rig.rate_hz,
            },
        )

    def _isolate_control_cpu(self) -> None:
        """With two or more CPUs, keep one for the control thread: this (event loop) thread,
        and with it every thread started from now on, moves to the others. The tick then
        finds its core's caches as it left them instead of filled by the recorder's or the
        web server's work (on a 2-vCPU machine: hand-mode tick p50 1.3 -> 1.0 ms)."""
        if not self.cfg.control.isolate_cpu or self.control.running:
            return
        cpu, others = priority.split_cpus()
        if cpu is None:
            return
        before = frozenset(os.sched_getaffinity(0))
        if priority.set_current_thread_cpus(others):
            self._cpus_before = before
            self.control.cpu = cpu
            self.cameras.cpus = before  # renderers may use every CPU (at a low priority)

    def _banner(self) -> None:
        assert self.web is not None and self.udp is not None and self.cert is not None
        host = self._headset_host()
        self.url = self.web.url(host)
        code = self.web.new_pairing_code().code
        minutes = self.web.pairing.ttl_ns // 60_000_000_000
        lines = [
            qr_text(self.url),
            f"mirrorlimb {__version__}: robot {self.robot.name} ({self.robot.description})",
            f"open on the headset: {self.url}",
            f"or open {self.url.split('?', 1)[0]} and enter the pairing code "
            f"{code[:3]} {code[3:]} (valid {minutes} minutes, once; `mirrorlimb pair` prints "
            "a new one)",
            f"certificate SHA-256 {self.cert.fingerprint_sha256} ({self.cert.path})",
            f"UDP hand stream on port {self.udp.port}"
            + (" (legacy RealMirror packets accepted)" if self.cfg.udp.legacy else ""),
            f"episodes go to {Path(self.cfg.record.dir).resolve()}",
            f"control loop {1e9 / self.control.period_ns:g} Hz, thread {self.control.priority}"
            + ("" if self.control.cpu is None else f" on CPU {self.control.cpu}"),
        ]
        print("\n".join(lines), file=self.out, flush=True)

    def _headset_host(self) -> str:
        host = self.cfg.server.host
        if host not in ("0.0.0.0", "::", ""):
            return host
        addrs = [a for a in tls.local_addresses() if ":" not in a]
        return addrs[0] if addrs else "127.0.0.1"

    async def run(self) -> int:
        """Start, serve until a signal or :meth:`request_stop`, shut down; returns 0.

        The signal handlers are installed before anything starts, so a SIGINT/SIGTERM at any
        moment (even right after the banner) shuts down cleanly and finishes the episode.
        """
        loop = asyncio.get_running_loop()
        self._stop = stop = asyncio.Event()
        installed = []
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.add_signal_handler(sig, stop.set)
                installed.append(sig)
        try:
            await self.start()
            await stop.wait()
        finally:
            for sig in installed:
                loop.remove_signal_handler(sig)
            await self.shutdown()
        return 0

    def request_stop(self) -> None:
        """Ask :meth:`run` to shut down (thread-safe)."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None:
            loop.call_soon_threadsafe(stop.set)

    async def shutdown(self) -> None:
        """Stop input, stop the loop, finish the episode (idempotent)."""
        if self.access_file is not None:
            local_daemon.remove_access(self.access_file)
        if self.feedback is not None:
            await self.feedback.close()
        if self.scene is not None:
            await self.scene.close()
        if self.web is not None:
            await self.web.close()
        if self.udp is not None:
            await self.udp.close()
        await asyncio.to_thread(self.control.stop)
        await asyncio.to_thread(self.cameras.close)
        final = self._final_metadata()
        saved = await asyncio.to_thread(lambda: self.recorder.stop(final_metadata=final))
        if saved is not None:
            self._episode_done(saved)
        self.recorder.close()
        self._close_viewer()
        self.pipeline.sim.close()
        self._restore_cpus()
        self.gc_watch.uninstall()

    def _restore_cpus(self) -> None:
        """Give this (the caller's) thread back the CPUs it had before start, and the process
        its interpreter-lock switch interval (idempotent)."""
        if self._cpus_before is not None:
            priority.set_current_thread_cpus(self._cpus_before)
            self._cpus_before = None
        if self._switch_interval_s is not None:
            sys.setswitchinterval(self._switch_interval_s)
            self._switch_interval_s = None

    # -- events and API -------------------------------------------------------------------------

    def _on_event_threadsafe(self, event: Event) -> None:
        """Operator events come from the control thread; file work happens off it."""
        if event is Event.SCENE_RESET:  # queued for the next tick (a deque: no lock needed)
            try:
                seed = self.pipeline.request_reset()
                log.info("scene reset from the controller chord: seed %d", seed)
            except StateError as exc:
                log.warning("%s", exc)
            return
        loop = self._loop
        if loop is None:
            return
        action = {
            Event.RECORD_START: "start",
            Event.RECORD_STOP: "stop",
            Event.RECORD_DISCARD: "discard",
        }[event]
        if action == "start":  # on the event loop: see _api_record
            loop.call_soon_threadsafe(self._button_record, action)
            return
        loop.call_soon_threadsafe(lambda: loop.run_in_executor(None, self._button_record, action))

    def _button_record(self, action: str) -> None:
        """A recording action from a controller button: failures are logged, never raised
        (an unwritable record dir stops recording, not teleoperation)."""
        try:
            result = self._record_action(action)
        except MirrorlimbError as exc:
            log.error("recording %s failed: %s", action, exc)
            return
        if not result.get("ok"):
            log.warning("recording %s: %s", action, result.get("error"))

    def _record_action(self, action: str) -> dict[str, Any]:
        rec = self.recorder
        if action == "start":
            if rec.recording:
                return {"ok": False, "error": "already recording", "file": str(rec.path)}
            # Between ticks, and no tick until the recorder accepts: the first recorded tick
            # is the first after this state (replay starts from it exactly). Opening the
            # file takes a few ms; the control loop waits that long once.
            with self.control.lock:
                path = rec.start(metadata=self._episode_metadata())
            self._record_started_ns = time.monotonic_ns()
            self._haptic_all(feedback.RECORD_START)
            log.info("recording %s", path)
            return {"ok": True, "recording": True, "file": str(path)}
        if action == "stop":
            saved = rec.stop(final_metadata=self._final_metadata())
            if saved is None:
                return {"ok": False, "error": "not recording"}
            self._haptic_all(feedback.RECORD_STOP)
            self._episode_done(saved)
            return {"ok": True, "recording": False, "file": str(saved)}
        if action == "discard":
            if not rec.recording:
                return {"ok": False, "error": "not recording"}
            rec.discard()
            self._haptic_all(feedback.RECORD_STOP)
            return {"ok": True, "recording": False, "discarded": True}
        raise ValueError(f"unknown record action {action!r}: start, stop or discard")

    def _episode_metadata(self) -> dict[str, Any]:
        """The start metadata: replay's initial state, the scene (seed, layout), the task.
        Called between ticks (under the control lock)."""
        p = self.pipeline
        state = p.initial_state()
        if self.udp is not None:  # on the event loop, which also takes in the datagrams
            state["udp"] = self.udp.carry_state()
        meta: dict[str, Any] = {
            "initial_state": state,
            "scene": p.scene_state(),
            "motion_scale": p.motion_scale,
        }
        if p.task is not None:
            meta["task"] = p.task.task.text
        return meta

    def _final_metadata(self) -> dict[str, Any]:
        """The end metadata: the task's outcome, judged from the simulated objects."""
        p = self.pipeline
        if p.task is None:
            return {}
        with self.control.lock:
            return {"outcome": p.task.outcome()}

    def _episode_done(self, path: Path) -> None:
        self.last_episode = path
        self.episodes.append(path)
        log.info("episode saved: %s", path)

    async def _api_record(self, action: str) -> dict[str, Any]:
        if action == "start":
            # An episode starts on the event loop, which takes in every input payload: none is
            # counted in the hub between the episode's ingest count (its replay base) and the
            # recorder accepting /input/raw. From a worker thread the payloads taken in while
            # the file opened were counted and not recorded, and the episode replayed shifted
            # by them (benchmarks/soak.py found it; the file open blocks the loop ~ms, as it
            # already blocks the control thread).
            return self._record_action(action)
        return await asyncio.to_thread(self._record_action, action)

    def _api_reset(self, seed: int | None) -> dict[str, Any]:
        """``POST /api/reset``: robot home, scene laid out from ``seed`` (default: the next);
        StateError (409) while an arm is engaged."""
        p = self.pipeline
        seed = p.request_reset(seed)
        return {"ok": True, "seed": seed, "task": p.task_def.text if p.task_def else None}

    def _api_engage(self, arm: str, engaged: bool) -> dict[str, Any]:
        if arm not in self.pipeline.arms:
            raise ValueError(f"arm {arm!r}: this robot's arms are {sorted(self.pipeline.arms)}")
        self.pipeline.request_engage(arm, engaged)
        return {"ok": True, "arm": arm, "engaged_requested": engaged}

    # -- status -------------------------------------------------------------------------------

    def _after_tick(self, info: TickInfo) -> None:
        poses = self.scene_poses
        if poses is not None:
            flags = 0
            for bit, teleop in self._engage_bits:
                if teleop.intent.engaged:
                    flags |= bit
            poses.publish(info.t_ns, float(self.pipeline.sim.data.time), flags)
        self._feedback_after_tick(info)
        fb = self.feedback
        # images while an episode is open or a headset shows the camera panel
        if self.recorder.recording or (fb is not None and fb.camera_viewers):
            self.cameras.offer(info.t_ns, self.pipeline.sim.data)
        # refresh the published robot state at 10 Hz, on the control thread (no data race)
        if info.index % max(1, round(self.pipeline.rate_hz / 10)) == 0:
            self._robot_state = self._build_robot_state()
        if self._viewer.is_open and info.index % 2 == 0:
            self._sync_viewer()

    def _feedback_after_tick(self, info: TickInfo) -> None:
        """Targets for the ghost wrist, engage/release and contact-onset cues (control thread;
        allocation-free apart from the rare cue)."""
        p = self.pipeline
        targets = self.arm_targets
        for k, teleop in enumerate(self._arm_teleops):
            intent = teleop.intent
            self._engaged_now[k] = intent.engaged
            targets.publish(
                k,
                intent.has_target,
                intent.engaged,
                p.arm_reachable(self._arm_sides[k]),
                intent.target_pos_m,
                intent.target_quat_xyzw,
            )
        targets.commit()
        t_ns = info.t_ns
        if self._engage_edges.update(self._engaged_now):
            for k, side in enumerate(self._arm_sides):
                if self._engage_edges.rose[k]:
                    self._haptic(side, feedback.ENGAGE, t_ns)
                elif self._engage_edges.fell[k]:
                    self._haptic(side, feedback.RELEASE, t_ns)
        if info.index % CONTACT_EVERY_TICKS == 0 and self._touching.size:
            self._hand_contacts.touching(p.sim.data, self._touching)
            if self._contact_edges.update(self._touching):
                for k, hand in enumerate(self._hand_contacts.sides):
                    if self._contact_edges.rose[k]:
                        self._haptic(hand, feedback.CONTACT, t_ns)

    def _camera_sink(self, camera: str, log_time_ns: int, jpeg: bytes, frame_id: str) -> bool:
        """Camera thread: the panel camera's image to the headsets that asked, every image to
        the recorder (which refuses them between episodes)."""
        fb = self.feedback
        if fb is not None and camera == self.panel_camera and fb.camera_viewers:
            fb.offer_camera(jpeg)
        return self.recorder.write_image(camera, log_time_ns, jpeg, frame_id)

    def _haptic(self, side: str, kind: str, t_ns: int) -> None:
        if self.feedback is not None and self.haptics.allow(side, t_ns):
            self.feedback.queue_haptic(side, kind)

    def _haptic_all(self, kind: str) -> None:
        t_ns = time.monotonic_ns()
        for side in self._arm_sides:
            self._haptic(side, kind, t_ns)

    def hud_state(self) -> dict[str, Any]:
        """The HUD's subset of the status (the ``hud`` event; event loop)."""
        now = time.monotonic_ns()
        p = self.pipeline
        engaged = p.engaged()
        rec = self.recorder
        started = self._record_started_ns
        recording = rec.recording
        ages = [a for st in self.hub.stats.values() if (a := st.age_ms(now)) is not None]
        age_ms = min(ages) if ages else None
        stale_ms = self.cfg.control.stale_timeout_ms
        rs = self._robot_state
        return {
            "t_unix_ms": round(time.time() * 1e3, 1),
            "robot": self.robot.name,
            "arms": {
                side: {"engaged": engaged[side], "reachable": p.arm_reachable(side)}
                for side in self._arm_sides
            },
            "recording": {
                "state": "error"
                if rec.stats().get("error")
                else "recording"
                if recording
                else "idle",
                "elapsed_s": round((now - started) / NS, 1)
                if recording and started is not None
                else 0.0,
                "episodes": len(self.episodes),
            },
            "input": {
                "frames": sum(st.frames for st in self.hub.stats.values()),
                "age_ms": None if age_ms is None else round(age_ms, 1),
                "stale": age_ms is None or age_ms > stale_ms,
                "stale_after_ms": stale_ms,
            },
            "task": rs.get("task"),
        }

    def _build_robot_state(self) -> dict[str, Any]:
        p = self.pipeline
        sim = p.sim
        wrists = {}
        for side in p.arms:
            pos, quat = sim.ee_pose(side)
            wrists[side] = {
                "position": pos.round(5).tolist(),
                "orientation": quat.round(5).tolist(),
            }
        q = sim.q_rad()
        names = self.robot.joint_names
        engaged = p.engaged()
        return {
            "wrists": wrists,
            "arms": {
                side: {"engaged": engaged[side], "reachable": p.arm_reachable(side)}
                for side in p.arms
            },
            "hands": {side: {"closure": round(p.hand_closure(side), 3)} for side in p.hands},
            "joints": {n: round(float(v), 5) for n, v in zip(names, q, strict=True)},
            "objects": p.object_state(),
            "task": None if p.task is None else p.task.progress(),
            "engaged": engaged,
            "motion_scale": p.motion_scale,
            "sim_time_s": round(sim.time_s, 3),
        }

    def status(self) -> dict[str, Any]:
        now = time.monotonic_ns()
        p = self.pipeline
        gate = {side: dict(a.gate.counts) for side, a in p.arms.items()}
        gate.update({side + "_hand": dict(h.gate.counts) for side, h in p.hands.items()})
        control = self.control.snapshot(now)
        wall = (now - self.control.start_ns) / NS if self.control.start_ns else 0.0
        # simulated time stepped by the loop (across resets: sim.time_s restarts at each)
        sim_s = p.sim.elapsed_s - self.sim_s_at_start
        control["real_time_factor"] = round(sim_s / wall, 3) if wall > 0 else 0.0
        recording = self.recorder.stats()
        recording["state"] = (
            "error" if recording.get("error") else "recording" if recording["recording"] else "idle"
        )
        return {
            "robot": self.robot.name,
            "version": __version__,
            "engaged": p.engaged(),
            "streams": self.hub.snapshot(now),
            "udp": self.udp.snapshot() if self.udp is not None else {},
            "gate": gate,
            "control": control,
            "recording": recording,
            "cameras": self.cameras.stats(),
            "robot_state": self._robot_state,
            "scene": self.scene.snapshot() if self.scene is not None else None,
            "feedback": self.feedback.snapshot() if self.feedback is not None else None,
            "gc": self.gc_watch.snapshot(now),
        }

    # -- viewer ---------------------------------------------------------------------------------

    def _open_viewer(self) -> None:
        if self.viewer:
            self._viewer.open(self.pipeline.sim, self.out)

    def _sync_viewer(self) -> None:
        self._viewer.sync(
            (arm.teleop.intent.target_pos_m, arm.teleop.intent.engaged)
            for arm in self.pipeline.arms.values()
            if arm.teleop.intent.has_target
        )

    def _close_viewer(self) -> None:
        self._viewer.close()


def qr_text(url: str) -> str:
    """``url`` as a QR code drawn with Unicode half blocks (two modules per character row)."""
    out = io.StringIO()
    segno.make(url, error="l").terminal(out=out, compact=True, border=2)
    return out.getvalue().rstrip("\n")
