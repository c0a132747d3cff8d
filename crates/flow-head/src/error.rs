//! The crate's one error type: core (shape, load, state) errors pass through; config and
//! input errors of the head itself are its own variants.

/// Result alias of the crate.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Errors of flow-head.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// An error of the numeric core (a shape mismatch, a weight problem, a state mismatch).
    #[error(transparent)]
    Core(#[from] ttt_core::Error),
    /// The head configuration is invalid.
    #[error("invalid head config: {0}")]
    Config(String),
    /// An input of the head has the wrong shape or length.
    #[error("invalid head input `{field}`: expected {expected}, got {got}")]
    Input {
        /// Which input (e.g. `noise`, `states`).
        field: &'static str,
        /// What was expected.
        expected: String,
        /// What was given.
        got: String,
    },
}
