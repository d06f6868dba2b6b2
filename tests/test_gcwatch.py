"""GcWatch: counts collections by generation, their pauses and what they freed."""

from __future__ import annotations

import gc

from mirrorlimb.gcwatch import GcWatch


class _Cycle:
    def __init__(self) -> None:
        self.me = self


def test_counts_collections_pauses_and_freed_objects_while_installed() -> None:
    w = GcWatch()
    w.install()
    w.install()  # idempotent: one callback
    try:
        assert gc.callbacks.count(w) == 1
        for _ in range(100):
            _Cycle()  # garbage only a collection frees
        gc.collect(0)
        gc.collect(2)
        snap = w.snapshot()
        assert snap["collections"][0] >= 1 and snap["collections"][2] >= 1
        assert snap["collected"] >= 100
        for total, longest in zip(snap["total_ms"], snap["longest_ms"], strict=True):
            assert total >= longest >= 0.0
        assert snap["longest_ms"][2] > 0.0
        assert snap["last_age_s"] is not None and snap["last_age_s"] >= 0.0
    finally:
        w.uninstall()
        w.uninstall()
    assert w not in gc.callbacks
    before = w.snapshot()["collections"]
    gc.collect(2)
    assert w.snapshot()["collections"] == before  # not counted once uninstalled


def test_a_fresh_watch_says_it_saw_nothing() -> None:
    snap = GcWatch().snapshot()
    assert snap["collections"] == [0, 0, 0] and snap["last_age_s"] is None
