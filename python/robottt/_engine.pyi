"""Type stubs of the native module ``robottt._engine`` (crates/py-robottt)."""

from typing import Any, Dict, List, Optional, TypedDict

import numpy as np
import numpy.typing as npt

__version__: str

class EngineError(Exception):
    """Base class of every error raised by the RoboTTT engine."""

class CheckpointError(EngineError):
    """A checkpoint cannot be read, has an unknown format version, or does not match its config."""

class ObservationError(EngineError):
    """An observation field has the wrong dtype or shape, or non-finite values."""

class StateError(EngineError):
    """A state snapshot does not fit this policy or is corrupt."""

class _Observation(TypedDict, total=False):
    images: npt.NDArray[np.uint8]  # [n_cams, H, W, 3], required
    state: npt.ArrayLike  # float32 [state_dim], physical units; required by step()
    instruction: str  # required
    is_first: bool
    noise: Optional[npt.ArrayLike]  # float32 [horizon, action_dim], normalized units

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
    def observe_context(self, obs: _Observation) -> None:
        """A context-only step ("images", "instruction", optional "is_first"): one evaluation
        at tau = 0; the temporal state advances, no action."""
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
