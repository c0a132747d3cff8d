//! The crate's one error type: setting a campaign up (seeds, files) can fail; a case
//! never returns an error, it returns an outcome.

use std::path::PathBuf;

/// Result alias of the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Errors of the fuzzer itself (never of a fuzzed decoder).
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file of the campaign (scratch input, crash report) could not be written or read.
    #[error("{action} {path}: {source}")]
    Io {
        /// What was being done.
        action: &'static str,
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A valid seed input could not be made (a bug of the fuzzer or of a writer).
    #[error("cannot make the seeds of target {target}: {reason}")]
    Seed {
        /// The target.
        target: &'static str,
        /// What failed.
        reason: String,
    },
    /// An unknown target name.
    #[error("unknown target {0:?} (known: {1})")]
    UnknownTarget(String, String),
}

impl Error {
    /// An I/O error on `path`.
    pub fn io(action: &'static str, path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            action,
            path: path.into(),
            source,
        }
    }

    /// A seed error of `target`.
    pub fn seed(target: &'static str, reason: impl std::fmt::Display) -> Self {
        Self::Seed {
            target,
            reason: reason.to_string(),
        }
    }
}
