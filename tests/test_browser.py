"""The headset page in Debian's chromium with the iwer WebXR emulator, against the real server.

One server (in a thread with its own event loop) and one browser for the module; the page is
opened with ``?emulate=1`` so iwer provides an emulated Meta Quest 3; tests script the emulated
device from Python and check what the server put into the hub, after conversion to the robot
frame.
"""

from __future__ import annotations

import asyncio
import dataclasses
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from mirrorlimb.config import ServerConfig
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.transport import tls
from mirrorlimb.transport.web import CLIENT_DIR, HEADLESS_CHROMIUM_ARGS, WebServer
from mirrorlimb.wire import typed
from support import require, require_executable

pytestmark = pytest.mark.browser

TOKEN = "browser-test-token"


def wait_until(cond: Callable[[], Any], timeout_s: float = 15.0) -> Any:
    """Poll ``cond`` until it returns something truthy; fail when it never does."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError("condition not reached")


class ServerThread:
    """A WebServer on 127.0.0.1:0 running in its own event-loop thread."""

    def __init__(self, data_dir: Path) -> None:
        self.cert = tls.ensure_certificate(data_dir)
        self.hub = InputHub()
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        cfg = dataclasses.replace(ServerConfig(), host="127.0.0.1", port=0)
        self.server = WebServer(
            cfg,
            self.hub,
            token=TOKEN,
            cert_file=self.cert.path,
            key_file=self.cert.key_path,
            latest_dir=data_dir / "latest",
            status=lambda: {"robot": "browser-test", "recording": "idle"},
        )
        self.call(self.server.start())

    def call(self, coro: Any) -> Any:
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout=10)

    def close(self) -> None:
        self.call(self.server.close())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerThread]:
    st = ServerThread(tmp_path_factory.mktemp("browser-data"))
    yield st
    st.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    chromium = require_executable("chromium")
    require(
        (CLIENT_DIR / "node_modules" / "iwer").is_dir()
        and (CLIENT_DIR / "node_modules" / "socket.io-client").is_dir(),
        "the page's npm packages are not installed (run `npm ci` in webxr_client/)",
    )
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(
            executable_path=shutil.which(chromium), args=list(HEADLESS_CHROMIUM_ARGS)
        )
        yield b
        b.close()


@pytest.fixture(scope="module")
def page(server: ServerThread, browser: Any) -> Iterator[Any]:
    errors: list[str] = []
    pg = browser.new_page()
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(f"https://127.0.0.1:{server.server.port}/?emulate=1&token={TOKEN}")
    pg.wait_for_selector("body[data-ready='true'][data-role='controller']", timeout=20000)
    pg.click("#enter-xr")
    pg.wait_for_selector("body[data-in-xr='true']", timeout=20000)
    yield pg
    pg.close()
    assert errors == []


def set_mode(page: Any, mode: str) -> None:
    """Switch what the emulated runtime reports (controllers held or put down); the page has
    no mode choice of its own."""
    device_mode = "hand" if mode == "hands" else "controller"
    page.evaluate(f"window.__xrDevice.primaryInputMode = '{device_mode}'")


def fresh_sample(server: ServerThread, kind: str, side: str, after_frames: int = 10) -> Any:
    """A sample of ``hub.<kind>[side]`` produced at least ``after_frames`` frames from now."""
    slot = getattr(server.hub, kind)[side]
    first = wait_until(slot.get)
    return wait_until(
        lambda: (s := slot.get()) is not None and s.seq >= first.seq + after_frames and s
    )


def test_controller_motion_and_trigger_arrive_in_the_robot_frame(
    page: Any, server: ServerThread
) -> None:
    set_mode(page, "controllers")
    page.evaluate("window.__xrDevice.controllers.right.position.set(0.2, 1.3, -0.4)")
    raw: list[tuple[str, str | bytes]] = []
    server.hub.raw_sink = lambda source, t, payload: raw.append((source, payload))
    before = fresh_sample(server, "handle", "right")
    # 10 cm along WebXR -Z (forward) is 10 cm along robot +X.
    page.evaluate("window.__xrDevice.controllers.right.position.set(0.2, 1.3, -0.5)")
    after = fresh_sample(server, "handle", "right")
    delta_m = after.frame.pose.position - before.frame.pose.position
    np.testing.assert_allclose(delta_m, [0.1, 0.0, 0.0], atol=1.0e-3 + 1e-9)
    np.testing.assert_allclose(
        after.frame.pose.orientation_xyzw, before.frame.pose.orientation_xyzw, atol=2e-3
    )
    assert after.frame.handedness == "right"
    assert after.frame.buttons[0].value == 0.0
    # the page's frames take the compiled decoder (nothing in them it leaves to the reference)
    server.hub.raw_sink = None
    assert raw and all(typed.handle_frame(p) is not None for s, p in raw if "controller" in s)

    page.evaluate("window.__xrDevice.controllers.right.updateButtonValue('trigger', 1)")
    pressed = fresh_sample(server, "handle", "right")
    assert pressed.frame.buttons[0].value == 1.0 and pressed.frame.buttons[0].pressed
    page.evaluate("window.__xrDevice.controllers.right.updateButtonValue('trigger', 0)")
    assert server.hub.handle["left"].get() is not None
    assert server.hub.stats["webxr_handle"].drops == {}
    # ... and they came over the input socket, not Socket.IO events
    assert page.get_attribute("body", "data-input-channel") == "websocket"
    before_msgs = input_sockets(server)["messages"]
    fresh_sample(server, "handle", "right")
    assert input_sockets(server)["messages"] >= before_msgs + 10
    assert input_sockets(server)["open"] == 1


def input_sockets(server: ServerThread) -> dict[str, Any]:
    snap: dict[str, Any] = server.server.web_snapshot(time.monotonic_ns())["input_sockets"]
    return snap


def test_frames_go_over_socketio_while_the_input_socket_is_down(
    page: Any, server: ServerThread
) -> None:
    """The daemon drops the input socket: the page sends over Socket.IO at once (no gap in
    the stream) and opens a new input socket a little later."""
    set_mode(page, "controllers")
    fresh_sample(server, "handle", "right")
    page.wait_for_selector("body[data-input-channel='websocket']")
    sid = server.server.controller_sid
    opened = input_sockets(server)["opened"]
    ws = server.server._input_sockets[sid]
    server.call(ws.close(code=1011, message=b"test: dropped by the server"))
    page.wait_for_selector("body[data-input-channel='socketio']", timeout=5000)
    msgs = input_sockets(server)["messages"]
    # (the page waits 2 s before it tries again: 5 frames take ~0.1 s)
    during = fresh_sample(server, "handle", "right", after_frames=5)
    assert page.get_attribute("body", "data-input-channel") == "socketio"
    assert input_sockets(server)["messages"] == msgs  # they were Socket.IO events
    assert during.frame.handedness == "right"
    page.wait_for_selector("body[data-input-channel='websocket']", timeout=10000)
    assert input_sockets(server)["opened"] == opened + 1
    fresh_sample(server, "handle", "right")
    assert input_sockets(server)["messages"] > msgs
    assert server.hub.stats["webxr_handle"].drops == {}


def test_page_reconnects_after_the_server_drops_it(page: Any, server: ServerThread) -> None:
    set_mode(page, "controllers")
    sid = server.server.controller_sid
    assert sid is not None
    server.call(server.server.sio.disconnect(sid))
    wait_until(lambda: server.server.controller_sid not in (None, sid))
    resumed = fresh_sample(server, "handle", "right")
    assert resumed.frame.handedness == "right"
    page.wait_for_selector("body[data-connected='true'][data-role='controller']")
    # the old session's input socket was closed with it; the new session has its own
    page.wait_for_selector("body[data-input-channel='websocket']", timeout=10000)
    new_sid = server.server.controller_sid
    assert list(server.server._input_sockets) == [new_sid]


def test_hand_tracking_arrives_as_26_joint_hands(page: Any, server: ServerThread) -> None:
    set_mode(page, "hands")
    raw: list[tuple[str, str | bytes]] = []
    server.hub.raw_sink = lambda source, t, payload: raw.append((source, payload))
    for side in ("left", "right"):
        sample = fresh_sample(server, "hand", side)
        assert sample.frame.handedness == side
        assert sample.frame.joint_positions.shape == (26, 3)
        assert np.all(np.isfinite(sample.frame.joint_positions))
        # The wrist (OpenXR index 1) is the hand's pose.
        np.testing.assert_allclose(sample.frame.joint_positions[1], sample.frame.pose.position)
    server.hub.raw_sink = None
    hands = [p for s, p in raw if s.endswith("hand-data")]
    assert hands and all(typed.hand_frame(p) is not None for p in hands)
    assert server.hub.stats["webxr_hand"].drops == {}
    text = page.inner_text("body")
    assert "webxr_hand" in text and "browser-test" in text


def test_switching_controllers_hands_controllers_mid_session_keeps_input_flowing(
    page: Any, server: ServerThread
) -> None:
    """No page action between the switches: the page sends what the runtime reports, and none
    of it is dropped. (The drop counts are compared with the test's start: a frame still in
    flight from the session the reconnect test dropped is rightly counted as
    ``not_controller``.)"""
    set_mode(page, "controllers")
    fresh_sample(server, "handle", "right")
    drops_before = {s: dict(server.hub.stats[s].drops) for s in ("webxr_handle", "webxr_hand")}
    set_mode(page, "hands")
    for side in ("left", "right"):
        hand = fresh_sample(server, "hand", side)
        assert hand.frame.joint_positions.shape == (26, 3)
    # Controllers put down: their stream stops while the hands keep coming.
    handle_seq = server.hub.handle["right"].get().seq
    fresh_sample(server, "hand", "right")
    assert server.hub.handle["right"].get().seq == handle_seq
    page.wait_for_function("document.getElementById('tracking').textContent.includes('hand')")

    set_mode(page, "controllers")
    for side in ("left", "right"):
        back = fresh_sample(server, "handle", side)
        assert back.seq > handle_seq and back.frame.handedness == side
    hand_seq = server.hub.hand["right"].get().seq
    fresh_sample(server, "handle", "right")
    assert server.hub.hand["right"].get().seq == hand_seq
    for stream, before in drops_before.items():
        assert server.hub.stats[stream].drops == before, stream


def test_page_without_token_pairs_with_the_code_and_connects(
    server: ServerThread, browser: Any
) -> None:
    """A fresh browser profile (no token kept): the page asks for the code; a wrong one is
    refused on the page, the right one connects Socket.IO and is kept for the next visit."""
    errors: list[str] = []
    context = browser.new_context()
    try:
        pg = context.new_page()
        pg.on("pageerror", lambda e: errors.append(str(e)))
        base = f"https://127.0.0.1:{server.server.port}/"

        async def new_code() -> str:
            return server.server.new_pairing_code().code

        code = server.call(new_code())
        pg.goto(base)
        pg.wait_for_selector("body[data-pairing='true'] #pair-code", state="visible")
        assert pg.locator("body").get_attribute("data-connected") is None
        wrong = f"{(int(code) + 1) % 10**6:06d}"
        pg.fill("#pair-code", wrong)
        pg.click("#pair-submit")
        pg.wait_for_function(
            "document.getElementById('pair-error').textContent.includes('wrong or expired')"
        )
        pg.fill("#pair-code", f"{code[:3]} {code[3:]}")
        pg.click("#pair-submit")
        pg.wait_for_selector("body[data-pairing='false'][data-connected='true']")
        assert pg.evaluate("localStorage.getItem('mirrorlimb.token')") == TOKEN
        # Next visit to the short URL: the kept token, no code asked.
        pg.reload()
        pg.wait_for_selector("body[data-connected='true']")
        assert pg.locator("body").get_attribute("data-pairing") is None
        # A kept token the daemon no longer accepts (it restarted): back to the code form.
        pg.evaluate("localStorage.setItem('mirrorlimb.token', 'from-an-old-run')")
        pg.reload()
        pg.wait_for_selector("body[data-pairing='true'] #pair-code", state="visible")
        assert pg.evaluate("localStorage.getItem('mirrorlimb.token')") is None
    finally:
        context.close()
    assert errors == []
