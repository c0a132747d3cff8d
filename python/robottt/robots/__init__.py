"""Real robots: the bimanual YAM bridge over portal (docs/robots.md).

- :mod:`robottt.robots.yam`: the bridge (``python -m robottt.robots.yam --config FILE``): reads
  both I2RT follower arms and the cameras, asks the policy (in process or ``robottt-serve``),
  and commands the arms at 30 Hz through the safety layer;
- :mod:`robottt.robots.safety`: the safety layer, pure functions (I2RT's joint limits, speed and
  tracking-error limits);
- :mod:`robottt.robots.follower`: a follower arm's portal client with per-call deadlines;
- :mod:`robottt.robots.cameras`: OpenCV, image-file and simulated camera sources;
- :mod:`robottt.robots.sim_follower`: the MuJoCo station served as two I2RT followers, for tests.

Units everywhere: joints in radians, the gripper normalized, 0 closed … 1 open (as i2rt and the
station). Errors: :class:`~robottt.robots.errors.BridgeError` and its subclasses.
"""

from robottt.robots.errors import (
    BridgeError,
    CameraError,
    ConfigError,
    FollowerDown,
    FollowerError,
    FollowerTimeout,
    PolicyError,
    ReadingError,
)

__all__ = [
    "BridgeError",
    "CameraError",
    "ConfigError",
    "FollowerDown",
    "FollowerError",
    "FollowerTimeout",
    "PolicyError",
    "ReadingError",
]
