"""transport.local_daemon: the access file `mirrorlimb pair` finds the running daemon by."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from mirrorlimb.errors import MirrorlimbError
from mirrorlimb.transport import local_daemon
from mirrorlimb.transport.local_daemon import DaemonAccess

FP = "AB:" * 31 + "AB"


def dead_pid() -> int:
    proc = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    return int(proc.stdout)


def test_the_access_file_is_private_and_found(tmp_path: Path) -> None:
    access = DaemonAccess(port=8443, token="T", pid=os.getpid(), fingerprint_sha256=FP)
    path = local_daemon.write_access(access, tmp_path)
    assert path == tmp_path / "run" / "daemon-8443.json"
    assert path.stat().st_mode & 0o777 == 0o600
    assert local_daemon.find_access(None, tmp_path) == access
    assert local_daemon.find_access(8443, tmp_path) == access
    with pytest.raises(MirrorlimbError, match="no running daemon on port 9443"):
        local_daemon.find_access(9443, tmp_path)
    local_daemon.remove_access(path)
    local_daemon.remove_access(path)
    with pytest.raises(MirrorlimbError, match="no running daemon found"):
        local_daemon.find_access(None, tmp_path)


def test_files_of_gone_daemons_are_ignored_and_several_need_a_port(tmp_path: Path) -> None:
    gone = DaemonAccess(port=8443, token="old", pid=dead_pid(), fingerprint_sha256=FP)
    local_daemon.write_access(gone, tmp_path)
    with pytest.raises(MirrorlimbError, match="no running daemon found"):
        local_daemon.find_access(None, tmp_path)
    live = [
        DaemonAccess(port=p, token=f"T{p}", pid=os.getpid(), fingerprint_sha256=FP)
        for p in (8444, 8445)
    ]
    for a in live:
        local_daemon.write_access(a, tmp_path)
    with pytest.raises(MirrorlimbError, match="8444, 8445"):
        local_daemon.find_access(None, tmp_path)
    assert local_daemon.find_access(8445, tmp_path).token == "T8445"
    (tmp_path / "run" / "daemon-8446.json").write_text("{not json")
    assert local_daemon.find_access(8444, tmp_path).token == "T8444"
