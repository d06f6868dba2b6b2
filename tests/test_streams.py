"""Stream bookkeeping: latest slot, stats, rate-limited log, atomic files."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pytest

from mirrorlimb.files import write_json_atomic
from mirrorlimb.inputs.hub import NS_PER_S, InputHub, LatestSlot, Sample, StreamStats
from mirrorlimb.logs import RateLimitedLog


def test_latest_slot_keeps_newest_and_versions() -> None:
    slot: LatestSlot[str] = LatestSlot()
    assert slot.get() is None
    v0, _ = slot.get_versioned()
    slot.put(Sample("a", 1, 10))
    slot.put(Sample("b", 2, 20))
    v2, s = slot.get_versioned()
    assert s is not None and s.frame == "b" and v2 == v0 + 2


def test_stats_rate_age_and_drops() -> None:
    st = StreamStats("x", window_s=1.0)
    for i in range(91):
        st.accepted(i * NS_PER_S // 90)
    assert st.rate_hz(NS_PER_S) == pytest.approx(90.0, rel=0.02)
    st.dropped("nan")
    st.dropped("nan")
    snap = st.snapshot(NS_PER_S + 50_000_000)
    assert snap["drops"] == {"nan": 2} and snap["dropped"] == 2 and snap["frames"] == 91
    assert snap["last_age_ms"] == pytest.approx(50.0)
    # the window forgets old frames
    assert st.rate_hz(10 * NS_PER_S) == 0.0


def test_rate_limited_log(caplog: pytest.LogCaptureFixture) -> None:
    log = RateLimitedLog(logging.getLogger("t"), interval_s=1.0)
    with caplog.at_level(logging.WARNING):
        wrote = [log.warning("nan", i * NS_PER_S // 100, "bad %s", "x") for i in range(300)]
    assert sum(wrote) == 3
    assert "similar suppressed" in caplog.records[1].getMessage()


def test_atomic_write_leaves_no_temp(tmp_path: Path) -> None:
    target = tmp_path / "d" / "latest.json"
    write_json_atomic(target, {"a": 1})
    write_json_atomic(target, {"a": 2})
    assert json.loads(target.read_text()) == {"a": 2}
    assert [p.name for p in target.parent.iterdir()] == ["latest.json"]
    with pytest.raises(TypeError):
        write_json_atomic(target, {"a": object()})
    assert json.loads(target.read_text()) == {"a": 2}
    assert [p.name for p in target.parent.iterdir()] == ["latest.json"]


def test_hub_raw_sink_never_raises() -> None:
    hub = InputHub()
    got: list[tuple[str, int, bytes | str]] = []
    hub.raw("udp", 1, b"x")  # no sink: fine
    hub.raw_sink = lambda s, t, p: got.append((s, t, p))
    hub.raw("udp", 2, b"y")
    assert got == [("udp", 2, b"y")]

    def boom(s: str, t: int, p: bytes | str) -> None:
        raise RuntimeError("disk")

    hub.raw_sink = boom
    hub.raw("udp", 3, b"z")
    assert set(hub.snapshot(0)) == {"webxr_handle", "webxr_hand", "udp_hand"}


def test_hub_snapshot_is_consistent_and_counts_ingest() -> None:
    from mirrorlimb.inputs.hub import SlotSnapshot

    hub = InputHub()
    snap = SlotSnapshot()
    hub.snapshot_slots(snap)
    assert snap.ingest_count == 0 and snap.handle["left"] == (0, None)
    hub.handle["left"].put(Sample("a", 1, 10))
    hub.hand["right"].put(Sample("b", 1, 11))
    hub.hand["right"].put(Sample("c", 2, 12))
    hub.snapshot_slots(snap)
    assert snap.ingest_count == 3 == hub.ingest_count
    assert snap.handle["left"][1] is not None and snap.handle["left"][1].frame == "a"
    assert snap.hand["right"][0] == 2
