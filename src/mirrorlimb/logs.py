"""Rate-limited logging of bad input: a flood of garbage cannot flood the log."""

from __future__ import annotations

import logging

NS_PER_S = 1_000_000_000


class RateLimitedLog:
    """At most one log line per ``reason`` per ``interval_s``; suppressed lines are counted."""

    def __init__(self, logger: logging.Logger, interval_s: float = 5.0) -> None:
        self._logger = logger
        self._interval_ns = int(interval_s * NS_PER_S)
        self._last: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, reason: str, now_ns: int, message: str, *args: object) -> bool:
        """Log unless ``reason`` was logged within the interval; True when a line was written."""
        last = self._last.get(reason)
        if last is not None and now_ns - last < self._interval_ns:
            self._suppressed[reason] = self._suppressed.get(reason, 0) + 1
            return False
        extra = self._suppressed.pop(reason, 0)
        self._last[reason] = now_ns
        if extra:
            self._logger.warning(message + " (%d similar suppressed)", *args, extra)
        else:
            self._logger.warning(message, *args)
        return True
