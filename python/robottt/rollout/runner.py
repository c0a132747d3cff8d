"""One closed-loop episode: the station, a driver, chunk execution, the episode log.

Chunk execution (as ACT / π0 / GR00T deployments do): the policy plans a chunk of H
actions, the first ``execute`` of them are sent one per control step, then it re-plans.
The policy is still *stepped at every control step*, also between re-plans, and the
chunks produced in between are logged but not executed: a RoboTTT policy's memory
advances once per step (docs/design.md §3.4, §3.5), exactly as in training, where step t's
state has seen every frame up to t. Skipping steps would feed it a sequence it never
saw in training.

``execute = 1`` is receding-horizon control (re-plan every step).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Optional

import numpy as np

from robottt.data import SOURCES, Episode


class ChunkExecutor:
    """Which action to send at each control step, given the chunks the policy produces.

    ``offer(chunk)`` is called at every step with the policy's fresh chunk; it returns
    the action to apply now: element ``k`` of the chunk adopted at the last re-plan, where
    ``k`` counts steps since then. A chunk is adopted at the first step and every
    ``execute`` steps after.
    """

    def __init__(self, execute: int, horizon: int):
        if not 1 <= int(execute) <= int(horizon):
            raise ValueError(f"execute must be in [1, horizon={horizon}], got {execute}")
        self.execute, self.horizon = int(execute), int(horizon)
        self.reset()

    def reset(self) -> None:
        self._chunk: Optional[np.ndarray] = None
        self._k = 0
        self.replans = 0

    @property
    def due(self) -> bool:
        """Whether the next offered chunk will be adopted (a re-plan step)."""
        return self._chunk is None or self._k >= self.execute

    def offer(self, chunk: np.ndarray) -> np.ndarray:
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.ndim != 2 or chunk.shape[0] != self.horizon:
            raise ValueError(f"chunk must be [{self.horizon}, action_dim], got {chunk.shape}")
        if self.due:
            self._chunk, self._k = chunk.copy(), 0
            self.replans += 1
        action = self._chunk[self._k]
        self._k += 1
        return action


@dataclass
class EpisodeResult:
    """The outcome of one closed-loop episode (one row of the results JSON)."""

    seed: int
    success: bool
    stages_completed: int
    n_subgoals: int
    length: int
    failure: str
    cue: object
    replans: int
    latency_ms: list = field(default_factory=list)
    log_path: Optional[str] = None
    #: With a handover: the first step the policy acted on (None: it acted from the start),
    #: and for ``"removal"`` whether the removed part was back in its socket at the end.
    handover_step: Optional[int] = None
    reinstalled: Optional[bool] = None
    #: Pads touched in the act phase, in order, and the cue the video pre-roll showed.
    touched: list = field(default_factory=list)
    preroll_cue: object = None
    #: With the corrector (``dagger``): steps it took over; in ``"detect"`` mode, how often
    #: its takeover rule fired (it never takes over there).
    corrected_steps: int = 0
    detections: int = 0

    def to_dict(self, with_latencies: bool = False) -> dict:
        d = asdict(self)
        if not with_latencies:
            lat = np.asarray(self.latency_ms, dtype=float)
            d["latency_ms"] = {
                "mean": float(lat.mean()) if lat.size else None,
                "max": float(lat.max()) if lat.size else None,
            }
        for key in ("cue", "preroll_cue"):
            cue = d[key]
            d[key] = (
                cue
                if cue is None or isinstance(cue, (int, list))
                else ([int(c) for c in cue] if hasattr(cue, "__iter__") else int(cue))
            )
        return d


def other_cue(env, seed: int):
    """Another configuration than seed ``seed``'s: the cue a later seed draws (the first of
    seeds ``seed + 7919 j`` whose cue differs), for the other-video control."""
    own = env.task.draw(seed).cue
    for j in range(1, 1000):
        cue = env.task.draw(seed + 7919 * j).cue
        if list(np.atleast_1d(cue)) != list(np.atleast_1d(own)):
            return cue
    raise ValueError(f"no other configuration found for seed {seed}")


#: Pre-rolls: what the video pre-roll shows, given the environment and the episode seed.
PREROLLS = {"other": other_cue}

#: Handovers: the scripted expert acts until the condition holds, then the policy does.
HANDOVERS = {
    # assemble with perturb: until a placed part has been taken out (docs/studies.md)
    "removal": lambda env: env.removed_part >= 0,
}


def check_episode_options(handover: Optional[str], preroll: Optional[str]) -> None:
    """Refuse an unknown handover or pre-roll, naming the known ones."""
    for name, value, known in (("preroll", preroll, PREROLLS), ("handover", handover, HANDOVERS)):
        if value is not None and value not in known:
            raise ValueError(f"unknown {name} {value!r}; known: {sorted(known)}")


def run_episode(
    env,
    driver,
    seed: int,
    execute: int = 1,
    clock=time.perf_counter,
    handover: Optional[str] = None,
    preroll: Optional[str] = None,
) -> tuple:
    """Run ``driver`` on ``env`` for one episode from ``env.reset(seed=seed)``.

    ``handover`` (a key of :data:`HANDOVERS`): the scripted expert acts until its condition
    holds and the policy from then on; before that the policy is stepped on every
    observation as usual (its memory holds the expert's prefix) and its chunks are dropped.
    ``preroll`` (a key of :data:`PREROLLS`, ``video_preroll`` only): the pre-roll shows that
    configuration instead of the episode's own (the robot is judged on its own).

    Returns ``(episode, result)``: the :class:`~robottt.data.Episode` (every step's
    observation, the joint target actually applied, the chunk the policy produced; source
    ``policy``, not supervised) and an :class:`EpisodeResult`. ``clock`` (seconds) times
    each policy call; pass a fake one in tests.
    """
    if hasattr(driver, "seed"):
        driver.seed(seed)
    driver.reset()
    steps = episode_steps(env, seed, int(driver.horizon), execute, handover, preroll)
    request = next(steps)
    while True:
        context_only, obs = request
        t0 = clock()
        if context_only:
            driver.observe_context(obs)
            chunk = None
        else:
            chunk = driver.step(obs)
        try:
            request = steps.send((chunk, (clock() - t0) * 1e3))
        except StopIteration as done:
            return done.value


def run_batch(envs, driver, seeds, execute: int = 1, clock=time.perf_counter, **options) -> list:
    """``run_episode`` for the episodes ``seeds`` at once, one per environment of ``envs``
    (``len(seeds) <= len(envs)``), their policy steps batched by ``driver``
    (:class:`~robottt.rollout.drivers.BatchEngineDriver`: ``start(slot, seed)``,
    ``step(slots, observations)``, ``observe_context(slot, obs)``). Each episode's chunks,
    actions and result are those ``run_episode`` gives it alone; its latency is the batched
    call's. An episode that ends leaves the batch. Returns ``[(episode, result)]`` in
    ``seeds``' order. ``options``: ``handover``, ``preroll``, as for ``run_episode``."""
    if len(seeds) > len(envs):
        raise ValueError(f"{len(seeds)} episodes need as many environments, got {len(envs)}")
    live, out = {}, [None] * len(seeds)
    for slot, seed in enumerate(seeds):
        driver.start(slot, seed)
        steps = episode_steps(envs[slot], seed, int(driver.horizon), execute, **options)
        live[slot] = (steps, next(steps))
    while live:
        answers = {}
        for slot, (_, (context_only, obs)) in live.items():
            if context_only:  # a pre-roll frame: few, so one episode at a time
                t0 = clock()
                driver.observe_context(slot, obs)
                answers[slot] = (None, (clock() - t0) * 1e3)
        acting = [slot for slot in live if slot not in answers]
        if acting:
            t0 = clock()
            chunks = driver.step(acting, [live[slot][1][1] for slot in acting])
            ms = (clock() - t0) * 1e3
            answers.update({slot: (chunk, ms) for slot, chunk in zip(acting, chunks)})
        for slot, answer in answers.items():
            steps = live[slot][0]
            try:
                live[slot] = (steps, steps.send(answer))
            except StopIteration as done:
                out[slot] = done.value
                del live[slot]
    return out


def episode_steps(
    env,
    seed: int,
    horizon: int,
    execute: int = 1,
    handover: Optional[str] = None,
    preroll: Optional[str] = None,
):
    """One episode as a generator, apart from the policy that answers it: it yields
    ``(context_only, obs)`` for every control step and is sent back ``(chunk, latency_ms)``
    (``chunk`` None on a context-only step); it returns ``(episode, result)`` as
    :func:`run_episode` does (which drives it with one policy; :func:`run_batch` with a
    batch)."""
    check_episode_options(handover, preroll)
    options = {"preroll_cue": PREROLLS[preroll](env, seed)} if preroll is not None else None
    obs, info = env.reset(seed=seed, options=options)
    executor = ChunkExecutor(execute, horizon)
    keys = ("images", "state", "action", "chunk", "is_first", "context_only", "source", "stage")
    rows = {k: [] for k in keys}
    latency = []
    src_policy, src_video = SOURCES.index("policy"), SOURCES.index("human_video")
    src_expert, src_correction = SOURCES.index("expert"), SOURCES.index("correction")
    expert_acts = handover is not None
    handover_step = None
    while True:
        context_only = bool(obs.get("context_only", False))
        if expert_acts and HANDOVERS[handover](env):
            expert_acts, handover_step = False, len(rows["state"])
        chunk, ms = yield context_only, obs
        latency.append(ms)
        if chunk is None:
            action = np.asarray(env.last_action, dtype=np.float32)  # the env holds home here anyway
        elif expert_acts:
            action = np.asarray(env.expert_action(), dtype=np.float32)
        else:
            action = executor.offer(chunk)
        stage = info["stage"]
        nobs, _, terminated, truncated, info = env.step(action)
        source = src_video if context_only else (src_expert if expert_acts else src_policy)
        if info.get("source") == "correction":  # the corrector took this step over (dagger)
            source = src_correction
        _append_row(rows, obs, info, chunk, horizon, source, stage)
        obs = nobs
        if terminated or truncated:
            break
    episode = _episode(rows, env, seed, info)
    return episode, _result(env, episode, info, seed, executor, latency, handover, handover_step)


def _append_row(rows: dict, obs: dict, info: dict, chunk, horizon: int, source: int, stage) -> None:
    """One step's row: the observation, the action applied (none on context-only steps)."""
    context_only = bool(obs.get("context_only", False))
    rows["images"].append(obs["images"])
    rows["state"].append(obs["state"])
    applied = np.asarray(info["applied_action"], dtype=np.float32)
    rows["action"].append(np.zeros_like(applied) if context_only else applied)
    rows["chunk"].append(
        np.zeros((horizon, applied.shape[0]), np.float32) if chunk is None else chunk
    )
    rows["is_first"].append(bool(obs["is_first"]))
    rows["context_only"].append(context_only)
    rows["source"].append(source)
    rows["stage"].append(stage)


def _result(env, episode, info, seed, executor, latency, handover, handover_step):
    """The :class:`EpisodeResult` of a finished episode (``info``: the last step's)."""
    src_correction = SOURCES.index("correction")
    return EpisodeResult(
        seed=int(seed),
        success=bool(info["success"]),
        stages_completed=int(info["stages_completed"]),
        n_subgoals=len(env.layout.subgoals),
        length=len(episode),
        failure=str(info.get("failure", "")),
        cue=env.layout.cue,
        replans=executor.replans,
        latency_ms=[float(x) for x in latency],
        handover_step=handover_step,
        reinstalled=bool(info["reinstalled"]) if handover == "removal" else None,
        touched=list(env.touched),
        preroll_cue=env.preroll_cue,
        corrected_steps=int((episode.source == src_correction).sum()),
        detections=int(info.get("detections", 0)),
    )


def _episode(rows: dict, env, seed: int, info: dict) -> Episode:
    """The rollout's rows as an :class:`Episode`: the corrector's steps (a DAgger rollout)
    are its targets, nothing else is supervised."""
    source = np.array(rows["source"])
    return Episode(
        images=np.stack(rows["images"]),
        state=np.stack(rows["state"]),
        action=np.stack(rows["action"]),
        is_first=np.array(rows["is_first"]),
        context_only=np.array(rows["context_only"]),
        supervise=source == SOURCES.index("correction"),
        source=source,
        stage=np.array(rows["stage"]),
        instruction=env.instruction,
        camera_names=list(env.cameras),
        fps=30.0,
        robot="yam-bimanual",
        task=env.task.name,
        seed=int(seed),
        success=bool(info["success"]),
        stages_completed=int(info["stages_completed"]),
        action_chunk=np.stack(rows["chunk"]),
    )
