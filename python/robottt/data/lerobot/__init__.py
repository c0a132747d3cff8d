"""LeRobot v3.0 datasets in and out (docs/lerobot.md), with pyarrow and PyAV only.

- :func:`load_lerobot`: a dataset directory → :class:`robottt.data.Episode` s, at the
  training resolution, in the policy's units (a :class:`Mapping` says the dataset's);
  the trainer reads it as ``--data lerobot:PATH``.
- :func:`export_episodes`: episodes (the MCAP logs of the station and the daemon) → a
  dataset LeRobot's own tools open.
- ``python -m robottt.data.lerobot info PATH | export LOGS... --out PATH``.
"""

from robottt.data.lerobot.layout import CODEBASE_VERSION, DatasetInfo, LeRobotFormatError, read_info
from robottt.data.lerobot.mapping import Mapping
from robottt.data.lerobot.read import load_lerobot
from robottt.data.lerobot.write import export_episodes

__all__ = [
    "CODEBASE_VERSION",
    "DatasetInfo",
    "LeRobotFormatError",
    "Mapping",
    "export_episodes",
    "load_lerobot",
    "read_info",
]
