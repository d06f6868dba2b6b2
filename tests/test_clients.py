"""Many clients on the daemon's Socket.IO server: refusals counted by reason, and no state left
behind per connection (real TLS, real python-socketio clients, 127.0.0.1)."""

from __future__ import annotations

import asyncio
import contextlib
import io
import ssl
from pathlib import Path
from typing import Any

import aiohttp
import pytest
import socketio

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.transport.web import WebServer
from support import loopback_overrides

TOKEN = "clients-test-token-0123"


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


async def _daemon(robot: Robot, tmp_path: Path, **extra: Any) -> Daemon:
    cfg = config.load(
        overrides=loopback_overrides(tmp_path / "rec", **{"server.token": TOKEN, **extra})
    )
    d = Daemon(cfg, robot=robot, out=io.StringIO())
    await d.start()
    return d


def _ssl(d: Daemon) -> ssl.SSLContext:
    assert d.cert is not None
    return ssl.create_default_context(cafile=str(d.cert.path))


def _web(d: Daemon) -> WebServer:
    assert d.web is not None
    return d.web


async def _until(cond: Any, timeout_s: float = 10.0) -> None:
    for _ in range(int(timeout_s / 0.02)):
        if cond():
            return
        await asyncio.sleep(0.02)
    raise AssertionError("condition not reached")


class Peer:
    """A page-like client: connects with ``auth``, records its roles and scene-info."""

    def __init__(self, session: aiohttp.ClientSession) -> None:
        self.sio = socketio.AsyncClient(http_session=session, reconnection=False)
        self.roles: list[str] = []
        self.infos = 0
        self.sio.on("role", self._role)
        self.sio.on("scene-info", self._info)

    async def _role(self, data: dict[str, str]) -> None:
        self.roles.append(data["role"])

    async def _info(self, data: Any) -> None:
        self.infos += 1

    async def connect(self, port: int, auth: Any) -> None:
        await self.sio.connect(
            f"https://127.0.0.1:{port}", auth=auth, transports=["websocket"], wait_timeout=10
        )


async def _status(session: aiohttp.ClientSession, port: int) -> dict[str, Any]:
    async with session.get(
        f"https://127.0.0.1:{port}/api/status", headers={"Authorization": f"Bearer {TOKEN}"}
    ) as r:
        assert r.status == 200
        out: dict[str, Any] = await r.json()
        return out


def tables(d: Daemon) -> dict[str, int]:
    """Sizes of every per-connection table on the server side: ours, the scene's and the
    feedback channel's, python-socketio's and python-engineio's."""
    web = _web(d)
    assert d.scene is not None and d.feedback is not None
    rooms = web.sio.manager.rooms.get("/", {})
    return {
        "clients": len(web.client_sids),
        "scene_subscribers": d.scene.subscribers,
        "scene_fanout_members": len(d.scene.observers),
        "camera_viewers": d.feedback.camera_viewers,
        "sio_environ": len(web.sio.environ),
        "sio_room_members": sum(len(members) for members in rooms.values()),
        "sio_rooms": len(rooms),
        "eio_sessions": len(web.sio.eio.sockets),
    }


async def test_refused_connections_are_counted_by_reason_in_status(
    panda: Robot, tmp_path: Path
) -> None:
    d = await _daemon(panda, tmp_path, **{"server.max_clients": 2})
    port = _web(d).port
    try:
        async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=_ssl(d))) as s:
            status0 = await _status(s, port)
            assert status0["web"]["rejected"] == {}
            refused = {
                "sio_no_token": [None, {}, {"token": ""}, {"token": 5}],
                "sio_bad_token": [{"token": "wrong"}, {"token": TOKEN + "x"}],
            }
            for auths in refused.values():
                for auth in auths:
                    with pytest.raises(socketio.exceptions.ConnectionError):
                        await Peer(s).connect(port, auth)
            # the cap: two clients connected, the third refused, then one leaves: room again
            first, second = Peer(s), Peer(s)
            await first.connect(port, {"token": TOKEN})
            await second.connect(port, {"token": TOKEN})
            with pytest.raises(socketio.exceptions.ConnectionError):
                await Peer(s).connect(port, {"token": TOKEN})
            await second.sio.disconnect()
            await _until(lambda: len(_web(d).client_sids) == 1)
            third = Peer(s)
            await third.connect(port, {"token": TOKEN})
            await _until(lambda: first.roles == ["controller"] and third.roles == ["observer"])
            web = (await _status(s, port))["web"]
            assert web["rejected"] == {
                "sio_no_token": 4,
                "sio_bad_token": 2,
                "sio_too_many_clients": 1,
            }
            assert web["clients"] == 2 and web["controller"] is True
            conns = web["connections"]
            assert conns["accepted"] == 3 and conns["observers"] == 2
            assert conns["closed"] == 1 and conns["peak"] == 2 and conns["handovers"] == 0
            for p in (first, third):
                await p.sio.disconnect()
            # refused clients closed their Engine.IO sessions; nothing of them stays
            await _until(lambda: _web(d).client_sids == frozenset())
            await _until(lambda: len(_web(d).sio.eio.sockets) == 0)
    finally:
        await d.shutdown()


async def _observer_visit(
    session: aiohttp.ClientSession, port: int, k: int, abrupt: bool
) -> Peer | None:
    """Connect, subscribe as the page does, try to steer (dropped), leave. Every fifth visitor
    has a bad token instead; ``abrupt`` leaves by closing the transport without a goodbye."""
    p = Peer(session)
    if k % 5 == 4:
        with pytest.raises(socketio.exceptions.ConnectionError):
            await p.connect(port, {"token": f"bad-{k}"})
        return None
    await p.connect(port, {"token": TOKEN})
    await p.sio.emit("scene-subscribe")
    await p.sio.emit("camera-subscribe", {"on": True})
    await p.sio.emit("controller-data", {"timestamp": 1, "seq": k, "data": []})
    await _until(lambda: p.roles == ["observer"] and p.infos == 1)
    if abrupt:
        await p.sio.eio.disconnect(abort=True)
    else:
        await p.sio.disconnect()
    return p


async def test_connections_coming_and_going_leave_no_state_and_keep_the_controller(
    panda: Robot, tmp_path: Path
) -> None:
    # 120 visits in a few seconds from one address: past the new-connection rate limit
    # (test_web tests it), which this test is not about
    d = await _daemon(panda, tmp_path, **{"server.connect_rate_hz": 0.0})
    web = _web(d)
    port = web.port
    try:
        async with (
            aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=_ssl(d))) as own,
            aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=_ssl(d), limit=0)) as crowd,
        ):
            controller = Peer(own)
            await controller.connect(port, {"token": TOKEN})
            await controller.sio.emit("scene-subscribe")
            await _until(lambda: controller.roles == ["controller"] and controller.infos == 1)
            sid = web.controller_sid
            assert sid is not None
            before = tables(d)
            assert before["clients"] == 1 and before["scene_subscribers"] == 1
            assert before["scene_fanout_members"] == 1
            # 120 visits, 20 at a time (every fifth refused, every third of the rest abrupt)
            for start in range(0, 120, 20):
                await asyncio.gather(
                    *(_observer_visit(crowd, port, k, k % 3 == 0) for k in range(start, start + 20))
                )
                assert web.controller_sid == sid  # an observer never takes the role
            with contextlib.suppress(AssertionError):
                await _until(lambda: tables(d) == before)
            assert tables(d) == before
            assert controller.roles == ["controller"] and controller.sio.connected
            status = await _status(own, port)
            assert status["web"]["rejected"] == {"sio_bad_token": 24}
            conns = status["web"]["connections"]
            assert conns["accepted"] == 1 + 96 and conns["observers"] == 96
            assert conns["closed"] == 96 and conns["handovers"] == 0
            # a goodbye may race the client's close of its transport: only the sum is certain
            by_reason = conns["closed_by_reason"]
            assert set(by_reason) <= {"client disconnect", "transport close"}
            assert sum(by_reason.values()) == 96
            assert status["streams"]["webxr_handle"]["drops"] == {"not_controller": 96}
    finally:
        await d.shutdown()
