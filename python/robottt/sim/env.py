"""The bimanual YAM station as a gymnasium-style environment.

``reset(seed=..., options=None) -> (obs, info)``; ``step(action) -> (obs, reward,
terminated, truncated, info)``. The action is the 14-D absolute joint target (left 6
joints in rad, left gripper in [0, 1], right 6 joints, right gripper), clamped to the
joint limits; it is held for one control step (1/30 s, 16 physics substeps).

Observations: ``images`` uint8 ``[n_cams, H, W, 3]`` (cameras in the order asked for,
from ``top``, ``left_wrist``, ``right_wrist``), ``state`` float32 ``[14]`` (measured
joints and grippers; zeros on context-only frames), ``instruction`` (str, constant for
the episode), ``is_first`` and ``context_only`` (bool).

An episode runs in phases: ``preroll`` (video pre-roll variant only: a floating hand
does the task, the robot stands still, frames are context-only), ``cue`` (the cue is on
the table), ``delay`` (the cue is gone, the robot waits), ``act`` (a green lamp is lit;
the robot does the task). ``info["stage"]`` codes both: 0 preroll, 1 cue, 2 delay,
3 + subgoals completed while acting.

Variants: ``video_preroll`` (the hand's demonstration replaces the lit cue), ``perturb``
(mid-episode the active arm is pushed, or in ``assemble`` a placed part is taken out
again), ``dagger`` (a scripted corrector takes over when the policy heads wrong, until
the current subgoal is done; ``info["source"]`` says who acted).
"""

from __future__ import annotations

import os
from typing import Optional, Sequence

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402

from robottt.sim import assets, yam  # noqa: E402
from robottt.sim import tasks as T  # noqa: E402
from robottt.sim.expert import Expert, hand_step  # noqa: E402
from robottt.sim.ik import ArmIK  # noqa: E402

CAMERAS = ("top", "left_wrist", "right_wrist")
PHASE_STAGE = {"preroll": 0, "cue": 1, "delay": 2, "act": 3}
#: Touch zone over a pad: horizontal radius and height of the end effector (m).
TOUCH_RADIUS = T.PAD_RADIUS - 0.005
TOUCH_HEIGHT = 0.04
#: Grasp: the closed gripper's end effector within this distance of a part's center.
GRASP_DIST = 0.02
SOCKET_TOL = 0.022
HAND_HIDDEN = (0.0, 0.0, -0.5)


def _halo_names(task: T.Task) -> dict:
    """The halo geom of every object a cue may light, by ``(kind, index)``: the pads, the
    parts and their sockets (not the handover spot)."""
    names = {("pad", i): f"halo{i}" for i in range(task.n_pads)}
    for i in range(task.n_parts):
        names[("part", i)] = f"halo_part{i}"
        names[("socket", i)] = f"halo_socket{i}"
    return names


def _objects_xml(task: T.Task) -> str:
    out = []
    for i in range(task.n_pads):
        out.append(
            f'    <geom name="pad{i}" class="prop" type="cylinder" '
            f'size="{T.PAD_RADIUS} {T.PAD_HALF_H}" '
            f'pos="0 0 {T.PAD_HALF_H}" rgba="{" ".join(map(str, T.PAD_DARK))}"/>\n'
        )
    halo = float(task.cue_halo)
    for name in (
        _halo_names(task).values() if halo > 0 else ()
    ):  # below its object, alpha 0 unless cued
        out.append(
            f'    <geom name="{name}" class="prop" type="cylinder" size="{halo} 0.0005" '
            f'pos="0 0 0.0005" rgba="0 0 0 0"/>\n'
        )
    for i in range(task.n_sockets):
        out.append(
            f'    <geom name="socket{i}" class="prop" type="box" '
            f'size="{T.SOCKET_HALF} {T.SOCKET_HALF} 0.001" '
            f'pos="0 0 0.001" rgba="{" ".join(map(str, T.SOCKET_COLOR))}"/>\n'
        )
    for i in range(task.n_parts):
        out.append(
            f'    <body name="part{i}" pos="0 0 {T.PART_HALF}">\n'
            f'      <freejoint name="part{i}"/>\n'
            f'      <geom name="part{i}" type="box" '
            f'size="{T.PART_HALF} {T.PART_HALF} {T.PART_HALF}" mass="0.05" '
            f'rgba="{" ".join(map(str, T.PART_COLOR))}" group="2"/>\n    </body>\n'
        )
    out.append(
        '    <geom name="go_lamp" class="prop" type="cylinder" size="0.025 0.003" '
        'pos="0 0.30 0.003" '
        f'rgba="{" ".join(map(str, T.GO_OFF))}"/>\n'
    )
    out.append(
        f'    <body name="hand" mocap="true" pos="{" ".join(map(str, HAND_HIDDEN))}">\n'
        '      <geom class="prop" type="capsule" fromto="0 0 0.005 0 0 0.07" size="0.012" '
        'rgba="0.92 0.72 0.58 1"/>\n'
        '      <geom class="prop" type="box" pos="0 0 0.1" size="0.045 0.035 0.03" '
        'rgba="0.92 0.72 0.58 1"/>\n'
        "    </body>\n"
    )
    return "".join(out)


def _preload_torch_llvm() -> None:
    """Loads torch's compiler stack before MuJoCo opens its EGL context.

    Seen here: once Mesa (llvmpipe) has loaded its LLVM for EGL, a later import of
    ``torch._dynamo`` (torch's optimizers do it, and it loads triton's LLVM) segfaults.
    Importing it first is safe, so a process that already uses torch does that here.
    """
    import sys

    if "torch" in sys.modules and "torch._dynamo" not in sys.modules:
        import torch._dynamo  # noqa: F401


class StationEnv:
    """One task on the bimanual YAM station (see the module docstring)."""

    def __init__(
        self,
        task: T.Task,
        seed: int = 0,
        cameras: Sequence[str] = CAMERAS,
        image_size: int = 64,
        video_preroll: bool = False,
        perturb: bool = False,
        dagger=False,
        render: bool = True,
    ) -> None:
        cameras = tuple(cameras)
        if (
            not cameras
            or any(c not in CAMERAS for c in cameras)
            or len(set(cameras)) != len(cameras)
        ):
            raise ValueError(f"cameras must be distinct names from {CAMERAS}, got {cameras}")
        if not 16 <= int(image_size) <= 512:
            raise ValueError(f"image_size must be in [16, 512], got {image_size}")
        self.task = task
        self.cameras = cameras
        self.image_size = int(image_size)
        if dagger not in (False, True, "detect"):
            raise ValueError(f'dagger must be False, True or "detect", got {dagger!r}')
        # "detect": the corrector's takeover rule only counts (``info["detections"]``), it
        # never takes over: how often a policy that heads wrong recovers on its own.
        self.dagger_detect = dagger == "detect"
        self.video_preroll, self.perturb, self.dagger = (
            bool(video_preroll),
            bool(perturb),
            dagger is True,
        )
        self.instruction = task.preroll_instruction if self.video_preroll else task.instruction
        xml = assets.station_mjcf(
            offscreen=max(64, self.image_size), world_extra=_objects_xml(task)
        )
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._qadr = {
            s: np.array([m.jnt_qposadr[m.joint(f"{s}_{j.name}").id] for j in yam.ARM_JOINTS])
            for s in yam.SIDES
        }
        self._dadr = {
            s: np.array([m.jnt_dofadr[m.joint(f"{s}_{j.name}").id] for j in yam.ARM_JOINTS])
            for s in yam.SIDES
        }
        self._finger_adr = {s: m.jnt_qposadr[m.joint(f"{s}_finger_left").id] for s in yam.SIDES}
        names = [f"{s}_{j.name}" for s in yam.SIDES for j in yam.ARM_JOINTS + yam.FINGER_JOINTS]
        self._act = {n: m.actuator(n).id for n in names}
        self._site = {s: m.site(f"{s}_ee").id for s in yam.SIDES}
        self._pad_geom = [m.geom(f"pad{i}").id for i in range(task.n_pads)]
        self._halo_geom = (
            {key: m.geom(name).id for key, name in _halo_names(task).items()}
            if task.cue_halo > 0
            else {}
        )
        self._socket_geom = [m.geom(f"socket{i}").id for i in range(task.n_sockets)]
        self._part_geom = [m.geom(f"part{i}").id for i in range(task.n_parts)]
        self._part_qadr = [m.jnt_qposadr[m.joint(f"part{i}").id] for i in range(task.n_parts)]
        self._part_dadr = [m.jnt_dofadr[m.joint(f"part{i}").id] for i in range(task.n_parts)]
        self._go_geom = m.geom("go_lamp").id
        self._hand_mocap = m.body_mocapid[m.body("hand").id]
        self.ik = {s: ArmIK(m, s) for s in yam.SIDES}
        self.lo, self.hi = yam.joint_limits()
        self._renderer = None
        if render:
            _preload_torch_llvm()
            self._renderer = mujoco.Renderer(m, self.image_size, self.image_size)
            for f in (
                mujoco.mjtRndFlag.mjRND_SHADOW,
                mujoco.mjtRndFlag.mjRND_REFLECTION,
                mujoco.mjtRndFlag.mjRND_SKYBOX,
            ):
                self._renderer.scene.flags[f] = 0
        self._seed = int(seed)
        self._expert = Expert()
        self._corrector = self._expert if (self.dagger or self.dagger_detect) else None
        self.layout: Optional[T.Layout] = None

    # --- privileged state, read by the experts -----------------------------------------

    def ee_pos(self, side: str) -> np.ndarray:
        return self.data.site_xpos[self._site[side]].copy()

    def gripper(self, side: str) -> float:
        return yam.finger_to_gripper(self.data.qpos[self._finger_adr[side]])

    def part_pos(self, i: int) -> np.ndarray:
        return self.data.qpos[self._part_qadr[i] : self._part_qadr[i] + 3].copy()

    def side_of_pad(self, i: int) -> str:
        return "left" if self.layout.pads[i, 0] < 0 else "right"

    def current_subgoal(self) -> Optional[T.Subgoal]:
        if self.layout is None or self.stages_completed >= len(self.layout.subgoals):
            return None
        return self.layout.subgoals[self.stages_completed]

    def expert_action(self) -> np.ndarray:
        """The scripted expert's next 14-D action (what the corrector would apply)."""
        return self._expert.act(self)

    # --- episode --------------------------------------------------------------------

    def reset(self, seed: Optional[int] = None, options: Optional[dict] = None):
        """Start an episode. ``options``: ``{"cue": ...}`` overrides the cue (reach-cued:
        a pad index; sequence-recall: a list of pad indices; assemble: the pair order)
        while keeping the seed's layout; ``{"preroll_cue": ...}`` (``video_preroll`` only)
        makes the pre-roll demonstrate that cue instead of the episode's own, the control
        of docs/studies.md (the robot is still judged on its own cue)."""
        if seed is not None:
            self._seed = int(seed)
        options = dict(options or {})
        unknown = set(options) - {"cue", "preroll_cue"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; known: ['cue', 'preroll_cue']"
            )
        if "preroll_cue" in options and not self.video_preroll:
            raise ValueError("the preroll_cue option needs the video_preroll variant")
        self._event_rng = np.random.default_rng([self._seed, 2])
        self._draw_layout(options)
        #: Pads touched in the act phase, in order (any arm).
        self.touched = []
        #: The cue the pre-roll demonstrated (None without a pre-roll).
        self.preroll_cue = self.layout.cue if self.video_preroll else None
        mujoco.mj_resetDataKeyframe(self.model, self.data, 0)
        for i, gid in enumerate(self._pad_geom):
            self.model.geom_pos[gid, :2] = self.layout.pads[i]
        where = {"pad": self.layout.pads, "part": self.layout.parts, "socket": self.layout.sockets}
        for (kind, i), gid in self._halo_geom.items():  # a part's halo stays at its start
            self.model.geom_pos[gid, :2] = where[kind][i]
        for i, gid in enumerate(self._socket_geom):
            self.model.geom_pos[gid, :2] = self.layout.sockets[i]
        self._place_parts()
        self.data.mocap_pos[self._hand_mocap] = HAND_HIDDEN
        self.last_action = yam.home_action()
        self._apply_ctrl(self.last_action)
        mujoco.mj_forward(self.model, self.data)
        self.stages_completed = 0
        self.success = False
        self.failed = ""
        self.attached = {s: -1 for s in yam.SIDES}
        self._attach_offset = {}
        self._inside = {}
        self._placed = []
        self.t = 0
        self._phase_t = 0
        self.phase = "preroll" if self.video_preroll else "cue"
        self._hand = {"pos": np.array([0.0, 0.0, 0.35]), "attached": -1}
        self._hand_grip = 1.0
        if self.video_preroll:
            self.data.mocap_pos[self._hand_mocap] = self._hand["pos"]
        # Perturbation schedule: a push of the active arm during the act phase, or for
        # assemble (k >= 2) taking out the first placed part a few steps after it lands.
        self._push_at = int(self._event_rng.integers(6, 14))
        self._push_dir = self._event_rng.choice([-1.0, 1.0]) * self._event_rng.uniform(2.0, 3.0)
        self._pushed = False
        self._removed = False
        self.removed_part = -1
        self._remove_at = None
        self._correcting = False
        self._bad = 0
        self.detections = 0
        self._correct_until_stage = -1
        self._set_lights()
        mujoco.mj_forward(self.model, self.data)
        return self._obs(is_first=True), self._info("expert")

    def _draw_layout(self, options: dict) -> None:
        """The seed's layout and cue (or ``options["cue"]``); with ``preroll_cue`` the
        pre-roll's layout shows that cue and the episode's own waits in ``_act_layout``."""

        self.layout = self.task.draw(self._seed, options.get("cue"))
        #: The layout the robot is judged on once a pre-roll of another cue is over.
        self._act_layout = None
        if options.get("preroll_cue") is not None:
            self._act_layout = self.layout
            self.layout = self.task.draw(self._seed, options["preroll_cue"])

    def _place_parts(self) -> None:
        for i in range(self.task.n_parts):
            a = self._part_qadr[i]
            self.data.qpos[a : a + 3] = [*self.layout.parts[i], T.PART_HALF]
            self.data.qpos[a + 3 : a + 7] = [1, 0, 0, 0]
            d = self._part_dadr[i]
            self.data.qvel[d : d + 6] = 0

    def _set_lights(self) -> None:
        m = self.model
        for gid in self._pad_geom:
            m.geom_rgba[gid] = T.PAD_DARK
        for gid in self._halo_geom.values():
            m.geom_rgba[gid] = (0.0, 0.0, 0.0, 0.0)
        for gid in self._socket_geom:
            m.geom_rgba[gid] = T.SOCKET_COLOR
        if self.task.handover:
            m.geom_rgba[self._socket_geom[-1]] = T.HANDOVER_COLOR
        for gid in self._part_geom:
            m.geom_rgba[gid] = T.PART_COLOR
        m.geom_rgba[self._go_geom] = T.GO_ON if self.phase == "act" else T.GO_OFF
        if self.phase == "cue" and self._phase_t < len(self.layout.cue_frames):
            for (kind, i), rgba in self.layout.cue_frames[self._phase_t].items():
                gid = {"pad": self._pad_geom, "part": self._part_geom, "socket": self._socket_geom}[
                    kind
                ][i]
                m.geom_rgba[gid] = rgba
                if (kind, i) in self._halo_geom:
                    m.geom_rgba[self._halo_geom[kind, i]] = rgba
        if self.phase == "preroll" and self.task.touch_light:
            for (who, i), inside in self._inside.items():
                if who == "hand" and inside:
                    m.geom_rgba[self._pad_geom[i]] = T.PAD_LIT
                    if ("pad", i) in self._halo_geom:
                        m.geom_rgba[self._halo_geom["pad", i]] = T.PAD_LIT

    def _apply_ctrl(self, a: np.ndarray) -> None:
        for k, side in enumerate(yam.SIDES):
            for j, v in zip(yam.ARM_JOINTS, a[7 * k : 7 * k + 6]):
                self.data.ctrl[self._act[f"{side}_{j.name}"]] = v
            f = yam.gripper_to_finger(a[7 * k + 6])
            for fj in yam.FINGER_JOINTS:
                self.data.ctrl[self._act[f"{side}_{fj.name}"]] = f

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (yam.ACTION_DIM,):
            raise ValueError(f"action must have shape ({yam.ACTION_DIM},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action contains NaN or Inf")
        return np.clip(a, self.lo, self.hi)

    def step(self, action):
        """Advance one control step with the 14-D joint target ``action``."""
        if self.layout is None:
            raise ValueError("call reset() before step()")
        if self.success or self.failed or self.t >= self.max_steps:
            raise ValueError("the episode is over: call reset()")
        a = self._check_action(action)
        source = "policy"
        if self.phase == "preroll":
            a = yam.home_action()
            source = "human_video"
            hand_pos, grip = hand_step(self, self._hand["pos"], self._hand["attached"])
            self._hand["pos"] = hand_pos
            self.data.mocap_pos[self._hand_mocap] = hand_pos
            self._hand_grip = grip
        elif self.phase in ("cue", "delay") and getattr(self.task, "hold_until_go", False):
            a = yam.home_action()  # the interlock: the arms wait at home for the go lamp
        elif self.dagger or self.dagger_detect:
            a, source = self._dagger_filter(a)
        self.last_action = a
        self._apply_ctrl(a)
        self._maybe_push()
        for _ in range(yam.SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
            self._carry_parts()
        mujoco.mj_forward(self.model, self.data)
        self._update_task()
        self.t += 1
        self._phase_t += 1
        self._advance_phase()
        self._set_lights()
        mujoco.mj_forward(self.model, self.data)
        terminated = self.success or bool(self.failed)
        truncated = not terminated and self.t >= self.max_steps
        reward = 1.0 if self.success else 0.0
        obs = self._obs(is_first=False)
        return obs, reward, terminated, truncated, self._info(source)

    @property
    def max_steps(self) -> int:
        extra = (self._preroll_max if self.video_preroll else 0) + (
            self.task.perturb_steps if self.perturb else 0
        )
        extra += self.task.perturb_steps if self.dagger else 0  # time lost before a takeover
        return self.task.max_steps + extra

    @property
    def _preroll_max(self) -> int:
        return self.task.act_steps

    # --- phases, events ----------------------------------------------------------------

    def _advance_phase(self) -> None:
        if self.phase == "preroll":
            done = self.stages_completed >= len(self.layout.subgoals)
            if (
                done
                and self._hand.get("done_t", None) is not None
                and self.t - self._hand["done_t"] >= 3
            ) or (self._phase_t >= self._preroll_max):
                # The demonstration is over: the hand leaves and the table is set again.
                self._preroll_len = self.t
                self.data.mocap_pos[self._hand_mocap] = HAND_HIDDEN
                self._place_parts()
                self.stages_completed = 0
                self._inside = {}
                self._placed = []
                self._hand = {"pos": np.array([0.0, 0.0, 0.35]), "attached": -1}
                if self._act_layout is not None:  # the control: judged on the episode's own cue
                    self.layout, self._act_layout = self._act_layout, None
                self.phase, self._phase_t = "delay", 0
            elif done and "done_t" not in self._hand:
                self._hand["done_t"] = self.t
        elif self.phase == "cue" and self._phase_t >= self.task.cue_steps:
            self.phase, self._phase_t = "delay", 0
        elif self.phase == "delay" and self._phase_t >= self.task.delay_steps:
            self.phase, self._phase_t = "act", 0

    def _effectors(self):
        if self.phase == "preroll":
            return [("hand", self._hand["pos"], getattr(self, "_hand_grip", 1.0))]
        return [(s, self.ee_pos(s), self.gripper(s)) for s in yam.SIDES]

    def _update_task(self) -> None:
        for name, pos, grip in self._effectors():
            for i in range(self.task.n_pads):
                xy = self.layout.pads[i]
                r = np.hypot(pos[0] - xy[0], pos[1] - xy[1])
                was = self._inside.get((name, i), False)
                # Hysteresis: entering takes the touch zone, leaving takes a wider one.
                if was:
                    inside = r < TOUCH_RADIUS + 0.015 and pos[2] < TOUCH_HEIGHT + 0.02
                else:
                    inside = r < TOUCH_RADIUS and pos[2] < TOUCH_HEIGHT
                self._inside[(name, i)] = inside
                if inside and not was:
                    self._on_touch(i, name)
            if self.task.n_parts:
                self._grasp_release(name, pos, grip)
        if self.phase == "preroll":
            # The pre-roll demonstrates; its mistakes do not end the episode.
            self.failed = ""
            self.success = False
        elif self.stages_completed >= len(self.layout.subgoals) and not self.failed:
            self.success = True

    def _on_touch(self, pad: int, by: str) -> None:
        if self.phase not in ("act", "preroll"):
            self.failed = self.failed or f"touched pad {pad} before the go signal"
            return
        if self.phase == "act":
            self.touched.append(int(pad))
        sub = self.current_subgoal()
        if sub is not None and sub.kind == "touch" and sub.pad == pad:
            self.stages_completed += 1
        else:
            self.failed = (
                self.failed
                or f"{by} touched pad {pad}, expected {None if sub is None else sub.pad}"
            )

    def _attached_of(self, name: str) -> int:
        return self._hand["attached"] if name == "hand" else self.attached[name]

    def _set_attached(self, name: str, part: int) -> None:
        if name == "hand":
            self._hand["attached"] = part
        else:
            self.attached[name] = part

    def _grasp_release(self, name: str, pos: np.ndarray, grip: float) -> None:
        held = self._attached_of(name)
        if held < 0 and grip < 0.5:
            taken = {p for p in self.attached.values()} | {self._hand["attached"]}
            for i in range(self.task.n_parts):
                if i in taken or i in self._placed:
                    continue
                pp = self.part_pos(i)
                if np.linalg.norm(pp - pos) < GRASP_DIST:
                    self._set_attached(name, i)
                    self._attach_offset[name] = pp - pos
                    break
        elif held >= 0 and grip > 0.5:
            self._set_attached(name, -1)
            self._attach_offset.pop(name, None)
            pp = self.part_pos(held)
            for s in range(len(self.layout.sockets)):
                sx, sy = self.layout.sockets[s]
                if np.hypot(pp[0] - sx, pp[1] - sy) < SOCKET_TOL and pp[2] < T.PART_HALF + 0.02:
                    self._on_place(held, s)
                    break

    def _on_place(self, part: int, socket: int) -> None:
        a = self._part_qadr[part]
        self.data.qpos[a : a + 3] = [*self.layout.sockets[socket], T.PART_HALF]
        self.data.qpos[a + 3 : a + 7] = [1, 0, 0, 0]
        d = self._part_dadr[part]
        self.data.qvel[d : d + 6] = 0
        if self.phase not in ("act", "preroll"):
            self.failed = self.failed or "placed a part before the go signal"
            return
        sub = self.current_subgoal()
        if sub is not None and sub.part == part and sub.socket == socket:
            self.stages_completed += 1
            if self.task.handover and socket == len(self.layout.sockets) - 1:
                return  # on the handover spot, for the other arm to take
            self._placed.append(part)
            if (
                self.perturb
                and not self._removed
                and self._remove_at is None
                and self.phase == "act"
                and self.task.n_parts >= 2
            ):
                self._remove_at = self.t + 6
        else:
            self.failed = (
                self.failed
                or f"put part {part} into socket {socket}, "
                f"expected {None if sub is None else (sub.part, sub.socket)}"
            )

    def _carry_parts(self) -> None:
        for name, off in self._attach_offset.items():
            part = self._attached_of(name)
            pos = self._hand["pos"] if name == "hand" else self.data.site_xpos[self._site[name]]
            a = self._part_qadr[part]
            self.data.qpos[a : a + 3] = pos + off
            d = self._part_dadr[part]
            self.data.qvel[d : d + 6] = 0
        if self._attach_offset:
            mujoco.mj_kinematics(self.model, self.data)

    def _maybe_push(self) -> None:
        if not self.perturb or self.phase != "act":
            return
        if self.task.n_parts >= 2:
            if (
                self._remove_at is not None
                and not self._removed
                and self.t >= self._remove_at
                and self._placed
            ):
                part = self._placed.pop()
                self._removed = True
                self.removed_part = part
                # Back to the first subgoal of that part (its handover leg, if any).
                self.stages_completed = min(
                    i
                    for i, g in enumerate(self.layout.subgoals)
                    if g.kind == "place" and g.part == part
                )
                a = self._part_qadr[part]
                self.data.qpos[a : a + 3] = [*self.layout.parts[part], T.PART_HALF]
                self.data.qpos[a + 3 : a + 7] = [1, 0, 0, 0]
            return
        sub = self.current_subgoal()
        side = sub.side if sub is not None else "left"
        # Push only while the arm travels high, so the push itself touches nothing.
        if not self._pushed and self._phase_t >= self._push_at and self.ee_pos(side)[2] > 0.09:
            d = self._dadr[side]
            self.data.qvel[d[0]] += self._push_dir
            self.data.qvel[d[2]] += 0.5 * abs(self._push_dir)
            self._pushed = True

    def _dagger_filter(self, a: np.ndarray):
        if self.phase != "act":
            return a, "policy"
        if self._correcting and self.stages_completed > self._correct_until_stage:
            self._correcting = False
            self._bad = 0
        expert = self._corrector.act(self)
        if self._correcting:
            return expert, "correction"
        if self._heading_wrong(a, expert):
            if self.dagger_detect:
                self.detections += 1
                self._bad = 0
                return a, "policy"
            self._correcting = True
            self._correct_until_stage = self.stages_completed
            return expert, "correction"
        return a, "policy"

    def _heading_wrong(self, a: np.ndarray, expert: np.ndarray) -> bool:
        """The corrector's takeover rule: three steps in a row of too little progress toward
        the expert's goal or too far from the expert's target, or a wrong grasp at once."""
        goal = self._corrector.last_goal
        if goal is not None:
            side, g = goal
            k = yam.SIDES.index(side)
            sl = slice(7 * k, 7 * k + 6)
            ik = self.ik[side]
            base = ik.fk(self.last_action[sl])[0]
            p_e = ik.fk(expert[sl])[0]
            p_pi = ik.fk(a[sl])[0]
            prog_e = np.linalg.norm(base - g) - np.linalg.norm(p_e - g)
            prog_pi = np.linalg.norm(base - g) - np.linalg.norm(p_pi - g)
            bad = (prog_e > 0.003 and prog_pi < 0.5 * prog_e) or np.linalg.norm(p_pi - p_e) > 0.04
            self._bad = self._bad + 1 if bad else 0
            if abs(a[7 * k + 6] - expert[7 * k + 6]) > 0.5:
                self._bad = 3  # a wrong grasp or release cannot wait
        return self._bad >= 3

    # --- observations -------------------------------------------------------------------

    def state(self) -> np.ndarray:
        """Measured 14-D state (joints, grippers)."""
        out = np.zeros(yam.STATE_DIM, dtype=np.float32)
        for k, side in enumerate(yam.SIDES):
            out[7 * k : 7 * k + 6] = self.data.qpos[self._qadr[side]]
            out[7 * k + 6] = self.gripper(side)
        return out

    def render(self) -> np.ndarray:
        """uint8 ``[n_cams, H, W, 3]`` from the cameras, in order."""
        if self._renderer is None:
            return np.zeros(
                (len(self.cameras), self.image_size, self.image_size, 3), dtype=np.uint8
            )
        frames = []
        for cam in self.cameras:
            self._renderer.update_scene(self.data, camera=cam)
            frames.append(self._renderer.render())
        return np.stack(frames)

    def _obs(self, is_first: bool) -> dict:
        context_only = self.phase == "preroll" or (
            self.phase in ("cue", "delay") and getattr(self.task, "observe_until_go", False)
        )
        return {
            "images": self.render(),
            "state": np.zeros(yam.STATE_DIM, np.float32) if context_only else self.state(),
            "instruction": self.instruction,
            "is_first": bool(is_first),
            "context_only": context_only,
        }

    def _info(self, source: str) -> dict:
        stage = PHASE_STAGE[self.phase] + (self.stages_completed if self.phase == "act" else 0)
        return {
            "stage": int(stage),
            "phase": self.phase,
            "success": bool(self.success),
            "stages_completed": int(self.stages_completed if self.phase != "preroll" else 0),
            "failure": self.failed,
            "source": source,
            "applied_action": self.last_action.astype(np.float32),
            "t": self.t,
            # assemble with perturb: the part taken out (-1: none yet), and whether it is
            # back in its socket now
            "removed_part": int(self.removed_part),
            # dagger="detect": how often the takeover rule fired (nothing was taken over)
            "detections": int(self.detections),
            "reinstalled": bool(self.removed_part >= 0 and self.removed_part in self._placed),
        }

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
