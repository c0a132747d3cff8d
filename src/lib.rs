//! RoboTTT engine facade: a Test-Time-Training robot policy assembled from ttt-core
//! (temporal mixers, fast-weight state), flow-head (DiT action head, Euler sampler) and
//! the VL encoder, loaded from the trainer's `model.safetensors` (docs/design.md §5, §6).
//!
//! ```no_run
//! use robottt::{Observation, Policy, TensorRef};
//! # fn main() -> robottt::Result<()> {
//! let mut policy = Policy::load("runs/demo/model.safetensors")?;
//! let c = policy.config().clone();
//! let images = vec![0u8; c.frame_len()];
//! let state = vec![0.0f32; c.state_dim];
//! let chunk = policy.step(&Observation {
//!     images: TensorRef::new(&images, &[c.n_cams, c.image_size, c.image_size, 3]),
//!     state: TensorRef::vector(&state),
//!     instruction: "put the part in the socket",
//!     is_first: true,
//!     noise: None,
//! })?;
//! assert_eq!(chunk.values.len(), c.horizon * c.action_dim);
//! # Ok(()) }
//! ```
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod policy;
pub mod vl_encoder;

pub use checkpoint::{Metadata, Normalization, Stats};
pub use config::{PolicyConfig, StateAdvance, StepFlops};
pub use error::{Error, Problems, Result};
pub use policy::{
    ActionChunk, Episode, Frame, NamedState, Observation, Policy, StateBytes, StateData, TensorRef,
};
pub use ttt_core::MixerKind;

pub use flow_head;
pub use robot_io;
pub use ttt_core;
