"""Closed-loop evaluation through the engine, the PyTorch model or the daemon
(docs/design.md §1, §6).

``python -m robottt.rollout --checkpoint model.safetensors --task reach-cued --episodes 50``

Modules: :mod:`~robottt.rollout.drivers` (the policy behind one ``step(obs)`` interface),
:mod:`~robottt.rollout.runner` (one episode, chunk execution), :mod:`~robottt.rollout.evaluate`
(many episodes over worker processes, the results JSON, the summary table).
"""

from robottt.rollout.drivers import (
    DriverUnavailable,
    EngineDriver,
    TorchDriver,
    checkpoint_info,
    make_driver,
    resolve_engine,
)
from robottt.rollout.evaluate import (
    RESULTS_FORMAT,
    evaluate,
    format_table,
    summarize,
    write_results,
)
from robottt.rollout.runner import ChunkExecutor, EpisodeResult, run_episode

__all__ = [
    "ChunkExecutor",
    "DriverUnavailable",
    "EngineDriver",
    "EpisodeResult",
    "RESULTS_FORMAT",
    "TorchDriver",
    "checkpoint_info",
    "evaluate",
    "format_table",
    "make_driver",
    "resolve_engine",
    "run_episode",
    "summarize",
    "write_results",
]
