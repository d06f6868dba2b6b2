"""LeRobot's own loader reads an export (tests/lerobot_loader_checks.py), in a process of its own.

torch and torchcodec (LeRobot's video decoder, on the system's FFmpeg) share the test process
badly with what the rest of the suite has loaded by then (PyAV's own FFmpeg, MuJoCo's EGL,
numba's LLVM): importing them late in a full run crashed the interpreter in CI. A fresh
interpreter that loads only the export and LeRobot is also what a user's training job is.
Skipped on a developer machine without lerobot, required in CI (``MIRRORLIMB_REQUIRE_ALL=1``).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from support import require

HERE = Path(__file__).resolve().parent


@pytest.mark.slow
def test_lerobot_loader_reads_exports_in_its_own_process() -> None:
    require(
        importlib.util.find_spec("lerobot") is not None,
        "lerobot not installed (scripts/setup --test installs it)",
    )
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-o",
         "addopts=", str(HERE / "lerobot_loader_checks.py")],
        cwd=HERE.parent, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
    assert "4 passed" in out.stdout and "skipped" not in out.stdout, out.stdout[-2000:]
