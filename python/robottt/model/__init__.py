"""The PyTorch RoboTTT policy (docs/model.md); mirrors crates/ttt-core and crates/flow-head.

from robottt.model import PolicyConfig, RoboTTTPolicy
policy = RoboTTTPolicy(PolicyConfig.preset("tiny", mixer="ttt_mlp"))
"""

from .config import MIXERS, PRESETS, PolicyConfig
from .policy import RoboTTTPolicy
from .state import GDNState, KVState, PolicyState, TTTLinearState, TTTMLPState
from .vl_encoder import PAD_TOKEN, tokenize, tokenize_batch

__all__ = [
    "MIXERS",
    "PRESETS",
    "PolicyConfig",
    "RoboTTTPolicy",
    "PolicyState",
    "TTTLinearState",
    "TTTMLPState",
    "GDNState",
    "KVState",
    "PAD_TOKEN",
    "tokenize",
    "tokenize_batch",
]
