"""Atomic file writes: readers see the old file or the new one, never a partial write."""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as JSON to ``path`` via a temp file in the same directory and a rename.

    Readers see the old file or the new one, never a partial write.
    """
    # one dumps and one write: json.dump would write many small pieces under the GIL
    write_bytes_atomic(path, json.dumps(obj, separators=(",", ":")).encode())


def write_bytes_atomic(path: str | Path, data: bytes, mode: int | None = None) -> None:
    """Write ``data`` to ``path`` via a temp file in the same directory and a rename; with
    ``mode`` the file has that mode from its creation on (never wider, e.g. a private key)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        if mode is not None:
            os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def rewrite_bytes_atomic(path: Path, data: bytes) -> None:
    """:func:`write_bytes_atomic` for a file one writer rewrites many times a second (the
    latest-frame files): the temp file's name is fixed per process (``.<name>.<pid>.tmp``),
    so there is no random name to make and no directory to check; four system calls."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    except FileNotFoundError:  # the first write, or the directory was removed
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    try:
        with os.fdopen(fd, "wb", buffering=0) as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
