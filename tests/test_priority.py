"""Thread scheduling: the control thread's priority, background threads' nice values."""

from __future__ import annotations

import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest

from mirrorlimb import priority
from mirrorlimb.errors import ConfigError

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread Linux")


def _in_thread(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` on a fresh thread (scheduling changes die with it) and return its result."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = fn()
        except BaseException as exc:  # re-raised in the caller
            out["error"] = exc

    t = threading.Thread(target=run)
    t.start()
    t.join(10.0)
    if "error" in out:
        raise out["error"]
    return out["value"]


def _may_use_fifo() -> bool:
    def probe() -> bool:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (OSError, AttributeError):
            return False
        return True

    return bool(_in_thread(probe))


def test_normal_changes_nothing() -> None:
    def run() -> tuple[str, str]:
        return priority.raise_current_thread("normal", 10), priority.describe_current_thread()

    got, now = _in_thread(run)
    assert got == "normal" and now == "normal"


def test_unknown_mode_is_refused() -> None:
    with pytest.raises(ConfigError, match="auto, realtime, normal"):
        priority.raise_current_thread("fast", 10)


@linux_only
def test_auto_takes_the_best_it_may_and_says_so() -> None:
    def run() -> tuple[str, str]:
        return priority.raise_current_thread("auto", 12), priority.describe_current_thread()

    got, now = _in_thread(run)
    assert got == now
    if _may_use_fifo():
        assert got == "SCHED_FIFO 12"
    else:
        assert got in ("nice -10", "normal")
    # the caller's thread is untouched
    assert priority.describe_current_thread() == "normal"


@linux_only
def test_auto_never_takes_fifo_on_a_shared_only_cpu() -> None:
    def run() -> tuple[str, str]:
        got = priority.raise_current_thread("auto", 10, fifo_safe=False)
        return got, priority.describe_current_thread()

    got, now = _in_thread(run)
    assert got == now and got in ("nice -10", "normal")


@linux_only
def test_realtime_refused_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    # The OS refusal is faked: as root (CI) the real call always succeeds.
    def refuse(*_: Any) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(ConfigError, match="CAP_SYS_NICE") as info:
        _in_thread(lambda: priority.raise_current_thread("realtime", 10))
    assert "auto" in str(info.value)
    # auto falls back instead of failing
    got = _in_thread(lambda: priority.raise_current_thread("auto", 10))
    assert got in ("nice -10", "normal")


@linux_only
def test_background_threads_lower_themselves() -> None:
    def run() -> tuple[bool, int]:
        ok = priority.lower_current_thread(7)
        return ok, os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    ok, nice = _in_thread(run)
    assert ok and nice >= 7
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) < 7


@linux_only
def test_control_loop_reports_and_refuses(monkeypatch: pytest.MonkeyPatch, g1: Any) -> None:
    from mirrorlimb import config
    from mirrorlimb.control.pipeline import Pipeline
    from mirrorlimb.daemon import ControlLoop
    from mirrorlimb.inputs.hub import InputHub

    cfg = config.from_dict({})
    loop = ControlLoop(Pipeline(cfg, g1, InputHub()), thread_priority="auto")
    loop.start()
    try:
        assert loop.priority != "not started"
        assert loop.snapshot(0)["thread_priority"] == loop.priority
    finally:
        loop.stop()

    def refuse(*_: Any) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    strict = ControlLoop(Pipeline(cfg, g1, InputHub()), thread_priority="realtime")
    with pytest.raises(ConfigError, match="realtime"):
        strict.start()
    assert not strict.running


def _waiter(pacer: priority.TickPacer, need_ns: int) -> tuple[threading.Thread, threading.Event]:
    done = threading.Event()

    def run() -> None:
        pacer.wait_for_room(need_ns)
        done.set()

    t = threading.Thread(target=run)
    t.start()
    return t, done


def test_pacer_without_a_loop_never_waits() -> None:
    pacer = priority.TickPacer()
    pacer.wait_for_room(10**9)  # no tick scheduled: returns at once
    pacer.tick_finished(time.monotonic_ns() + 10**9)
    pacer.stopped()
    pacer.wait_for_room(10**9)
    assert pacer.waits == 0


def test_pacer_holds_background_work_through_a_tick() -> None:
    pacer = priority.TickPacer()
    pacer.MAX_WAIT_S = 5.0
    pacer.tick_finished(time.monotonic_ns() + 10**9)  # next tick far away: room
    pacer.wait_for_room(1_000_000)
    assert pacer.waits == 0
    pacer.tick_started()
    t, done = _waiter(pacer, 300_000)
    assert not done.wait(0.05)  # a tick is running: the worker waits
    pacer.tick_finished(time.monotonic_ns() + 10**9)
    t.join(5.0)
    assert done.is_set() and pacer.waits == 1


def test_pacer_lets_a_due_tick_run_first() -> None:
    pacer = priority.TickPacer()
    pacer.MAX_WAIT_S = 5.0
    pacer.tick_finished(time.monotonic_ns() + 500_000_000)  # due in 0.5 s
    t, done = _waiter(pacer, 10**9)  # needs 1 s of room: not before that tick
    assert not done.wait(0.05)
    pacer.tick_started()
    assert not done.wait(0.05)
    pacer.tick_finished(time.monotonic_ns() + 5 * 10**9)
    t.join(5.0)
    assert done.is_set()
    # an overdue tick (a loop behind or gone) is not waited for
    pacer.tick_finished(time.monotonic_ns() - 10_000_000)
    before = pacer.waits
    pacer.wait_for_room(1_000_000)
    assert pacer.waits == before


def test_pacer_counts_a_requested_step_as_busy_until_it_is_taken() -> None:
    pacer = priority.TickPacer()
    pacer.tick_finished(time.monotonic_ns() + 10**9)  # next tick far away: room
    assert pacer.delay_ns(100_000) == 0 and not pacer.requested()
    pacer.request()  # input arrived: the control thread is woken, not yet running
    assert pacer.requested() and pacer.delay_ns(100_000) == pacer.STEP_GUESS_NS
    pacer.request()
    pacer.take_requests()  # the control thread serves both
    assert not pacer.requested() and pacer.delay_ns(100_000) == 0
    pacer.request()
    pacer.REQUEST_STALE_NS = 0  # a request nobody takes (a stalled loop) is not waited on
    assert not pacer.requested() and pacer.delay_ns(100_000) == 0
    pacer.REQUEST_STALE_NS = 10**10
    assert pacer.requested()
    pacer.stopped()  # the loop ended: nothing to wait for
    assert not pacer.requested() and pacer.delay_ns(100_000) == 0
    pacer.wait_for_room(10**9)  # threads' waits are about ticks only
    assert pacer.waits == 0


def test_a_woken_control_loop_takes_its_request(g1: Any) -> None:
    from mirrorlimb import config
    from mirrorlimb.control.pipeline import Pipeline
    from mirrorlimb.daemon import ControlLoop
    from mirrorlimb.inputs.hub import InputHub

    loop = ControlLoop(Pipeline(config.from_dict({}), g1, InputHub()))
    pacer = loop.pacer
    pacer.REQUEST_STALE_NS = 10**10  # however slow the machine, only taking it ends it
    t0 = time.monotonic_ns()
    loop.start()
    try:
        for n in range(1, 21):
            loop.wake()  # what the input hub calls on each sample
            assert pacer.requests == n
            for _ in range(500):
                if not pacer.requested():
                    break
                time.sleep(0.002)
            assert pacer.taken == n and not pacer.requested()
            assert pacer.taken_ns >= t0  # when (the fan-out writes in the quiet after a step)
    finally:
        loop.stop()
    assert not loop.running and not pacer.requested()
