"""transport.web: a real HTTPS + Socket.IO server on 127.0.0.1 with a throwaway certificate."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import socket
import ssl
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest
import socketio

from mirrorlimb.config import ServerConfig
from mirrorlimb.errors import MirrorlimbError
from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.inputs.webxr import ingest_payload
from mirrorlimb.transport import local_daemon, tls
from mirrorlimb.transport.web import WebServer
from mirrorlimb.wire.hand_topology import OPENXR_JOINT_NAMES
from mirrorlimb.wire.schema import WEBXR_JOINT_NAMES
from mirrorlimb.wire.webxr import STREAM_HANDLE

TOKEN = "test-token-0123456789"
IDENTITY = [0.0, 0.0, 0.0, 1.0]


@pytest.fixture(scope="session")
def cert(tmp_path_factory: pytest.TempPathFactory) -> tls.CertInfo:
    return tls.ensure_certificate(tmp_path_factory.mktemp("data"))


@pytest.fixture(scope="session")
def client_ssl(cert: tls.CertInfo) -> ssl.SSLContext:
    return ssl.create_default_context(cafile=str(cert.path))


def handle_frame(seq: int, pos: list[float] | None = None, trigger: float = 0.0) -> dict[str, Any]:
    buttons = [{"pressed": False, "touched": False, "value": 0.0} for _ in range(7)]
    buttons[0] = {"pressed": trigger > 0.5, "touched": trigger > 0, "value": trigger}
    return {
        "timestamp": 1_700_000_000_000 + seq,
        "seq": seq,
        "data": [
            {
                "id": "right-0",
                "handedness": "right",
                "profiles": ["meta-quest-touch-plus"],
                "buttons": buttons,
                "axes": [0.0, 0.0, 0.25, -0.5],
                "pose": {"position": pos or [0.1, 1.2, -0.3], "orientation": IDENTITY},
                "targetRayPose": {"position": [0.1, 1.2, -0.35], "orientation": IDENTITY},
            }
        ],
    }


def hand_frame(seq: int, n_joints: int = 25) -> dict[str, Any]:
    names = WEBXR_JOINT_NAMES if n_joints <= 25 else OPENXR_JOINT_NAMES
    joints = [
        {"name": names[k % len(names)], "position": [0.01 * k, 1.0, -0.3], "orientation": IDENTITY}
        for k in range(n_joints)
    ]
    return {
        "timestamp": 1_700_000_000_000 + seq,
        "seq": seq,
        "data": [
            {
                "id": "left-hand",
                "handedness": "left",
                "pose": {"position": [0.0, 1.0, -0.3], "orientation": IDENTITY},
                "joints": joints,
            }
        ],
    }


async def wait_until(cond: Callable[[], bool], timeout_s: float = 5.0) -> None:
    """Poll ``cond`` (the server runs in this loop); fail when it never holds."""
    for _ in range(int(timeout_s / 0.01)):
        if cond():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("condition not reached")


MakeServer = Callable[..., Awaitable[WebServer]]


@pytest.fixture
async def make_server(cert: tls.CertInfo, tmp_path: Path) -> AsyncIterator[MakeServer]:
    servers: list[WebServer] = []

    async def make(hub: InputHub | None = None, **kw: Any) -> WebServer:
        cfg_fields = {k: kw.pop(k) for k in list(kw) if k in ServerConfig.__dataclass_fields__}
        cfg = dataclasses.replace(ServerConfig(), host="127.0.0.1", port=0, **cfg_fields)
        server = WebServer(
            cfg,
            hub or InputHub(),
            token=TOKEN,
            cert_file=cert.path,
            key_file=cert.key_path,
            latest_dir=tmp_path / "latest",
            **kw,
        )
        await server.start()
        servers.append(server)
        return server

    yield make
    for s in servers:
        await s.close()


def recording_hub() -> tuple[InputHub, list[tuple[str, int, bytes | str]]]:
    """A hub whose raw sink appends every recorded payload to the returned list."""
    hub = InputHub()
    raw: list[tuple[str, int, bytes | str]] = []
    hub.raw_sink = lambda source, t, payload: raw.append((source, t, payload))
    return hub, raw


class Client:
    """A Socket.IO client trusting the test certificate, recording the roles it is told."""

    def __init__(self, client_ssl: ssl.SSLContext) -> None:
        self.session = aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=client_ssl))
        self.sio = socketio.AsyncClient(http_session=self.session, reconnection=False)
        self.roles: list[str] = []
        self.sio.on("role", self._role)

    async def _role(self, data: dict[str, str]) -> None:
        self.roles.append(data["role"])

    async def connect(self, port: int, token: str | None = TOKEN, **kw: Any) -> None:
        auth = None if token is None else {"token": token}
        await self.sio.connect(
            f"https://127.0.0.1:{port}",
            auth=auth,
            transports=["websocket"],
            wait_timeout=5,
            **kw,
        )

    async def close(self) -> None:
        await self.sio.disconnect()
        await self.session.close()


@pytest.fixture
async def clients(client_ssl: ssl.SSLContext) -> AsyncIterator[Callable[[], Client]]:
    made: list[Client] = []

    def make() -> Client:
        c = Client(client_ssl)
        made.append(c)
        return c

    yield make
    for c in made:
        await c.close()


async def test_connect_without_or_with_wrong_token_is_refused(
    make_server: MakeServer, clients: Callable[[], Client]
) -> None:
    server = await make_server()
    for token in (None, "", "wrong-token", TOKEN + "x"):
        c = clients()
        with pytest.raises(socketio.exceptions.ConnectionError):
            await c.connect(server.port, token=token)
    assert server.web_snapshot(0)["clients"] == 0
    assert server.web_snapshot(0)["rejected"] == {"sio_no_token": 2, "sio_bad_token": 2}
    ok = clients()
    await ok.connect(server.port)
    await wait_until(lambda: ok.roles == ["controller"])


async def test_foreign_origin_is_refused(
    make_server: MakeServer, clients: Callable[[], Client]
) -> None:
    server = await make_server()
    c = clients()
    with pytest.raises(socketio.exceptions.ConnectionError):
        await c.connect(server.port, headers={"Origin": "https://evil.example"})
    same = clients()
    await same.connect(server.port, headers={"Origin": f"https://127.0.0.1:{server.port}"})
    await wait_until(lambda: same.roles == ["controller"])


async def test_valid_frames_reach_the_hub_in_the_robot_frame(
    make_server: MakeServer, clients: Callable[[], Client], tmp_path: Path
) -> None:
    hub, raw = recording_hub()
    server = await make_server(hub)
    c = clients()
    await c.connect(server.port)
    wire = json.dumps(handle_frame(1, trigger=0.75))
    await c.sio.emit("controller-data", wire)
    await c.sio.emit("hand-data", hand_frame(1))  # an object works as well as a string
    await wait_until(lambda: hub.stats["webxr_hand"].frames == 1)
    assert hub.stats["webxr_handle"].frames == 1
    sample = hub.handle["right"].get()
    assert sample is not None and hub.handle["left"].get() is None
    # WebXR (x right, y up, -z forward) -> robot (x forward, y left, z up): (0.3, -0.1, 1.2).
    np.testing.assert_allclose(sample.frame.pose.position, [0.3, -0.1, 1.2], atol=1e-9)
    assert sample.frame.buttons[0].value == 0.75
    assert sample.seq == 1 and sample.source == "socketio:controller-data"
    hand = hub.hand["left"].get()
    assert hand is not None and hand.frame.joint_positions.shape == (26, 3)
    assert raw[0] == ("socketio:controller-data", raw[0][1], wire)
    assert raw[1][0] == "socketio:hand-data" and json.loads(raw[1][2]) == hand_frame(1)

    # The latest-frame files follow (written by the background task).
    latest = tmp_path / "latest"
    await wait_until(lambda: (latest / "latest_hand.json").exists())
    await wait_until(lambda: (latest / "latest_handle.json").exists())
    doc = json.loads((latest / "latest_handle.json").read_text())
    np.testing.assert_allclose(doc["data"][0]["pose"]["position"], [0.3, -0.1, 1.2], atol=1e-4)
    hand_doc = json.loads((latest / "latest_hand.json").read_text())
    assert [j["name"] for j in hand_doc["data"][0]["joints"]] == list(OPENXR_JOINT_NAMES)


BAD_HANDLE_FRAMES: list[tuple[str, Any, str]] = [
    ("not json", "{not json", "bad_json"),
    ("NaN token", json.dumps(handle_frame(2)).replace("0.25", "NaN"), "bad_json"),
    ("infinity", json.dumps(handle_frame(2)).replace("0.25", "1e999"), "nonfinite"),
    ("missing seq", {k: v for k, v in handle_frame(2).items() if k != "seq"}, "missing_field"),
    ("seq is a string", {**handle_frame(2), "seq": "2"}, "bad_type"),
    ("data is an object", {**handle_frame(2), "data": {}}, "bad_type"),
    ("a number", 42, "bad_type"),
    (
        "bad handedness",
        {**handle_frame(2), "data": [{**handle_frame(2)["data"][0], "handedness": "up"}]},
        "bad_handedness",
    ),
    ("oversized", json.dumps({**handle_frame(2), "pad": "x" * 70_000}), "too_large"),
]
BAD_HAND_FRAMES: list[tuple[str, Any, str]] = [
    ("24 joints", hand_frame(2, n_joints=24), "bad_length"),
    (
        "joint order",
        {
            **hand_frame(2),
            "data": [
                {**hand_frame(2)["data"][0], "joints": hand_frame(2)["data"][0]["joints"][::-1]}
            ],
        },
        "bad_joints",
    ),
    ("null", None, "bad_type"),
]


async def test_malformed_payloads_are_dropped_and_counted(
    make_server: MakeServer, clients: Callable[[], Client]
) -> None:
    hub = InputHub()
    server = await make_server(hub)
    c = clients()
    await c.connect(server.port)
    await c.sio.emit("controller-data", handle_frame(1))
    await wait_until(lambda: hub.stats["webxr_handle"].frames == 1)
    before = hub.handle["right"].get_versioned()
    for _, payload, _ in BAD_HANDLE_FRAMES:
        await c.sio.emit("controller-data", payload)
    for _, payload, _ in BAD_HAND_FRAMES:
        await c.sio.emit("hand-data", payload)
    expected_handle: dict[str, int] = {}
    for _, _, reason in BAD_HANDLE_FRAMES:
        expected_handle[reason] = expected_handle.get(reason, 0) + 1
    await wait_until(
        lambda: (
            sum(hub.stats["webxr_handle"].drops.values()) == len(BAD_HANDLE_FRAMES)
            and sum(hub.stats["webxr_hand"].drops.values()) == len(BAD_HAND_FRAMES)
        )
    )
    assert hub.stats["webxr_handle"].drops == expected_handle
    assert hub.stats["webxr_hand"].drops == {"bad_length": 1, "bad_joints": 1, "bad_type": 1}
    assert hub.handle["right"].get_versioned() == before
    assert hub.hand["left"].get() is None and hub.hand["right"].get() is None
    # Still alive and still accepting.
    await c.sio.emit("controller-data", handle_frame(3))
    await wait_until(lambda: hub.stats["webxr_handle"].frames == 2)
    assert c.sio.connected


async def test_second_client_observes_until_the_controller_leaves(
    make_server: MakeServer, clients: Callable[[], Client]
) -> None:
    hub, raw = recording_hub()
    server = await make_server(hub)
    first, second = clients(), clients()
    await first.connect(server.port)
    await wait_until(lambda: first.roles == ["controller"])
    await second.connect(server.port)
    await wait_until(lambda: second.roles == ["observer"])
    await second.sio.emit("controller-data", handle_frame(1))
    await wait_until(lambda: hub.stats["webxr_handle"].drops.get("not_controller") == 1)
    assert hub.handle["right"].get() is None
    assert raw == []  # an observer's data is not input: not recorded either
    await first.sio.disconnect()
    await wait_until(lambda: second.roles == ["observer", "controller"])
    await second.sio.emit("controller-data", handle_frame(2))
    await wait_until(lambda: hub.stats["webxr_handle"].frames == 1)


async def test_rate_cap_drops_the_excess(
    make_server: MakeServer, clients: Callable[[], Client]
) -> None:
    hub = InputHub()
    frozen_ns = 10**12  # a clock that never advances: the bucket never refills
    server = await make_server(hub, max_rate_hz=4.0, clock_ns=lambda: frozen_ns)
    c = clients()
    await c.connect(server.port)
    for seq in range(1, 21):
        await c.sio.emit("controller-data", handle_frame(seq))
    await wait_until(
        lambda: (
            hub.stats["webxr_handle"].frames
            + hub.stats["webxr_handle"].drops.get("rate_limited", 0)
            == 20
        )
    )
    assert hub.stats["webxr_handle"].frames == 2  # the burst (max(2, 4 Hz * 0.25 s))
    assert hub.stats["webxr_handle"].drops == {"rate_limited": 18}


async def test_plain_http_on_the_tls_port_is_refused(make_server: MakeServer) -> None:
    server = await make_server()

    def plain_request() -> bytes:
        with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
            s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            chunks = []
            while True:
                try:
                    data = s.recv(4096)
                except (ConnectionResetError, TimeoutError):
                    break
                if not data:
                    break
                chunks.append(data)
            return b"".join(chunks)

    reply = await asyncio.to_thread(plain_request)
    assert not reply.startswith(b"HTTP/")


@pytest.fixture
async def http(client_ssl: ssl.SSLContext) -> AsyncIterator[aiohttp.ClientSession]:
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=client_ssl)) as s:
        yield s


async def test_api_requires_the_token(make_server: MakeServer, http: aiohttp.ClientSession) -> None:
    server = await make_server(status=lambda: {"robot": "fake"})
    base = f"https://127.0.0.1:{server.port}"
    for path in ("/api/status", "/api/latest/handle", "/api/latest/hand"):
        async with http.get(base + path) as r:
            assert r.status == 401
        async with http.get(base + path, headers={"Authorization": "Bearer nope"}) as r:
            assert r.status == 401
    async with http.post(base + "/api/engage", json={"arm": "left", "engaged": True}) as r:
        assert r.status == 401
    async with http.get(base + "/api/status", headers={"Authorization": f"Bearer {TOKEN}"}) as r:
        assert r.status == 200
        body = await r.json()
    assert body["robot"] == "fake"
    assert body["web"]["streams"]["webxr_handle"]["frames"] == 0
    assert "udp_hand" in body["streams"]
    async with http.get(base + f"/api/status?token={TOKEN}") as r:
        assert r.status == 200
    # The page itself loads without a token.
    async with http.get(base + "/") as r:
        assert r.status == 200
        assert "<html" in (await r.text()).lower()


async def test_api_callbacks(make_server: MakeServer, http: aiohttp.ClientSession) -> None:
    calls: list[tuple[str, ...]] = []

    def on_record(action: str) -> dict[str, Any]:
        calls.append(("record", action))
        return {"recording": action == "start"}

    def on_engage(arm: str, engaged: bool) -> dict[str, Any]:
        calls.append(("engage", arm, str(engaged)))
        return {"arm": arm, "engaged": engaged}

    bare = await make_server()
    auth = {"Authorization": f"Bearer {TOKEN}"}
    base = f"https://127.0.0.1:{bare.port}"
    async with http.post(base + "/api/record/start", headers=auth) as r:
        assert r.status == 503
    left_on = {"arm": "left", "engaged": True}
    async with http.post(base + "/api/engage", headers=auth, json=left_on) as r:
        assert r.status == 503

    server = await make_server(on_record=on_record, on_engage=on_engage)
    base = f"https://127.0.0.1:{server.port}"
    async with http.post(base + "/api/record/start", headers=auth) as r:
        assert r.status == 200 and (await r.json())["recording"] is True
    async with http.post(base + "/api/record/discard", headers=auth) as r:
        assert r.status == 200
    async with http.post(base + "/api/record/rewind", headers=auth) as r:
        assert r.status == 404
    right_off = {"arm": "right", "engaged": False}
    async with http.post(base + "/api/engage", headers=auth, json=right_off) as r:
        assert r.status == 200 and (await r.json())["engaged"] is False
    for bad in ({"arm": "middle", "engaged": True}, {"arm": "left", "engaged": 1}, [1], "x"):
        async with http.post(base + "/api/engage", headers=auth, json=bad) as r:
            assert r.status == 400
            assert "arm" in (await r.json())["error"] or "JSON" in (await r.json())["error"]
    async with http.post(base + "/api/engage", headers=auth, data="{oops") as r:
        assert r.status == 400
    async with http.post(
        base + "/api/engage",
        headers={**auth, "Origin": "https://evil.example"},
        json={"arm": "left", "engaged": True},
    ) as r:
        assert r.status == 403
    assert calls == [
        ("record", "start"),
        ("record", "discard"),
        ("engage", "right", "False"),
    ]


async def test_latest_endpoints(
    make_server: MakeServer, clients: Callable[[], Client], http: aiohttp.ClientSession
) -> None:
    hub = InputHub()
    server = await make_server(hub)
    base = f"https://127.0.0.1:{server.port}"
    auth = {"Authorization": f"Bearer {TOKEN}"}
    async with http.get(base + "/api/latest/handle", headers=auth) as r:
        assert r.status == 404
    c = clients()
    await c.connect(server.port)
    await c.sio.emit("controller-data", handle_frame(5, pos=[0.0, 1.0, -0.5]))
    await c.sio.emit("hand-data", hand_frame(7))
    await wait_until(lambda: hub.stats["webxr_hand"].frames == 1)
    async with http.get(base + "/api/latest/handle", headers=auth) as r:
        doc = await r.json()
    assert doc["seq"] == 5 and doc["timestamp"] == 1_700_000_000_005
    np.testing.assert_allclose(doc["data"][0]["pose"]["position"], [0.5, 0.0, 1.0], atol=1e-4)
    async with http.get(base + "/api/latest/hand", headers=auth) as r:
        hand_doc = await r.json()
    joints = hand_doc["data"][0]["joints"]
    assert len(joints) == 26 and joints[0]["name"] == "Palm"
    # WebXR joint k sits at x = 0.01 k; OpenXR index k + 1; robot y = -webxr x.
    np.testing.assert_allclose(joints[5]["position"], [0.3, -0.04, 1.0], atol=1e-4)


async def test_close_is_idempotent(make_server: MakeServer) -> None:
    server = await make_server()
    port = server.port
    await server.close()
    await server.close()
    with pytest.raises(OSError), socket.create_connection(("127.0.0.1", port), timeout=2):
        pass


def test_url_brackets_ipv6(cert: tls.CertInfo) -> Iterator[None] | None:
    server = WebServer(
        dataclasses.replace(ServerConfig(), port=8443),
        InputHub(),
        token="abc",
        cert_file=cert.path,
        key_file=cert.key_path,
    )
    server.port = 8443
    assert server.url("192.168.1.5") == "https://192.168.1.5:8443/?token=abc"
    assert server.url("fd00::2") == "https://[fd00::2]:8443/?token=abc"
    return None


async def test_replaying_the_raw_payloads_reproduces_the_hub(
    make_server: MakeServer, clients: Callable[[], Client]
) -> None:
    hub, raw = recording_hub()
    server = await make_server(hub)
    c = clients()
    await c.connect(server.port)
    sent = 0
    for seq in range(1, 6):
        await c.sio.emit("controller-data", handle_frame(seq, pos=[0.01 * seq, 1.0, -0.3]))
        await c.sio.emit("hand-data", hand_frame(seq) if seq != 3 else hand_frame(seq, 24))
        sent += 2
    await c.sio.emit("controller-data", "{broken")
    sent += 1
    await wait_until(lambda: len(raw) == sent)
    await wait_until(
        lambda: hub.stats["webxr_handle"].frames == 5 and hub.stats["webxr_hand"].frames == 4
    )
    replayed = InputHub()
    accepted = [ingest_payload(replayed, source, payload, t) for source, t, payload in raw]
    assert sum(accepted) == 9
    for name in ("webxr_handle", "webxr_hand"):
        assert replayed.stats[name].frames == hub.stats[name].frames
        assert replayed.stats[name].drops == hub.stats[name].drops
    live, again = hub.handle["right"].get(), replayed.handle["right"].get()
    assert live is not None and again is not None
    assert again.seq == live.seq == 5 and again.recv_ns == live.recv_ns
    np.testing.assert_array_equal(again.frame.pose.position, live.frame.pose.position)
    live_hand, hand_again = hub.hand["left"].get(), replayed.hand["left"].get()
    assert live_hand is not None and hand_again is not None
    np.testing.assert_array_equal(hand_again.frame.joint_positions, live_hand.frame.joint_positions)


async def test_pairing_exchanges_a_code_for_the_token(
    make_server: MakeServer, http: aiohttp.ClientSession, clients: Callable[[], Client]
) -> None:
    now = [10**12]
    server = await make_server(clock_ns=lambda: now[0])
    base = f"https://127.0.0.1:{server.port}"
    auth = {"Authorization": f"Bearer {TOKEN}"}
    async with http.post(base + "/api/pair/new") as r:
        assert r.status == 401  # making a code needs the token
    async with http.post(base + "/api/pair/new", headers=auth) as r:
        assert r.status == 200
        made = await r.json()
    code = made["code"]
    assert len(code) == 6 and code.isdigit() and made["expires_in_s"] == 300
    wrong = f"{(int(code) + 1) % 10**6:06d}"
    answers = []
    for body in ({"code": wrong}, {"code": "12"}, {}, {"code": 123456}):
        async with http.post(base + "/api/pair", json=body) as r:
            answers.append((r.status, await r.json()))
    # Every wrong guess gets the same answer, and no token.
    assert answers == [(403, {"ok": False, "error": "wrong or expired pairing code"})] * 4
    async with http.post(
        base + "/api/pair", json={"code": code}, headers={"Origin": "https://evil.example"}
    ) as r:
        assert r.status == 403 and "cross-origin" in (await r.json())["error"]
    async with http.post(base + "/api/pair", json={"code": code}) as r:
        assert r.status == 200 and r.headers["Cache-Control"] == "no-store"
        token = (await r.json())["token"]
    assert token == TOKEN
    c = clients()
    await c.connect(server.port, token=token)
    await wait_until(lambda: c.roles == ["controller"])
    async with http.post(base + "/api/pair", json={"code": code}) as r:
        assert r.status == 403  # single use
    # Expiry, with the server's clock.
    async with http.post(base + "/api/pair/new", headers=auth) as r:
        code = (await r.json())["code"]
    now[0] += 300 * 10**9
    async with http.post(base + "/api/pair", json={"code": code}) as r:
        assert r.status == 403


async def test_pairing_refuses_after_five_wrong_codes_a_minute(
    make_server: MakeServer, http: aiohttp.ClientSession
) -> None:
    now = [10**12]
    server = await make_server(clock_ns=lambda: now[0])
    base = f"https://127.0.0.1:{server.port}"
    code = server.new_pairing_code().code
    wrong = f"{(int(code) + 1) % 10**6:06d}"
    for _ in range(5):
        async with http.post(base + "/api/pair", json={"code": wrong}) as r:
            assert r.status == 403
    async with http.post(base + "/api/pair", json={"code": code}) as r:
        assert r.status == 429
        assert r.headers["Retry-After"] == "60"
        body = await r.json()
    assert "too many wrong codes" in body["error"] and "token" not in body
    assert server.web_snapshot(0)["rejected"] == {"pair_wrong_code": 5, "pair_limited": 1}
    now[0] += 60 * 10**9
    async with http.post(base + "/api/pair", json={"code": code}) as r:
        assert r.status == 200 and (await r.json())["token"] == TOKEN


async def test_pair_command_request_pins_the_certificate(
    make_server: MakeServer, http: aiohttp.ClientSession, cert: tls.CertInfo
) -> None:
    server = await make_server()
    doc = await asyncio.to_thread(
        local_daemon.request_new_code,
        server.port,
        TOKEN,
        fingerprint_sha256=cert.fingerprint_sha256,
    )
    async with http.post(f"https://127.0.0.1:{server.port}/api/pair", json=doc) as r:
        assert r.status == 200 and (await r.json())["token"] == TOKEN
    other = "00:" * 31 + "00"
    with pytest.raises(MirrorlimbError, match="fingerprint differs"):
        await asyncio.to_thread(
            local_daemon.request_new_code, server.port, TOKEN, fingerprint_sha256=other
        )
    with pytest.raises(MirrorlimbError, match="HTTP 401"):
        await asyncio.to_thread(local_daemon.request_new_code, server.port, "wrong")


async def test_new_connections_wait_for_a_quiet_moment_between_control_steps(
    make_server: MakeServer, clients: Callable[[], Client]
) -> None:
    """A connection request (and its connect handler) arriving while a control step is
    running waits a little for it, then goes ahead; nothing waits when the loop is quiet."""
    from mirrorlimb.priority import TickPacer

    server = await make_server()
    pacer = TickPacer()
    pacer.tick_finished(time.monotonic_ns() + 60 * 10**9)  # a loop; its next tick far away
    server.pacer = pacer
    quiet = clients()
    await quiet.connect(server.port)
    await wait_until(lambda: quiet.roles == ["controller"])
    assert server.web_snapshot(0)["connections"]["paced"] == 0
    pacer.tick_started()  # a tick is running (and never ends here: _pace gives up after a few)
    busy = clients()
    await busy.connect(server.port)
    await wait_until(lambda: busy.roles == ["observer"])
    assert server.web_snapshot(0)["connections"]["paced"] == 1


async def test_new_connections_over_the_rate_get_429_before_any_session(
    make_server: MakeServer, clients: Callable[[], Client], client_ssl: ssl.SSLContext
) -> None:
    """``connect_rate_hz`` 2 (a burst of 6) from one address: the controller and five more
    sessions open, the next is refused with 429 before a WebSocket exists (no Engine.IO
    session), counted; the controller's open connection keeps working; after half a second
    one more may open."""
    hub = InputHub()
    server = await make_server(hub, connect_rate_hz=2.0, connect_rate_total_hz=0.0)
    ctl = clients()
    await ctl.connect(server.port)
    await wait_until(lambda: ctl.roles == ["controller"])
    url = f"wss://127.0.0.1:{server.port}/socket.io/?EIO=4&transport=websocket"
    opened: list[aiohttp.ClientWebSocketResponse] = []
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=client_ssl)) as s:
        try:
            for _ in range(5):
                opened.append(await s.ws_connect(url))
            sessions = server.web_snapshot(0)["connections"]["engineio_sessions"]
            with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                await s.ws_connect(url)
            assert refused.value.status == 429
            assert refused.value.headers is not None
            assert refused.value.headers.get("Retry-After") == "1"
            snap = server.web_snapshot(0)
            assert snap["rejected"] == {"connect_rate_limited": 1}
            assert snap["connections"]["engineio_sessions"] == sessions  # none made for it
            assert snap["connections"]["rate_limit"]["addresses"] == 1
            # the input socket is a new connection too
            async with s.get(
                f"https://127.0.0.1:{server.port}/ws/input?token={TOKEN}&sid={ctl.sio.get_sid()}"
            ) as r:
                assert r.status == 429
            assert server.web_snapshot(0)["rejected"] == {"connect_rate_limited": 2}
            await ctl.sio.emit("controller-data", handle_frame(1))
            await wait_until(lambda: hub.stats[STREAM_HANDLE].frames == 1)
            await asyncio.sleep(0.6)  # one token back
            opened.append(await s.ws_connect(url))
        finally:
            for ws in opened:
                await ws.close()
    assert server.web_snapshot(0)["rejected"] == {"connect_rate_limited": 2}


def test_connection_limit_buckets_per_address_and_in_all() -> None:
    from mirrorlimb.transport.web import CONNECT_TABLE_MAX, _ConnectLimit

    s = 10**9
    lim = _ConnectLimit(rate_hz=1.0, total_hz=2.0, now_ns=0)  # bursts of 3 and 6
    assert [lim.admit("a", 0) for _ in range(4)] == [None, None, None, "address"]
    assert [lim.admit("b", 0) for _ in range(3)] == [None, None, None]
    assert lim.admit("c", 0) == "total"  # six in all
    assert lim.admit("c", 0) == "total"
    assert lim.by_address["c"].tokens == 3.0  # a refusal took no token
    assert lim.admit("c", s // 2) is None  # the total's bucket refills at 2 a second
    assert lim.admit("a", s // 2) == "address"  # a's at 1 a second: not yet
    assert lim.admit("a", s) is None
    off = _ConnectLimit(rate_hz=0.0, total_hz=0.0, now_ns=0)
    assert all(off.admit("x", 0) is None for _ in range(1000)) and not off.by_address
    many = _ConnectLimit(rate_hz=1.0, total_hz=0.0, now_ns=0)
    for k in range(CONNECT_TABLE_MAX + 10):
        many.admit(f"10.0.{k // 256}.{k % 256}", 0)
    assert len(many.by_address) == CONNECT_TABLE_MAX  # the longest unused went first
    assert "10.0.0.0" not in many.by_address and "10.0.0.10" in many.by_address
