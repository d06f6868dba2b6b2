"""Export recorded episodes (MCAP) to one LeRobot v3.0 dataset.

The layout, column types and metadata follow what LeRobot's own dataset code (``lerobot``
0.4.x, codebase version ``v3.0``) writes and reads; see ``docs/datasets.md``::

    meta/info.json   meta/stats.json   meta/tasks.parquet
    meta/episodes/chunk-000/file-000.parquet
    data/chunk-000/file-000.parquet
    videos/observation.images.<camera>/chunk-000/file-000.mp4

Two stages:

- :func:`convert_episode` turns one MCAP file into an :class:`EpisodeShard`: the frames
  resampled on an exact ``1 / fps`` grid (:func:`frame_grid`, :func:`newest_at_or_before`),
  each camera encoded to an MP4 of its own, image statistics. It is a plain function of a path
  and options, so it runs in worker processes or as a Ray task.
- :class:`DatasetWriter` takes the shards in episode order and writes the dataset: global
  episode and frame indices, task indices, numeric statistics, each episode's video packets
  appended to the camera's file (no re-encoding) with its ``from_timestamp``/``to_timestamp``,
  and the aggregated ``stats.json``. It writes into a temporary directory beside the target and
  renames it at the end, so an interrupted export never leaves a dataset that looks complete.

:func:`export` does both, with ``workers`` processes or Ray.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import io
import json
import logging
import math
import multiprocessing
import os
import shutil
import tempfile
from collections.abc import Callable, Generator, Mapping, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt
import orjson

from mirrorlimb import priority
from mirrorlimb.episodes import lerobot_stats
from mirrorlimb.episodes.reader import METADATA_NAME, EpisodeReader, image_bytes
from mirrorlimb.errors import RecordingError

log = logging.getLogger(__name__)

CODEBASE_VERSION: Final = "v3.0"
CHUNKS_SIZE: Final = 1000  # files per chunk directory
DATA_FILES_SIZE_IN_MB: Final = 100
VIDEO_FILES_SIZE_IN_MB: Final = 200
DATA_PATH: Final = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH: Final = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH: Final = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH: Final = "meta/tasks.parquet"
INFO_PATH: Final = "meta/info.json"
STATS_PATH: Final = "meta/stats.json"

STATE_KEY: Final = "observation.state"
ACTION_KEY: Final = "action"
EE_POSE_KEY: Final = "observation.ee_pose"
IMAGE_PREFIX: Final = "observation.images."
STATE_TOPIC: Final = "/state/joints"
COMMAND_TOPIC: Final = "/command/joints"
TF_TOPIC: Final = "/tf"
CAMERA_PREFIX: Final = "/camera/"
EE_POSE_FIELDS: Final = ("x", "y", "z", "qx", "qy", "qz", "qw")
VIDEO_CODECS: Final = ("libsvtav1", "h264")
_MCAP_MAGIC: Final = b"\x89MCAP0\r\n"
_NS_PER_S: Final = 1_000_000_000


@dataclasses.dataclass(frozen=True)
class ExportOptions:
    """How episodes become dataset frames; the defaults are LeRobot's recording defaults."""

    fps: int = 30
    task: str | None = None  # overrides the episodes' own task text
    only_success: bool = False
    vcodec: str = "libsvtav1"  # AV1, LeRobot's default; "h264" (libx264) also works
    crf: int = 30
    gop: int = 2  # keyframe every 2 frames: LeRobot's default, for fast random access
    ee_pose: bool = True  # observation.ee_pose from the /tf wrist frames
    encoder_threads: int | None = None  # per video encoder; None = the codec decides

    def __post_init__(self) -> None:
        if not 1 <= self.fps <= 1000:
            raise RecordingError(f"fps = {self.fps}: must be an integer in [1, 1000]")
        if self.vcodec not in VIDEO_CODECS:
            raise RecordingError(f"vcodec = {self.vcodec!r}: must be one of {VIDEO_CODECS}")
        if self.task is not None and not self.task.strip():
            raise RecordingError("task text is empty: give a sentence that describes the task")
        if not 0 <= self.crf <= 63 or self.gop < 1:
            raise RecordingError(f"crf = {self.crf}, gop = {self.gop}: need 0..63 and >= 1")


# ---------------------------------------------------------------------------------------------
# resampling


def frame_grid(first_ns: Sequence[int], last_ns: Sequence[int], fps: int) -> npt.NDArray[np.int64]:
    """Frame times (ns) ``t_k = t_0 + k / fps`` for the streams' common span.

    ``t_0`` is the latest of the streams' first sample times (the first moment every stream has
    a sample), the grid ends at the earliest last sample time (no stream is held past its end).
    Times are exact integers: ``t_0 + floor(k * 1e9 / fps)``. Empty when the spans do not meet.
    """
    t0 = max(first_ns)
    t_end = min(last_ns)
    if t_end < t0:
        return np.zeros(0, dtype=np.int64)
    n = (t_end - t0) * fps // _NS_PER_S + 1
    return t0 + (np.arange(n, dtype=np.int64) * _NS_PER_S) // fps


def newest_at_or_before(
    sample_ns: npt.NDArray[np.int64], grid_ns: npt.NDArray[np.int64]
) -> npt.NDArray[np.int64]:
    """For each grid time, the index of the newest sample at or before it (-1 if none).

    ``sample_ns`` must be non-decreasing; of equal times the last sample wins.
    """
    return np.searchsorted(sample_ns, grid_ns, side="right").astype(np.int64) - 1


# ---------------------------------------------------------------------------------------------
# reading episodes


@dataclasses.dataclass(frozen=True)
class EpisodeHeader:
    """What a quick scan of an episode file tells, before any message is decoded."""

    path: Path
    metadata: dict[str, str]
    robot: str
    task: str | None
    outcome: dict[str, Any] | None
    topics: dict[str, int]  # messages per topic

    @property
    def cameras(self) -> list[str]:
        """Names of the cameras with at least one image."""
        return sorted(
            t[len(CAMERA_PREFIX) :]
            for t, n in self.topics.items()
            if t.startswith(CAMERA_PREFIX) and n
        )

    @property
    def success(self) -> bool | None:
        """``outcome["success"]`` when the outcome says, else None."""
        value = None if self.outcome is None else self.outcome.get("success")
        return value if isinstance(value, bool) else None


def read_header(path: str | Path) -> EpisodeHeader:
    """Check that ``path`` is a complete MirrorLimb episode and read its metadata and topics.

    Reads only the file's summary (channels, message counts, metadata index), no messages.
    Raises RecordingError naming the file when it is empty, not an MCAP file, cut short (no
    footer: a killed recorder; ``mcap recover`` rewrites it), damaged, or without
    ``mirrorlimb`` metadata naming the robot.
    """
    from mcap.reader import make_reader

    p = Path(path)
    try:
        size = p.stat().st_size
        with open(p, "rb") as f:
            head = f.read(8)
            f.seek(max(0, size - 8))
            tail = f.read(8)
    except OSError as exc:
        raise RecordingError(f"cannot read episode {p}: {exc}") from exc
    if head != _MCAP_MAGIC:
        what = "is empty" if size == 0 else f"is not an MCAP file (starts with {head!r})"
        raise RecordingError(f"{p} {what}")
    if size < 16 or tail != _MCAP_MAGIC:
        raise RecordingError(
            f"{p} is cut short (no MCAP footer: the recorder was killed); export needs complete "
            "episodes: rewrite it with `mcap recover` or leave it out"
        )
    metadata: dict[str, str] = {}
    topics: dict[str, int] = {}
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary section")
            counts = summary.statistics.channel_message_counts if summary.statistics else {}
            for cid, ch in summary.channels.items():
                topics[ch.topic] = topics.get(ch.topic, 0) + counts.get(cid, 0)
            for record in reader.iter_metadata():
                if record.name == METADATA_NAME:
                    metadata.update(record.metadata)
    except Exception as exc:  # any parse failure of a damaged file
        raise RecordingError(f"{p} is damaged: {type(exc).__name__}: {exc}") from exc
    robot = metadata.get("robot")
    if not robot:
        raise RecordingError(
            f"{p} has no '{METADATA_NAME}' metadata with a robot name: not a MirrorLimb episode"
        )
    task = metadata.get("task")
    outcome: dict[str, Any] | None = None
    if "outcome" in metadata:
        try:
            parsed = json.loads(metadata["outcome"])
        except ValueError as exc:
            raise RecordingError(f"{p}: metadata 'outcome' is not JSON: {exc}") from exc
        if not isinstance(parsed, dict):
            raise RecordingError(f"{p}: metadata 'outcome' must be a JSON object, got {parsed!r}")
        outcome = parsed
    for topic in (STATE_TOPIC, COMMAND_TOPIC):
        if not topics.get(topic):
            raise RecordingError(f"{p}: {topic} has no messages; nothing to export")
    return EpisodeHeader(
        p, metadata, robot, task.strip() if task and task.strip() else None, outcome, topics
    )


@dataclasses.dataclass
class _Stream:
    t_ns: list[int] = dataclasses.field(default_factory=list)
    values: list[Any] = dataclasses.field(default_factory=list)
    skipped: int = 0

    def times(self) -> npt.NDArray[np.int64]:
        return np.asarray(self.t_ns, dtype=np.int64)


def _joint_names(header: EpisodeHeader) -> list[str] | None:
    text = header.metadata.get("joint_names")
    if not text:
        return None
    try:
        names = json.loads(text)
    except ValueError as exc:
        raise RecordingError(f"{header.path}: metadata 'joint_names' is not JSON: {exc}") from exc
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise RecordingError(f"{header.path}: metadata 'joint_names' must be a list of strings")
    return names


def _positions(msg: Any, n: int | None) -> list[float] | None:
    """The finite position vector of a JointState message, else None (skipped sample)."""
    pos = msg.get("position") if isinstance(msg, dict) else None
    if not isinstance(pos, list) or not pos or (n is not None and len(pos) != n):
        return None
    for v in pos:
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
            return None
    return pos


def _wrist_rows(msg: Any) -> dict[str, list[float]] | None:
    rows = msg.get("transforms") if isinstance(msg, dict) else None
    if not isinstance(rows, list):
        return None
    out: dict[str, list[float]] = {}
    for row in rows:
        try:
            child = row["child_frame_id"]
            if row["parent_frame_id"] != "world" or not child.endswith("_wrist"):
                continue
            tr, rot = row["translation"], row["rotation"]
            v = [tr["x"], tr["y"], tr["z"], rot["x"], rot["y"], rot["z"], rot["w"]]
        except (KeyError, TypeError, AttributeError):
            return None
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v):
            return None
        out[child] = [float(x) for x in v]
    return out


@dataclasses.dataclass
class EpisodeData:
    """The streams of one episode that the dataset uses, as recorded."""

    header: EpisodeHeader
    joint_names: list[str]
    state: _Stream
    command: _Stream
    tf: _Stream
    wrists: list[str]
    cameras: dict[str, _Stream]  # values: JPEG bytes


def read_episode_data(header: EpisodeHeader) -> EpisodeData:
    """Read the joint, /tf and camera streams of an episode checked by :func:`read_header`."""
    names = _joint_names(header)
    n_joints = len(names) if names is not None else None
    state, command, tf = _Stream(), _Stream(), _Stream()
    cameras: dict[str, _Stream] = {}
    reader = EpisodeReader(header.path)
    topics_seen: set[str] = set()
    for topic, t_ns, data in reader.messages():
        topics_seen.add(topic)
        if topic in (STATE_TOPIC, COMMAND_TOPIC):
            msg = orjson.loads(data)
            if n_joints is None and isinstance(msg, dict) and isinstance(msg.get("names"), list):
                names = [str(x) for x in msg["names"]]
                n_joints = len(names)
            stream = state if topic == STATE_TOPIC else command
            pos = _positions(msg, n_joints)
            if pos is None:
                stream.skipped += 1
                continue
            if n_joints is None:
                n_joints = len(pos)
            stream.t_ns.append(t_ns)
            stream.values.append(pos)
        elif topic == TF_TOPIC:
            rows = _wrist_rows(orjson.loads(data))
            if not rows:
                tf.skipped += 1
                continue
            tf.t_ns.append(t_ns)
            tf.values.append(rows)
        elif topic.startswith(CAMERA_PREFIX):
            msg = orjson.loads(data)
            name = topic[len(CAMERA_PREFIX) :]
            cam = cameras.setdefault(name, _Stream())
            if not isinstance(msg, dict) or msg.get("format") != "jpeg":
                raise RecordingError(
                    f"{header.path}: {topic} holds a {msg.get('format')!r} image; export reads JPEG"
                    if isinstance(msg, dict)
                    else f"{header.path}: {topic} message is not an object"
                )
            cam.t_ns.append(t_ns)
            cam.values.append(image_bytes(msg))
    if reader.truncated:
        raise RecordingError(f"{header.path} is cut short: {reader.truncation}")
    for topic, stream in ((STATE_TOPIC, state), (COMMAND_TOPIC, command)):
        if not stream.t_ns:
            why = "no messages" if topic not in topics_seen else "no usable messages"
            raise RecordingError(f"{header.path}: {topic} has {why}; nothing to export")
    assert n_joints is not None
    if names is None:
        names = [f"joint_{i}" for i in range(n_joints)]
    wrists = sorted({w for rows in tf.values for w in rows})
    # keep only the /tf messages that hold every wrist, so each frame's pose is one message
    keep = [i for i, rows in enumerate(tf.values) if all(w in rows for w in wrists)]
    tf = _Stream([tf.t_ns[i] for i in keep], [tf.values[i] for i in keep], tf.skipped)
    for name, cam in cameras.items():
        if not cam.t_ns:
            raise RecordingError(f"{header.path}: /camera/{name} has no images")
    return EpisodeData(header, names, state, command, tf, wrists, cameras)


# ---------------------------------------------------------------------------------------------
# one episode -> shard


@dataclasses.dataclass
class VideoShard:
    """One camera of one episode, encoded: an MP4 file's bytes and what the dataset records."""

    mp4: bytes
    width: int
    height: int
    frames: int
    duration_s: float
    stats: lerobot_stats.Stats


@dataclasses.dataclass
class EpisodeShard:
    """One episode converted on its own; :class:`DatasetWriter` gives it its global indices."""

    source: str
    robot: str
    task: str
    outcome: dict[str, Any] | None
    success: bool | None
    start_time_utc: str | None
    fps: int
    t0_ns: int
    joint_names: list[str]
    wrists: list[str]
    state: npt.NDArray[np.float32]  # (n, joints)
    action: npt.NDArray[np.float32]  # (n, joints)
    ee_pose: npt.NDArray[np.float32] | None  # (n, 7 * wrists): x y z qx qy qz qw per wrist
    videos: dict[str, VideoShard]
    skipped_samples: dict[str, int]

    @property
    def length(self) -> int:
        return int(self.state.shape[0])


def resolve_task(header: EpisodeHeader, task: str | None) -> str:
    """``task`` (from ``--task``) if given, else the episode's own; an error if neither."""
    if task is not None:
        return task.strip()
    if header.task is None:
        raise RecordingError(
            f"{header.path} has no task text (no 'task' in its '{METADATA_NAME}' metadata): "
            "pass --task TEXT"
        )
    return header.task


def convert_episode(path: str | Path, options: ExportOptions) -> EpisodeShard:
    """Resample one episode on the ``1 / fps`` grid and encode its cameras (see module doc)."""
    header = read_header(path)
    task = resolve_task(header, options.task)
    ep = read_episode_data(header)
    streams: list[tuple[str, _Stream]] = [(STATE_TOPIC, ep.state), (COMMAND_TOPIC, ep.command)]
    use_tf = options.ee_pose and bool(ep.wrists) and bool(ep.tf.t_ns)
    if use_tf:
        streams.append((TF_TOPIC, ep.tf))
    streams += [(CAMERA_PREFIX + name, cam) for name, cam in sorted(ep.cameras.items())]
    times = {topic: s.times() for topic, s in streams}
    for topic, t in times.items():
        if t.size > 1 and np.any(np.diff(t) < 0):  # the recorder never writes this; be safe
            raise RecordingError(f"{header.path}: {topic} log times decrease")
    grid = frame_grid(
        [int(t[0]) for t in times.values()], [int(t[-1]) for t in times.values()], options.fps
    )
    if grid.size < 1:
        spans = ", ".join(
            f"{topic} {t[0] / 1e9:.3f}..{t[-1] / 1e9:.3f} s" for topic, t in times.items()
        )
        raise RecordingError(f"{header.path}: the streams never overlap in time ({spans})")
    pick = {topic: newest_at_or_before(t, grid) for topic, t in times.items()}
    state = np.asarray(ep.state.values, dtype=np.float32)[pick[STATE_TOPIC]]
    action = np.asarray(ep.command.values, dtype=np.float32)[pick[COMMAND_TOPIC]]
    ee_pose = None
    if use_tf:
        rows = [[v for w in ep.wrists for v in ep.tf.values[i][w]] for i in pick[TF_TOPIC].tolist()]
        ee_pose = np.asarray(rows, dtype=np.float32)
    threads = options.encoder_threads
    videos = {
        name: encode_camera(
            ep.cameras[name].values, pick[CAMERA_PREFIX + name], options, threads, header.path
        )
        for name in sorted(ep.cameras)
    }
    return EpisodeShard(
        source=str(header.path),
        robot=header.robot,
        task=task,
        outcome=header.outcome,
        success=header.success,
        start_time_utc=header.metadata.get("start_time_utc"),
        fps=options.fps,
        t0_ns=int(grid[0]),
        joint_names=ep.joint_names,
        wrists=ep.wrists if use_tf else [],
        state=state,
        action=action,
        ee_pose=ee_pose,
        videos=videos,
        skipped_samples={
            topic: s.skipped
            for topic, s in (
                (STATE_TOPIC, ep.state),
                (COMMAND_TOPIC, ep.command),
                (TF_TOPIC, ep.tf),
            )
            if s.skipped
        },
    )


def _codec_options(options: ExportOptions, threads: int | None) -> dict[str, str]:
    opts = {"g": str(options.gop), "crf": str(options.crf)}
    if options.vcodec == "libsvtav1":
        opts["preset"] = "12"
        if threads is not None:
            opts["svtav1-params"] = f"lp={threads}"
    elif threads is not None:
        opts["threads"] = str(threads)
    return opts


def encode_camera(
    jpegs: Sequence[bytes],
    pick: npt.NDArray[np.int64],
    options: ExportOptions,
    threads: int | None,
    source: Path,
) -> VideoShard:
    """Encode frame ``k`` = image ``pick[k]`` into an MP4 (pts ``k`` in a 1/fps time base)."""
    with priority.keep_current_thread_scheduling():  # SVT-AV1 as root: SCHED_FIFO 99
        return _encode_camera(jpegs, pick, options, threads, source)


def _encode_camera(
    jpegs: Sequence[bytes],
    pick: npt.NDArray[np.int64],
    options: ExportOptions,
    threads: int | None,
    source: Path,
) -> VideoShard:
    import av

    # SVT-AV1 prints its configuration to stderr for every encoder; errors only, unless asked
    os.environ.setdefault("SVT_LOG", "1")
    import simplejpeg

    n = int(pick.size)
    stats_at = set(lerobot_stats.sample_frame_indices(n))
    sampled: list[npt.NDArray[np.uint8]] = []
    buf = io.BytesIO()
    last_index = -1
    rgb: npt.NDArray[np.uint8] | None = None
    width = height = 0
    with av.open(buf, mode="w", format="mp4") as container:
        stream: Any = None
        for k, index in enumerate(pick.tolist()):
            if index != last_index:
                try:
                    rgb = simplejpeg.decode_jpeg(jpegs[index], colorspace="RGB")
                except ValueError as exc:
                    raise RecordingError(
                        f"{source}: camera image {index} is not JPEG: {exc}"
                    ) from exc
                last_index = index
            assert rgb is not None
            if stream is None:
                height, width = int(rgb.shape[0]), int(rgb.shape[1])
                if width % 2 or height % 2:
                    raise RecordingError(
                        f"{source}: camera images are {width}x{height}; yuv420p video needs "
                        "even sizes"
                    )
                stream = container.add_stream(
                    options.vcodec, rate=options.fps, options=_codec_options(options, threads)
                )
                stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
                stream.time_base = Fraction(1, options.fps)
            elif rgb.shape[:2] != (height, width):
                raise RecordingError(
                    f"{source}: camera image {index} is {rgb.shape[1]}x{rgb.shape[0]}, "
                    f"the first was {width}x{height}"
                )
            if k in stats_at:
                sampled.append(lerobot_stats.downsample_for_stats(rgb))
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
            frame.pts = k
            frame.time_base = Fraction(1, options.fps)
            for packet in stream.encode(frame):
                container.mux(packet)
        if stream is not None:
            for packet in stream.encode(None):
                container.mux(packet)
    return VideoShard(
        mp4=buf.getvalue(),
        width=width,
        height=height,
        frames=n,
        duration_s=n / options.fps,
        stats=lerobot_stats.image_stats(np.stack(sampled)),
    )


# ---------------------------------------------------------------------------------------------
# shards -> dataset


def _hf_feature(dtype: str, length: int | None) -> dict[str, Any]:
    value = {"dtype": dtype, "_type": "Value"}
    return value if length is None else {"feature": value, "length": length, "_type": "List"}


def _next_file(chunk: int, file: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


class _VideoFile:
    """Appends episodes' packets to one MP4 without re-encoding (an open output container)."""

    def __init__(self, path: Path) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._out: Any = av.open(str(path), mode="w", options={"movflags": "faststart"})
        self._stream: Any = None
        self.frames = 0
        self.bytes = 0

    def append(self, shard: VideoShard, fps: int) -> tuple[float, float]:
        """Append one episode's video; returns its (from, to) time in this file, s.

        Packets keep their encoding; their times are shifted by the frames already in the
        file, exactly (the MP4 time base is a multiple of the frame rate).
        """
        import av

        start = self.frames
        with av.open(io.BytesIO(shard.mp4), mode="r") as src:
            in_stream = src.streams.video[0]
            tb = in_stream.time_base
            if tb is None:
                raise RecordingError(f"{self.path}: an episode video has no time base")
            if self._stream is None:
                self._stream = self._out.add_stream_from_template(in_stream, opaque=True)
                self._stream.time_base = tb
            offset_f = Fraction(start, fps) / tb
            if offset_f.denominator != 1:
                raise RecordingError(f"video time base {tb} cannot start frame {start} exactly")
            offset = int(offset_f)
            for packet in src.demux(in_stream):
                if packet.dts is None:
                    continue
                if packet.pts is not None:
                    packet.pts += offset
                packet.dts += offset
                packet.stream = self._stream
                self._out.mux(packet)
        self.frames = start + shard.frames
        self.bytes += len(shard.mp4)
        return start / fps, self.frames / fps

    def close(self) -> None:
        if self._out is not None:
            self._out.close()
            self._out = None


@dataclasses.dataclass
class ExportResult:
    """What :func:`export` wrote."""

    out: Path
    episodes: int
    frames: int
    tasks: list[str]
    fps: int
    features: list[str]
    sources: list[str]
    left_out: list[dict[str, str]]
    skipped_samples: dict[str, dict[str, int]]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["out"] = str(self.out)
        return d


class DatasetWriter:
    """Writes shards, in episode order, as one LeRobot v3.0 dataset (see the module doc).

    ``start()`` creates a temporary directory beside ``out``; ``add(shard)`` per episode;
    ``finish()`` writes the metadata and renames the directory to ``out``; ``abort()`` (also on
    an exception inside ``with``) removes it. ``out`` must not exist or be empty, unless
    ``overwrite`` (then the old dataset is replaced only once the new one is complete).
    """

    def __init__(self, out: str | Path, fps: int, *, overwrite: bool = False) -> None:
        self.out = Path(out)
        self.fps = fps
        self.overwrite = overwrite
        if self.out.exists() and not self.out.is_dir():
            raise RecordingError(f"--out {self.out} exists and is not a directory")
        if self.out.is_dir() and any(self.out.iterdir()) and not overwrite:
            raise RecordingError(
                f"--out {self.out} is not empty: choose a new directory or pass --overwrite"
            )
        self.tmp: Path | None = None
        self._first: EpisodeShard | None = None
        self._tasks: dict[str, int] = {}
        self._episodes: list[dict[str, Any]] = []
        self._episode_stats: list[dict[str, lerobot_stats.Stats]] = []
        self._frames = 0
        self._data_writer: Any = None
        self._data_file = (0, 0)
        self._data_bytes = 0
        self._videos: dict[str, _VideoFile] = {}
        self._video_file: dict[str, tuple[int, int]] = {}
        self._features: dict[str, dict[str, Any]] = {}
        self._schema: Any = None
        self._sources: list[str] = []
        self._skipped: dict[str, dict[str, int]] = {}

    def __enter__(self) -> DatasetWriter:
        self.start()
        return self

    def __exit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is not None:
            self.abort()

    def start(self) -> None:
        self.out.parent.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.partial-", dir=self.out.parent))

    def abort(self) -> None:
        """Close what is open and remove the temporary directory; idempotent."""
        with contextlib.suppress(Exception):
            self._close_files()
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None

    # -- per episode --------------------------------------------------------------------------

    def _check_compatible(self, shard: EpisodeShard) -> None:
        first = self._first
        if first is None:
            return
        src = shard.source
        if shard.robot != first.robot:
            raise RecordingError(
                f"{src} is a {shard.robot!r} episode, {first.source} a {first.robot!r} one: "
                "one dataset holds one robot; export them separately"
            )
        if shard.joint_names != first.joint_names:
            raise RecordingError(
                f"{src} has joints {shard.joint_names}, {first.source} has {first.joint_names}"
            )
        if shard.wrists != first.wrists:
            raise RecordingError(
                f"{src} has /tf wrist frames {shard.wrists or 'none'}, {first.source} has "
                f"{first.wrists or 'none'}"
            )
        if sorted(shard.videos) != sorted(first.videos):
            raise RecordingError(
                f"{src} has cameras {sorted(shard.videos) or 'none'}, {first.source} has "
                f"{sorted(first.videos) or 'none'}: every episode of a dataset needs the same "
                "cameras"
            )
        for name, video in shard.videos.items():
            ref = first.videos[name]
            if (video.width, video.height) != (ref.width, ref.height):
                raise RecordingError(
                    f"{src}: camera {name} is {video.width}x{video.height}, "
                    f"{ref.width}x{ref.height} in {first.source}"
                )

    def _init_features(self, shard: EpisodeShard) -> None:
        import pyarrow as pa

        j = len(shard.joint_names)
        feats: dict[str, dict[str, Any]] = {
            STATE_KEY: {"dtype": "float32", "shape": [j], "names": list(shard.joint_names)},
            ACTION_KEY: {"dtype": "float32", "shape": [j], "names": list(shard.joint_names)},
        }
        fields = [
            pa.field(STATE_KEY, pa.list_(pa.float32(), j)),
            pa.field(ACTION_KEY, pa.list_(pa.float32(), j)),
        ]
        hf: dict[str, Any] = {
            STATE_KEY: _hf_feature("float32", j),
            ACTION_KEY: _hf_feature("float32", j),
        }
        if shard.ee_pose is not None:
            names = [f"{w}.{f}" for w in shard.wrists for f in EE_POSE_FIELDS]
            feats[EE_POSE_KEY] = {"dtype": "float32", "shape": [len(names)], "names": names}
            fields.append(pa.field(EE_POSE_KEY, pa.list_(pa.float32(), len(names))))
            hf[EE_POSE_KEY] = _hf_feature("float32", len(names))
        for name, video in sorted(shard.videos.items()):
            feats[IMAGE_PREFIX + name] = {
                "dtype": "video",
                "shape": [video.height, video.width, 3],
                "names": ["height", "width", "channels"],
            }
        for key, dtype, pa_type in (
            ("timestamp", "float32", pa.float32()),
            ("frame_index", "int64", pa.int64()),
            ("episode_index", "int64", pa.int64()),
            ("index", "int64", pa.int64()),
            ("task_index", "int64", pa.int64()),
        ):
            feats[key] = {"dtype": dtype, "shape": [1], "names": None}
            fields.append(pa.field(key, pa_type))
            hf[key] = _hf_feature(dtype, None)
        meta = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}
        self._schema = pa.schema(fields, metadata=meta)
        self._features = feats

    def add(self, shard: EpisodeShard) -> None:
        """Append one episode (the next episode index)."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        assert self.tmp is not None, "start() first"
        if shard.fps != self.fps:
            raise RecordingError(f"{shard.source} was resampled at {shard.fps} fps, not {self.fps}")
        self._check_compatible(shard)
        if self._first is None:
            self._first = shard
            self._init_features(shard)
        ep_index = len(self._episodes)
        n = shard.length
        task_index = self._tasks.setdefault(shard.task, len(self._tasks))
        columns: dict[str, Any] = {
            STATE_KEY: shard.state,
            ACTION_KEY: shard.action,
        }
        if shard.ee_pose is not None:
            columns[EE_POSE_KEY] = shard.ee_pose
        columns["timestamp"] = (np.arange(n, dtype=np.float64) / self.fps).astype(np.float32)
        columns["frame_index"] = np.arange(n, dtype=np.int64)
        columns["episode_index"] = np.full(n, ep_index, dtype=np.int64)
        columns["index"] = np.arange(self._frames, self._frames + n, dtype=np.int64)
        columns["task_index"] = np.full(n, task_index, dtype=np.int64)
        arrays = []
        for f in self._schema:
            values = columns[f.name]
            if values.ndim == 2:
                flat = pa.array(values.reshape(-1), type=pa.float32())
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, values.shape[1]))
            else:
                arrays.append(pa.array(values, type=f.type))
        table = pa.Table.from_arrays(arrays, schema=self._schema)
        stats = {key: lerobot_stats.feature_stats(v) for key, v in columns.items()}
        for name, video in shard.videos.items():
            stats[IMAGE_PREFIX + name] = video.stats

        if self._data_writer is not None and (
            (self._data_bytes + table.nbytes) / 2**20 >= DATA_FILES_SIZE_IN_MB
        ):
            self._data_writer.close()
            self._data_writer = None
            self._data_file = _next_file(*self._data_file)
            self._data_bytes = 0
        if self._data_writer is None:
            chunk, file = self._data_file
            path = self.tmp / DATA_PATH.format(chunk_index=chunk, file_index=file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(
                str(path), self._schema, compression="snappy", use_dictionary=True
            )
        self._data_writer.write_table(table)
        self._data_bytes += table.nbytes

        row: dict[str, Any] = {
            "episode_index": ep_index,
            "tasks": [shard.task],
            "length": n,
            "data/chunk_index": self._data_file[0],
            "data/file_index": self._data_file[1],
            "dataset_from_index": self._frames,
            "dataset_to_index": self._frames + n,
        }
        for name in sorted(shard.videos):
            key = IMAGE_PREFIX + name
            video = shard.videos[name]
            vf = self._videos.get(key)
            if vf is not None and (vf.bytes + len(video.mp4)) / 2**20 >= VIDEO_FILES_SIZE_IN_MB:
                vf.close()
                self._video_file[key] = _next_file(*self._video_file[key])
                vf = None
            if vf is None:
                chunk, file = self._video_file.setdefault(key, (0, 0))
                vf = self._videos[key] = _VideoFile(
                    self.tmp / VIDEO_PATH.format(video_key=key, chunk_index=chunk, file_index=file)
                )
            start, end = vf.append(video, self.fps)
            row[f"videos/{key}/chunk_index"] = self._video_file[key][0]
            row[f"videos/{key}/file_index"] = self._video_file[key][1]
            row[f"videos/{key}/from_timestamp"] = start
            row[f"videos/{key}/to_timestamp"] = end
        row["mirrorlimb/source"] = Path(shard.source).name
        row["mirrorlimb/start_time_utc"] = shard.start_time_utc
        row["mirrorlimb/success"] = shard.success
        row["mirrorlimb/outcome"] = None if shard.outcome is None else json.dumps(shard.outcome)
        for feature, fstats in stats.items():
            for stat, value in lerobot_stats.to_json({feature: fstats})[feature].items():
                row[f"stats/{feature}/{stat}"] = value
        row["meta/episodes/chunk_index"] = 0
        row["meta/episodes/file_index"] = 0
        self._episodes.append(row)
        self._episode_stats.append(stats)
        self._frames += n
        self._sources.append(shard.source)
        if shard.skipped_samples:
            self._skipped[shard.source] = dict(shard.skipped_samples)

    # -- the end ------------------------------------------------------------------------------

    def _close_files(self) -> None:
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for vf in self._videos.values():
            vf.close()

    def finish(self, left_out: Sequence[Mapping[str, str]] = ()) -> ExportResult:
        """Write the metadata and move the dataset into place."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        assert self.tmp is not None, "start() first"
        first = self._first
        if first is None:
            raise RecordingError("no episodes to export")
        self._close_files()
        tmp = self.tmp
        # episodes
        episodes = pa.Table.from_pylist(self._episodes)
        episodes = episodes.set_column(
            episodes.schema.get_field_index("mirrorlimb/success"),
            "mirrorlimb/success",
            pa.array([r["mirrorlimb/success"] for r in self._episodes], type=pa.bool_()),
        )
        for col in ("mirrorlimb/outcome", "mirrorlimb/start_time_utc"):
            episodes = episodes.set_column(
                episodes.schema.get_field_index(col),
                col,
                pa.array([r[col] for r in self._episodes], type=pa.string()),
            )
        path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episodes, str(path), compression="snappy", use_dictionary=True)
        # tasks: LeRobot reads it with pandas, the task text being the frame's index
        write_tasks_parquet(tmp / TASKS_PATH, list(self._tasks))
        # stats
        stats = lerobot_stats.aggregate(self._episode_stats)
        (tmp / STATS_PATH).write_text(json.dumps(lerobot_stats.to_json(stats), indent=4))
        # info
        features = json.loads(json.dumps(self._features))
        for key in features:
            if features[key]["dtype"] == "video":
                features[key]["info"] = probe_video(
                    tmp / VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
                )
        n_eps = len(self._episodes)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": first.robot,
            "total_episodes": n_eps,
            "total_frames": self._frames,
            "total_tasks": len(self._tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILES_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{n_eps}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if first.videos else None,
            "features": features,
        }
        (tmp / INFO_PATH).write_text(json.dumps(info, indent=4))
        self._move_into_place()
        return ExportResult(
            out=self.out,
            episodes=n_eps,
            frames=self._frames,
            tasks=list(self._tasks),
            fps=self.fps,
            features=list(features),
            sources=list(self._sources),
            left_out=[dict(x) for x in left_out],
            skipped_samples=dict(self._skipped),
        )

    def _move_into_place(self) -> None:
        assert self.tmp is not None
        old: Path | None = None
        if self.out.exists():
            if any(self.out.iterdir()):
                if not self.overwrite:
                    raise RecordingError(f"--out {self.out} was filled while exporting")
                old = self.out.with_name(f".{self.out.name}.old-{os.getpid()}")
                self.out.rename(old)
            else:
                self.out.rmdir()
        self.tmp.rename(self.out)
        self.tmp = None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def write_tasks_parquet(path: Path, tasks: Sequence[str]) -> None:
    """``meta/tasks.parquet`` as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``:
    a ``task_index`` column and the task text as the (pandas) index column, so that
    ``pandas.read_parquet`` gives a frame indexed by task text, which is what LeRobot reads."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    index_col = "__index_level_0__"
    pandas_meta = {
        "index_columns": [index_col],
        "column_indexes": [
            {
                "name": None,
                "field_name": None,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": {"encoding": "UTF-8"},
            }
        ],
        "columns": [
            {
                "name": "task_index",
                "field_name": "task_index",
                "pandas_type": "int64",
                "numpy_type": "int64",
                "metadata": None,
            },
            {
                "name": None,
                "field_name": index_col,
                "pandas_type": "unicode",
                "numpy_type": "object",
                "metadata": None,
            },
        ],
        "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.3",
    }
    schema = pa.schema(
        [pa.field("task_index", pa.int64()), pa.field(index_col, pa.string())],
        metadata={b"pandas": json.dumps(pandas_meta).encode()},
    )
    table = pa.Table.from_arrays(
        [pa.array(range(len(tasks)), type=pa.int64()), pa.array(list(tasks), type=pa.string())],
        schema=schema,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, str(path))


def probe_video(path: Path) -> dict[str, Any]:
    """The ``info`` LeRobot keeps per video feature, read from the file itself."""
    import av

    with av.open(str(path)) as f:
        s = f.streams.video[0]
        pix_fmt = s.codec_context.pix_fmt or s.format.name
        info: dict[str, Any] = {
            "video.height": s.height,
            "video.width": s.width,
            "video.codec": s.codec_context.codec.canonical_name,
            "video.pix_fmt": pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(s.base_rate) if s.base_rate else None,
            "video.channels": 3,
            "has_audio": bool(f.streams.audio),
        }
    return info


# ---------------------------------------------------------------------------------------------
# orchestration


def episode_paths(inputs: Sequence[str | Path]) -> list[Path]:
    """Files given, and the ``*.mcap`` files of directories given (sorted by name)."""
    out: list[Path] = []
    for item in inputs:
        p = Path(item)
        if p.is_dir():
            found = sorted(p.glob("*.mcap"))
            if not found:
                raise RecordingError(f"{p} holds no .mcap episodes")
            out.extend(found)
        elif p.exists():
            out.append(p)
        else:
            raise RecordingError(f"{p} does not exist")
    seen: set[Path] = set()
    unique = []
    for p in out:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(p)
    if not unique:
        raise RecordingError("no episodes given")
    return unique


def default_workers() -> int:
    """min(4, CPUs this process may use)."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(4, cpus))


def _convert_in_worker(path: str, options: ExportOptions) -> EpisodeShard:
    return convert_episode(path, options)


def _iter_local(
    paths: Sequence[Path], options: ExportOptions, workers: int
) -> Generator[EpisodeShard, None, None]:
    if workers <= 1 or len(paths) == 1:
        for p in paths:
            yield convert_episode(p, options)
        return
    ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold threads
    with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(_convert_in_worker, str(p), options) for p in paths]
        try:
            for fut in futures:
                yield fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def _iter_ray(
    paths: Sequence[Path], options: ExportOptions, address: str | None
) -> Generator[EpisodeShard, None, None]:
    from mirrorlimb.episodes import lerobot_ray

    yield from lerobot_ray.convert_all(paths, options, address)


def export(
    inputs: Sequence[str | Path],
    out: str | Path,
    options: ExportOptions | None = None,
    *,
    workers: int | None = None,
    ray_address: str | None = None,
    use_ray: bool = False,
    overwrite: bool = False,
    progress: Callable[[int, int, EpisodeShard], None] | None = None,
) -> ExportResult:
    """Export episodes (files or directories of ``*.mcap``) to one dataset in ``out``.

    Every file is checked first (complete MCAP, MirrorLimb metadata, one robot, task text);
    ``only_success`` keeps the episodes whose outcome says ``success: true``. Then each
    episode is converted in a worker (``workers`` processes, default :func:`default_workers`;
    1 = in this process; or Ray tasks with ``use_ray``, on ``ray_address`` or a local Ray) and
    the shards are written in input order. Raises RecordingError naming the bad file; nothing
    is left in ``out`` then.
    """
    opts = options or ExportOptions()
    paths = episode_paths(inputs)
    headers = [read_header(p) for p in paths]
    robots = {h.robot for h in headers}
    if len(robots) > 1:
        by_robot = {r: next(str(h.path) for h in headers if h.robot == r) for r in sorted(robots)}
        raise RecordingError(
            "episodes of different robots: "
            + ", ".join(f"{r} ({p})" for r, p in by_robot.items())
            + "; one dataset holds one robot"
        )
    for h in headers:
        if h.cameras != headers[0].cameras:
            raise RecordingError(
                f"{h.path} has cameras {h.cameras or 'none'}, {headers[0].path} has "
                f"{headers[0].cameras or 'none'}: every episode of a dataset needs the same cameras"
            )
    left_out: list[dict[str, str]] = []
    keep: list[Path] = []
    for h in headers:
        if opts.only_success and h.success is not True:
            why = "no outcome recorded" if h.success is None else "outcome: not a success"
            left_out.append({"file": str(h.path), "reason": why})
        else:
            resolve_task(h, opts.task)  # an episode left out needs no task text
            keep.append(h.path)
    if not keep:
        raise RecordingError(
            f"none of the {len(paths)} episodes is a recorded success (--only-success)"
        )
    writer = DatasetWriter(out, opts.fps, overwrite=overwrite)
    n_workers = default_workers() if workers is None else max(1, workers)
    if opts.encoder_threads is None and (use_ray or (n_workers > 1 and len(keep) > 1)):
        # the workers (or Ray tasks) are the parallelism; one encoder thread each keeps them fair
        opts = dataclasses.replace(opts, encoder_threads=1)
    shards = _iter_ray(keep, opts, ray_address) if use_ray else _iter_local(keep, opts, n_workers)
    with writer, contextlib.closing(shards):
        for i, shard in enumerate(shards):
            writer.add(shard)
            if progress is not None:
                progress(i + 1, len(keep), shard)
        return writer.finish(left_out)


__all__ = [
    "CODEBASE_VERSION",
    "DatasetWriter",
    "EpisodeHeader",
    "EpisodeShard",
    "ExportOptions",
    "ExportResult",
    "convert_episode",
    "default_workers",
    "episode_paths",
    "export",
    "frame_grid",
    "newest_at_or_before",
    "probe_video",
    "read_header",
    "resolve_task",
    "write_tasks_parquet",
]
