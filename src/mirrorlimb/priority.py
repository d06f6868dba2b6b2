"""Operating-system scheduling for the daemon's threads.

The control thread wakes 100 times a second for ~1-2 ms of work; on a loaded machine the OS
may leave it waiting on the run queue behind the recorder, the camera renderer or another
process, which shows up as late ticks and a long tail in tick duration. Where the process is
allowed to (root, CAP_SYS_NICE or an ``RLIMIT_RTPRIO`` above 0), the control thread takes a
real-time FIFO priority, as robot control loops usually do; otherwise it tries a higher nice
value, and otherwise keeps what it has. Background threads (recorder, cameras) lower their own
nice value, which needs no privilege.

Also the two thread lifecycle helpers the daemon's thread owners share (:func:`alive`,
:func:`join`).

Linux applies both per thread (``sched_setscheduler(0, ...)`` and ``setpriority`` on the
thread id); elsewhere every call here is a no-op that says so.
"""

from __future__ import annotations

import contextlib
import logging
import os
import threading
import time
from collections.abc import Iterator

from .errors import ConfigError

log = logging.getLogger(__name__)

#: control.thread_priority choices.
PRIORITY_MODES = ("auto", "realtime", "normal")
#: The nice value ``auto`` asks for when real-time scheduling is not allowed.
CONTROL_NICE = -10
#: The nice value background threads take (below the control thread and the event loop).
BACKGROUND_NICE = 5


def raise_current_thread(mode: str, rt_priority: int, *, fifo_safe: bool = True) -> str:
    """Give the calling thread the control priority ``mode`` asks for; returns what it got.

    ``auto``: SCHED_FIFO at ``rt_priority`` if allowed and ``fifo_safe``, else nice
    ``CONTROL_NICE``, else unchanged. ``fifo_safe`` is False where the thread shares its only
    CPU with everything else: a FIFO thread that fell behind would then starve the event loop
    (the kernel leaves others only 5 %). ``realtime``: SCHED_FIFO or :class:`ConfigError`
    saying why. ``normal``: no change. The result reads e.g. ``"SCHED_FIFO 10"``,
    ``"nice -10"``, ``"normal"``.
    """
    if mode not in PRIORITY_MODES:
        raise ConfigError(
            f"control.thread_priority: {mode!r} is not one of {', '.join(PRIORITY_MODES)}"
        )
    if mode == "normal":
        return "normal"
    setsched = getattr(os, "sched_setscheduler", None)
    if mode == "auto" and not fifo_safe:
        setsched = None
    if setsched is not None and hasattr(os, "SCHED_FIFO"):
        try:
            setsched(0, os.SCHED_FIFO, os.sched_param(rt_priority))
            return f"SCHED_FIFO {rt_priority}"
        except OSError as exc:
            if mode == "realtime":
                raise ConfigError(
                    f"control.thread_priority = 'realtime': SCHED_FIFO {rt_priority} was "
                    f"refused ({exc.strerror}); it needs root, CAP_SYS_NICE or "
                    "'ulimit -r' >= the priority. Use 'auto' to fall back to nice or normal."
                ) from exc
    elif mode == "realtime":
        raise ConfigError(
            "control.thread_priority = 'realtime' needs Linux's SCHED_FIFO; use 'auto'"
        )
    tid = _thread_id()
    if tid is None:
        return "normal"
    try:
        os.setpriority(os.PRIO_PROCESS, tid, CONTROL_NICE)
        return f"nice {CONTROL_NICE}"
    except OSError:
        return "normal"


def lower_current_thread(nice: int = BACKGROUND_NICE) -> bool:
    """Give the calling thread a nice value of at least ``nice`` (a lower priority than the
    control thread and the event loop); always allowed on Linux. Returns whether it is so."""
    tid = _thread_id()
    if tid is None:
        return False
    try:
        if os.getpriority(os.PRIO_PROCESS, tid) < nice:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
        return True
    except OSError as exc:  # not expected on Linux; nothing depends on it
        log.debug("could not lower the thread priority: %s", exc)
        return False


def split_cpus() -> tuple[int | None, frozenset[int]]:
    """(the CPU for the control thread, the CPUs for every other thread) when the calling
    thread may run on two or more CPUs: the highest-numbered one for control, the rest for
    the others; (None, all of them) otherwise or where affinity is unknown (not Linux)."""
    getaff = getattr(os, "sched_getaffinity", None)
    if getaff is None:
        return None, frozenset()
    cpus = frozenset(getaff(0))
    if len(cpus) < 2:
        return None, cpus
    control = max(cpus)
    return control, cpus - {control}


def set_current_thread_cpus(cpus: frozenset[int] | set[int]) -> bool:
    """Restrict the calling thread (and threads it starts later) to ``cpus``; False where
    that is not possible (not Linux, an empty or foreign set)."""
    setaff = getattr(os, "sched_setaffinity", None)
    if setaff is None or not cpus:
        return False
    try:
        setaff(0, cpus)
    except OSError as exc:
        log.debug("could not set the CPU affinity to %s: %s", sorted(cpus), exc)
        return False
    return True


def describe_current_thread() -> str:
    """The calling thread's scheduling, in :func:`raise_current_thread`'s words."""
    getsched = getattr(os, "sched_getscheduler", None)
    if getsched is not None and hasattr(os, "SCHED_FIFO") and getsched(0) == os.SCHED_FIFO:
        return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
    tid = _thread_id()
    if tid is None:
        return "normal"
    nice = os.getpriority(os.PRIO_PROCESS, tid)
    return "normal" if nice == 0 else f"nice {nice}"


def _thread_id() -> int | None:
    """The kernel's id of the calling thread where per-thread nice exists (Linux)."""
    if not hasattr(os, "setpriority") or not os.path.isdir("/proc/self/task"):
        return None
    return threading.get_native_id()


class TickPacer:
    """Tells background threads when the control tick is about to run, so they stay off the
    GIL then: Python runs one thread at a time, and a writer thread in the middle of encoding
    a message when a tick wakes delays that tick by up to the writer's next pause.

    The control loop calls :meth:`tick_started` and :meth:`tick_finished` (with the time of
    the next tick); a background thread calls :meth:`wait_for_room` before a piece of work
    that holds the GIL for up to ``need_ns``. All times are ``time.monotonic_ns``.

    A control step on input arrival is announced before it runs: the event loop's thread calls
    :meth:`request` as it wakes the control thread (which then still has to get a CPU and the
    GIL), the control thread :meth:`take_requests` as it clears its wake-up. Between the two,
    :meth:`delay_ns` (the event loop's own work) says "not now" as during a tick.
    """

    #: A request not taken after this long is not waited for (a stalled or stopped loop).
    REQUEST_STALE_NS = 20_000_000
    #: What :meth:`delay_ns` answers while a step is requested or running: about one step.
    STEP_GUESS_NS = 1_000_000

    #: The longest a background thread waits (a stopped or stalled loop never blocks it).
    MAX_WAIT_S = 0.02
    #: A tick this late is not waited for (the loop is behind, stopping or stopped).
    LATE_NS = 1_000_000
    #: What :meth:`delay_ns` expects a tick to take (asyncio sleeps past its end).
    TICK_GUESS_NS = 1_500_000

    def __init__(self) -> None:
        self._idle = threading.Event()
        self._idle.set()
        self._next_tick_ns = 0  # 0: no tick scheduled (no loop): never wait
        self.waits = 0  # how often a background thread waited for a tick
        # steps requested (event loop thread) and taken (control thread): busy while unequal
        self.requests = 0
        self.taken = 0
        self._request_ns = 0
        self.taken_ns = 0  # when the control thread last took requests (a step on input began)

    def tick_started(self) -> None:
        self._idle.clear()

    def tick_finished(self, next_tick_ns: int) -> None:
        self._next_tick_ns = next_tick_ns
        self._idle.set()

    def request(self) -> None:
        """A control step was asked for (input arrived; called by the one thread that wakes
        the control loop): busy until the control thread takes it."""
        self._request_ns = time.monotonic_ns()
        self.requests += 1

    def take_requests(self) -> None:
        """The control thread is about to serve every request made so far."""
        self.taken_ns = time.monotonic_ns()
        self.taken = self.requests

    def requested(self) -> bool:
        """Whether a step was requested and not yet taken (and not for long: see
        ``REQUEST_STALE_NS``)."""
        return self.requests != self.taken and (
            time.monotonic_ns() - self._request_ns < self.REQUEST_STALE_NS
        )

    def stopped(self) -> None:
        """The loop ended: nothing to wait for any more."""
        self._next_tick_ns = 0
        self.taken = self.requests
        self._idle.set()

    def delay_ns(self, need_ns: int) -> int:
        """For asyncio code, which must not block: 0 when there is room for ``need_ns`` of
        work now, else how long to sleep before asking again. No room while a tick or a step
        runs, is requested, or is due within ``need_ns``."""
        nxt = self._next_tick_ns
        if not nxt:
            return 0
        if self.requested():
            return self.STEP_GUESS_NS
        now = time.monotonic_ns()
        if self._idle.is_set():
            if now + need_ns < nxt or now > nxt + self.LATE_NS:
                return 0
            return nxt - now + self.TICK_GUESS_NS
        return self.TICK_GUESS_NS

    def wait_for_room(self, need_ns: int) -> None:
        """Return when a tick is neither running nor due within ``need_ns`` (or after
        ``MAX_WAIT_S`` in all)."""
        waited = False
        deadline = time.monotonic_ns() + int(self.MAX_WAIT_S * 1e9)
        while True:
            nxt = self._next_tick_ns
            now = time.monotonic_ns()
            if not nxt or now >= deadline:
                break
            if self._idle.is_set():
                if now + need_ns < nxt:
                    break  # room before the next tick
                if now > nxt + self.LATE_NS:
                    break  # overdue: the loop is behind or gone; do not wait on it
                waited = True
                time.sleep(max(nxt - now, 50_000) / 1e9)  # until it starts
                continue
            waited = True
            self._idle.wait((deadline - now) / 1e9)  # until it ends
        if waited:
            self.waits += 1


def alive(thread: threading.Thread | None) -> bool:
    """Whether ``thread`` exists and runs."""
    return thread is not None and thread.is_alive()


def join(thread: threading.Thread | None, timeout_s: float) -> None:
    """Wait up to ``timeout_s`` for ``thread`` to end; a no-op for none, a finished thread,
    or the calling thread itself (a stop requested from inside it)."""
    if alive(thread) and thread is not threading.current_thread():
        assert thread is not None
        thread.join(timeout_s)


@contextlib.contextmanager
def keep_current_thread_scheduling() -> Iterator[None]:
    """Put the calling thread's scheduling policy back as it was after the block.

    Some libraries change the scheduling of the threads they touch: SVT-AV1 (the AV1 encoder
    of ``mirrorlimb export``), run as root, switches its caller to SCHED_FIFO 99, which would
    then outrank everything on the machine for the rest of the process's life.
    """
    try:
        policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    except OSError:  # not supported here: nothing to keep
        yield
        return
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            if os.sched_getscheduler(0) != policy or os.sched_getparam(0) != param:
                os.sched_setscheduler(0, policy, param)
