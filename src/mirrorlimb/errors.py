"""One exception root, one subclass per boundary.

Every message names the bad value and what would have been valid.
"""


class MirrorlimbError(Exception):
    """Root of every error MirrorLimb raises on purpose."""


class ConfigError(MirrorlimbError):
    """A configuration file, field or command-line value is invalid."""


class ProtocolError(MirrorlimbError):
    """A payload from the wire (JSON frame or UDP packet) is malformed.

    ``reason`` is a short, stable key used for drop counters (e.g. ``"nan"``,
    ``"bad_length"``); the message is for humans.
    """

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class RobotError(MirrorlimbError):
    """A robot definition cannot be found, loaded or built."""


class RecordingError(MirrorlimbError):
    """An episode cannot be written or read."""


class StateError(MirrorlimbError):
    """An action the daemon refuses in its current state (e.g. a scene reset while an arm is
    engaged); the HTTP API answers 409 with the message."""
