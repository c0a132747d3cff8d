"""PolicyConfig: the architecture of a RoboTTT policy (docs/model.md, "Configuration").

The field names are the keys of the checkpoint's ``robottt.config`` JSON, which the Rust
engine reads; keep them identical to docs/model.md.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from typing import Optional

MIXERS = ("ttt_mlp", "ttt_linear", "gdn", "kv_attention", "none")

# docs/design.md §3.5b; every other field keeps its default.
PRESETS = {
    "tiny": dict(
        d_model=128,
        n_heads=4,
        vl_layers=2,
        dit_blocks=2,
        n_registers=4,
        n_cams=1,
        image_size=48,
        patch_size=8,
    ),
    "small": dict(
        d_model=256,
        n_heads=4,
        vl_layers=2,
        dit_blocks=4,
        n_registers=4,
        n_cams=3,
        image_size=64,
        patch_size=8,
    ),
    "base": dict(
        d_model=512,
        n_heads=8,
        vl_layers=4,
        dit_blocks=8,
        n_registers=8,
        n_cams=3,
        image_size=128,
        patch_size=16,
    ),
}


@dataclass
class PolicyConfig:
    """Architecture of the policy; defaults are the ``tiny`` preset.

    Validates itself on construction and raises ``ValueError`` naming every bad field.
    """

    name: str = "tiny"
    d_model: int = 128
    n_heads: int = 4
    vl_layers: int = 2
    dit_blocks: int = 2
    n_registers: int = 4
    horizon: int = 16
    num_inference_steps: int = 4
    n_cams: int = 1
    image_size: int = 48
    patch_size: int = 8
    state_dim: int = 14
    action_dim: int = 14
    max_lang_tokens: int = 48
    mlp_ratio: int = 4
    mixer: str = "ttt_mlp"
    hist_frames: int = 0
    gate_init: float = 0.1
    ttt_base_lr: Optional[float] = None
    ttt_qk_l2_norm: bool = False
    ttt_use_gate: bool = True
    gdn_a_init: list = field(default_factory=lambda: [0.01, 0.11])
    ln_eps: float = 1e-6
    # Which denoising evaluation's update becomes the next step's state (docs/model.md,
    # "When the state advances"): "last" (docs/design.md §3.4: the K-th evaluation's) or "first"
    # (the τ = 0 evaluation's, whose chunk input is the noise alone, so the state carries
    # what the policy observed and none of the chunk it is denoising; training then runs
    # one extra τ = 0 evaluation per step to carry the state).
    state_advance: str = "last"

    def __post_init__(self) -> None:
        problems = []
        if not isinstance(self.name, str) or not self.name:
            problems.append(f"name must be a non-empty string, got {self.name!r}")
        positive = (
            "d_model",
            "n_heads",
            "vl_layers",
            "dit_blocks",
            "horizon",
            "num_inference_steps",
            "n_cams",
            "image_size",
            "patch_size",
            "state_dim",
            "action_dim",
            "max_lang_tokens",
            "mlp_ratio",
        )
        for f in positive:
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                problems.append(f"{f} must be a positive integer, got {v!r}")
        for f in ("n_registers", "hist_frames"):
            v = getattr(self, f)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                problems.append(f"{f} must be a non-negative integer, got {v!r}")
        if not problems:
            if self.d_model % self.n_heads != 0:
                problems.append(
                    f"d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})"
                )
            if self.d_model % 2 != 0:
                problems.append(f"d_model ({self.d_model}) must be even (sinusoidal τ embedding)")
            if self.image_size % self.patch_size != 0:
                problems.append(
                    f"image_size ({self.image_size}) must be divisible by "
                    f"patch_size ({self.patch_size})"
                )
        if self.mixer not in MIXERS:
            problems.append(f"mixer must be one of {MIXERS}, got {self.mixer!r}")
        if isinstance(self.gate_init, bool) or not isinstance(self.gate_init, (int, float)):
            problems.append(f"gate_init must be a number, got {self.gate_init!r}")
        if self.ttt_base_lr is not None and (
            isinstance(self.ttt_base_lr, bool)
            or not isinstance(self.ttt_base_lr, (int, float))
            or not self.ttt_base_lr > 0
        ):
            problems.append(
                f"ttt_base_lr must be null or a positive number, got {self.ttt_base_lr!r}"
            )
        for f in ("ttt_qk_l2_norm", "ttt_use_gate"):
            if not isinstance(getattr(self, f), bool):
                problems.append(f"{f} must be a bool, got {getattr(self, f)!r}")
        a = self.gdn_a_init
        if (
            not isinstance(a, (list, tuple))
            or len(a) != 2
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in a)
            or not 0 < a[0] < a[1]
        ):
            problems.append(f"gdn_a_init must be [lo, hi] with 0 < lo < hi, got {a!r}")
        else:
            self.gdn_a_init = [float(a[0]), float(a[1])]
        if self.state_advance not in ("last", "first"):
            problems.append(f"state_advance must be 'last' or 'first', got {self.state_advance!r}")
        if (
            isinstance(self.ln_eps, bool)
            or not isinstance(self.ln_eps, (int, float))
            or not self.ln_eps > 0
        ):
            problems.append(f"ln_eps must be a positive number, got {self.ln_eps!r}")
        if problems:
            raise ValueError("invalid PolicyConfig: " + "; ".join(problems))

    @property
    def head_dim(self) -> int:
        return self.d_model // self.n_heads

    @property
    def n_patches(self) -> int:
        """Patches per camera and frame."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def n_tokens(self) -> int:
        """Tokens of one head evaluation: state, registers, actions."""
        return 1 + self.n_registers + self.horizon

    @property
    def base_lr(self) -> float:
        """The TTT inner learning rate base, with the null default resolved."""
        if self.ttt_base_lr is not None:
            return float(self.ttt_base_lr)
        return 1.0 if self.mixer == "ttt_linear" else 0.1

    @classmethod
    def preset(cls, name: str, **overrides) -> "PolicyConfig":
        """A named size (docs/design.md §3.5b) with any field overridden."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset name {name!r}; expected one of {tuple(PRESETS)}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {unknown}")
        return cls(**{"name": name, **PRESETS[name], **overrides})

    def to_dict(self) -> dict:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=False)

    @classmethod
    def from_dict(cls, d: dict) -> "PolicyConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown PolicyConfig fields: {unknown}")
        return cls(**d)

    @classmethod
    def from_json(cls, s: str) -> "PolicyConfig":
        return cls.from_dict(json.loads(s))
