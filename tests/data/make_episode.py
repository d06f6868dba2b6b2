"""Record the short episode under tests/data/ that CI replays with --check.

Run after any change that changes what the pipeline commands (teleop, gate, IK, retarget,
config defaults): `python tests/data/make_episode.py`. It runs the real daemon on loopback with
the synthetic operator of tests/test_episode.py (controllers on both arms, then the right hand
over UDP) and replaces tests/data/*.mcap with the new recording.
"""

from __future__ import annotations

import asyncio
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from mirrorlimb.robots import load_robot  # noqa: E402
from test_episode import record_session  # noqa: E402


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        path = asyncio.run(record_session(load_robot("g1_dex"), Path(tmp)))
        for old in HERE.glob("*.mcap"):
            old.unlink()
        target = HERE / "demo_episode.mcap"
        target.write_bytes(path.read_bytes())
    print(f"wrote {target} ({target.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
