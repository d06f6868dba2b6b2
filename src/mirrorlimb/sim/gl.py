"""Headless OpenGL for offscreen rendering (cameras, doctor): the one place that chooses it.

MuJoCo picks its GL backend when it is first imported. Without a display and with MUJOCO_GL
unset that must be EGL (Mesa's llvmpipe on machines without a GPU): GLFW aborts without a
display. Every module of this package that imports mujoco imports this module first; an
explicit MUJOCO_GL is always respected.
"""

from __future__ import annotations

import os

if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl"


def ensure_headless_gl() -> None:
    """Select EGL for offscreen rendering when there is no display and MUJOCO_GL is unset.

    Covers a mujoco imported before this module (by a caller outside the package): it then chose
    GLFW, whose context is swapped for EGL's here.
    """
    if os.environ.get("DISPLAY") or os.environ.get("MUJOCO_GL", "egl") != "egl":
        return
    from mujoco.rendering.classic import gl_context

    current = getattr(gl_context, "GLContext", None)
    if current is not None and "egl" not in getattr(current, "__module__", ""):
        from mujoco.egl import GLContext

        gl_context.GLContext = GLContext
