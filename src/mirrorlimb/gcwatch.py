"""Python's garbage collector, watched: how often it ran and how long it stopped the process.

A collection holds the interpreter lock from start to end, so every Python thread waits for it:
the control thread's step as much as the event loop. The daemon moves its long-lived objects out
of the collector's reach at start (``gc.freeze``); what is left to collect comes mostly from
connections coming and going (each leaves objects in reference cycles inside aiohttp, uvloop
and python-engineio). :class:`GcWatch` counts the collections by generation and keeps their
total and longest pause (wall time), for ``/api/status`` ``gc``.
"""

from __future__ import annotations

import gc
import threading
import time
from typing import Any

NS_PER_MS = 1e6


class GcWatch:
    """Collections by generation, their total and longest pause, since :meth:`install`.

    The callback runs on whichever thread's allocation started the collection, with the
    interpreter lock held (no other Python code runs meanwhile), so plain counters suffice;
    :meth:`snapshot` may run on any thread.
    """

    def __init__(self) -> None:
        self.collections = [0, 0, 0]
        self.total_ns = [0, 0, 0]
        self.longest_ns = [0, 0, 0]
        self.collected = 0  # unreachable objects freed
        self.last_ns = 0  # monotonic time the last collection ended
        self._t0 = 0
        self._installed = False
        self._lock = threading.Lock()

    def __call__(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._t0 = time.perf_counter_ns()
            return
        dt = time.perf_counter_ns() - self._t0
        g = info.get("generation", 2)
        if not 0 <= g <= 2:
            return
        self.collections[g] += 1
        self.total_ns[g] += dt
        if dt > self.longest_ns[g]:
            self.longest_ns[g] = dt
        self.collected += info.get("collected", 0)
        self.last_ns = time.monotonic_ns()

    def install(self) -> None:
        """Start watching (idempotent)."""
        with self._lock:
            if not self._installed:
                gc.callbacks.append(self)
                self._installed = True

    def uninstall(self) -> None:
        """Stop watching (idempotent); the counts stay."""
        with self._lock:
            if self._installed:
                gc.callbacks.remove(self)
                self._installed = False

    def snapshot(self, now_ns: int | None = None) -> dict[str, Any]:
        """JSON-ready: per generation ``collections``, ``total_ms``, ``longest_ms``; the
        unreachable objects ``collected``; ``frozen`` (objects moved out of reach at start);
        ``last_age_s`` (since the last collection; None before one)."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        return {
            "collections": list(self.collections),
            "total_ms": [round(t / NS_PER_MS, 3) for t in self.total_ns],
            "longest_ms": [round(t / NS_PER_MS, 3) for t in self.longest_ns],
            "collected": self.collected,
            "frozen": gc.get_freeze_count(),
            "last_age_s": round((now - self.last_ns) / 1e9, 1) if self.last_ns else None,
        }
