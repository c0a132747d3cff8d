//! Numeric core of RoboTTT: float32 primitives on faer, gated TTT layers, fast-weight
//! state and the baseline temporal mixers (docs/design.md §3.4–3.5, docs/model.md).
//!
//! Conventions: token sequences are row-major [`Matrix`] `[n, width]`; weights keep their
//! PyTorch layout and are fetched by state_dict name through [`Weights`].

// Index loops mirror the equations' subscripts in the numeric kernels.
#![allow(clippy::needless_range_loop)]

pub mod activation;
pub mod attention;
pub mod bytes;
pub mod error;
pub mod gate;
pub mod gdn;
pub mod init;
pub mod kernels;
pub mod kv_attention;
pub mod ledger;
pub mod linear;
pub mod mixer;
pub mod norm;
pub mod state;
mod team;
pub mod tensor;
#[cfg(test)]
mod test_util;
pub mod ttt;
pub mod ttt_linear;
pub mod ttt_mlp;
pub mod weights;

pub use attention::{Attention, AttentionScratch, KvCache};
pub use error::{Error, LoadIssue, Result};
/// The linear-algebra crate under [`Matrix`] (its views appear in the public API).
pub use faer;
pub use gate::Gate;
pub use gdn::Gdn;
pub use kv_attention::KvAttention;
pub use linear::Linear;
pub use mixer::{Mixer, MixerConfig, MixerKind, NoMixer, TemporalMixer};
pub use norm::{LN_EPS, LayerNorm, RmsNorm};
pub use state::{FastWeightState, MixerState, Pending};
pub use tensor::{Matrix, Real};
pub use ttt_linear::TttLinear;
pub use ttt_mlp::TttMlp;
pub use weights::{MapSource, SafetensorsFile, WeightSource, Weights};
