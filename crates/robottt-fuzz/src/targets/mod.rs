//! The targets: one per decoder of outside bytes (docs/reliability.md, "Targets").
//!
//! To add a decoder: a module
//! here with a [`Target`] whose seeds are valid messages made with the encoder, whose
//! `fields` map a message's lengths and counts, and whose `run` decodes one message and
//! says how far it got; then one line in [`NAMES`] and [`make`], and one `#[test]` in
//! `tests/short.rs`.

pub mod checkpoint;
pub mod config;
pub mod mcap;
pub mod openpi;
pub mod payload;
pub mod snapshot;
pub mod websocket;

use crate::engine::Target;
use crate::error::{Error, Result};

/// Every target, in the order `make fuzz` runs them.
pub const NAMES: [&str; 9] = [
    "checkpoint",
    "mcap",
    "recover",
    "snapshot",
    "observation",
    "control",
    "config",
    "openpi",
    "websocket",
];

/// The target called `name`.
pub fn make(name: &str) -> Result<Box<dyn Target>> {
    Ok(match name {
        "checkpoint" => Box::new(checkpoint::Checkpoint::new()?),
        "mcap" => Box::new(mcap::Reader::new()),
        "recover" => Box::new(mcap::Recover::new()?),
        "snapshot" => Box::new(snapshot::Snapshot::new()),
        "observation" => Box::new(payload::ObservationTarget::new()?),
        "control" => Box::new(payload::Control),
        "config" => Box::new(config::Config),
        "openpi" => Box::new(openpi::Openpi::new()?),
        "websocket" => Box::new(websocket::Websocket),
        other => return Err(Error::UnknownTarget(other.into(), NAMES.join(", "))),
    })
}
