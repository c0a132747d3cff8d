"""The station's tasks: layouts, cues and subgoals, all drawn from a seed.

A task is an ordered list of subgoals, each done by one arm: ``touch`` a pad, or
``place`` a part into a socket. The cue (which pads, which order) is shown on the
table during the cue phase only; afterwards every pad, part and socket looks the same
whatever the cue was, so the solution needs memory.

The layout (pad, part and socket positions) comes from the seed's layout stream and
the cue from a separate stream, so ``reset(seed, options={"cue": ...})`` changes the
cue alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Pad and part geometry (m).
PAD_RADIUS = 0.035
PAD_HALF_H = 0.002
PART_HALF = 0.016
SOCKET_HALF = 0.028

#: Colors (rgba).
PAD_DARK = (0.30, 0.30, 0.32, 1.0)
PAD_LIT = (1.00, 0.85, 0.10, 1.0)
PART_COLOR = (0.55, 0.55, 0.58, 1.0)
SOCKET_COLOR = (0.18, 0.18, 0.20, 1.0)
HANDOVER_COLOR = (0.70, 0.72, 0.80, 1.0)
GO_OFF = (0.25, 0.10, 0.10, 1.0)
GO_ON = (0.10, 0.90, 0.20, 1.0)
#: Pair colors of the assemble cue (part and its socket light up together).
PAIR_COLORS = (
    (0.95, 0.15, 0.15, 1),
    (0.15, 0.45, 0.95, 1),
    (0.15, 0.85, 0.25, 1),
    (0.95, 0.55, 0.05, 1),
)

#: Candidate slots on the left arm's half (world x, y); the right half mirrors x. The
#: band |y| < 0.12 lies under the arms in their ready pose, hidden from the top camera,
#: so nothing that carries a cue is put there.
PAD_SLOTS_X = (-0.23, -0.11)
PAD_SLOTS_Y = (-0.25, -0.14, 0.14, 0.25)
PART_SLOTS_X = (-0.25, -0.17, -0.09)
PART_SLOTS_Y = (-0.25, -0.16, 0.16, 0.25)

#: One pad in each corner of the table (slot indices): (x, y) = (-0.23, 0.25), (-0.23, -0.25),
#: (0.23, 0.25), (0.23, -0.25) m.
CORNER_SLOTS = (3, 0, 11, 8)

MAX_SEQUENCE = 10
MAX_PARTS = 4
#: The handover spot of assemble: on the center line, out of the band the arms hide,
#: reachable by both arms.
HANDOVER_XY = (0.0, -0.20)


def _side_of(x: float) -> str:
    return "left" if x < 0 else "right"


def _slots(xs, ys) -> list:
    out = []
    for sign in (1.0, -1.0):  # left half, then the mirrored right half
        out.extend((sign * x, y) for x in xs for y in ys)
    return out


@dataclass
class Subgoal:
    """One step of a task: ``touch`` pad ``pad``, or ``place`` part ``part`` into socket
    ``socket``."""

    kind: str
    side: str
    pad: int = -1
    part: int = -1
    socket: int = -1


@dataclass
class Layout:
    """What one episode's table looks like, and the cue."""

    pads: np.ndarray  # [n_pads, 2] xy
    parts: np.ndarray  # [n_parts, 2] xy
    sockets: np.ndarray  # [n_sockets, 2] xy
    subgoals: list
    cue_frames: list  # per cue step: {("pad"|"part"|"socket", index): rgba}
    cue: object = None
    extra: dict = field(default_factory=dict)


class Task:
    """Base: sizes of the model's object sets, phase lengths, layout sampler."""

    name = ""
    instruction = ""
    preroll_instruction = ""
    n_pads = 0
    n_parts = 0
    n_sockets = 0
    #: Whether the last socket is the handover spot (not a goal of its own).
    handover = False
    cue_steps = 0
    delay_steps = 10
    act_steps = 40
    #: Extra act steps of the perturbation variant (to redo what the perturbation undid).
    perturb_steps = 30
    #: Station options (:meth:`_station_options`): a fixed layout, the interlock, a watched wait.
    layout_seed = None
    hold_until_go = False
    observe_until_go = False
    #: Radius (m) of the disc lit around every object the cue lights (0: none).
    cue_halo = 0.0
    #: Whether the video pre-roll lights a pad while the hand touches it (and its disc).
    touch_light = False

    def _set_cue_halo(self, cue_halo) -> None:
        if (
            isinstance(cue_halo, bool)
            or not isinstance(cue_halo, (int, float))
            or not 0 <= cue_halo <= 0.2
        ):
            raise ValueError(f"cue_halo must be a radius in [0, 0.2] m, got {cue_halo!r}")
        self.cue_halo = float(cue_halo)

    def sample(
        self, layout_rng: np.random.Generator, cue_rng: np.random.Generator, cue=None
    ) -> Layout:
        raise NotImplementedError

    @property
    def max_steps(self) -> int:
        return self.cue_steps + self.delay_steps + self.act_steps

    def draw(self, seed: int, cue=None) -> Layout:
        """Episode seed ``seed``'s layout and cue (or ``cue``), from the streams the station
        uses for it: ``[seed, 0]`` for the layout, ``[seed, 1]`` for the cue."""
        return self.sample(np.random.default_rng([seed, 0]), np.random.default_rng([seed, 1]), cue)

    def _station_options(self, layout_seed, hold_until_go, observe_until_go) -> None:
        """The options every task has: a fixed station, the interlock, a watched wait."""
        if layout_seed is not None and (
            isinstance(layout_seed, bool)
            or not isinstance(layout_seed, (int, np.integer))
            or int(layout_seed) < 0
        ):
            raise ValueError(f"layout_seed must be None or an integer >= 0, got {layout_seed!r}")
        for name, v in (("hold_until_go", hold_until_go), ("observe_until_go", observe_until_go)):
            if not isinstance(v, bool):
                raise ValueError(f"{name} must be a bool, got {v!r}")
        self.layout_seed = None if layout_seed is None else int(layout_seed)
        self.hold_until_go = hold_until_go
        self.observe_until_go = observe_until_go

    def _layout_rng(self, layout_rng: np.random.Generator) -> np.random.Generator:
        """The episode's layout stream, or the fixed station's (``layout_seed``)."""
        if self.layout_seed is None:
            return layout_rng
        return np.random.default_rng([self.layout_seed, 0])


class ReachCued(Task):
    """A lit pad shows which of ``n_targets`` pads to touch; it goes dark; after a delay, touch it.

    ``layout_seed``: if given, every episode has the pad layout of that seed (a fixed
    station) and only the cue follows the episode seed; the task then asks for memory
    alone, not for reaching pads anywhere on the table.

    ``pad_slots``: a fixed station with the pads at these slot indices (pad i at slot
    ``pad_slots[i]``; slots 0-7 on the left half, x-major over ``PAD_SLOTS_X`` then
    ``PAD_SLOTS_Y``, 8-15 their mirror images on the right). ``CORNER_SLOTS`` puts one
    pad in each corner of the table, so every cue asks for a different arm or a
    different half: the demo's station (docs/sim.md). Exclusive with ``layout_seed``.

    ``cue_halo`` (m, default 0: none): while a pad is lit, a light disc of this radius
    around it is lit too (a cue lamp the size of a few image patches instead of one);
    outside the cue it is not drawn, so the frames after the cue are unchanged.

    ``hold_until_go`` (default True): an interlock, as a real station's would be: during
    the cue and the delay the arms are held at home whatever the policy commands (the
    applied action is the home pose). Without it a policy that moves during the cue can
    keep the cue in its own pose and read it back after the lit pad goes dark, so a
    memoryless policy could beat chance through its body (docs/experiments/2026-12-demo-recipe.md).

    ``observe_until_go`` (default False): the cue and delay frames are context-only
    observations (no proprioception, no action: the policy watches, as in a video
    pre-roll), so a recorded episode supervises the act phase only and a rollout calls
    ``observe_context`` until the go lamp. With the interlock nothing the policy commands
    there is applied anyway; this also keeps the trainer's carried state from holding the
    expert's (noised) future chunk before the go lamp, a shortcut that lets the loss fall
    without any memory of the cue (docs/experiments/2026-12-demo-recipe.md).
    """

    name = "reach-cued"
    instruction = "touch the pad that lit up"
    preroll_instruction = "touch the pad the hand touched"

    def __init__(
        self,
        n_targets: int = 4,
        cue_steps: int = 10,
        delay_steps: int = 10,
        act_steps: int = 45,
        layout_seed=None,
        hold_until_go: bool = True,
        observe_until_go: bool = False,
        pad_slots=None,
        cue_halo: float = 0.0,
    ) -> None:
        n_slots = len(PAD_SLOTS_X) * len(PAD_SLOTS_Y) * 2
        if not 2 <= int(n_targets) <= n_slots:
            raise ValueError(f"n_targets must be in [2, {n_slots}], got {n_targets}")
        for k, v in (
            ("cue_steps", cue_steps),
            ("delay_steps", delay_steps),
            ("act_steps", act_steps),
        ):
            if int(v) < 1:
                raise ValueError(f"{k} must be >= 1, got {v}")
        if pad_slots is not None:
            if layout_seed is not None:
                raise ValueError("give layout_seed or pad_slots, not both")
            slots = list(pad_slots)
            bad = [
                v
                for v in slots
                if isinstance(v, bool)
                or not isinstance(v, (int, np.integer))
                or not 0 <= int(v) < n_slots
            ]
            if bad or len(set(int(v) for v in slots)) != len(slots) or len(slots) != int(n_targets):
                raise ValueError(
                    f"pad_slots must be {n_targets} distinct slot indices in [0, {n_slots}), "
                    f"got {pad_slots!r}"
                )
            pad_slots = tuple(int(v) for v in slots)
        self.pad_slots = pad_slots
        self._set_cue_halo(cue_halo)
        self.n_pads = int(n_targets)
        self.cue_steps, self.delay_steps, self.act_steps = (
            int(cue_steps),
            int(delay_steps),
            int(act_steps),
        )
        self._station_options(layout_seed, hold_until_go, observe_until_go)

    def sample(self, layout_rng, cue_rng, cue=None) -> Layout:
        slots = _slots(PAD_SLOTS_X, PAD_SLOTS_Y)
        if self.pad_slots is not None:
            pick = self.pad_slots
        else:
            pick = self._layout_rng(layout_rng).choice(len(slots), size=self.n_pads, replace=False)
        pads = np.array([slots[i] for i in pick], dtype=float)
        target = int(cue_rng.integers(self.n_pads)) if cue is None else int(cue)
        if not 0 <= target < self.n_pads:
            raise ValueError(f"cue must be a pad index in [0, {self.n_pads}), got {cue}")
        frames = [{("pad", target): PAD_LIT}] * self.cue_steps
        sub = [Subgoal("touch", _side_of(pads[target, 0]), pad=target)]
        return Layout(pads, np.zeros((0, 2)), np.zeros((0, 2)), sub, frames, cue=target)


class SequenceRecall(Task):
    """``k`` pads light one after another, then all go dark; touch them in that order.

    Pads on the left half are touched by the left arm, those on the right by the right.

    ``layout_seed`` (a fixed station: the pads of that seed in every episode, only the
    sequence follows the episode seed), ``pad_slots`` (a fixed station at these slots,
    the first half on the left, e.g. ``CORNER_SLOTS``), ``hold_until_go`` (the interlock,
    default True), ``observe_until_go`` (a watched wait) and ``cue_halo`` are those of
    :class:`ReachCued`. ``touch_light`` (default False; the ``video_preroll`` variant): a
    pad the hand touches in the pre-roll is lit, with its ``cue_halo`` disc, while the hand
    is on it, as a lit cue would be: seen from above at 32 × 32 the hand is a few pixels and
    its touch a small descent (docs/studies.md, video-imitation).
    """

    name = "sequence-recall"
    instruction = "touch the pads in the order they lit up"
    preroll_instruction = "touch the pads in the order the hand touched them"

    def __init__(
        self,
        k: int = 3,
        n_pads: int = 8,
        on_steps: int = 5,
        off_steps: int = 2,
        delay_steps: int = 10,
        layout_seed=None,
        hold_until_go: bool = True,
        observe_until_go: bool = False,
        pad_slots=None,
        cue_halo: float = 0.0,
        touch_light: bool = False,
    ) -> None:
        self._station_options(layout_seed, hold_until_go, observe_until_go)
        self._set_cue_halo(cue_halo)
        if not isinstance(touch_light, bool):
            raise ValueError(f"touch_light must be True or False, got {touch_light!r}")
        self.touch_light = touch_light
        if not 1 <= int(k) <= MAX_SEQUENCE:
            raise ValueError(f"k must be in [1, {MAX_SEQUENCE}], got {k}")
        if (
            int(n_pads) < 2
            or int(n_pads) % 2
            or int(n_pads) > 2 * len(PAD_SLOTS_X) * len(PAD_SLOTS_Y)
        ):
            raise ValueError(f"n_pads must be even, in [2, 16], got {n_pads}")
        if int(on_steps) < 1 or int(off_steps) < 0 or int(delay_steps) < 1:
            raise ValueError("on_steps and delay_steps must be >= 1, off_steps >= 0")
        self.k, self.n_pads = int(k), int(n_pads)
        self.pad_slots = self._check_pad_slots(pad_slots, layout_seed)
        self.on_steps, self.off_steps = int(on_steps), int(off_steps)
        self.cue_steps = self.k * (self.on_steps + self.off_steps)
        self.delay_steps = int(delay_steps)
        self.act_steps = 34 * self.k + 16

    def _check_pad_slots(self, pad_slots, layout_seed):
        """``pad_slots``: the first half on the left (slots 0-7), the second on the right."""
        if pad_slots is None:
            return None
        if layout_seed is not None:
            raise ValueError("give layout_seed or pad_slots, not both")
        half = len(PAD_SLOTS_X) * len(PAD_SLOTS_Y)
        slots = list(pad_slots)
        per_side = self.n_pads // 2
        ok = (
            len(slots) == self.n_pads
            and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in slots)
            and len(set(int(v) for v in slots)) == len(slots)
            and all(0 <= int(v) < half for v in slots[:per_side])
            and all(half <= int(v) < 2 * half for v in slots[per_side:])
        )
        if not ok:
            raise ValueError(
                f"pad_slots must be {self.n_pads} distinct slot indices, the first {per_side} "
                f"in [0, {half}) (left), the rest in [{half}, {2 * half}) (right); "
                f"got {pad_slots!r}"
            )
        return tuple(int(v) for v in slots)

    def sample(self, layout_rng, cue_rng, cue=None) -> Layout:
        per_side = self.n_pads // 2
        half = len(PAD_SLOTS_X) * len(PAD_SLOTS_Y)
        slots = _slots(PAD_SLOTS_X, PAD_SLOTS_Y)
        if self.pad_slots is not None:
            pick = list(self.pad_slots)
        else:
            layout_rng = self._layout_rng(layout_rng)
            left = layout_rng.choice(half, size=per_side, replace=False)
            right = half + layout_rng.choice(half, size=per_side, replace=False)
            pick = list(np.concatenate([left, right]))
        pads = np.array([slots[i] for i in pick], dtype=float)
        if cue is None:
            seq = [int(cue_rng.integers(self.n_pads))]
            while len(seq) < self.k:  # no pad twice in a row
                nxt = int(cue_rng.integers(self.n_pads - 1))
                seq.append(nxt if nxt < seq[-1] else nxt + 1)
        else:
            seq = [int(c) for c in cue]
            if len(seq) != self.k or any(not 0 <= c < self.n_pads for c in seq):
                raise ValueError(
                    f"cue must be {self.k} pad indices in [0, {self.n_pads}), got {cue}"
                )
            if any(a == b for a, b in zip(seq, seq[1:])):
                raise ValueError("cue must not repeat a pad twice in a row")
        frames = []
        for p in seq:
            frames += [{("pad", p): PAD_LIT}] * self.on_steps + [{}] * self.off_steps
        sub = [Subgoal("touch", _side_of(pads[p, 0]), pad=p) for p in seq]
        return Layout(pads, np.zeros((0, 2)), np.zeros((0, 2)), sub, frames, cue=seq)


class Assemble(Task):
    """``k`` parts into ``k`` sockets, in an order shown at the start (pick and place).

    The cue lights each part together with its socket, one pair after another. A part
    starts on one half of the table; with probability ``far_prob`` its socket is on the
    other half, and then it is bimanual: the part's arm puts it on the handover spot (the
    light square on the center line) and the other arm takes it from there into the
    socket. A part is grasped when the closed gripper is at it (a proximity grasp, not
    contact friction) and counts as placed when released over a socket.

    ``layout_seed`` (a fixed station: the parts, sockets and handover legs of that seed in
    every episode, only the order follows the episode seed), ``hold_until_go`` (the
    interlock, default True) and ``observe_until_go`` are those of :class:`ReachCued`.
    ``cue_halo`` (m, default 0) lights a disc of the pair's color under the part and under
    its socket while they are lit: one part is a pixel or two of a 32 × 32 top camera.
    """

    name = "assemble"
    instruction = "put the parts into the sockets in the order shown"
    preroll_instruction = "put the parts into the sockets as the hand did"
    handover = True

    def __init__(
        self,
        k: int = 2,
        on_steps: int = 8,
        off_steps: int = 3,
        delay_steps: int = 10,
        far_prob: float = 0.5,
        layout_seed=None,
        hold_until_go: bool = True,
        observe_until_go: bool = False,
        cue_halo: float = 0.0,
    ) -> None:
        self._station_options(layout_seed, hold_until_go, observe_until_go)
        self._set_cue_halo(cue_halo)
        if not 1 <= int(k) <= MAX_PARTS:
            raise ValueError(f"k must be in [1, {MAX_PARTS}], got {k}")
        if int(on_steps) < 1 or int(off_steps) < 0 or int(delay_steps) < 1:
            raise ValueError("on_steps and delay_steps must be >= 1, off_steps >= 0")
        if not 0.0 <= float(far_prob) <= 1.0:
            raise ValueError(f"far_prob must be in [0, 1], got {far_prob}")
        self.k = int(k)
        self.far_prob = float(far_prob)
        self.n_parts = self.k
        self.n_sockets = self.k + 1  # the last is the handover spot
        self.on_steps, self.off_steps = int(on_steps), int(off_steps)
        self.cue_steps = self.k * (self.on_steps + self.off_steps)
        self.delay_steps = int(delay_steps)
        legs = 2 if self.far_prob > 0 else 1
        self.act_steps = 100 * self.k * legs + 20
        self.perturb_steps = 130 * legs

    def sample(self, layout_rng, cue_rng, cue=None) -> Layout:
        half = len(PART_SLOTS_X) * len(PART_SLOTS_Y)
        slots = _slots(PART_SLOTS_X, PART_SLOTS_Y)
        layout_rng = self._layout_rng(layout_rng)
        sides = layout_rng.integers(2, size=self.k)
        if self.k >= 2 and sides.min() == sides.max():
            sides[-1] = 1 - sides[0]  # both arms take part
        far = layout_rng.random(self.k) < self.far_prob
        parts, sockets = [], []
        used = {0: [], 1: []}
        for s, f in zip(sides, far):
            s, t = int(s), int(1 - s if f else s)
            a = int(layout_rng.choice([i for i in range(half) if i not in used[s]]))
            used[s].append(a)
            b = int(layout_rng.choice([i for i in range(half) if i not in used[t]]))
            used[t].append(b)
            parts.append(slots[s * half + a])
            sockets.append(slots[t * half + b])
        parts = np.array(parts, dtype=float)
        sockets = np.array(sockets + [HANDOVER_XY], dtype=float)
        # Pair i is part i into socket i; the cue is the order in which pairs are done.
        if cue is None:
            order = [int(i) for i in cue_rng.permutation(self.k)]
        else:
            order = [int(c) for c in cue]
            if sorted(order) != list(range(self.k)):
                raise ValueError(f"cue must be a permutation of range({self.k}), got {cue}")
        frames = []
        for n, i in enumerate(order):
            color = PAIR_COLORS[n % len(PAIR_COLORS)]
            frames += [{("part", i): color, ("socket", i): color}] * self.on_steps + [
                {}
            ] * self.off_steps
        sub = []
        for i in order:
            side_part, side_socket = _side_of(parts[i, 0]), _side_of(sockets[i, 0])
            if side_part != side_socket:
                sub.append(Subgoal("place", side_part, part=i, socket=self.k))
            sub.append(Subgoal("place", side_socket, part=i, socket=i))
        return Layout(
            np.zeros((0, 2)), parts, sockets, sub, frames, cue=order, extra={"far": far.tolist()}
        )


TASKS = {"reach-cued": ReachCued, "sequence-recall": SequenceRecall, "assemble": Assemble}
