//! Bindings of the episode_log API (filled in by its issue).
use pyo3::prelude::*;

/// Adds this module's classes and functions to `robottt._engine`.
pub fn register(_m: &Bound<'_, PyModule>) -> PyResult<()> {
    Ok(())
}
