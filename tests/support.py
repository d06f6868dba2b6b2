"""Shared test helpers (import as `from support import require`).

``require(tool, why)`` skips a test when an external tool is missing on a developer's machine,
but fails it when ``MIRRORLIMB_REQUIRE_ALL=1`` (set by .ci/run): in CI nothing may skip.
"""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path
from typing import IO, Any

import pytest

REQUIRE_ALL = os.environ.get("MIRRORLIMB_REQUIRE_ALL") == "1"


def require(condition: bool, why: str) -> None:
    """Skip (developer machine) or fail (CI) unless ``condition`` holds."""
    if condition:
        return
    if REQUIRE_ALL:
        pytest.fail(f"required in CI: {why}")
    pytest.skip(why)


def require_executable(name: str) -> str:
    """Path of executable ``name``; skip or fail (see :func:`require`) when it is missing."""
    path = shutil.which(name)
    require(path is not None, f"{name} not found on PATH")
    assert path is not None
    return path


def loopback_overrides(record_dir: str | os.PathLike[str], **extra: Any) -> dict[str, Any]:
    """Config overrides for a daemon on 127.0.0.1 with OS-chosen ports (tests never bind
    other addresses), recording into ``record_dir``; ``extra`` adds dotted overrides."""
    return {
        "server.host": "127.0.0.1",
        "server.port": 0,
        "udp.host": "127.0.0.1",
        "udp.port": 0,
        "record.dir": str(record_dir),
        **extra,
    }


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
