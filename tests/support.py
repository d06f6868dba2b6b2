"""Shared test helpers (import as `from support import require`).

``require(tool, why)`` skips a test when an external tool is missing on a developer's machine,
but fails it when ``MIRRORLIMB_REQUIRE_ALL=1`` (set by .ci/run): in CI nothing may skip.
"""

from __future__ import annotations

import contextlib
import errno
import gc
import os
import shutil
import tracemalloc
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import pytest

from mirrorlimb.config import loopback_overrides as loopback_overrides  # one definition

REQUIRE_ALL = os.environ.get("MIRRORLIMB_REQUIRE_ALL") == "1"


def require(condition: bool, why: str) -> None:
    """Skip (developer machine) or fail (CI) unless ``condition`` holds."""
    if condition:
        return
    if REQUIRE_ALL:
        pytest.fail(f"required in CI: {why}")
    pytest.skip(why)


def kept_bytes(run: Callable[[], object], under: str | os.PathLike[str] | None = None) -> int:
    """Bytes that ``run()`` allocated and that are still held by live objects afterwards.

    A full collection before each snapshot frees cyclic garbage and empties the interpreter's
    free lists (floats, tuples, frames), whose sizes otherwise swing by kilobytes from run to
    run. With ``under``, only allocations made in files below that folder count.
    """
    tracemalloc.start()
    try:
        gc.collect()
        before = tracemalloc.take_snapshot()
        run()
        gc.collect()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    root = None if under is None else str(Path(under).resolve())
    return sum(
        s.size_diff
        for s in after.compare_to(before, "filename")
        if s.size_diff > 0
        and (root is None or str(Path(s.traceback[0].filename).resolve()).startswith(root))
    )


def require_executable(name: str) -> str:
    """Path of executable ``name``; skip or fail (see :func:`require`) when it is missing."""
    path = shutil.which(name)
    require(path is not None, f"{name} not found on PATH")
    assert path is not None
    return path


class FakeFullDisk:
    """A real file whose write raises ENOSPC once ``capacity`` bytes are written.

    A fake: no small filesystem can be mounted here, and the recorder's reaction only depends
    on the OSError from ``write``.
    """

    def __init__(self, path: Path, capacity: int) -> None:
        self._f: IO[bytes] = open(path, "xb")  # noqa: SIM115 - closed in close()
        self.capacity = capacity

    def write(self, data: bytes) -> int:
        if self._f.tell() + len(data) > self.capacity:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._f.write(data)

    def flush(self) -> None:
        self._f.flush()

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        self._f.close()


def task_done_in_recording(path: str | os.PathLike[str], task: Any) -> dict[str, Any]:
    """Judge a recorded episode's task from its ``/tf`` object frames alone (not from the
    pipeline's monitor, nor from what the operator meant): was the object lifted ``lift_m``
    above where it stood, and does it end at rest on the target (its centre within
    ``place_radius_m`` in x/y and 0..``place_height_m`` above the target's centre)?"""
    from mirrorlimb.episodes.reader import read_episode

    obj_frame, tgt_frame = "object/" + task.object, "object/" + task.target
    track: list[tuple[float, list[float], list[float]]] = []
    for _, t_ns, msg in read_episode(path, {"/tf"}):
        rows = {tr["child_frame_id"]: tr["translation"] for tr in msg["transforms"]}
        if obj_frame in rows and tgt_frame in rows:
            o, g = rows[obj_frame], rows[tgt_frame]
            track.append((t_ns / 1e9, [o["x"], o["y"], o["z"]], [g["x"], g["y"], g["z"]]))
    if len(track) < 10:
        return {"frames": len(track), "lifted": False, "placed": False}
    z0 = track[0][1][2]
    lifted = max(p[2] for _, p, _ in track) - z0 >= task.lift_m
    t_end, o_end, g_end = track[-1]
    dxy = ((o_end[0] - g_end[0]) ** 2 + (o_end[1] - g_end[1]) ** 2) ** 0.5
    dz = o_end[2] - g_end[2]
    # at rest: moved less than 5 mm over the last half second
    recent = [p for t, p, _ in track if t >= t_end - 0.5]
    drift = max(sum((a - b) ** 2 for a, b in zip(p, o_end, strict=True)) ** 0.5 for p in recent)
    placed = dxy <= task.place_radius_m and 0.0 <= dz <= task.place_height_m and drift < 0.005
    return {
        "frames": len(track),
        "lifted": lifted,
        "placed": placed,
        "dxy_m": dxy,
        "dz_m": dz,
        "drift_m": drift,
    }


@contextlib.contextmanager
def xr_scene_page(port: int, token: str) -> Iterator[Any]:
    """Debian chromium with iwer on the daemon's page (``?emulate=1``), the scene loaded and
    the XR session entered; the page must raise no error while it is used."""
    from mirrorlimb.transport.web import CLIENT_DIR, HEADLESS_CHROMIUM_ARGS

    chromium = require_executable("chromium")
    require(
        (CLIENT_DIR / "node_modules" / "three").is_dir(),
        "the page's npm packages are not installed (run `npm ci` in webxr_client/)",
    )
    from playwright.sync_api import sync_playwright

    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=shutil.which(chromium), args=list(HEADLESS_CHROMIUM_ARGS)
        )
        pg = browser.new_page(viewport={"width": 800, "height": 450})
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.goto(f"https://127.0.0.1:{port}/?emulate=1&token={token}")
        pg.wait_for_selector("body[data-ready='true'][data-role='controller']", timeout=30000)
        pg.wait_for_selector("body[data-scene-loaded='true']", timeout=60000)
        pg.click("#enter-xr")
        pg.wait_for_selector("body[data-in-xr='true']", timeout=30000)
        yield pg
        browser.close()
    assert errors == []


#: An offline pipeline ticks many times faster than real time, and on a loaded machine the
#: writer thread falls behind it: the daemon's queue (4096) then drops messages (CI dropped
#: one /input/raw payload and the replay of that episode differed). Room for a whole episode.
OFFLINE_QUEUE_SIZE = 500_000


def offline_recorder(cfg: Any, robot: Any, out_dir: Path, hub: Any) -> Any:
    """A Recorder for an offline pipeline's episodes in ``out_dir``, as the daemon makes one
    (the configuration text, the joint names), taking ``hub``'s every payload for replay, with
    a queue that holds a whole episode (check ``stats()["dropped"]`` after ``stop``)."""
    import json

    from mirrorlimb import config
    from mirrorlimb.episodes.writer import Recorder

    rec = Recorder(
        config.replace(cfg, record__dir=str(out_dir), record__queue_size=OFFLINE_QUEUE_SIZE).record,
        robot=robot.name,
        config_text=config.to_toml(cfg),
        version="test",
        extra_metadata={"joint_names": json.dumps(list(robot.joint_names))},
    )
    hub.raw_sink = rec.raw_sink
    return rec
