"""The training loop (docs/design.md §4), top to bottom: data → model → optimizer → windows →
checkpoint.

One optimizer step per window batch: sample B windows of T steps, draw τ and noise per
step (sequence action forcing), run TBPTT over segments of S steps with gradient
accumulation (robottt.train.tbptt), sum gradients over ranks, clip, AdamW step with the
learning rate of :func:`robottt.train.schedule.lr_at`. See docs/training.md.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import numpy as np
import torch

from robottt.data.episode import Episode
from robottt.data.windows import WindowSampler, build_samples, normalization_stats
from robottt.train import distributed as dist_util
from robottt.train.batch import n_supervised, to_batch, to_device
from robottt.train.checkpoint import load_checkpoint, save_checkpoint
from robottt.train.forcing import sample_forcing
from robottt.train.metrics import MetricsLog, plot_loss, read_jsonl
from robottt.train.schedule import lr_at
from robottt.train.tbptt import train_window
from robottt.train.validate import ValLog, split_episodes, validate

SYNTHETIC_TASKS = ("cue-memory",)
#: ``data`` naming a LeRobot v3.0 dataset directory instead of MCAP logs (docs/lerobot.md).
LEROBOT_PREFIX = "lerobot:"


@dataclass
class TrainConfig:
    """Arguments of one training run (the CLI flags of ``python -m robottt.train``)."""

    out: str
    data: Optional[str] = None
    synthetic: Optional[str] = None
    synthetic_episodes: int = 256
    synthetic_go_steps: Optional[int] = None
    config: str = "tiny"
    mixer: str = "ttt_mlp"
    config_overrides: dict = field(default_factory=dict)
    context: int = 32
    segment: int = 32
    steps: int = 1000
    batch_size: int = 8
    lr: float = 3e-4
    min_lr_ratio: float = 0.1
    warmup: int = 50
    weight_decay: float = 0.01
    betas: tuple = (0.9, 0.95)
    grad_clip: float = 1.0
    shared_tau: bool = False
    std_floor: float = 1e-2
    seed: int = 0
    device: str = "auto"
    amp: bool = True
    threads: int = 2
    # torch.compile the head's per-step evaluation, with the hand inner gradient (the same
    # math as autograd's, tested equal): docs/training.md, "Speed".
    compile: bool = False
    resume: bool = False
    # How recorded episodes become samples (robottt.data.windows.SAMPLE_MODES): the DAgger
    # arms of docs/studies.md train on one set of rollouts in three ways.
    samples: str = "as_recorded"
    # Start from this checkpoint's weights, config and normalization (a ckpt.pt), with a fresh
    # optimizer and LR plan: fine-tuning, e.g. the delay curriculum of docs/studies.md.
    init: Optional[str] = None
    # Hold out the dataset's last N episodes: validation loss and open-loop action error every
    # val_every steps (robottt.train.validate), for data without a simulator.
    val_episodes: int = 0
    val_every: int = 100
    # A LeRobot dataset's mapping (robottt.data.lerobot.mapping), for data = "lerobot:PATH".
    lerobot_mapping: Optional[str] = None
    ckpt_every: int = 200
    stop_after: Optional[int] = None
    progress: bool = True
    export: bool = True

    def __post_init__(self) -> None:
        problems = []
        if (self.data is None) == (self.synthetic is None):
            problems.append(
                "give exactly one of data (a directory of *.mcap, or lerobot:PATH) and synthetic"
            )
        if self.lerobot_mapping is not None and not str(self.data or "").startswith("lerobot:"):
            problems.append("lerobot_mapping is for data = lerobot:PATH")
        if self.val_episodes < 0 or self.val_every < 1:
            problems.append(
                f"val_episodes must be >= 0 and val_every >= 1, got {self.val_episodes}, "
                f"{self.val_every}"
            )
        if self.synthetic is not None and self.synthetic not in SYNTHETIC_TASKS:
            problems.append(f"synthetic must be one of {SYNTHETIC_TASKS}, got {self.synthetic!r}")
        for name in ("context", "segment", "steps", "batch_size", "synthetic_episodes", "threads"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.warmup < 0:
            problems.append(f"warmup must be >= 0, got {self.warmup}")
        if self.ckpt_every < 0:
            problems.append(f"ckpt_every must be >= 0 (0: only at the end), got {self.ckpt_every}")
        if not self.lr > 0:
            problems.append(f"lr must be > 0, got {self.lr}")
        if not self.grad_clip >= 0:
            problems.append(f"grad_clip must be >= 0 (0: off), got {self.grad_clip}")
        from robottt.data.windows import SAMPLE_MODES

        if self.samples not in SAMPLE_MODES:
            problems.append(f"samples must be one of {SAMPLE_MODES}, got {self.samples!r}")
        if self.stop_after is not None and self.stop_after < 1:
            problems.append(f"stop_after must be >= 1, got {self.stop_after}")
        self.betas = tuple(self.betas)
        if problems:
            raise ValueError("invalid training arguments: " + "; ".join(problems))

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["betas"] = list(self.betas)
        return d


# Recipe arguments that must match when resuming: changing them mid-run changes the run.
_RESUME_MUST_MATCH = (
    "config",
    "mixer",
    "context",
    "segment",
    "batch_size",
    "shared_tau",
    "seed",
    "synthetic",
    "samples",
    "val_episodes",
)
# ``init`` is not among them: it only seeds the weights of step 0, which a resumed run
# takes from its own checkpoint.


def load_episodes(
    cfg: TrainConfig, image_size: int, n_cams: int, state_dim: int, action_dim: int
) -> List[Episode]:
    """The dataset: a directory of MCAP logs, or a synthetic task shaped for the preset."""
    if cfg.synthetic == "cue-memory":
        from robottt.data.synthetic import cue_memory_dataset

        episodes, _ = cue_memory_dataset(
            cfg.synthetic_episodes,
            cfg.context,
            seed=cfg.seed,
            image_size=image_size,
            n_cams=n_cams,
            state_dim=state_dim,
            action_dim=action_dim,
            go_steps=cfg.synthetic_go_steps,
        )
        return episodes
    if cfg.data.startswith(LEROBOT_PREFIX):
        from robottt.data.lerobot import Mapping, load_lerobot
        from robottt.data.lerobot.read import default_cache_dir

        mapping = Mapping.load(cfg.lerobot_mapping) if cfg.lerobot_mapping else None
        return load_lerobot(
            cfg.data[len(LEROBOT_PREFIX) :],
            mapping,
            image_size=image_size,
            cache_dir=default_cache_dir(),
            progress=cfg.progress,
        )
    from robottt.data.dataset import load_episode_dir

    return load_episode_dir(cfg.data)


def data_overrides(episodes: List[Episode]) -> dict:
    """Config fields the dataset fixes: cameras, image size, state and action dims."""
    ep = episodes[0]
    _, n_cams, h, w, _ = ep.images.shape
    if h != w:
        raise ValueError(f"the model takes square images; the dataset's are {h}×{w}")
    return dict(
        n_cams=int(n_cams), image_size=int(h), state_dim=ep.state_dim, action_dim=ep.action_dim
    )


def make_optimizer(policy: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW; weight decay on matrices (dim ≥ 2), none on biases, norms, gates, vectors."""
    decay, no_decay = [], []
    for _, p in sorted(policy.named_parameters(), key=lambda kv: kv[0]):
        if p.requires_grad:
            (decay if p.dim() >= 2 else no_decay).append(p)
    groups = [
        {"params": decay, "weight_decay": cfg.weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=cfg.lr, betas=cfg.betas, eps=1e-8)


def draw_batch(
    sampler: WindowSampler,
    batch_size: int,
    policy_cfg,
    data_rng: np.random.Generator,
    forcing_gen: torch.Generator,
    tokenize,
    *,
    shared_tau: bool,
    rows: slice = slice(None),
) -> dict:
    """One step's batch: ``batch_size`` windows with τ and noise drawn (sequence action forcing).

    Every rank draws the same global batch and keeps its ``rows``: the data, τ and noise
    of a step do not depend on the number of ranks.
    """
    windows = sampler.sample(batch_size, data_rng)
    tau, noise = sample_forcing(
        batch_size,
        sampler.context,
        policy_cfg.horizon,
        policy_cfg.action_dim,
        shared=shared_tau,
        generator=forcing_gen,
    )
    batch = to_batch(
        windows, max_lang_tokens=policy_cfg.max_lang_tokens, tokenize=tokenize, rows=rows
    )
    batch["tau"], batch["noise"] = tau[rows], noise[rows]
    return batch


def _common_instruction(episodes: List[Episode]) -> Optional[str]:
    instr = {ep.instruction for ep in episodes}
    return instr.pop() if len(instr) == 1 else None


def train(cfg: TrainConfig) -> dict:
    """Run (or resume) a training run; returns a summary (final loss, step, paths, time)."""
    from robottt.model import PolicyConfig, RoboTTTPolicy, tokenize

    info = dist_util.init_distributed(cfg.device)
    try:
        return _train(cfg, info, PolicyConfig, RoboTTTPolicy, tokenize)
    finally:
        dist_util.shutdown(info)


@dataclass
class _Run:
    """What one training run carries from step to step (and into its checkpoint)."""

    policy: torch.nn.Module
    optimizer: torch.optim.Optimizer
    policy_cfg: object
    normalization: dict
    episodes: list
    val_episodes: list
    sampler: WindowSampler
    data_rng: np.random.Generator
    forcing_gen: torch.Generator
    step: int
    #: Training seconds so far, summed over every process that ran it (kept in the checkpoint).
    elapsed_s: float = 0.0

    def payload(self, cfg: TrainConfig) -> dict:
        """The resumable checkpoint (docs/training.md, "Outputs")."""
        return {
            "model": {k: v.detach().cpu() for k, v in self.policy.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            "config": self.policy_cfg.to_dict(),
            "normalization": self.normalization,
            "camera_names": list(self.episodes[0].camera_names),
            "instruction": _common_instruction(self.episodes),
            "train_args": cfg.to_dict(),
            "rng": {
                "data": self.data_rng.bit_generator.state,
                "forcing": self.forcing_gen.get_state(),
                "torch": torch.get_rng_state(),
            },
        }


def _load_resume(cfg: TrainConfig, ckpt_path: Path, info) -> Optional[dict]:
    """The checkpoint to resume from (None: start fresh); refuses a changed recipe."""
    resume = load_checkpoint(ckpt_path) if cfg.resume and ckpt_path.exists() else None
    if cfg.resume and resume is None and info.is_main:
        print(f"robottt.train: --resume given but {ckpt_path} does not exist; starting fresh")
    if resume is not None:
        # A checkpoint written before an argument existed ran with that argument's default.
        defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig)}
        saved = {**defaults, **resume["train_args"]}
        diff = [
            f"{k}: checkpoint {saved.get(k)!r}, now {getattr(cfg, k)!r}"
            for k in _RESUME_MUST_MATCH
            if saved.get(k) != getattr(cfg, k)
        ]
        if diff:
            raise ValueError("cannot resume with different recipe arguments: " + "; ".join(diff))
    return resume


def _init_from_safetensors(path: Path) -> dict:
    """An exported ``model.safetensors`` as ``init`` reads a ``ckpt.pt``: the weights, the
    config and the normalization (the export holds the checkpoint's weights exactly)."""
    from robottt.export import load_safetensors

    policy = load_safetensors(path)
    # the statistics as the policy holds them (float32), as every later export writes them
    return {
        "config": policy.cfg.to_dict(),
        "normalization": policy.normalization,
        "model": policy.state_dict(),
    }


def _load_init(cfg: TrainConfig) -> Optional[dict]:
    """The checkpoint a fresh run starts its weights from (``init``), checked against the recipe."""
    if cfg.init is None:
        return None
    path = Path(cfg.init)
    if not path.is_file():
        raise ValueError(f"init checkpoint {path} does not exist")
    init = _init_from_safetensors(path) if path.suffix == ".safetensors" else load_checkpoint(path)
    saved = init["config"]
    if saved.get("mixer") != cfg.mixer:
        raise ValueError(
            f"init checkpoint {path} is a {saved.get('mixer')!r} policy, "
            f"this run trains {cfg.mixer!r}"
        )
    differ = {
        k: (saved.get(k), v)
        for k, v in cfg.config_overrides.items()
        if k in saved and saved.get(k) != v
    }
    if differ:
        raise ValueError(f"init checkpoint {path} has another config (saved, asked): {differ}")
    return init


def _start_run(cfg: TrainConfig, info, resume, PolicyConfig, RoboTTTPolicy) -> _Run:
    """Data, model config, model, optimizer and RNGs, fresh or restored from ``resume``."""
    init = _load_init(cfg) if resume is None else None
    saved = (resume or init or {}).get("config")
    preset = (
        PolicyConfig.from_dict(saved)
        if saved is not None
        else PolicyConfig.preset(cfg.config, **{"mixer": cfg.mixer, **cfg.config_overrides})
    )
    loaded = load_episodes(
        cfg, preset.image_size, preset.n_cams, preset.state_dim, preset.action_dim
    )
    train_eps, val_eps = split_episodes(loaded, cfg.val_episodes)
    episodes = build_samples(train_eps, cfg.samples)
    val_episodes = build_samples(val_eps, cfg.samples) if val_eps else []
    if resume is not None or init is not None:
        policy_cfg = PolicyConfig.from_dict((resume or init)["config"])
        normalization = (resume or init)["normalization"]
    else:
        policy_cfg = PolicyConfig.preset(
            cfg.config, **{"mixer": cfg.mixer, **cfg.config_overrides, **data_overrides(episodes)}
        )
        normalization = normalization_stats(episodes, std_floor=cfg.std_floor)
    mismatch = {k: v for k, v in data_overrides(episodes).items() if getattr(policy_cfg, k) != v}
    if mismatch:
        raise ValueError(f"the dataset does not fit the checkpoint's config: {mismatch}")
    sampler = WindowSampler(episodes, cfg.context, policy_cfg.horizon)

    torch.manual_seed(cfg.seed)
    policy = RoboTTTPolicy(
        policy_cfg, normalization=normalization, inner_grad="hand" if cfg.compile else "autograd"
    ).to(info.device)
    if cfg.compile:
        policy.compile_head()
    run = _Run(
        policy=policy,
        optimizer=make_optimizer(policy, cfg),
        policy_cfg=policy_cfg,
        normalization=normalization,
        episodes=episodes,
        val_episodes=val_episodes,
        sampler=sampler,
        data_rng=np.random.default_rng(cfg.seed),
        forcing_gen=torch.Generator().manual_seed(cfg.seed + 1),
        step=0,
    )
    if init is not None:
        policy.load_state_dict(init["model"])
    if resume is not None:
        policy.load_state_dict(resume["model"])
        run.optimizer.load_state_dict(resume["optimizer"])
        run.step = int(resume["step"])
        run.elapsed_s = float(resume.get("elapsed_s", 0.0))  # older checkpoints: not kept
        run.data_rng.bit_generator.state = resume["rng"]["data"]
        run.forcing_gen.set_state(resume["rng"]["forcing"])
        torch.set_rng_state(resume["rng"]["torch"])
    dist_util.broadcast_module(policy, info)
    policy.train()
    return run


def _optimizer_step(run: _Run, cfg: TrainConfig, info, tokenize, rows, autocast) -> dict:
    """One optimizer step on a fresh batch (docs/training.md, "The recipe"): the loss, the
    gradient norm and the supervised-step count, all ranks reduced."""
    lr = lr_at(
        run.step,
        base_lr=cfg.lr,
        warmup_steps=cfg.warmup,
        total_steps=cfg.steps,
        min_lr_ratio=cfg.min_lr_ratio,
    )
    for group in run.optimizer.param_groups:
        group["lr"] = lr
    batch = draw_batch(
        run.sampler,
        cfg.batch_size,
        run.policy_cfg,
        run.data_rng,
        run.forcing_gen,
        tokenize,
        shared_tau=cfg.shared_tau,
        rows=rows,
    )
    batch = to_device(batch, info.device)
    n_total = int(dist_util.all_reduce_sum(torch.tensor(float(n_supervised(batch))), info).item())

    run.optimizer.zero_grad(set_to_none=True)
    res = train_window(
        run.policy,
        batch,
        segment=cfg.segment,
        n_supervised_total=n_total,
        shared_tau=cfg.shared_tau,
        autocast=autocast,
    )
    dist_util.all_reduce_grads(run.policy, info)
    params = [p for p in run.policy.parameters() if p.grad is not None]
    if cfg.grad_clip > 0:
        grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
    else:
        grad_norm = (
            float(torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params])))
            if params
            else 0.0
        )
    if not math.isfinite(grad_norm):
        raise FloatingPointError(
            f"step {run.step}: gradient norm is {grad_norm}; stopping (lower --lr?)"
        )
    run.optimizer.step()
    run.step += 1
    loss = float(
        dist_util.all_reduce_sum(torch.tensor(res["loss"], dtype=torch.float64), info).item()
    )
    return {"loss": loss, "lr": lr, "grad_norm": grad_norm, "n_supervised": n_total}


def _finish(run: _Run, cfg: TrainConfig, out: Path, ckpt_path: Path, summary: dict) -> None:
    """The last checkpoint, the loss plot, the exported safetensors and summary.json."""
    save_checkpoint(ckpt_path, run.payload(cfg))
    records = read_jsonl(out / "metrics.jsonl")
    if records:
        pc = run.policy_cfg
        plot_loss(
            records,
            out / "loss.png",
            title=f"{pc.name} {pc.mixer} T={cfg.context} S={cfg.segment}",
            val=read_jsonl(out / "val.jsonl") if run.val_episodes else None,
        )
    if cfg.export:
        from robottt.export import export_checkpoint

        export_checkpoint(ckpt_path, out / "model.safetensors")
        summary["safetensors"] = str(out / "model.safetensors")
    with open(out / "summary.json", "w") as f:
        json.dump(summary, f, indent=2)


def _train(cfg: TrainConfig, info, PolicyConfig, RoboTTTPolicy, tokenize) -> dict:
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    ckpt_path = out / "ckpt.pt"
    if cfg.batch_size % info.world_size != 0:
        raise ValueError(
            f"batch_size {cfg.batch_size} must be divisible by the {info.world_size} ranks"
        )
    resume = _load_resume(cfg, ckpt_path, info)
    run = _start_run(cfg, info, resume, PolicyConfig, RoboTTTPolicy)

    use_amp = cfg.amp and info.device.type == "cuda"
    # bf16 autocast on GPU; the policy keeps its fast-weight state in float32 (docs/design.md §4).
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if use_amp else None
    local_b = cfg.batch_size // info.world_size
    rows = slice(info.rank * local_b, (info.rank + 1) * local_b)
    resumed_at = run.step if resume is not None else None
    metrics = MetricsLog(out, resume_step=resumed_at) if info.is_main else None
    val_log = ValLog(out, resumed_at) if info.is_main and run.val_episodes else None
    end = cfg.steps if cfg.stop_after is None else min(cfg.steps, run.step + cfg.stop_after)
    bar = None
    if cfg.progress and info.is_main:
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=run.step, desc="train", dynamic_ncols=True)

    # Seconds count on from the checkpoint's: a resumed run reports its whole training time.
    t_start = time.perf_counter() - run.elapsed_s
    t_last, last_loss, summary_val = time.perf_counter(), float("nan"), None
    while run.step < end:
        rec = _optimizer_step(run, cfg, info, tokenize, rows, autocast)
        last_loss = rec["loss"]
        now = time.perf_counter()
        sps = 1.0 / max(1e-9, now - t_last)
        t_last = now
        run.elapsed_s = now - t_start
        if info.is_main:
            metrics.write({"step": run.step, **rec, "steps_per_s": sps, "elapsed_s": run.elapsed_s})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(
                    loss=f"{last_loss:.4f}", lr=f"{rec['lr']:.2e}", steps_s=f"{sps:.2f}"
                )
            if val_log is not None and (run.step % cfg.val_every == 0 or run.step == cfg.steps):
                val = validate(
                    run.policy,
                    run.val_episodes,
                    context=cfg.context,
                    segment=cfg.segment,
                    tokenize=tokenize,
                )
                val_log.write({"step": run.step, **val})
                summary_val = val
                if bar is not None:
                    bar.write(
                        f"step {run.step}: val loss {val['val_loss']:.4f}, open-loop action "
                        f"error {val['val_action_err']:.4f}"
                    )
            if cfg.ckpt_every and run.step % cfg.ckpt_every == 0 and run.step < end:
                save_checkpoint(ckpt_path, run.payload(cfg))
    if bar is not None:
        bar.close()

    summary = {
        "step": run.step,
        "final_loss": last_loss,
        "seconds": time.perf_counter() - t_start,
        "ckpt": str(ckpt_path),
        "out": str(out),
    }
    if summary_val is not None:
        summary["val"] = summary_val
    if info.is_main:
        _finish(run, cfg, out, ckpt_path, summary)
    return summary
