"""MuJoCo's passive viewer on the live simulation (``serve --viewer``), where there is a display.

The viewer draws the simulated world and, as small spheres, each arm's wrist target (green
while engaged, orange while not). Opening it never fails the daemon: without a display, or if
MuJoCo cannot open a window, it says why and the daemon runs headless.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterable
from typing import Any, TextIO

import mujoco
import numpy as np
from numpy.typing import NDArray

from mirrorlimb.sim.simulation import Sim

_ENGAGED_RGBA = np.array([0.1, 0.9, 0.1, 0.6])
_RELEASED_RGBA = np.array([0.9, 0.6, 0.1, 0.6])
_TARGET_SIZE = np.array([0.02, 0.0, 0.0])


class Viewer:
    """A passive viewer on ``sim``'s model and data; every method is a no-op when closed."""

    def __init__(self) -> None:
        self._handle: Any = None

    @property
    def is_open(self) -> bool:
        return self._handle is not None

    def open(self, sim: Sim, out: TextIO) -> bool:
        """Open the window; on failure print why to ``out`` and stay closed. True when open."""
        if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
            print("--viewer: no display here (DISPLAY is not set); running headless",
                  file=out, flush=True)  # fmt: skip
            return False
        try:
            import mujoco.viewer

            self._handle = mujoco.viewer.launch_passive(sim.model, sim.data)
        except Exception as exc:
            print(f"--viewer: cannot open MuJoCo's viewer ({exc}); running headless",
                  file=out, flush=True)  # fmt: skip
            self._handle = None
        return self._handle is not None

    def sync(self, targets: Iterable[tuple[NDArray[np.float64], bool]]) -> None:
        """Redraw; ``targets`` are (wrist target position (3,) m, engaged) per arm."""
        v = self._handle
        if v is None or not v.is_running():
            return
        with v.lock():
            scn = v.user_scn
            scn.ngeom = 0
            for pos, engaged in targets:
                if scn.ngeom >= scn.maxgeom:
                    break
                mujoco.mjv_initGeom(
                    scn.geoms[scn.ngeom],
                    mujoco.mjtGeom.mjGEOM_SPHERE,
                    _TARGET_SIZE,
                    pos,
                    np.eye(3).ravel(),
                    _ENGAGED_RGBA if engaged else _RELEASED_RGBA,
                )
                scn.ngeom += 1
        v.sync()

    def close(self) -> None:
        """Close the window (idempotent)."""
        v, self._handle = self._handle, None
        if v is not None:
            with contextlib.suppress(Exception):
                v.close()
