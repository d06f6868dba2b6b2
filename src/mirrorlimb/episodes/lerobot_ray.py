"""Per-episode export conversion as Ray tasks (``mirrorlimb export --ray [ADDRESS]``).

Optional: needs the ``[ray]`` extra. Each task gets the episode file's bytes through Ray's
object store (so workers on other machines need no shared filesystem), converts it with
:func:`mirrorlimb.episodes.lerobot.convert_episode` in a temporary directory of its own and
returns the :class:`~mirrorlimb.episodes.lerobot.EpisodeShard`. The driver keeps a bounded number
of tasks in flight and yields the shards in input order.
"""

from __future__ import annotations

import tempfile
from collections import deque
from collections.abc import Generator, Sequence
from pathlib import Path
from typing import Any

from mirrorlimb.episodes.lerobot import EpisodeShard, ExportOptions, convert_episode
from mirrorlimb.errors import MirrorlimbError, RecordingError


def _convert_bytes(source: str, data: bytes, options: ExportOptions) -> EpisodeShard:
    """Runs in a Ray worker: ``data`` is the episode file ``source`` (a driver-side path)."""
    with tempfile.TemporaryDirectory(prefix="mirrorlimb-export-") as tmp:
        path = Path(tmp) / Path(source).name
        path.write_bytes(data)
        try:
            shard = convert_episode(path, options)
        except MirrorlimbError as exc:  # name the driver's file, not this copy
            raise type(exc)(str(exc).replace(str(path), source)) from None
    shard.source = source
    return shard


def convert_all(
    paths: Sequence[Path], options: ExportOptions, address: str | None = None
) -> Generator[EpisodeShard, None, None]:
    """Convert ``paths`` as Ray tasks; yields shards in order.

    Connects to the Ray cluster at ``address`` (or ``RAY_ADDRESS``), or starts a local Ray when
    neither is given, unless Ray is already initialised in this process (then it is used as is
    and left running).
    """
    try:
        import ray
    except ImportError as exc:
        raise MirrorlimbError(
            "--ray needs Ray: pip install 'mirrorlimb[ray]' (or leave --ray out to use "
            "worker processes)"
        ) from exc
    started = False
    if not ray.is_initialized():
        try:
            ray.init(address=address or None, include_dashboard=False, log_to_driver=False)
        except Exception as exc:  # ConnectionError, RuntimeError, ...: Ray's own types vary
            where = address or "a local Ray"
            raise MirrorlimbError(f"cannot start or reach {where}: {exc}") from exc
        started = True
    remote: Any = ray.remote(num_cpus=1, max_retries=0)(_convert_bytes)
    window = max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
    pending: deque[tuple[Path, Any]] = deque()
    todo = deque(paths)
    try:
        while todo or pending:
            while todo and len(pending) < window:
                p = todo.popleft()
                pending.append((p, remote.remote(str(p), p.read_bytes(), options)))
            path, ref = pending.popleft()
            try:
                shard: EpisodeShard = ray.get(ref)
            except ray.exceptions.RayTaskError as exc:
                cause = exc.cause
                if isinstance(cause, MirrorlimbError):
                    raise cause from None
                raise RecordingError(f"{path}: the Ray task failed: {cause!r}") from exc
            yield shard
    finally:
        for _, ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


__all__ = ["convert_all"]
