"""Feedback in the headset: chromium + iwer against a real daemon (TLS, Socket.IO, the control
loop, MuJoCo; the Panda, see test_browser_scene.py): the ghost wrist at a target out of reach,
read back from the real renderer; the HUD's recording state after ``POST /api/record/start``;
a haptic pulse requested on engage; the camera panel showing the robot camera's JPEG frames.
Screenshots of the emulated headset's frame go to ``$MIRRORLIMB_SCREENSHOTS`` when set."""

from __future__ import annotations

import base64
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from support import xr_scene_page
from test_browser_scene import TOKEN, DaemonThread, wait_until

pytestmark = pytest.mark.browser

RIGHT = "window.__xrDevice.controllers.right"


@pytest.fixture(scope="module")
def hud_daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonThread]:
    # the Panda's overview camera (it has no head camera) feeds the camera panel
    dt = DaemonThread(
        tmp_path_factory.mktemp("hud-rec"),
        **{"record.camera_rate_hz": 15.0, "record.cameras": ["overview"]},
    )
    yield dt
    dt.close()


@pytest.fixture(scope="module")
def page(hud_daemon: DaemonThread) -> Iterator[Any]:
    web = hud_daemon.daemon.web
    assert web is not None
    with xr_scene_page(web.port, TOKEN) as pg:
        yield pg


def screenshot(page: Any, name: str, points: dict[str, Any] | None = None) -> dict[str, Any]:
    shot: dict[str, Any] = page.evaluate(
        "([p, img]) => window.__scene.readback(p, img)",
        [points, bool(os.environ.get("MIRRORLIMB_SCREENSHOTS"))],
    )
    out = os.environ.get("MIRRORLIMB_SCREENSHOTS")
    if out and shot["png"]:
        data = base64.b64decode(shot["png"].split(",", 1)[1])
        Path(out, f"{name}.png").write_bytes(data)
    return shot


def move(page: Any, start: tuple[float, ...], end: tuple[float, ...], step_m: float = 0.02) -> None:
    """Walk the right controller from ``start`` to ``end`` in steps of at most ``step_m``, each
    held until the page has sent two frames with it (the gate takes larger jumps for glitches)."""
    a, b = np.array(start), np.array(end)
    n = max(1, int(np.ceil(np.linalg.norm(b - a) / step_m)))
    sent = "window.__streamer.sent['controller-data']"
    for k in range(1, n + 1):
        x, y, z = a + (b - a) * k / n
        page.evaluate(f"{RIGHT}.position.set({x}, {y}, {z})")
        before = page.evaluate(sent)
        wait_until(lambda before=before: page.evaluate(sent) >= before + 2)


LOOK_AT = """async (p) => {
  const T = await import('three');
  const d = window.__xrDevice;
  const eye = new T.Vector3(d.position.x, d.position.y, d.position.z);
  const m = new T.Matrix4().lookAt(eye, new T.Vector3(...p), new T.Vector3(0, 1, 0));
  const q = new T.Quaternion().setFromRotationMatrix(m);
  Object.assign(d.quaternion, { x: q.x, y: q.y, z: q.z, w: q.w });
}"""


def look_at(page: Any, point: list[float]) -> None:
    """Turn the emulated headset to face ``point`` and let it draw two frames."""
    frames = page.evaluate("window.__scene.stats.frames")
    page.evaluate(LOOK_AT, point)
    wait_until(lambda: page.evaluate("window.__scene.stats.frames") >= frames + 2)


def test_ghost_hud_and_haptics(page: Any, hud_daemon: DaemonThread) -> None:
    d = hud_daemon.daemon
    # the HUD is drawn from the daemon's hud events
    page.wait_for_selector("body[data-hud-text*='right: released']", timeout=30000)
    assert page.evaluate("window.__scene.scene.getObjectByName('hud').visible")
    assert page.evaluate("window.__haptics.requested") == 0
    # engage: the daemon sends a haptic cue, the page asks the right controller to pulse
    page.evaluate(f"{RIGHT}.position.set(0.15, 1.25, -0.35)")
    time.sleep(0.3)
    page.evaluate(f"{RIGHT}.updateButtonValue('squeeze', 1)")
    try:
        wait_until(lambda: hud_daemon.status()["engaged"].get("right"))
        wait_until(lambda: page.evaluate("window.__haptics.requested") >= 1)
        assert page.evaluate("window.__haptics.last") == {"side": "right", "kind": "engage"}
        page.wait_for_selector("body[data-hud-text*='right: ENGAGED']", timeout=30000)
        # reachable: no ghost
        assert page.evaluate("window.__scene.ghostPosition('right')") is None
        # the controller 1.5 m up and to the side: the target is out of reach, the ghost shows
        page.evaluate(f"{RIGHT}.position.set(0.6, 1.65, -0.35)")
        move(page, (0.15, 1.25, -0.35), (0.6, 1.65, -0.35))
        ghost = wait_until(lambda: page.evaluate("window.__scene.ghostPosition('right')"), 60)
        assert page.evaluate("window.__scene.scene.getObjectByName('ghost-right').visible")
        page.wait_for_selector("body[data-hud-text*='OUT OF REACH']", timeout=30000)
        # look at it (the HUD follows the head), then read the frame back
        look_at(page, ghost)
        ghost = page.evaluate("window.__scene.ghostPosition('right')")
        shot = screenshot(page, "hud-ghost", {"ghost": ghost})
        rgba = shot["at"]["ghost"]["rgba"]
        assert shot["at"]["ghost"]["inside"]
        # the ghost's magenta over whatever is behind it
        assert rgba[3] > 0 and rgba[0] > rgba[1] + 40 and rgba[2] > rgba[1] + 20
        assert not d.pipeline.arm_reachable("right")
        # back within reach: the ghost goes
        page.evaluate(LOOK_AT, [0.0, 1.6, -1.0])
        move(page, (0.6, 1.65, -0.35), (0.15, 1.25, -0.35))
        wait_until(lambda: page.evaluate("window.__scene.ghostPosition('right')") is None, 60)
        # recording: the HUD says so
        assert page.evaluate("document.body.dataset.hudRecording") == "idle"
        page.evaluate(
            f"fetch('/api/record/start', {{method: 'POST', "
            f"headers: {{Authorization: 'Bearer {TOKEN}'}}}})"
        )
        page.wait_for_selector("body[data-hud-recording='recording']", timeout=30000)
        page.wait_for_selector("body[data-hud-text*='REC 0:0']", timeout=30000)
        screenshot(page, "hud-recording")
    finally:
        page.evaluate(f"{RIGHT}.updateButtonValue('squeeze', 0)")
        if d.recorder.recording:
            hud_daemon.call(d._api_record("stop"))
    wait_until(lambda: not hud_daemon.status()["engaged"].get("right"))


PANEL_CENTRE = """(() => {
  const m = window.__scene.scene.getObjectByName('camera-panel');
  m.updateWorldMatrix(true, false);
  const e = m.matrixWorld.elements;
  return [e[12], e[13], e[14]];
})()"""


def test_the_camera_panel_shows_the_robot_camera(page: Any, hud_daemon: DaemonThread) -> None:
    panel = "window.__scene.scene.getObjectByName('camera-panel')"
    assert page.evaluate("document.body.dataset.cameraPanel") == "off"
    assert not page.evaluate(f"{panel}.parent.visible")
    page.evaluate("document.getElementById('camera-panel').click()")  # the page's toggle
    assert page.evaluate("document.body.dataset.cameraPanel") == "on"
    wait_until(lambda: int(page.evaluate("document.body.dataset.cameraFrames || '0'")) >= 5)
    assert hud_daemon.status()["feedback"]["camera_viewers"] == 1
    assert page.evaluate("document.body.dataset.cameraName") == "overview"
    assert page.evaluate(f"{panel}.parent.visible")
    centre = page.evaluate(PANEL_CENTRE)
    on = screenshot(page, "camera-panel", {"panel": centre})["at"]["panel"]
    page.evaluate("document.getElementById('camera-panel').click()")
    wait_until(lambda: hud_daemon.status()["feedback"]["camera_viewers"] == 0)
    assert not page.evaluate(f"{panel}.parent.visible")
    off = screenshot(page, "camera-panel-off", {"panel": centre})["at"]["panel"]
    assert on["inside"] and off["inside"]
    # drawn over the scene: the panel's pixel is the image's, not what is behind the panel,
    # and not the blank panel's grey (34, 34, 34) either
    assert on["rgba"][3] == 255
    assert on["rgba"] != off["rgba"]
    assert max(abs(c - 34) for c in on["rgba"][:3]) > 10
