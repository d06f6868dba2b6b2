"""MCAP episode recorder: round trips, schemas, crash safety, failures, overflow, `info`."""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import IO, Any

import jsonschema  # type: ignore[import-untyped]
import numpy as np
import pytest
from mcap.reader import make_reader

from mirrorlimb import cli
from mirrorlimb.config import RecordConfig
from mirrorlimb.control.ik import ArmSolution, IkResult
from mirrorlimb.episodes import topics as ms
from mirrorlimb.episodes.reader import image_bytes, read_episode
from mirrorlimb.episodes.summary import summarize
from mirrorlimb.episodes.writer import Recorder
from mirrorlimb.errors import RecordingError
from mirrorlimb.wire.schema import Button, Hand, HandFrame, Handle, HandleFrame, Pose
from support import FakeFullDisk

SRC = Path(__file__).resolve().parents[1] / "src"
CONFIG_TEXT = 'robot = "g1_dex"\n[record]\nqueue_size = 4096\n'


def _recorder(tmp_path: Path, opener: Any = None, **cfg: Any) -> Recorder:
    return Recorder(
        RecordConfig(dir=str(tmp_path / "rec"), **cfg),
        robot="g1_dex",
        config_text=CONFIG_TEXT,
        version="0.1.0",
        extra_metadata={"joint_names": json.dumps(["j1", "j2"])},
        opener=opener,
    )


def _wait(cond: Callable[[], bool], what: str, timeout_s: float = 10.0) -> None:
    """Poll until ``cond()``; a readiness wait, not a timing assertion."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.005)


def _pose(x: float) -> Pose:
    return Pose(np.array([x, 0.2, 1.1]), np.array([0.0, 0.0, 0.0, 1.0]))


def _handle_frame(seq: int) -> HandleFrame:
    handle = Handle(
        id="oculus-touch-v3",
        handedness="left",
        profiles=("oculus-touch-v3",),
        buttons=(Button(pressed=True, touched=True, value=1.0),),
        axes=np.array([0.0, 0.5]),
        pose=_pose(0.3),
        target_ray_pose=None,
    )
    return HandleFrame(timestamp=1_765_000_000_000 + seq, data=(handle,), seq=seq)


def _hand_frame(seq: int) -> HandFrame:
    pos = np.linspace(0.0, 1.0, 26 * 3).reshape(26, 3)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (26, 1))
    hand = Hand(
        id="hand", handedness="right", pose=_pose(0.1), joint_positions=pos,
        joint_orientations_xyzw=quat,
    )  # fmt: skip
    return HandFrame(timestamp=1_765_000_000_000 + seq, data=(hand,), seq=seq)


LAYERS = ("l1", "jump_pos", "l3", "l2", "l4")


def _gate(arm: str, failed: tuple[str, ...] = (), reason: str = "") -> dict[str, Any]:
    """A /gate message shaped like gate.GateDecision.to_dict() + arm."""
    msg: dict[str, Any] = {
        "arm": arm,
        "t_ns": 1,
        "execute": not failed,
        "reason": reason or ("executed" if not failed else "deadband"),
        "phi": [0.1, None],
        "fresh": True,
        "finite": True,
        "l1_disp_m": 0.01,
        "l1_rot_rad": None,
    }
    for layer in LAYERS:
        msg[f"{layer}_pass"] = layer not in failed
    return msg


def _one_of_each(t_ns: int) -> list[tuple[str, Any, dict[str, Any]]]:
    """(topic, object handed to write, expected JSON read back) for every fixed topic."""
    hf, hd = _handle_frame(7), _hand_frame(8)
    from mirrorlimb.wire.schema import encode_hand_frame, encode_handle_frame

    dicts: list[tuple[str, dict[str, Any]]] = [
        ("/gate", _gate("left", ("l3",), "theta_jump")),
        ("/target/left", ms.pose_in_frame(t_ns, "world", (0.3, 0.2, 1.0), (0, 0, 0, 1))),
        ("/target/right", ms.pose_in_frame(t_ns, "world", (0.3, -0.2, 1.0), (0, 0, 0.6, 0.8))),
        (
            "/ik",
            {
                "q": [0.1, -0.2],
                "solve_time_ms": 0.31,
                "arms": {
                    "left": {
                        "converged": True,
                        "pos_err_m": 1e-5,
                        "rot_err_rad": None,
                        "iterations": 4,
                        "restarted": False,
                        "held": False,
                    }
                },
            },
        ),
        ("/command/joints", {"position": [0.1, 0.2], "velocity": [0.0, 0.0]}),
        (
            "/command/input",
            {"position": [0.1, 0.2], "tick": 7, "substep": 2, "substeps": 5, "ingest_count": 9},
        ),
        ("/state/joints", {"names": ["j1", "j2"], "position": [0.1, 0.2], "velocity": [0, 1]}),
        ("/tf", ms.frame_transforms(t_ns, [("world", "pelvis", (0, 0, 0.8), (0, 0, 0, 1))])),
        ("/metrics", {"tick_duration_ms": 0.9, "input_to_command_ms": 12.5, "ticks": 3}),
        ("/task", {"event": "lifted", "outcome": {"success": False, "state": "lifted"}}),
    ]
    items: list[tuple[str, Any, dict[str, Any]]] = [(t, m, m) for t, m in dicts]
    items.append(("/input/handle", hf, encode_handle_frame(hf)))
    items.append(("/input/hand", hd, encode_hand_frame(hd)))
    return items


@pytest.fixture
def rec(tmp_path: Path) -> Iterator[Recorder]:
    r = _recorder(tmp_path)
    yield r
    r.close()


# ---------------------------------------------------------------------------------------------
# round trips and schemas


def test_every_channel_round_trips_and_validates(rec: Recorder) -> None:
    path = rec.start(t_ns=1_797_000_000_000_000_000)
    assert path.name == "g1_dex_20261211-144000_001.mcap"
    t0 = 1_000_000_000
    expected: list[tuple[str, int, dict[str, Any]]] = []
    for topic, obj, want in _one_of_each(t0):
        assert rec.write(topic, t0, obj)
        expected.append((topic, t0, want))
    jpeg = bytes(range(256)) * 10
    assert rec.write_image("head", t0 + 1, jpeg, "head_camera")
    assert rec.write_raw("socketio:controller-data", t0 + 2, '{"timestamp": 1, "data": []}')
    assert rec.write_raw("udp", t0 + 3, b"\x00\xffMLHP")
    assert rec.stop() == path

    got = list(read_episode(path))
    assert got[: len(expected)] == expected
    topic, t, img = got[len(expected)]
    assert (topic, t) == ("/camera/head", t0 + 1)
    assert image_bytes(img) == jpeg
    assert img["format"] == "jpeg" and img["frame_id"] == "head_camera"
    assert img["timestamp"] == {"sec": 1, "nsec": 1}
    assert got[-2] == (
        "/input/raw",
        t0 + 2,
        {"source": "socketio:controller-data", "recv_ns": t0 + 2, "encoding": "json",
         "payload": '{"timestamp": 1, "data": []}'},
    )  # fmt: skip
    assert got[-1][2]["encoding"] == "base64"
    assert got[-1][2]["payload"] == "AP9NTEhQ"
    assert {t for t, _, _ in got} == {*ms.TOPIC_SCHEMAS, "/camera/head"}

    # Every message validates against the schema stored with its channel in the file.
    with open(path, "rb") as f:
        n = 0
        for schema, channel, message in make_reader(f).iter_messages():
            assert schema is not None and schema.encoding == "jsonschema"
            assert channel.message_encoding == "json"
            doc = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(doc)
            jsonschema.validate(json.loads(message.data), doc)
            n += 1
        assert n == len(got)


def test_foxglove_schema_names_and_bad_messages_fail_validation() -> None:
    assert ms.schema_for("/tf") is ms.FRAME_TRANSFORMS
    assert ms.schema_name(ms.FRAME_TRANSFORMS) == "foxglove.FrameTransforms"
    assert ms.schema_name(ms.schema_for("/camera/wrist") or {}) == "foxglove.CompressedImage"
    assert ms.schema_name(ms.schema_for("/target/left") or {}) == "foxglove.PoseInFrame"
    assert ms.schema_for("/camera/") is None and ms.schema_for("/nope") is None
    bad = ms.pose_in_frame(0, "world", (0, 0, 0), (0, 0, 0, 1))
    del bad["pose"]["orientation"]["w"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, ms.POSE_IN_FRAME)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"source": "udp", "recv_ns": 1, "encoding": "hex", "payload": ""},
                            ms.RAW_INPUT)  # fmt: skip


def test_metadata_record_names_robot_config_version(rec: Recorder) -> None:
    path = rec.start()
    rec.stop()
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["mirrorlimb"]["robot"] == "g1_dex"
    assert meta["mirrorlimb"]["version"] == "0.1.0"
    assert meta["mirrorlimb"]["config"] == CONFIG_TEXT
    assert json.loads(meta["mirrorlimb"]["joint_names"]) == ["j1", "j2"]
    assert int(meta["mirrorlimb"]["start_time_ns"]) > 0


def test_log_times_are_monotonic_per_channel_and_clamps_are_counted(rec: Recorder) -> None:
    path = rec.start()
    times = [10, 20, 15, 30, 5, 40]
    for t in times:
        rec.write("/metrics", t, {"tick_duration_ms": 1.0})
        rec.write("/command/joints", 100 - t, {"position": [float(t)]})  # other channel, own order
    rec.stop()
    st = rec.stats()
    assert st["clamped_log_time"] == {"/metrics": 2, "/command/joints": 4}
    per: dict[str, list[int]] = {}
    for topic, t, _ in read_episode(path):
        per.setdefault(topic, []).append(t)
    assert per["/metrics"] == [10, 20, 20, 30, 30, 40]
    for ts in per.values():
        assert ts == sorted(ts)


def test_message_forms_nonfinite_and_unserialisable(rec: Recorder) -> None:
    path = rec.start()
    arr = np.array([0.5, -0.5])
    assert rec.write("/state/joints", 1, {"position": arr, "velocity": [np.float32(2)]})
    assert rec.write("/metrics", 2, {"input_age_ms": float("nan"), "ok_ms": 1.0})
    ik = IkResult(
        q_rad=np.array([0.25, np.inf]),
        arms={"left": ArmSolution(False, math.inf, math.inf, 9, True, True, 1_400_000)},
        solve_ns=1_500_000,
    )
    assert rec.write("/ik", 3, partial(ms.ik_message, ik))  # deferred builder
    assert rec.write("/command/joints", 4, lambda: {"position": [1.0]})
    assert rec.write("/metrics", 5, {"obj": object()})  # unserialisable: dropped
    assert rec.write("/metrics", 6, lambda: 1 / 0)  # a failing builder: dropped
    assert not rec.write("/not/a/topic", 7, {})
    assert rec.write("/tf", -1, {"transforms": []})  # bad log times: dropped, not fatal
    assert rec.write("/tf", 1 << 64, {"transforms": []})
    assert rec.write("/tf", "soon", {"transforms": []})  # type: ignore[arg-type]
    rec.stop()
    st = rec.stats()
    assert st["error"] is None
    assert st["dropped_unserialisable"] == {"/metrics": 2, "/tf": 3}
    assert st["dropped_unknown_topic"] == {"/not/a/topic": 1}
    assert st["nonfinite_to_null"] == {"/metrics": 1}  # ik_message already made inf null
    got = list(read_episode(path))
    assert got == [
        ("/state/joints", 1, {"position": [0.5, -0.5], "velocity": [2.0]}),
        ("/metrics", 2, {"input_age_ms": None, "ok_ms": 1.0}),
        (
            "/ik",
            3,
            {
                "q": [0.25, None],
                "solve_time_ms": 1.5,
                "arms": {
                    "left": {
                        "converged": False,
                        "pos_err_m": None,
                        "rot_err_rad": None,
                        "iterations": 9,
                        "restarted": True,
                        "held": True,
                        "solve_ns": 1_400_000,
                    }
                },
            },
        ),
        ("/command/joints", 4, {"position": [1.0]}),
    ]
    for topic, _, msg in got:
        jsonschema.validate(msg, ms.schema_for(topic))


def test_gate_message_from_a_real_gate_decision() -> None:
    from mirrorlimb.control.gate import GateDecision

    names = GateDecision._fields
    values: dict[str, Any] = {n: None for n in names}
    values.update(t_ns=5, execute=False, reason="ik_jump", phi=np.array([0.1, np.nan]))
    values.update({n: 0.0 for n in names if n.endswith(("_m", "_rad"))})
    values.update(fresh=True, anchored=False, ramping=False, recovery_count=0, ik_rejects=1)
    values.update(l1_pass=True, l4_pass=False, finite=True)
    msg = ms.gate_message("right", GateDecision(**values))
    assert msg["arm"] == "right" and msg["phi"] == [0.1, None]
    jsonschema.validate(msg, ms.GATE)


# ---------------------------------------------------------------------------------------------
# lifecycle


def test_stop_finishes_an_indexed_file_and_lifecycle_is_idempotent(tmp_path: Path) -> None:
    rec = _recorder(tmp_path, chunk_bytes=4096)
    assert rec.stop() is None  # never started
    assert not rec.write("/metrics", 1, {}) and rec.stats()["idle_writes"] == 1
    path = rec.start()
    assert rec.recording
    for i in range(2000):
        assert rec.write("/metrics", i * 10_000_000, {"tick_duration_ms": 1.0, "i": i})
    assert rec.stop() == path
    assert not rec.recording
    assert rec.stop() == path  # idempotent
    rec.close()
    rec.close()
    st = rec.stats()
    assert st["messages_written"] == 2000 and st["dropped"] == 0 and st["chunks"] > 1
    assert st["bytes_written"] == path.stat().st_size
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == 2000
        assert summary.statistics.chunk_count == st["chunks"]
        assert len(summary.chunk_indexes) == st["chunks"]
        assert {c.topic for c in summary.channels.values()} >= set(ms.TOPIC_SCHEMAS)
        msgs = list(reader.iter_messages(topics=["/metrics"]))
    assert [json.loads(m.data)["i"] for _, _, m in msgs] == list(range(2000))
    s = summarize(path)
    assert s["complete"] and not s["truncated"]


def test_episodes_get_new_names_and_never_overwrite(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)
    t = 1_797_000_000_000_000_000
    first = rec.start(t_ns=t)
    rec.stop()
    second = rec.start(t_ns=t)  # same second: the index makes the name unique
    rec.write("/metrics", 1, {"x_ms": 1.0})
    rec.stop()
    assert first != second
    assert first.name.endswith("_001.mcap") and second.name.endswith("_002.mcap")
    before = first.read_bytes()
    # A file squatting on the next name (made by someone else) is not overwritten.
    squatter = second.with_name(second.name.replace("_002", "_003"))
    squatter.write_bytes(b"keep me")
    third = rec.start(t_ns=t)
    rec.stop()
    assert third.name.endswith("_004.mcap")
    assert squatter.read_bytes() == b"keep me" and first.read_bytes() == before


def test_discard_deletes_the_episode(rec: Recorder) -> None:
    path = rec.start()
    rec.write("/metrics", 1, {"a_ms": 1.0})
    rec.discard()
    assert not path.exists() and not rec.recording
    rec.discard()  # idempotent
    assert not rec.write("/metrics", 2, {})


# ---------------------------------------------------------------------------------------------
# failures: unwritable directory, failing disk, full queue


def test_unwritable_directory_reports_a_clear_error_and_producer_keeps_going(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    blocker = tmp_path / "not_a_dir"
    blocker.write_text("a file where the directory should be")
    rec = Recorder(
        RecordConfig(dir=str(blocker / "episodes")), robot="g1_dex", config_text="", version="0"
    )
    with (
        caplog.at_level(logging.ERROR, logger="mirrorlimb.episodes.writer"),
        pytest.raises(RecordingError, match="cannot start an episode"),
    ):
        rec.start()
    st = rec.stats()
    assert st["error"] is not None and "not_a_dir" in st["error"]
    assert not rec.recording
    for i in range(10):
        assert rec.write("/metrics", i, {"a_ms": 1.0}) is False
        assert rec.write_raw("udp", i, b"x") is False
    assert rec.stats()["dropped_failed"] == {"/metrics": 10, "/input/raw": 10}
    assert len([r for r in caplog.records if r.levelno == logging.ERROR]) == 1
    rec.close()


def test_disk_full_mid_episode_stops_recording_keeps_good_chunks(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    rec = _recorder(tmp_path, lambda p: FakeFullDisk(p, 60_000), chunk_bytes=4096)
    path = rec.start()
    with caplog.at_level(logging.ERROR, logger="mirrorlimb.episodes.writer"):
        i = 0
        while rec.stats()["error"] is None:
            rec.write("/metrics", i, {"tick_duration_ms": 1.0, "i": i, "pad": "x" * 100})
            i += 1
            if i % 100 == 0:
                time.sleep(0.001)
            assert i < 1_000_000
        for _ in range(100):  # the producer keeps going: drops are counted, nothing raises
            assert rec.write("/metrics", i, {"i": i}) is False
        assert not rec.recording
        err = rec.stats()["error"]
        assert "No space left on device" in err and path.name in err
        assert rec.stats()["dropped_failed"]["/metrics"] >= 100
        assert rec.stop() == path
    assert len([r for r in caplog.records if r.levelno == logging.ERROR]) == 1
    got = [m["i"] for _, _, m in read_episode(path)]
    assert got == list(range(len(got))) and len(got) > 0  # a clean prefix
    assert summarize(path)["truncated"]
    # The next episode starts clean once the disk has room again.
    rec2 = _recorder(tmp_path)
    p2 = rec2.start()
    rec2.write("/metrics", 1, {"a_ms": 1.0})
    rec2.stop()
    assert rec2.stats()["error"] is None and len(list(read_episode(p2))) == 1


class StallingFile:
    """A real file whose flush blocks while ``gate`` is clear (a disk that stalls)."""

    def __init__(self, path: Path) -> None:
        self._f: IO[bytes] = open(path, "xb")  # noqa: SIM115
        self.gate = threading.Event()
        self.gate.set()
        self.stalled = threading.Event()

    def write(self, data: bytes) -> int:
        return self._f.write(data)

    def flush(self) -> None:
        if not self.gate.is_set():
            self.stalled.set()
            self.gate.wait()
        self._f.flush()

    def tell(self) -> int:
        return self._f.tell()

    def close(self) -> None:
        self._f.close()


def test_full_queue_drops_and_counts_per_topic(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    files: list[StallingFile] = []

    def opener(p: Path) -> StallingFile:
        files.append(StallingFile(p))
        return files[-1]

    rec = _recorder(tmp_path, opener, queue_size=16, chunk_max_age_s=0.01)
    path = rec.start()
    disk = files[0]
    disk.gate.clear()
    assert rec.write("/metrics", 0, {"i": 0})
    _wait(disk.stalled.is_set, "the writer thread to block in flush")
    with caplog.at_level(logging.WARNING, logger="mirrorlimb.episodes.writer"):
        accepted = [rec.write("/metrics", i, {"i": i}) for i in range(1, 41)]
        accepted += [rec.write_raw("udp", 100, b"x") for _ in range(5)]
    full = [r for r in caplog.records if "queue full" in r.getMessage()]
    assert len(full) == 1  # rate-limited, never silent
    assert accepted[:16] == [True] * 16 and not any(accepted[16:])
    st = rec.stats()
    assert st["dropped_overflow"] == {"/metrics": 24, "/input/raw": 5}
    assert st["dropped_by_topic"] == {"/metrics": 24, "/input/raw": 5}
    assert st["queue_depth"] == 16
    disk.gate.set()
    rec.stop()
    assert [m["i"] for _, _, m in read_episode(path)] == list(range(17))


# ---------------------------------------------------------------------------------------------
# crash safety


CHILD = textwrap.dedent(
    """
    import sys, time
    from mirrorlimb.config import RecordConfig
    from mirrorlimb.episodes.writer import Recorder
    rec = Recorder(RecordConfig(dir=sys.argv[1], chunk_max_age_s=0.5), robot="g1_dex",
                   config_text="", version="0")
    print(rec.start(), flush=True)
    i = 0
    next_t = time.monotonic()
    while True:  # 200 msg/s until killed
        rec.write("/metrics", time.monotonic_ns(), {"i": i, "wall_ns": time.time_ns()})
        i += 1
        next_t += 0.005
        time.sleep(max(0.0, next_t - time.monotonic()))
    """
)


def test_sigkill_mid_episode_loses_at_most_about_a_second(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert child.stdout is not None
        path = Path(child.stdout.readline().strip())
        _wait(lambda: path.exists() and path.stat().st_size > 2000, "the child's first chunk")
        time.sleep(2.0)
        kill_wall_ns = time.time_ns()
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        child.kill()
    assert child.returncode == -signal.SIGKILL
    got = [m for _, _, m in read_episode(path)]  # must not raise
    assert len(got) > 100
    assert [m["i"] for m in got] == list(range(len(got)))  # no holes before the cut
    lost_s = (kill_wall_ns - got[-1]["wall_ns"]) / 1e9
    assert lost_s < 1.5, f"lost {lost_s:.2f} s of messages"
    s = summarize(path)
    assert s["truncated"] and not s["complete"] and s["topics"]["/metrics"]["count"] == len(got)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_every_truncation_point_reads_a_clean_prefix(tmp_path: Path, compression: str) -> None:
    rec = _recorder(tmp_path, chunk_bytes=4096, compression=compression)
    path = rec.start()
    for i in range(600):
        rec.write("/metrics", i, {"i": i, "pad": "p" * 40})
    rec.stop()
    data = path.read_bytes()
    full = [m["i"] for _, _, m in read_episode(path)]
    cut_file = tmp_path / "cut.mcap"
    step = max(1, len(data) // 80)
    for cut in [*range(8, len(data), step), len(data) - 1]:
        cut_file.write_bytes(data[:cut])
        got = [m["i"] for _, _, m in read_episode(cut_file)]
        assert got == full[: len(got)]
        assert summarize(cut_file)["truncated"]
    with pytest.raises(RecordingError, match="not an MCAP file"):
        cut_file.write_bytes(b"hello")
        list(read_episode(cut_file))


# ---------------------------------------------------------------------------------------------
# mirrorlimb info


def _small_episode(rec: Recorder) -> Path:
    path = rec.start()
    for k in range(100):
        t = 1_000_000_000 + k * 10_000_000
        failed: tuple[str, ...] = ("l1",) if k % 10 == 0 else ()
        failed += ("l4",) if k % 25 == 0 else ()
        reason = "no_sample" if k % 50 == 1 else ""
        msg = _gate("left", failed, reason)
        if reason:  # a hold without input: no layer evaluated, none failed
            msg.update(execute=False, **{f"{layer}_pass": None for layer in LAYERS})
        rec.write("/gate", t, msg)
        arms = {"right": {"converged": True, "iterations": 2, "solve_ns": 400_000}}
        rec.write("/ik", t, {"q": [0.0], "solve_time_ms": 0.5, "arms": arms})
        rec.write("/metrics", t, {"tick_duration_ms": 1.0, "input_to_command_ms": 10.0 + k % 3})
    rec.stop()
    return path


def test_info_prints_duration_topics_gate_layers_latency(
    rec: Recorder, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _small_episode(rec)
    assert cli.main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "complete" in out and "duration  0.990 s" in out and "robot     g1_dex" in out
    assert "/gate" in out and "/ik" in out and "100.0" in out  # 100 messages at 100 Hz
    # k % 10 == 0 or k % 25 == 0: 12 frames rejected; k in (1, 51): 2 holds without input.
    assert "100 decisions, 86 executed, 14 held, 12 rejected by a layer" in out
    assert "l1 failed" in out and "l4 failed" in out and "no_sample 2" in out
    assert "metrics.input_to_command_ms" in out and "ik.solve_time_ms" in out

    s = summarize(path)
    assert s["gate"]["rejected_by_layer"] == {"l1": 10, "l4": 4}
    assert s["gate"]["by_reason"] == {"deadband": 12, "executed": 86, "no_sample": 2}
    assert s["gate"]["by_arm"] == {"left": {"decisions": 100, "executed": 86, "rejected": 12}}
    assert s["topics"]["/gate"]["count"] == 100
    assert s["latency_ms"]["metrics.input_to_command_ms"]["max"] == 12.0
    assert s["latency_ms"]["ik.solve_time_ms"]["p50"] == 0.5
    assert s["latency_ms"]["ik.right.solve_time_ms"]["max"] == 0.4

    assert cli.main(["info", "--json", str(path)]) == 0
    assert json.loads(capsys.readouterr().out)["gate"]["rejected"] == 12


def test_info_on_a_truncated_file(
    rec: Recorder, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = _small_episode(rec)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert cli.main(["info", str(cut)]) == 0
    out = capsys.readouterr().out
    assert "TRUNCATED" in out
    assert cli.main(["info", str(tmp_path / "missing.mcap")]) == 1
    assert "cannot read episode" in capsys.readouterr().err


def test_input_hub_raw_sink_feeds_input_raw(rec: Recorder) -> None:
    from mirrorlimb.inputs.hub import InputHub

    hub = InputHub()
    hub.raw_sink = rec.raw_sink
    path = rec.start()
    hub.raw("socketio:hand-data", 5, '{"seq": 1}')
    hub.raw("udp", 6, b"\x01\x02")
    rec.stop()
    got = [(t, m["source"], m["encoding"]) for _, t, m in read_episode(path)]
    assert got == [(5, "socketio:hand-data", "json"), (6, "udp", "base64")]


def test_stop_on_a_stalled_disk_gives_up_with_an_error(tmp_path: Path) -> None:
    files: list[StallingFile] = []

    def opener(p: Path) -> StallingFile:
        files.append(StallingFile(p))
        return files[-1]

    rec = _recorder(tmp_path, opener, chunk_max_age_s=0.01)
    first = rec.start()
    files[0].gate.clear()
    rec.write("/metrics", 0, {"i": 0})
    _wait(files[0].stalled.is_set, "the writer thread to block in flush")
    assert rec.stop(timeout_s=0.1) == first
    assert "did not finish" in (rec.stats()["error"] or "")
    second = rec.start()  # a new episode does not wait for the stuck one
    rec.write("/metrics", 1, {"i": 1})
    files[0].gate.set()  # the old writer finishes its own file, not the new one
    rec.stop()
    assert [m["i"] for _, _, m in read_episode(second)] == [1]
    _wait(lambda: summarize(first)["complete"], "the stuck writer to finish its file")
    assert [m["i"] for _, _, m in read_episode(first)] == [0]
