"""`mirrorlimb demo`: real daemon, synthetic operator over the real protocols; the robot does
its task, judged from the recorded object poses."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pytest

from mirrorlimb.episodes.reader import EpisodeReader, image_bytes, read_episode
from mirrorlimb.episodes.survey import survey_episode
from mirrorlimb.robots import load_robot
from support import task_done_in_recording


def _demo(tmp_path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "mirrorlimb.cli", "demo", *args, "--record-dir", str(tmp_path)]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=400)
    assert out.returncode == 0, out.stdout + out.stderr
    return out


@pytest.mark.slow
def test_demo_g1_does_the_task_with_controller_then_hand(tmp_path: Path) -> None:
    out = _demo(tmp_path)
    assert "demo finished: robot g1_dex, operator phases controller, hand" in out.stdout
    assert "input-to-command latency" in out.stdout
    files = sorted(tmp_path.glob("g1_dex_*.mcap"))
    assert len(files) == 2 and all(str(f) in out.stdout for f in files)
    task = load_robot("g1_dex").definition.task
    assert task is not None
    controller, hand = (task_done_in_recording(f, task) for f in files)
    assert controller["lifted"] and controller["placed"], controller
    assert "SUCCESS" in out.stdout
    # the tracked hand grasps and lifts (its placing, timed by the wall clock of a loaded
    # machine, is measured offline: benchmarks/task.py --mode hand)
    assert hand["lifted"], hand
    # the operator streams without a pause, as a headset does (it paused ~190 ms to look at
    # the grasp: `mirrorlimb info` warned of the gap in every demo episode)
    for f in files:
        warnings = survey_episode(f)["warnings"]
        assert not [w for w in warnings if w["kind"] == "gap" and "/input/" in w["detail"]], f
    reader = EpisodeReader(files[0])
    topics = {t for t, _, _ in reader.messages()}
    assert reader.complete
    assert {"/camera/head", "/camera/left_wrist", "/camera/right_wrist"} <= topics
    for _, _, msg in read_episode(files[0], {"/camera/head"}):
        assert msg["format"] == "jpeg" and image_bytes(msg)[:2] == b"\xff\xd8"
        break


@pytest.mark.slow
def test_demo_panda_does_the_task(tmp_path: Path) -> None:
    out = _demo(tmp_path, "--robot", "panda")
    assert "operator phases controller" in out.stdout and "SUCCESS" in out.stdout
    (episode,) = tmp_path.glob("panda_*.mcap")
    task = load_robot("panda").definition.task
    assert task is not None
    judged = task_done_in_recording(episode, task)
    assert judged["lifted"] and judged["placed"], judged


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
