//! Numeric core of RoboTTT: float32 primitives on faer, gated TTT layers, fast-weight
//! state and the baseline temporal mixers (../shared/DESIGN.md §3.4–3.5, docs/model.md).
//!
//! Conventions: token sequences are row-major [`Matrix`] `[n, width]`; weights keep their
//! PyTorch layout and are fetched by state_dict name through [`Weights`].

pub mod activation;
pub mod attention;
pub mod error;
pub mod linear;
pub mod norm;
pub mod tensor;
pub mod weights;

pub use attention::{Attention, KvCache};
pub use error::{Error, LoadIssue, Result};
pub use linear::Linear;
pub use norm::{LN_EPS, LayerNorm, RmsNorm};
pub use tensor::{Matrix, Real};
pub use weights::{MapSource, SafetensorsFile, WeightSource, Weights};
