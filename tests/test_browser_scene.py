"""The scene drawn in the headset page: chromium + iwer against a real daemon (TLS, Socket.IO,
the control loop and MuJoCo), read back from the real three.js renderer.

The robot is the Panda: the rendering path is the G1's (one mesh of every moving body, merged static
geometry), and its 2.6k triangles let SwiftShader draw the emulated headset at a frame rate
that keeps the controller stream fresh for the teleop (the G1's 100k triangles render at a few
frames per second on a shared 2-core machine; benchmarks/scene_render.py measures it).
"""

from __future__ import annotations

import asyncio
import io
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.wire.frames import robot_to_webxr_position
from support import loopback_overrides, xr_scene_page

pytestmark = pytest.mark.browser

TOKEN = "browser-scene-token"
MOTION_SCALE = 2.0


def wait_until(cond: Callable[[], Any], timeout_s: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError("condition not reached")


class DaemonThread:
    """The real daemon with its own event loop in a thread (the browser is driven sync)."""

    def __init__(self, record_dir: Path, **overrides: Any) -> None:
        settings: dict[str, Any] = {
            "robot": "panda",
            "server.token": TOKEN,
            "teleop.motion_scale": MOTION_SCALE,
            "record.camera_rate_hz": 0.0,
        }
        settings.update(overrides)
        cfg = config.load(overrides=loopback_overrides(record_dir, **settings))
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        self.daemon = Daemon(cfg, out=io.StringIO())
        self.call(self.daemon.start(), 300)

    def call(self, coro: Any, timeout_s: float = 30) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout=timeout_s)

    def status(self) -> dict[str, Any]:
        async def get() -> dict[str, Any]:
            return self.daemon.status()

        result: dict[str, Any] = self.call(get())
        return result

    def close(self) -> None:
        self.call(self.daemon.shutdown())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonThread]:
    dt = DaemonThread(tmp_path_factory.mktemp("scene-rec"))
    yield dt
    dt.close()


@pytest.fixture(scope="module")
def page(daemon: DaemonThread) -> Iterator[Any]:
    web = daemon.daemon.web
    assert web is not None
    with xr_scene_page(web.port, TOKEN) as pg:
        yield pg


def drawn_ee(page: Any, side: str = "right") -> np.ndarray:
    return np.array(page.evaluate(f"window.__scene.drawnEndEffector('{side}').position"))


def test_the_robot_is_drawn(page: Any, daemon: DaemonThread) -> None:
    scene = daemon.daemon.scene
    assert scene is not None
    # the scene alone: without the HUD (test_browser_hud.py), which floats over it
    page.evaluate("window.__hud.enabled = false")
    wait_until(lambda: page.evaluate("window.__scene.summary().applied") > 5)
    wait_until(lambda: not page.evaluate("window.__hud.group.visible"))
    summary = page.evaluate("window.__scene.summary()")
    # what the renderer drew last frame: every triangle of the GLB in each of the two eyes,
    # in a handful of draw calls (the floor is hidden in passthrough)
    floor = page.evaluate("(f => f ? f.geometry.index.count / 3 : 0)(window.__scene.floor)")
    assert summary["triangles"] == 2 * (scene.export.triangles - floor)
    assert 0 < summary["calls"] <= 8
    shot = page.evaluate("window.__scene.readback()")
    assert shot["drawn"] > 0.01 * shot["width"] * shot["height"]
    assert shot["atEndEffector"]["right"]["inside"] and shot["atEndEffector"]["right"]["drawn"]
    # hidden, the same frame has no drawn pixel: the pixels above are the scene's
    page.evaluate("window.__scene.content.visible = false")
    try:
        assert page.evaluate("window.__scene.readback()")["drawn"] == 0
    finally:
        page.evaluate("window.__scene.content.visible = true")


def test_drawn_wrist_follows_the_controller_and_the_simulated_robot(
    page: Any, daemon: DaemonThread
) -> None:
    right = "window.__xrDevice.controllers.right"
    page.evaluate(f"{right}.position.set(0.15, 1.25, -0.35)")
    time.sleep(0.3)
    placed = page.evaluate("window.__scene.placements")
    page.evaluate(f"{right}.updateButtonValue('squeeze', 1)")
    try:
        wait_until(lambda: daemon.status()["engaged"].get("right"))
        # engaging re-places the scene: the robot's wrist drawn at the controller
        wait_until(lambda: page.evaluate("window.__scene.placements") > placed)
        anchor = page.evaluate("window.__scene.anchor")
        assert anchor["side"] == "right"
        c0 = np.array(anchor["position"])
        np.testing.assert_allclose(drawn_ee(page), c0, atol=0.01)
        # 4 cm of hand motion moves the robot 8 cm (motion_scale 2), drawn at 1/2: 4 cm again
        delta = np.array([0.0, 0.02, -0.04])
        page.evaluate(f"{right}.position.set(0.15, 1.27, -0.39)")
        wait_until(lambda: np.linalg.norm(drawn_ee(page) - (c0 + delta)) < 0.01)
        time.sleep(1.0)  # let the arm settle, so the 10 Hz status and the stream agree
        # the drawn wrist is the daemon's measured wrist through the page's placement and the
        # robot -> WebXR rotation (computed here with mirrorlimb.wire.frames, not the page's copy)
        wrist_robot = np.array(daemon.status()["robot_state"]["wrists"]["right"]["position"])
        placement = np.array(page.evaluate("window.__scene.placement.matrix.elements"))
        T = placement.reshape(4, 4).T  # three.js stores column-major
        expected = T[:3, :3] @ robot_to_webxr_position(wrist_robot) + T[:3, 3]
        np.testing.assert_allclose(drawn_ee(page), expected, atol=0.002)
        np.testing.assert_allclose(np.linalg.det(T[:3, :3]), (1 / MOTION_SCALE) ** 3, rtol=1e-6)
    finally:
        page.evaluate(f"{right}.updateButtonValue('squeeze', 0)")
    wait_until(lambda: not daemon.status()["engaged"].get("right"))


def test_the_chord_re_places_the_scene_at_the_hand(page: Any) -> None:
    right = "window.__xrDevice.controllers.right"
    page.evaluate(f"{right}.position.set(0.3, 1.1, -0.3)")
    time.sleep(0.3)
    placed = page.evaluate("window.__scene.placements")
    before = drawn_ee(page)
    for button in ("a-button", "b-button"):
        page.evaluate(f"{right}.updateButtonValue('{button}', 1)")
    try:
        wait_until(lambda: page.evaluate("window.__scene.placements") > placed)
    finally:
        for button in ("a-button", "b-button"):
            page.evaluate(f"{right}.updateButtonValue('{button}', 0)")
    anchor = np.array(page.evaluate("window.__scene.anchor.position"))
    # the controller moved 20+ cm while released (the robot held still): the wrist is drawn
    # at the controller again
    assert np.linalg.norm(anchor - before) > 0.1
    np.testing.assert_allclose(drawn_ee(page), anchor, atol=0.005)
