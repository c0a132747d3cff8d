//! The `robottt-serve` daemon as a library (docs/design.md §6, docs/serve.md), with a thin
//! binary in `main.rs`: [`config`] (CLI + TOML), [`engine`] (policy or null policy),
//! [`daemon`] (per observation and per control request, no transport), [`logger`] (the
//! MCAP log thread), [`stats`], [`run`] (the iceoryx2 services and the WaitSet loop),
//! [`openpi`] (the optional openpi websocket endpoint) and [`msgpack`] (its bounded
//! codec), [`resume`] (the crash-resume file), and the crate's one [`Error`]. Time comes from robot-io's clocks, passed in.

pub mod config;
pub mod daemon;
pub mod engine;
pub mod error;
pub mod logger;
pub mod msgpack;
pub mod openpi;
pub mod resume;
pub mod run;
pub mod stats;

pub use error::{Error, Result};
