"""`mirrorlimb export`: episodes -> one LeRobot v3.0 dataset.

The dataset is checked here with pyarrow and PyAV, field by field, against what LeRobot's
loader reads (tests/test_export_lerobot.py loads it with LeRobot itself). The episodes are
synthetic (tests/export_episodes.py), recorded by the real Recorder, with values that encode
their own time, so every frame's expected sample is known.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow.parquet as pq
import pytest
import simplejpeg

from export_episodes import (
    BASE_NS,
    CAMERA_OFFSET_NS,
    COMMAND_OFFSET_NS,
    JOINTS,
    STATE_OFFSET_NS,
    red_level,
    write_episode,
)
from mirrorlimb.cli import main
from mirrorlimb.episodes import lerobot_stats
from mirrorlimb.episodes.lerobot import (
    DatasetWriter,
    ExportOptions,
    convert_episode,
    export,
    frame_grid,
    newest_at_or_before,
)
from mirrorlimb.errors import RecordingError

DATA = Path(__file__).parent / "data"
FPS = 30
DURATIONS = (1.0, 1.5)


# ---------------------------------------------------------------------------------------------
# a reference for the resampling rule, written plainly


def _times(offset_ns: int, period_ns: int, count: int) -> list[int]:
    return [BASE_NS + offset_ns + i * period_ns for i in range(count)]


def _newest(samples: list[int], t: int) -> int:
    best = -1
    for i, s in enumerate(samples):
        if s <= t:
            best = i
    return best


def _expected_episode(duration_s: float) -> dict[str, Any]:
    ticks = int(duration_s * 100)
    state = _times(STATE_OFFSET_NS, 10_000_000, ticks)
    command = _times(COMMAND_OFFSET_NS, 10_000_000, ticks)
    tf = [t for i, t in enumerate(state) if i % 5 == 0]
    camera = _times(CAMERA_OFFSET_NS, 1_000_000_000 // 15, int(duration_s * 15))
    streams = (state, command, tf, camera)
    t0 = max(s[0] for s in streams)
    t_end = min(s[-1] for s in streams)
    grid = []
    k = 0
    while t0 + k * 1_000_000_000 // FPS <= t_end:
        grid.append(t0 + k * 1_000_000_000 // FPS)
        k += 1
    j = np.arange(len(JOINTS))
    rows_state, rows_action, rows_pose, images = [], [], [], []
    for t in grid:
        ts = (state[_newest(state, t)] - BASE_NS) / 1e9
        rows_state.append(ts + 100 * j)
        tc = (command[_newest(command, t)] - BASE_NS) / 1e9
        rows_action.append(-tc - 100 * j)
        tt = (tf[_newest(tf, t)] - BASE_NS) / 1e9
        rows_pose.append([tt, 0.1, 0.2, 0, 0, 0, 1, -tt, 0.1, 0.2, 0, 0, 0, 1])
        images.append(_newest(camera, t))
    return {
        "n": len(grid),
        "state": np.asarray(rows_state, dtype=np.float32),
        "action": np.asarray(rows_action, dtype=np.float32),
        "ee_pose": np.asarray(rows_pose, dtype=np.float32),
        "images": images,
    }


# ---------------------------------------------------------------------------------------------
# fixtures


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("episodes")
    return [
        write_episode(d, duration_s=DURATIONS[0], outcome={"success": True, "note": "ok"}),
        write_episode(d, duration_s=DURATIONS[1], outcome={"success": False}, task="stack"),
    ]


@pytest.fixture(scope="module")
def dataset(episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "ds"
    export(episodes, out, ExportOptions(fps=FPS), workers=1)
    return out


def _info(ds: Path) -> dict[str, Any]:
    info: dict[str, Any] = json.loads((ds / "meta/info.json").read_text())
    return info


def _episodes_rows(ds: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = pq.read_table(
        ds / "meta/episodes/chunk-000/file-000.parquet"
    ).to_pylist()
    return rows


# ---------------------------------------------------------------------------------------------
# the resampling rule


def test_frame_grid_starts_when_every_stream_has_a_sample_and_ends_at_the_first_end() -> None:
    grid = frame_grid([100, 250, 0], [10_000_000_000, 1_000_000_250, 5_000_000_000], 4)
    assert grid.tolist() == [250, 250_000_250, 500_000_250, 750_000_250, 1_000_000_250]
    assert frame_grid([0], [1_000_000_000], 3).tolist() == [
        0,
        333_333_333,
        666_666_666,
        1_000_000_000,
    ]
    assert frame_grid([500], [499], 30).size == 0  # the spans never meet


def test_newest_sample_at_or_before_each_frame_time() -> None:
    samples = np.array([10, 20, 20, 30], dtype=np.int64)
    grid = np.array([5, 10, 19, 20, 29, 30, 99], dtype=np.int64)
    # -1: no sample yet; of equal times the last one wins
    assert newest_at_or_before(samples, grid).tolist() == [-1, 0, 0, 2, 2, 3, 3]


# ---------------------------------------------------------------------------------------------
# the dataset, field by field


def test_layout_and_info(dataset: Path) -> None:
    files = sorted(str(p.relative_to(dataset)) for p in dataset.rglob("*") if p.is_file())
    assert files == [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/info.json",
        "meta/stats.json",
        "meta/tasks.parquet",
        "videos/observation.images.head/chunk-000/file-000.mp4",
    ]
    info = _info(dataset)
    n = sum(_expected_episode(d)["n"] for d in DURATIONS)
    assert {
        k: info[k]
        for k in (
            "codebase_version",
            "robot_type",
            "fps",
            "total_episodes",
            "total_frames",
            "total_tasks",
            "splits",
        )
    } == {
        "codebase_version": "v3.0",
        "robot_type": "testbot",
        "fps": FPS,
        "total_episodes": 2,
        "total_frames": n,
        "total_tasks": 2,
        "splits": {"train": "0:2"},
    }
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == (
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    )
    assert (info["chunks_size"], info["data_files_size_in_mb"], info["video_files_size_in_mb"]) == (
        1000,
        100,
        200,
    )
    feats = info["features"]
    assert list(feats) == [
        "observation.state",
        "action",
        "observation.ee_pose",
        "observation.images.head",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    ]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [3], "names": list(JOINTS)}
    assert feats["action"] == {"dtype": "float32", "shape": [3], "names": list(JOINTS)}
    assert feats["observation.ee_pose"]["shape"] == [14]
    assert feats["observation.ee_pose"]["names"][:8] == [
        "left_wrist.x",
        "left_wrist.y",
        "left_wrist.z",
        "left_wrist.qx",
        "left_wrist.qy",
        "left_wrist.qz",
        "left_wrist.qw",
        "right_wrist.x",
    ]
    head = feats["observation.images.head"]
    assert head["dtype"] == "video" and head["shape"] == [64, 64, 3]
    assert head["names"] == ["height", "width", "channels"]
    assert head["info"] == {
        "video.height": 64,
        "video.width": 64,
        "video.codec": "av1",
        "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False,
        "video.fps": FPS,
        "video.channels": 3,
        "has_audio": False,
    }
    for key in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        assert feats[key] == {
            "dtype": "float32" if key == "timestamp" else "int64",
            "shape": [1],
            "names": None,
        }


def test_data_rows_follow_the_newest_sample_rule(dataset: Path) -> None:
    table = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    schema = {f.name: str(f.type) for f in table.schema}
    assert schema == {
        "observation.state": "fixed_size_list<element: float>[3]",
        "action": "fixed_size_list<element: float>[3]",
        "observation.ee_pose": "fixed_size_list<element: float>[14]",
        "timestamp": "float",
        "frame_index": "int64",
        "episode_index": "int64",
        "index": "int64",
        "task_index": "int64",
    }
    cols = {name: table.column(name).to_numpy(zero_copy_only=False) for name in schema}
    start = 0
    for ep, duration in enumerate(DURATIONS):
        exp = _expected_episode(duration)
        n = exp["n"]
        sl = slice(start, start + n)
        np.testing.assert_array_equal(np.stack(cols["observation.state"][sl]), exp["state"])
        np.testing.assert_array_equal(np.stack(cols["action"][sl]), exp["action"])
        np.testing.assert_array_equal(np.stack(cols["observation.ee_pose"][sl]), exp["ee_pose"])
        np.testing.assert_array_equal(
            cols["timestamp"][sl], (np.arange(n) / FPS).astype(np.float32)
        )
        assert cols["frame_index"][sl].tolist() == list(range(n))
        assert set(cols["episode_index"][sl].tolist()) == {ep}
        assert set(cols["task_index"][sl].tolist()) == {ep}  # two different task texts
        start += n
    assert cols["index"].tolist() == list(range(start))


def test_episodes_metadata(dataset: Path) -> None:
    rows = _episodes_rows(dataset)
    assert len(rows) == 2
    start = 0
    for ep, (row, duration) in enumerate(zip(rows, DURATIONS, strict=True)):
        n = _expected_episode(duration)["n"]
        assert row["episode_index"] == ep and row["length"] == n
        assert (row["dataset_from_index"], row["dataset_to_index"]) == (start, start + n)
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        assert (row["meta/episodes/chunk_index"], row["meta/episodes/file_index"]) == (0, 0)
        assert row["videos/observation.images.head/chunk_index"] == 0
        assert row["videos/observation.images.head/file_index"] == 0
        assert row["videos/observation.images.head/from_timestamp"] == pytest.approx(start / FPS)
        assert row["videos/observation.images.head/to_timestamp"] == pytest.approx(
            (start + n) / FPS
        )
        assert row["stats/observation.state/count"] == [n]
        assert row["stats/observation.images.head/mean"][0][0][0] > 0
        start += n
    assert rows[0]["tasks"] == ["put the cube in the box"] and rows[1]["tasks"] == ["stack"]
    assert [r["mirrorlimb/success"] for r in rows] == [True, False]
    assert json.loads(rows[0]["mirrorlimb/outcome"]) == {"success": True, "note": "ok"}
    assert rows[0]["mirrorlimb/source"].endswith("_001.mcap")


def test_tasks_parquet_is_indexed_by_task_text_as_pandas_reads_it(dataset: Path) -> None:
    table = pq.read_table(dataset / "meta/tasks.parquet")
    pandas_meta = json.loads(table.schema.metadata[b"pandas"])
    index_col = pandas_meta["index_columns"][0]
    assert table.column(index_col).to_pylist() == ["put the cube in the box", "stack"]
    assert table.column("task_index").to_pylist() == [0, 1]
    assert [c["field_name"] for c in pandas_meta["columns"]] == ["task_index", index_col]


def test_video_frames_sit_at_their_timestamps_and_show_the_right_image(dataset: Path) -> None:
    rows = _episodes_rows(dataset)
    path = dataset / "videos/observation.images.head/chunk-000/file-000.mp4"
    with av.open(str(path)) as f:
        stream = f.streams.video[0]
        assert stream.codec_context.name in ("libdav1d", "av1", "libaom-av1")
        assert int(stream.base_rate) == FPS
        frames = [
            (float(fr.pts * fr.time_base), fr.to_ndarray(format="rgb24")) for fr in f.decode(stream)
        ]
    expected = [
        (ep, k, img)
        for ep, d in enumerate(DURATIONS)
        for k, img in enumerate(_expected_episode(d)["images"])
    ]
    assert len(frames) == len(expected) == _info(dataset)["total_frames"]
    for (t, rgb), (ep, k, image) in zip(frames, expected, strict=True):
        # what the loader asks for: from_timestamp + timestamp, within tolerance 1e-4 s
        want = rows[ep]["videos/observation.images.head/from_timestamp"] + np.float32(k / FPS)
        assert abs(t - want) < 1e-4
        assert rgb.shape == (64, 64, 3)
        assert abs(float(rgb[..., 0].mean()) - red_level(image)) < 4, (ep, k, image)


def test_stats_per_feature_and_their_aggregation(dataset: Path, episodes: list[Path]) -> None:
    stats = json.loads((dataset / "meta/stats.json").read_text())
    info = _info(dataset)
    assert set(stats) == set(info["features"])
    table = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    n = info["total_frames"]
    for key in ("observation.state", "action", "observation.ee_pose", "timestamp", "index"):
        col = table.column(key).to_numpy(zero_copy_only=False)
        values = np.stack(col).astype(np.float64) if col.dtype == object else col.reshape(-1, 1)
        s = stats[key]
        assert list(s) == ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"]
        assert s["count"] == [n]
        np.testing.assert_allclose(s["min"], values.min(axis=0), rtol=0, atol=1e-6)
        np.testing.assert_allclose(s["max"], values.max(axis=0), rtol=0, atol=1e-6)
        np.testing.assert_allclose(s["mean"], values.mean(axis=0), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(s["std"], values.std(axis=0), rtol=1e-4, atol=1e-5)
        assert np.all(np.asarray(s["q01"]) <= np.asarray(s["q50"]))
        assert np.all(np.asarray(s["q50"]) <= np.asarray(s["q99"]))
    img = stats["observation.images.head"]
    assert np.asarray(img["mean"]).shape == (3, 1, 1)
    # count = frames sampled per episode (all of them below 100), summed
    assert img["count"] == [n]
    assert 0 <= img["min"][0][0][0] < img["mean"][0][0][0] < img["max"][0][0][0] <= 1
    assert img["mean"][1][0][0] == pytest.approx(128 / 255, abs=3 / 255)


def test_quantiles_and_small_samples() -> None:
    x = np.arange(1000, dtype=np.float64)
    s = lerobot_stats.feature_stats(x)
    width = 999 / 5000  # one histogram bin
    for key, q in (("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)):
        # the q * n-th value, inside its bin: within a sample spacing of the inverted CDF
        ref = float(np.quantile(x, q, method="inverted_cdf"))
        assert ref - width <= float(s[key][0]) <= ref + 1 + width, key
    one = lerobot_stats.feature_stats(np.array([[1.0, 2.0]]))
    assert one["q50"].tolist() == [1.0, 2.0] and one["std"].tolist() == [0.0, 0.0]
    assert one["count"].tolist() == [1]


def test_aggregation_equals_stats_of_the_concatenation() -> None:
    rng = np.random.default_rng(7)
    parts = [rng.normal(i, 1 + i, size=(50 + 30 * i, 4)) for i in range(3)]
    agg = lerobot_stats.aggregate([{"x": lerobot_stats.feature_stats(p)} for p in parts])["x"]
    whole = np.concatenate(parts)
    np.testing.assert_allclose(agg["mean"], whole.mean(axis=0), rtol=1e-12)
    np.testing.assert_allclose(agg["std"], whole.std(axis=0), rtol=1e-9)
    np.testing.assert_array_equal(agg["min"], whole.min(axis=0))
    assert agg["count"].tolist() == [len(whole)]


def test_image_stat_frames_are_sampled_like_lerobot() -> None:
    assert lerobot_stats.sample_frame_indices(5) == [0, 1, 2, 3, 4]
    idx = lerobot_stats.sample_frame_indices(1000)
    assert len(idx) == 177 and idx[0] == 0 and idx[-1] == 999
    big = np.zeros((480, 640, 3), dtype=np.uint8)
    assert lerobot_stats.downsample_for_stats(big).shape == (120, 160, 3)
    assert lerobot_stats.downsample_for_stats(big[:240, :320]).shape == (120, 160, 3)
    assert lerobot_stats.downsample_for_stats(big[:200, :200]).shape == (200, 200, 3)


# ---------------------------------------------------------------------------------------------
# the checked-in episode (no cameras), the CLI, workers


def test_checked_in_demo_episode_exports_with_joint_names_and_wrists(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = export([DATA / "demo_episode.mcap"], out, ExportOptions(task="reach"), workers=1)
    info = _info(out)
    names = info["features"]["observation.state"]["names"]
    assert len(names) == 28 and names[0] == "left_shoulder_pitch_joint"
    assert info["features"]["action"]["names"] == names
    assert info["features"]["observation.ee_pose"]["names"][7] == "right_wrist.x"
    assert info["video_path"] is None and not (out / "videos").exists()
    assert result.frames == info["total_frames"] > 90  # 3.7 s of /tf, state and commands
    table = pq.read_table(out / "data/chunk-000/file-000.parquet")
    state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False))
    assert np.all(np.isfinite(state)) and np.ptp(state, axis=0).max() > 0.01  # the arm moved


def test_cli_exports_and_prints_json(
    episodes: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "ds"
    code = main(
        [
            "export",
            str(episodes[0]),
            "--out",
            str(out),
            "--workers",
            "1",
            "--fps",
            "10",
            "--task",
            "wave",
            "--no-ee-pose",
            "-q",
        ]
    )
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["episodes"] == 1 and printed["tasks"] == ["wave"] and printed["fps"] == 10
    assert "observation.ee_pose" not in _info(out)["features"]
    assert _info(out)["fps"] == 10


def test_only_success_keeps_successful_episodes(episodes: list[Path], tmp_path: Path) -> None:
    result = export(episodes, tmp_path / "ds", ExportOptions(only_success=True), workers=1)
    assert result.episodes == 1 and result.sources == [str(episodes[0])]
    assert result.left_out == [{"file": str(episodes[1]), "reason": "outcome: not a success"}]
    assert [r["mirrorlimb/success"] for r in _episodes_rows(tmp_path / "ds")] == [True]


def test_worker_processes_write_the_same_dataset(
    episodes: list[Path], dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    export(episodes, out, ExportOptions(fps=FPS), workers=2)
    for rel in ("data/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        assert pq.read_table(out / rel).equals(pq.read_table(dataset / rel)), rel
    a, b = _episodes_rows(out), _episodes_rows(dataset)
    for ra, rb in zip(a, b, strict=True):
        ra.pop("mirrorlimb/source"), rb.pop("mirrorlimb/source")
        assert ra == rb
    assert json.loads((out / "meta/stats.json").read_text()) == json.loads(
        (dataset / "meta/stats.json").read_text()
    )


# ---------------------------------------------------------------------------------------------
# bad input: a clear error naming the file, and nothing left behind


def _nothing_left(out: Path) -> None:
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


def test_a_truncated_episode_is_refused(episodes: list[Path], tmp_path: Path) -> None:
    torn = tmp_path / "torn.mcap"
    data = episodes[0].read_bytes()
    torn.write_bytes(data[: len(data) * 2 // 3])
    out = tmp_path / "ds"
    with pytest.raises(RecordingError, match=r"torn\.mcap is cut short"):
        export([episodes[1], torn], out, workers=1)
    _nothing_left(out)


@pytest.mark.parametrize(
    ("content", "message"),
    [(b"", "is empty"), (b"robot,joint\n1,2\n", "is not an MCAP file")],
)
def test_empty_or_unknown_files_are_refused(tmp_path: Path, content: bytes, message: str) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    with pytest.raises(RecordingError, match=f"bad.mcap {message}"):
        export([bad], tmp_path / "ds", workers=1)
    _nothing_left(tmp_path / "ds")


def test_mixed_robots_are_refused(episodes: list[Path], tmp_path: Path) -> None:
    other = write_episode(tmp_path / "other", robot="otherbot", duration_s=0.5)
    with pytest.raises(RecordingError, match=r"different robots: otherbot \(.*otherbot_"):
        export([episodes[0], other], tmp_path / "ds", workers=1)
    _nothing_left(tmp_path / "ds")


def test_an_episode_without_the_cameras_of_the_others_is_refused(
    episodes: list[Path], tmp_path: Path
) -> None:
    bare = write_episode(tmp_path / "bare", duration_s=0.5, cameras=())
    with pytest.raises(
        RecordingError, match=r"testbot_.*\.mcap has cameras none, .* has \['head'\]"
    ):
        export([episodes[0], bare], tmp_path / "ds", workers=1)
    _nothing_left(tmp_path / "ds")


def test_no_task_text_is_an_error_unless_given(tmp_path: Path) -> None:
    untitled = write_episode(tmp_path / "untitled", duration_s=0.5, task=None)
    with pytest.raises(RecordingError, match=rf"{untitled.name} has no task text.*--task"):
        export([untitled], tmp_path / "ds", workers=1)
    _nothing_left(tmp_path / "ds")


def test_the_checked_in_episode_exports_with_its_task_and_keeps_scheduling(
    tmp_path: Path,
) -> None:
    import os

    before = (os.sched_getscheduler(0), os.sched_getparam(0))
    untitled = write_episode(tmp_path / "cam", duration_s=0.5)
    export([untitled], tmp_path / "cam_ds", workers=1)  # SVT-AV1 encodes in this thread
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before
    result = export([DATA / "demo_episode.mcap"], tmp_path / "ds", workers=1)
    assert result.tasks == ["put the can on the plate"]


def test_a_failure_midway_leaves_nothing_half_written(episodes: list[Path], tmp_path: Path) -> None:
    small = write_episode(tmp_path / "small", duration_s=0.5, size=(32, 32))
    out = tmp_path / "ds"
    with pytest.raises(RecordingError, match=r"camera head is 32x32, 64x64 in"):
        export([episodes[0], small], out, workers=1)  # the first episode is already written
    _nothing_left(out)


def test_a_non_empty_out_is_refused_unless_overwrite(episodes: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(RecordingError, match=r"is not empty.*--overwrite"):
        export([episodes[0]], out, workers=1)
    assert (out / "keep.txt").read_text() == "mine"
    export([episodes[0]], out, workers=1, overwrite=True)
    assert not (out / "keep.txt").exists() and _info(out)["total_episodes"] == 1


def test_cli_error_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("hello")
    assert main(["export", str(bad), "--out", str(tmp_path / "ds"), "--workers", "1"]) == 1
    assert "notes.mcap is not an MCAP file" in capsys.readouterr().err


def test_options_are_checked() -> None:
    with pytest.raises(RecordingError, match="fps = 0"):
        ExportOptions(fps=0)
    with pytest.raises(RecordingError, match="vcodec = 'mjpeg'"):
        ExportOptions(vcodec="mjpeg")
    with pytest.raises(RecordingError, match="task text is empty"):
        ExportOptions(task="  ")


def test_h264_is_written_too(episodes: list[Path], tmp_path: Path) -> None:
    shard = convert_episode(episodes[0], ExportOptions(vcodec="h264"))
    writer = DatasetWriter(tmp_path / "ds", FPS)
    with writer:
        writer.add(shard)
        writer.finish()
    info = _info(tmp_path / "ds")["features"]["observation.images.head"]["info"]
    assert info["video.codec"] == "h264" and info["video.pix_fmt"] == "yuv420p"


def test_jpeg_helper_is_what_the_episodes_hold(episodes: list[Path]) -> None:
    """Guards the test data itself: the synthetic images are flat, with the red level given."""
    from mirrorlimb.episodes.reader import image_bytes, read_episode

    for i, (_, _, msg) in enumerate(read_episode(episodes[0], {"/camera/head"})):
        rgb = simplejpeg.decode_jpeg(image_bytes(msg), colorspace="RGB")
        assert abs(float(rgb[..., 0].mean()) - red_level(i)) < 2
        if i == 3:
            break


def test_the_foxglove_layout_shows_recorded_topics() -> None:
    from mirrorlimb.episodes.topics import TOPIC_SCHEMAS

    layout = json.loads((Path(__file__).parent.parent / "docs/foxglove-layout.json").read_text())
    panels = layout["configById"]

    def leaves(node: Any) -> list[str]:
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
    topics = set()
    for pid, cfg in panels.items():
        if pid.startswith("Image!"):
            topics.add(cfg["imageMode"]["imageTopic"])
        elif pid.startswith("Plot!"):
            topics.update(p["value"].split(".")[0] for p in cfg["paths"])
        elif pid.startswith("3D!"):
            topics.update(cfg["topics"])
    cameras = {t for t in topics if t.startswith("/camera/")}
    assert cameras == {"/camera/head", "/camera/left_wrist", "/camera/right_wrist"}
    assert topics - cameras <= set(TOPIC_SCHEMAS)
    assert {"/tf", "/state/joints", "/command/joints"} <= topics


def test_image_stats_from_channel_histograms_equal_the_pixel_by_pixel_ones() -> None:
    rng = np.random.default_rng(3)
    frames = rng.integers(20, 230, size=(7, 30, 40, 3), dtype=np.uint8)
    frames[0, 0, 0] = [0, 255, 7]
    fast = lerobot_stats.image_stats(frames)
    slow = lerobot_stats._image_stats_reference(frames)
    assert list(fast) == list(slow)
    for key in fast:
        np.testing.assert_allclose(fast[key], slow[key], rtol=1e-12, atol=1e-12, err_msg=key)
    flat = lerobot_stats.image_stats(np.full((1, 2, 2, 3), 9, dtype=np.uint8))
    assert flat["min"].ravel().tolist() == [9 / 255] * 3
    np.testing.assert_allclose(flat["q50"].ravel(), [9 / 255] * 3, rtol=1e-9)


def test_files_roll_over_at_their_size_limits_as_lerobot_lays_them_out(
    episodes: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mirrorlimb.episodes import lerobot as lerobot_export

    # limits of a few bytes: every episode starts a new data file and a new video file
    monkeypatch.setattr(lerobot_export, "DATA_FILES_SIZE_IN_MB", 1e-6)
    monkeypatch.setattr(lerobot_export, "VIDEO_FILES_SIZE_IN_MB", 1e-6)
    out = tmp_path / "ds"
    export(episodes, out, ExportOptions(fps=FPS), workers=1)
    rows = _episodes_rows(out)
    key = "videos/observation.images.head"
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 1)]
    assert [(r[f"{key}/chunk_index"], r[f"{key}/file_index"]) for r in rows] == [(0, 0), (0, 1)]
    assert [r[f"{key}/from_timestamp"] for r in rows] == [0.0, 0.0]
    assert [r["dataset_from_index"] for r in rows] == [0, rows[0]["length"]]
    for r in rows:
        f = r[f"{key}/file_index"]
        data = pq.read_table(out / f"data/chunk-000/file-{f:03d}.parquet")
        assert data.column("episode_index").to_pylist() == [r["episode_index"]] * r["length"]
        assert data.column("index")[0].as_py() == r["dataset_from_index"]
        with av.open(str(out / f"videos/observation.images.head/chunk-000/file-{f:03d}.mp4")) as v:
            assert sum(1 for _ in v.decode(video=0)) == r["length"]
            assert r[f"{key}/to_timestamp"] == pytest.approx(r["length"] / FPS)
