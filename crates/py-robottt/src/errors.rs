//! The one exception tree of `robottt._engine`, re-exported by the `robottt` package:
//!
//! ```text
//! EngineError                      every error raised by the native module
//! ├── CheckpointError              file, format version, metadata, tensors
//! ├── ObservationError             a wrong-shaped or non-finite input
//! ├── StateError                   a snapshot of another shape, or corrupt
//! └── EpisodeLogError              the MCAP episode log (docs/episode-log.md)
//!     ├── NotAnEpisodeLogError     not an episode log at all
//!     ├── UnsupportedLogVersionError
//!     ├── CorruptLogError          damaged beyond a clean truncation
//!     ├── LogLimitError            a length over its bound
//!     ├── LogInputError            a step that does not fit the episode's metadata
//!     ├── LogIoError               the file system refused
//!     └── WriterClosedError        the writer was already finished
//! ```
//!
//! Every variant of the core crates' error enums is matched by name (no catch-all), so a
//! new variant does not compile until it is given its class.
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use robottt::robot_io::Error as IoError;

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
create_exception!(
    robottt,
    EpisodeLogError,
    EngineError,
    "An episode log could not be written or read."
);
create_exception!(
    robottt,
    NotAnEpisodeLogError,
    EpisodeLogError,
    "The file is not a RoboTTT episode log."
);
create_exception!(
    robottt,
    UnsupportedLogVersionError,
    EpisodeLogError,
    "The log's format_version is not supported."
);
create_exception!(
    robottt,
    CorruptLogError,
    EpisodeLogError,
    "The log is damaged (beyond a clean truncation)."
);
create_exception!(
    robottt,
    LogLimitError,
    EpisodeLogError,
    "A length in the log is over its bound."
);
create_exception!(
    robottt,
    LogInputError,
    EpisodeLogError,
    "A step does not match the episode metadata."
);
create_exception!(
    robottt,
    LogIoError,
    EpisodeLogError,
    "The file system refused a read or write."
);
create_exception!(
    robottt,
    WriterClosedError,
    EpisodeLogError,
    "The episode writer was already finished."
);

/// The Python exception of a facade error.
pub fn to_py(e: robottt::Error) -> PyErr {
    use robottt::Error as E;
    let msg = e.to_string();
    match e {
        E::CheckpointFile { .. } | E::FormatVersion { .. } | E::Checkpoint { .. } => {
            CheckpointError::new_err(msg)
        }
        E::Observation { .. } => ObservationError::new_err(msg),
        E::State(_) => StateError::new_err(msg),
        // A setting out of range is a plain bad argument.
        E::Setting(_) => pyo3::exceptions::PyValueError::new_err(msg),
        // Internal errors of the head and the numeric core (a bug if they happen).
        E::Head(_) | E::Core(_) => EngineError::new_err(msg),
    }
}

/// The Python exception of a robot-io error (the episode-log functions).
pub fn log_to_py(e: IoError) -> PyErr {
    let msg = e.to_string();
    match e {
        IoError::Io { .. } | IoError::Read(_) | IoError::McapWrite(_) => LogIoError::new_err(msg),
        IoError::NotAnEpisodeLog(_) => NotAnEpisodeLogError::new_err(msg),
        IoError::UnsupportedVersion { .. } => UnsupportedLogVersionError::new_err(msg),
        IoError::Metadata(_) | IoError::Decode(_) | IoError::Corrupt { .. } => {
            CorruptLogError::new_err(msg)
        }
        IoError::Limit { .. } => LogLimitError::new_err(msg),
        IoError::InvalidInput(_) => LogInputError::new_err(msg),
        IoError::WriterClosed => WriterClosedError::new_err(msg),
        // Not raised by the log functions the module binds: the robot model and the
        // iceoryx2 services are not bound.
        IoError::Urdf(_) | IoError::Model(_) | IoError::Ipc(_) => EngineError::new_err(msg),
    }
}

/// An observation error raised by the conversions themselves (e.g. a wrong dtype).
pub fn observation(field: &str, expected: &str, got: String) -> PyErr {
    ObservationError::new_err(format!(
        "invalid observation field `{field}`: expected {expected}, got {got}"
    ))
}

/// Adds every exception class to `robottt._engine`.
pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("EngineError", py.get_type::<EngineError>())?;
    m.add("CheckpointError", py.get_type::<CheckpointError>())?;
    m.add("ObservationError", py.get_type::<ObservationError>())?;
    m.add("StateError", py.get_type::<StateError>())?;
    m.add("EpisodeLogError", py.get_type::<EpisodeLogError>())?;
    m.add(
        "NotAnEpisodeLogError",
        py.get_type::<NotAnEpisodeLogError>(),
    )?;
    m.add(
        "UnsupportedLogVersionError",
        py.get_type::<UnsupportedLogVersionError>(),
    )?;
    m.add("CorruptLogError", py.get_type::<CorruptLogError>())?;
    m.add("LogLimitError", py.get_type::<LogLimitError>())?;
    m.add("LogInputError", py.get_type::<LogInputError>())?;
    m.add("LogIoError", py.get_type::<LogIoError>())?;
    m.add("WriterClosedError", py.get_type::<WriterClosedError>())?;
    Ok(())
}
