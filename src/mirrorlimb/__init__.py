"""MirrorLimb: XR-headset teleoperation of robot arms with dexterous hands."""

from importlib.metadata import PackageNotFoundError, version

from mirrorlimb.errors import (
    ConfigError,
    MirrorlimbError,
    ProtocolError,
    RecordingError,
    RobotError,
)

try:
    __version__ = version("mirrorlimb")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0+unknown"

__all__ = [
    "ConfigError",
    "MirrorlimbError",
    "ProtocolError",
    "RecordingError",
    "RobotError",
    "__version__",
]
