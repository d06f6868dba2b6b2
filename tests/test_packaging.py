"""A wheel built from the repository installs in a fresh venv and carries the robots."""

from __future__ import annotations

import subprocess
import sys
import venv
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_installs_and_lists_robots(tmp_path: Path) -> None:
    dist = tmp_path / "dist"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q",
         "-w", str(dist), str(ROOT)],
        check=True, capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    (wheel,) = dist.glob("mirrorlimb-*.whl")
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True, system_site_packages=False)
    py = env_dir / "bin" / "python"
    site = subprocess.run(
        [sys.executable, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    subprocess.run(
        [str(py), "-m", "pip", "install", "-q", "--no-deps", "--no-index", str(wheel)],
        check=True, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    # The dependencies come from this environment's site-packages, added after the wheel's own
    # (its .pth files run too: pinocchio's cmeel prefix; the editable checkout's finder comes
    # after the path search, so the wheel's mirrorlimb wins, which the child asserts).
    Path(purelib, "zz_host_site.pth").write_text(f"import site; site.addsitedir({site!r})\n")
    env = {"PATH": "/usr/bin:/bin", "MIRRORLIMB_ROBOT_PATH": ""}
    out = subprocess.run(
        [str(py), "-c",
         "import sys, mirrorlimb, mirrorlimb.robot_data as d; from pathlib import Path;"
         f"venv = Path({str(env_dir)!r});"
         "assert venv in Path(mirrorlimb.__file__).parents, mirrorlimb.__file__;"
         "assert venv in Path(d.__file__).parents, d.__file__;"
         "from mirrorlimb.cli import main; sys.exit(main(['robots']))"],
        capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "g1_dex" in out.stdout and "panda" in out.stdout
