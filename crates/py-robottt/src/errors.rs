//! Python exception classes of the engine, one per core error kind, all subclasses of
//! `robottt.EngineError` (re-exported by the `robottt` package):
//! `CheckpointError` (file, format version, metadata, tensors), `ObservationError`
//! (a wrong-shaped or non-finite input), `StateError` (a snapshot of another shape).
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;

create_exception!(
    robottt,
    EngineError,
    PyException,
    "Base class of every error raised by the RoboTTT engine."
);
create_exception!(
    robottt,
    CheckpointError,
    EngineError,
    "A checkpoint cannot be read, has an unknown format version, or does not match its config."
);
create_exception!(
    robottt,
    ObservationError,
    EngineError,
    "An observation field has the wrong dtype or shape, or non-finite values."
);
create_exception!(
    robottt,
    StateError,
    EngineError,
    "A state snapshot does not fit this policy or is corrupt."
);

/// The Python exception of a core error.
pub fn to_py(e: robottt::Error) -> PyErr {
    use robottt::Error as E;
    let msg = e.to_string();
    match e {
        E::CheckpointFile { .. } | E::FormatVersion { .. } | E::Checkpoint { .. } => {
            CheckpointError::new_err(msg)
        }
        E::Observation { .. } => ObservationError::new_err(msg),
        E::State(_) => StateError::new_err(msg),
        E::Head(_) | E::Core(_) => EngineError::new_err(msg),
    }
}

/// An observation error raised by the conversions themselves (e.g. a wrong dtype).
pub fn observation(field: &str, expected: &str, got: String) -> PyErr {
    ObservationError::new_err(format!(
        "invalid observation field `{field}`: expected {expected}, got {got}"
    ))
}

/// Adds the exception classes to `robottt._engine`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("EngineError", py.get_type::<EngineError>())?;
    m.add("CheckpointError", py.get_type::<CheckpointError>())?;
    m.add("ObservationError", py.get_type::<ObservationError>())?;
    m.add("StateError", py.get_type::<StateError>())?;
    Ok(())
}
