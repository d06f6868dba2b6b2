"""Operator feedback taken from the control thread: the arms' targets (for the ghost wrist in
the headset) and haptic cues (engage/release, contact onset), each without per-tick allocation.

- :class:`ArmTargets`: per arm the teleop target pose and flags (has a target, engaged, reached
  by the last IK solve), published after every tick into preallocated arrays under a lock and
  read by the event loop (like :class:`~mirrorlimb.sim.scene_export.BodyPoses`);
- :class:`HapticLimiter`: at most one cue per side per ``min_interval_ns``;
- :class:`EdgeDetector`: per side, which booleans turned on (onset) or off since the last call.

No I/O and no transport here: the daemon hands cues to the scene channel's queue.
"""

from __future__ import annotations

import threading

import numpy as np

from mirrorlimb.geometry import F64
from mirrorlimb.wire.scene_targets import FLAG_ENGAGED, FLAG_REACHED, FLAG_TARGET

#: Haptic cue kinds (the ``haptic`` event's ``kind``).
ENGAGE = "engage"
RELEASE = "release"
CONTACT = "contact"
RECORD_START = "record_start"
RECORD_STOP = "record_stop"
KINDS = (ENGAGE, RELEASE, CONTACT, RECORD_START, RECORD_STOP)


class ArmTargets:
    """The newest per-arm targets of ``sides``; see the module docstring."""

    def __init__(self, sides: tuple[str, ...]) -> None:
        self.sides = sides
        self.n = len(sides)
        self._flags = np.zeros(self.n, dtype=np.uint8)
        self._pos = np.zeros((self.n, 3))
        self._quat = np.zeros((self.n, 4))
        self._quat[:, 3] = 1.0
        self._lock = threading.Lock()
        self.seq = 0

    def publish(
        self, k: int, has_target: bool, engaged: bool, reached: bool, pos_m: F64, quat_xyzw: F64
    ) -> None:
        """Set arm ``k`` (index into ``sides``); call :meth:`commit` after the last arm."""
        flags = (FLAG_TARGET if has_target else 0) | (FLAG_ENGAGED if engaged else 0)
        with self._lock:
            self._flags[k] = flags | (FLAG_REACHED if reached else 0)
            if has_target:
                self._pos[k] = pos_m
                self._quat[k] = quat_xyzw

    def commit(self) -> None:
        with self._lock:
            self.seq += 1

    def read_into(self, flags_out: np.ndarray, pos_out: F64, quat_out: F64) -> int:
        """Copy the newest snapshot out; returns its seq (0: nothing published yet)."""
        with self._lock:
            flags_out[:] = self._flags
            pos_out[:] = self._pos
            quat_out[:] = self._quat
            return self.seq


class HapticLimiter:
    """At most one cue per side per ``min_interval_ns`` (later cues inside it are dropped)."""

    def __init__(self, sides: tuple[str, ...], min_interval_ns: int) -> None:
        if min_interval_ns < 0:
            raise ValueError(f"min_interval_ns = {min_interval_ns}: must be >= 0")
        self.min_interval_ns = min_interval_ns
        self._last_ns = dict.fromkeys(sides, -(1 << 62))
        self._lock = threading.Lock()  # the control thread and the API both ask
        self.dropped = 0

    def allow(self, side: str, t_ns: int) -> bool:
        """Whether a cue for ``side`` at ``t_ns`` (monotonic ns) may go; False for an unknown
        side."""
        with self._lock:
            last = self._last_ns.get(side)
            if last is None:
                return False
            if t_ns - last < self.min_interval_ns:
                self.dropped += 1
                return False
            self._last_ns[side] = t_ns
            return True


class EdgeDetector:
    """Onsets and ends of ``n`` booleans between successive :meth:`update` calls."""

    def __init__(self, n: int) -> None:
        self._prev = np.zeros(n, dtype=bool)
        self.rose = np.zeros(n, dtype=bool)
        self.fell = np.zeros(n, dtype=bool)

    def update(self, now: np.ndarray) -> bool:
        """Compare ``now`` (n,) bool with the last call; fills ``rose`` / ``fell``; True when
        anything changed."""
        np.greater(now, self._prev, out=self.rose)
        np.less(now, self._prev, out=self.fell)
        self._prev[:] = now
        return bool(self.rose.any() or self.fell.any())
