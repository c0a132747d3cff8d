//! The `robottt-serve` daemon (DESIGN §6, docs/serve.md), compiled into the binary:
//! [`config`] (CLI + TOML), [`engine`] (policy or null policy), [`daemon`] (per
//! observation and per control request), [`logger`] (the MCAP log thread), [`stats`],
//! [`run`] (the iceoryx2 services and the WaitSet loop), [`clock`] (CLOCK_MONOTONIC).

pub mod clock;
pub mod config;
pub mod daemon;
pub mod engine;
pub mod logger;
pub mod run;
pub mod stats;
