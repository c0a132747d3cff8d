"""MuJoCo bimanual YAM station (docs/design.md §7): tasks that need memory, scripted experts.

>>> env = make("reach-cued", n_targets=4, seed=0, cameras=("top",), image_size=48)
>>> obs, info = env.reset()
>>> obs, reward, terminated, truncated, info = env.step(env.expert_action())

Modules: :mod:`~robottt.sim.yam` (the kinematic numbers, one source of truth),
:mod:`~robottt.sim.assets` (MJCF/URDF generator), :mod:`~robottt.sim.env`,
:mod:`~robottt.sim.tasks`, :mod:`~robottt.sim.expert`, :mod:`~robottt.sim.record`
(episodes, the data CLI), :mod:`~robottt.sim.viewer` (GIF / PNG strip).
"""

from __future__ import annotations

from robottt.sim.tasks import TASKS

TASK_NAMES = tuple(TASKS)


def make(
    name: str,
    seed: int = 0,
    cameras=("top", "left_wrist", "right_wrist"),
    image_size: int = 64,
    video_preroll: bool = False,
    perturb: bool = False,
    dagger=False,
    render: bool = True,
    **task_kwargs,
):
    """Build a station environment for task ``name`` (``reach-cued``, ``sequence-recall``,
    ``assemble``).

    ``task_kwargs`` go to the task: ``n_targets`` (reach-cued), ``k`` (sequence-recall,
    assemble), phase lengths. See :class:`robottt.sim.env.StationEnv` for the rest.
    """
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; known: {list(TASKS)}")
    from robottt.sim.env import StationEnv

    try:
        task = TASKS[name](**task_kwargs)
    except TypeError as e:
        raise ValueError(f"bad arguments for task {name!r}: {e}") from None
    return StationEnv(
        task,
        seed=seed,
        cameras=cameras,
        image_size=image_size,
        video_preroll=video_preroll,
        perturb=perturb,
        dagger=dagger,
        render=render,
    )


__all__ = ["make", "TASK_NAMES"]
