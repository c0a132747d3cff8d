"""The exception tree of :mod:`robottt.robots`: every error the bridge raises is a
:class:`BridgeError`, and its message names the problem (the key, the follower, the camera)."""

from __future__ import annotations


class BridgeError(RuntimeError):
    """Base class of the robot bridge's errors."""


class ConfigError(BridgeError, ValueError):
    """A bridge config file or value is wrong (the message names the key)."""


class FollowerError(BridgeError):
    """A follower arm answered wrongly or not at all."""


class FollowerTimeout(FollowerError):
    """A follower did not answer within its deadline (or a call to it is still in flight)."""


class FollowerDown(FollowerError):
    """The connection to a follower is lost."""


class ReadingError(FollowerError):
    """A follower's reading is malformed (wrong shape, not finite) or outside the joint limits."""


class CameraError(BridgeError):
    """A camera gave no frame, a bad frame, or could not be opened."""


class PolicyError(BridgeError):
    """The policy could not be built or loaded (the message says how to get it)."""
