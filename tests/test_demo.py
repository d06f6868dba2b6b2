"""`mirrorlimb demo`: real daemon, synthetic operator over the real protocols, one episode."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest

from mirrorlimb.episodes.reader import EpisodeReader, image_bytes, read_episode


@pytest.mark.slow
def test_demo_records_an_episode_with_cameras_and_exits_0(tmp_path: Path) -> None:
    cmd = [sys.executable, "-m", "mirrorlimb.cli", "demo", "--no-hands"]
    out = subprocess.run(
        [*cmd, "--record-dir", str(tmp_path)], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "demo finished: robot g1_dex" in out.stdout
    assert "input-to-command latency" in out.stdout
    files = list(tmp_path.glob("g1_dex_*.mcap"))
    assert len(files) == 1 and str(files[0]) in out.stdout
    reader = EpisodeReader(files[0])
    topics = {t for t, _, _ in reader.messages()}
    assert reader.complete
    assert {"/camera/head", "/camera/left_wrist", "/camera/right_wrist"} <= topics
    for _, _, msg in read_episode(files[0], {"/camera/head"}):
        assert msg["format"] == "jpeg" and image_bytes(msg)[:2] == b"\xff\xd8"
        break


def test_demo_operator_failure_is_a_clear_error() -> None:
    """The operator process cannot reach a daemon: the demo says so instead of hanging."""
    import socket

    from mirrorlimb.commands.demo import _run_operator
    from mirrorlimb.errors import MirrorlimbError

    with socket.socket() as s:  # a loopback port with nothing listening on it
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(MirrorlimbError, match="demo operator failed"):
        asyncio.run(_run_operator(port, port, "token", None, hands=False))
