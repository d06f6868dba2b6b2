"""Camera rig: frames at the configured rate, valid JPEGs of the moving scene, drops counted,
lifecycle, failure to render, and a recorded episode holding the images."""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest
import simplejpeg

from mirrorlimb.config import RecordConfig
from mirrorlimb.episodes.reader import image_bytes, read_episode
from mirrorlimb.episodes.writer import Recorder
from mirrorlimb.errors import ConfigError
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.sim.cameras import CAMERA_THREAD_NICE, CameraRig, default_renderer
from mirrorlimb.sim.mjcf import build_mjmodel
from mirrorlimb.sim.simulation import Sim
from support import kept_bytes, require

TICK_NS = 10_000_000  # the control loop's 100 Hz


@pytest.fixture(scope="module")
def g1() -> tuple[Robot, mujoco.MjModel]:
    r = load_robot("g1_dex")
    return r, build_mjmodel(r)


@pytest.fixture(scope="module")
def egl(g1: tuple[Robot, mujoco.MjModel]) -> bool:
    try:
        default_renderer(g1[1], 24, 32).close()
    except Exception:
        return False
    return True


@pytest.fixture
def sim(g1: tuple[Robot, mujoco.MjModel]) -> Iterator[Sim]:
    s = Sim(*g1)
    yield s
    s.close()


class Sink:
    """Collects what the rig sends; optionally blocks until released (a stuck consumer)."""

    def __init__(self, block: bool = False) -> None:
        self.frames: list[tuple[str, int, bytes, str]] = []
        self.release = threading.Event()
        if not block:
            self.release.set()
        self.entered = threading.Event()

    def __call__(self, camera: str, log_time_ns: int, jpeg: bytes, frame_id: str) -> bool:
        self.entered.set()
        self.release.wait(30.0)
        self.frames.append((camera, log_time_ns, jpeg, frame_id))
        return True

    def of(self, camera: str) -> list[tuple[int, np.ndarray]]:
        return [
            (t, simplejpeg.decode_jpeg(j, colorspace="RGB"))
            for c, t, j, _ in self.frames
            if c == camera
        ]


def _rig(sim: Sim, sink: Any, **cfg: Any) -> CameraRig:
    cameras = cfg.pop("cameras", None)
    return CameraRig(sim.model, RecordConfig(**cfg), sink, cameras=cameras)


def _offer_and_settle(rig: CameraRig, t_ns: int, data: mujoco.MjData) -> bool:
    handed = rig.offer(t_ns, data)
    assert rig.wait_idle(30.0)
    return handed


def test_one_second_at_100_hz_gives_camera_rate_frames_per_camera(sim: Sim, egl: bool) -> None:
    require(egl, "offscreen rendering (MUJOCO_GL=egl) unavailable")
    sink = Sink()
    rig = _rig(sim, sink)
    assert rig.cameras == ("head", "left_wrist", "right_wrist")
    assert rig.start()
    try:
        for k in range(100):  # one simulated second; the camera thread finishes each set
            _offer_and_settle(rig, k * TICK_NS, sim.data)
    finally:
        rig.close()
    s = rig.stats()
    # slots every 66.7 ms from t = 0, each served by the first tick at or after it
    expected_t = [(-(-round(i * 1e9 / 15) // TICK_NS)) * TICK_NS for i in range(15)]
    for cam in rig.cameras:
        frames = sink.of(cam)
        assert [t for t, _ in frames] == expected_t
        for _, img in frames:
            assert img.shape == (240, 320, 3)
            assert img.std() > 10.0  # not blank
        c = s["per_camera"][cam]
        assert c["rendered"] == c["encoded"] == c["sent"] == 15 and c["failed"] == 0
        assert c["render_ms"]["max"] > 0.0 and c["jpeg_kb_mean"] > 1.0
    assert {f for c, _, _, f in sink.frames if c == "head"} == {"head_camera"}
    assert s["offers"] == 100 and s["slots"] == s["handed_over"] == s["frame_sets"] == 15
    assert s["dropped_busy"] == s["late"] == s["dropped_disabled"] == 0


def test_a_stuck_sink_drops_frames_and_offer_keeps_returning(sim: Sim, egl: bool) -> None:
    require(egl, "offscreen rendering (MUJOCO_GL=egl) unavailable")
    sink = Sink(block=True)
    rig = _rig(sim, sink, cameras=("head",))
    assert rig.start()
    try:
        handed = [rig.offer(k * TICK_NS, sim.data) for k in range(100)]
        assert handed[0] and not any(handed[1:])  # the thread never got free again
        assert sink.entered.wait(30.0) and rig.busy
        s = rig.stats()
        # slot 0 handed over; slots 1..13 superseded while busy; slot 14 still pending
        assert s["slots"] == 15 and s["handed_over"] == 1 and s["dropped_busy"] == 13
        sink.release.set()
        assert rig.wait_idle(30.0)
        # the next tick (no new slot: that is at 1.0 s) serves the pending one, late
        assert rig.offer(99 * TICK_NS + 5_000_000, sim.data)
        assert rig.wait_idle(30.0)
    finally:
        sink.release.set()
        rig.close()
    s = rig.stats()
    assert s["late"] == 1 and s["handed_over"] == 2 and s["frame_sets"] == 2
    assert [t for _, t, _, _ in sink.frames] == [0, 99 * TICK_NS + 5_000_000]
    assert s["per_camera"]["head"]["sent"] == 2


def test_rate_zero_means_no_thread_and_nothing_rendered(sim: Sim) -> None:
    sink = Sink()
    rig = _rig(sim, sink, camera_rate_hz=0.0)
    assert not rig.enabled
    assert rig.start() is False
    assert not rig.running and "cameras" not in {t.name for t in threading.enumerate()}
    assert not any(rig.offer(k * TICK_NS, sim.data) for k in range(100))
    rig.close()
    s = rig.stats()
    assert sink.frames == [] and s["slots"] == 0 and s["frame_sets"] == 0 and not s["running"]


def test_close_is_idempotent_and_offers_after_it_do_nothing(sim: Sim, egl: bool) -> None:
    require(egl, "offscreen rendering (MUJOCO_GL=egl) unavailable")
    sink = Sink()
    rig = _rig(sim, sink, cameras=("head",))
    rig.close()  # before start: fine, and start is then a no-op
    assert rig.start() is False and not rig.running
    rig2 = _rig(sim, sink, cameras=("head",))
    assert rig2.start() and rig2.running
    rig2.close()
    rig2.close()
    assert not rig2.running
    assert rig2.offer(0, sim.data) is False
    assert sink.frames == []


def test_head_camera_sees_the_arm_move(sim: Sim, egl: bool) -> None:
    require(egl, "offscreen rendering (MUJOCO_GL=egl) unavailable")
    sink = Sink()
    rig = _rig(sim, sink, cameras=("head",))
    r = sim.robot
    assert rig.start()
    period = rig.period_ns
    try:
        _offer_and_settle(rig, 0, sim.data)
        q = r.q_home_rad.copy()
        q[r.indices(["left_shoulder_pitch_joint"])] -= 1.0  # raise the left arm
        sim.reset(q)
        _offer_and_settle(rig, period, sim.data)
        sim.reset()
        _offer_and_settle(rig, 2 * period, sim.data)
    finally:
        rig.close()
    (_, home), (_, raised), (_, home_again) = sink.of("head")
    moved = np.abs(home.astype(np.int16) - raised).mean()
    same = np.abs(home.astype(np.int16) - home_again).mean()
    assert moved > 5.0  # grey levels per pixel
    assert same < 0.5 * moved and same < 1.0  # the difference is the pose, not noise


def test_a_renderer_that_cannot_start_disables_the_rig(sim: Sim) -> None:
    def no_gl(model: mujoco.MjModel, height: int, width: int) -> Any:
        raise RuntimeError("no EGL display")

    sink = Sink()
    rig = CameraRig(sim.model, RecordConfig(), sink, renderer_factory=no_gl)
    assert rig.start() is False
    for k in range(100):
        assert rig.offer(k * TICK_NS, sim.data) is False
    rig.close()
    s = rig.stats()
    assert s["error"] == "RuntimeError: no EGL display" and not s["enabled"]
    assert s["dropped_disabled"] == s["slots"] == 15 and sink.frames == []


def test_camera_names_are_checked(sim: Sim) -> None:
    with pytest.raises(ConfigError, match=r"no camera 'nose'.*head, left_wrist, right_wrist"):
        CameraRig(sim.model, RecordConfig(cameras=("head", "nose")), Sink())
    rig = CameraRig(sim.model, RecordConfig(cameras=("right_wrist",)), Sink())
    assert rig.cameras == ("right_wrist",) and rig.frame_ids == ("right_wrist_camera",)


def test_offers_between_frames_allocate_nothing(sim: Sim, egl: bool) -> None:
    require(egl, "offscreen rendering (MUJOCO_GL=egl) unavailable")
    sink = Sink(block=True)  # the camera thread stays parked in the sink: no allocations there
    rig = _rig(sim, sink, cameras=("head",))
    assert rig.start()
    try:
        rig.offer(0, sim.data)
        assert sink.entered.wait(30.0)
        for k in range(1, 100):
            rig.offer(k * TICK_NS, sim.data)
        growth = kept_bytes(lambda: [rig.offer(k * TICK_NS, sim.data) for k in range(100, 1100)])
    finally:
        sink.release.set()
        rig.close()
    assert growth < 2048, growth
    assert rig.stats()["slots"] == 165  # 0 .. 10.99 s at 15 Hz: every slot counted


def test_images_land_in_the_episode(sim: Sim, egl: bool, tmp_path: Path) -> None:
    require(egl, "offscreen rendering (MUJOCO_GL=egl) unavailable")
    rec = Recorder(RecordConfig(dir=str(tmp_path)), robot="g1_dex", config_text="", version="0.1.0")
    rig = CameraRig(sim.model, RecordConfig(cameras=("head", "left_wrist")), rec.write_image)
    assert rig.start()
    try:
        rig.offer(0, sim.data)  # not recording yet: the recorder refuses, the rig counts it
        assert rig.wait_idle(30.0)
        rec.start()
        for k in range(1, 4):
            _offer_and_settle(rig, k * rig.period_ns, sim.data)
        path = rec.stop()
    finally:
        rig.close()
        rec.close()
    assert path is not None
    s = rig.stats()["per_camera"]
    assert s["head"]["refused"] == 1 and s["head"]["sent"] == 3
    got = [(topic, t, m) for topic, t, m in read_episode(path) if topic.startswith("/camera/")]
    assert sorted({topic for topic, _, _ in got}) == ["/camera/head", "/camera/left_wrist"]
    head = [(t, m) for topic, t, m in got if topic == "/camera/head"]
    assert [t for t, _ in head] == [k * rig.period_ns for k in range(1, 4)]
    m0 = head[0][1]
    assert m0["frame_id"] == "head_camera" and m0["format"] == "jpeg"
    img = simplejpeg.decode_jpeg(image_bytes(m0), colorspace="RGB")
    assert img.shape == (240, 320, 3) and img.std() > 10.0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread nice is Linux's")
def test_the_camera_thread_runs_at_lower_priority(sim: Sim, egl: bool) -> None:
    require(egl, "offscreen rendering (MUJOCO_GL=egl) unavailable")
    mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    rig = _rig(sim, Sink(), cameras=("head",))
    assert rig.start()
    try:
        thread = next(t for t in threading.enumerate() if t.name == "cameras")
        assert thread.native_id is not None
        assert os.getpriority(os.PRIO_PROCESS, thread.native_id) >= CAMERA_THREAD_NICE
        assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == mine  # only it
    finally:
        rig.close()
