"""The input socket (``/ws/input``): the page's frames over a plain WebSocket, real TLS server.

It speaks for a Socket.IO session (``?sid=``), so those tests connect a python-socketio client
first, as the page does, and then an aiohttp WebSocket for its sid.
"""

from __future__ import annotations

import json
import ssl
from collections.abc import Callable
from typing import Any

import aiohttp
import numpy as np
import pytest

from mirrorlimb.inputs.hub import InputHub
from mirrorlimb.inputs.webxr import ingest_payload
from mirrorlimb.transport.web import (
    INPUT_SOCKET_PATH,
    WS_CLOSE_LEFT,
    WS_CLOSE_REPLACED,
    WebServer,
)
from test_web import (
    TOKEN,
    Client,
    MakeServer,
    hand_frame,
    handle_frame,
    recording_hub,
    wait_until,
)

# (fixtures)
from test_web import cert as cert
from test_web import client_ssl as client_ssl
from test_web import clients as clients
from test_web import make_server as make_server


def url(server: WebServer, **query: str) -> str:
    q = "&".join(f"{k}={v}" for k, v in query.items())
    return f"https://127.0.0.1:{server.port}{INPUT_SOCKET_PATH}?{q}"


def counts(server: WebServer) -> dict[str, Any]:
    snap: dict[str, Any] = server.web_snapshot(0)["input_sockets"]
    return snap


@pytest.fixture
async def http(client_ssl: ssl.SSLContext) -> Any:
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=client_ssl)) as s:
        yield s


async def controller(server: WebServer, clients: Callable[[], Client]) -> tuple[Client, str]:
    c = clients()
    await c.connect(server.port)
    await wait_until(lambda: c.roles == ["controller"])
    sid = c.sio.get_sid()
    assert sid is not None and sid in server.client_sids
    return c, sid


async def test_frames_over_the_input_socket_are_the_socketio_events_frames(
    make_server: MakeServer,
    clients: Callable[[], Client],
    http: aiohttp.ClientSession,
) -> None:
    """Accepted like Socket.IO events: robot frame, same source, recorded verbatim; and the
    recording replays to the same hub."""
    hub, raw = recording_hub()
    server = await make_server(hub)
    _, sid = await controller(server, clients)
    wire = json.dumps(handle_frame(1, trigger=0.75))
    hand = json.dumps(hand_frame(1))
    async with http.ws_connect(url(server, token=TOKEN, sid=sid)) as ws:
        await ws.send_str("controller-data\n" + wire)
        await ws.send_str("hand-data\n" + hand)
        await wait_until(lambda: hub.stats["webxr_hand"].frames == 1)
        assert counts(server)["open"] == 1
    assert hub.stats["webxr_handle"].frames == 1
    sample = hub.handle["right"].get()
    assert sample is not None and sample.source == "socketio:controller-data"
    np.testing.assert_allclose(sample.frame.pose.position, [0.3, -0.1, 1.2], atol=1e-9)
    assert sample.frame.buttons[0].value == 0.75
    assert [(s, p) for s, _, p in raw] == [
        ("socketio:controller-data", wire),
        ("socketio:hand-data", hand),
    ]
    replayed = InputHub()
    assert all(ingest_payload(replayed, s, p, t) for s, t, p in raw)
    again = replayed.handle["right"].get()
    assert again is not None
    np.testing.assert_array_equal(again.frame.pose.position, sample.frame.pose.position)
    await wait_until(lambda: counts(server)["open"] == 0)
    c = counts(server)
    assert (c["opened"], c["closed"], c["messages"]) == (1, 1, 2)


async def test_refused_input_sockets_are_counted_by_reason(
    make_server: MakeServer,
    clients: Callable[[], Client],
    http: aiohttp.ClientSession,
) -> None:
    server = await make_server()
    _, sid = await controller(server, clients)
    cases = [
        ({"sid": sid}, {}, 401),
        ({"token": "wrong", "sid": sid}, {}, 401),
        ({"token": TOKEN, "sid": "not-a-session"}, {}, 409),
        ({"token": TOKEN}, {}, 409),
        ({"token": TOKEN, "sid": sid}, {"Origin": "https://evil.example"}, 403),
    ]
    for query, headers, status in cases:
        with pytest.raises(aiohttp.WSServerHandshakeError) as err:
            await http.ws_connect(url(server, **query), headers=headers)
        assert err.value.status == status
    assert server.web_snapshot(0)["rejected"] == {
        "ws_no_token": 1,
        "ws_bad_token": 1,
        "ws_unknown_sid": 2,
        "ws_bad_origin": 1,
    }
    assert counts(server)["opened"] == 0


async def test_an_observers_frames_are_dropped_and_odd_messages_counted(
    make_server: MakeServer,
    clients: Callable[[], Client],
    http: aiohttp.ClientSession,
) -> None:
    """Only the controller's input counts; messages that are not ``<event>\\n<payload>`` text
    are counted and dropped, and the socket stays open for the next good frame."""
    hub = InputHub()
    server = await make_server(hub)
    await controller(server, clients)
    obs = clients()
    await obs.connect(server.port)
    await wait_until(lambda: obs.roles == ["observer"])
    frame = "controller-data\n" + json.dumps(handle_frame(1))
    async with http.ws_connect(url(server, token=TOKEN, sid=obs.sio.get_sid())) as ws:
        await ws.send_str(frame)
        await wait_until(lambda: hub.stats["webxr_handle"].drops.get("not_controller") == 1)
    sid = server.controller_sid
    assert sid is not None
    async with http.ws_connect(url(server, token=TOKEN, sid=sid)) as ws:
        await ws.send_str("{no event name}")
        await ws.send_str("camera-data\n{}")
        await ws.send_bytes(b"controller-data\n{}")
        await ws.send_str("controller-data\n{broken")
        padded = {**handle_frame(2), "pad": "x" * 70_000}
        await ws.send_str("controller-data\n" + json.dumps(padded))
        await ws.send_str(frame)
        await wait_until(lambda: hub.stats["webxr_handle"].frames == 1)
    assert hub.stats["webxr_handle"].drops == {
        "not_controller": 1,
        "bad_json": 1,
        "too_large": 1,
    }
    snap = counts(server)
    assert (snap["bad_event"], snap["binary"], snap["messages"]) == (2, 1, 7)


async def test_a_message_beyond_the_limit_closes_the_socket_and_is_counted(
    make_server: MakeServer,
    clients: Callable[[], Client],
    http: aiohttp.ClientSession,
) -> None:
    hub = InputHub()
    server = await make_server(hub, max_message_bytes=2048)
    _, sid = await controller(server, clients)
    async with http.ws_connect(url(server, token=TOKEN, sid=sid)) as ws:
        await ws.send_str("controller-data\n" + "x" * 20_000)
        msg = await ws.receive()
        assert msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED)
        # (aiohttp drops the connection at once: the client may see no close frame)
        assert ws.close_code in (
            aiohttp.WSCloseCode.MESSAGE_TOO_BIG,
            aiohttp.WSCloseCode.ABNORMAL_CLOSURE,
        )
    await wait_until(lambda: counts(server)["too_large_closed"] == 1)
    assert hub.stats["webxr_handle"].frames == 0


async def test_the_socket_closes_when_its_socketio_client_leaves_or_a_newer_one_opens(
    make_server: MakeServer,
    clients: Callable[[], Client],
    http: aiohttp.ClientSession,
) -> None:
    server = await make_server()
    c, sid = await controller(server, clients)
    first = await http.ws_connect(url(server, token=TOKEN, sid=sid))
    second = await http.ws_connect(url(server, token=TOKEN, sid=sid))
    msg = await first.receive()
    assert msg.type is aiohttp.WSMsgType.CLOSE and first.close_code == WS_CLOSE_REPLACED
    assert counts(server)["replaced"] == 1 and counts(server)["open"] == 1
    await c.sio.disconnect()
    msg = await second.receive()
    assert msg.type is aiohttp.WSMsgType.CLOSE and second.close_code == WS_CLOSE_LEFT
    await wait_until(lambda: counts(server)["open"] == 0)
    assert counts(server)["closed"] == 2
    await first.close()
    await second.close()


async def test_off_in_the_config_the_route_is_not_there(
    make_server: MakeServer,
    clients: Callable[[], Client],
    http: aiohttp.ClientSession,
) -> None:
    server = await make_server(input_socket=False)
    _, sid = await controller(server, clients)
    with pytest.raises(aiohttp.WSServerHandshakeError) as err:
        await http.ws_connect(url(server, token=TOKEN, sid=sid))
    assert err.value.status == 404
    assert counts(server)["enabled"] is False
