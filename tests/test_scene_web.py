"""The scene on the daemon's HTTPS server: GLB route (token, ETag/304) and the Socket.IO
scene-info / scene-poses stream, against a real daemon on loopback."""

from __future__ import annotations

import asyncio
import io
import ssl
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest
import socketio
import trimesh

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.robots import Robot
from mirrorlimb.wire import scene_poses as pose_stream
from support import loopback_overrides

TOKEN = "scene-test-token-0123"


@pytest.fixture
async def daemon(g1: Robot, tmp_path: Path) -> AsyncIterator[Daemon]:
    cfg = config.load(
        overrides=loopback_overrides(
            tmp_path / "rec", **{"server.token": TOKEN, "teleop.motion_scale": 2.0}
        )
    )
    d = Daemon(cfg, robot=g1, out=io.StringIO())
    await d.start()
    try:
        yield d
    finally:
        await d.shutdown()


@pytest.fixture
async def http(daemon: Daemon) -> AsyncIterator[aiohttp.ClientSession]:
    assert daemon.cert is not None
    ctx = ssl.create_default_context(cafile=str(daemon.cert.path))
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx)) as s:
        yield s


def _base(d: Daemon) -> str:
    assert d.web is not None
    return f"https://127.0.0.1:{d.web.port}"


async def test_glb_needs_the_token_and_revalidates_by_etag(
    daemon: Daemon, http: aiohttp.ClientSession
) -> None:
    url = _base(daemon) + "/api/scene.glb"
    async with http.get(url) as r:
        assert r.status == 401
    async with http.get(url, headers={"Authorization": "Bearer wrong"}) as r:
        assert r.status == 401
    async with http.get(url, headers={"Authorization": f"Bearer {TOKEN}"}) as r:
        assert r.status == 200
        assert r.content_type == "model/gltf-binary"
        etag = r.headers["ETag"]
        assert "no-cache" in r.headers["Cache-Control"]
        glb = await r.read()
    async with http.get(f"{url}?token={TOKEN}", headers={"If-None-Match": etag}) as r:
        assert r.status == 304
        assert await r.read() == b""
    async with http.get(f"{url}?token={TOKEN}", headers={"If-None-Match": '"other"'}) as r:
        assert r.status == 200
    assert daemon.scene is not None
    assert glb == daemon.scene.export.glb
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    assert 0 < sum(len(g.faces) for g in scene.geometry.values()) <= 100_000


async def test_subscribed_clients_get_info_and_poses_of_the_simulated_robot(
    daemon: Daemon, http: aiohttp.ClientSession
) -> None:
    got: dict[str, list[Any]] = {"info": [], "poses": [], "other": []}
    subscriber = socketio.AsyncClient(http_session=http, reconnection=False)
    bystander = socketio.AsyncClient(http_session=http, reconnection=False)
    subscriber.on("scene-info", lambda m: got["info"].append(m))
    subscriber.on("scene-poses", lambda m: got["poses"].append(m))
    bystander.on("scene-poses", lambda m: got["other"].append(m))
    for c in (subscriber, bystander):
        await c.connect(_base(daemon), auth={"token": TOKEN}, transports=["websocket"])
    try:
        await subscriber.emit("scene-subscribe")
        for _ in range(500):
            if len(got["poses"]) >= 10:
                break
            await asyncio.sleep(0.01)
        assert len(got["poses"]) >= 10
        info = got["info"][0]
        assert info["motion_scale"] == 2.0 and info["placement"]["mode"] == "overlay"
        assert info["end_effectors"]["right"]["body"] == "right_hand_palm_link"
        assert info["etag"] == daemon.scene.export.etag  # type: ignore[union-attr]
        bodies = info["bodies"]
        msg = pose_stream.decode_poses(got["poses"][-1])
        assert msg.positions_m.shape == (len(bodies), 3)
        seqs = [pose_stream.decode_poses(p).seq for p in got["poses"]]
        assert seqs == sorted(set(seqs))  # each message a newer snapshot
        # the robot holds still (nothing engaged): the streamed palm is the sim's palm
        k = bodies.index("right_hand_palm_link")
        pos, quat = daemon.pipeline.sim.ee_pose("right")
        np.testing.assert_allclose(msg.positions_m[k], pos, atol=1e-4)
        assert abs(abs(float(np.dot(msg.quats_xyzw[k], quat))) - 1.0) < 1e-6
        assert got["other"] == []  # not subscribed: no poses
        status = daemon.status()["scene"]
        assert status["subscribers"] == 1 and status["messages"] >= 10
    finally:
        await subscriber.disconnect()
        await bystander.disconnect()
    await asyncio.sleep(0.1)
    assert daemon.status()["scene"]["subscribers"] == 0


async def test_rate_zero_serves_no_scene(g1: Robot, tmp_path: Path) -> None:
    cfg = config.load(
        overrides=loopback_overrides(
            tmp_path / "rec", **{"server.token": TOKEN, "server.scene_rate_hz": 0.0}
        )
    )
    d = Daemon(cfg, robot=g1, out=io.StringIO())
    await d.start()
    try:
        assert d.scene is None and d.status()["scene"] is None
        assert d.cert is not None
        ctx = ssl.create_default_context(cafile=str(d.cert.path))
        async with (
            aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx)) as s,
            s.get(_base(d) + f"/api/scene.glb?token={TOKEN}") as r,
        ):
            assert r.status == 404
    finally:
        await d.shutdown()


async def test_observers_get_poses_at_their_rate_and_the_controller_at_the_full_rate(
    daemon: Daemon, http: aiohttp.ClientSession
) -> None:
    got: dict[str, list[Any]] = {"controller": [], "observer": []}
    clients = {k: socketio.AsyncClient(http_session=http, reconnection=False) for k in got}
    for name, c in clients.items():  # the first to connect is the controller
        c.on("scene-poses", lambda m, name=name: got[name].append(m))
        await c.connect(_base(daemon), auth={"token": TOKEN}, transports=["websocket"])
    assert daemon.web is not None and daemon.scene is not None
    assert daemon.web.controller_sid == clients["controller"].get_sid()
    try:
        for c in clients.values():
            await c.emit("scene-subscribe")
        await asyncio.sleep(0.3)
        got["controller"].clear()
        got["observer"].clear()
        await asyncio.sleep(2.0)
        every = daemon.scene.observer_every
        assert every == 4  # 60 Hz / 15 Hz
        n_ctl, n_obs = len(got["controller"]), len(got["observer"])
        assert n_ctl >= 90, n_ctl  # ~120 at 60 Hz, with room for a loaded machine
        assert n_ctl / (every + 1) <= n_obs <= n_ctl / (every - 1), (n_ctl, n_obs)
        assert daemon.status()["scene"]["observer_rate_hz"] == 15.0
    finally:
        for c in clients.values():
            await c.disconnect()
