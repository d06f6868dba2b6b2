"""The observers' fan-out (transport.scene.ObserverFanout) against a real daemon on loopback
(TLS, python-socketio clients): observers spread over the scene's ticks, each at its rate and
in order, nobody starved as observers come and go or when the control thread is always busy."""

from __future__ import annotations

import asyncio
import io
import itertools
import ssl
import struct
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

import aiohttp
import pytest
import socketio

from mirrorlimb import config
from mirrorlimb.daemon import Daemon
from mirrorlimb.robots import Robot, load_robot
from mirrorlimb.transport.scene import ObserverFanout
from support import loopback_overrides

TOKEN = "fanout-test-token-0123"


@pytest.fixture(scope="module")
def panda() -> Robot:
    return load_robot("panda")


@pytest.fixture
async def daemon(panda: Robot, tmp_path: Path) -> AsyncIterator[Daemon]:
    cfg = config.load(overrides=loopback_overrides(tmp_path / "rec", **{"server.token": TOKEN}))
    d = Daemon(cfg, robot=panda, out=io.StringIO())
    await d.start()
    try:
        yield d
    finally:
        await d.shutdown()


@pytest.fixture
async def http(daemon: Daemon) -> AsyncIterator[aiohttp.ClientSession]:
    assert daemon.cert is not None
    ctx = ssl.create_default_context(cafile=str(daemon.cert.path))
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(ssl=ctx, limit=0)) as s:
        yield s


def _seq(msg: bytes) -> int:
    """The sequence number of a scene-poses or scene-targets message (u32 at offset 4)."""
    return int(struct.unpack_from("<I", msg, 4)[0])


class Page:
    """A subscribed page: what it got of each stream (sequence numbers, HUD stamps)."""

    def __init__(self, session: aiohttp.ClientSession) -> None:
        self.sio = socketio.AsyncClient(http_session=session, reconnection=False)
        self.roles: list[str] = []
        self.poses: list[int] = []
        self.targets: list[int] = []
        self.huds: list[float] = []
        self.sio.on("role", lambda m: self.roles.append(m["role"]))
        self.sio.on("scene-poses", lambda m: self.poses.append(_seq(m)))
        self.sio.on("scene-targets", lambda m: self.targets.append(_seq(m)))
        self.sio.on("hud", lambda m: self.huds.append(m["t_unix_ms"]))

    async def open(self, d: Daemon) -> Page:
        assert d.web is not None
        await self.sio.connect(
            f"https://127.0.0.1:{d.web.port}", auth={"token": TOKEN}, transports=["websocket"]
        )
        await self.sio.emit("scene-subscribe")
        return self

    @property
    def sid(self) -> str:
        sid = self.sio.get_sid()
        assert sid is not None
        return str(sid)

    def clear(self) -> None:
        self.poses.clear()
        self.targets.clear()
        self.huds.clear()

    def copy(self) -> dict[str, list[Any]]:
        return {"poses": list(self.poses), "targets": list(self.targets), "huds": list(self.huds)}


async def _until(cond: Callable[[], Any], timeout_s: float = 10.0) -> None:
    for _ in range(int(timeout_s / 0.01)):
        if cond():
            return
        await asyncio.sleep(0.01)
    raise AssertionError("condition not reached")


async def _record(pages: list[Page], seconds: float) -> list[dict[str, list[Any]]]:
    """What each page got in ``seconds`` (all cleared and read at the same moment)."""
    for p in pages:
        p.clear()
    await asyncio.sleep(seconds)
    return [p.copy() for p in pages]


def _fanout(d: Daemon) -> ObserverFanout:
    assert d.scene is not None
    return d.scene.observers


def _increasing(xs: list[Any]) -> bool:
    return all(a < b for a, b in itertools.pairwise(xs))


def _within(xs: set[int], lo: int, hi: int) -> set[int]:
    return {x for x in xs if lo < x < hi}


async def test_observers_share_the_ticks_each_at_its_rate_and_in_order(
    daemon: Daemon, http: aiohttp.ClientSession
) -> None:
    ctl = await Page(http).open(daemon)  # the first to connect controls
    await _until(lambda: ctl.roles == ["controller"] and ctl.poses)
    observers = list(await asyncio.gather(*(Page(http).open(daemon) for _ in range(8))))
    fan = _fanout(daemon)
    try:
        await _until(lambda: all(len(o.poses) >= 2 and o.huds for o in observers))
        ctl_got, *got = await _record([ctl, *observers], 3.0)
        # nine subscribers (the controller too: skipped when its group is due) in 4 groups
        assert fan.groups == daemon.scene.observer_every == 4  # type: ignore[union-attr]
        assert sorted(fan.group_sizes) == [2, 2, 2, 3]
        assert fan.largest_turn <= 2  # a tick writes to one group, never to all eight
        n_ctl = len(ctl_got["poses"])
        assert n_ctl >= 135, n_ctl  # ~180 at 60 Hz, with room for a loaded machine
        n_targets, n_hud = len(ctl_got["targets"]), len(ctl_got["huds"])
        assert n_targets >= 60 and n_hud >= 10, (n_targets, n_hud)  # ~90 at 30 Hz, ~15 at 5
        ctl_poses = set(ctl_got["poses"])
        lo, hi = min(ctl_poses), max(ctl_poses)
        groups: dict[int, list[set[int]]] = {}
        for o, g in zip(observers, got, strict=True):
            for stream in ("poses", "targets", "huds"):
                assert _increasing(g[stream]), (stream, g[stream])  # in order, none twice
            # every 4th tick's message (15 Hz), the targets at half theirs, the HUD at its own
            assert n_ctl / 5 <= len(g["poses"]) <= n_ctl / 3, (n_ctl, len(g["poses"]))
            assert n_targets / 3 <= len(g["targets"]) <= n_targets / 1.5
            assert 0.6 * n_hud <= len(g["huds"]) <= 1.4 * n_hud + 1, (n_hud, len(g["huds"]))
            poses = set(g["poses"])
            assert _within(poses, lo, hi) <= ctl_poses  # the controller's messages, fewer
            where = fan.group_of(o.sid)
            assert where is not None
            groups.setdefault(where[0], []).append(poses)
        # a group gets its own ticks' messages: observers of one group got the same ones,
        # and no two groups got one in common
        assert sorted(len(members) for members in groups.values()) == [2, 2, 2, 2]
        for members in groups.values():
            lo_g = max(min(s) for s in members)
            hi_g = min(max(s) for s in members)
            assert _within(members[0], lo_g, hi_g) == _within(members[1], lo_g, hi_g)
        for a, b in itertools.combinations(groups.values(), 2):
            assert not (a[0] | a[1]) & (b[0] | b[1])
    finally:
        for p in (ctl, *observers):
            await p.sio.disconnect()
    await _until(lambda: len(fan) == 0)
    assert fan.group_sizes == [0, 0, 0, 0]


async def test_the_rotation_starves_nobody_as_observers_come_and_go(
    daemon: Daemon, http: aiohttp.ClientSession
) -> None:
    fan = _fanout(daemon)
    ctl = await Page(http).open(daemon)
    await _until(lambda: ctl.roles == ["controller"] and ctl.poses)
    first = [await Page(http).open(daemon) for _ in range(6)]  # one after the other
    pages = [ctl, *first]
    try:
        await _until(lambda: all(o.poses for o in first))
        where = {o.sid: fan.group_of(o.sid) for o in first}
        assert sorted(fan.group_sizes) == [1, 2, 2, 2]
        # both observers of one group leave: the next two to come fill that group
        gone_group = next(
            g for g in range(4) if sum(1 for w in where.values() if w and w[0] == g) == 2
        )
        gone = [o for o in first if where[o.sid] and where[o.sid][0] == gone_group]  # type: ignore[index]
        for o in gone:
            await o.sio.disconnect()
            pages.remove(o)
        await _until(lambda: fan.group_sizes[gone_group] == 0)
        new = [await Page(http).open(daemon) for _ in range(2)]
        pages += new
        await _until(lambda: all(o.poses for o in new))
        assert [fan.group_of(o.sid)[0] for o in new] == [gone_group] * 2  # type: ignore[index]
        stayed = [o for o in first if o not in gone]
        assert all(fan.group_of(o.sid) == where[o.sid] for o in stayed)  # nobody moved
        ctl_got, *got = await _record(pages, 2.0)
        n_ctl = len(ctl_got["poses"])
        assert n_ctl >= 90, n_ctl
        for g in got:
            assert n_ctl / 5 <= len(g["poses"]) <= n_ctl / 3, (n_ctl, len(g["poses"]))
            assert _increasing(g["poses"]) and _increasing(g["targets"])
        # the controller leaves: the longest-connected observer takes over and from then on
        # gets the full rate; the others keep theirs
        await ctl.sio.disconnect()
        pages.remove(ctl)
        heir = stayed[0]
        await _until(lambda: heir.roles == ["observer", "controller"])
        await _until(lambda: daemon.web is not None and daemon.web.controller_sid == heir.sid)
        heir_got, *got = await _record([heir, *[p for p in pages if p is not heir]], 2.0)
        n_heir = len(heir_got["poses"])
        assert n_heir >= 90 and _increasing(heir_got["poses"]), n_heir
        for g in got:
            assert n_heir / 5 <= len(g["poses"]) <= n_heir / 3, (n_heir, len(g["poses"]))
            assert _increasing(g["poses"])
    finally:
        for p in pages:
            await p.sio.disconnect()
    await _until(lambda: len(fan) == 0)


#: what the control thread seems to be doing, as the pacer tells the fan-out: a step always
#: requested (input every millisecond, never taken); a step on input that began 10 ms ago
#: (past the quiet after it: the next input is near); one that began 1 ms ago and is done
CONTROL = {
    "step_requested": lambda pacer: pacer.request(),
    "step_began_10ms_ago": lambda pacer: setattr(
        pacer, "taken_ns", time.monotonic_ns() - 10_000_000
    ),
    "step_began_1ms_ago": lambda pacer: setattr(pacer, "taken_ns", time.monotonic_ns() - 1_000_000),
}


@pytest.mark.parametrize("control", sorted(CONTROL))
async def test_the_fanout_waits_for_room_between_control_steps_but_not_past_its_turn(
    daemon: Daemon, http: aiohttp.ClientSession, control: str
) -> None:
    """Chunks wait (counted) while a step is requested and outside the quiet after a step on
    input, but only up to their share of the tick: observers keep their rate and the
    controller's page its own; in the quiet after a step they hardly wait."""
    fan = _fanout(daemon)
    pacer = daemon.control.pacer
    ctl = await Page(http).open(daemon)
    await _until(lambda: ctl.roles == ["controller"] and ctl.poses)
    observers = [await Page(http).open(daemon) for _ in range(4)]
    stop = asyncio.Event()
    act = CONTROL[control]

    async def pretend() -> None:
        while not stop.is_set():
            act(pacer)
            await asyncio.sleep(0.001)

    task = asyncio.create_task(pretend())
    try:
        await _until(lambda: all(o.poses for o in observers))
        await asyncio.sleep(0.2)
        turns0, waits0, coalesced0 = fan.turns, fan.waits, fan.coalesced
        ctl_got, *got = await _record([ctl, *observers], 2.0)
        turns, waits = fan.turns - turns0, fan.waits - waits0
        assert turns >= 60, turns  # one chunk a turn here (at most two observers a group)
        if control == "step_began_1ms_ago":
            assert waits <= 0.5 * turns, (turns, waits)  # only for a tick now and then
        else:
            assert waits >= 0.8 * turns, (turns, waits)
        # a wait past its turn would have the next turn replace nearly every one; a slow
        # moment of a loaded machine may replace a few (CI once counted 12 over a whole test)
        coalesced = fan.coalesced - coalesced0
        assert coalesced <= 0.1 * turns, (coalesced, turns)
        n_ctl = len(ctl_got["poses"])
        assert n_ctl >= 90, n_ctl
        for g in got:
            assert n_ctl / 5 <= len(g["poses"]) <= n_ctl / 3, (n_ctl, len(g["poses"]))
            assert _increasing(g["poses"]) and _increasing(g["targets"])
    finally:
        stop.set()
        await task
        for p in (ctl, *observers):
            await p.sio.disconnect()
