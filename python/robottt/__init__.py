"""RoboTTT: Test-Time-Training robot policies.

The native engine lives in ``robottt._engine`` (built from crates/py-robottt); its
``Policy`` and exception classes are re-exported here lazily, so ``import robottt`` works
without the native module being built and without torch. The trainer (``robottt.model``,
``robottt.train``) imports torch lazily too.

    import robottt
    policy = robottt.Policy.load("runs/demo/model.safetensors")
    chunk = policy.step({"images": images, "state": q, "instruction": "wave", "is_first": True})
"""

__version__ = "0.1.0"

# The native module's one exception tree (crates/py-robottt/src/errors.rs): EngineError at
# the root, the episode-log errors under EpisodeLogError.
_ENGINE_NAMES = (
    "Policy",
    "Episode",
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
)

__all__ = ["__version__", *_ENGINE_NAMES]


def __getattr__(name):
    if name in _ENGINE_NAMES:
        try:
            from . import _engine
        except ImportError as e:  # the native module was not built (see `make setup`)
            raise AttributeError(
                f"robottt.{name} needs the native engine robottt._engine, "
                f"which failed to import: {e}"
            ) from e
        return getattr(_engine, name)
    raise AttributeError(f"module 'robottt' has no attribute {name!r}")


def __dir__():
    return sorted(list(globals()) + list(_ENGINE_NAMES))
