"""Type stubs of the native module ``robottt._engine`` (crates/py-robottt), checked
against the built module by ``mypy.stubtest`` in ``make lint``."""

from os import PathLike
from typing import Any, Dict, List, Optional, TypedDict, Union

import numpy as np
import numpy.typing as npt
from typing_extensions import final

__all__ = [
    "__version__",
    "EngineError",
    "CheckpointError",
    "ObservationError",
    "StateError",
    "EpisodeLogError",
    "NotAnEpisodeLogError",
    "UnsupportedLogVersionError",
    "CorruptLogError",
    "LogLimitError",
    "LogInputError",
    "LogIoError",
    "WriterClosedError",
    "Policy",
    "Episode",
    "EpisodeLogWriter",
    "read_episode_raw",
    "recover_episode",
    "wire_format",
]

__version__: str

class EngineError(Exception):
    """Base class of every error raised by the RoboTTT engine."""

class CheckpointError(EngineError):
    """A checkpoint cannot be read, has an unknown format version, or does not match its config."""

class ObservationError(EngineError):
    """An observation field has the wrong dtype or shape, or non-finite values."""

class StateError(EngineError):
    """A state snapshot does not fit this policy or is corrupt."""

class EpisodeLogError(EngineError):
    """An episode log could not be written or read."""

class NotAnEpisodeLogError(EpisodeLogError):
    """The file is not a RoboTTT episode log."""

class UnsupportedLogVersionError(EpisodeLogError):
    """The log's format_version is not supported."""

class CorruptLogError(EpisodeLogError):
    """The log is damaged (beyond a clean truncation)."""

class LogLimitError(EpisodeLogError):
    """A length in the log is over its bound."""

class LogInputError(EpisodeLogError):
    """A step does not match the episode metadata."""

class LogIoError(EpisodeLogError):
    """The file system refused a read or write."""

class WriterClosedError(EpisodeLogError):
    """The episode writer was already finished."""

_Path = Union[str, PathLike[str]]

class _Observation(TypedDict, total=False):
    images: npt.NDArray[np.uint8]  # [n_cams, H, W, 3], required
    state: npt.ArrayLike  # float32 [state_dim], physical units; required by step()
    instruction: str  # required
    is_first: bool
    noise: Optional[npt.ArrayLike]  # float32 [horizon, action_dim], normalized units

@final
class Episode:
    """One episode's temporal state for ``Policy.step_batch`` (``Policy.new_episode``)."""

    @property
    def context_len(self) -> int:
        """Steps since the episode's last reset."""
    def set_seed(self, seed: int) -> None:
        """Reseed the episode's noise generator (used when an observation has no "noise")."""

@final
class Policy:
    """A loaded RoboTTT policy (Rust engine); mirrors ``robottt.model.RoboTTTPolicy``."""

    @staticmethod
    def load(path: str) -> "Policy":
        """Load ``model.safetensors``; raises CheckpointError listing every problem."""
    def reset(self) -> None:
        """Forget the episode: fast weights back to W0, empty history."""
    def set_seed(self, seed: int) -> None:
        """Reseed the noise generator used when an observation has no "noise"."""
    def step(self, obs: _Observation) -> npt.NDArray[np.float32]:
        """One control step; returns the action chunk [horizon, action_dim] (physical units).
        Raises ObservationError for a wrong-shaped or non-finite input (the state is unchanged)."""
    def new_episode(self, seed: int = 0) -> Episode:
        """A new episode for ``step_batch`` (W0, step 0), its noise seeded with ``seed``."""
    def reset_episode(self, episode: Episode) -> None:
        """Forget an episode of ``step_batch`` (as ``reset`` the policy's own)."""
    def step_batch(
        self, episodes: List[Episode], observations: List[_Observation]
    ) -> npt.NDArray[np.float32]:
        """One control step of independent episodes at once; returns the chunks [B, H, A],
        each what ``step`` would give that episode alone. Raises ObservationError naming the
        observation at fault (then no episode advances)."""
    def observe_context(self, obs: _Observation, episode: Optional[Episode] = None) -> None:
        """A context-only step ("images", "instruction", optional "is_first"): one evaluation
        at tau = 0; the temporal state advances, no action. With ``episode``, that episode
        of ``step_batch`` takes the step instead of the policy's own."""
    def state(self) -> bytes:
        """Snapshot of the temporal state (fast weights, step counter, image history)."""
    def restore(self, snapshot: bytes) -> None:
        """Restore a ``state()`` snapshot; raises StateError for one of another shape."""
    def state_tensors(self) -> Dict[str, np.ndarray]:
        """The temporal state as named arrays, as ``PolicyState.to_flat_dict()``."""
    @property
    def context_len(self) -> int:
        """Steps since the last reset."""
    @property
    def state_decay(self) -> float:
        """λ of the state decay after every step (TTT mixers; docs/model.md "State decay")."""
    @state_decay.setter
    def state_decay(self, value: float) -> None: ...
    @property
    def threads(self) -> int:
        """Threads a step's large products may use (process-wide; 1 by default)."""
    @threads.setter
    def threads(self, value: int) -> None: ...
    @property
    def config(self) -> Dict[str, Any]:
        """The architecture (the checkpoint's ``robottt.config``)."""
    @property
    def normalization(self) -> Dict[str, Dict[str, List[float]]]:
        """State/action mean and std."""
    @property
    def camera_names(self) -> List[str]:
        """Camera names in image order."""
    @property
    def instruction(self) -> Optional[str]:
        """The instruction recorded in the checkpoint, if any."""

@final
class EpisodeLogWriter:
    """Streaming writer of one episode log (docs/episode-log.md): ``write_step`` per
    control step, then ``finish``."""

    def __new__(
        cls,
        path: _Path,
        meta_json: str,
        chunk_size: Optional[int] = None,
        flush_every_steps: Optional[int] = None,
    ) -> "EpisodeLogWriter": ...
    def write_step(
        self,
        stamp_ns: int,
        state: npt.NDArray[np.float32],
        images: npt.NDArray[np.uint8],
        is_first: bool,
        context_only: bool,
        supervise: bool,
        source: int,
        stage: int,
        action_chunk: Optional[npt.NDArray[np.float32]] = None,
        action_applied: Optional[npt.NDArray[np.float32]] = None,
        latency_ns: Optional[int] = None,
    ) -> None:
        """One step: ``images`` uint8 [n_cams, H, W, 3], ``state`` float32 [S]; raises
        LogInputError when it does not fit the metadata."""
    def finish(self, success: Optional[bool] = None, stages_completed: int = 0) -> int:
        """Writes the outcome and closes the file; returns the steps written."""
    @property
    def steps_written(self) -> int:
        """Steps written so far."""
    @property
    def path(self) -> str:
        """The file being written."""

def read_episode_raw(path: _Path) -> Dict[str, Any]:
    """Every complete step of a log as flat arrays (``robottt.episode_log`` builds the
    Episode from them)."""

def recover_episode(input: _Path, output: _Path) -> Dict[str, Any]:
    """Rewrites a cut-off or damaged log whole: ``{steps, problem, had_outcome}``."""

def wire_format() -> Dict[str, Any]:
    """The wire format of ``robottt-serve`` (docs/wire-format.md) from the Rust side:
    ``{"constants", "reasons": {code: name}, "commands": {name: code}, "layouts": {struct:
    {"size", "align", "offsets": {field: byte offset}}}}``."""
