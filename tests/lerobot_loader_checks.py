"""An exported dataset, read by LeRobot's own ``LeRobotDataset`` (the ``[lerobot]`` extra): run
in an interpreter of its own by tests/test_export_lerobot.py.

Skipped on a developer machine without lerobot, required in CI (``MIRRORLIMB_REQUIRE_ALL=1``).
Video frames are decoded by LeRobot's default backend (torchcodec, on the system's FFmpeg).
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest

from export_episodes import red_level, write_episode
from mirrorlimb.episodes.lerobot import ExportOptions, export
from support import require

FPS = 30


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    require(
        importlib.util.find_spec("lerobot") is not None,
        "lerobot not installed (scripts/setup --test installs it)",
    )
    d = tmp_path_factory.mktemp("episodes")
    return [
        write_episode(d, duration_s=1.0, outcome={"success": True}),
        write_episode(d, duration_s=1.5, task="stack the cubes"),
    ]


@pytest.fixture(scope="module")
def exported(episodes: list[Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "ds"
    export(episodes, out, ExportOptions(fps=FPS), workers=1)
    return out


@pytest.fixture
def offline(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No hub access and no caches in the user's home."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf-datasets"))
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "lerobot"))


def _expected_image_per_frame(ds: Path) -> list[int]:
    """For each dataset frame, the index of the camera image it must show: every synthetic
    episode starts at its first camera image (the last stream to begin), images come every
    1/15 s (tests/export_episodes.py), frame k is at k/30 s."""
    table = pq.read_table(ds / "data/chunk-000/file-000.parquet")
    period_ns = 1_000_000_000 // 15
    return [
        (k * 1_000_000_000 // FPS) // period_ns for k in table.column("frame_index").to_pylist()
    ]


def test_lerobot_dataset_reads_the_export(exported: Path, offline: None) -> None:
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    info = json.loads((exported / "meta/info.json").read_text())
    ds = LeRobotDataset("mirrorlimb/test", root=exported)
    assert len(ds) == info["total_frames"] == ds.num_frames
    assert ds.num_episodes == 2 and ds.fps == FPS
    assert ds.meta.video_keys == ["observation.images.head"]
    assert ds.meta.robot_type == "testbot"
    assert ds.meta.names["observation.state"] == ["j0", "j1", "j2"]
    assert ds.meta.names["action"] == ["j0", "j1", "j2"]
    assert list(ds.meta.tasks.index) == ["put the cube in the box", "stack the cubes"]
    stats: dict[str, Any] = ds.meta.stats
    assert stats["observation.images.head"]["mean"].shape == (3, 1, 1)
    assert stats["observation.state"]["q99"].shape == (3,)

    table = pq.read_table(exported / "data/chunk-000/file-000.parquet")
    state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False))
    images = _expected_image_per_frame(exported)
    lengths = [int(e["length"]) for e in ds.meta.episodes]
    for i in (0, 1, lengths[0] - 1, lengths[0], len(ds) - 1):
        item = ds[i]
        ep = int(item["episode_index"])
        assert ep == (0 if i < lengths[0] else 1)
        assert item["task"] == ("put the cube in the box" if ep == 0 else "stack the cubes")
        assert int(item["index"]) == i
        assert item["observation.state"].dtype == torch.float32
        np.testing.assert_array_equal(item["observation.state"].numpy(), state[i])
        assert tuple(item["action"].shape) == (3,) and tuple(item["observation.ee_pose"].shape) == (
            14,
        )
        frame = item["observation.images.head"]
        assert tuple(frame.shape) == (3, 64, 64) and frame.dtype == torch.float32
        assert float(frame.min()) >= 0.0 and float(frame.max()) <= 1.0
        red = float(frame[0].mean()) * 255
        assert abs(red - red_level(images[i])) < 4, (i, red, images[i])


def test_lerobot_delta_timestamps_read_neighbouring_frames(exported: Path, offline: None) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(
        "mirrorlimb/test",
        root=exported,
        delta_timestamps={
            "action": [0, 1 / FPS, 2 / FPS],
            "observation.images.head": [-1 / FPS, 0],
        },
    )
    item = ds[0]
    assert tuple(item["action"].shape) == (3, 3)
    assert tuple(item["observation.images.head"].shape) == (2, 3, 64, 64)
    assert item["observation.images.head_is_pad"].tolist() == [True, False]
    last = ds[len(ds) - 1]
    assert last["action_is_pad"].tolist() == [False, True, True]


def test_lerobot_reads_only_some_episodes(exported: Path, offline: None) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("mirrorlimb/test", root=exported, episodes=[1])
    first = ds[0]
    assert int(first["episode_index"]) == 1 and int(first["frame_index"]) == 0
    red = float(first["observation.images.head"][0].mean()) * 255
    assert abs(red - red_level(0)) < 4  # episode 1's own first image, not episode 0's


def test_lerobot_reads_episodes_spread_over_several_files(
    episodes: list[Path], offline: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from mirrorlimb.episodes import lerobot as lerobot_export

    monkeypatch.setattr(lerobot_export, "DATA_FILES_SIZE_IN_MB", 1e-6)
    monkeypatch.setattr(lerobot_export, "VIDEO_FILES_SIZE_IN_MB", 1e-6)
    out = tmp_path / "split"
    export(episodes, out, ExportOptions(fps=FPS), workers=1)
    assert (out / "videos/observation.images.head/chunk-000/file-001.mp4").exists()
    ds = LeRobotDataset("mirrorlimb/split", root=out)
    first_of_second = int(ds.meta.episodes[1]["dataset_from_index"])
    item = ds[first_of_second]
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 0
    red = float(item["observation.images.head"][0].mean()) * 255
    assert abs(red - red_level(0)) < 4
    last = ds[len(ds) - 1]
    assert tuple(last["observation.images.head"].shape) == (3, 64, 64)
