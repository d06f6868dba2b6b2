"""Operating-system scheduling for the daemon's threads.

The control thread wakes 100 times a second for ~1-2 ms of work; on a loaded machine the OS
may leave it waiting on the run queue behind the recorder, the camera renderer or another
process, which shows up as late ticks and a long tail in tick duration. Where the process is
allowed to (root, CAP_SYS_NICE or an ``RLIMIT_RTPRIO`` above 0), the control thread takes a
real-time FIFO priority, as robot control loops usually do; otherwise it tries a higher nice
value, and otherwise keeps what it has. Background threads (recorder, cameras) lower their own
nice value, which needs no privilege.

Linux applies both per thread (``sched_setscheduler(0, ...)`` and ``setpriority`` on the
thread id); elsewhere every call here is a no-op that says so.
"""

from __future__ import annotations

import logging
import os
import threading

from .errors import ConfigError

log = logging.getLogger(__name__)

#: control.thread_priority choices.
PRIORITY_MODES = ("auto", "realtime", "normal")
#: The nice value ``auto`` asks for when real-time scheduling is not allowed.
CONTROL_NICE = -10
#: The nice value background threads take (below the control thread and the event loop).
BACKGROUND_NICE = 5


def raise_current_thread(mode: str, rt_priority: int) -> str:
    """Give the calling thread the control priority ``mode`` asks for; returns what it got.

    ``auto``: SCHED_FIFO at ``rt_priority`` if allowed, else nice ``CONTROL_NICE``, else
    unchanged. ``realtime``: SCHED_FIFO or :class:`ConfigError` saying why. ``normal``: no
    change. The result reads e.g. ``"SCHED_FIFO 10"``, ``"nice -10"``, ``"normal"``.
    """
    if mode not in PRIORITY_MODES:
        raise ConfigError(
            f"control.thread_priority: {mode!r} is not one of {', '.join(PRIORITY_MODES)}"
        )
    if mode == "normal":
        return "normal"
    setsched = getattr(os, "sched_setscheduler", None)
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
