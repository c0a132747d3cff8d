"""Policy drivers: one interface over the Rust engine, the PyTorch model and the daemon.

A driver is what the rollout loop talks to: ``reset()`` at an episode start,
``step(obs) -> chunk`` (float32 ``[H, action_dim]``, physical units) once per control
step, ``observe_context(obs)`` for a context-only frame. The observation is the station's
dict (``images``, ``state``, ``instruction``, ``is_first``, ``context_only``).

- ``rust``: ``robottt._engine.Policy.load(path)`` (docs/design.md §6), the default where built;
- ``torch``: ``robottt.export.load_safetensors(path)`` and ``RoboTTTPolicy.step``; the
  same checkpoint, useful for parity debugging against the engine;
- ``daemon``: ``robottt.client.RobotClient`` talking to ``robottt-serve`` over iceoryx2.

Every driver draws the flow-matching start noise x_0 from its own seeded generator and
passes it in the observation, so an episode is reproducible from (checkpoint, seed).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Optional

import numpy as np

ENGINES = ("auto", "rust", "torch")


class DriverUnavailable(RuntimeError):
    """The requested driver is not in this build (the message says what to do)."""


def checkpoint_info(path) -> dict:
    """The architecture facts a rollout needs from a checkpoint's metadata (no tensors loaded).

    Returns ``{"config": dict, "camera_names": list, "instruction": str | None}``.
    """
    import json

    from robottt.export import KEY_CAMERAS, KEY_CONFIG, KEY_INSTRUCTION, read_metadata

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"checkpoint {str(path)!r} does not exist")
    try:
        meta = read_metadata(path)
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"{str(path)!r} is not a readable safetensors checkpoint: {e}") from e
    missing = [k for k in (KEY_CONFIG, KEY_CAMERAS) if k not in meta]
    if missing:
        raise ValueError(f"{str(path)!r}: metadata lacks {missing}; not a RoboTTT checkpoint")
    return {
        "config": json.loads(meta[KEY_CONFIG]),
        "camera_names": json.loads(meta[KEY_CAMERAS]),
        "instruction": meta.get(KEY_INSTRUCTION),
    }


class _Noise:
    """One episode's stream of flow-matching start noise, N(0, 1) of shape (H, A), restarted
    with the episode seed so that every engine starts from the same draws."""

    def __init__(self, horizon: int, action_dim: int, seed: int = 0):
        self.shape = (int(horizon), int(action_dim))
        self.seed(seed)

    def seed(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def add(self, obs: dict) -> dict:
        """A copy of ``obs`` with its ``noise`` drawn from the stream."""
        return {**obs, "noise": self._rng.standard_normal(self.shape).astype(np.float32)}


class _NoiseMixin:
    """A one-episode driver's noise stream (:class:`_Noise`) and its ``horizon``."""

    def _init_noise(self, horizon: int, action_dim: int, seed: int) -> None:
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self._noise = _Noise(horizon, action_dim, seed)

    def seed(self, seed: int) -> None:
        """Restart the noise stream (the rollout calls it with the episode seed)."""
        self._noise.seed(seed)

    def _with_noise(self, obs: dict) -> dict:
        return self._noise.add(obs)


class TorchDriver(_NoiseMixin):
    """The PyTorch policy of a ``model.safetensors`` (validated by ``load_safetensors``)."""

    name = "torch"

    def __init__(self, checkpoint, seed: int = 0, threads: int = 1):
        import torch

        from robottt.export import load_safetensors

        torch.set_num_threads(int(threads))
        self.policy = load_safetensors(checkpoint)
        cfg = self.policy.cfg
        self._init_noise(cfg.horizon, cfg.action_dim, seed)

    def reset(self) -> None:
        self.policy.reset()

    def step(self, obs: dict) -> np.ndarray:
        return np.asarray(self.policy.step(self._with_noise(obs)), dtype=np.float32)

    def observe_context(self, obs: dict) -> None:
        self.policy.observe_context(obs)

    def close(self) -> None:
        pass


def engine_policy_class():
    """``robottt._engine.Policy``, or :class:`DriverUnavailable` saying how to get it."""
    try:
        engine = importlib.import_module("robottt._engine")
    except ImportError as e:
        raise DriverUnavailable(
            f"the Rust engine module robottt._engine is not importable ({e}); build it with "
            "`make setup` (maturin develop), or use --engine torch"
        ) from None
    cls = getattr(engine, "Policy", None)
    if cls is None:
        raise DriverUnavailable(
            "this build of robottt._engine has no Policy class yet (the engine bindings are not "
            "built in); rebuild with `make setup` once they land, or use --engine torch"
        )
    return cls


class EngineDriver(_NoiseMixin):
    """The Rust engine: ``robottt._engine.Policy.load(path)``, ``reset()``, ``step(obs)``."""

    name = "rust"

    def __init__(self, checkpoint, seed: int = 0):
        info = checkpoint_info(checkpoint)
        self.policy = engine_policy_class().load(str(checkpoint))
        cfg = info["config"]
        self._init_noise(cfg["horizon"], cfg["action_dim"], seed)

    def reset(self) -> None:
        self.policy.reset()

    def step(self, obs: dict) -> np.ndarray:
        chunk = np.asarray(self.policy.step(self._with_noise(obs)), dtype=np.float32)
        if chunk.shape != (self.horizon, self.action_dim):
            raise ValueError(
                f"engine returned a chunk of shape {chunk.shape}, expected "
                f"({self.horizon}, {self.action_dim})"
            )
        return chunk

    def observe_context(self, obs: dict) -> None:
        self.policy.observe_context(obs)

    def close(self) -> None:
        pass


class BatchEngineDriver:
    """The Rust engine stepping several evaluation episodes at once (``Policy.step_batch``):
    each slot holds one episode's state and noise stream, seeded as :class:`EngineDriver`
    seeds its own, so that every episode runs as it would alone (``run_batch``)."""

    name = "rust"

    def __init__(self, checkpoint, slots: int):
        if slots < 1:
            raise ValueError(f"a batch needs at least one slot, got {slots}")
        info = checkpoint_info(checkpoint)
        self.policy = engine_policy_class().load(str(checkpoint))
        cfg = info["config"]
        self.horizon, self.action_dim = int(cfg["horizon"]), int(cfg["action_dim"])
        self.episodes = [self.policy.new_episode() for _ in range(slots)]
        self._noise = [_Noise(self.horizon, self.action_dim) for _ in range(slots)]

    def start(self, slot: int, seed: int) -> None:
        """Slot ``slot`` begins an episode: its state forgotten, its noise seeded with ``seed``."""
        self.policy.reset_episode(self.episodes[slot])
        self._noise[slot].seed(seed)

    def step(self, slots, observations) -> np.ndarray:
        """One step of the episodes in ``slots``; their chunks ``[len(slots), H, A]``."""
        obs = [self._noise[s].add(o) for s, o in zip(slots, observations)]
        chunks = np.asarray(
            self.policy.step_batch([self.episodes[s] for s in slots], obs), dtype=np.float32
        )
        if chunks.shape != (len(slots), self.horizon, self.action_dim):
            raise ValueError(
                f"engine returned chunks of shape {chunks.shape}, expected "
                f"({len(slots)}, {self.horizon}, {self.action_dim})"
            )
        return chunks

    def observe_context(self, slot: int, obs: dict) -> None:
        self.policy.observe_context(obs, self.episodes[slot])

    def close(self) -> None:
        pass


def daemon_client_class():
    """``robottt.client.RobotClient``, or :class:`DriverUnavailable`."""
    try:
        module = importlib.import_module("robottt.client")
    except Exception as e:  # ImportError, or a client module that does not match this build
        raise DriverUnavailable(
            "robottt-serve client not available yet: robottt.client.RobotClient (iceoryx2) is not "
            f"usable in this build ({type(e).__name__}: {e}); "
            "evaluate in process instead (drop --via-daemon)"
        ) from None
    cls = getattr(module, "RobotClient", None)
    if cls is None:
        raise DriverUnavailable(
            "robottt-serve client not available yet: robottt.client has no RobotClient"
        )
    return cls


class DaemonDriver(_NoiseMixin):
    """A running ``robottt-serve``: observations out, action chunks back over iceoryx2.

    The daemon owns the policy (it was started with the checkpoint); this side only needs
    the checkpoint's metadata for the chunk shape. The daemon draws its own noise, from
    its own generator: :meth:`seed` (the rollout calls it with the episode seed) makes the
    next :meth:`reset` send that seed, so each episode has its own noise stream, as in
    process (same seed, other values: the generators differ). A reset with no
    :meth:`seed` before it falls back to the daemon's ``--seed`` (docs/serve.md). A hold
    answer (the daemon refused the observation) is executed as the robot would: its hold
    chunk, counted in ``holds``.
    """

    name = "daemon"

    def __init__(self, checkpoint, seed: int = 0, robot: str = "yam-bimanual"):
        cls = daemon_client_class()
        info = checkpoint_info(checkpoint)
        try:
            self.client = cls(robot)
            self.client.stats()  # a control round trip: is a daemon serving this robot?
        except Exception as e:  # the client's DaemonError kinds, iceoryx2 errors
            raise DriverUnavailable(
                f"robottt-serve is not answering for robot {robot!r} "
                f"({type(e).__name__}: {e}); start it "
                "with the checkpoint first, or evaluate in process (drop --via-daemon)"
            ) from None
        cfg = info["config"]
        self._init_noise(cfg["horizon"], cfg["action_dim"], seed)
        self.holds = 0
        self._episode_seed: Optional[int] = None

    def seed(self, seed: int) -> None:
        """The noise seed of the next episode: sent to the daemon with the next :meth:`reset`."""
        super().seed(seed)
        self._episode_seed = seed

    def reset(self) -> None:
        seed, self._episode_seed = self._episode_seed, None
        self.client.reset(seed=seed)

    def step(self, obs: dict) -> np.ndarray:
        from robottt.client import HoldError

        try:
            chunk = self.client.step(obs)
        except HoldError as e:
            if e.hold is None:
                raise
            self.holds += 1
            chunk = e.hold
        return np.asarray(chunk, dtype=np.float32).reshape(self.horizon, self.action_dim)

    def observe_context(self, obs: dict) -> None:
        self.client.observe_context(obs)

    def close(self) -> None:
        close = getattr(self.client, "close", None)
        if callable(close):
            close()


def resolve_engine(engine: str) -> str:
    """``auto`` → ``rust`` when ``robottt._engine.Policy`` exists, else ``torch``."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if engine != "auto":
        return engine
    try:
        engine_policy_class()
        return "rust"
    except DriverUnavailable:
        return "torch"


def make_driver(
    checkpoint,
    engine: str = "auto",
    via_daemon: bool = False,
    seed: int = 0,
    threads: int = 1,
    robot: Optional[str] = "yam-bimanual",
):
    """The driver for ``checkpoint``: through the daemon (serving ``robot``, default
    ``yam-bimanual``), the Rust engine or PyTorch."""
    if via_daemon:
        return DaemonDriver(checkpoint, seed=seed, robot=robot or "yam-bimanual")
    engine = resolve_engine(engine)
    if engine == "rust":
        return EngineDriver(checkpoint, seed=seed)
    return TorchDriver(checkpoint, seed=seed, threads=threads)
