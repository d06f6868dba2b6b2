"""Robot definitions (data), one folder per robot: robot.toml + an MJCF scene fragment.

Installed with the package as ``mirrorlimb.robot_data`` (see pyproject.toml); this file only
makes the folder importable for ``importlib.resources``. More folders can be added with
``MIRRORLIMB_ROBOT_PATH``.
"""
