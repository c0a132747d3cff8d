//! robottt-fuzz: a structure-aware mutation fuzzer for every decoder of the engine that
//! takes outside bytes (docs/reliability.md, "Fuzzing").
//!
//! The stable toolchain has no libFuzzer, so the campaign is our own: each [`Target`]
//! makes valid inputs in-process (a tiny checkpoint, an episode log, a state snapshot,
//! payloads, a daemon TOML), mutates them with generic byte mutators guided by the
//! input's field map plus its own structure-aware mutators, and runs the decoder under
//! `catch_unwind`, a per-case watchdog and a bounded allocator ([`alloc`]). Inputs that
//! reach a new outcome class join the corpus, so the campaign goes past the first check;
//! every case reproduces from (target, seed, case index).
//!
//! [`Target`]: engine::Target

pub mod alloc;
pub mod engine;
pub mod error;
pub mod micro;
pub mod mutate;
pub mod targets;

pub use engine::{Options, Report, Target, campaign};
pub use error::{Error, Result};
