//! Flow-matching action head of RoboTTT (docs/design.md §3.3, §3.6; docs/model.md "Action head").
//!
//! A DiT over the tokens `[state, registers, actions]` of one evaluation at noise level
//! τ: per block AdaLN(τ)-modulated self-attention, cross-attention to the VL tokens (keys
//! and values computed once per control step, [`FlowHead::cross_kv`]), the gated
//! temporal branch of ttt-core (`h += tanh(α) ⊙ Temporal(LN(h); state)`), and an
//! AdaLN-modulated FFN; a final AdaLN and `action_out` give the velocity `[H, A]`.
//!
//! [`sampler`] integrates it from noise (τ = 0) to data (τ = 1) with K Euler steps.
//! Weights are looked up by their PyTorch names (`head.*`) through ttt-core's
//! [`ttt_core::Weights`]; the temporal state stays outside the weights
//! ([`ttt_core::MixerState`], advanced with [`ttt_core::Pending`]).

// Index loops mirror the equations' subscripts.
#![allow(clippy::needless_range_loop)]

pub mod adaln;
pub mod block;
pub mod config;
pub mod embed;
pub mod error;
pub mod head;
pub mod sampler;

pub use block::DitBlock;
pub use config::HeadConfig;
pub use error::{Error, Result};
pub use head::{BatchEpisode, BatchScratch, EvalScratch, FlowHead, TimeCond};
pub use sampler::{NoiseRng, euler_taus};
