//! The crate's one error type, grouped by kind: shape, load, input.

use std::fmt;
use std::path::PathBuf;

/// Result alias used across the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// One problem found while fetching a tensor from a weight source.
#[derive(Debug, Clone, PartialEq)]
pub enum LoadIssue {
    /// The tensor is not in the source.
    Missing {
        /// Full state_dict name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
    },
    /// The tensor has another shape than the model expects.
    WrongShape {
        /// Full state_dict name.
        name: String,
        /// Shape the model expects.
        expected: Vec<usize>,
        /// Shape found in the source.
        found: Vec<usize>,
    },
    /// The tensor is not float32.
    WrongDtype {
        /// Full state_dict name.
        name: String,
        /// Dtype found in the source (e.g. `BF16`).
        found: String,
    },
    /// The tensor holds NaN or ±Inf.
    NonFinite {
        /// Full state_dict name.
        name: String,
        /// Number of non-finite values.
        count: usize,
    },
}

impl fmt::Display for LoadIssue {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Missing { name, expected } => {
                write!(f, "missing tensor `{name}` (expected shape {expected:?})")
            }
            Self::WrongShape {
                name,
                expected,
                found,
            } => write!(
                f,
                "tensor `{name}` has shape {found:?}, expected {expected:?}"
            ),
            Self::WrongDtype { name, found } => {
                write!(f, "tensor `{name}` has dtype {found}, expected F32")
            }
            Self::NonFinite { name, count } => {
                write!(f, "tensor `{name}` holds {count} NaN/Inf value(s)")
            }
        }
    }
}

/// Every problem of a weight load, reported at once.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadIssues(pub Vec<LoadIssue>);

impl fmt::Display for LoadIssues {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} problem(s)", self.0.len())?;
        for issue in &self.0 {
            write!(f, "\n  - {issue}")?;
        }
        Ok(())
    }
}

/// Errors of ttt-core.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // ---- shape ----
    /// An operand has a shape the operation cannot take.
    #[error("shape mismatch in {op}: expected {expected}, got {got}")]
    Shape {
        /// The operation or tensor (e.g. `Linear(q_proj)` or `x`).
        op: String,
        /// What was expected, e.g. `[n, 256]`.
        expected: String,
        /// What was given, e.g. `[20, 128]`.
        got: String,
    },

    // ---- load ----
    /// Tensors were missing, misshapen, not f32 or not finite.
    #[error("weights do not match the model: {0}")]
    Weights(LoadIssues),
    /// A weight or state file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file is not valid safetensors.
    #[error("invalid safetensors file {path}: {reason}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },

    // ---- input ----
    /// A configuration value is invalid (e.g. `d_model` not divisible by `n_heads`).
    #[error("invalid config: {0}")]
    Config(String),
    /// A state snapshot or pending update does not fit this model.
    #[error("state mismatch: {0}")]
    State(String),
    /// Other invalid input (e.g. an unknown mixer name).
    #[error("invalid input: {0}")]
    Input(String),
}

impl Error {
    /// A shape error for `op`, comparing an expected and a found shape.
    pub fn shape(op: impl Into<String>, expected: impl Into<String>, got: &[usize]) -> Self {
        Self::Shape {
            op: op.into(),
            expected: expected.into(),
            got: format!("{got:?}"),
        }
    }
}
