//! The facade's one error type, grouped by kind: checkpoint (load), observation (input),
//! state (snapshot/restore), and engine errors passed through from the core crates.

use std::fmt;
use std::path::PathBuf;

/// Result alias of the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Every problem found in a checkpoint, listed one per line.
#[derive(Debug, Clone, PartialEq)]
pub struct Problems(pub Vec<String>);

impl fmt::Display for Problems {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} problem(s)", self.0.len())?;
        for p in &self.0 {
            write!(f, "\n  - {p}")?;
        }
        Ok(())
    }
}

/// Errors of the engine.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // ---- checkpoint ----
    /// The file cannot be read or is not safetensors.
    #[error("cannot open checkpoint {path}: {reason}")]
    CheckpointFile {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// `robottt.format_version` is missing or not one this engine reads.
    #[error(
        "checkpoint {path}: robottt.format_version is {found}; this engine reads version {supported}"
    )]
    FormatVersion {
        /// The file.
        path: PathBuf,
        /// The value found (`missing` if absent).
        found: String,
        /// The version this engine reads.
        supported: u32,
    },
    /// The metadata or tensors do not match the config: every mismatch at once.
    #[error("checkpoint {path} does not match its config: {problems}")]
    Checkpoint {
        /// The file (or `<memory>`).
        path: PathBuf,
        /// Every problem.
        problems: Problems,
    },

    // ---- input ----
    /// An observation field has the wrong shape, length or non-finite values.
    #[error("invalid observation field `{field}`: expected {expected}, got {got}")]
    Observation {
        /// The field (`images`, `state`, `noise`, `instruction`).
        field: &'static str,
        /// What the policy expects (e.g. `uint8 [3, 64, 64, 3]`).
        expected: String,
        /// What was given.
        got: String,
    },

    // ---- settings ----
    /// A policy setting out of its range (e.g. the state decay).
    #[error("invalid setting: {0}")]
    Setting(String),

    // ---- state ----
    /// A state snapshot does not fit this policy or is corrupt.
    #[error("invalid state snapshot: {0}")]
    State(String),

    // ---- engine ----
    /// An internal error of the head or the numeric core (a bug if it happens).
    #[error("engine error: {0}")]
    Head(#[from] flow_head::Error),
    /// An internal error of the numeric core.
    #[error("engine error: {0}")]
    Core(#[from] ttt_core::Error),
}
