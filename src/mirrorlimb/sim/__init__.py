"""MuJoCo, and only here: the MJCF scene builder, the simulation, cameras, the viewer and the
headless-GL set-up."""

from mirrorlimb.sim import gl as _gl  # noqa: F401  (sets MUJOCO_GL before any mujoco import)
