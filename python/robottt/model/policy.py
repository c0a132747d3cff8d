"""RoboTTTPolicy: the VL encoder, the flow head and the temporal state, put together.

Training: ``forward(batch, state)`` runs one segment of T steps (the VL encoder batched
over all B·T frames, the head one step at a time, since each step's temporal state
comes from the step before) and returns the masked flow-matching loss and the state to
carry into the next segment (``state.detach()`` at a TBPTT boundary).

Inference: ``reset()``, then ``step(obs)`` per control step: K Euler evaluations, each
updating from the same W_t; the last evaluation's state becomes W_{t+1} (docs/design.md §3.4).
"""

from __future__ import annotations

from typing import Optional

import numpy as np
import torch
import torch.nn as nn

from . import flow_matching as fm
from .config import PolicyConfig
from .flow_head import FlowHead
from .state import PolicyState
from .vl_encoder import PAD_TOKEN, VLEncoder, tokenize

FLAGS = ("is_first", "context_only", "supervise", "valid")


def _normalization_tensors(normalization: Optional[dict], cfg: PolicyConfig) -> dict:
    dims = {"state": cfg.state_dim, "action": cfg.action_dim}
    if normalization is None:
        return {
            f"{k}_{s}": torch.full((n,), 0.0 if s == "mean" else 1.0)
            for k, n in dims.items()
            for s in ("mean", "std")
        }
    problems, out = [], {}
    for k, n in dims.items():
        for s in ("mean", "std"):
            try:
                v = torch.as_tensor(np.asarray(normalization[k][s], dtype=np.float32))
            except (KeyError, TypeError, ValueError) as e:
                problems.append(f"normalization[{k!r}][{s!r}] missing or not numeric ({e})")
                continue
            if v.shape != (n,):
                problems.append(
                    f"normalization[{k!r}][{s!r}] must have {n} values, got shape {tuple(v.shape)}"
                )
            elif not torch.isfinite(v).all() or (s == "std" and not (v > 0).all()):
                problems.append(
                    f"normalization[{k!r}][{s!r}] must be finite"
                    + (" and > 0" if s == "std" else "")
                )
            out[f"{k}_{s}"] = v
    if problems:
        raise ValueError("invalid normalization: " + "; ".join(problems))
    return out


class RoboTTTPolicy(nn.Module):
    """A RoboTTT policy; the state_dict names are those of docs/model.md.

    Args:
        cfg: the architecture.
        normalization: {"state": {"mean", "std"}, "action": {"mean", "std"}} lists in
            physical units, or None for identity. Kept as non-persistent buffers (not in the
            state_dict; the exporter writes ``policy.normalization`` to the metadata).
        inner_grad: "autograd" (the trainer's default, create_graph=True) or "hand" for the
            TTT inner gradient; inference without grad mode always uses the hand formula.
    """

    def __init__(
        self, cfg: PolicyConfig, normalization: Optional[dict] = None, inner_grad: str = "autograd"
    ):
        super().__init__()
        self.cfg = cfg
        self.vl = VLEncoder(cfg)
        self.head = FlowHead(cfg, inner_grad)
        for name, t in _normalization_tensors(normalization, cfg).items():
            self.register_buffer(name, t, persistent=False)
        self._state: Optional[PolicyState] = None
        self._compiled_evaluate = None
        # state_advance = "first" in training: the loss and τ = 0 evaluations of a step in one
        # pass over a doubled batch (True), or one after the other (False: the reference the
        # tests compare the one-pass result with).
        self.pair_in_one_pass = True
        # On steps that are context-only for every sequence the two evaluations are the same
        # (τ = 0, no state or action tokens): run one (True), or both (False: the reference).
        self.single_pass_on_context = True

    def compile_head(self) -> None:
        """Run the training forward's per-step head evaluation through ``torch.compile``.

        The same computation, fused: about 2x fewer seconds per TTT training step on the CPU
        (docs/training.md, "Speed"). Needs ``inner_grad = "hand"`` (a compiled graph cannot
        hold autograd's create_graph inner gradient). If compiling fails (no C++ compiler,
        an unsupported platform), a warning is printed once and the step runs eagerly.
        """
        if self.head.blocks and any(
            getattr(b.temporal, "inner_grad", "hand") != "hand" for b in self.head.blocks
        ):
            raise ValueError('compile_head needs the policy built with inner_grad="hand"')
        self._compiled_evaluate = torch.compile(self.head.evaluate, dynamic=False)

    def _evaluate(self, *args):
        if self._compiled_evaluate is not None and torch.is_grad_enabled():
            try:
                return self._compiled_evaluate(*args)
            # A compiler failure: fall back for good (real errors re-raise below).
            except Exception as e:
                import warnings

                warnings.warn(
                    f"torch.compile of the head failed ({type(e).__name__}: {str(e)[:300]}); "
                    "running eagerly",
                    stacklevel=2,
                )
                self._compiled_evaluate = None
        return self.head.evaluate(*args)

    # ---- normalization ------------------------------------------------------------------

    @property
    def normalization(self) -> dict:
        return {
            k: {
                "mean": getattr(self, f"{k}_mean").tolist(),
                "std": getattr(self, f"{k}_std").tolist(),
            }
            for k in ("state", "action")
        }

    @property
    def device(self) -> torch.device:
        return self.head.action_pos.device

    def normalize_state(self, q: torch.Tensor) -> torch.Tensor:
        return (q - self.state_mean) / self.state_std

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.action_mean) / self.action_std

    def unnormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_std + self.action_mean

    # ---- state --------------------------------------------------------------------------

    def initial_state(self, batch_size: int) -> PolicyState:
        """The state at an episode start: W0 (not detached), empty GDN/KV, empty history."""
        cfg, dev = self.cfg, self.device
        hist = None
        if cfg.hist_frames > 0:
            hist = torch.zeros(
                batch_size,
                cfg.hist_frames,
                cfg.n_cams,
                cfg.image_size,
                cfg.image_size,
                3,
                dtype=torch.uint8,
                device=dev,
            )
        return PolicyState(
            self.head.initial_states(batch_size),
            hist,
            torch.zeros(batch_size, dtype=torch.bool, device=dev),
            torch.zeros(batch_size, dtype=torch.long, device=dev),
        )

    def frames_with_history(
        self, images: torch.Tensor, history: Optional[torch.Tensor], history_valid: torch.Tensor
    ) -> tuple:
        """Frames fed to the VL encoder at one step and the history after it.

        # Shapes: images uint8 [B, C, Hi, Wi, 3], history [B, k, C, Hi, Wi, 3] → (frames
        [B, k+1, C, Hi, Wi, 3], history after the step). An empty history (after a reset)
        is filled with the current frame.
        """
        if history is None:
            return images[:, None], None
        k = history.shape[1]
        filled = images[:, None].expand_as(history)
        hist = torch.where(history_valid.view(-1, 1, 1, 1, 1, 1), history, filled)
        frames = torch.cat([images[:, None], hist], 1)
        return frames, frames[:, :k]

    # ---- training -----------------------------------------------------------------------

    def check_batch(self, batch: dict) -> tuple:
        cfg = self.cfg
        problems = []
        for key in ("images", "state", "actions", "lang_tokens", *FLAGS):
            if key not in batch:
                problems.append(f"batch is missing {key!r}")
        if problems:
            raise ValueError("invalid batch: " + "; ".join(problems))
        st = batch["state"]
        if st.dim() != 3 or st.shape[-1] != cfg.state_dim:
            raise ValueError(
                f"invalid batch: state must be [B, T, {cfg.state_dim}], got {tuple(st.shape)}"
            )
        B, T = st.shape[:2]
        s = cfg.image_size
        want = {
            "images": ((B, T, cfg.n_cams, s, s, 3), torch.uint8),
            "actions": ((B, T, cfg.horizon, cfg.action_dim), None),
            "tau": ((B, T), None),
            "noise": ((B, T, cfg.horizon, cfg.action_dim), None),
            "noise0": ((B, T, cfg.horizon, cfg.action_dim), None),
            **{f: ((B, T), torch.bool) for f in FLAGS},
        }
        for key, (shape, dtype) in want.items():
            if key not in batch or batch[key] is None:
                continue
            v = batch[key]
            if tuple(v.shape) != shape:
                problems.append(f"{key} must have shape {list(shape)}, got {list(v.shape)}")
            if dtype is not None and v.dtype != dtype:
                problems.append(f"{key} must be {dtype}, got {v.dtype}")
        lt = batch["lang_tokens"]
        if lt.dim() != 2 or lt.shape[0] != B or lt.shape[1] > cfg.max_lang_tokens:
            problems.append(
                f"lang_tokens must be [B={B}, L ≤ {cfg.max_lang_tokens}], got {list(lt.shape)}"
            )
        elif lt.dtype != torch.long:
            problems.append(f"lang_tokens must be int64, got {lt.dtype}")
        elif lt.numel() and ((lt < 0).any() or (lt > PAD_TOKEN).any()):
            problems.append("lang_tokens must lie in 0..256 (256 = pad)")
        elif lt.shape[1] > 1 and ((lt[:, :-1] == PAD_TOKEN) & (lt[:, 1:] != PAD_TOKEN)).any():
            problems.append("lang_tokens must be right-padded (no token after a pad)")
        if problems:
            raise ValueError("invalid batch: " + "; ".join(problems))
        return B, T

    def forward(
        self,
        batch: dict,
        state: Optional[PolicyState] = None,
        shared_tau: bool = False,
        generator: Optional[torch.Generator] = None,
    ) -> tuple:
        """One training segment: B episodes × T steps.

        Args:
            batch: see docs (images, state, actions, lang_tokens, is_first, context_only,
                supervise, valid; optional tau [B, T], noise [B, T, H, A] and, with
                state_advance = "first", noise0 [B, T, H, A] for the τ = 0 evaluation).
            state: the state entering the segment (None: ``initial_state(B)``).
            shared_tau: draw one τ per sequence instead of one per step (only when the
                batch carries no ``tau``; context-only steps always get τ = 0).
            generator: optional torch.Generator for the τ and noise drawn here.
        Returns:
            (loss, info, state after the segment). loss is the mean per-step MSE(v, u) over
            steps with supervise & valid & ~context_only (0 if there are none).
        """
        B, T = self.check_batch(batch)
        if state is None:
            state = self.initial_state(B)
        if state.batch_size != B:
            raise ValueError(f"state has batch_size {state.batch_size}, batch has {B}")
        ctx = batch["context_only"]
        loss_mask = batch["supervise"] & batch["valid"] & ~ctx
        tau, noise, x_tau, u = self._flow_inputs(batch, shared_tau, generator)
        cross, key_mask, hist, hv = self._encode_segment(batch, state)
        c, tokens, cross, key_mask, advance_first = self._step_inputs(
            batch, tau, x_tau, cross, key_mask, generator
        )
        v, blocks, steps = self._run_steps(batch, state, c, tokens, cross, key_mask, advance_first)
        loss, info = self._segment_loss(v, u, loss_mask, tau)
        return loss, info, PolicyState(blocks, hist, hv, steps)

    def _flow_inputs(self, batch: dict, shared_tau: bool, generator) -> tuple:
        """τ per step (0 on context-only steps), the noise, x_τ and the target velocity u
        (docs/design.md §3.6; sequence action forcing, §4)."""
        B, T = batch["is_first"].shape
        ctx = batch["context_only"]
        tau = batch.get("tau")
        if tau is None:
            tau = fm.sample_tau((B, 1) if shared_tau else (B, T), generator, self.device)
            tau = tau.expand(B, T)
        tau = torch.where(ctx, torch.zeros_like(tau), tau.float())
        noise = batch.get("noise")
        if noise is None:
            noise = torch.randn(batch["actions"].shape, generator=generator, device=self.device)
        actions = self.normalize_action(batch["actions"].float())
        return tau, noise, fm.interpolate(actions, noise, tau), fm.target_velocity(actions, noise)

    def _encode_segment(self, batch: dict, state: PolicyState) -> tuple:
        """The VL encoder over all B·T frames (with their history frames) at once: per-step
        cross-attention K/V of every block, the key mask, and the history carried out."""
        B, T = batch["is_first"].shape
        is_first, valid = batch["is_first"], batch["valid"]
        # Frames with history: a cheap loop of indexing, then the VL encoder over all B·T.
        frames, hist, hv = [], state.history, state.history_valid
        for t in range(T):
            hv_t = hv & ~is_first[:, t]
            f, new_hist = self.frames_with_history(batch["images"][:, t], hist, hv_t)
            frames.append(f)
            if hist is not None:
                keep = valid[:, t].view(-1, 1, 1, 1, 1, 1)
                hist = torch.where(keep, new_hist, hist)
            hv = torch.where(valid[:, t], torch.ones_like(hv), hv_t)
        frames = torch.stack(frames, 1).flatten(0, 1)
        lang = batch["lang_tokens"][:, None].expand(B, T, -1).flatten(0, 1)
        vl, key_mask = self.vl(frames, lang)
        # Per-step views by unbind (one backward op), not x[:, t] inside the loop: the backward
        # of each index op zero-fills a full [B, T, ...] gradient, O(T²) work per segment.
        cross = [
            list(zip(*(x.unflatten(0, (B, T)).unbind(1) for x in kv)))
            for kv in self.head.cross_kv(vl)
        ]
        return cross, key_mask.unflatten(0, (B, T)), hist, hv

    def _step_inputs(self, batch, tau, x_tau, cross, key_mask, generator) -> tuple:
        """Per-step time conditioning and tokens; with state_advance = "first" each doubled
        to [2B] with the τ = 0 evaluation in rows B..2B (docs/model.md)."""
        ctx = batch["context_only"]
        c = self.head.embed_time(tau).unbind(1)  # T × [B, D]
        q_norm = self.normalize_state(batch["state"].float())
        tokens = self.head.embed_tokens(q_norm, x_tau, tau, ctx).unbind(1)
        # state_advance = "first": the state is carried by an extra evaluation at τ = 0 whose
        # chunk input is fresh noise (as the first Euler evaluation at inference), so it holds
        # nothing of the noised ground truth x_τ; the loss evaluation reads from the same W_t
        # and its update is dropped. On context-only steps the two evaluations are the same.
        advance_first = self.cfg.state_advance == "first" and any(
            b.temporal is not None for b in self.head.blocks
        )
        # The two evaluations of a step run as one pass over a doubled batch [2B]: rows B..2B
        # are the τ = 0 evaluation. Every op is per sequence (the inner losses are summed over
        # the batch, docs/design.md §3.4), so this is the same computation with half the op count.
        if advance_first:
            noise0 = batch.get("noise0")
            if noise0 is None:
                noise0 = torch.randn(
                    batch["actions"].shape, generator=generator, device=self.device
                )
            zero = torch.zeros_like(tau)
            c0 = self.head.embed_time(zero).unbind(1)
            tokens0 = self.head.embed_tokens(q_norm, noise0, zero, ctx).unbind(1)
            c = [torch.cat(pair) for pair in zip(c, c0)]
            tokens = [torch.cat(pair) for pair in zip(tokens, tokens0)]
            cross = [
                [tuple(torch.cat([x, x]) for x in kv) for kv in per_block] for per_block in cross
            ]
            key_mask = torch.cat([key_mask, key_mask])
        return c, tokens, cross, key_mask, advance_first

    def _run_steps(self, batch, state, c, tokens, cross, key_mask, advance_first) -> tuple:
        """The head over the segment's steps in order, the temporal state carried from step
        to step (reset at is_first, kept on padding): v [B, T, H, A], the blocks' states and
        the step counters after the segment."""
        cfg = self.cfg
        is_first, valid = batch["is_first"], batch["valid"]
        B, T = is_first.shape
        init = self.initial_state(B)
        blocks, steps = state.blocks, state.steps
        velocities = []
        # Which steps reset or hold any sequence (one host sync per segment): the selects are
        # skipped where no sequence needs them, which leaves every value as it was.
        any_reset = is_first.any(0).tolist()
        any_hold = (~valid).any(0).tolist()
        all_hold = (~valid).all(0).tolist()
        # Steps context-only for every sequence: both evaluations of state_advance = "first"
        # are the same there (τ = 0, no state, no action tokens), so one is run.
        single = advance_first and self.single_pass_on_context
        all_ctx = batch["context_only"].all(0).tolist() if single else [False] * T
        for t in range(T):
            reset = is_first[:, t]
            if any_reset[t]:
                blocks = [
                    None if s is None else s.reset(reset, i) for s, i in zip(blocks, init.blocks)
                ]
                steps = torch.where(reset, torch.zeros_like(steps), steps)
            if all_hold[t]:
                # Padding for every sequence (a window past its episodes' ends): the state is
                # kept and the loss masks the step, so the evaluation is skipped; v = 0 there.
                velocities.append(None)
                continue
            kv_t = [kv[t] for kv in cross]
            v, new_blocks = self._evaluate_step(
                tokens[t], c[t], kv_t, key_mask[:, t], blocks, advance_first and not all_ctx[t], B
            )
            if any_hold[t]:
                hold = ~valid[:, t]
                new_blocks = [
                    None if n is None else n.keep(hold, o) for n, o in zip(new_blocks, blocks)
                ]
            blocks = new_blocks
            steps = steps + valid[:, t].long()
            velocities.append(v)
        done = next((x for x in velocities if x is not None), None)
        pad = torch.zeros(
            B,
            cfg.horizon,
            cfg.action_dim,
            device=self.device,
            dtype=done.dtype if done is not None else torch.float32,
        )
        v = torch.stack([pad if x is None else x for x in velocities], 1).float()  # [B, T, H, A]
        return v, blocks, steps

    def _evaluate_step(self, tokens, c, kv, key_mask, blocks, advance_first, B) -> tuple:
        """One step's evaluation: the loss evaluation's v and the state the step carries on
        (with state_advance = "first", the τ = 0 evaluation's update, rows B..2B)."""
        if advance_first and not self.pair_in_one_pass:
            v, _ = self._evaluate(
                tokens[:B], c[:B], [tuple(x[:B] for x in p) for p in kv], key_mask[:B], blocks
            )
            _, new_blocks = self._evaluate(
                tokens[B:], c[B:], [tuple(x[B:] for x in p) for p in kv], key_mask[B:], blocks
            )
            return v, new_blocks
        if advance_first:
            both = [None if s is None else s.doubled() for s in blocks]
            v, new_blocks = self._evaluate(tokens, c, kv, key_mask, both)
            return v[:B], [None if n is None else n.rows(B, 2 * B) for n in new_blocks]
        if tokens.shape[0] != B:  # the doubled inputs of a step whose two evaluations agree
            tokens, c, key_mask = tokens[:B], c[:B], key_mask[:B]
            kv = [tuple(x[:B] for x in p) for p in kv]
        return self._evaluate(tokens, c, kv, key_mask, blocks)

    def _segment_loss(self, v, u, loss_mask, tau) -> tuple:
        """The mean per-step MSE(v, u) over supervised steps, and the logged figures."""
        per_step = (v - u).pow(2).mean((-1, -2))
        n_sup = int(loss_mask.sum())
        loss = (per_step * loss_mask).sum() / max(n_sup, 1)
        gates = [
            torch.tanh(b.gate_alpha.detach()).abs().mean()
            for b in self.head.blocks
            if b.temporal is not None
        ]
        info = {
            "loss": float(loss.detach()),
            "n_supervised": n_sup,
            "per_step_mse": per_step.detach(),
            "tau": tau.detach(),
            "gate_abs_mean": float(torch.stack(gates).mean()) if gates else 0.0,
        }
        return loss, info

    # ---- inference ----------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the episode: the next step starts from W0."""
        self._state = None

    @property
    def inference_state(self) -> Optional[PolicyState]:
        """The batch-1 state after the last ``step``/``observe_context`` (None after reset)."""
        return self._state

    @inference_state.setter
    def inference_state(self, state: Optional[PolicyState]) -> None:
        if state is not None and state.batch_size != 1:
            raise ValueError(f"inference_state must have batch_size 1, got {state.batch_size}")
        self._state = state

    def _obs_tensors(self, obs: dict, context_only: bool) -> dict:
        cfg, dev = self.cfg, self.device
        problems = []
        for key in ("images", "instruction") + (() if context_only else ("state",)):
            if key not in obs:
                problems.append(f"obs is missing {key!r}")
        if problems:
            raise ValueError("invalid obs: " + "; ".join(problems))
        images = torch.as_tensor(np.asarray(obs["images"]))
        s = cfg.image_size
        if tuple(images.shape) != (cfg.n_cams, s, s, 3) or images.dtype != torch.uint8:
            problems.append(
                f"images must be uint8 [{cfg.n_cams}, {s}, {s}, 3], "
                f"got {images.dtype} {list(images.shape)}"
            )
        q = torch.zeros(cfg.state_dim)
        if not context_only:
            q = torch.as_tensor(np.asarray(obs["state"], dtype=np.float32))
            if tuple(q.shape) != (cfg.state_dim,):
                problems.append(f"state must have shape [{cfg.state_dim}], got {list(q.shape)}")
        noise = obs.get("noise")
        if noise is not None:
            noise = torch.as_tensor(np.asarray(noise, dtype=np.float32))
            if tuple(noise.shape) != (cfg.horizon, cfg.action_dim):
                problems.append(
                    f"noise must have shape [{cfg.horizon}, {cfg.action_dim}], "
                    f"got {list(noise.shape)}"
                )
        if not isinstance(obs["instruction"], str):
            problems.append("instruction must be a str")
        if problems:
            raise ValueError("invalid obs: " + "; ".join(problems))
        lang = torch.tensor(
            [tokenize(obs["instruction"], cfg.max_lang_tokens)], dtype=torch.long
        ).view(1, -1)
        return {
            "images": images[None].to(dev),
            "state": q[None].to(dev),
            "lang": lang.to(dev),
            "noise": None if noise is None else noise[None].to(dev),
            "is_first": bool(obs.get("is_first", False)),
        }

    def _begin_step(self, o: dict) -> tuple:
        """State entering the step (reset on is_first), the cross-attention keys/values and
        the key mask."""
        state = self._state if self._state is not None else self.initial_state(1)
        if o["is_first"] or self._state is None:
            state = state.reset(
                torch.ones(1, dtype=torch.bool, device=self.device), self.initial_state(1)
            )
        frames, hist = self.frames_with_history(o["images"], state.history, state.history_valid)
        vl, key_mask = self.vl(frames, o["lang"])
        return state, hist, self.head.cross_kv(vl), key_mask

    @torch.no_grad()
    def predict_chunk(self, obs: dict, trace: bool = False) -> tuple:
        """``step`` with a trace: (chunk [H, A] physical, list of (τ, x_τ, states) per evaluation).

        Every evaluation starts from the state entering the step; the last one's state is
        kept (the first one's with ``state_advance = "first"``). The trace (for tests) is
        empty unless ``trace``.
        """
        cfg = self.cfg
        o = self._obs_tensors(obs, context_only=False)
        state, hist, cross, key_mask = self._begin_step(o)
        q = self.normalize_state(o["state"])
        x = (
            o["noise"]
            if o["noise"] is not None
            else torch.randn(1, cfg.horizon, cfg.action_dim, device=self.device)
        )
        not_ctx = torch.zeros(1, dtype=torch.bool, device=self.device)
        K = cfg.num_inference_steps
        records, blocks, kept = [], state.blocks, None
        for tau_k in fm.euler_taus(K):
            tau = torch.full((1,), tau_k, device=self.device)
            tokens = self.head.embed_tokens(q, x, tau, not_ctx)
            v, blocks = self.head.evaluate(
                tokens, self.head.embed_time(tau), cross, key_mask, state.blocks
            )
            if kept is None and cfg.state_advance == "first":
                kept = blocks
            if trace:
                records.append((tau_k, x.clone(), blocks))
            x = x + v / K
        blocks = kept if kept is not None else blocks
        self._state = PolicyState(
            blocks, hist, torch.ones_like(state.history_valid), state.steps + 1
        )
        return self.unnormalize_action(x)[0].float().cpu().numpy(), records

    def step(self, obs: dict) -> np.ndarray:
        """One control step. obs: images uint8 [n_cams, Hi, Wi, 3], state [S] (physical),
        instruction str, is_first bool, optional noise x_0 [H, A]. Returns [H, A] physical."""
        return self.predict_chunk(obs)[0]

    @torch.no_grad()
    def observe_context(self, obs: dict) -> None:
        """A context-only step (e.g. a human-video frame): one evaluation at τ = 0 with the
        no_state / no_action tokens; the state advances, no action. obs: images, instruction,
        optional is_first."""
        cfg = self.cfg
        o = self._obs_tensors(obs, context_only=True)
        state, hist, cross, key_mask = self._begin_step(o)
        tau = torch.zeros(1, device=self.device)
        ctx = torch.ones(1, dtype=torch.bool, device=self.device)
        x = torch.zeros(1, cfg.horizon, cfg.action_dim, device=self.device)
        tokens = self.head.embed_tokens(o["state"], x, tau, ctx)
        _, blocks = self.head.evaluate(
            tokens, self.head.embed_time(tau), cross, key_mask, state.blocks
        )
        self._state = PolicyState(
            blocks, hist, torch.ones_like(state.history_valid), state.steps + 1
        )
