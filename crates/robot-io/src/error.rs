//! The one error type of robot-io, grouped by kind: I/O, episode-log format, input checks.

use std::path::PathBuf;

/// Everything that can go wrong in robot-io.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // ---- I/O ----
    /// A file could not be opened, created, read or written.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done ("open", "create", "write").
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// Reading an episode log from its byte source failed.
    #[error("I/O error reading an episode log: {0}")]
    Read(#[source] std::io::Error),
    /// The MCAP library failed while writing.
    #[error("MCAP write failed: {0}")]
    McapWrite(#[source] mcap::McapError),

    // ---- episode-log format ----
    /// The file is not an MCAP episode log: bad magic, a corrupt MCAP header, or no
    /// `robottt.episode` metadata record before the first message.
    #[error("not a RoboTTT episode log: {0}")]
    NotAnEpisodeLog(String),
    /// The log was written by a newer (or unknown) format version.
    #[error(
        "episode log format_version {found} is not supported (this reader knows 1..={supported})"
    )]
    UnsupportedVersion {
        /// The version in the file.
        found: u32,
        /// The newest version this build reads.
        supported: u32,
    },
    /// A metadata key is missing or its value does not parse.
    #[error("episode metadata: {0}")]
    Metadata(String),
    /// A message body does not decode (malformed protobuf, wrong field types).
    #[error("malformed message: {0}")]
    Decode(String),
    /// The log is damaged past its first `steps_read` steps (a failed chunk CRC, an
    /// inconsistent step, a malformed record) — not merely cut short.
    #[error("episode log corrupt after {steps_read} complete steps: {reason}")]
    Corrupt {
        /// Complete steps read before the damage.
        steps_read: u64,
        /// What is wrong.
        reason: String,
    },
    /// A length read from disk or shared memory, or given by the caller, is over its bound.
    #[error("{what} is {value}, over the limit of {max}")]
    Limit {
        /// What was measured.
        what: &'static str,
        /// Its value.
        value: u64,
        /// The largest value accepted.
        max: u64,
    },

    // ---- robot model ----
    /// A URDF file or string does not parse.
    #[error("URDF: {0}")]
    Urdf(String),
    /// The robot model lacks something asked for, or is inconsistent (unknown joint or
    /// link, a zero axis, a joint loop, lower limit above upper).
    #[error("robot model: {0}")]
    Model(String),

    // ---- shared memory ----
    /// An iceoryx2 operation failed (service, port, loan, send, wait).
    #[error("iceoryx2: {0}")]
    Ipc(String),

    // ---- caller input ----
    /// A step or a metadata record given to the writer is inconsistent (wrong dims, a
    /// camera missing, time going backwards, NaN).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// The writer was used after `finish` or after a failed write.
    #[error("episode writer is closed")]
    WriterClosed,
}

/// `Result` with robot-io's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;
