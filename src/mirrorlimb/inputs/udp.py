"""The UDP hand stream, socket-free: datagrams from the headset -> ``hub.hand[side]``.

:meth:`HandStream.handle_datagram` takes the datagram, its source address and the
receive time and never reads the clock or raises: every bad datagram is counted by reason in
``hub.stats["udp_hand"]`` (and in :meth:`HandStream.snapshot`), logged rate-limited and
dropped. What it does per datagram, in order:

1. source not in ``UdpConfig.allow`` (when set) -> ``not_allowed``; nothing else happens;
2. ``hub.raw("udp", recv_ns, data)`` (the recorder's copy, before any decoding);
3. decode, authenticate, validate and convert to the robot frame (``hand_packet``);
4. one source per hand at a time (``source_busy``); MirrorLimb packets: sequence and sender
   clock checks per (source, hand) (``replayed``, ``stale``), loss from sequence gaps; a late
   packet inside the reorder window fills its gap but is not delivered (a newer pose is);
5. joint validity: a hand whose Wrist or any fingertip is invalid is dropped as
   ``tracking_lost``; any other invalid joint takes its value from the last accepted hand of
   that side (``tracking_lost`` when there is none yet);
6. ``hub.hand[side].put(Sample(Hand, seq, recv_ns, "udp:IP:PORT"))``, pose = the Wrist joint.

Legacy packets carry no sequence number: their ``Sample.seq`` counts accepted packets per hand.
"""

from __future__ import annotations

import ipaddress
import logging
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mirrorlimb import carry
from mirrorlimb.config import UdpConfig
from mirrorlimb.errors import ConfigError, ProtocolError, RecordingError
from mirrorlimb.inputs.hub import InputHub, Sample
from mirrorlimb.logs import RateLimitedLog
from mirrorlimb.wire.hand_packet import (
    ALL_VALID,
    CRITICAL_MASK,
    ReplayGuard,
    StreamState,
    decode_packet,
    derive_key,
)
from mirrorlimb.wire.hand_topology import NUM_JOINTS, WRIST
from mirrorlimb.wire.schema import HANDEDNESS, Hand, Pose

log = logging.getLogger(__name__)

RAW_SOURCE = "udp"
REPLAY_SOURCE = "udp:replay"
#: a stream's bookkeeping, as carried into an episode's initial state
_STREAM_FIELDS = (
    "highest_seq", "seen_bits", "offset_ns", "offset_at_ns", "last_accept_ns",
    "received", "lost", "reordered", "resyncs",
)  # fmt: skip
STATS_NAME = "udp_hand"
_HAND_IDS = ("udp-left", "udp-right")
_MAX_CACHED_SOURCES = 256
_BITS = np.arange(NUM_JOINTS)


class HandStream:
    """The UDP hand stream without its socket: datagrams -> ``hub.hand`` (live and replay).

    ``token`` keys MirrorLimb packets (:func:`hand_packet.derive_key`); with an empty token
    only legacy packets can be accepted live (and only with ``cfg.legacy``); replay needs no
    token (:meth:`replay_datagram` skips the tag check). Never reads the clock.
    """

    def __init__(
        self,
        cfg: UdpConfig,
        hub: InputHub,
        *,
        token: str = "",
    ) -> None:
        try:
            allow = frozenset(str(ipaddress.ip_address(a)) for a in cfg.allow)
        except ValueError as exc:
            raise ConfigError(f"udp.allow: {exc}; expected IP addresses like 192.168.1.20") from exc
        self.cfg = cfg
        self._hub = hub
        self._stats = hub.stats[STATS_NAME]
        self._key = derive_key(token) if token else None
        self._legacy = cfg.legacy
        self._allow = allow
        self._guard = ReplayGuard(
            cfg.reorder_window, int(cfg.max_age_ms * 1e6), int(cfg.expiry_ms * 1e6)
        )
        self._log = RateLimitedLog(log)
        self._sources: dict[tuple[str, int], str] = {}
        self._prev_robot: list[NDArray[np.float64] | None] = [None, None]
        self._legacy_seq = [0, 0]
        self.datagrams = 0
        self.accepted = 0
        self.legacy_accepted = 0
        self.filled_joints = 0
        self.late = 0
        self.drops: dict[str, int] = {}

    # -- datagrams --------------------------------------------------------------------------

    def _drop(self, reason: str, recv_ns: int, message: str) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + 1
        self._stats.dropped(reason)
        if message:
            self._log.warning(reason, recv_ns, "UDP hand packet dropped (%s): %s", reason, message)

    def _source(self, addr: Any) -> tuple[str, str]:
        host, port = str(addr[0]), int(addr[1])
        name = self._sources.get((host, port))
        if name is None:
            if len(self._sources) >= _MAX_CACHED_SOURCES:
                self._sources.clear()
            name = self._sources[(host, port)] = f"udp:{host}:{port}"
        return host, name

    def handle_datagram(self, data: bytes, addr: Any, recv_ns: int) -> bool:
        """Handle one datagram from ``addr`` (``(host, port, ...)``) received at ``recv_ns``.

        True when a hand was put into the hub. Raises nothing for bad input.
        """
        self.datagrams += 1
        host, source = self._source(addr)
        if self._allow and host not in self._allow:
            self._drop("not_allowed", recv_ns, f"source {host} is not in udp.allow")
            return False
        return self._handle(data, source, recv_ns, live=True)

    def replay_datagram(self, data: bytes, recv_ns: int) -> bool:
        """Re-inject a recorded payload (``/input/raw``, source ``"udp"``) at its ``recv_ns``.

        The recording holds no source address: every payload counts as one source,
        ``REPLAY_SOURCE``; the allow-list (already applied when recording) and the raw sink
        are skipped, and so is the tag check: only packets that passed it live were recorded,
        and a recording holds no key. Otherwise exactly the live path, so the same payloads
        give the same hands.
        """
        self.datagrams += 1
        return self._handle(data, REPLAY_SOURCE, recv_ns, live=False)

    def _handle(self, data: bytes, source: str, recv_ns: int, *, live: bool) -> bool:
        try:
            pkt = decode_packet(data, self._key, self._legacy, verify_tag=live)
        except ProtocolError as exc:
            # Everything but forged/foreign packets is recorded: replay rejects it the same way.
            if live and exc.reason != "bad_tag":
                self._hub.raw(RAW_SOURCE, recv_ns, data)
            self._drop(exc.reason, recv_ns, f"{source}: {exc}")
            return False
        if live:
            self._hub.raw(RAW_SOURCE, recv_ns, data)
        hand_id = pkt.hand_id
        guard = self._guard
        if not guard.claim(source, hand_id, recv_ns):
            self._drop("source_busy", recv_ns, f"{source}: another source drives this hand")
            return False
        if pkt.legacy:
            seq = self._legacy_seq[hand_id]
        else:
            seq = pkt.seq
            verdict = guard.check(source, hand_id, seq, pkt.sender_ns, recv_ns)
            if verdict == "late":  # tolerated reordering: counted, but a newer pose is in place
                self.late += 1
                return False
            if verdict is not None:
                self._drop(verdict, recv_ns, f"{source}: seq {seq} {verdict}")
                return False
        robot = pkt.joints_robot
        mask = pkt.valid_mask
        if mask != ALL_VALID:
            prev = self._prev_robot[hand_id]
            if mask & CRITICAL_MASK != CRITICAL_MASK or prev is None:
                self._drop("tracking_lost", recv_ns, "")
                return False
            invalid = (mask >> _BITS) & 1 == 0
            robot[invalid] = prev[invalid]
            self.filled_joints += int(invalid.sum())
        side = HANDEDNESS[hand_id]
        pos, quat = robot[:, :3], robot[:, 3:]
        hand = Hand(_HAND_IDS[hand_id], side, Pose(pos[WRIST], quat[WRIST]), pos, quat)
        stamp_ms = pkt.sender_ns // 1_000_000 if pkt.sender_ns >= 0 else 0
        self._hub.hand[side].put(Sample(hand, seq, recv_ns, source, stamp_ms))
        self._stats.accepted(recv_ns)
        guard.accepted(source, hand_id, recv_ns)
        self._prev_robot[hand_id] = robot
        if pkt.legacy:
            self._legacy_seq[hand_id] = seq + 1
            self.legacy_accepted += 1
        self.accepted += 1
        return True

    # -- an episode's initial state ---------------------------------------------------------

    def carry_state(self) -> dict[str, Any]:
        """What decides the next datagrams' verdicts besides themselves, as JSON values: per
        hand the active source's sequence and clock bookkeeping (a late, replayed or stale
        packet is judged against it), the last pose (masked joints are filled from it) and
        the legacy sequence counter. Replay starts its stream from it
        (:meth:`restore_carry`)."""
        g = self._guard
        hands = []
        for hand_id in (0, 1):
            active, last_ns = g._active[hand_id]
            st = g.streams.get((active, hand_id)) if active else None
            prev = self._prev_robot[hand_id]
            hands.append(
                {
                    "active": bool(active),
                    "active_ns": last_ns,
                    "stream": None if st is None else carry.capture(st, _STREAM_FIELDS),
                    "prev_pose": None if prev is None else prev.tolist(),
                    "legacy_seq": self._legacy_seq[hand_id],
                }
            )
        return {"hands": hands}

    def restore_carry(self, state: Mapping[str, Any], source: str = REPLAY_SOURCE) -> None:
        """Put back a :meth:`carry_state`, the active streams under ``source`` (replay's one
        source: the recording holds no address)."""
        hands = state.get("hands")
        if not isinstance(hands, list) or len(hands) != 2:
            raise RecordingError("initial state of the UDP stream: two hands expected")
        g = self._guard
        for hand_id, h in enumerate(hands):
            if h.get("active"):
                g._active[hand_id] = (source, int(h["active_ns"]))
            st = h.get("stream")
            if st is not None:
                stream = StreamState(0, 0, 0, 0, 0)
                carry.apply(stream, _STREAM_FIELDS, st, "the UDP stream")
                g.streams[(source, hand_id)] = stream
            prev = h.get("prev_pose")
            if prev is not None:
                pose = np.asarray(prev, dtype=np.float64)
                if pose.shape != (NUM_JOINTS, 7):
                    raise RecordingError(f"initial state of the UDP stream: pose of {pose.shape}")
                self._prev_robot[hand_id] = pose
            self._legacy_seq[hand_id] = int(h.get("legacy_seq", 0))

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready counters: datagrams, accepted, drops by reason, loss from sequence gaps."""
        totals = self._guard.totals()
        expected = totals["received"] + totals["lost"]
        return {
            "legacy": self._legacy,
            "datagrams": self.datagrams,
            "accepted": self.accepted,
            "legacy_accepted": self.legacy_accepted,
            "filled_joints": self.filled_joints,
            "late": self.late,
            "drops": dict(self.drops),
            "dropped": sum(self.drops.values()),
            "sequenced_received": totals["received"],
            "lost": totals["lost"],
            "reordered": totals["reordered"],
            "resyncs": totals["resyncs"],
            "loss_ratio": round(totals["lost"] / expected, 6) if expected else 0.0,
            "streams": len(self._guard.streams),
        }
