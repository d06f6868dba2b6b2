"""The input hub: per-stream bookkeeping shared by every transport and by replay.

- :class:`LatestSlot`: the newest accepted sample of one stream (no queue: a newer sample
  replaces an older one), with its sequence number and receive time.
- :class:`StreamStats`: frame counts, a windowed rate, the last sample's age and drop counters
  by reason, for ``/api/status``.
- :class:`InputHub`: the slots and stats of every stream, the ingest counter and the raw sink
  (what the recorder writes to ``/input/raw``).

Times are ``int`` nanoseconds from a monotonic clock passed in by the caller; nothing here reads
the clock itself, so tests and replay drive it.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import numpy as np

from mirrorlimb.errors import RecordingError
from mirrorlimb.wire.schema import Button, Hand, Handle, Pose

T = TypeVar("T")

NS_PER_S = 1_000_000_000


@dataclass(frozen=True, slots=True)
class Sample(Generic[T]):
    """One accepted input sample: the decoded frame, its sequence number and receive time."""

    frame: T
    seq: int
    recv_ns: int
    source: str = ""
    #: the sender's timestamp: WebXR frames' ``timestamp`` (Unix ms); UDP packets' sender
    #: clock in ms (its epoch is the headset's own)
    timestamp_ms: int = 0


class _Counter:
    """A lock and an ingest counter shared by the slots of one hub."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.count = 0
        #: called (outside the lock) after every accepted sample: wakes the control loop
        self.notify: Callable[[], None] | None = None


class LatestSlot(Generic[T]):
    """Holds the newest sample of one stream; thread-safe (the control tick runs elsewhere).

    Slots of one :class:`InputHub` share a lock and an ingest counter, so the control tick can
    take one consistent snapshot of all of them (:meth:`InputHub.snapshot_slots`), and replay
    can reproduce exactly which samples a tick saw by feeding payloads until the counter
    matches.
    """

    def __init__(self, counter: _Counter | None = None) -> None:
        self._counter = counter if counter is not None else _Counter()
        self._lock = self._counter.lock
        self._sample: Sample[T] | None = None
        self._version = 0

    def put(self, sample: Sample[T]) -> None:
        with self._lock:
            self._put_locked(sample)
        notify = self._counter.notify
        if notify is not None:
            notify()

    def _put_locked(self, sample: Sample[T]) -> None:
        self._sample = sample
        self._version += 1
        self._counter.count += 1

    def get(self) -> Sample[T] | None:
        with self._lock:
            return self._sample

    def get_versioned(self) -> tuple[int, Sample[T] | None]:
        """The sample and a counter that changes on every put (to tell new from seen)."""
        with self._lock:
            return self._version, self._sample

    def _get_versioned_locked(self) -> tuple[int, Sample[T] | None]:
        return self._version, self._sample

    def clear(self) -> None:
        with self._lock:
            self._sample = None
            self._version += 1
            self._counter.count += 1

    def restore(self, sample: Sample[T] | None) -> int:
        """Hold ``sample`` as if it had been put, without counting it as ingested (replay of
        an episode that opened while it was the newest); returns the slot's new version."""
        with self._lock:
            self._sample = sample
            self._version += 1
            return self._version


class StreamStats:
    """Counts for one input stream: accepted frames, rate over a window, drops by reason."""

    def __init__(self, name: str, window_s: float = 2.0) -> None:
        self.name = name
        self.frames = 0
        self.drops: dict[str, int] = {}
        self.last_recv_ns: int | None = None
        self._window_ns = int(window_s * NS_PER_S)
        self._times: deque[int] = deque()
        self._lock = threading.Lock()

    def accepted(self, recv_ns: int) -> None:
        with self._lock:
            self.frames += 1
            self.last_recv_ns = recv_ns
            self._times.append(recv_ns)
            self._trim(recv_ns)

    def dropped(self, reason: str) -> None:
        with self._lock:
            self.drops[reason] = self.drops.get(reason, 0) + 1

    def _trim(self, now_ns: int) -> None:
        limit = now_ns - self._window_ns
        while self._times and self._times[0] < limit:
            self._times.popleft()

    def rate_hz(self, now_ns: int) -> float:
        with self._lock:
            self._trim(now_ns)
            n = len(self._times)
            if n < 2:
                return 0.0
            span = max(now_ns - self._times[0], self._times[-1] - self._times[0])
            return (n - 1) * NS_PER_S / span if span > 0 else 0.0

    def age_ms(self, now_ns: int) -> float | None:
        last = self.last_recv_ns
        return None if last is None else (now_ns - last) / 1e6

    def snapshot(self, now_ns: int) -> dict[str, Any]:
        """JSON-ready summary for /api/status."""
        age = self.age_ms(now_ns)
        with self._lock:
            drops = dict(self.drops)
            frames = self.frames
        return {
            "frames": frames,
            "rate_hz": round(self.rate_hz(now_ns), 2),
            "last_age_ms": None if age is None else round(age, 1),
            "drops": drops,
            "dropped": sum(drops.values()),
        }


#: Stream names used in counters and /api/status.
STREAMS = ("webxr_handle", "webxr_hand", "udp_hand")
SIDES = ("left", "right")

RawSink = Callable[[str, int, bytes | str], None]


class InputHub:
    """Where every transport puts what it accepted; what the control tick reads.

    One :class:`LatestSlot` per (kind, side): ``handle["left"|"right"]`` holds
    ``Sample[schema.Handle]`` and ``hand["left"|"right"]`` holds ``Sample[schema.Hand]``, both
    already in the robot frame. WebXR hands and UDP hands share the ``hand`` slots (the newest
    wins). ``stats`` has one :class:`StreamStats` per transport stream (see ``STREAMS``).

    ``raw_sink``, when set (by the recorder), receives every wire payload as received,
    ``(source, recv_ns, payload)``, before it is decoded: what replay re-injects. Sources are
    ``"socketio:controller-data"``, ``"socketio:hand-data"`` and ``"udp"``.
    """

    def __init__(self) -> None:
        self._counter = _Counter()
        self.handle: dict[str, LatestSlot[Any]] = {s: LatestSlot(self._counter) for s in SIDES}
        self.hand: dict[str, LatestSlot[Any]] = {s: LatestSlot(self._counter) for s in SIDES}
        self.stats: dict[str, StreamStats] = {name: StreamStats(name) for name in STREAMS}
        self.raw_sink: RawSink | None = None

    def raw(self, source: str, recv_ns: int, payload: bytes | str) -> None:
        """Pass a wire payload to the raw sink (never raises into the transport)."""
        sink = self.raw_sink
        if sink is not None:
            try:
                sink(source, recv_ns, payload)
            except Exception:  # the recorder must never break input handling
                logging.getLogger(__name__).exception("raw sink failed")

    def put_sides(
        self, slots: dict[str, LatestSlot[Any]], samples: list[tuple[str, Sample[Any]]]
    ) -> None:
        """Put the samples of one payload (``(side, sample)``, into ``slots``: ``handle`` or
        ``hand``) at once: a control step sees all of them or none (replay feeds whole
        payloads), and the control loop is woken once."""
        with self._counter.lock:
            for side, sample in samples:
                slots[side]._put_locked(sample)
        notify = self._counter.notify
        if notify is not None:
            notify()

    def set_notify(self, notify: Callable[[], None] | None) -> None:
        """Call ``notify`` after every accepted payload (the control loop's wake-up)."""
        self._counter.notify = notify

    @property
    def ingest_count(self) -> int:
        """Samples put into any slot so far (replay feeds payloads until this matches)."""
        with self._counter.lock:
            return self._counter.count

    def snapshot_slots(self, out: SlotSnapshot) -> None:
        """Fill ``out`` with every slot's (version, sample) and the ingest count, atomically."""
        with self._counter.lock:
            for side in SIDES:
                out.handle[side] = self.handle[side]._get_versioned_locked()
                out.hand[side] = self.hand[side]._get_versioned_locked()
            out.ingest_count = self._counter.count

    def snapshot(self, now_ns: int) -> dict[str, Any]:
        return {name: st.snapshot(now_ns) for name, st in self.stats.items()}


@dataclass
class SlotSnapshot:
    """What one control tick saw: per side ``(version, sample or None)`` for both kinds."""

    handle: dict[str, tuple[int, Sample[Any] | None]] = field(default_factory=dict)
    hand: dict[str, tuple[int, Sample[Any] | None]] = field(default_factory=dict)
    ingest_count: int = 0


# -- samples as JSON (an episode's initial state holds the newest sample of each slot) ----------


def _pose_json(p: Pose) -> list[list[float]]:
    return [p.position.tolist(), p.orientation_xyzw.tolist()]


def _pose(v: Any) -> Pose:
    return Pose(np.asarray(v[0], dtype=np.float64), np.asarray(v[1], dtype=np.float64))


def sample_json(sample: Sample[Any]) -> dict[str, Any]:
    """A :class:`Sample` of a :class:`~mirrorlimb.wire.schema.Handle` or
    :class:`~mirrorlimb.wire.schema.Hand` as JSON values; :func:`sample_from_json` inverts it
    exactly."""
    f = sample.frame
    out: dict[str, Any] = {
        "seq": sample.seq,
        "recv_ns": sample.recv_ns,
        "source": sample.source,
        "timestamp_ms": sample.timestamp_ms,
    }
    if isinstance(f, Handle):
        out["handle"] = {
            "id": f.id,
            "handedness": f.handedness,
            "profiles": list(f.profiles),
            "buttons": [[b.pressed, b.touched, b.value] for b in f.buttons],
            "axes": f.axes.tolist(),
            "pose": _pose_json(f.pose),
            "target_ray_pose": None if f.target_ray_pose is None else _pose_json(f.target_ray_pose),
        }
    elif isinstance(f, Hand):
        out["hand"] = {
            "id": f.id,
            "handedness": f.handedness,
            "pose": _pose_json(f.pose),
            "joint_positions": f.joint_positions.tolist(),
            "joint_orientations_xyzw": f.joint_orientations_xyzw.tolist(),
        }
    else:
        raise TypeError(f"a sample of {type(f).__name__} has no JSON form")
    return out


def sample_from_json(d: dict[str, Any]) -> Sample[Any]:
    """The :class:`Sample` :func:`sample_json` gave; RecordingError when it is not one."""
    try:
        frame: Handle | Hand
        if "handle" in d:
            h = d["handle"]
            ray = h["target_ray_pose"]
            frame = Handle(
                str(h["id"]),
                str(h["handedness"]),
                tuple(str(p) for p in h["profiles"]),
                tuple(Button(bool(b[0]), bool(b[1]), float(b[2])) for b in h["buttons"]),
                np.asarray(h["axes"], dtype=np.float64),
                _pose(h["pose"]),
                None if ray is None else _pose(ray),
            )
        else:
            h = d["hand"]
            pos = np.asarray(h["joint_positions"], dtype=np.float64)
            quat = np.asarray(h["joint_orientations_xyzw"], dtype=np.float64)
            if pos.shape != (26, 3) or quat.shape != (26, 4):
                raise ValueError(f"hand joints of shapes {pos.shape}, {quat.shape}")
            frame = Hand(str(h["id"]), str(h["handedness"]), _pose(h["pose"]), pos, quat)
        return Sample(
            frame, int(d["seq"]), int(d["recv_ns"]), str(d["source"]), int(d["timestamp_ms"])
        )
    except (KeyError, IndexError, TypeError, ValueError) as exc:
        raise RecordingError(f"initial state: an input sample cannot be read: {exc}") from exc
