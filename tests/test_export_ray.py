"""``export --ray``: the per-episode conversion as Ray tasks on a local Ray (the ``[ray]`` extra).

Skipped on a developer machine without ray, required in CI (``MIRRORLIMB_REQUIRE_ALL=1``).
"""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq
import pytest

from export_episodes import write_episode
from mirrorlimb.episodes.lerobot import ExportOptions, export
from mirrorlimb.episodes.writer import Recorder
from mirrorlimb.errors import RecordingError
from support import require


@pytest.fixture(scope="module")
def ray_local() -> Iterator[Any]:
    require(
        importlib.util.find_spec("ray") is not None, "ray not installed (pip install -e '.[ray]')"
    )
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def episodes(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    d = tmp_path_factory.mktemp("episodes")
    return [write_episode(d, duration_s=0.6), write_episode(d, duration_s=0.9, task="stack")]


def test_ray_tasks_write_the_same_dataset_as_one_process(
    ray_local: Any, episodes: list[Path], tmp_path: Path
) -> None:
    local = export(episodes, tmp_path / "local", ExportOptions(), workers=1)
    remote = export(episodes, tmp_path / "ray", ExportOptions(), use_ray=True)
    assert remote.sources == [str(p) for p in episodes] == local.sources
    assert ray_local.is_initialized()  # an existing Ray is used and left running
    for rel in ("data/chunk-000/file-000.parquet", "meta/tasks.parquet"):
        assert pq.read_table(tmp_path / "ray" / rel).equals(pq.read_table(tmp_path / "local" / rel))
    for name in ("info.json", "stats.json"):
        assert json.loads((tmp_path / "ray/meta" / name).read_text()) == json.loads(
            (tmp_path / "local/meta" / name).read_text()
        )


def test_an_error_inside_a_task_names_the_drivers_file(ray_local: Any, tmp_path: Path) -> None:
    from mirrorlimb.config import RecordConfig

    rec = Recorder(RecordConfig(dir=str(tmp_path)), robot="testbot", config_text="", version="t")
    rec.start(metadata={"task": "t"})
    for i in range(20):
        rec.write("/state/joints", 1_000_000 * i, {"position": [0.0]})
        rec.write("/command/joints", 1_000_000 * i, {"position": [0.0]})
    rec.write_image("head", 0, b"\xff\xd8 not really a jpeg", "head_camera")
    path = rec.stop()
    assert path is not None
    with pytest.raises(RecordingError, match=rf"{path}: camera image 0 is not JPEG"):
        export([path], tmp_path / "ds", use_ray=True)
    assert not (tmp_path / "ds").exists()
