"""One control step of a RoboTTTPolicy as an ONNX graph, run by ONNX Runtime on the CPU.

A peer of the Rust engine for benchmarks (benches/onnx_step.py) and a check that the step is
a pure function of its inputs: the same K Euler evaluations as ``RoboTTTPolicy.predict_chunk``.

Graph inputs, in this order (no batch axis; the shapes of ``PolicyState.to_flat_dict()``):

- ``images`` uint8 [n_cams, Hi, Wi, 3];
- ``state`` float32 [S], **physical** units (normalized inside the graph);
- ``lang_tokens`` int64 [L], 1 ≤ L ≤ max_lang_tokens (dynamic axis), from :func:`lang_tokens`
  (the model's byte tokenizer ``vl_encoder.tokenize``; an empty instruction is one pad token,
  which the key mask drops, so the result is the same);
- ``noise`` float32 [H, A], x_0 in normalized units;
- the temporal state, :func:`state_names` order: the ``to_flat_dict()`` names (fast weights
  ``head.blocks.{i}.temporal.*``, then ``vl.history`` when hist_frames > 0), then, when
  hist_frames > 0, ``vl.history_valid`` bool [], and last ``steps`` int64 [].

Graph outputs: ``actions`` float32 [H, A] (physical units), then every state tensor after the
step, named with the suffix ``.next`` (``head.blocks.0.temporal.W1.next``), same order.

The episode reset (``is_first``) is not in the graph: the caller feeds :func:`initial_state`
instead of the carried state, so the graph has no data-dependent branch. The growing KV cache
of mixer ``kv_attention`` has no fixed shape, so that mixer is not supported.

    from robottt.onnx_step import OrtStepper, export_step, initial_state
    export_step(policy, "step.onnx")
    stepper = OrtStepper("step.onnx", initial_state(policy), threads=1)
    chunk = stepper.step(obs)          # obs as for RoboTTTPolicy.step
"""

from __future__ import annotations

import contextlib
import copy
import json
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Optional, Union

import numpy as np
import torch
import torch.nn as nn

from .model import flow_matching as fm
from .model.state import KVState, PolicyState
from .model.vl_encoder import PAD_TOKEN, tokenize

OBS_INPUTS = ("images", "state", "lang_tokens", "noise")
NEXT = ".next"
DEFAULT_OPSET = 17
KEY_CONFIG = "robottt.config"


def lang_tokens(instruction: str, max_len: int) -> np.ndarray:
    """int64 [L] byte tokens of ``instruction``; at least one (a pad) so L is never 0."""
    return np.asarray(tokenize(instruction, max_len) or [PAD_TOKEN], dtype=np.int64)


def initial_state(policy) -> dict:
    """The state at an episode start as {name: ndarray}, in graph input order."""
    st = policy.initial_state(1)
    out = {k: np.ascontiguousarray(v.cpu().numpy()) for k, v in st.to_flat_dict().items()}
    if st.history is not None:  # without a history the flag is unused (and not a graph input)
        out["vl.history_valid"] = np.array(False)
    out["steps"] = np.array(0, dtype=np.int64)
    return out


def state_names(policy) -> list:
    return list(initial_state(policy))


class PolicyStep(nn.Module):
    """One control step of ``policy`` as a pure function (see the module docstring)."""

    def __init__(self, policy):
        super().__init__()
        template = policy.initial_state(1)
        if any(isinstance(b, KVState) for b in template.blocks):
            raise ValueError("kv_attention's cache grows every step: no fixed-shape ONNX state")
        self.policy = policy
        self._template = template
        self.state_names = state_names(policy)

    def _unflatten(self, flat) -> PolicyState:
        it = iter(flat)
        t = self._template
        blocks = [
            None if s is None else replace(s, **{k: next(it)[None] for k in s.tensors()})
            for s in t.blocks
        ]
        if t.history is None:
            return PolicyState(blocks, None, t.history_valid, next(it)[None])
        return PolicyState(blocks, next(it)[None], next(it)[None], next(it)[None])

    @staticmethod
    def _flatten(st: PolicyState) -> list:
        out = [v[0] for s in st.blocks if s is not None for v in s.tensors().values()]
        if st.history is not None:
            out += [st.history[0], st.history_valid[0]]
        return out + [st.steps[0]]

    def forward(self, images, state, tokens, noise, *flat_state):
        p = self.policy
        cfg = p.cfg
        st = self._unflatten(flat_state)
        frames, hist = p.frames_with_history(images[None], st.history, st.history_valid)
        vl, key_mask = p.vl(frames, tokens[None])
        cross = p.head.cross_kv(vl)
        q = p.normalize_state(state[None])
        x = noise[None]
        not_ctx = torch.zeros(1, dtype=torch.bool)
        K = cfg.num_inference_steps
        blocks, kept = st.blocks, None
        # The K evaluations are unrolled at trace time: τ_k are constants of the graph.
        for tau_k in fm.euler_taus(K):
            tau = torch.full((1,), tau_k)
            tok = p.head.embed_tokens(q, x, tau, not_ctx)
            v, blocks = p.head.evaluate(tok, p.head.embed_time(tau), cross, key_mask, st.blocks)
            if kept is None and cfg.state_advance == "first":
                kept = blocks
            x = x + v / K
        blocks = kept if kept is not None else blocks
        new = PolicyState(blocks, hist, torch.ones_like(st.history_valid), st.steps + 1)
        return (p.unnormalize_action(x)[0], *self._flatten(new))


def _unit_lower_solve(A, B, *, upper=False, left=True, unitriangular=False, out=None):
    """A⁻¹B for A = I + N, N strictly lower [n, n]: (I − N)(I + N²)(I + N⁴)… (N^n = 0)."""
    if upper or not left or not unitriangular or out is not None:
        raise NotImplementedError("only the unit lower-triangular left solve of gdn.py")
    n = int(A.shape[-1])  # static: the tokens of one step
    eye = torch.eye(n, dtype=A.dtype)
    P = eye - A  # −N
    inv = eye + P
    # After m squarings inv = Σ_{k < 2^(m+1)} (−N)^k; powers up to n − 1 are needed.
    for _ in range((n - 1).bit_length() - 1):
        P = P @ P
        inv = inv + inv @ P
    return inv @ B


@contextlib.contextmanager
def _onnx_friendly():
    """Tracing only: swap in the nilpotent-series solve for GDN's chunk form (gdn.py,
    ``gated_delta_chunk``), as the TorchScript exporter has no ONNX symbolic for
    ``aten::linalg_solve_triangular`` (UnsupportedOperatorError). Not thread-safe."""
    original = torch.linalg.solve_triangular
    torch.linalg.solve_triangular = _unit_lower_solve
    try:
        yield
    finally:
        torch.linalg.solve_triangular = original


def export_step(policy, path: Union[str, Path], opset: int = DEFAULT_OPSET) -> Path:
    """Write ``policy``'s control step as an ONNX graph (float32, CPU) to ``path``.

    Traced without grad mode, so the TTT mixers take their hand inner gradient whatever
    ``inner_grad`` the policy was built with. Returns ``path``.
    """
    import onnx

    policy = copy.deepcopy(policy).cpu().float().eval()  # the caller's policy is left as it is
    cfg = policy.cfg
    model = PolicyStep(policy)
    s = cfg.image_size
    example = (
        torch.zeros(cfg.n_cams, s, s, 3, dtype=torch.uint8),
        torch.zeros(cfg.state_dim),
        torch.from_numpy(lang_tokens("pick", cfg.max_lang_tokens)),
        torch.zeros(cfg.horizon, cfg.action_dim),
        *(torch.from_numpy(v) for v in initial_state(policy).values()),
    )
    path = Path(path)
    # TorchScript exporter (dynamo=False): a plain trace (no control flow) is all it takes; the
    # dynamo exporter needs onnxscript, which this venv does not have.
    with torch.no_grad(), _onnx_friendly(), warnings.catch_warnings():
        # Sizes read as Python numbers (head_dim, tokens per step) are static; only L is
        # dynamic and only sliced by (tests/python/test_onnx_step.py varies it).
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings(
            "ignore", "You are using the legacy TorchScript", DeprecationWarning
        )
        torch.onnx.export(
            model,
            example,
            str(path),
            dynamo=False,
            opset_version=opset,
            input_names=[*OBS_INPUTS, *model.state_names],
            output_names=["actions", *(n + NEXT for n in model.state_names)],
            dynamic_axes={"lang_tokens": {0: "n_lang"}},
            do_constant_folding=True,
        )
    proto = onnx.load(str(path))
    onnx.helper.set_model_props(proto, {KEY_CONFIG: cfg.to_json()})
    onnx.save(proto, str(path))
    return path


class OrtStepper:
    """Runs an :func:`export_step` graph step by step with ONNX Runtime (CPU).

    The state lives in two sets of OrtValues bound by two IO bindings made once: step t reads
    one set and writes the other, so the fast weights never pass through numpy between steps.
    """

    def __init__(
        self,
        path: Union[str, Path],
        init_state: dict,
        threads: int = 1,
        seed: Optional[int] = None,
    ):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1  # sequential execution: no pool for parallel nodes
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        self.options = so
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.config = json.loads(meta[KEY_CONFIG])
        names = [i.name for i in self.session.get_inputs()][len(OBS_INPUTS) :]
        if list(init_state) != names:
            raise ValueError(f"init_state names {list(init_state)} != graph state {names}")
        self.state_names = names
        self._init = {k: np.array(v, order="C") for k, v in init_state.items()}
        self._rng = np.random.default_rng(seed)

        def buffers():
            return {
                k: ort.OrtValue.ortvalue_from_shape_and_type(v.shape, v.dtype, "cpu", 0)
                for k, v in self._init.items()
            }

        H, A = self.config["horizon"], self.config["action_dim"]
        self._actions = ort.OrtValue.ortvalue_from_shape_and_type([H, A], np.float32, "cpu", 0)
        self._bufs = [buffers(), buffers()]
        self._bindings = []
        for src, dst in ((0, 1), (1, 0)):
            io = self.session.io_binding()
            for k in names:
                io.bind_ortvalue_input(k, self._bufs[src][k])
                io.bind_ortvalue_output(k + NEXT, self._bufs[dst][k])
            io.bind_ortvalue_output("actions", self._actions)
            self._bindings.append(io)
        self._cur = 0
        self._tokens: tuple = ("", lang_tokens("", self.config["max_lang_tokens"]))
        self.reset()

    def reset(self) -> None:
        """Forget the episode: the next step starts from the initial state."""
        for k, v in self._init.items():
            self._bufs[self._cur][k].update_inplace(v)

    def step(self, obs: dict) -> np.ndarray:
        """One control step (obs as for ``RoboTTTPolicy.step``); returns [H, A] physical."""
        cfg = self.config
        if obs.get("is_first", False):
            self.reset()
        images = np.ascontiguousarray(obs["images"])
        if images.dtype != np.uint8:
            raise ValueError(f"images must be uint8, got {images.dtype}")
        state = np.ascontiguousarray(obs["state"], dtype=np.float32)
        noise = obs.get("noise")
        if noise is None:
            noise = self._rng.standard_normal((cfg["horizon"], cfg["action_dim"]), np.float32)
        noise = np.ascontiguousarray(noise, dtype=np.float32)
        if self._tokens[0] != obs["instruction"]:  # tokenize once per instruction
            self._tokens = (
                obs["instruction"],
                lang_tokens(obs["instruction"], cfg["max_lang_tokens"]),
            )
        io = self._bindings[self._cur]
        for name, arr in zip(OBS_INPUTS, (images, state, self._tokens[1], noise)):
            io.bind_cpu_input(name, arr)
        self.session.run_with_iobinding(io)
        self._cur = 1 - self._cur
        return self._actions.numpy().copy()

    def load_state(self, flat: dict) -> None:
        """Continue from a given state ({name: array}, :func:`state_names`; e.g. the Rust
        engine's ``state_tensors()`` plus ``steps``): the next step reads it."""
        missing = [k for k in self.state_names if k not in flat]
        if missing:
            raise ValueError(f"state without {missing}")
        for k in self.state_names:
            v = np.asarray(flat[k], dtype=self._init[k].dtype, order="C")
            if v.shape != self._init[k].shape:
                raise ValueError(f"state {k}: shape {v.shape}, the graph's {self._init[k].shape}")
            self._bufs[self._cur][k].update_inplace(v)

    def state_tensors(self) -> dict:
        """The state after the last step as {name: ndarray} (copies)."""
        return {k: v.numpy().copy() for k, v in self._bufs[self._cur].items()}
