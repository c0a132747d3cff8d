//! The daemon's one error type. Per-step input problems are not errors: they are answered
//! with a hold and a reason code (docs/wire-format.md); these are the failures of setup,
//! control requests, files and the log thread.

use std::path::PathBuf;

/// Everything that can go wrong in robottt-serve.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The command line or the TOML config is invalid (the binary exits with 2).
    #[error("{0}")]
    Config(String),
    /// A file could not be read, written or created.
    #[error("cannot {action} {path}: {reason}")]
    File {
        /// What was being done ("read", "write", "create").
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// Why (the OS error, or the bound that was passed).
        reason: String,
    },
    /// The policy failed to load, step, reset, snapshot or restore.
    #[error(transparent)]
    Policy(#[from] robottt::Error),
    /// robot-io failed: the iceoryx2 services, the episode log, the robot model, the guard.
    #[error(transparent)]
    RobotIo(#[from] robot_io::Error),
    /// The policy and the robot do not fit together (action dims, camera names).
    #[error("the policy does not fit the robot: {0}")]
    Mismatch(String),
    /// A control request that cannot be carried out (an unknown command or flag, no path,
    /// a seed on a command other than reset, the null policy's missing state).
    #[error("{0}")]
    Control(String),
    /// A context log given to `load_context` cannot be fed to the policy.
    #[error("context log {path}: {reason}")]
    Context {
        /// The log.
        path: PathBuf,
        /// What is wrong with it.
        reason: String,
    },
    /// Crash-resume: the state folder's file is damaged or belongs to another run.
    #[error("crash-resume: {0}")]
    Resume(String),
    /// The log thread could not start, or panicked.
    #[error("episode log thread: {0}")]
    LogThread(String),
    /// A msgpack frame that cannot be read: truncated, a reserved marker, a length past
    /// the bytes left, too deep or too many values, bytes after the value.
    #[error("msgpack, byte {at}: {reason}")]
    Msgpack {
        /// Offset of the problem in the frame.
        at: usize,
        /// What is wrong.
        reason: String,
    },
    /// An openpi observation that cannot be served (docs/robots.md "openpi clients"):
    /// a missing or unknown key, a wrong type, shape or dtype, a non-finite state.
    #[error("observation: {0}")]
    Request(String),
    /// The openpi endpoint's sockets: bind, accept, handshake, websocket frames.
    #[error("openpi endpoint: {what}: {reason}")]
    Net {
        /// What was being done.
        what: &'static str,
        /// The OS or protocol error.
        reason: String,
    },
    /// An iceoryx2 operation of the serving loop (WaitSet, listener, publisher) failed.
    #[error("iceoryx2: {what}: {reason}")]
    Ipc {
        /// What was being done.
        what: &'static str,
        /// The iceoryx2 error.
        reason: String,
    },
}

/// `Result` with robottt-serve's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An [`Error::Net`] from any displayable error.
    pub fn net(what: &'static str, e: impl std::fmt::Display) -> Self {
        Self::Net {
            what,
            reason: e.to_string(),
        }
    }

    /// A [`Error::File`] from an I/O error.
    pub fn file(action: &'static str, path: impl Into<PathBuf>, e: impl std::fmt::Display) -> Self {
        Self::File {
            action,
            path: path.into(),
            reason: e.to_string(),
        }
    }
}
