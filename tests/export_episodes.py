"""Small synthetic episodes for the export tests, written by the real Recorder.

Every value encodes its own time, so a test can say which sample a frame must hold:

- ``/state/joints`` at ``tick_hz`` from ``STATE_OFFSET_NS``: position[j] = t_s + 100 j;
- ``/command/joints`` at ``tick_hz`` from ``COMMAND_OFFSET_NS``: position[j] = -t_s - 100 j;
- ``/tf`` every 5th tick: world -> left_wrist (x = t_s) and right_wrist (x = -t_s);
- ``/camera/<name>`` at ``camera_hz`` from ``CAMERA_OFFSET_NS``: a flat colour whose red level
  is ``red_level(i)`` for image ``i``;

with ``t_s`` the log time in seconds from ``BASE_NS``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import simplejpeg

from mirrorlimb.config import RecordConfig
from mirrorlimb.episodes.writer import Recorder

BASE_NS = 5_000_000_000
STATE_OFFSET_NS = 3_000_000
COMMAND_OFFSET_NS = 3_000_000
CAMERA_OFFSET_NS = 20_000_000
JOINTS = ("j0", "j1", "j2")


def red_level(image_index: int) -> int:
    return (40 + 12 * image_index) % 256


def _image(index: int, width: int, height: int) -> bytes:
    img = np.empty((height, width, 3), dtype=np.uint8)
    img[..., 0] = red_level(index)
    img[..., 1] = 128
    img[..., 2] = 255 - red_level(index)
    return simplejpeg.encode_jpeg(img, quality=95, colorspace="RGB")


def write_episode(
    directory: Path,
    *,
    robot: str = "testbot",
    duration_s: float = 1.0,
    tick_hz: int = 100,
    camera_hz: int = 15,
    cameras: Sequence[str] = ("head",),
    size: tuple[int, int] = (64, 64),
    task: str | None = "put the cube in the box",
    outcome: dict[str, Any] | None = None,
    joints: Sequence[str] = JOINTS,
    image: Callable[[int, int, int], bytes] | None = None,
) -> Path:
    """Record one synthetic episode into ``directory``; returns its path.

    ``image(index, width, height)`` makes camera image ``index`` (JPEG); default: flat colours.
    """
    make_image = image or _image
    metadata: dict[str, Any] = {}
    if task is not None:
        metadata["task"] = task
    if outcome is not None:
        metadata["outcome"] = outcome
    rec = Recorder(
        RecordConfig(dir=str(directory), queue_size=100_000),
        robot=robot,
        config_text="",
        version="test",
        extra_metadata={"joint_names": json.dumps(list(joints))},
    )
    rec.start(metadata=metadata)
    n_ticks = int(duration_s * tick_hz)
    tick_ns = 1_000_000_000 // tick_hz
    j = np.arange(len(joints), dtype=np.float64)
    for i in range(n_ticks):
        t = BASE_NS + STATE_OFFSET_NS + i * tick_ns
        ts = (t - BASE_NS) / 1e9
        assert rec.write("/state/joints", t, {"position": (ts + 100 * j).tolist()})
        tc = BASE_NS + COMMAND_OFFSET_NS + i * tick_ns
        tcs = (tc - BASE_NS) / 1e9
        assert rec.write("/command/joints", tc, {"position": (-tcs - 100 * j).tolist()})
        if i % 5 == 0:
            rows = [
                {
                    "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000},
                    "parent_frame_id": "world",
                    "child_frame_id": child,
                    "translation": {"x": sign * ts, "y": 0.1, "z": 0.2},
                    "rotation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                }
                for child, sign in (("left_wrist", 1.0), ("right_wrist", -1.0))
            ]
            assert rec.write("/tf", t, {"transforms": rows})
    cam_ns = 1_000_000_000 // camera_hz
    n_images = int(duration_s * camera_hz)
    for name in cameras:
        for i in range(n_images):
            t = BASE_NS + CAMERA_OFFSET_NS + i * cam_ns
            assert rec.write_image(name, t, make_image(i, *size), f"{name}_camera")
    path = rec.stop()
    assert path is not None
    return path


def state_value(t_s: float, joint: int) -> float:
    return t_s + 100 * joint


__all__ = ["BASE_NS", "JOINTS", "red_level", "state_value", "write_episode"]
